"""Power cuts: SIGKILL the live daemon at random (seeded) moments of a replay, restart it on the
same state directory each time, and compare with an uninterrupted run of the same recording.

    python tools/power_cuts.py RECORDING.blf --kills 20 --seed 1 [--speed 6] [--out report.json]

Every process is a real subprocess (``locomon-edge run --replay``, the depot router and
collector of ``tools/depot_collector.py``) on loopback Zenoh (explicit ``tcp/127.0.0.1:PORT``,
scouting and gossip off), each with a timeout. The kill moments are drawn in *sample time*
(uniform over the part of the recording after the previous one, at least ``--min-gap-s`` apart)
and reached by waiting (sample time / speed) after the daemon's "ready" line. After every kill:
the checkpoint is readable and restorable under the running config, the outbox passes SQLite's
``integrity_check`` and still holds every record seen before. After the last kill the run goes
to the end; then the vehicle comes back once more (a restart after the end: nothing is replayed)
until the depot holds every outbox record. Compared with the uninterrupted run:

* estimates: |estimate_killed - estimate_uninterrupted| / |nominal| of every estimate with a
  finite value and a nominal, from the final checkpoint's core state (the daemon's last word);
* alarms: the depot's alarm events, each stored once (its outbox seq), equal in (alarm id, event,
  severity, condition) and order to the uninterrupted run's outbox alarm events.

The restarted daemon continues a replay of the checkpoint's own recording after the
checkpoint's sample index (docs/daemon.md; results in docs/results/robustness.md).
"""

from __future__ import annotations

import argparse
import json
import random
import re
import shutil
import sqlite3
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from subprocs import LOCOMON_EDGE, PY, ROOT, TOOLS, Proc, free_port, query, tcp, wait_for

READY = re.compile(rb"ready in [0-9.]+ s")


def config_with_checkpoint_interval(src_dir: Path, dst_dir: Path, interval_s: float) -> Path:
    """The config directory copied with ``daemon.checkpoint_interval_s`` set (one YAML line)."""
    shutil.copytree(src_dir, dst_dir, dirs_exist_ok=True, ignore=shutil.ignore_patterns("scenarios"))
    cfg = dst_dir / "locomon.yaml"
    text = cfg.read_text()
    new, n = re.subn(r"(?m)^(  checkpoint_interval_s:)\s*[0-9.]+", rf"\g<1> {interval_s}", text, count=1)
    if n != 1:
        raise RuntimeError(f"{cfg}: no 'checkpoint_interval_s:' line under daemon:")
    cfg.write_text(new)
    return cfg


def final_estimates(config_path: Path, state_dir: Path) -> dict[str, tuple[float, float]]:
    """key -> (estimate, nominal) from the checkpoint's core state (written at the end of the replay)."""
    from locomon_edge.config import load_config
    from locomon_edge.core import MonitoringCore
    from locomon_edge.shell.checkpoint import read_checkpoint

    cfg = load_config(config_path)
    got = read_checkpoint(state_dir)
    if got is None:
        raise RuntimeError(f"no checkpoint in {state_dir}")
    core = MonitoringCore(cfg)
    core.load_state_dict(got[0]["core"])
    out = {}
    for e in core.estimates():
        out[f"{e.bogie}.{e.module}.{e.name}"] = (float(e.estimate), float(e.reference))
    return out


def outbox_alarm_events(outbox: Path) -> list[tuple[int, str, str, str, str]]:
    """(outbox seq, alarm id, event, severity, condition) of every alarm record, in seq order."""
    out = []
    for seq, payload in query(outbox, "SELECT seq, payload FROM records WHERE kind='alarm' ORDER BY seq"):
        ev = json.loads(payload)["event"]
        a = ev["alarm"]
        out.append((seq, a["id"], ev["event"], a["severity"], a["condition"]))
    return out


def check_state(config_path: Path, state_dir: Path, seen_seqs: set[int]) -> dict:
    """The checkpoint and outbox after a cut: readable, restorable, complete. Raises AssertionError."""
    from locomon_edge.config import load_config
    from locomon_edge.shell.checkpoint import read_checkpoint, restore_decision

    info = {"checkpoint_sample_index": None}
    got = read_checkpoint(state_dir)  # ValueError (torn) would fail the trial
    if got is not None:
        why = restore_decision(got[1], load_config(config_path).config_hash)
        assert why is None, f"checkpoint not restorable: {why}"
        info["checkpoint_sample_index"] = got[1].get("sample_index")
    outbox = state_dir / "outbox.sqlite"
    if outbox.exists():
        con = sqlite3.connect(f"file:{outbox}?mode=ro", uri=True, timeout=30)
        try:
            ok = con.execute("PRAGMA integrity_check").fetchone()[0]
            seqs = [s for (s,) in con.execute("SELECT seq FROM records ORDER BY seq")]
        finally:
            con.close()
        assert ok == "ok", f"outbox integrity_check: {ok}"
        assert len(seqs) == len(set(seqs)), "outbox seq repeated"
        lost = seen_seqs - set(seqs)
        assert not lost, f"outbox records lost by the cut: {sorted(lost)[:10]}"
        seen_seqs |= set(seqs)
        info["outbox_records"] = len(seqs)
    return info


@dataclass
class Report:
    recording: str
    seed: int
    speed: float
    kills_planned: int
    kills: int = 0
    kill_sample_s: list = field(default_factory=list)
    restored_sample_index: list = field(default_factory=list)
    estimates_compared: int = 0
    worst_diff_pct_of_nominal: float = float("nan")
    worst_estimate: str = ""
    zero_nominal_compared: int = 0  # difference combinations (nominal 0): no % of nominal, absolute
    zero_nominal_max_abs_diff: float = 0.0
    alarm_events_uninterrupted: int = 0
    alarm_events_depot: int = 0
    alarm_events_match: bool = False
    depot_duplicates: int = 0
    wall_s: float = 0.0
    ok: bool = False
    problems: list = field(default_factory=list)


def _daemon(name, cfg, rec, state, port, router_port, logs, speed) -> Proc:
    argv = [LOCOMON_EDGE, "--log-level", "INFO", "run", "--config", str(cfg), "--replay", str(rec),
            "--speed", str(speed), "--state-dir", str(state), "--zenoh-listen", tcp(port)]
    if router_port is not None:
        argv += ["--zenoh-connect", tcp(router_port)]
    env = {"NOTIFY_SOCKET": "", "WATCHDOG_USEC": ""}
    return Proc(name, argv, logs, env=env)


def _wait_ready(p: Proc, timeout_s: float) -> float:
    def ready():
        try:
            return READY.search(p.log.read_bytes()) is not None
        except OSError:
            return False

    wait_for(ready, timeout_s, f"{p.name} ready", period_s=0.02, procs=(p,))
    return time.monotonic()


def run_trials(recording: Path, workdir: Path, kills: int = 3, seed: int = 1, speed: float = 6.0,
               min_gap_s: float = 2.0, checkpoint_interval_s: float = 1.0, config_dir: Path | None = None,
               run_timeout_s: float = 120.0) -> Report:
    """See the module docstring. ``workdir`` receives configs, state dirs, logs and the depot db."""
    t0 = time.monotonic()
    recording = Path(recording).resolve()
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    logs = workdir / "logs"
    logs.mkdir(exist_ok=True)
    cfg = config_with_checkpoint_interval(Path(config_dir or ROOT / "config"), workdir / "config", checkpoint_interval_s)
    rep = Report(str(recording), seed, speed, kills)
    from locomon_edge.frames import read_frames

    ts = read_frames(recording).timestamp
    length_s = float(ts.max() - ts.min())

    # the uninterrupted run
    ref_state = workdir / "state-uninterrupted"
    d = _daemon("uninterrupted", cfg, recording, ref_state, free_port(), None, logs, speed)
    try:
        rc = d.wait(run_timeout_s)
    finally:
        d.stop()
    if rc != 0:
        raise RuntimeError(f"uninterrupted run failed (rc {rc}):\n{d.tail()}")
    ref_est = final_estimates(cfg, ref_state)
    ref_alarms = outbox_alarm_events(ref_state / "outbox.sqlite")

    # the cut run, with the depot listening
    rng = random.Random(seed)
    state, db = workdir / "state-cut", workdir / "depot.sqlite"
    rport = free_port()
    procs: list[Proc] = []
    seen: set[int] = set()
    try:
        r = Proc("router", [PY, str(TOOLS / "depot_collector.py"), "router", "--listen", tcp(rport)], logs)
        procs.append(r)
        col = Proc("collector", [PY, str(TOOLS / "depot_collector.py"), "run", "--connect", tcp(rport), "--db", str(db),
                                 "--poll-s", "1", "--stale-s", "1", "--live-estimate-interval-s", "0",
                                 "--health-interval-s", "0", "--status-s", "5", "--config", str(cfg)], logs)
        procs.append(col)
        last_cut = 0.0
        for k in range(kills):
            lo = last_cut + min_gap_s
            if lo >= length_s - 0.5:
                rep.problems.append(f"only {k} cuts fit in {length_s:.1f} s at {min_gap_s} s apart")
                break
            cut_s = rng.uniform(lo, min(length_s - 0.5, lo + (length_s - lo) / max(1, kills - k)))
            p = _daemon(f"run{k}", cfg, recording, state, free_port(), rport, logs, speed)
            procs.append(p)
            t_ready = _wait_ready(p, run_timeout_s)
            delay = cut_s / speed - (time.monotonic() - t_ready)
            if delay > 0:
                time.sleep(delay)  # the moment of the cut (sample time / speed after ready)
            if not p.alive():
                rep.problems.append(f"run{k} ended before its cut at {cut_s:.2f} s (rc {p.p.returncode})")
            p.kill()
            rep.kills += 1
            rep.kill_sample_s.append(round(cut_s, 3))
            info = check_state(cfg, state, seen)
            rep.restored_sample_index.append(info["checkpoint_sample_index"])
            last_cut = cut_s
        # to the end of the recording
        p = _daemon("final", cfg, recording, state, free_port(), rport, logs, speed)
        procs.append(p)
        rc = p.wait(run_timeout_s)
        if rc != 0:
            raise RuntimeError(f"final run failed (rc {rc}):\n{p.tail()}")
        check_state(cfg, state, seen)
        logs_text = "\n".join((logs / f"run{k}.log").read_text(errors="replace") for k in range(1, rep.kills)) + \
            (logs / "final.log").read_text(errors="replace")
        if rep.kills and "replay resumes after sample" not in logs_text:
            rep.problems.append("no restarted run resumed from its checkpoint")
        cut_est = final_estimates(cfg, state)
        outbox = state / "outbox.sqlite"
        # the vehicle comes back once more (a restart after the end replays nothing) until the depot has it all
        back = _daemon("back", cfg, recording, state, free_port(), rport, logs, 1.0)
        procs.append(back)
        want = {s for (s,) in query(outbox, "SELECT seq FROM records")}
        wait_for(lambda: want <= {s for (s,) in query(db, "SELECT seq FROM records")}, run_timeout_s,
                 "every outbox record at the depot", period_s=0.2, procs=(back, col, r))
        back.stop()
        cut_alarms = outbox_alarm_events(outbox)
        depot = query(db, "SELECT seq, alarm_id, event, severity, condition FROM alarm_events ORDER BY seq")
        rep.alarm_events_depot = len(depot)
        rep.alarm_events_uninterrupted = len(ref_alarms)
        rep.depot_duplicates = len(depot) - len({row[0] for row in depot})
        ident = [row[1:] for row in depot]
        rep.alarm_events_match = ident == [row[1:] for row in ref_alarms] and ident == [row[1:] for row in cut_alarms]
        if not rep.alarm_events_match:
            rep.problems.append(f"alarm events differ: depot {ident}, uninterrupted {[r_[1:] for r_ in ref_alarms]}")
    finally:
        for p in reversed(procs):
            p.stop(timeout=20)

    worst, worst_key, n = 0.0, "", 0
    for key, (est_u, nominal) in ref_est.items():
        est_k = cut_est.get(key, (np.nan, nominal))[0]
        if np.isfinite(est_u) and not nominal:
            rep.zero_nominal_compared += 1
            d = abs(est_k - est_u) if np.isfinite(est_k) else np.inf
            rep.zero_nominal_max_abs_diff = max(rep.zero_nominal_max_abs_diff, float(d))
            continue
        if not (np.isfinite(est_u) and nominal):
            continue
        n += 1
        diff = abs(est_k - est_u) / abs(nominal) * 100.0 if np.isfinite(est_k) else np.inf
        if diff >= worst:
            worst, worst_key = diff, key
    rep.estimates_compared = n
    rep.worst_diff_pct_of_nominal = worst
    rep.worst_estimate = worst_key
    if worst > 1.0:
        rep.problems.append(f"{worst_key} differs by {worst:.3g} % of nominal")
    rep.wall_s = round(time.monotonic() - t0, 1)
    rep.ok = not rep.problems and rep.alarm_events_match and rep.depot_duplicates == 0 and n > 0
    return rep


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recording", type=Path)
    ap.add_argument("--kills", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--speed", type=float, default=6.0, help="replay speed (x real time)")
    ap.add_argument("--min-gap-s", type=float, default=2.0, help="sample time between two cuts, at least")
    ap.add_argument("--checkpoint-interval-s", type=float, default=1.0)
    ap.add_argument("--workdir", type=Path, default=Path("power-cuts"))
    ap.add_argument("--rounds", type=int, default=1, help="repeat with seeds seed, seed+1, ...")
    ap.add_argument("--out", type=Path, help="write the reports as JSON")
    args = ap.parse_args(argv)
    reports = []
    for i in range(args.rounds):
        wd = args.workdir / f"round{i}"
        if wd.exists():
            shutil.rmtree(wd)
        rep = run_trials(args.recording, wd, args.kills, args.seed + i, args.speed, args.min_gap_s,
                         args.checkpoint_interval_s)
        reports.append(asdict(rep))
        print(f"round {i} (seed {rep.seed}): {rep.kills} cuts at {rep.kill_sample_s} s; restored samples "
              f"{rep.restored_sample_index}; worst estimate difference {rep.worst_diff_pct_of_nominal:.3g} % of "
              f"nominal ({rep.worst_estimate}, {rep.estimates_compared} compared; {rep.zero_nominal_compared} with nominal 0: "
              f"max |difference| {rep.zero_nominal_max_abs_diff:.3g}); alarm events depot "
              f"{rep.alarm_events_depot} vs uninterrupted {rep.alarm_events_uninterrupted}, match "
              f"{rep.alarm_events_match}, duplicates {rep.depot_duplicates}; {rep.wall_s} s; "
              f"{'OK' if rep.ok else 'FAILED: ' + '; '.join(rep.problems)}", flush=True)
    total = sum(r["kills"] for r in reports)
    worst = max((r["worst_diff_pct_of_nominal"] for r in reports), default=float("nan"))
    print(f"total: {total} cuts in {len(reports)} rounds, worst estimate difference {worst:.3g} % of nominal, "
          f"{sum(1 for r in reports if r['ok'])}/{len(reports)} rounds OK")
    if args.out:
        args.out.write_text(json.dumps({"rounds": reports, "total_cuts": total, "worst_diff_pct": worst}, indent=1))
    return 0 if all(r["ok"] for r in reports) else 1


if __name__ == "__main__":
    sys.exit(main())
