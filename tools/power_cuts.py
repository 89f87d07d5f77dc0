"""Power cuts: SIGKILL the live daemon at random (seeded) moments of a replay, restart it on the
same state directory each time, and compare with an uninterrupted run of the same recording.

    python tools/power_cuts.py RECORDING.blf --kills 20 --seed 1 [--speed 6] [--out report.json] [--page]

Every process is a real subprocess (``locomon-edge run --replay``, the depot router and
collector of ``tools/depot_collector.py``) on loopback Zenoh (explicit ``tcp/127.0.0.1:PORT``,
scouting and gossip off), each with a timeout. The kill moments are drawn in *sample time*
(uniform over the part of the recording after the previous one, at least ``--min-gap-s`` apart)
and reached by waiting (sample time / speed) after the daemon's "ready" line. After every kill:
the checkpoint is readable and restorable under the running config, the outbox passes SQLite's
``integrity_check`` and still holds every record seen before. After the last kill the run goes
to the end; then the vehicle comes back once more (a restart after the end: nothing is replayed)
until the depot holds every outbox record.

Besides the random cuts, one run per failpoint (``--failpoints``, default all of
``locomon_edge.shell.failpoints.POINTS``) is started with ``LOCOMON_FAILPOINT=name:n`` and SIGKILLs
itself there: inside a checkpoint write (temporary file written, then fsynced, then renamed) and
inside an outbox commit (records inserted, before and after ``COMMIT``). The outbox points run
first, over the first alarms (the first commit of records is the first alarm events); the
checkpoint points at seeded places among the random cuts, ``n`` chosen so the hit falls after the
last cut. A failpoint run that ends without being killed there is a failure.

Compared with the uninterrupted run:

* estimates: |estimate_killed - estimate_uninterrupted| / |nominal| of every *identifiable*
  estimate with a finite value and a nominal, at the same sample: the final checkpoint's core
  state of each run (written at the end of the replay; its sample index must be the same in
  both runs, else the comparison is a failure); every estimate with a nominal is reported too;
* alarms: the depot's alarm events, each stored once (its outbox seq), equal in (alarm id, event,
  severity, condition) and order to the uninterrupted run's outbox alarm events.

The restarted daemon continues a replay of the checkpoint's own recording after the
checkpoint's sample index (docs/daemon.md; results in docs/results/robustness.md).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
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


def final_estimates(config_path: Path, state_dir: Path) -> tuple[dict[str, tuple[float, float, bool]], int | None]:
    """(key -> (estimate, nominal, identifiable), sample index) from the checkpoint's core state
    (written at the end of the replay) and its metadata."""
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
        est = np.nan if e.estimate is None else float(e.estimate)
        out[f"{e.bogie}.{e.module}.{e.name}"] = (est, float(e.reference), bool(e.identifiable))
    return out, got[1].get("sample_index")


def machine() -> str:
    """CPU model, cores and load average of this machine (for the results page)."""
    from _results import cpu_model  # a sibling module in tools/

    model = cpu_model()
    try:
        load = "load %.1f" % os.getloadavg()[0]
    except OSError:
        load = "load unknown"
    return f"{model}, {os.cpu_count()} cores, {load}, Python {platform.python_version()}"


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
    stale = sorted(p.name for p in Path(state_dir).glob(".checkpoint.npz.*.tmp"))
    assert len(stale) <= 1, f"temporary checkpoint files pile up: {stale}"  # the cut's own may stay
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
    failpoint_kills: list = field(default_factory=list)  # {point, n, killed_there, restored_sample_index}
    final_sample_index: list = field(default_factory=list)  # [uninterrupted, cut]: where estimates are compared
    estimates_compared: int = 0  # identifiable, finite, nominal != 0: the 1 % criterion
    worst_diff_pct_of_nominal: float = float("nan")
    worst_estimate: str = ""
    all_estimates_compared: int = 0  # with a nominal, identifiable or not
    all_worst_diff_pct_of_nominal: float = float("nan")
    zero_nominal_compared: int = 0  # difference combinations (nominal 0): no % of nominal, absolute
    zero_nominal_max_abs_diff: float = 0.0
    alarm_events_uninterrupted: int = 0
    alarm_events_depot: int = 0
    alarm_events_match: bool = False
    depot_duplicates: int = 0
    wall_s: float = 0.0
    machine: str = ""
    recording_s: float = 0.0
    ok: bool = False
    problems: list = field(default_factory=list)


def _daemon(name, cfg, rec, state, port, router_port, logs, speed, failpoint: str | None = None) -> Proc:
    argv = [LOCOMON_EDGE, "--log-level", "INFO", "run", "--config", str(cfg), "--replay", str(rec),
            "--speed", str(speed), "--state-dir", str(state), "--zenoh-listen", tcp(port)]
    if router_port is not None:
        argv += ["--zenoh-connect", tcp(router_port)]
    env = {"NOTIFY_SOCKET": "", "WATCHDOG_USEC": "", "LOCOMON_FAILPOINT": failpoint or ""}
    return Proc(name, argv, logs, env=env)


def plan_runs(rng: random.Random, kills: int, points: tuple[str, ...]) -> list:
    """The order of the killed runs: ("cut",) for a random cut, ("failpoint", name) for a run
    that kills itself at a failpoint. Outbox points first, back to back: the first is killed in
    the first commit of alarm events, the next restarts before them, raises them again and is
    killed in that commit; checkpoint points at seeded places among the cuts after them."""
    head = [("failpoint", p) for p in points if p.startswith("outbox.")]
    ck = [("failpoint", p) for p in points if not p.startswith("outbox.")]
    plan: list = [("cut",)] * kills
    for fp in ck:  # in the first two thirds: a checkpoint failpoint lands up to a few writes later
        plan.insert(rng.randint(0, (2 * len(plan)) // 3), fp)
    return head + plan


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
               run_timeout_s: float = 600.0, failpoints: tuple[str, ...] | None = None) -> Report:
    """See the module docstring. ``workdir`` receives configs, state dirs, logs and the depot db.
    ``failpoints``: the points to kill at once each (None: all of ``POINTS``; () none)."""
    from locomon_edge.shell.failpoints import POINTS, parse

    failpoints = POINTS if failpoints is None else tuple(failpoints)
    for fp in failpoints:
        parse(fp)  # a ValueError naming an unknown point, before anything runs
    t0 = time.monotonic()
    recording = Path(recording).resolve()
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    logs = workdir / "logs"
    logs.mkdir(exist_ok=True)
    cfg = config_with_checkpoint_interval(Path(config_dir or ROOT / "config"), workdir / "config", checkpoint_interval_s)
    rep = Report(str(recording), seed, speed, kills, machine=machine())
    from locomon_edge.frames import read_frames

    ts = read_frames(recording).timestamp
    length_s = float(ts.max() - ts.min())
    rep.recording_s = length_s

    # the uninterrupted run
    ref_state = workdir / "state-uninterrupted"
    d = _daemon("uninterrupted", cfg, recording, ref_state, free_port(), None, logs, speed)
    try:
        rc = d.wait(run_timeout_s)
    finally:
        d.stop()
    if rc != 0:
        raise RuntimeError(f"uninterrupted run failed (rc {rc}):\n{d.tail()}")
    ref_est, ref_final = final_estimates(cfg, ref_state)
    ref_alarms = outbox_alarm_events(ref_state / "outbox.sqlite")
    from locomon_edge.config import load_config

    fs_hz = float(load_config(cfg).can.sample_rate_hz)
    first_index = None if ref_final is None else ref_final - int(round(length_s * fs_hz))

    def sample_s(index):  # a checkpoint's sample index as seconds of the recording
        return 0.0 if index is None or first_index is None else (index - first_index) / fs_hz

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
        plan = plan_runs(rng, kills, failpoints)
        n_cuts = sum(1 for step in plan if step[0] == "cut")
        for k, step in enumerate(plan):
            if step[0] == "failpoint":
                point = step[1]
                # checkpoints every checkpoint_interval_s of wall time from the start; outbox commits
                # of records: the first is the first alarm events' (the outbox points run first)
                n_writes = max(1, int(length_s / (checkpoint_interval_s * speed)))  # a run writes at least these
                n = 1 if point.startswith("outbox.") else \
                    min(n_writes, int(last_cut / (checkpoint_interval_s * speed)) + rng.randint(1, 2))
                p = _daemon(f"run{k}", cfg, recording, state, free_port(), rport, logs, speed, f"{point}:{n}")
                procs.append(p)
                t_ready = _wait_ready(p, run_timeout_s)
                try:
                    rc = p.wait(run_timeout_s)
                except Exception:  # noqa: BLE001 - subprocess.TimeoutExpired: a failure, reported
                    rc = None
                    p.kill()
                killed_there = rc == -9
                if not killed_there:
                    rep.problems.append(f"run{k}: failpoint {point}:{n} not reached (rc {rc})")
                rep.kills += 1
                info = check_state(cfg, state, seen)
                # where it died, at least: the checkpoint a restart finds (wall time is no measure of
                # sample time on a loaded machine)
                died_s = sample_s(info["checkpoint_sample_index"])
                rep.failpoint_kills.append({"point": point, "n": n, "killed_there": killed_there,
                                            "checkpoint_s": round(died_s, 2),
                                            "restored_sample_index": info["checkpoint_sample_index"]})
                rep.restored_sample_index.append(info["checkpoint_sample_index"])
                last_cut = max(last_cut, died_s)
                continue
            left = sum(1 for st in plan[k:] if st[0] == "cut")
            lo = last_cut + min_gap_s
            if lo >= length_s - 0.5:  # a failure; the failpoint runs still to come still run
                rep.problems.append(f"cut {n_cuts - left + 1} of {n_cuts} does not fit in {length_s:.1f} s "
                                    f"at {min_gap_s} s after the last")
                continue
            cut_s = rng.uniform(lo, min(length_s - 0.5, lo + (length_s - lo) / max(1, left)))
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
        cut_est, cut_final = final_estimates(cfg, state)
        rep.final_sample_index = [ref_final, cut_final]
        if ref_final is None or ref_final != cut_final:
            rep.problems.append(f"final samples differ: uninterrupted {ref_final}, cut {cut_final}")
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

    worst, worst_key, n, worst_all, n_all = 0.0, "", 0, 0.0, 0
    for key, (est_u, nominal, ident) in ref_est.items():
        est_k = cut_est.get(key, (np.nan, nominal, ident))[0]
        if np.isfinite(est_u) and not nominal:
            rep.zero_nominal_compared += 1
            d = abs(est_k - est_u) if np.isfinite(est_k) else np.inf
            rep.zero_nominal_max_abs_diff = max(rep.zero_nominal_max_abs_diff, float(d))
            continue
        if not (np.isfinite(est_u) and nominal):
            continue
        diff = abs(est_k - est_u) / abs(nominal) * 100.0 if np.isfinite(est_k) else np.inf
        n_all += 1
        worst_all = max(worst_all, diff)
        if not ident:
            continue
        n += 1
        if diff >= worst:
            worst, worst_key = diff, key
    rep.estimates_compared = n
    rep.worst_diff_pct_of_nominal = worst
    rep.worst_estimate = worst_key
    rep.all_estimates_compared = n_all
    rep.all_worst_diff_pct_of_nominal = worst_all
    if worst > 1.0:
        rep.problems.append(f"{worst_key} differs by {worst:.3g} % of nominal")
    rep.wall_s = round(time.monotonic() - t0, 1)
    rep.ok = not rep.problems and rep.alarm_events_match and rep.depot_duplicates == 0 and n > 0
    return rep


PAGE_BEGIN, PAGE_END = "<!-- power-cuts:begin -->", "<!-- power-cuts:end -->"


def summary(rep: Report) -> str:
    """One line of a round's results."""
    fps = ", ".join(f"{f['point']}:{f['n']} {'killed there' if f['killed_there'] else 'NOT REACHED'} "
                    f"(checkpoint then at {f['checkpoint_s']} s)" for f in rep.failpoint_kills) or "none"
    return (f"seed {rep.seed}: {rep.kills} kills, {len(rep.kill_sample_s)} at random moments {rep.kill_sample_s} s "
            f"of sample time and {len(rep.failpoint_kills)} at failpoints ({fps}); restored samples "
            f"{rep.restored_sample_index}; estimates compared at sample {rep.final_sample_index[-1] if rep.final_sample_index else None} "
            f"(the end, both runs): worst difference of {rep.estimates_compared} identifiable "
            f"{rep.worst_diff_pct_of_nominal:.3g} % of nominal ({rep.worst_estimate}), of all {rep.all_estimates_compared} "
            f"with a nominal {rep.all_worst_diff_pct_of_nominal:.3g} %, {rep.zero_nominal_compared} with nominal 0: max "
            f"|difference| {rep.zero_nominal_max_abs_diff:.3g}; alarm events at the depot {rep.alarm_events_depot} vs "
            f"uninterrupted {rep.alarm_events_uninterrupted}, match {rep.alarm_events_match}, duplicates "
            f"{rep.depot_duplicates}; {rep.wall_s} s; {'OK' if rep.ok else 'FAILED: ' + '; '.join(rep.problems)}")


def page_block(args, reports: list[Report]) -> str:
    """The results page's block: the command, the machine, and each round's line."""
    ok = sum(1 for r in reports if r.ok)
    total = sum(r.kills for r in reports)
    lines = [f"Command: `python tools/power_cuts.py {args.recording.name} --kills {args.kills} --seed {args.seed} "
             f"--speed {args.speed} --min-gap-s {args.min_gap_s} --checkpoint-interval-s {args.checkpoint_interval_s} "
             f"--rounds {args.rounds}` (recording {args.recording.name}, "
             f"{reports[0].recording_s:.1f} s of sample time; machine: {reports[0].machine}).", "",
             f"**{ok}/{len(reports)} rounds OK, {total} kills** "
             f"({sum(len(r.failpoint_kills) for r in reports)} at failpoints).", ""]
    lines += [f"- {summary(r)}" for r in reports]
    return "\n".join(lines)


def main(argv=None) -> int:
    from locomon_edge.shell.failpoints import POINTS

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recording", type=Path)
    ap.add_argument("--kills", type=int, default=10, help="random cuts (the failpoint kills come on top)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--speed", type=float, default=6.0, help="replay speed (x real time)")
    ap.add_argument("--min-gap-s", type=float, default=2.0, help="sample time between two cuts, at least")
    ap.add_argument("--checkpoint-interval-s", type=float, default=1.0)
    ap.add_argument("--failpoints", default=",".join(POINTS),
                    help="comma-separated failpoints to kill at, once each ('' for none; default all)")
    ap.add_argument("--workdir", type=Path, default=Path("power-cuts"))
    ap.add_argument("--run-timeout-s", type=float, default=600.0,
                    help="longest a daemon run may take (the first start compiles the kernels)")
    ap.add_argument("--rounds", type=int, default=1, help="repeat with seeds seed, seed+1, ...")
    ap.add_argument("--out", type=Path, help="write the reports as JSON")
    ap.add_argument("--page", action="store_true", help="write the results into docs/results/robustness.md")
    args = ap.parse_args(argv)
    if not args.recording.is_file():
        print(f"power_cuts: {args.recording}: no such recording", file=sys.stderr)
        return 2
    fps = tuple(p for p in args.failpoints.split(",") if p.strip())
    reports = []
    for i in range(args.rounds):
        wd = args.workdir / f"round{i}"
        if wd.exists():
            shutil.rmtree(wd)
        try:
            rep = run_trials(args.recording, wd, args.kills, args.seed + i, args.speed, args.min_gap_s,
                             args.checkpoint_interval_s, run_timeout_s=args.run_timeout_s, failpoints=fps)
        except ValueError as e:
            print(f"power_cuts: {e}", file=sys.stderr)
            return 2
        reports.append(rep)
        print(f"round {i} ({summary(rep)})", flush=True)
    total = sum(r.kills for r in reports)
    worst = max((r.worst_diff_pct_of_nominal for r in reports), default=float("nan"))
    print(f"total: {total} kills in {len(reports)} rounds, worst identifiable estimate difference {worst:.3g} % of "
          f"nominal, {sum(1 for r in reports if r.ok)}/{len(reports)} rounds OK; machine: {reports[0].machine}")
    if args.out:
        args.out.write_text(json.dumps({"rounds": [asdict(r) for r in reports], "total_kills": total,
                                        "worst_diff_pct": worst}, indent=1))
    if args.page:
        from _results import RESULTS_DIR, replace_between

        replace_between(RESULTS_DIR / "robustness.md", PAGE_BEGIN, PAGE_END, page_block(args, reports))
    return 0 if all(r.ok for r in reports) else 1


if __name__ == "__main__":
    sys.exit(main())
