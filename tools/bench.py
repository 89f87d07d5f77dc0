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
* The simulator on the paper case (``tools/simulate.py``, whole command).
* ``--vcan`` (optional, for CI's guest stage): in the emulated guest kernel, frames per second
  the daemon's SocketCAN receive path sustains over a bare python-can receive loop.

The recording is the paper fault case (``config/scenarios/paper-fault-case.yaml``) simulated with
the product's default sensor layout (``recommended``, so that ``config/locomon.yaml`` reads it);
``--quick`` simulates 12 s of it and runs the daemon for 10 s instead of 60 s (the simulator figure is
then extrapolated to 108 s and flagged). ``--check BASELINE`` exits 1 when a *ratio* figure (see
``RATIO_KEYS``) falls below half its baseline value; absolute times are never checked.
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
from _results import RESULTS_DIR, replace_between  # noqa: E402
import numpy as np  # noqa: E402

PY = sys.executable
CONFIG = ROOT / "config" / "locomon.yaml"
SCENARIO = ROOT / "config" / "scenarios" / "paper-fault-case.yaml"
PAPER_CASE_S = 108.0

# figures that are ratios (machine-independent enough to check in CI); everything else is reported
RATIO_KEYS = ("rls_speedup_vs_padasip", "rls_speedup_vs_numpy", "rls_peak_fraction", "core_x_realtime",
              "analyze_x_realtime", "vcan_receive_ratio")

TARGETS = {  # key: (comparison, bound, unit)
    "rls_speedup_vs_padasip": (">=", 60, "x"),
    "rls_speedup_vs_numpy": (None, None, "x"),
    "rls_peak_fraction": (">=", 0.40, ""),
    "core_us_per_sample": (None, None, "us"),
    "core_x_realtime": (">=", 500, "x"),
    "analyze_x_realtime": (">=", 50, "x"),
    "analyze_x_realtime_with_start": (None, None, "x"),
    "daemon_cpu_pct": ("<=", 5, "%"),
    "latency_p99_ms": ("<=", 15, "ms"),
    "alarm_latency_s": ("<=", 1.5, "s"),
    "dropped_frames": ("<=", 0, ""),
    "rss_mib": ("<=", 200, "MiB"),
    "start_to_first_estimate_s": ("<=", 3, "s"),
    "start_to_first_estimate_cold_s": (None, None, "s"),
    "vcan_receive_ratio": (None, None, "x"),
    "simulate_108s_s": ("<=", 20, "s"),
}

# Raspberry Pi 4 estimate: Cortex-A72 at 1.5-1.8 GHz against this x86 core (docs/results/performance.md): scalar
# numba/numpy/Python code 3-5x slower per core; the matmul peak lower still (NEON 2x64-bit FMA vs AVX-512).
PI4_SLOWDOWN = (3.0, 5.0)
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
           "simulate_wall_s": wall, "simulate_stdout": proc.stdout.strip().splitlines()[-1:]}
    res["simulate_108s_s"] = cpu * PAPER_CASE_S / dur
    res["simulate_108s_wall_s"] = wall * PAPER_CASE_S / dur
    res["simulate_108s_extrapolated"] = dur != PAPER_CASE_S
    return res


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


def start_to_first_estimate(blf: Path, sub: Subscriber, work: Path, cold: bool) -> float:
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
                return got[0] - t0
            time.sleep(0.02)
        raise RuntimeError(f"no estimate within 300 s (exit {proc.poll()}): {proc.stderr.read().decode()[-1500:]}"
                           if proc.poll() is not None else "no estimate within 300 s")
    finally:
        _stop(proc)


def bench_daemon(blf: Path, run_s: float, work: Path) -> dict:
    sub = Subscriber()
    try:
        out = {"start_to_first_estimate_cold_s": start_to_first_estimate(blf, sub, work, cold=True)}
        _note("daemon: cold start done")
        sub.clear()
        state = work / "state-run"
        shutil.rmtree(state, ignore_errors=True)
        t0 = time.monotonic()
        proc = subprocess.Popen(_daemon_cmd(blf, sub, state), env=shipped_env(), stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE)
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
            c0, w0, th0 = proc_cpu_s(proc.pid), time.monotonic(), proc_thread_cpu_s(proc.pid)
            end = w0 + run_s
            while time.monotonic() < end and proc.poll() is None:
                time.sleep(0.1)
            if proc.poll() is not None:
                raise RuntimeError(f"daemon exited early ({proc.returncode}): {proc.stderr.read().decode()[-1500:]}")
            c1, w1, th1 = proc_cpu_s(proc.pid), time.monotonic(), proc_thread_cpu_s(proc.pid)
            out["rss_mib"] = proc_hwm_mib(proc.pid)
            out.update(proc_rss_parts_mib(proc.pid))
            out["daemon_cpu_pct"] = 100.0 * (c1 - c0) / (w1 - w0)
            # where it goes: the event-loop (main) thread against the outbox writer and Zenoh's threads
            main = th1.get(proc.pid, 0.0) - th0.get(proc.pid, 0.0)
            out["daemon_cpu_pct_main_thread"] = 100.0 * main / (w1 - w0)
            out["daemon_cpu_pct_other_threads"] = out["daemon_cpu_pct"] - out["daemon_cpu_pct_main_thread"]
            out["daemon_window_s"] = w1 - w0
        finally:
            rc = _stop(proc)
        out["daemon_exit_code"] = rc
        time.sleep(0.5)  # the final health message
        samples = sub.snapshot()
        out.update(_from_messages(samples, w0))
    finally:
        sub.close()
    return out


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
        extra = ""
        if key == "simulate_108s_s" and fig.get("simulate_108s_extrapolated"):
            extra = f" (extrapolated from {fig.get('recording_duration_s'):.0f} s)"
        rows.append(f"| `{key}` | {_fmt(v)} {unit}{extra} | {tgt} | {_ok(key, v)} | {pi4_estimate(key, v)} |")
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
    if "analyze_x_realtime_wall" in fig:
        out.append(f"Wall-clock (shared machine): core {fig.get('core_x_realtime_wall', float('nan')):.0f}x, analyze "
                   f"{fig['analyze_x_realtime_wall']:.0f}x ({fig['analyze_x_realtime_with_start_wall']:.0f}x with start), "
                   f"simulate {fig.get('simulate_108s_wall_s', float('nan')):.1f} s.")
    return out


def check(fig: dict, baseline_path: Path) -> list[str]:
    """Ratio figures below half their baseline (absolute times are never checked)."""
    base = json.loads(Path(baseline_path).read_text())
    base = base.get("figures", base)
    bad = []
    for k in RATIO_KEYS:
        b, v = base.get(k), fig.get(k)
        if isinstance(b, (int, float)) and isinstance(v, (int, float)) and v < 0.5 * b:
            bad.append(f"{k} = {v:.3g} < half its baseline {b:.3g}")
    return bad


def write_page(page: Path, lines: list[str]) -> None:
    """The table between the bench markers of the results page (docs/results/performance.md)."""
    replace_between(page, "<!-- bench:begin -->", "<!-- bench:end -->", "\n".join(lines))


def run(quick: bool, vcan: bool = False, skip=(), workdir: Path | None = None) -> dict:
    fig: dict = {"quick": quick, "machine": machine(), "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                 "pi4_assumed_slowdown": list(PI4_SLOWDOWN), "not_measured": {}}
    nm = fig["not_measured"]
    groups = {"rls": ("rls_speedup_vs_padasip", "rls_speedup_vs_numpy", "rls_peak_fraction"),
              "core": ("core_us_per_sample", "core_x_realtime"),
              "analyze": ("analyze_x_realtime", "analyze_x_realtime_with_start"),
              "daemon": ("daemon_cpu_pct", "latency_p99_ms", "alarm_latency_s", "dropped_frames", "rss_mib",
                         "start_to_first_estimate_s", "start_to_first_estimate_cold_s")}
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
            r = bench_rls.main(quick=quick, block=100)
            fig.update({k: r[k] for k in ("rls_speedup_vs_padasip", "rls_speedup_vs_numpy", "rls_peak_fraction",
                                         "rls_peak_fraction_read_every_block", "rls_peak_fraction_10tick_blocks",
                                         "rls_peak_gflops", "rls_block_ticks", "rls_read_every_ticks")})
            fig["rls_rows"] = r["rls_rows"]
            fig["rls_block_sweep"] = r.get("rls_block_sweep")
        if "simulate" in skip:
            skip = tuple(set(skip) | {"core", "analyze", "daemon"})  # they all need the recording
            for g in ("core", "analyze", "daemon"):
                for k in groups[g]:
                    nm.setdefault(k, f"skipped (--skip {g} or simulate)")
            nm["simulate_108s_s"] = "skipped (--skip simulate)"
        else:
            _note("simulating the paper fault case")
            rec = make_recording(work, 12.0 if quick else None)
            fig["recording_duration_s"] = rec["duration_s"]
            fig["simulate_108s_s"] = rec["simulate_108s_s"]
            fig["simulate_108s_extrapolated"] = rec["simulate_108s_extrapolated"]
            fig["simulate_108s_wall_s"] = rec["simulate_108s_wall_s"]
            blf, npz = Path(rec["recording"]), Path(rec["table"])
        if "core" not in skip:
            _note("core on the decoded channel table")
            fig.update(bench_core(npz, quick))
        if "core" not in skip:
            _note("the daemon's frame path in this process (10 ms slices)")
            fig.update(bench_daemon_path(blf))
        if "analyze" not in skip:
            _note("analyze from BLF")
            try:
                fig.update(bench_analyze(blf, rec["duration_s"], work))
            except (RuntimeError, subprocess.TimeoutExpired) as e:
                nm["analyze_x_realtime"] = nm["analyze_x_realtime_with_start"] = str(e)[:300]
        if "daemon" not in skip:
            _note("live daemon, replay at real time")
            try:
                fig.update(bench_daemon(blf, 10.0 if quick else 60.0, work))
            except (RuntimeError, subprocess.TimeoutExpired, OSError) as e:
                for k in ("daemon_cpu_pct", "latency_p99_ms", "alarm_latency_s", "dropped_frames", "rss_mib",
                          "start_to_first_estimate_s", "start_to_first_estimate_cold_s"):
                    nm[k] = str(e)[:300]
            if "alarm_latency_s" not in fig and "alarm_latency_s" not in nm:
                nm["alarm_latency_s"] = (f"no alarm raised within the {10 if quick else 60} s run"
                                         + (" (--quick)" if quick else ""))
            if "latency_p99_ms" not in fig and "latency_p99_ms" not in nm:
                nm["latency_p99_ms"] = "the daemon's health messages carried no latency_ms"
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
    ap.add_argument("--skip", action="append", default=[], choices=["rls", "simulate", "core", "analyze", "daemon"],
                    help="leave a part out (simulate: no recording, so no core, analyze or daemon either)")
    ap.add_argument("--workdir", type=Path, help="keep the recording and run files here (default: a temp dir)")
    ap.add_argument("--from-json", type=Path, help="no measurement: print (and --page/--check) a saved run's figures")
    a = ap.parse_args(argv)
    if a.from_json:
        fig = json.loads(a.from_json.read_text())
        a.quick = bool(fig.get("quick"))
    else:
        fig = run(a.quick, a.vcan, tuple(a.skip), a.workdir)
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
        bad = check(fig, a.check)
        if bad:
            print("bench check FAILED: " + "; ".join(bad), file=sys.stderr)
            return 1
        print(f"bench check passed against {a.check} (ratio figures >= half their baseline)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
