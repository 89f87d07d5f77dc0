"""Benchmarks: RLS against padasip and numpy, the core, analyze, the live daemon, the simulator.

    python tools/bench.py [--quick] [--json OUT] [--check BASELINE.json] [--vcan] [--page [docs/results/performance.md]]

Every figure is measured here, on this machine, in one run; speeds are ratios against a baseline
run in the same process wherever one exists, with the product's call pattern (blocks of ticks).
Times are CPU times (this thread, this process or the child process; wall time beside as
``*_wall``): the machine is shared, and wall time on a loaded 2-core box measures the other
users as much as the code. The daemon's figures are wall-clock by nature (CPU % over a wall window,
latencies), so they include whatever load the machine had (printed with the table).

* RLS (``tools/bench_rls.py``, imported): our kernel against padasip ``FilterRLS`` and a plain
  numpy RLS on the same data, and its FLOP rate against this core's single-thread matmul peak.
* The core: ``MonitoringCore.step`` on the decoded channel table (``channels.npz``) of the paper
  fault case in 200-tick blocks (analyze's block), estimates read once a simulated second;
  ``core_us_per_sample`` is the daemon's whole chain (``Processing``: core + sensor monitor +
  diagnosis every 250 ticks) per tick, also at the daemon's 10-tick replay blocks.
* ``analyze`` of the case's BLF: in a fresh interpreter with the shipped environment, timed
  around the analyze call after a warm-up on a short file (excluding start) and as the whole
  ``locomon-edge analyze`` command (including start).
* The daemon: ``locomon-edge run --config config/locomon.yaml --replay BLF --speed 1`` as a
  subprocess (with a timeout) publishing to a Zenoh subscriber in this process (loopback, no
  multicast scouting or gossip, explicit tcp/127.0.0.1 endpoints). CPU % and peak RSS from
  /proc/<pid>/stat and status over the steady window (first estimate to stop); latency from the
  daemon's health topic (``latency_ms``: a block's earliest frame's arrival to the core state that
  includes it); the alarm latency as the alarm's arrival here minus the arrival time of its
  triggering sample (``alarm.last_seen.sample_index``), that sample's wall time taken from the
  health heartbeats (sample index against wall clock, lower envelope); start times to the first
  estimate received here, with the warm numba cache and with an empty one (``_cold``).
* The daemon's frame path in this process (``daemon_path_*``): the replay's 10 ms slices through
  the tick assembler (CRC, decode, alignment), the core, the sensor monitor and the diagnosis, CPU
  ms per second of data each: where the live daemon's CPU goes; back to back, and paced at real
  time for 5 s (``daemon_path_paced_*``: the cost of each 10 ms wake-up with cold caches).
* The simulator on the paper case (``tools/simulate.py``): the whole command, CPU and wall, for the
  length simulated, and the integration alone (the simulator's own timer).
* Instruction counts (``tools/bench_callgrind.py``, valgrind's callgrind): the whole daemon per
  second of data (``daemon_instructions_per_s``) and the frame path per tick
  (``core_instructions_per_tick``), counted only between two sample indices of the replay
  (``COST_WINDOW``), never over start-up; ``pi4_core_fraction_est`` = instructions per second /
  (IPC x clock) of a Cortex-A72 (``PI4_IPC``, ``PI4_CLOCK_HZ``). Null with the reason when
  valgrind is missing.
* ``--vcan`` (optional, for CI's guest stage): in the emulated guest kernel, frames per second
  the daemon's SocketCAN receive path sustains over a bare python-can receive loop.

The recording is the paper fault case (``config/scenarios/paper-fault-case.yaml``) simulated with
the product's default sensor layout (``recommended``, so that ``config/locomon.yaml`` reads it);
``--quick`` simulates 12 s of it and runs the daemon for 10 s instead of 60 s; no figure of a run
that includes start-up is scaled to another length (``simulate_108s_s`` is then not measured, with
the reason, and ``simulate_run_s`` is). Each stage's 1-min load average (start, end) is in
``load_avg_by_stage``, printed beside the wall figures. ``--check BASELINE`` exits 1 when a *ratio*
figure (see ``RATIO_KEYS``) falls below half its baseline value or an instruction count
(``COST_KEYS``) rises more than the baseline's ``cost_tolerance`` (default 3 %) above its value;
absolute times are never checked.
"""

from __future__ import annotations

import os

_SHIPPED_ENV = dict(os.environ)  # subprocesses run with the environment as shipped (before bench_rls pins BLAS threads)

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import re  # noqa: E402
import resource  # noqa: E402
import shutil  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent

import bench_rls  # noqa: E402  (pins BLAS/numba threads to 1 in this process)
import bench_callgrind  # noqa: E402
from _results import RESULTS_DIR, replace_between  # noqa: E402
import numpy as np  # noqa: E402

PY = sys.executable
CONFIG = ROOT / "config" / "locomon.yaml"
SCENARIO = ROOT / "config" / "scenarios" / "paper-fault-case.yaml"
PAPER_CASE_S = 108.0

# figures that are ratios (machine-independent enough to check in CI); everything else is reported
RATIO_KEYS = ("rls_speedup_vs_padasip", "rls_speedup_vs_numpy", "rls_peak_fraction", "core_x_realtime",
              "analyze_x_realtime", "vcan_receive_ratio")
# instruction counts (tools/bench_callgrind.py): deterministic, so checked tightly against the baseline
COST_KEYS = ("daemon_instructions_per_s", "core_instructions_per_tick")
COST_WINDOW = (3000, 6000)  # the samples counted: 3 s of data after 3 s of warm-up (first estimates, diagnoses)
# Under valgrind the daemon runs ~4-6x slower than native on this box: replayed at real time it falls
# behind, and how far (the machine's load) changes both its per-slice wake-ups and how often its
# wall-clock timers fire in the window. Replayed at a tenth of real time it keeps up (every slice
# one timed wake-up, as live), and its heartbeat period is stretched by the same factor, so a
# second of data holds one heartbeat, as at real time.
COST_SPEED = 0.1

TARGETS = {  # key: (comparison, bound, unit)
    "rls_speedup_vs_padasip": (">=", 60, "x"),
    "rls_speedup_vs_numpy": (None, None, "x"),
    "rls_peak_fraction": (">=", 0.40, ""),
    "rls_update_one_us": ("<=", 2, "us"),
    "core_us_per_sample": (None, None, "us"),
    "core_x_realtime": (">=", 800, "x"),
    "analyze_x_realtime": (">=", 50, "x"),
    "analyze_x_realtime_with_start": (None, None, "x"),
    "daemon_cpu_pct": ("<=", 3, "%"),
    "latency_p99_ms": ("<=", 15, "ms"),
    "alarm_latency_s": ("<=", 1.5, "s"),
    "dropped_frames": ("<=", 0, ""),
    "rss_mib": ("<=", 200, "MiB"),
    "start_to_first_estimate_s": ("<=", 3, "s"),
    "start_to_first_estimate_cold_s": (None, None, "s"),
    "vcan_receive_ratio": (None, None, "x"),
    "simulate_108s_s": ("<=", 20, "s"),
    "daemon_instructions_per_s": (None, None, "instr/s"),
    "core_instructions_per_tick": (None, None, "instr/tick"),
    "pi4_core_fraction_est": ("<=", 0.10, "core"),
}

# Raspberry Pi 4 estimate: Cortex-A72 at 1.5-1.8 GHz against this x86 core (docs/results/performance.md): scalar
# numba/numpy/Python code 3-5x slower per core; the matmul peak lower still (NEON 2x64-bit FMA vs AVX-512).
PI4_SLOWDOWN = (3.0, 5.0)
# Raspberry Pi 4 from the instruction count instead: fraction of one Cortex-A72 core = I / (IPC x clock).
# Clock: 1.5 GHz, the BCM2711 B0 of the first boards (the C0 stepping of later boards runs 1.8 GHz by
# default: the fraction is then x 1/1.2). IPC: retired instructions per cycle measured with the PMU on
# a Raspberry Pi 4, 0.909 for a cache-missing loop nest and 2.056 for the same work cache-friendly
# (P. Drongowski, "Cortex-A72 tuning: Data access", http://sandsoftwaresound.net/cortex-a72-tuning-data-access/);
# the A72 decodes at most 3 instructions a cycle. Interpreter code sits toward the low end.
PI4_CLOCK_HZ = 1.5e9
PI4_IPC = (0.9, 2.0)
BLOCK_WAIT_MS = 10.0  # daemon.block_ms: a block's first frame waits this long for the block, on any CPU
PI4_SCALING = {  # how a figure scales with a slower core: "time" (x slowdown), "rate" (/ slowdown), None
    "core_us_per_sample": "time", "core_x_realtime": "rate", "analyze_x_realtime": "rate",
    "analyze_x_realtime_with_start": "rate", "daemon_cpu_pct": "time", "latency_p99_ms": "latency",
    "start_to_first_estimate_s": "time", "start_to_first_estimate_cold_s": "time", "simulate_108s_s": "time",
    "alarm_latency_s": "time",
}


# ----------------------------------------------------------------------------------------------
# helpers

def _note(msg: str) -> None:
    print(f"[bench {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


from locomon_edge.zsession import free_port  # noqa: E402


def shipped_env(**extra) -> dict:
    env = dict(_SHIPPED_ENV)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.update(extra)
    return env


def proc_cpu_s(pid: int) -> float:
    """utime + stime of a process (all threads) from /proc/<pid>/stat [s]."""
    text = Path(f"/proc/{pid}/stat").read_text()
    fields = text[text.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def proc_thread_cpu_s(pid: int) -> dict[int, float]:
    """utime + stime of each thread of a process [s], by thread id (the main thread's id is ``pid``)."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            text = (task / "stat").read_text()
        except OSError:  # the thread ended between listing and reading
            continue
        fields = text[text.rindex(")") + 2:].split()
        out[int(task.name)] = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return out


def proc_rss_parts_mib(pid: int) -> dict[str, float]:
    """Resident memory now by kind (VmRSS, RssAnon, RssFile, RssShmem of /proc/<pid>/status) [MiB]:
    anonymous memory is the process's own; file pages (libraries) are clean and the kernel can drop them."""
    keys = {"VmRSS:": "rss_now_mib", "RssAnon:": "rss_anon_mib", "RssFile:": "rss_file_mib", "RssShmem:": "rss_shmem_mib"}
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        k = line.split(None, 1)[0] if line else ""
        if k in keys:
            out[keys[k]] = int(line.split()[1]) / 1024.0
    return out


def proc_hwm_mib(pid: int) -> float:
    """Peak resident set size (VmHWM) from /proc/<pid>/status [MiB]."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def machine() -> dict:
    info = {"python": platform.python_version(), "cores": os.cpu_count()}
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            k, _, v = line.partition(":")
            if k.strip() == "Model name":
                info["cpu"] = v.strip()
            elif k.strip() == "CPU(s)":
                info["cores"] = int(v.strip())
    except (OSError, subprocess.SubprocessError, ValueError):
        pass
    flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    info["simd"] = "avx512f" if " avx512f" in flags else ("avx2" if " avx2" in flags else "?")
    try:
        info["load_avg_start"] = round(os.getloadavg()[0], 2)
    except OSError:
        pass
    return info


# ----------------------------------------------------------------------------------------------
# the recording

def make_recording(work: Path, duration_s: float | None) -> dict:
    """Simulate the paper fault case with the default (recommended) layout into work/rec; time it."""
    text = SCENARIO.read_text()
    text = re.sub(r"^config:.*$", f"config: {CONFIG}", text, flags=re.M)
    text = re.sub(r"^layout:.*$", "layout: recommended", text, flags=re.M)
    scn = work / "paper-fault-case-recommended.yaml"
    scn.write_text(text)
    out = work / "rec"
    cmd = [PY, str(ROOT / "tools" / "simulate.py"), str(scn), "--out", str(out), "--no-progress"]
    if duration_s:
        cmd += ["--duration-s", str(duration_s)]
    t0 = time.perf_counter()
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.run(cmd, env=shipped_env(), capture_output=True, text=True, timeout=900)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    if proc.returncode != 0:
        raise RuntimeError(f"simulate failed: {proc.stderr[-2000:]}")
    (out / "truth.npz").unlink(missing_ok=True)  # ~300 MB, not needed here
    dur = duration_s or PAPER_CASE_S
    res = {"recording": str(out / "recording.blf"), "table": str(out / "channels.npz"), "duration_s": dur,
           "simulate_stdout": proc.stdout.strip().splitlines()[-1:]}
    res.update(simulate_figures(dur, cpu, wall, proc.stdout))
    return res


def simulate_figures(duration_s: float, cpu_s: float, wall_s: float, stdout: str) -> dict:
    """The simulator's figures from one run of ``duration_s`` of data: the whole command (start-up
    included) as measured, CPU and wall; ``simulate_108s_s`` only when the run *is* the 108 s case
    (a shorter run's whole-command time is never scaled up: its start-up would be multiplied with
    it); the integration alone from the simulator's own timer (wall, start-up excluded)."""
    out = {"simulate_run_s": cpu_s, "simulate_run_wall_s": wall_s, "simulate_run_duration_s": duration_s}
    if abs(duration_s - PAPER_CASE_S) < 1e-9:
        out["simulate_108s_s"], out["simulate_108s_wall_s"] = cpu_s, wall_s
    m = re.search(r"integration ([0-9.]+) s", stdout)
    if m and float(m.group(1)) > 0:
        out["simulate_integration_wall_s"] = float(m.group(1))
        out["simulate_integration_x_realtime_wall"] = duration_s / float(m.group(1))
    return out


# ----------------------------------------------------------------------------------------------
# the core in this process

def bench_core(table: Path, quick: bool) -> dict:
    from locomon_edge.analyze import table_blocks
    from locomon_edge.config import load_config
    from locomon_edge.core import MonitoringCore
    from locomon_edge.pipeline.processing import Processing

    cfg = load_config(CONFIG)
    fs = float(cfg.can.sample_rate_hz)

    def blocks(size):
        n, gen = table_blocks(table, cfg.vehicle, fs, size)
        return n, list(gen)

    n, b200 = blocks(200)
    warm = MonitoringCore(cfg)  # compile / load kernels outside the timing
    warm.step(b200[0])
    warm.estimates()
    best, best_wall, best_est = math.inf, math.inf, math.inf
    for _ in range(2):
        core = MonitoringCore(cfg)
        t0, w0 = time.process_time(), time.perf_counter()
        since, t_est, n_est = 0, 0.0, 0
        for blk in b200:
            core.step(blk)
            since += len(blk)
            if since >= fs:
                since = 0
                te = time.process_time()
                core.estimates()
                t_est += time.process_time() - te
                n_est += 1
        best = min(best, time.process_time() - t0)
        best_wall = min(best_wall, time.perf_counter() - w0)
        best_est = min(best_est, t_est / max(n_est, 1))
    out = {"core_x_realtime": n / fs / best, "core_x_realtime_wall": n / fs / best_wall,
           "core_s_per_paper_case": best * PAPER_CASE_S * fs / n}
    # step only (no estimate reads)
    core = MonitoringCore(cfg)
    t0 = time.process_time()
    for blk in b200:
        core.step(blk)
    out["core_step_only_x_realtime"] = n / fs / (time.process_time() - t0)
    out["core_estimates_ms"] = best_est * 1e3  # one call after a second of steps, as in the timed loop

    def chain(blks):
        p = Processing(cfg)
        ticks = sum(len(b) for b in blks)
        t0 = time.process_time()
        t_diag = 0.0
        for blk in blks:
            p.step(blk)
            if p.due():
                td = time.process_time()
                p.diagnose()
                t_diag += time.process_time() - td
        total = time.process_time() - t0
        return total / ticks * 1e6, t_diag / ticks * 1e6

    warm_p = Processing(cfg)
    warm_p.step(b200[0])
    warm_p.diagnose()
    out["core_us_per_sample"], out["core_us_per_sample_of_which_diagnosis"] = chain(b200)
    _, b10 = blocks(10)
    if quick:
        b10 = b10[: len(b10) // 2]
    out["core_us_per_sample_10tick_blocks"], _ = chain(b10)
    return out


class _TimedAssembler:
    """A tick assembler whose ``push`` adds its thread CPU time to ``t["assembler"]``."""

    def __init__(self, asm, t: dict, clock):
        self.asm, self.t, self.clock = asm, t, clock

    def push(self, batch, expected_bogie=-1, arrival=None):
        t0 = self.clock()
        blocks = self.asm.push(batch, expected_bogie, arrival)
        self.t["assembler"] += self.clock() - t0
        return blocks

    def flush(self):
        return self.asm.flush()

    @property
    def pushed_head(self):
        return self.asm.pushed_head

    @property
    def head_index(self):
        return self.asm.head_index


class _TimedProcessing:
    """Processing with its stages timed apart (thread CPU time into ``t``): the core's step, the
    sensor monitor, the diagnosis. The step is Processing.step without the sensor-fault masking and
    roll-back (no sensor fault in the benchmark's recording)."""

    def __init__(self, proc, t: dict, clock):
        self.proc, self.t, self.clock = proc, t, clock
        self.config, self.interval = proc.config, proc.interval
        self.ticks = 0

    @property
    def sample_index(self) -> int:
        return self.proc.sample_index

    def step(self, blk) -> None:
        proc, clock = self.proc, self.clock
        t0 = clock()
        proc.core.step(blk)
        t1 = clock()
        if proc.sensors is not None:
            proc.report = proc.sensors.process(blk)
        proc.sample_index = int(blk.sample_index[-1])
        proc.invalidate()
        t2 = clock()
        self.t["core"] += t1 - t0
        self.t["sensor_monitor"] += t2 - t1
        self.ticks += len(blk)

    def due(self) -> bool:
        return self.proc.due()

    def diagnose(self, utc=None) -> list:
        t0 = self.clock()
        events = self.proc.diagnose(utc=utc)
        self.t["diagnosis"] += self.clock() - t0
        return events


def bench_daemon_path(blf: Path, slice_s: float = 0.01, paced_slices: int = 500) -> dict:
    """The daemon's per-frame path in this process, in the replay's 10 ms slices: CPU ms per second
    of data in the tick assembler (CRC, decode, alignment), the core, the sensor monitor and the
    diagnosis: where the live daemon's CPU goes (its asyncio, Zenoh and outbox work excluded).

    Twice: back to back (``daemon_path_*``), and paced (``daemon_path_paced_*``, the first
    ``paced_slices`` slices, each started ``slice_s`` after the one before, as the live daemon does):
    on this shared VM the same work costs several times as much CPU when the process has been off the
    CPU for 10 ms (caches and predictors cold), which is most of the gap between the back-to-back sum
    and ``daemon_cpu_pct``."""
    from locomon_edge.frames import iter_frame_batches
    from locomon_edge.config import load_config
    from locomon_edge.pipeline import FramePipeline, build, expected_bogie

    cfg = load_config(CONFIG)
    slices = []
    for batch in iter_frame_batches(blf, 512):
        edges = np.searchsorted(batch.timestamp, np.arange(batch.timestamp[0], batch.timestamp[-1] + slice_s, slice_s),
                                side="right")
        start = 0
        for end in list(edges) + [len(batch)]:
            if end > start:
                slices.append(batch.take(slice(start, end)))
                start = end
    warm = build.assembler(cfg)
    warm.warm_up()
    bus_to_bogie = build.bus_to_bogie(cfg.vehicle)

    def run(parts, pace_s: float):
        t = {"assembler": 0.0, "core": 0.0, "sensor_monitor": 0.0, "diagnosis": 0.0}
        clock = time.thread_time
        proc = _TimedProcessing(build.processing(cfg), t, clock)
        asm = _TimedAssembler(build.assembler(cfg), t, clock)
        pipe = FramePipeline(proc, asm, build.grid(cfg))
        due = time.perf_counter()
        for part in parts:
            if pace_s:
                due += pace_s
                wait = due - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
            pipe.push(part, expected_bogie(part.channel, bus_to_bogie))
        return t, proc.ticks / float(cfg.can.sample_rate_hz)

    t, seconds = run(slices, 0.0)
    out = {f"daemon_path_{k}_ms_per_s": v / seconds * 1e3 for k, v in t.items()}
    out["daemon_path_total_cpu_pct"] = sum(t.values()) / seconds * 100.0
    out["daemon_path_block_ticks_mean"] = seconds * float(cfg.can.sample_rate_hz) / max(1, len(slices))
    if paced_slices:
        t, seconds = run(slices[:paced_slices], slice_s)
        out.update({f"daemon_path_paced_{k}_ms_per_s": v / seconds * 1e3 for k, v in t.items()})
        out["daemon_path_paced_total_cpu_pct"] = sum(t.values()) / seconds * 100.0
        out["daemon_path_paced_seconds"] = seconds
    return out


# ----------------------------------------------------------------------------------------------
# analyze in a fresh interpreter (shipped environment)

_ANALYZE_DRIVER = r"""
import json, sys, time
from pathlib import Path
from locomon_edge.config import load_config
from locomon_edge.analyze import analyze
cfg = load_config(sys.argv[1])
analyze(Path(sys.argv[3]), cfg, progress=False)      # warm-up (numba cache, imports) on a short file
t0, w0 = time.process_time(), time.perf_counter()
report, _, _ = analyze(Path(sys.argv[2]), cfg, progress=False)
print(json.dumps({"cpu_s": time.process_time() - t0, "wall_s": time.perf_counter() - w0,
                  "duration_s": report["duration_s"]}))
"""


def short_blf(src: Path, dst: Path, seconds: float) -> Path:
    """The first ``seconds`` of a CAN log, as BLF (analyze's warm-up input)."""
    from locomon_edge.frames import FrameBatch, iter_frame_batches, write_frames

    parts, t0 = [], None
    for batch in iter_frame_batches(src, 4096):
        if t0 is None:
            t0 = float(batch.timestamp[0])
        keep = batch.timestamp < t0 + seconds
        parts.append(batch.take(np.flatnonzero(keep)))
        if not keep.all():
            break
    write_frames(dst, FrameBatch.concat(parts))
    return dst


def bench_analyze(blf: Path, duration_s: float, work: Path) -> dict:
    short = short_blf(blf, work / "short.blf", 2.0)
    proc = subprocess.run([PY, "-c", _ANALYZE_DRIVER, str(CONFIG), str(blf), str(short)], env=shipped_env(),
                          capture_output=True, text=True, timeout=1200)
    if proc.returncode != 0:
        raise RuntimeError(f"analyze driver failed: {proc.stderr[-2000:]}")
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    t0 = time.perf_counter()
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cli = subprocess.run([PY, "-m", "locomon_edge.cli", "analyze", str(blf), "--config", str(CONFIG), "--report",
                          str(work / "report.json"), "--no-progress"], env=shipped_env(), capture_output=True,
                         text=True, timeout=1200)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    if cli.returncode != 0:
        raise RuntimeError(f"locomon-edge analyze failed: {cli.stderr[-2000:]}")
    return {"analyze_x_realtime": got["duration_s"] / got["cpu_s"], "analyze_x_realtime_wall": got["duration_s"] / got["wall_s"],
            "analyze_x_realtime_with_start": got["duration_s"] / cpu, "analyze_x_realtime_with_start_wall": got["duration_s"] / wall,
            "analyze_cli_wall_s": wall, "analyze_cli_cpu_s": cpu}


# ----------------------------------------------------------------------------------------------
# the live daemon

class Subscriber:
    """Zenoh session listening on tcp/127.0.0.1:PORT; keeps (arrival time, key, payload) of locomon/**."""

    def __init__(self):
        import zenoh

        from locomon_edge.shell.zenoh_link import loopback_config

        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.session = zenoh.open(loopback_config(listen=[self.endpoint]))
        self.lock = threading.Lock()
        self.samples: list[tuple[float, float, str, dict]] = []  # (monotonic, wall, key, body)
        self.sub = self.session.declare_subscriber("locomon/**", self._on)

    def _on(self, sample) -> None:
        t_mono, t_wall = time.monotonic(), time.time()
        try:
            body = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self.lock:
            self.samples.append((t_mono, t_wall, str(sample.key_expr), body))

    def clear(self) -> None:
        with self.lock:
            self.samples = []

    def snapshot(self):
        with self.lock:
            return list(self.samples)

    def first(self, part: str):
        for s in self.snapshot():
            if part in s[2]:
                return s
        return None

    def close(self) -> None:
        try:
            self.sub.undeclare()
        finally:
            self.session.close()


def _daemon_cmd(blf: Path, sub: Subscriber, state: Path) -> list[str]:
    return [PY, "-m", "locomon_edge.cli", "--log-level", "WARNING", "run", "--config", str(CONFIG), "--replay",
            str(blf), "--speed", "1", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--zenoh-connect",
            sub.endpoint, "--state-dir", str(state), "--fresh"]


def _stop(proc: subprocess.Popen, timeout: float = 60.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    return proc.returncode


def start_to_first_estimate(blf: Path, sub: Subscriber, work: Path, cold: bool) -> tuple[float, float]:
    """(wall, CPU) seconds from the daemon's start to the first estimate received here; the CPU
    time (all threads) read just after, so it is an upper bound by a poll interval."""
    sub.clear()
    extra = {}
    if cold:
        cache = work / "numba-cold-cache"
        shutil.rmtree(cache, ignore_errors=True)
        cache.mkdir()
        extra["NUMBA_CACHE_DIR"] = str(cache)
    state = work / ("state-cold" if cold else "state-warm")
    shutil.rmtree(state, ignore_errors=True)
    t0 = time.monotonic()
    proc = subprocess.Popen(_daemon_cmd(blf, sub, state), env=shipped_env(**extra), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    try:
        deadline = t0 + 300
        while time.monotonic() < deadline and proc.poll() is None:
            got = sub.first("/estimates/")
            if got is not None:
                return got[0] - t0, proc_cpu_s(proc.pid)
            time.sleep(0.02)
        raise RuntimeError(f"no estimate within 300 s (exit {proc.poll()}): {proc.stderr.read().decode()[-1500:]}"
                           if proc.poll() is not None else "no estimate within 300 s")
    finally:
        _stop(proc)


# The steady window runs while this many processes of the benchmark's own keep a core busy each
# (LOAD_SCRIPT: float work in one thread at nice 0, each ending itself after its time limit), so
# that the latency is measured under a load that every run has, whatever else the machine does.
LOAD_PROCS = 1
LOAD_SCRIPT = """
import sys, time
end = time.monotonic() + float(sys.argv[1])
x = 1.0
while time.monotonic() < end:
    for _ in range(100000):
        x = x * 1.0000001 + 1e-9
"""
UNIT_FILE = ROOT / "systemd" / "locomon-edge.service"


def unit_nice(unit: Path = UNIT_FILE) -> int:
    """The daemon's ``Nice=`` in the shipped systemd unit (0 when it sets none): the benchmark runs
    the daemon at the priority it has on the vehicle."""
    m = re.search(r"^Nice=(-?[0-9]+)\s*$", unit.read_text(), flags=re.M)
    return int(m.group(1)) if m else 0


class BusyLoad:
    """``procs`` busy processes (LOAD_SCRIPT) from :meth:`start` to :meth:`stop` (each ending itself
    after ``limit_s`` at the latest); :meth:`cpu_share` the cores they used meanwhile."""

    def __init__(self, procs: int, limit_s: float):
        self.procs, self.limit_s = procs, limit_s
        self.children: list[subprocess.Popen] = []

    def start(self) -> None:
        for _ in range(self.procs):
            self.children.append(subprocess.Popen([PY, "-c", LOAD_SCRIPT, str(self.limit_s)],
                                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        self.t0 = time.monotonic()
        self.cpu0 = sum(proc_cpu_s(c.pid) for c in self.children if c.poll() is None)

    def cpu_share(self) -> float:
        """Cores the load has used since it started (its processes' CPU s / wall s)."""
        cpu = sum(proc_cpu_s(c.pid) for c in self.children if c.poll() is None)
        return (cpu - self.cpu0) / max(time.monotonic() - self.t0, 1e-9)

    def stop(self) -> None:
        for c in self.children:
            if c.poll() is None:
                c.kill()
            c.wait(10)


def _daemon_preexec(nice: int):
    """The child's priority before exec: ``nice`` as the unit sets it (raising the priority needs
    CAP_SYS_NICE, as systemd has when it applies ``Nice=``; without it the daemon runs at 0 and
    ``daemon_nice`` says so)."""
    def apply():
        try:
            os.nice(nice)
        except OSError:
            pass
    return apply


def bench_daemon(blf: Path, run_s: float, work: Path) -> dict:
    sub = Subscriber()
    try:
        cold_wall, cold_cpu = start_to_first_estimate(blf, sub, work, cold=True)
        out = {"start_to_first_estimate_cold_s": cold_wall, "start_to_first_estimate_cold_cpu_s": cold_cpu}
        _note("daemon: cold start done")
        sub.clear()
        state = work / "state-run"
        shutil.rmtree(state, ignore_errors=True)
        t0 = time.monotonic()
        nice = unit_nice()
        proc = subprocess.Popen(_daemon_cmd(blf, sub, state), env=shipped_env(), stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, preexec_fn=_daemon_preexec(nice))
        load = BusyLoad(LOAD_PROCS, run_s + 30.0)
        try:
            first = None
            while time.monotonic() < t0 + 300 and proc.poll() is None:
                first = sub.first("/estimates/")
                if first is not None:
                    break
                time.sleep(0.02)
            if first is None:
                raise RuntimeError(f"daemon published no estimate (exit {proc.poll()}): "
                                   f"{proc.stderr.read().decode()[-1500:] if proc.poll() is not None else ''}")
            out["start_to_first_estimate_s"] = first[0] - t0
            out["start_to_first_estimate_cpu_s"] = proc_cpu_s(proc.pid)
            out["daemon_nice"] = _proc_nice(proc.pid)
            out["daemon_nice_unit"] = nice
            load.start()
            time.sleep(1.0)  # the load running before the window opens
            c0, w0, th0 = proc_cpu_s(proc.pid), time.monotonic(), proc_thread_cpu_s(proc.pid)
            end = w0 + run_s
            while time.monotonic() < end and proc.poll() is None:
                time.sleep(0.1)
            if proc.poll() is not None:
                raise RuntimeError(f"daemon exited early ({proc.returncode}): {proc.stderr.read().decode()[-1500:]}")
            c1, w1, th1 = proc_cpu_s(proc.pid), time.monotonic(), proc_thread_cpu_s(proc.pid)
            out["daemon_load_procs"] = LOAD_PROCS
            out["daemon_load_cores"] = load.cpu_share()
            out["rss_mib"] = proc_hwm_mib(proc.pid)
            out.update(proc_rss_parts_mib(proc.pid))
            out["daemon_cpu_pct"] = 100.0 * (c1 - c0) / (w1 - w0)
            # where it goes: the event-loop (main) thread against the outbox writer and Zenoh's threads
            main = th1.get(proc.pid, 0.0) - th0.get(proc.pid, 0.0)
            out["daemon_cpu_pct_main_thread"] = 100.0 * main / (w1 - w0)
            out["daemon_cpu_pct_other_threads"] = out["daemon_cpu_pct"] - out["daemon_cpu_pct_main_thread"]
            out["daemon_window_s"] = w1 - w0
        finally:
            load.stop()
            rc = _stop(proc)
        out["daemon_exit_code"] = rc
        time.sleep(0.5)  # the final health message
        samples = sub.snapshot()
        out.update(_from_messages(samples, w0))
    finally:
        sub.close()
    return out


def _proc_nice(pid: int) -> int:
    """A process's nice value from /proc/<pid>/stat."""
    text = Path(f"/proc/{pid}/stat").read_text()
    return int(text[text.rindex(")") + 2:].split()[16])


def _from_messages(samples, steady_from_mono: float) -> dict:
    health = [(tm, tw, b) for tm, tw, k, b in samples if k.endswith("/health")]
    out: dict = {"health_messages": len(health)}
    steady = [b for tm, tw, b in health if tm >= steady_from_mono and (b.get("latency_ms") or {}).get("n")]
    p99 = [b["latency_ms"]["p99"] for b in steady if b["latency_ms"]["p99"] is not None]
    mx = [b["latency_ms"]["max"] for b in steady if b["latency_ms"]["max"] is not None]
    p50 = [b["latency_ms"]["p50"] for b in steady if b["latency_ms"]["p50"] is not None]
    out["latency_windows"] = [[b.get("uptime_s"), b["latency_ms"]["p99"], b["latency_ms"]["max"], b.get("cpu_pct"),
                               b.get("loop_lag_ms")] for b in steady]  # uptime s, p99, max ms, cpu %, loop lag ms
    if p99:
        out["latency_p99_ms"] = float(np.max(p99))  # worst 1-s window's p99
        out["latency_p99_ms_median_window"] = float(np.median(p99))
        out["latency_p50_ms"] = float(np.median(p50))
        out["latency_max_ms"] = float(np.max(mx))
    if health:
        last = health[-1][2]
        asm = last.get("assembler") or {}
        lost = sum(int(v.get("lost_ticks", 0)) for v in (asm.get("bogies") or {}).values())
        bad = sum(int(v) for v in (asm.get("bad_frames") or {}).values())
        sent = int((last.get("replay") or {}).get("frames", asm.get("frames_total", 0)))
        unassembled = max(0, sent - int(asm.get("frames_total", sent)))
        out["dropped_frames"] = lost + bad + int(asm.get("late", 0)) + unassembled
        out["dropped_detail"] = {"lost_ticks": lost, "bad_frames": bad, "late": int(asm.get("late", 0)),
                                 "not_assembled": unassembled, "frames_sent": sent,
                                 "zenoh_put_errors": (last.get("zenoh") or {}).get("put_errors")}
        out["daemon_reported_cpu_pct_median"] = float(np.median([b.get("cpu_pct", np.nan) for _, _, b in health[1:-1]]
                                                                or [np.nan]))
    # wall time at which sample index s arrived ~ offset + s / fs (lower envelope over heartbeats)
    offs = [tw - b["sample_index"] / 1000.0 for tm, tw, b in health if b.get("sample_index", -1) >= 0]
    alarms = [(tw, b) for tm, tw, k, b in samples if k.endswith("/alarms/events")
              and (b.get("event") or {}).get("event") == "raised"]
    out["alarms_raised"] = len(alarms)
    if alarms and offs:
        offset = min(offs)
        lat = []
        for tw, b in alarms:
            trig = (b["event"].get("alarm") or {}).get("last_seen", {}).get("sample_index")
            if trig is not None:
                lat.append(tw - (offset + int(trig) / 1000.0))
        if lat:
            out["alarm_latency_s"] = float(max(lat))
            out["alarm_latency_s_min"] = float(min(lat))
    return out


# ----------------------------------------------------------------------------------------------
# instruction counts under callgrind (tools/bench_callgrind.py)

def cost_method(target: dict) -> dict:
    """What an instruction count depends on besides the code: compared with the baseline's by --check."""
    from importlib.metadata import PackageNotFoundError, version

    def ver(dist: str) -> str | None:
        try:
            return version(dist)
        except PackageNotFoundError:
            return None

    return {"window_samples": list(COST_WINDOW), "daemon_replay_speed": COST_SPEED,
            "numba_cpu_name": target.get("NUMBA_CPU_NAME"), "python": platform.python_version(),
            "numpy": ver("numpy"), "numba": ver("numba"), "llvmlite": ver("llvmlite"), "zenoh": ver("eclipse-zenoh")}


def cost_config(work: Path, speed: float = COST_SPEED) -> Path:
    """A copy of the shipped config directory whose heartbeat period (``daemon.health_interval_ms``)
    is stretched by 1/``speed``: replayed at ``speed``, a second of data then holds one heartbeat."""
    dst = work / "config-callgrind"
    shutil.copytree(CONFIG.parent, dst, dirs_exist_ok=True)
    cfg = dst / CONFIG.name
    text = cfg.read_text()
    pat = re.compile(r"^(\s+health_interval_ms:\s*)([0-9.]+)", re.M)
    m = pat.search(text)
    if not m:
        raise RuntimeError(f"{CONFIG} has no daemon.health_interval_ms line to stretch")
    cfg.write_text(pat.sub(lambda mm: f"{mm.group(1)}{float(mm.group(2)) / speed:.0f}", text, count=1))
    return cfg


def callgrind_env() -> tuple[dict, dict, float]:
    """(environment, numba target, seconds spent priming) for the runs under valgrind: the shipped
    environment with the hash seed pinned and numba's target set to the CPU valgrind simulates,
    with the kernels for that target compiled natively first (numba's cache is keyed by the target;
    a no-op once primed for this version of the code). RuntimeError when valgrind cannot run."""
    why = bench_callgrind.valgrind_missing()
    if why:
        raise RuntimeError(why)
    env = shipped_env(PYTHONHASHSEED="0")
    target = bench_callgrind.valgrind_target(PY, env)
    env.update(target)
    t0 = time.monotonic()
    prime = subprocess.run([PY, "-m", "locomon_edge.cli", "--log-level", "WARNING", "prime-cache", "--config",
                            str(CONFIG)], env=env, capture_output=True, text=True, timeout=900)
    if prime.returncode != 0:
        raise RuntimeError(f"prime-cache for valgrind's CPU failed: {prime.stderr[-1000:]}")
    return env, target, time.monotonic() - t0


def bench_costs(blf: Path, work: Path, repeats: int = 1) -> dict:
    """``core_instructions_per_tick`` and ``daemon_instructions_per_s`` (each the median of
    ``repeats`` runs; every run's value kept), ``pi4_core_fraction_est`` from the daemon's."""
    rate = 1000.0
    t_all = time.monotonic()
    env, target, prime_s = callgrind_env()
    out: dict = {"cost_method": cost_method(target), "cost_prime_wall_s": prime_s,
                 "cost_load_avg_start": _load_avg()}
    first, last = COST_WINDOW
    core_runs, daemon_runs = [], []
    for _ in range(repeats):
        core_runs.append(bench_callgrind.run_core(PY, env, CONFIG, blf, first, last, work, rate, timeout_s=900))
    config = cost_config(work)
    sub = Subscriber()
    try:
        for i in range(repeats):
            state = work / f"state-callgrind-{i}"
            shutil.rmtree(state, ignore_errors=True)
            argv = _daemon_cmd(blf, sub, state)[3:]  # after "python -m locomon_edge.cli"
            argv[argv.index("--config") + 1] = str(config)
            argv[argv.index("--speed") + 1] = str(COST_SPEED)
            daemon_runs.append(bench_callgrind.run_daemon(PY, env, argv, first, last, work, rate, timeout_s=900))
    finally:
        sub.close()
    core = [r["instructions_per_tick"] for r in core_runs]
    daemon = [r["instructions_per_s"] for r in daemon_runs]
    out["core_instructions_per_tick"] = float(np.median(core))
    out["daemon_instructions_per_s"] = float(np.median(daemon))
    out["core_instructions_per_tick_runs"] = core
    out["daemon_instructions_per_s_runs"] = daemon
    out["cost_spread"] = {"core": bench_callgrind.spread(core), "daemon": bench_callgrind.spread(daemon)}
    # under valgrind the daemon runs slower than the data: its wall-clock work (heartbeat, timers,
    # Zenoh keep-alives) is counted for window_wall_s, not for the window's seconds of data
    out["daemon_callgrind_window_wall_s"] = [r["window_wall_s"] for r in daemon_runs]
    out["daemon_callgrind_slowdown"] = [r["window_wall_s"] / r["seconds_of_data"] for r in daemon_runs
                                        if r.get("window_wall_s")]
    # paced, the window lasts its data time / speed; longer means the daemon fell behind the replay
    out["daemon_callgrind_kept_up"] = all(s <= 1.05 / COST_SPEED for s in out["daemon_callgrind_slowdown"])
    out["cost_seconds_of_data"] = daemon_runs[0]["seconds_of_data"]
    out["cost_run_wall_s"] = {"core": [r["wall_s"] for r in core_runs], "daemon": [r["wall_s"] for r in daemon_runs]}
    best, worst = bench_callgrind.pi4_core_fraction(out["daemon_instructions_per_s"], PI4_IPC, PI4_CLOCK_HZ)
    out["pi4_core_fraction_est"] = worst  # the low IPC: the figure a target is judged by
    out["pi4_core_fraction_est_range"] = [best, worst]
    out["pi4_ipc_range"], out["pi4_clock_hz"] = list(PI4_IPC), PI4_CLOCK_HZ
    out["cost_load_avg_end"] = _load_avg()
    out["cost_wall_s"] = time.monotonic() - t_all
    # where the instructions are (the first run of each: the parts move by less than the spread)
    out["core_instructions_per_tick_by_part"] = {k: v / core_runs[0]["ticks"] for k, v in
                                                 (core_runs[0].get("split") or {}).items()}
    out["daemon_instructions_per_s_by_part"] = {k: v / daemon_runs[0]["seconds_of_data"] for k, v in
                                                (daemon_runs[0].get("split") or {}).items()}
    return out


# ----------------------------------------------------------------------------------------------
# vcan (in the emulated guest kernel)

def bench_vcan(work: Path, quick: bool) -> dict:
    """Boot the guest (recipe: /tmp/team/vcan_recipe.md) and run ``bench_vcan_guest.py`` in it."""
    guest = ROOT / "tools" / "bench_vcan_guest.py"
    kdir = Path(os.environ.get("LOCOMON_VCAN_KERNEL_DIR", "/tmp/vk/root"))
    vmlinuz = sorted(kdir.glob("boot/vmlinuz-*"))
    vng = Path(PY).parent / "vng"
    if not guest.exists():
        raise RuntimeError("tools/bench_vcan_guest.py not present")
    if not vmlinuz or not vng.exists():
        raise RuntimeError(f"no guest kernel under {kdir} or no vng in the venv (see docs/deployment.md, vcan guest)")
    rw = work / "vcan-rw"
    rw.mkdir(parents=True, exist_ok=True)
    out_json = rw / "vcan.json"
    mods = f"modprobe -d {kdir} vcan && modprobe -d {kdir} can-raw"
    inner = (f"{mods} && ip link add dev vcan0 type vcan && ip link set vcan0 mtu 72 up && "
             f"NUMBA_CPU_NAME=generic NUMBA_CACHE_DIR={rw}/numba {PY} {guest} --out {out_json}"
             f"{' --quick' if quick else ''}")
    env = shipped_env(PATH=f"{Path(PY).parent}{os.pathsep}{_SHIPPED_ENV.get('PATH', '')}")
    cmd = [str(vng), "--run", str(vmlinuz[-1]), "--disable-kvm", "--qemu-opts=-cpu qemu64,+ssse3,+sse4.1,+sse4.2,+popcnt",
           "--append=no5lvl", "--memory", "2G", "--cpus", "2", "--rwdir", str(rw), "--exec", inner]
    proc = subprocess.run(cmd, env=env, stdin=subprocess.DEVNULL, capture_output=True, timeout=900)
    if proc.returncode != 0 or not out_json.exists():
        raise RuntimeError(f"guest run failed ({proc.returncode}): {proc.stdout.decode()[-1500:]}")
    return json.loads(out_json.read_text())


# ----------------------------------------------------------------------------------------------
# report

def _ok(key, value):
    cmp_, bound, _ = TARGETS.get(key, (None, None, ""))
    if cmp_ is None or not isinstance(value, (int, float)):
        return "report"
    good = value >= bound if cmp_ == ">=" else value <= bound
    return "yes" if good else "NO"


def _fmt(v) -> str:
    if isinstance(v, str):
        return v
    if v is None:
        return "-"
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return str(int(v))
    a = abs(v)
    if a >= 100:
        return f"{v:.0f}"
    if a >= 10:
        return f"{v:.1f}"
    if a >= 1:
        return f"{v:.2f}"
    return f"{v:.3f}"


def pi4_estimate(key, value) -> str:
    kind = PI4_SCALING.get(key)
    if kind is None or not isinstance(value, (int, float)):
        return ""
    lo, hi = PI4_SLOWDOWN
    if kind == "latency":  # the wait for the block to fill is clock time; only the rest is CPU
        wait = min(value, BLOCK_WAIT_MS)
        a, b = wait + (value - wait) * lo, wait + (value - wait) * hi
    else:
        a, b = (value * lo, value * hi) if kind == "time" else (value / hi, value / lo)
    return f"{_fmt(a)}-{_fmt(b)}"


def table(fig: dict) -> list[str]:
    rows = ["| figure | value | target | met | Raspberry Pi 4 estimate |", "|---|---|---|---|---|"]
    for key in TARGETS:
        v = fig.get(key)
        cmp_, bound, unit = TARGETS[key]
        tgt = f"{cmp_} {bound} {unit}".strip() if cmp_ else "report"
        if v is None:
            why = fig.get("not_measured", {}).get(key, "not measured")
            rows.append(f"| `{key}` | not measured: {why} | {tgt} | - | |")
            continue
        shown = f"{v:,.0f}" if unit.startswith("instr") else _fmt(v)
        pi4 = pi4_estimate(key, v)
        if key == "pi4_core_fraction_est" and fig.get("pi4_core_fraction_est_range"):
            lo, hi = fig["pi4_core_fraction_est_range"]
            pi4 = f"{_fmt(lo)}-{_fmt(hi)} (IPC {PI4_IPC[1]}-{PI4_IPC[0]} at {PI4_CLOCK_HZ / 1e9:.1f} GHz)"
        rows.append(f"| `{key}` | {shown} {unit} | {tgt} | {_ok(key, v)} | {pi4} |")
    return rows


def details(fig: dict) -> list[str]:
    """Generated lines under the table: RLS block sweep, the daemon's CPU by stage, latencies."""
    out = []
    sw = fig.get("rls_block_sweep")
    if sw:
        out.append("RLS, n = 22, theta read every 250 ticks, by block size: " + ", ".join(
            f"{r['block_ticks']} ticks {r['ns_per_update']:.0f} ns/update ({r['peak_fraction']:.2f} of peak)" for r in sw)
            + f"; solved after every 100-tick block: {fig.get('rls_peak_fraction_read_every_block', float('nan')):.2f}"
            + f" of peak; peak {fig.get('rls_peak_gflops', float('nan')):.1f} GFLOP/s.")
    if "daemon_path_total_cpu_pct" in fig:
        out.append("The daemon's frame path in 10 ms replay slices "
                   f"({fig['daemon_path_block_ticks_mean']:.1f} ticks a block), CPU ms per second of data: "
                   f"tick assembler (CRC, decode, alignment) {fig['daemon_path_assembler_ms_per_s']:.1f}, core "
                   f"{fig['daemon_path_core_ms_per_s']:.1f}, sensor monitor {fig['daemon_path_sensor_monitor_ms_per_s']:.1f}, "
                   f"diagnosis {fig['daemon_path_diagnosis_ms_per_s']:.1f}: {fig['daemon_path_total_cpu_pct']:.1f} % of a "
                   f"core before asyncio, Zenoh and the outbox, back to back"
                   + (f"; paced at real time (each slice 10 ms after the last, as in the daemon; first "
                      f"{fig['daemon_path_paced_seconds']:.0f} s): assembler {fig['daemon_path_paced_assembler_ms_per_s']:.1f}, "
                      f"core {fig['daemon_path_paced_core_ms_per_s']:.1f}, sensor monitor "
                      f"{fig['daemon_path_paced_sensor_monitor_ms_per_s']:.1f}, diagnosis "
                      f"{fig['daemon_path_paced_diagnosis_ms_per_s']:.1f}: {fig['daemon_path_paced_total_cpu_pct']:.1f} % "
                      "(the same work after 10 ms off the CPU, caches cold on this shared VM)"
                      if "daemon_path_paced_total_cpu_pct" in fig else "") + ".")
    if "daemon_load_procs" in fig:
        nice = fig.get("daemon_nice")
        why = "" if nice == fig.get("daemon_nice_unit") else f" (the unit's {fig.get('daemon_nice_unit')} was refused)"
        out.append(f"The daemon's steady window ran beside {fig['daemon_load_procs']} busy process(es) of the "
                   f"benchmark's own at nice 0 (they used {fig['daemon_load_cores']:.2f} cores), the daemon at nice "
                   f"{nice}, the systemd unit's `Nice=`{why}.")
    if "daemon_cpu_pct_main_thread" in fig:
        out.append(f"Live daemon CPU by thread: event-loop (main) thread {fig['daemon_cpu_pct_main_thread']:.1f} %, "
                   f"other threads (outbox writer, Zenoh) {fig['daemon_cpu_pct_other_threads']:.1f} % of a core.")
    if "rss_anon_mib" in fig:
        out.append(f"Daemon memory at the end of the run: resident {fig['rss_now_mib']:.0f} MiB, of which anonymous "
                   f"(its own heap, arrays, numba's compiled code) {fig['rss_anon_mib']:.0f} MiB, file pages (libraries, "
                   f"clean, droppable by the kernel) {fig['rss_file_mib']:.0f} MiB; peak resident (`rss_mib`) "
                   f"{fig['rss_mib']:.0f} MiB.")
    if "core_step_only_x_realtime" in fig:
        out.append(f"Core: step only {fig['core_step_only_x_realtime']:.0f}x real time, one estimates() after a second of steps "
                   f"{fig['core_estimates_ms']:.2f} ms; whole chain {fig['core_us_per_sample']:.1f} us a tick in 200-tick "
                   f"blocks, of which diagnosis {fig.get('core_us_per_sample_of_which_diagnosis', float('nan')):.1f}; "
                   f"{fig['core_us_per_sample_10tick_blocks']:.1f} us a tick in 10-tick blocks.")
    if "latency_p99_ms_median_window" in fig:
        out.append(f"Latency (frame arrival to the core state including it, daemon health): median 1-s window p99 "
                   f"{fig['latency_p99_ms_median_window']:.1f} ms, worst window p99 {fig['latency_p99_ms']:.1f} ms, "
                   f"p50 {fig['latency_p50_ms']:.1f} ms, max {fig['latency_max_ms']:.0f} ms; "
                   f"{fig.get('alarms_raised', 0)} alarms raised in the run.")
    if "vcan_bare_frames_per_s" in fig:
        out.append(f"vcan (emulated guest, {fig.get('vcan_guest_cpus')} vCPUs under TCG, canplayer feeding "
                   f"{fig['vcan_frames_sent']} FD frames as fast as it can): daemon receive path "
                   f"{fig['vcan_daemon_frames_per_s']:.0f} frames/s ({fig['vcan_daemon_frames_received']} received), bare "
                   f"python-can recv() loop {fig['vcan_bare_frames_per_s']:.0f} frames/s "
                   f"({fig['vcan_bare_frames_received']} received; the rest lost in its socket queue); a receiver that "
                   f"keeps up with the sender is sender-bound, so the ratio is a lower bound.")
    if "daemon_instructions_per_s" in fig:
        out.append(cost_line(fig))
    walls = wall_beside_cpu(fig)
    if walls:
        out.append(walls)
    return out


def _runs(values, fmt="{:,.0f}") -> str:
    return ", ".join(fmt.format(v) for v in values or [])


def cost_line(fig: dict) -> str:
    """The instruction counts, how they were cut and how much they varied, and the Pi 4 fraction."""
    m = fig.get("cost_method") or {}
    w = m.get("window_samples") or list(COST_WINDOW)
    sp = fig.get("cost_spread") or {}
    slow = fig.get("daemon_callgrind_slowdown") or []
    lo, hi = fig.get("pi4_core_fraction_est_range") or (float("nan"), float("nan"))

    def pct(x):
        return "-" if x is None else f"{100 * x:.2f} %"

    return (f"Instruction counts (valgrind callgrind; instrumentation on only from sample {w[0]} to {w[1]}: "
            f"{fig.get('cost_seconds_of_data', float('nan')):.0f} s of data after the start-up and first estimates; numba "
            f"kernels compiled for valgrind's CPU `{m.get('numba_cpu_name')}`; Python {m.get('python')}, numpy "
            f"{m.get('numpy')}, numba {m.get('numba')}): the whole daemon (replay, frame path, diagnosis, Zenoh puts to a "
            f"subscriber, outbox, asyncio) {fig['daemon_instructions_per_s']:,.0f} instructions per second of data "
            f"(runs {_runs(fig.get('daemon_instructions_per_s_runs'))}; spread {pct(sp.get('daemon'))}; replayed at "
            f"{m.get('daemon_replay_speed', COST_SPEED)}x real time with the heartbeat period stretched as much, so that a "
            f"second of data holds one heartbeat as live; the window took {_runs(slow, '{:.1f}')} times its data time: "
            f"{'kept up' if fig.get('daemon_callgrind_kept_up') else 'FELL BEHIND the replay'}); the frame path alone "
            f"{fig.get('core_instructions_per_tick', float('nan')):,.0f}"
            f" per tick (runs {_runs(fig.get('core_instructions_per_tick_runs'))}; spread {pct(sp.get('core'))}). "
            f"Raspberry Pi 4: {fig['daemon_instructions_per_s']:,.0f} / (IPC x {PI4_CLOCK_HZ / 1e9:.1f} GHz) = "
            f"{lo:.3f}-{hi:.3f} of a Cortex-A72 core for IPC {PI4_IPC[1]}-{PI4_IPC[0]} ({lo / 1.2:.3f}-{hi / 1.2:.3f} at "
            f"1.8 GHz). The callgrind stage took {fig.get('cost_wall_s', float('nan')):.0f} s of wall time "
            f"(of which priming the kernels {fig.get('cost_prime_wall_s', float('nan')):.0f} s).{_split_text(fig)}")


def _split_text(fig: dict) -> str:
    """Where the counted instructions are, by the object file they ran in (self cost)."""
    parts = []
    for key, what, unit in (("core_instructions_per_tick_by_part", "the frame path", "a tick"),
                            ("daemon_instructions_per_s_by_part", "the whole daemon", "a second of data")):
        split = {k: v for k, v in (fig.get(key) or {}).items() if v > 0}
        total = sum(split.values())
        if total > 0:
            parts.append(f"{what}, instructions {unit}: " + ", ".join(
                f"{k} {v:,.0f} ({100 * v / total:.0f} %)" for k, v in sorted(split.items(), key=lambda kv: -kv[1])))
    return (" Where they are (self cost by object file): " + "; ".join(parts) + ".") if parts else ""


def wall_beside_cpu(fig: dict) -> str:
    """Each wall-clock figure beside its CPU figure and the load average of its stage."""
    loads = fig.get("load_avg_by_stage") or {}

    def load(stage):
        a, b = (loads.get(stage) or [None, None])[:2]
        return f"load {a}-{b}" if a is not None else "load not recorded"

    parts = []
    if "core_x_realtime_wall" in fig:
        parts.append(f"core CPU {fig['core_x_realtime']:.0f}x / wall {fig['core_x_realtime_wall']:.0f}x real time "
                     f"({load('core')})")
    if "analyze_x_realtime_wall" in fig:
        parts.append(f"analyze CPU {fig['analyze_x_realtime']:.0f}x / wall {fig['analyze_x_realtime_wall']:.0f}x, with "
                     f"start CPU {fig['analyze_x_realtime_with_start']:.0f}x / wall "
                     f"{fig['analyze_x_realtime_with_start_wall']:.0f}x ({load('analyze')})")
    if "simulate_run_s" in fig:
        integ = (f", integration alone {fig['simulate_integration_wall_s']:.1f} s wall "
                 f"({fig['simulate_integration_x_realtime_wall']:.1f}x real time; the simulator's own timer, start-up "
                 "excluded)" if "simulate_integration_wall_s" in fig else "")
        parts.append(f"simulator, whole command for {fig['simulate_run_duration_s']:.0f} s of data CPU "
                     f"{fig['simulate_run_s']:.1f} s / wall {fig['simulate_run_wall_s']:.1f} s{integ} ({load('simulate')})")
    if "start_to_first_estimate_cpu_s" in fig:
        parts.append(f"daemon start to first estimate wall {fig['start_to_first_estimate_s']:.2f} s / CPU "
                     f"{fig['start_to_first_estimate_cpu_s']:.2f} s, cold wall {fig['start_to_first_estimate_cold_s']:.1f} s"
                     f" / CPU {fig['start_to_first_estimate_cold_cpu_s']:.1f} s; daemon CPU {fig['daemon_cpu_pct']:.1f} % "
                     f"of a core over a {fig.get('daemon_window_s', float('nan')):.0f} s wall window ({load('daemon')})")
    if not parts:
        return ""
    return ("Wall-clock beside CPU (shared machine; 1-min load average at the stage's start and end): "
            + "; ".join(parts) + f"; the RLS figures ({load('rls')}) and the daemon's frame path ({load('daemon_path')}) "
            "are CPU times only.")


def check(fig: dict, baseline_path: Path, notes: list[str] | None = None) -> list[str]:
    """Ratio figures below half their baseline (absolute times are never checked); instruction
    counts (``COST_KEYS``) more than the tolerance above theirs (``cost_tolerance`` of the
    baseline, else ``bench_callgrind.DEFAULT_TOLERANCE``). A count is compared only with one
    measured the same way (``cost_method``: window, numba target, interpreter and library
    versions); otherwise, or when either side has none, the reason goes to ``notes``."""
    base = json.loads(Path(baseline_path).read_text())
    base = base.get("figures", base)
    notes = [] if notes is None else notes
    bad = []
    for k in RATIO_KEYS:
        b, v = base.get(k), fig.get(k)
        if isinstance(b, (int, float)) and isinstance(v, (int, float)) and v < 0.5 * b:
            bad.append(f"{k} = {v:.3g} < half its baseline {b:.3g}")
    have = [k for k in COST_KEYS if isinstance(fig.get(k), (int, float))]
    if not have:
        why = "; ".join(f"{k}: {fig.get('not_measured', {}).get(k, 'not measured')}" for k in COST_KEYS)
        notes.append(f"instruction counts not checked ({why})")
    elif not any(isinstance(base.get(k), (int, float)) for k in COST_KEYS):
        notes.append("instruction counts not checked: the baseline has none")
    elif fig.get("cost_method") != base.get("cost_method"):
        diff = {k: (base.get("cost_method", {}).get(k), v) for k, v in (fig.get("cost_method") or {}).items()
                if (base.get("cost_method") or {}).get(k) != v}
        notes.append(f"instruction counts not checked: measured differently from the baseline (baseline, now: {diff}); "
                     "refresh the baseline")
    else:
        tol = float(base.get("cost_tolerance", bench_callgrind.DEFAULT_TOLERANCE))
        keys = COST_KEYS
        if fig.get("daemon_callgrind_kept_up") is False:  # fewer, back-to-back wake-ups: another count
            keys = tuple(k for k in COST_KEYS if k != "daemon_instructions_per_s")
            have = [k for k in have if k in keys]
            notes.append("daemon_instructions_per_s not checked: the daemon fell behind the replay under valgrind "
                         "(machine too loaded); its count is not comparable")
        bad += bench_callgrind.check_costs(fig, base, keys, tol)
        for k in have:
            b = base.get(k)
            if isinstance(b, (int, float)) and b > 0 and fig[k] < b * (1.0 - tol):
                notes.append(f"{k} fell {1.0 - fig[k] / b:.1%} below its baseline: refresh the baseline to keep the gate tight")
    return bad


def write_page(page: Path, lines: list[str]) -> None:
    """The table between the bench markers of the results page (docs/results/performance.md)."""
    replace_between(page, "<!-- bench:begin -->", "<!-- bench:end -->", "\n".join(lines))


def _load_avg() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def run(quick: bool, vcan: bool = False, skip=(), workdir: Path | None = None, cost_repeats: int = 1) -> dict:
    fig: dict = {"quick": quick, "machine": machine(), "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                 "pi4_assumed_slowdown": list(PI4_SLOWDOWN), "not_measured": {}, "load_avg_by_stage": {}}
    nm = fig["not_measured"]
    loads = fig["load_avg_by_stage"]  # 1-min load average at the start and the end of each stage

    def stage(name: str, fn, *args):
        before = _load_avg()
        try:
            return fn(*args)
        finally:
            loads[name] = [before, _load_avg()]

    groups = {"rls": ("rls_speedup_vs_padasip", "rls_speedup_vs_numpy", "rls_peak_fraction", "rls_update_one_us"),
              "core": ("core_us_per_sample", "core_x_realtime"),
              "analyze": ("analyze_x_realtime", "analyze_x_realtime_with_start"),
              "daemon": ("daemon_cpu_pct", "latency_p99_ms", "alarm_latency_s", "dropped_frames", "rss_mib",
                         "start_to_first_estimate_s", "start_to_first_estimate_cold_s"),
              "callgrind": ("daemon_instructions_per_s", "core_instructions_per_tick", "pi4_core_fraction_est")}
    for g in skip:
        for k in groups.get(g, ()):
            nm[k] = f"skipped (--skip {g})"
    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="locomon-bench-")
        work = Path(tmp.name)
    else:
        work = Path(workdir)
        work.mkdir(parents=True, exist_ok=True)
    try:
        if "rls" not in skip:
            _note("RLS against padasip and numpy")
            r = stage("rls", bench_rls.main, quick, 100)
            fig.update({k: r[k] for k in ("rls_speedup_vs_padasip", "rls_speedup_vs_numpy", "rls_peak_fraction",
                                         "rls_update_one_us",
                                         "rls_peak_fraction_read_every_block", "rls_peak_fraction_10tick_blocks",
                                         "rls_peak_gflops", "rls_block_ticks", "rls_read_every_ticks")})
            fig["rls_rows"] = r["rls_rows"]
            fig["rls_block_sweep"] = r.get("rls_block_sweep")
        if "simulate" in skip:
            skip = tuple(set(skip) | {"core", "analyze", "daemon", "callgrind"})  # they all need the recording
            for g in ("core", "analyze", "daemon", "callgrind"):
                for k in groups[g]:
                    nm.setdefault(k, f"skipped (--skip {g} or simulate)")
            nm["simulate_108s_s"] = "skipped (--skip simulate)"
        else:
            _note("simulating the paper fault case")
            rec = stage("simulate", make_recording, work, 12.0 if quick else None)
            fig["recording_duration_s"] = rec["duration_s"]
            fig.update({k: v for k, v in rec.items() if k.startswith("simulate_") and k != "simulate_stdout"})
            if "simulate_108s_s" not in rec:
                nm["simulate_108s_s"] = (f"the run simulated {rec['duration_s']:.0f} s (--quick); its whole-command time "
                                         "includes start-up and is not scaled to 108 s (simulate_run_s is measured)")
            blf, npz = Path(rec["recording"]), Path(rec["table"])
        if "core" not in skip:
            _note("core on the decoded channel table")
            fig.update(stage("core", bench_core, npz, quick))
        if "core" not in skip:
            _note("the daemon's frame path in this process (10 ms slices)")
            fig.update(stage("daemon_path", bench_daemon_path, blf))
        if "analyze" not in skip:
            _note("analyze from BLF")
            try:
                fig.update(stage("analyze", bench_analyze, blf, rec["duration_s"], work))
            except (RuntimeError, subprocess.TimeoutExpired) as e:
                nm["analyze_x_realtime"] = nm["analyze_x_realtime_with_start"] = str(e)[:300]
        if "daemon" not in skip:
            _note("live daemon, replay at real time")
            try:
                fig.update(stage("daemon", bench_daemon, blf, 10.0 if quick else 60.0, work))
            except (RuntimeError, subprocess.TimeoutExpired, OSError) as e:
                for k in ("daemon_cpu_pct", "latency_p99_ms", "alarm_latency_s", "dropped_frames", "rss_mib",
                          "start_to_first_estimate_s", "start_to_first_estimate_cold_s"):
                    nm[k] = str(e)[:300]
            if "alarm_latency_s" not in fig and "alarm_latency_s" not in nm:
                nm["alarm_latency_s"] = (f"no alarm raised within the {10 if quick else 60} s run"
                                         + (" (--quick)" if quick else ""))
            if "latency_p99_ms" not in fig and "latency_p99_ms" not in nm:
                nm["latency_p99_ms"] = "the daemon's health messages carried no latency_ms"
        if "callgrind" not in skip:
            _note("instruction counts under valgrind's callgrind (core, then the daemon)")
            try:
                fig.update(stage("callgrind", bench_costs, blf, work, cost_repeats))
            except (RuntimeError, subprocess.TimeoutExpired, OSError, ValueError) as e:
                for k in groups["callgrind"]:
                    nm[k] = str(e)[:300]
        if vcan:
            _note("vcan guest")
            try:
                fig.update(bench_vcan(work, quick))
            except (RuntimeError, subprocess.TimeoutExpired, OSError) as e:
                nm["vcan_receive_ratio"] = str(e)[:300]
        else:
            nm["vcan_receive_ratio"] = "needs the emulated guest kernel: run with --vcan (CI guest stage)"
    finally:
        if tmp is not None:
            tmp.cleanup()
    try:
        fig["machine"]["load_avg_end"] = round(os.getloadavg()[0], 2)
    except OSError:
        pass
    return fig


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="12 s recording, 10 s daemon run, smaller RLS data")
    ap.add_argument("--json", dest="json_out", type=Path, help="write the figures here")
    ap.add_argument("--check", type=Path, help="exit 1 if a ratio figure is below half of this baseline's")
    ap.add_argument("--vcan", action="store_true", help="also measure vcan_receive_ratio in the emulated guest")
    ap.add_argument("--page", "--readme", dest="page", type=Path, nargs="?", const=RESULTS_DIR / "performance.md",
                    help="write the table between the bench markers of this page (default docs/results/performance.md)")
    ap.add_argument("--skip", action="append", default=[],
                    choices=["rls", "simulate", "core", "analyze", "daemon", "callgrind"],
                    help="leave a part out (simulate: no recording, so no core, analyze or daemon either)")
    ap.add_argument("--workdir", type=Path, help="keep the recording and run files here (default: a temp dir)")
    ap.add_argument("--from-json", type=Path, help="no measurement: print (and --page/--check) a saved run's figures")
    ap.add_argument("--cost-repeats", type=int, default=1, metavar="N",
                    help="callgrind runs of each instruction count (median reported, each run kept; default 1)")
    a = ap.parse_args(argv)
    if a.from_json:
        fig = json.loads(a.from_json.read_text())
        a.quick = bool(fig.get("quick"))
    else:
        if a.cost_repeats < 1:
            print("bench: --cost-repeats must be >= 1", file=sys.stderr)
            return 2
        fig = run(a.quick, a.vcan, tuple(a.skip), a.workdir, a.cost_repeats)
    m = fig["machine"]
    head = (f"machine: {m.get('cpu', '?')}, {m.get('cores', '?')} cores ({m.get('simd')}), Python {m['python']}; "
            f"load average {m.get('load_avg_start')} at start, {m.get('load_avg_end')} at end; "
            f"{'--quick' if a.quick else 'full'} run {fig['started_utc'][:10]}")
    lines = table(fig)
    print()
    print(head)
    print("\n".join(lines))
    if a.json_out:
        a.json_out.write_text(json.dumps(fig, indent=2, default=float))
    more = details(fig)
    if more:
        print("\n".join(more))
    if a.page:
        write_page(a.page, [head + ".", "", *lines, "", *(f"- {x}" for x in more)])
    if a.check:
        notes: list[str] = []
        bad = check(fig, a.check, notes)
        for x in notes:
            print(f"bench check: {x}", file=sys.stderr)
        if bad:
            print("bench check FAILED: " + "; ".join(bad), file=sys.stderr)
            return 1
        print(f"bench check passed against {a.check} (ratio figures >= half their baseline; instruction counts "
              "within their tolerance when measured)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
