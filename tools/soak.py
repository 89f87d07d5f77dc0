"""Soak test: the daemon's processing chain fed at 1 kHz (real time) for N minutes.

    python tools/soak.py --minutes 60 [--recording REC.blf] [--json OUT.json]

A short recording (simulated here if none is given: 20 s of the fault-free scenario) is replayed
in a loop, its sample counters continued and CRCs recomputed, so the stream is one continuous run;
every 10 ms the frames of the next 10 ticks go through the same chain as ``Daemon.on_frames``
(tick assembler -> block grid -> core + sensor monitor + diagnosis; ``tools/fuzz_frames.Chain``).
As the daemon does, the estimates are stored in a real outbox (SQLite, in a temporary state
directory) every ``outbox.snapshot_interval_s`` of sample time, and every alarm event with them.

Reported: resident memory (VmRSS) after the first minute and at the end (growth), and the
processing latency per 10 ms batch (p50/p99/max) in the first and the last minute (drift), plus
how often the chain fell behind real time by more than 0.5 s; and per window of
``--window-minutes`` (default 5; a fifth of a shorter run): latency p50/p99/max, CPU (the
process's user + system time over the window's wall time, outbox writer thread included), RSS,
the outbox's size and record count, and the load average. Exit status 1 if RSS grew by more
than ``--max-rss-growth-mib`` (default 5) or a tick was lost (with ``--strict-realtime`` also when
it fell behind). ``--page`` writes the windows table into docs/results/robustness.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def make_recording(out: Path, seconds: float = 20.0) -> Path:
    from simulator.run import simulate, write_outputs
    from simulator.scenario import load_scenario

    from locomon_edge.config import DEFAULT_CONFIG

    scn = load_scenario(DEFAULT_CONFIG.parent / "scenarios" / "fault-free.yaml",
                        {"duration_s": seconds, "layout": "recommended"})
    write_outputs(simulate(scn, progress=False), out, progress=False)
    return out / "recording.blf"


def git_commit() -> str | None:
    import subprocess

    try:
        r = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                           text=True, timeout=10)
        return r.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


class Looper:
    """The recording's frames again and again, counters continued, CRCs recomputed."""

    def __init__(self, batch, rate_hz: float):
        from locomon_edge.frames import CRC_OFFSET

        self.batch = batch
        self.rate = rate_hz
        self.crc_offset = CRC_OFFSET
        counters = batch.data[:, 0:2].copy().view("<u2").reshape(-1).astype(np.int64)
        self.tick = counters - counters.min()  # tick of each frame within the recording
        self.n_ticks = int(self.tick.max()) + 1
        self.order = np.argsort(self.tick, kind="stable")
        self.tick_sorted = self.tick[self.order]
        self.loop = -1
        self.data = None

    def _prepare(self, loop: int) -> None:
        from locomon_edge.frames import frame_crc

        d = self.batch.data.copy()
        c = ((self.tick + loop * self.n_ticks) % 65536).astype("<u2")
        d[:, 0:2] = c.reshape(-1, 1).view(np.uint8)
        for fid in np.unique(self.batch.arbitration_id):
            m = self.batch.arbitration_id == fid
            d[m, self.crc_offset:self.crc_offset + 2] = frame_crc(d[m], int(fid)).astype("<u2").reshape(-1, 1).view(np.uint8)
        self.data = d
        self.loop = loop

    def frames(self, first_tick: int, n_ticks: int, t0: float):
        """Frames of ticks [first_tick, first_tick + n_ticks) of the endless stream."""
        from locomon_edge.frames import FrameBatch

        loop, k = divmod(first_tick, self.n_ticks)
        if loop != self.loop:
            self._prepare(loop)
        end = min(k + n_ticks, self.n_ticks)
        a, b = np.searchsorted(self.tick_sorted, [k, end])
        idx = self.order[a:b]
        src = self.batch
        ts = t0 + (loop * self.n_ticks + self.tick[idx]) / self.rate
        return FrameBatch(ts, src.channel[idx], src.arbitration_id[idx], src.is_fd[idx], src.dlc[idx],
                          self.data[idx], src.flags[idx]), end - k


class OutboxFeed:
    """The daemon's outbox traffic without the daemon: an estimate snapshot every
    ``snapshot_interval_s`` of sample time and every alarm event, into a real :class:`Outbox`."""

    def __init__(self, cfg, chain, state_dir: Path):
        from locomon_edge.shell.outbox import Outbox

        self.settings = cfg.shell.outbox
        self.path = state_dir / self.settings.file
        self.outbox = Outbox(self.path, self.settings)
        self.chain = chain
        self.rate = cfg.can.sample_rate_hz
        self.every = int(round(self.settings.snapshot_interval_s * self.rate))
        self.next_snapshot = self.every
        self.n_events = 0
        self.records = 0

    def after(self, tick: int) -> None:
        from locomon_edge import protocol

        events = self.chain.events
        while self.n_events < len(events):
            ev = events[self.n_events]
            body = ev.to_dict() if hasattr(ev, "to_dict") else {"event": repr(ev)}
            self.outbox.append(protocol.KIND_ALARM, protocol.ALARM_EVENTS,
                               {"kind": protocol.PAYLOAD_ALARM_EVENT, "event": body}, tick)
            self.n_events += 1
            self.records += 1
        if tick >= self.next_snapshot:
            ests = [protocol.estimate_dict(e) for e in self.chain.processing.estimates()]
            self.outbox.append(protocol.KIND_SNAPSHOT, protocol.ESTIMATES,
                               {"kind": protocol.PAYLOAD_SNAPSHOT, "estimates": ests, "sample_index": tick}, tick)
            self.records += 1
            self.next_snapshot += self.every

    def size_mib(self) -> float:
        return sum(f.stat().st_size for f in self.path.parent.glob(self.path.name + "*")) / 2**20

    def close(self) -> None:
        self.outbox.close()


def soak(minutes: float, recording: Path | None = None, log=print, block_ticks: int = 10,
         window_minutes: float | None = None) -> dict:
    from fuzz_frames import Chain

    from locomon_edge.frames import read_frames
    from locomon_edge.config import load_config

    cfg = load_config()
    tmp = Path(tempfile.mkdtemp(prefix="soak-"))
    if recording is None:
        log("simulating a 20 s recording ...")
        recording = make_recording(tmp)
    loop_src = Looper(read_frames(recording), cfg.can.sample_rate_hz)
    # warm-up on a throw-away chain, as the daemon warms up before READY: the kernels compile (or
    # load from the cache) before the clock starts, so neither the latency windows nor the RSS
    # baseline hold start-up
    warm = Chain(cfg)
    warm.push(loop_src.frames(0, 2000, time.time())[0])
    del warm
    chain = Chain(cfg)
    feed = OutboxFeed(cfg, chain, tmp / "state")
    win_ticks = int(round(60 * cfg.can.sample_rate_hz * (window_minutes if window_minutes else
                                                         (5.0 if minutes >= 25 else minutes / 5.0))))
    win_ticks = max(block_ticks, win_ticks - win_ticks % block_ticks)
    windows: list[dict] = []
    win_start = (0, 0, time.monotonic(), time.process_time())
    period = block_ticks / cfg.can.sample_rate_hz
    total_ticks = int(minutes * 60 * cfg.can.sample_rate_hz)
    lat = np.zeros(total_ticks // block_ticks + 2)  # preallocated: the probe must not grow itself
    n_lat = 0
    rss: list[tuple[float, float]] = []
    behind = 0
    t_start = time.monotonic()
    t_wall0 = time.time()
    tick = 0
    next_rss = 0.0
    while tick < total_ticks:
        due = t_start + (tick + block_ticks) / cfg.can.sample_rate_hz
        now = time.monotonic()
        if due > now:
            time.sleep(due - now)
        elif now - due > 0.5:
            behind += 1
        t0 = time.perf_counter()
        batch, n = loop_src.frames(tick, block_ticks, t_wall0)
        chain.push(batch)
        lat[n_lat] = time.perf_counter() - t0
        n_lat += 1
        tick += n
        feed.after(tick)
        if tick - win_start[0] >= win_ticks or tick >= total_ticks:
            windows.append(_window(win_start, tick, n_lat, lat, feed))
            win_start = (tick, n_lat, time.monotonic(), time.process_time())
        el = time.monotonic() - t_start
        if el >= next_rss:
            rss.append((el, rss_mib()))
            if next_rss and int(next_rss) % 60 == 0:
                log(f"  {el / 60:6.1f} min: RSS {rss[-1][1]:.1f} MiB, latency p99 "
                    f"{1e3 * np.percentile(lat[max(0, n_lat - 6000):n_lat], 99):.2f} ms, behind {behind}")
            next_rss += 10.0
    rss.append((time.monotonic() - t_start, rss_mib()))
    feed.close()
    # first and last window: a minute, or a third of a shorter run (so that they never overlap)
    win_s = min(60.0, max(period, minutes * 60.0 / 3.0))
    per_win = max(1, int(round(win_s / period)))
    lat_ms = lat[:n_lat] * 1e3
    first, last = lat_ms[:per_win], lat_ms[-per_win:]
    base = next((r for t, r in rss if t >= win_s), rss[0][1])
    h = chain.assembler.health()

    from _results import cpu_model  # a sibling module in tools/

    def stats(a):
        return {"p50": round(float(np.percentile(a, 50)), 3), "p99": round(float(np.percentile(a, 99)), 3),
                "max": round(float(a.max()), 3)}

    return {
        "minutes": round((time.monotonic() - t_start) / 60, 2), "ticks": tick, "batches": n_lat,
        "rss_mib_after_1_min": round(base, 1), "rss_mib_end": round(rss[-1][1], 1),
        "rss_growth_mib": round(rss[-1][1] - base, 2), "rss_series": [(round(t, 1), round(r, 1)) for t, r in rss],
        "latency_ms_first_minute": stats(first), "latency_ms_last_minute": stats(last),
        "latency_p99_drift_ms": round(float(np.percentile(last, 99) - np.percentile(first, 99)), 3),
        "latency_p50_drift_ms": round(float(np.percentile(last, 50) - np.percentile(first, 50)), 3),
        "window_s": round(win_s, 1),
        "fell_behind_0_5_s": behind, "period_ms": period * 1e3,
        "ticks_out": h["ticks_out"], "lost_ticks": sum(b["lost_ticks"] for b in h["bogies"].values()),
        "bad_frames": sum(h["bad_frames"].values()), "alarm_events": len(chain.events),
        "outbox_records": feed.records, "outbox_mib_end": round(feed.size_mib(), 3),
        # the windows after the first (which holds the start: simulation, kernel compilation)
        "cpu_pct_mean": round(float(np.mean([w["cpu_pct"] for w in (windows[1:] or windows)])), 2),
        "windows": windows,
        "machine": f"{cpu_model()}, {os.cpu_count()} cores", "commit": git_commit(),
    }


def _window(start, tick: int, n_lat: int, lat: np.ndarray, feed: OutboxFeed) -> dict:
    """One window's figures: latency of its batches, CPU over its wall time, RSS, outbox, load."""
    t0_tick, n0, wall0, cpu0 = start
    a = lat[n0:n_lat] * 1e3
    wall = max(time.monotonic() - wall0, 1e-9)
    return {"end_min": round(tick / 60000.0, 2), "batches": int(n_lat - n0),
            "latency_ms_p50": round(float(np.percentile(a, 50)), 3) if len(a) else None,
            "latency_ms_p99": round(float(np.percentile(a, 99)), 3) if len(a) else None,
            "latency_ms_max": round(float(a.max()), 3) if len(a) else None,
            "cpu_pct": round(100.0 * (time.process_time() - cpu0) / wall, 2),
            "rss_mib": round(rss_mib(), 1), "outbox_mib": round(feed.size_mib(), 3),
            "outbox_records": feed.records, "load_1min": round(os.getloadavg()[0], 2)}


def windows_table(rep: dict) -> str:
    head = ("| window end (min) | latency p50 (ms) | p99 (ms) | max (ms) | CPU (% of a core) | RSS (MiB) "
            "| outbox (MiB) | outbox records | load avg (1 min) |\n|---|---|---|---|---|---|---|---|---|")
    rows = [f"| {w['end_min']:g} | {w['latency_ms_p50']} | {w['latency_ms_p99']} | {w['latency_ms_max']} "
            f"| {w['cpu_pct']} | {w['rss_mib']} | {w['outbox_mib']} | {w['outbox_records']} | {w['load_1min']} |"
            for w in rep["windows"]]
    return "\n".join([
        f"`python tools/soak.py --minutes {rep['minutes']:g} --page` at commit {rep.get('commit')} on "
        f"{rep['machine']}: {rep['ticks']:,} ticks, "
        f"{rep['lost_ticks']} lost, {rep['bad_frames']} bad frames, {rep['alarm_events']} alarm events; RSS "
        f"{rep['rss_mib_after_1_min']} MiB after the first minute -> {rep['rss_mib_end']} MiB at the end "
        f"(growth {rep['rss_growth_mib']} MiB); mean CPU {rep['cpu_pct_mean']} % of a core (windows after the first); behind real time "
        f"> 0.5 s in {rep['fell_behind_0_5_s']} batches; outbox {rep['outbox_records']} records, "
        f"{rep['outbox_mib_end']} MiB after its close (the windows' outbox figures include its "
        f"write-ahead log, which the close checkpoints into the file).", "", head, *rows])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=5.0, help="run length (CI: 5; the docs/results/robustness.md figure: 60)")
    p.add_argument("--recording", type=Path, default=None)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--window-minutes", type=float, default=None,
                   help="length of the reported windows (default 5; a fifth of a run shorter than 25 min)")
    p.add_argument("--page", action="store_true", help="write the windows table into docs/results/robustness.md")
    p.add_argument("--max-rss-growth-mib", type=float, default=5.0)
    p.add_argument("--strict-realtime", action="store_true",
                   help="also fail when the chain fell behind real time (off by default: a shared machine stalls it)")
    a = p.parse_args(argv)
    rep = soak(a.minutes, a.recording, window_minutes=a.window_minutes)
    if a.json:
        a.json.write_text(json.dumps(rep, indent=2))
    if a.page:
        from _results import RESULTS_DIR, replace_between

        replace_between(RESULTS_DIR / "robustness.md", "<!-- soak:begin -->", "<!-- soak:end -->", windows_table(rep))
    short = {k: v for k, v in rep.items() if k not in ("rss_series", "windows")}
    print(json.dumps(short, indent=2))
    ok = rep["rss_growth_mib"] <= a.max_rss_growth_mib and rep["lost_ticks"] == 0
    ok = ok and (rep["fell_behind_0_5_s"] == 0 or not a.strict_realtime)
    f, l_ = rep["latency_ms_first_minute"], rep["latency_ms_last_minute"]
    print(f"{'PASS' if ok else 'FAIL'}: {rep['minutes']} min at 1 kHz ({rep['ticks']} ticks, {rep['lost_ticks']} lost), "
          f"RSS {rep['rss_mib_after_1_min']} -> {rep['rss_mib_end']} MiB, growth {rep['rss_growth_mib']} MiB "
          f"(limit {a.max_rss_growth_mib}); latency drift (first -> last {rep['window_s']:g} s) p50 {f['p50']} -> "
          f"{l_['p50']} ms ({rep['latency_p50_drift_ms']:+g}), p99 {f['p99']} -> {l_['p99']} ms "
          f"({rep['latency_p99_drift_ms']:+g}); behind real time > 0.5 s: {rep['fell_behind_0_5_s']} batches")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
