"""Cold start of the daemon, measured: time, CPU and peak memory of compiling the numba kernels.

    python tools/cold_start.py [--json OUT] [--page] [--one-process]

Each run is a real process with its own empty ``NUMBA_CACHE_DIR``, measured by ``os.wait4`` (peak
RSS is the largest of the process and every child it waited for, as ``/usr/bin/time -v`` gives):

* ``daemon_cold``: ``locomon-edge run --replay REC --speed max`` on an empty cache (every kernel
  compiled in the daemon's own process: what a start without prime-cache costs);
* ``prime_cache_cold``: ``locomon-edge prime-cache`` on an empty cache (one kernel group per
  process, the unit's ``ExecStartPre``); ``--one-process`` adds ``prime_cache_one_process_cold``;
* ``prime_cache_warm``: the same command again (the check that finds the cache primed);
* ``daemon_warm``: the daemon on the primed cache, and whether it wrote any cache file (it must not).

The recording is 5 s of the paper fault case (tools/simulate.py). ``--page`` writes the table into
docs/results/cold-start.md between its markers and the figures into docs/results/cold_start.json
(read by tests/e2e/test_systemd_unit.py against the unit's ``MemoryMax``). Wall times depend on
the machine's load, stated with them; CPU times much less.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _results import RESULTS_DIR, cpu_model, replace_between

from locomon_edge.zsession import free_port, tcp

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
CONFIG = ROOT / "config" / "locomon.yaml"
UNIT = ROOT / "systemd" / "locomon-edge.service"
PAGE = RESULTS_DIR / "cold-start.md"
JSON_OUT = RESULTS_DIR / "cold_start.json"
BEGIN, END = "<!-- cold-start:begin -->", "<!-- cold-start:end -->"


def machine() -> dict:
    info = {"python": platform.python_version(), "cores": os.cpu_count(), "cpu": cpu_model()}
    from importlib.metadata import version

    info["numba"] = version("numba")
    return info


def measure(argv: list[str], env: dict, log: Path) -> dict:
    """Run ``argv``; its exit code, wall s, CPU s (user + system, waited children included), peak RSS MiB."""
    t0 = time.perf_counter()
    with open(log, "wb") as out:
        p = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, env=env,
                             cwd=str(ROOT))
        _, status, ru = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    return {"rc": p.returncode, "wall_s": round(time.perf_counter() - t0, 1),
            "cpu_s": round(ru.ru_utime + ru.ru_stime, 1), "peak_rss_mib": round(ru.ru_maxrss / 1024, 1)}


def cache_files(path: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(path)): (p.stat().st_mtime_ns, p.stat().st_size) for p in path.rglob("*") if p.is_file()}


def memory_max_mib(unit: Path = UNIT) -> float | None:
    m = re.search(r"^MemoryMax=(\d+)([KMG]?)\s*$", unit.read_text(), re.M)
    if not m:
        return None
    return int(m.group(1)) * {"K": 1 / 1024, "M": 1, "G": 1024, "": 1 / 2**20}[m.group(2)]


def run_all(work: Path, one_process: bool) -> dict:
    env0 = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "NUMBA_CACHE_DIR")}
    sim = work / "sim"
    subprocess.run([PY, str(ROOT / "tools" / "simulate.py"), str(ROOT / "config" / "scenarios" / "paper-fault-case.yaml"),
                    "--out", str(sim), "--duration-s", "5", "--no-progress"], check=True, capture_output=True,
                   timeout=900)
    rec = sim / "recording.blf"
    cli = [PY, "-m", "locomon_edge.cli"]

    def daemon(cache: Path, name: str) -> dict:
        env = {**env0, "NUMBA_CACHE_DIR": str(cache)}
        log = work / f"{name}.log"
        got = measure([*cli, "run", "--config", str(CONFIG), "--replay", str(rec), "--speed", "max", "--fresh",
                       "--state-dir", str(work / f"state-{name}"), "--zenoh-listen", tcp(free_port())], env, log)
        text = log.read_text(errors="replace")
        for key, pat in (("kernels_ready_s", r"kernels ready in ([0-9.]+) s"), ("ready_s", r"INFO \S+: ready in ([0-9.]+) s")):
            m = re.search(pat, text)
            got[key] = float(m.group(1)) if m else None
        got["logged_compiling"] = "compiling kernels (first start only" in text
        return got

    def prime(cache: Path, name: str, *extra: str) -> dict:
        env = {**env0, "NUMBA_CACHE_DIR": str(cache)}
        log = work / f"{name}.log"
        got = measure([*cli, "prime-cache", "--config", str(CONFIG), *extra], env, log)
        text = log.read_text(errors="replace")
        got["groups"] = [{"group": g, "wall_s": float(w), "cpu_s": float(c), "peak_rss_mib": float(r)}
                         for g, w, c, r in re.findall(
                             r"kernel group \d+/\d+ \((\w+)\): ([0-9.]+) s, CPU ([0-9.]+) s, peak RSS ([0-9.]+) MiB", text)]
        got["said_warm"] = "already compiled" in text
        return got

    out: dict = {"machine": machine(), "load_avg_start": round(os.getloadavg()[0], 2)}
    print("daemon, cold ...", flush=True)
    out["daemon_cold"] = daemon(work / "cache-daemon", "daemon_cold")
    print(f"  {out['daemon_cold']}\nprime-cache, cold ...", flush=True)
    cache = work / "cache-prime"
    out["prime_cache_cold"] = prime(cache, "prime_cache_cold")
    print(f"  {out['prime_cache_cold']}\nprime-cache, warm ...", flush=True)
    out["prime_cache_warm"] = prime(cache, "prime_cache_warm")
    (digest_dir,) = [d for d in cache.iterdir() if d.is_dir()]
    before = cache_files(digest_dir)
    print(f"  {out['prime_cache_warm']}\ndaemon, warm ...", flush=True)
    out["daemon_warm"] = daemon(cache, "daemon_warm")
    after = cache_files(digest_dir)
    out["daemon_warm"]["cache_files_written"] = sorted(k for k in after if before.get(k) != after[k])
    print(f"  {out['daemon_warm']}", flush=True)
    if one_process:
        print("prime-cache --one-process, cold ...", flush=True)
        out["prime_cache_one_process_cold"] = prime(work / "cache-one", "prime_cache_one_process_cold", "--one-process")
        print(f"  {out['prime_cache_one_process_cold']}", flush=True)
    out["load_avg_end"] = round(os.getloadavg()[0], 2)
    out["memory_max_mib"] = memory_max_mib()
    out["date"] = time.strftime("%Y-%m-%d", time.gmtime())
    for k, v in out.items():
        if isinstance(v, dict) and v.get("rc") not in (None, 0):
            raise SystemExit(f"cold_start: {k} failed with exit code {v['rc']} (log in {work})")
    return out


def table(r: dict) -> str:
    m = r["machine"]
    lines = [f"machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}, numba {m['numba']}; "
             f"load average {r['load_avg_start']} at start, {r['load_avg_end']} at end; run {r['date']}. "
             f"Unit `MemoryMax`: {r['memory_max_mib']:.0f} MiB.", "",
             "| run | wall s | CPU s | peak RSS MiB | headroom to MemoryMax | notes |", "|---|---|---|---|---|---|"]
    notes = {
        "daemon_cold": lambda x: f"kernels ready {x['kernels_ready_s']} s, READY {x['ready_s']} s; "
                                 f"logged 'compiling kernels': {x['logged_compiling']}",
        "prime_cache_cold": lambda x: "one process per group: " + ", ".join(
            f"{g['group']} {g['cpu_s']} s CPU / {g['peak_rss_mib']:.0f} MiB" for g in x["groups"]),
        "prime_cache_one_process_cold": lambda x: "every group in one process",
        "prime_cache_warm": lambda x: f"found the cache primed: {x['said_warm']}",
        "daemon_warm": lambda x: f"READY {x['ready_s']} s; logged 'compiling kernels': {x['logged_compiling']}; "
                                 f"cache files written: {len(x['cache_files_written'])}",
    }
    mm = r["memory_max_mib"]
    for key in ("daemon_cold", "prime_cache_cold", "prime_cache_one_process_cold", "prime_cache_warm", "daemon_warm"):
        if key not in r:
            continue
        x = r[key]
        head = f"{(mm - x['peak_rss_mib']) / mm:.0%}" if mm else "-"
        lines.append(f"| `{key}` | {x['wall_s']} | {x['cpu_s']} | {x['peak_rss_mib']:.0f} | {head} | {notes[key](x)} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--page", action="store_true", help="write docs/results/cold-start.md and cold_start.json")
    ap.add_argument("--one-process", action="store_true", help="also measure prime-cache --one-process, cold")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="locomon-cold-") as d:
        r = run_all(Path(d), args.one_process)
    text = table(r)
    print(text)
    if args.json:
        args.json.write_text(json.dumps(r, indent=1) + "\n")
    if args.page:
        replace_between(PAGE, BEGIN, END, text)
        JSON_OUT.write_text(json.dumps(r, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
