"""Soak test: the daemon's processing chain fed at 1 kHz (real time) for N minutes.

    python tools/soak.py --minutes 60 [--recording REC.blf] [--json OUT.json]

A short recording (simulated here if none is given: 20 s of the fault-free scenario) is replayed
in a loop, its sample counters continued and CRCs recomputed, so the stream is one continuous run;
every 10 ms the frames of the next 10 ticks go through the same chain as ``Daemon.on_frames``
(tick assembler -> block grid -> core + sensor monitor + diagnosis; ``tools/fuzz_frames.Chain``).
Reported: resident memory (VmRSS) after the first minute and at the end (growth), and the
processing latency per 10 ms batch (p50/p99/max) in the first and the last minute (drift), plus
how often the chain fell behind real time by more than 0.5 s. Exit status 1 if RSS grew by more
than ``--max-rss-growth-mib`` (default 5) or a tick was lost (with ``--strict-realtime`` also when
it fell behind).
"""

from __future__ import annotations

import argparse
import json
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


def soak(minutes: float, recording: Path | None = None, log=print, block_ticks: int = 10) -> dict:
    from fuzz_frames import Chain

    from locomon_edge.frames import read_frames
    from locomon_edge.config import load_config

    cfg = load_config()
    if recording is None:
        tmp = Path(tempfile.mkdtemp(prefix="soak-"))
        log("simulating a 20 s recording ...")
        recording = make_recording(tmp)
    loop_src = Looper(read_frames(recording), cfg.can.sample_rate_hz)
    chain = Chain(cfg)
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
        el = time.monotonic() - t_start
        if el >= next_rss:
            rss.append((el, rss_mib()))
            if next_rss and int(next_rss) % 60 == 0:
                log(f"  {el / 60:6.1f} min: RSS {rss[-1][1]:.1f} MiB, latency p99 "
                    f"{1e3 * np.percentile(lat[max(0, n_lat - 6000):n_lat], 99):.2f} ms, behind {behind}")
            next_rss += 10.0
    rss.append((time.monotonic() - t_start, rss_mib()))
    # first and last window: a minute, or a third of a shorter run (so that they never overlap)
    win_s = min(60.0, max(period, minutes * 60.0 / 3.0))
    per_win = max(1, int(round(win_s / period)))
    lat_ms = lat[:n_lat] * 1e3
    first, last = lat_ms[:per_win], lat_ms[-per_win:]
    base = next((r for t, r in rss if t >= win_s), rss[0][1])
    h = chain.assembler.health()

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
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=5.0, help="run length (CI: 5; the docs/results/robustness.md figure: 60)")
    p.add_argument("--recording", type=Path, default=None)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--max-rss-growth-mib", type=float, default=5.0)
    p.add_argument("--strict-realtime", action="store_true",
                   help="also fail when the chain fell behind real time (off by default: a shared machine stalls it)")
    a = p.parse_args(argv)
    rep = soak(a.minutes, a.recording)
    if a.json:
        a.json.write_text(json.dumps(rep, indent=2))
    short = {k: v for k, v in rep.items() if k != "rss_series"}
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
