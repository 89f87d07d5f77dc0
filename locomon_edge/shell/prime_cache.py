"""``locomon-edge prime-cache``: compile every numba kernel the daemon uses for a config into the cache.

    locomon-edge prime-cache [--config CONFIG] [--one-process] [--force]

The daemon compiles its kernels (or loads them from ``NUMBA_CACHE_DIR``, see
:mod:`locomon_edge._numba_cache`) before it tells systemd READY=1. A cold compile takes minutes on
a Raspberry Pi and is the daemon's memory peak (LLVM's working memory grows with every kernel it
compiles in one process), so the service runs this command first (``ExecStartPre=``) and at
install: the kernels are compiled in *kernel groups*, each in its own short-lived process, one
after the other, so the peak is the largest group's, not the sum; the daemon then only loads them.

A group is one stage of the daemon's warm-up (:func:`warm_up`, the same code the daemon runs):
the chain built, the tick assembler, one block through the core, estimates and diagnosis, the
raw-window ring, the recording reader. Each prints ``kernel group k/n (name): wall s, CPU s,
peak RSS``. When every group is done the cache directory gets a marker (``primed.json``: the
machine numba compiles for and, per config hash, the groups compiled), so a second run, and the
daemon's start, know the cache is warm without compiling anything: ``prime-cache`` then returns at
once. The marker lives in the per-version ``numba-<digest>`` directory, so an upgrade of the
jitted code starts cold again; a change of CPU or numba version (the key numba itself checks)
or of the config does too.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

MARKER = "primed.json"
# (name, what it compiles); the daemon's warm-up order. "recordings" only where a recording is replayed.
GROUPS = (
    ("chain", "the chain built: filters, kinematics, modules, RLS set-up"),
    ("frames", "tick assembler: frame decoding, counters, plausibility"),
    ("core", "one block through the motion chain, modules and RLS"),
    ("diagnosis", "estimates, sensor health and diagnosis"),
    ("raw", "the raw-window ring"),
    ("recordings", "the BLF recording reader (replay)"),
)
GROUP_NAMES = tuple(name for name, _ in GROUPS)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="config YAML (default: config/locomon.yaml)")
    p.add_argument("--one-process", action="store_true",
                   help="compile every group in this process: quicker, but a higher memory peak")
    p.add_argument("--force", action="store_true", help="compile even if the cache is marked warm for this config")
    p.add_argument("--group", choices=GROUP_NAMES,
                   help="compile this one kernel group, in this process (what each child process runs)")


# -- is the cache warm? ------------------------------------------------------------------------------
def machine_key() -> str:
    """What numba's cache index keys a compiled kernel on besides its signature: the target triple,
    CPU name and features (``NUMBA_CPU_NAME``/``NUMBA_CPU_FEATURES`` when set), numba's version and
    Python's. Cheap: llvmlite's host queries, no compile."""
    from importlib.metadata import version

    import llvmlite.binding as ll

    name = os.environ.get("NUMBA_CPU_NAME") or ll.get_host_cpu_name()
    features = os.environ.get("NUMBA_CPU_FEATURES")
    if features is None:
        features = ll.get_host_cpu_features().flatten()
    return "|".join([ll.get_process_triple(), name, features, version("numba"), sys.version.split()[0]])


def cache_dir() -> Path:
    """The per-version numba cache directory this process uses (set at ``import locomon_edge``)."""
    from .. import NUMBA_CACHE_DIR

    return Path(os.environ.get("NUMBA_CACHE_DIR") or NUMBA_CACHE_DIR)


def _read_marker(path: Path) -> dict:
    try:
        got = json.loads((path / MARKER).read_text())
    except (OSError, ValueError):
        return {}
    return got if isinstance(got, dict) else {}


def missing_groups(config_hash: str, groups: tuple[str, ...] = GROUP_NAMES, path: Path | None = None) -> list[str]:
    """The groups of ``groups`` not marked compiled for this config and machine (all of them when
    the marker is absent, unreadable or for another machine): empty means a warm start."""
    marker = _read_marker(path or cache_dir())
    if marker.get("machine") != machine_key():
        return list(groups)
    done = set((marker.get("configs") or {}).get(config_hash) or ())
    return [g for g in groups if g not in done]


def mark_compiled(config_hash: str, groups, path: Path | None = None) -> None:
    """Record ``groups`` as compiled for this config and machine (atomic replace; a marker of
    another machine is replaced). An unwritable cache costs the next start its log line only."""
    path = path or cache_dir()
    machine = machine_key()
    marker = _read_marker(path)
    if marker.get("machine") != machine:
        marker = {"machine": machine, "configs": {}}
    configs = marker.setdefault("configs", {})
    configs[config_hash] = sorted(set(configs.get(config_hash) or ()) | set(groups))
    try:
        path.mkdir(parents=True, exist_ok=True)
        tmp = path / f".{MARKER}.{os.getpid()}"
        tmp.write_text(json.dumps(marker, indent=1, sort_keys=True))
        os.replace(tmp, path / MARKER)
    except OSError:
        pass


# -- the warm-up itself (the daemon's, and each child's) ---------------------------------------------
def kernel_groups(daemon, replay: bool) -> list[tuple[str, Callable[[], None]]]:
    """The daemon's warm-up as (group name, call) in order; each call compiles (or loads) its
    group's kernels on throwaway objects and leaves the daemon's state unchanged. A call may
    repeat the cheap work of an earlier group (in a child process that work loads from the cache)."""
    import copy

    import numpy as np

    from ..pipeline.processing import Processing
    from ..pipeline.raw_ring import RawRing
    from ..ticks import TickBlock

    memo: dict = {}

    def chain() -> None:
        if daemon.pipeline is None:
            daemon.build()

    def block() -> TickBlock:
        if "block" not in memo:
            n, nb = 64, len(daemon.vehicle.bogies)
            memo["block"] = TickBlock(np.arange(n, dtype=np.int64), np.zeros((n, daemon.n_channels)),
                                      np.ones((n, nb), bool), np.zeros((n, nb), np.uint8), True)
        return memo["block"]

    def stepped() -> Processing:
        if "probe" not in memo:
            factory = daemon.opts.core_factory
            if factory is not None:
                probe = Processing(daemon.cfg, core=factory(daemon.cfg))
            else:  # a deep copy of the fresh chain (40 ms) instead of building a second one (0.3 s);
                # the kernels are module-level, so the copy warms the ones the real chain calls
                probe = copy.deepcopy(daemon.processing)
            probe.step(block())
            memo["probe"] = probe
        return memo["probe"]

    def diagnosis() -> None:
        probe = stepped()
        probe.estimates()
        probe.diagnose()
        warm = getattr(probe.core, "warm_up_kernels", None)  # a core from core_factory may have none
        if warm is not None:
            warm()

    def raw() -> None:
        ring = RawRing(daemon.n_channels, 8, daemon._scale)
        ring.add(block())
        ring.window(0, 3)

    calls = {"chain": chain, "frames": lambda: daemon.assembler.warm_up(), "core": stepped,
             "diagnosis": diagnosis, "raw": raw, "recordings": _read_a_recording}
    return [(name, calls[name]) for name in GROUP_NAMES if replay or name != "recordings"]


def _read_a_recording() -> None:
    """Write a one-frame BLF file with python-can and read it back with the package's reader."""
    import tempfile

    import can

    from ..frames.recordings import iter_frame_batches, messages_to_batch, write_frames

    with tempfile.TemporaryDirectory(prefix="locomon-prime-") as d:
        path = Path(d) / "one-frame.blf"
        write_frames(path, messages_to_batch([can.Message(timestamp=1.0, arbitration_id=0x100, is_fd=True,
                                                          is_extended_id=False, data=bytes(64), channel=0)]))
        for _ in iter_frame_batches(path):
            pass


def warm_up(daemon, replay: bool = False, say: Callable[..., None] | None = None,
            status: Callable[[str], object] | None = None) -> float:
    """Build the daemon's chain (if not built) and compile or load every kernel it calls; returns
    the seconds taken. When the cache is cold for this config (:func:`missing_groups`), ``say``
    (a logger's ``info``) gets "compiling kernels (first start only)" and one line per group,
    ``status`` (systemd's STATUS=) the group in progress; a warm start says nothing. The groups
    are marked compiled afterwards (not with a test's ``core_factory``: its core is not the daemon's)."""
    t0 = time.perf_counter()
    groups = kernel_groups(daemon, replay)
    names = tuple(name for name, _ in groups)
    cold = missing_groups(daemon.cfg.config_hash, names)
    if cold and say is not None:
        say("compiling kernels (first start only; `locomon-edge prime-cache` does it ahead): %d groups into %s",
            len(groups), cache_dir())
    for k, (name, call) in enumerate(groups, 1):
        t = time.perf_counter()
        if cold and status is not None:
            status(f"compiling kernels {k}/{len(groups)} ({name})")
        call()
        if cold and say is not None:
            say("kernel group %d/%d (%s) ready in %.1f s", k, len(groups), name, time.perf_counter() - t)
    if cold and daemon.opts.core_factory is None:  # another core (tests) compiles other kernels
        mark_compiled(daemon.cfg.config_hash, names)
    return time.perf_counter() - t0


def _daemon_for(cfg, replay: bool):
    from .runtime import Daemon, Options

    return Daemon(cfg, cfg.shell, Options(replay="prime-cache" if replay else None))


# -- the command ---------------------------------------------------------------------------------
def _run_group(args, cfg) -> int:
    """In a child process: build the chain and run one group (the earlier ones load from the cache)."""
    daemon = _daemon_for(cfg, replay=True)
    for name, call in kernel_groups(daemon, replay=True):
        if name in ("chain", args.group):
            call()
        if name == args.group:
            return 0
    return 0


def _child(args, name: str) -> tuple[int, float, float, float, str]:
    """Run group ``name`` in a fresh interpreter: (exit code, wall s, CPU s, peak RSS MiB, stderr tail)."""
    import subprocess
    import tempfile

    cmd = [sys.executable, "-m", "locomon_edge.cli", "--log-level", "WARNING", "prime-cache", "--group", name]
    if args.config:
        cmd += ["--config", str(args.config)]
    t0 = time.perf_counter()
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err)
        _, wstatus, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(wstatus)
        err.seek(0)
        tail = err.read()[-4000:].decode(errors="replace")
    wall = time.perf_counter() - t0
    return proc.returncode, wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024, tail


def main(args) -> int:
    from .process import keep_scipy_out

    keep_scipy_out()  # the kernels must compile as they will in the daemon (shell/process.py)

    from .. import _numba_cache
    from ..config import load_config
    from ..errors import InputError

    cfg = load_config(args.config)
    if args.group:
        return _run_group(args, cfg)
    path = cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write-test.{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise InputError(f"numba cache {path} is not writable ({e.strerror}); run as the service's user "
                         "or set NUMBA_CACHE_DIR") from e
    for gone in _numba_cache.prune_stale(path):
        print(f"removed the numba cache of another code version: {gone}", flush=True)
    todo = GROUP_NAMES if args.force else tuple(missing_groups(cfg.config_hash, GROUP_NAMES, path))
    if not todo:
        print(f"kernels already compiled for {cfg.path} in {path}", flush=True)
        return 0
    print(f"compiling {len(todo)} kernel group(s) for {cfg.path} into {path} "
          f"({'one process' if args.one_process else 'one process each'})", flush=True)
    t0 = time.perf_counter()
    if args.one_process:
        daemon = _daemon_for(cfg, replay=True)
        groups = [g for g in kernel_groups(daemon, replay=True) if g[0] in todo or g[0] == "chain"]
        for k, (name, call) in enumerate(groups, 1):
            t, c = time.perf_counter(), time.process_time()
            call()
            print(f"kernel group {k}/{len(groups)} ({name}): {time.perf_counter() - t:.1f} s, "
                  f"CPU {time.process_time() - c:.1f} s", flush=True)
        import resource

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"peak RSS {peak:.0f} MiB", flush=True)
    else:
        peak = 0.0
        for k, name in enumerate(todo, 1):
            rc, wall, cpu, rss, tail = _child(args, name)
            if rc != 0:
                why = f"killed by signal {-rc}" if rc < 0 else f"exit status {rc}"
                raise InputError(f"kernel group {name} failed ({why}):\n{tail.strip()}")
            peak = max(peak, rss)
            print(f"kernel group {k}/{len(todo)} ({name}): {wall:.1f} s, CPU {cpu:.1f} s, peak RSS {rss:.0f} MiB",
                  flush=True)
    mark_compiled(cfg.config_hash, GROUP_NAMES, path)
    print(f"kernels ready in {time.perf_counter() - t0:.1f} s (peak RSS of one process {peak:.0f} MiB)", flush=True)
    return 0
