"""Deterministic cost figures: instructions executed per second of data, counted by valgrind's callgrind.

Wall and CPU time on a shared 2-core VM swing by 2-3x with the other users' load; the number of
instructions a run executes does not. Two figures, both counted only over a steady stretch of
samples, never over start-up (imports, kernel loading, Zenoh and outbox opening vary run to run):

* ``daemon_instructions_per_s``: the whole daemon process (``locomon-edge run --replay``, every
  thread: the replay source, the frame path, the diagnosis, Zenoh's threads and puts to a
  subscriber, the outbox writer, the asyncio loop and its timers), instructions per second of
  data between two sample indices of the replay.
* ``core_instructions_per_tick``: the frame path alone (``FramePipeline``: tick assembler, core,
  sensor monitor, diagnosis) on the replay's 10 ms slices in one thread, instructions per tick.

How the window is cut: valgrind starts with instrumentation off (``--instr-atstart=no``: start-up
runs at a few times native speed and is not counted) and the process itself switches it on and
off through callgrind's client requests when its pipeline's sample index crosses the window's
first and last sample: the instructions between are those of the same slices on every run. A
client request is a marker instruction sequence (``rol rdi`` x4, ``xchg rbx, rbx``) that is a
no-op on a real CPU; Python cannot emit it, so :class:`ClientRequests` puts it into a page of
executable memory and calls it through ctypes (the sequence of valgrind.h for amd64).

Under valgrind the code is the same for every host: numba compiles for the CPU valgrind
simulates (a Haswell-class AVX2 model whatever the host is), not for the host's CPU, so the run
pins ``NUMBA_CPU_NAME``/``NUMBA_CPU_FEATURES`` to what valgrind reports and primes a numba cache
for that target first (natively, once per code version; about a minute of CPU).

What is not deterministic, and how large it is (measured: docs/results/performance.md): the
daemon's wall-clock work (the heartbeat, the 0.1 s loop-lag timer, Zenoh's keep-alives) scales with
the wall time of the window, and a replay that falls behind hands its late slices over back to back
(fewer wake-ups). ``tools/bench.py`` therefore replays at a fraction of real time at which the daemon
keeps up under valgrind, with the heartbeat period stretched by the same factor; what is left moves
the daemon's count by about half a percent between runs. Python's hash seed is pinned
(``PYTHONHASHSEED=0``) so that set and dict orders are the same on every run.
"""

from __future__ import annotations

import ctypes
import json
import mmap
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

# valgrind.h / callgrind.h request codes
_CT_BASE = (ord("C") << 24) | (ord("T") << 16)  # VG_USERREQ_TOOL_BASE('C', 'T')
DUMP_STATS = _CT_BASE + 0
ZERO_STATS = _CT_BASE + 1
DUMP_STATS_AT = _CT_BASE + 3
START_INSTRUMENTATION = _CT_BASE + 4
STOP_INSTRUMENTATION = _CT_BASE + 5
RUNNING_ON_VALGRIND = 0x1001

# uint64 request(uint64 *args): valgrind.h's VALGRIND_DO_CLIENT_REQUEST_EXPR for amd64 (default 0)
_REQUEST_CODE = bytes([
    0x53,                    # push rbx
    0x48, 0x89, 0xF8,        # mov rax, rdi        (&args[0])
    0x31, 0xD2,              # xor edx, edx        (default result 0)
    0x48, 0xC1, 0xC7, 0x03,  # rol rdi, 3          } the preamble: four rotates by 128 bits in all,
    0x48, 0xC1, 0xC7, 0x0D,  # rol rdi, 13         } rdi unchanged; valgrind recognises the sequence
    0x48, 0xC1, 0xC7, 0x3D,  # rol rdi, 61         }
    0x48, 0xC1, 0xC7, 0x33,  # rol rdi, 51         }
    0x48, 0x87, 0xDB,        # xchg rbx, rbx       (the request; result in rdx)
    0x48, 0x89, 0xD0,        # mov rax, rdx
    0x5B,                    # pop rbx
    0xC3,                    # ret
])

DEFAULT_TOLERANCE = 0.03  # --check: a cost figure may rise this much over its baseline (see performance.md)


class ClientRequests:
    """Valgrind client requests from Python: ``req(code, a1, ..., a5) -> int`` (0 outside valgrind)."""

    def __init__(self):
        if os.uname().machine not in ("x86_64", "AMD64"):
            raise RuntimeError(f"client requests are written for x86_64, not {os.uname().machine}")
        self._page = mmap.mmap(-1, mmap.PAGESIZE, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
        self._page.write(_REQUEST_CODE)
        addr = ctypes.addressof(ctypes.c_char.from_buffer(self._page))
        self._fn = ctypes.CFUNCTYPE(ctypes.c_uint64, ctypes.POINTER(ctypes.c_uint64))(addr)
        self._args = (ctypes.c_uint64 * 6)()

    def __call__(self, code: int, *args: int) -> int:
        a = self._args
        a[0] = code
        for i in range(5):
            a[i + 1] = args[i] if i < len(args) else 0
        return int(self._fn(a))

    def running_on_valgrind(self) -> int:
        return self(RUNNING_ON_VALGRIND)


class Window:
    """Switches callgrind's instrumentation on when the sample index first reaches ``first`` and,
    after a dump of the counts, off when it reaches ``last``; writes (sample index at on, at off)
    to ``marker`` after the off (not counted)."""

    def __init__(self, first: int, last: int, marker: Path):
        self.first, self.last, self.marker = int(first), int(last), Path(marker)
        self.req = ClientRequests()
        self.si_on: int | None = None
        self.t_on = 0.0
        self.done = False

    def at(self, sample_index: int) -> None:
        if self.done:
            return
        if self.si_on is None:
            if sample_index >= self.first:
                self.t_on = time.monotonic()
                self.req(START_INSTRUMENTATION)
                self.req(ZERO_STATS)
                self.si_on = int(sample_index)
        elif sample_index >= self.last:
            self.req(DUMP_STATS)
            self.req(STOP_INSTRUMENTATION)
            window_wall_s = time.monotonic() - self.t_on
            self.done = True
            self.marker.write_text(json.dumps({"si_on": self.si_on, "si_off": int(sample_index),
                                               "window_wall_s": window_wall_s,
                                               "on_valgrind": self.req.running_on_valgrind()}))


# ----------------------------------------------------------------------------------------------
# what runs under valgrind

def daemon_driver(first: int, last: int, marker: Path, argv: list[str]) -> int:
    """``locomon-edge`` with ``argv`` (a ``run --replay``), the window switched from its frame handler."""
    from locomon_edge.shell import runtime

    win = Window(first, last, marker)
    on_frames = runtime.Daemon.on_frames

    def counted_on_frames(self, batch, expected_bogie, arrival=None):
        on_frames(self, batch, expected_bogie, arrival)
        win.at(self.processing.sample_index)

    runtime.Daemon.on_frames = counted_on_frames
    from locomon_edge.cli import main

    return main(argv)


def replay_slices(blf: Path, slice_s: float = 0.01, until_s: float | None = None):
    """The recording cut into the replay's slices (``slice_s`` of recorded time each), in order;
    read up to ``until_s`` of recorded time (the whole file when None)."""
    import numpy as np

    from locomon_edge.frames import iter_frame_batches

    out = []
    t0 = None
    for batch in iter_frame_batches(blf, 512):
        if t0 is None:
            t0 = float(batch.timestamp[0])
        if until_s is not None and float(batch.timestamp[0]) - t0 > until_s:
            break
        edges = np.searchsorted(batch.timestamp, np.arange(batch.timestamp[0], batch.timestamp[-1] + slice_s, slice_s),
                                side="right")
        start = 0
        for end in list(edges) + [len(batch)]:
            if end > start:
                out.append(batch.take(slice(start, end)))
                start = end
    return out


def core_driver(config: Path, blf: Path, first: int, last: int, marker: Path) -> int:
    """The frame path (``FramePipeline``) on the recording's 10 ms slices, back to back, in this
    thread; the window switched between slices."""
    from locomon_edge.config import load_config
    from locomon_edge.pipeline import FramePipeline, build, expected_bogie

    cfg = load_config(config)
    rate = float(cfg.can.sample_rate_hz)
    slices = replay_slices(blf, until_s=last / rate + 1.0)  # a second past the window: enough to reach it
    bus_to_bogie = build.bus_to_bogie(cfg.vehicle)
    pipe = FramePipeline(build.processing(cfg), build.assembler(cfg), build.grid(cfg))
    win = Window(first, last, marker)
    for part in slices:
        pipe.push(part, expected_bogie(part.channel, bus_to_bogie))
        win.at(pipe.processing.sample_index)
        if win.done:
            break
    if not win.done:
        raise SystemExit(f"the recording ended before sample {last} (window {first}..{last})")
    return 0


# ----------------------------------------------------------------------------------------------
# parsing and arithmetic (no valgrind needed)

def parse_totals(text: str) -> dict[str, int]:
    """The event totals of a callgrind output file: ``{event: count}`` from its ``events:`` line and
    its ``totals:`` (or, in older files, ``summary:``) line. Raises ValueError when either is missing."""
    ev = re.search(r"^events:\s*(.+)$", text, re.M)
    tot = re.search(r"^totals:\s*(.+)$", text, re.M) or re.search(r"^summary:\s*(.+)$", text, re.M)
    if not ev or not tot:
        raise ValueError("not a callgrind output file (no 'events:' or 'totals:' line)")
    names, values = ev.group(1).split(), tot.group(1).split()
    if len(values) > len(names) or not values:
        raise ValueError(f"callgrind totals {values!r} do not match its events {names!r}")
    return {n: int(v) for n, v in zip(names, values)}


# where a run's instructions are, by the object file they execute in (self cost): the first
# pattern that matches the object's path names its part; numba's compiled kernels have no object
# file (callgrind's "???")
OBJECT_PARTS = (("numba kernels (compiled code)", r"^\?\?\?$"), ("CPython interpreter", r"libpython"),
                ("numpy", r"numpy"), ("numba dispatch and runtime", r"numba"), ("zenoh", r"zenoh"),
                ("C library", r"/libc\.so|/libm\.so|ld-linux"), ("kernel, other", r""))


def self_cost_by_part(text: str) -> dict[str, int]:
    """Instructions (Ir, self cost) of a callgrind output file by :data:`OBJECT_PARTS`.

    Cost lines follow their ``fn=`` line; the line after a ``calls=`` line is the call's inclusive
    cost, charged to the callee's own lines elsewhere, so it is skipped. An object's name is given
    once, where its id first appears (``ob=(5) path`` or ``cob=(5) path``), then ``ob=(5)``. Positions may be
    compressed (``+1``, ``-2``, ``*``); the Ir count is the second field."""
    names: dict[str, str] = {}
    obj, skip_next = "???", False
    out = {name: 0 for name, _ in OBJECT_PARTS}
    part_of: dict[str, str] = {}
    for line in text.splitlines():
        if not line:
            continue
        c = line[0]
        if c == "o" and line.startswith("ob="):
            m = re.match(r"ob=\((\d+)\)\s*(.*)$", line)
            if m:
                if m.group(2):
                    names[m.group(1)] = m.group(2).strip()
                obj = names.get(m.group(1), "???")
            else:
                obj = line[3:].strip()
            continue
        if c == "c" and line.startswith("calls="):
            skip_next = True
            continue
        if c == "c" and line.startswith("cob="):  # a name is defined where it first appears
            m = re.match(r"cob=\((\d+)\)\s*(.+)$", line)
            if m:
                names[m.group(1)] = m.group(2).strip()
            continue
        if c.isdigit() or c in "+-*":
            if skip_next:
                skip_next = False
                continue
            f = line.split()
            if len(f) >= 2 and f[1].isdigit():
                part = part_of.get(obj)
                if part is None:
                    part = next(n for n, pat in OBJECT_PARTS if re.search(pat, obj))
                    part_of[obj] = part
                out[part] += int(f[1])
            continue
        skip_next = False
    return out


def per_unit(instructions: int, si_on: int, si_off: int, rate_hz: float) -> dict:
    """Instructions per second of data and per tick over the window of samples si_on..si_off
    (``si_off - si_on`` ticks at ``rate_hz``)."""
    ticks = int(si_off) - int(si_on)
    if ticks <= 0:
        raise ValueError(f"empty window: samples {si_on}..{si_off}")
    return {"instructions": int(instructions), "ticks": ticks, "seconds_of_data": ticks / rate_hz,
            "instructions_per_s": instructions * rate_hz / ticks, "instructions_per_tick": instructions / ticks}


def spread(values: list[float]) -> float | None:
    """(max - min) / median of repeated counts: the run-to-run spread the --check tolerance must exceed."""
    vs = sorted(v for v in values if v is not None)
    if len(vs) < 2:
        return None
    med = vs[len(vs) // 2] if len(vs) % 2 else 0.5 * (vs[len(vs) // 2 - 1] + vs[len(vs) // 2])
    return (vs[-1] - vs[0]) / med


def pi4_core_fraction(instructions_per_s: float, ipc: tuple[float, float], clock_hz: float) -> tuple[float, float]:
    """Fraction of one Cortex-A72 core, f = I / (IPC x clock), at the high and the low IPC: (best, worst).

    ``I`` is counted on x86-64; the same program on AArch64 executes a somewhat different number
    of instructions (see performance.md), so this is an estimate, not a measurement."""
    hi, lo = max(ipc), min(ipc)
    return instructions_per_s / (hi * clock_hz), instructions_per_s / (lo * clock_hz)


def check_costs(fig: dict, base: dict, keys, tolerance: float = DEFAULT_TOLERANCE) -> list[str]:
    """Cost figures more than ``tolerance`` above their baseline (a fall is an improvement: reported
    by the caller, never a failure). A figure null on either side is not checked."""
    bad = []
    for k in keys:
        b, v = base.get(k), fig.get(k)
        if isinstance(b, (int, float)) and isinstance(v, (int, float)) and b > 0 and v > b * (1.0 + tolerance):
            bad.append(f"{k} = {v:.4g} > its baseline {b:.4g} + {tolerance:.0%} ({v / b - 1.0:+.1%})")
    return bad


# ----------------------------------------------------------------------------------------------
# running valgrind (from tools/bench.py)

def valgrind_missing() -> str | None:
    """Why callgrind cannot run here, or None."""
    if shutil.which("valgrind") is None:
        return "valgrind is not installed (apt-get install valgrind)"
    if os.uname().machine != "x86_64":
        return f"the client requests are x86_64 code; this machine is {os.uname().machine}"
    return None


_FEATURES_PROBE = "import llvmlite.binding as ll; print(ll.get_host_cpu_name()); print(ll.get_host_cpu_features().flatten())"


def valgrind_target(py: str, env: dict, timeout_s: float = 300) -> dict:
    """The CPU name and features LLVM sees under valgrind (its simulated CPU), as numba's env vars."""
    proc = subprocess.run(["valgrind", "--tool=none", "-q", py, "-c", _FEATURES_PROBE], env=env, capture_output=True,
                          text=True, timeout=timeout_s)
    lines = [x for x in proc.stdout.splitlines() if x.strip()]
    if proc.returncode != 0 or len(lines) < 2:
        raise RuntimeError(f"valgrind probe of the CPU failed ({proc.returncode}): {proc.stderr[-800:]}")
    return {"NUMBA_CPU_NAME": lines[-2].strip(), "NUMBA_CPU_FEATURES": lines[-1].strip()}


def callgrind_cmd(out_dir: Path) -> list[str]:
    return ["valgrind", "--tool=callgrind", "--instr-atstart=no", "--vgdb=no", "-q",
            f"--callgrind-out-file={out_dir}/callgrind.out.%p", "--dump-line=no", "--dump-instr=no"]


def read_window(out_dir: Path, marker: Path) -> tuple[int, int, int, float | None]:
    """(instructions, si_on, si_off) of a run: the Ir total of the window's dump (the one file
    with the largest Ir; the at-exit dump holds only what ran after the window, nothing with
    instrumentation off) and the sample indices the run wrote."""
    if not marker.exists():
        raise RuntimeError("the run never reached the end of its window (no marker written)")
    m = json.loads(marker.read_text())
    if not m.get("on_valgrind"):
        raise RuntimeError("the window was cut outside valgrind (RUNNING_ON_VALGRIND = 0)")
    totals = []
    for f in sorted(out_dir.glob("callgrind.out.*")):
        try:
            totals.append(parse_totals(f.read_text(errors="replace")).get("Ir", 0))
        except ValueError:
            continue
    if not totals or max(totals) <= 0:
        raise RuntimeError(f"no callgrind dump with instructions in {out_dir}")
    return max(totals), int(m["si_on"]), int(m["si_off"]), m.get("window_wall_s")


def window_split(out_dir: Path) -> dict[str, int]:
    """:func:`self_cost_by_part` of the window's dump (the file with the largest total)."""
    best, split = -1, {}
    for f in sorted(out_dir.glob("callgrind.out.*")):
        text = f.read_text(errors="replace")
        try:
            total = parse_totals(text).get("Ir", 0)
        except ValueError:
            continue
        if total > best:
            best, split = total, self_cost_by_part(text)
    return split


def run_core(py: str, env: dict, config: Path, blf: Path, first: int, last: int, work: Path,
             rate_hz: float, timeout_s: float) -> dict:
    out_dir = work / f"cg-core-{time.monotonic_ns()}"
    out_dir.mkdir(parents=True)
    marker = out_dir / "window.json"
    cmd = callgrind_cmd(out_dir) + [py, str(Path(__file__)), "core", str(config), str(blf), str(first), str(last),
                                    str(marker)]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout_s)
    wall = time.monotonic() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"callgrind core run failed ({proc.returncode}): {proc.stderr[-1500:]}")
    ir, si_on, si_off, window_wall = read_window(out_dir, marker)
    out = per_unit(ir, si_on, si_off, rate_hz)
    out["wall_s"], out["window_wall_s"] = wall, window_wall
    out["split"] = window_split(out_dir)
    return out


def run_daemon(py: str, env: dict, daemon_argv: list[str], first: int, last: int, work: Path, rate_hz: float,
               timeout_s: float) -> dict:
    """The daemon under callgrind until its window is dumped, then SIGTERM (the rest is not counted)."""
    out_dir = work / f"cg-daemon-{time.monotonic_ns()}"
    out_dir.mkdir(parents=True)
    marker = out_dir / "window.json"
    cmd = callgrind_cmd(out_dir) + [py, str(Path(__file__)), "daemon", str(first), str(last), str(marker), "--",
                                    *daemon_argv]
    t0 = time.monotonic()
    err_path = out_dir / "stderr.txt"
    with open(err_path, "wb") as err_file:  # a file, not a pipe: nobody reads it while the daemon runs
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=err_file)
        try:
            while time.monotonic() < t0 + timeout_s and proc.poll() is None and not marker.exists():
                time.sleep(0.2)
            wall = time.monotonic() - t0
            if not marker.exists():
                err = err_path.read_text(errors="replace")[-1500:]
                raise RuntimeError(f"the daemon under callgrind did not reach sample {last} within {timeout_s:.0f} s"
                                   + (f" (exit {proc.poll()})" if proc.poll() is not None else "") + f": {err}")
        finally:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(60)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(10)
    ir, si_on, si_off, window_wall = read_window(out_dir, marker)
    out = per_unit(ir, si_on, si_off, rate_hz)
    out["wall_s"], out["window_wall_s"] = wall, window_wall
    out["split"] = window_split(out_dir)
    return out


def main(argv: list[str]) -> int:
    """Entry point under valgrind: ``daemon FIRST LAST MARKER -- ARGV...`` or ``core CONFIG BLF FIRST LAST MARKER``."""
    if argv[:1] == ["daemon"] and len(argv) >= 5 and argv[4] == "--":
        return daemon_driver(int(argv[1]), int(argv[2]), Path(argv[3]), argv[5:])
    if argv[:1] == ["core"] and len(argv) == 6:
        return core_driver(Path(argv[1]), Path(argv[2]), int(argv[3]), int(argv[4]), Path(argv[5]))
    print("usage: bench_callgrind.py daemon FIRST LAST MARKER -- ARGV... | core CONFIG BLF FIRST LAST MARKER",
          file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
