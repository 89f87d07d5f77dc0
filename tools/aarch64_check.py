"""The product on aarch64 under qemu user emulation: a Debian arm64 root, the package's wheel with the
registry's aarch64 wheels in a venv inside it, its commands compared with the same ones on this machine.

    python tools/aarch64_check.py                    # full run, prints the figures
    python tools/aarch64_check.py --page             # ... and writes docs/results/aarch64.md and .json
    python tools/aarch64_check.py --quick            # check-config and a 10 s analyze only (CI)
    python tools/aarch64_check.py --root DIR         # the arm64 root's directory (kept and reused)

What it does, as root on a Debian host (every step with a time limit; one line per step):

1. the host packages ``qemu-user-static``, ``binfmt-support``, ``debootstrap`` (installed with
   apt-get unless ``--no-apt``, which names what is missing) and ``qemu-user`` for the instruction
   count (optional); the kernel's binfmt_misc entry for aarch64 enabled, with the ``F`` flag so
   that emulated programs start inside a chroot without a copy of qemu in it;
2. ``debootstrap --arch=arm64 --variant=minbase --include=python3,python3-venv,python3-pip bookworm
   ROOT``, once: a root whose debootstrap finished (no ``ROOT/debootstrap`` left) is reused;
3. the host's pip configuration (the files ``pip config list`` reads, the files it names, the local
   index and find-links directories it names, bind-mounted read-only) and ``/etc/resolv.conf`` into
   the root; the wheel built on the host (``tools/check_install.py``'s builder) and installed with
   ``--only-binary=:all:`` into a fresh venv ``/opt/locomon-edge/.venv`` inside the root;
4. on this machine (x86, the checkout's venv, which has scipy): ``tools/simulate.py`` writes
   ``--duration-s`` seconds of the paper fault case, and ``analyze`` of it writes the x86 report;
5. emulated (aarch64): ``locomon-edge --version``, ``check-config`` (the bundled config), ``analyze``
   of the same recording with an empty numba cache, then again warm; the two reports' estimates
   are compared with the x86 one (section "comparison" below);
6. emulated, full run only: the aarch64 instruction count of two warm analyze runs of recordings of
   different length, through a counting plugin of the dynamically linked ``qemu-aarch64`` (Debian's
   ``qemu-user-static`` has no ``-plugin``): (N_long - N_short) / (T_long - T_short) is the count per
   second of data with the start-up cancelled; then pytest and scipy are installed into the venv
   (after the product's commands, which run without scipy: the tests' oracles need it) and the core
   tests run (``CORE_TESTS``, no CAN and no Zenoh router needed).

Comparison: per estimate (every ``parameters`` and ``combinations`` entry of every bogie and module)
the relative difference ``|a - b| / max(|a|, |b|, |nominal|)``; a value null on one machine and not
on the other, a different set of entries or different alarm events is a mismatch. The pipeline's bit
invariance holds on one machine only (another instruction set rounds differently: fused multiply-add,
vector widths of numpy's loops and BLAS kernels), so the check is the measured maximum over the
identifiable entries against ``--tolerance``. An unidentifiable parameter is reported apart and never
gates: the data fix only its combination with others, so rounding moves it freely (on one x86 machine
too: the tool also runs the x86 analyze with OpenBLAS's ``Prescott`` kernel and reports that spread).

Figures: wall and CPU time and peak RSS of every emulated step (``wait4`` on the child; the RSS is
qemu's process, guest memory plus the translator's, so an upper bound of the program's own), the
numba compile time as cold minus warm analyze wall time (emulated: an upper bound of a real Cortex
core's), the instruction count, the machine, the date and the load average. Exit status 0 when every
step passed and the estimates agree within the tolerance, 1 otherwise, 2 for a bad argument.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

ROOT_DIR = Path(__file__).resolve().parent.parent
RESULTS = ROOT_DIR / "docs" / "results"
PAGE = RESULTS / "aarch64.md"
PAGE_JSON = RESULTS / "aarch64.json"
BEGIN, END = "<!-- aarch64:begin -->", "<!-- aarch64:end -->"
DEFAULT_ROOT = Path("/var/tmp/locomon-aarch64/root")
SCENARIO = ROOT_DIR / "config" / "scenarios" / "paper-fault-case.yaml"
SUITE = "bookworm"
MIRROR = "http://deb.debian.org/debian"
HOST_PACKAGES = {"debootstrap": "debootstrap", "qemu-aarch64-static": "qemu-user-static",
                 "update-binfmts": "binfmt-support"}
COUNTER_PACKAGE = ("qemu-aarch64", "qemu-user")  # dynamically linked: the only one that loads plugins
GUEST_VENV = "/opt/locomon-edge/.venv"
GUEST_WORK = "/var/tmp/locomon-aarch64-run"
GUEST_NUMBA_CACHE = "/var/cache/locomon-numba"
COUNTER_DIR = "/opt/qemu-count"
REPORTS = {"x86": "x86.json", "x86_other_blas": "x86-other-blas.json", "aarch64_cold": "aarch64-0.json",
           "aarch64_warm": "aarch64-1.json"}
OTHER_BLAS_KERNEL = "Prescott"  # OpenBLAS's generic SSE3 kernel instead of the one it picks for the CPU
ROOT_RECORD = "/var/lib/locomon-aarch64-root.json"  # how long this root's debootstrap took
# the core tests: kernels against oracles, the core against its staged twin, RLS against lstsq;
# none needs CAN, a Zenoh router or a daemon
CORE_TESTS = ("tests/locomon_edge/test_core.py", "tests/locomon_edge/test_core_kernel.py",
              "tests/locomon_edge/test_dsp.py", "tests/locomon_edge/estimation")
TEST_SUPPORT = ("tests/__init__.py", "tests/oracles", "tests/locomon_edge/__init__.py", "pyproject.toml")
TEST_EXTRAS = ("pytest", "scipy")  # the tests' runner and oracles; never in the product's venv otherwise
GUEST_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"

# A counting plugin for qemu's TCG plugin API version 1 (QEMU 4.2 to 8.x): the few declarations it
# uses, so that no qemu header is needed. At every translation block's execution an inline add of the
# block's instruction count (a block left early by a fault still counts whole: a negligible excess);
# the total is written at the guest's exit. Threads add to one counter without a lock: the analyze
# runs on one thread, so no add is lost there.
COUNTER_C = r"""
#include <stdint.h>
#include <stddef.h>
#include <stdio.h>
#include <string.h>
typedef uint64_t qemu_plugin_id_t;
struct qemu_plugin_tb;
enum qemu_plugin_op { QEMU_PLUGIN_INLINE_ADD_U64 };
typedef void (*tb_trans_cb_t)(qemu_plugin_id_t id, struct qemu_plugin_tb *tb);
typedef void (*udata_cb_t)(qemu_plugin_id_t id, void *userdata);
void qemu_plugin_register_vcpu_tb_trans_cb(qemu_plugin_id_t id, tb_trans_cb_t cb);
void qemu_plugin_register_vcpu_tb_exec_inline(struct qemu_plugin_tb *tb, enum qemu_plugin_op op,
                                              void *ptr, uint64_t imm);
size_t qemu_plugin_tb_n_insns(const struct qemu_plugin_tb *tb);
void qemu_plugin_register_atexit_cb(qemu_plugin_id_t id, udata_cb_t cb, void *userdata);
__attribute__((visibility("default"))) int qemu_plugin_version = 1;
static uint64_t insns;
static char out_path[4096];
static void on_tb(qemu_plugin_id_t id, struct qemu_plugin_tb *tb) {
    qemu_plugin_register_vcpu_tb_exec_inline(tb, QEMU_PLUGIN_INLINE_ADD_U64, &insns,
                                             qemu_plugin_tb_n_insns(tb));
}
static void on_exit(qemu_plugin_id_t id, void *p) {
    FILE *f = fopen(out_path, "w");
    if (f) { fprintf(f, "%llu\n", (unsigned long long)insns); fclose(f); }
}
__attribute__((visibility("default")))
int qemu_plugin_install(qemu_plugin_id_t id, const void *info, int argc, char **argv) {
    for (int i = 0; i < argc; i++)
        if (strncmp(argv[i], "out=", 4) == 0) snprintf(out_path, sizeof out_path, "%s", argv[i] + 4);
    if (!out_path[0]) return -1;
    qemu_plugin_register_vcpu_tb_trans_cb(id, on_tb);
    qemu_plugin_register_atexit_cb(id, on_exit, NULL);
    return 0;
}
"""


class Failed(Exception):
    """A step that did not pass: one line (plus the output's tail where it helps)."""


@dataclass
class Step:
    name: str
    wall_s: float
    cpu_s: float
    peak_rss_mib: float
    output: str = field(default="", repr=False)
    returncode: int = 0

    def record(self) -> dict:
        return {"name": self.name, "wall_s": round(self.wall_s, 2), "cpu_s": round(self.cpu_s, 2),
                "peak_rss_mib": round(self.peak_rss_mib, 1)}


# ---------------------------------------------------------------- pure parts (tests/tools)

def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="aarch64_check.py", description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=DEFAULT_ROOT,
                    help=f"the Debian arm64 root, built once and reused (default {DEFAULT_ROOT})")
    ap.add_argument("--quick", action="store_true",
                    help="check-config and a 10 s analyze only: no instruction count, no tests")
    ap.add_argument("--duration-s", type=float, default=None,
                    help="seconds of the paper fault case to simulate and analyse (default 30, --quick 10)")
    ap.add_argument("--tolerance", type=float, default=1e-6,
                    help="largest relative difference of an estimate between x86 and aarch64 (default 1e-6)")
    ap.add_argument("--json", type=Path, default=None, help="write the results as JSON here")
    ap.add_argument("--page", action="store_true",
                    help=f"write {PAGE.relative_to(ROOT_DIR)} and {PAGE_JSON.relative_to(ROOT_DIR)}")
    ap.add_argument("--page-from", type=Path, metavar="JSON",
                    help="no run: rewrite the page's block from a results JSON this tool wrote (its "
                         "comparisons recomputed from the analyze reports it names, when they are there)")
    ap.add_argument("--no-apt", action="store_true", help="install no host package; name the missing ones")
    ap.add_argument("--mirror", default=MIRROR, help=f"the Debian mirror for debootstrap (default {MIRROR})")
    a = ap.parse_args(argv)
    if a.duration_s is None:
        a.duration_s = 10.0 if a.quick else 30.0
    if not 6.0 <= a.duration_s <= 600.0:
        ap.error(f"--duration-s {a.duration_s:g}: give 6 to 600 s (the filters settle in the first seconds)")
    if not 0.0 < a.tolerance < 1.0:
        ap.error(f"--tolerance {a.tolerance:g}: give a relative difference between 0 and 1")
    if a.page and a.quick:
        ap.error("--page writes the full run's figures: leave out --quick")
    a.root = Path(os.path.abspath(a.root))
    if a.root == Path("/") or len(a.root.parts) < 3:
        ap.error(f"--root {a.root}: give a directory of its own, such as {DEFAULT_ROOT}")
    if a.root.is_relative_to(ROOT_DIR):
        ap.error(f"--root {a.root} is inside the checkout {ROOT_DIR}: give a directory outside it")
    if a.root.exists() and not a.root.is_dir():
        ap.error(f"--root {a.root}: is a file, not a directory")
    return a


def estimate_table(report: dict) -> dict[str, tuple[float | None, float | None, bool]]:
    """``{"<bogie>.<module>.<name>": (estimate, nominal, identifiable)}`` for every parameter and
    combination entry."""
    out: dict[str, tuple[float | None, float | None, bool]] = {}
    for bogie, modules in sorted((report.get("bogies") or {}).items()):
        for module, m in sorted(modules.items()):
            for part in ("parameters", "combinations"):
                for e in m.get(part) or []:
                    out[f"{bogie}.{module}.{e['name']}"] = (e.get("estimate"), e.get("nominal"),
                                                            bool(e.get("identifiable", True)))
    return out


ALARM_FIELDS = ("id", "kind", "source", "condition", "severity", "state", "bogie", "components", "parameters")


def alarm_keys(report: dict) -> list[tuple]:
    """The alarm events as comparable tuples: the event, the alarm's identity and verdict, and the
    sample indices it was first and last seen at (its estimate, ratio and std are estimates, compared
    as such)."""
    keys = []
    for ev in report.get("alarms") or []:
        al = ev.get("alarm", ev)
        seen = tuple((al.get(k) or {}).get("sample_index") for k in ("first_seen", "last_seen"))
        keys.append((ev.get("event"), *(json.dumps(al.get(k), sort_keys=True) for k in ALARM_FIELDS), seen))
    return keys


def compare_reports(reference: dict, other: dict, tolerance: float) -> dict:
    """Compare ``other``'s estimates and alarms with ``reference``'s.

    Relative difference of an entry: ``|a - b| / max(|a|, |b|, |nominal|)`` (the nominal keeps a
    near-zero contrast from dividing by nothing; both zero is a difference of 0). The tolerance
    applies to the identifiable entries: an unidentifiable parameter (one the regression determines
    only in a combination with others) lies along a direction the data do not fix, so rounding moves
    it freely; its largest difference is reported apart and never gates. ``agree`` is true when both
    name the same entries, every entry is null on both or on neither, the alarm events are the same
    and the largest relative difference of an identifiable entry is at most ``tolerance``.
    """
    ra, rb = estimate_table(reference), estimate_table(other)
    only = sorted(set(ra) ^ set(rb))
    null_mismatch, n, n_unident = [], 0, 0
    worst = {True: (0.0, None), False: (0.0, None)}  # identifiable -> (largest, its entry)
    for key in sorted(set(ra) & set(rb)):
        (a, nominal, ident), (b, _, _) = ra[key], rb[key]
        if (a is None) != (b is None):
            null_mismatch.append(key)
            continue
        if a is None:
            continue
        n, n_unident = n + ident, n_unident + (not ident)
        scale = max(abs(a), abs(b), abs(nominal or 0.0))
        rel = abs(a - b) / scale if scale > 0 else 0.0
        if worst[ident][1] is None or rel > worst[ident][0]:
            worst[ident] = (rel, key)
    alarms_same = alarm_keys(reference) == alarm_keys(other)
    return {"estimates_compared": n, "max_rel_diff": worst[True][0], "worst_estimate": worst[True][1],
            "unidentifiable_compared": n_unident, "unidentifiable_max_rel_diff": worst[False][0],
            "unidentifiable_worst": worst[False][1],
            "entries_on_one_side_only": only, "null_on_one_side_only": null_mismatch,
            "alarm_events": len(reference.get("alarms") or []), "alarms_same": alarms_same,
            "tolerance": tolerance,
            "agree": not only and not null_mismatch and alarms_same and worst[True][0] <= tolerance}


def pip_config_paths(config_list: str, home: Path, environ: dict) -> tuple[list[Path], list[Path]]:
    """The pip configuration's files and the local paths it names, from ``pip config list`` output.

    Returns ``(files, dirs)``: the configuration files pip reads (global, user, ``PIP_CONFIG_FILE``)
    that exist, plus the existing files a value names (``cert``, ``constraint``, ``requirement``);
    and the existing directories a value names (``find-links``, ``file://`` indexes: a ``.../simple``
    index as its parent, where its pages' files lie), each once and none inside another. Only absolute
    paths are taken: a relative one has no meaning inside another root.
    """
    files = [Path("/etc/pip.conf"), Path("/etc/xdg/pip/pip.conf"), home / ".config" / "pip" / "pip.conf",
             home / ".pip" / "pip.conf"]
    if environ.get("PIP_CONFIG_FILE"):
        files.append(Path(environ["PIP_CONFIG_FILE"]))
    for d in environ.get("XDG_CONFIG_DIRS", "").split(":"):
        if d:
            files.append(Path(d) / "pip" / "pip.conf")
    dirs: list[Path] = []
    values = [m.group(1) or m.group(2) or m.group(3) or ""
              for m in re.finditer(r"^[^=\s]+=(?:'(.*)'|\"(.*)\"|(.*))$", config_list, re.M)]
    for key in ("PIP_FIND_LINKS", "PIP_INDEX_URL", "PIP_EXTRA_INDEX_URL", "PIP_CERT", "PIP_CONSTRAINT"):
        if environ.get(key):
            values.append(environ[key])
    for v in values:
        for token in v.split():
            p = token[len("file://"):] if token.startswith("file://") else token
            if not p.startswith("/"):
                continue
            path = Path(p.rstrip("/") or "/")
            if path.is_dir():
                # a local index's pages link to files beside it (``simple/`` and ``files/``)
                dirs.append(path.parent if token.startswith("file://") and path.name == "simple" else path)
            elif path.is_file():
                files.append(path)
    dirs = sorted(set(dirs))
    dirs = [d for d in dirs if not any(d != o and d.is_relative_to(o) for o in dirs)]  # one mount for nested ones
    seen: list[Path] = []
    for f in files:
        if f.is_file() and f not in seen:
            seen.append(f)
    return seen, dirs


def instructions_per_s(counts: dict[float, int]) -> float | None:
    """Instructions per second of data from whole-process counts of runs of different recording
    length ``{duration_s: count}``: the slope between the shortest and the longest, which cancels
    the start-up (imports, config, loading the cached kernels) that both runs share."""
    if len(counts) < 2:
        return None
    lo, hi = min(counts), max(counts)
    return (counts[hi] - counts[lo]) / (hi - lo)


def _fmt(v, unit: str = "", digits: int = 1) -> str:
    if v is None:
        return "null"
    if isinstance(v, float):
        return f"{v:.{digits}f}{unit}"
    return f"{v}{unit}"


def _sci(v) -> str:
    return "null" if v is None else f"{v:.2e}"


def render_block(res: dict) -> str:
    """The results page's generated block (markdown) from the results dictionary."""
    m, v, c = res["machine"], res["versions"], res["comparison"]
    steps = {s["name"]: s for s in res["steps"]}
    lines = [
        f"Measured {res['date_utc']} on {m['cpu']} ({m['cores']} cores, load average "
        f"{' / '.join(f'{x:.2f}' for x in res['load_average_start'])} at the start, "
        f"{' / '.join(f'{x:.2f}' for x in res['load_average_end'])} at the end), "
        f"{v['qemu']}, guest Debian {v['guest_debian']} Python {v['guest_python']}, "
        f"numpy {v['guest_numpy']}, numba {v['guest_numba']}, llvmlite {v['guest_llvmlite']} "
        f"(x86: numpy {v['host_numpy']}, numba {v['host_numba']}); "
        f"`python tools/aarch64_check.py --page`, {res['duration_s']:g} s of the paper fault case.",
        "",
        "| step (emulated unless marked x86) | wall s | CPU s | peak RSS MiB |",
        "|---|---:|---:|---:|",
    ]
    for s in res["steps"]:
        lines.append(f"| {s['name']} | {s['wall_s']:.1f} | {s['cpu_s']:.1f} | {s['peak_rss_mib']:.0f} |")
    ins = res["instructions"]
    cold, warm = steps.get("analyze, empty numba cache"), steps.get("analyze, warm cache")
    lines += [
        "",
        "| figure | value |",
        "|---|---|",
        f"| root | {'reused' if res['root']['reused'] else 'built'}"
        + (f" (its debootstrap took {res['root']['debootstrap_s']:.0f} s)" if res['root']['debootstrap_s']
           else " (its debootstrap time not recorded)") + " |",
        f"| numba compile, emulated (cold minus warm analyze; upper bound) | "
        f"{_fmt(res['numba_compile_upper_bound_s'], ' s')} wall, "
        f"{_fmt(cold and warm and round(cold['cpu_s'] - warm['cpu_s'], 1), ' s')} CPU |",
        f"| analyze peak RSS, cold / warm (qemu's process) | "
        f"{_fmt(cold and cold['peak_rss_mib'], ' MiB', 0)} / {_fmt(warm and warm['peak_rss_mib'], ' MiB', 0)} |",
        f"| identifiable estimates, aarch64 against x86 | {c['estimates_compared']} compared; max relative "
        f"difference {c['max_rel_diff']:.2e} ({c['worst_estimate']}); tolerance {c['tolerance']:g}; "
        f"alarm events {c['alarm_events']}, {'the same' if c['alarms_same'] else 'DIFFERENT'}; "
        f"{'agree' if c['agree'] else 'DO NOT AGREE'} |",
        f"| unidentifiable parameters, aarch64 against x86 (never gating) | {c.get('unidentifiable_compared')} "
        f"compared; max relative difference {_sci(c.get('unidentifiable_max_rel_diff'))} "
        f"({c.get('unidentifiable_worst')}) |",
    ]
    ob = res.get("x86_other_blas_kernel")
    lines += [
        f"| rounding alone: x86 with OPENBLAS_CORETYPE={ob['kernel']} against x86 | identifiable max "
        f"{ob['max_rel_diff']:.2e} ({ob['worst_estimate']}); unidentifiable max "
        f"{ob['unidentifiable_max_rel_diff']:.2e} ({ob['unidentifiable_worst']}); alarms "
        f"{'the same' if ob['alarms_same'] else 'DIFFERENT'} |" if ob else
        "| rounding alone: x86 with another BLAS kernel | null: not measured by this run |",
        f"| aarch64 cold against warm analyze (largest relative difference of any estimate) | "
        f"{_sci(c.get('cold_vs_warm_aarch64'))} |",
        f"| aarch64 instructions per second of data (analyze, warm) | "
        + (f"{ins['per_s_of_data']:.3e}" if ins.get("per_s_of_data") is not None else f"null: {ins['reason']}")
        + " |",
    ]
    if ins.get("per_s_of_data") is not None:
        counts = sorted((float(k), n) for k, n in ins["counts"].items())
        start_up = counts[0][1] - ins["per_s_of_data"] * counts[0][0]  # the line's value at 0 s of data
        lines.append("| whole-process counts (recording s: instructions) | "
                     + ", ".join(f"{k:g} s: {n:.4e}" for k, n in counts)
                     + f"; start-up (the slope's intercept) {start_up:.3e} |")
    t = res["tests"]
    lines.append(f"| core tests under emulation | "
                 + (f"{'' if t.get('passed', True) else 'FAILED: '}{t['summary']} ({', '.join(t['files'])}; "
                    f"scipy and pytest installed for them only)"
                    if t.get("summary") else f"null: {t.get('reason')}") + " |")
    return "\n".join(lines)


def write_results(res: dict, page: Path | None, json_path: Path | None) -> None:
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(res, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    if page is not None:
        from _results import replace_between  # a sibling module in tools/

        replace_between(page, BEGIN, END, render_block(res))


# ---------------------------------------------------------------- processes

def run_measured(name: str, argv: list[str], timeout_s: float, env: dict | None = None,
                 cwd: str | Path | None = None, ok_codes: tuple = (0,)) -> Step:
    """Run ``argv`` to its end (killed with its process group after ``timeout_s``) and measure it:
    wall time, CPU time (user + system) and peak RSS from ``wait4`` on the child."""
    t0 = time.monotonic()
    with tempfile.TemporaryFile() as out:
        try:
            p = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                 env=env, cwd=cwd, start_new_session=True)
        except OSError as e:
            raise Failed(f"{name}: cannot start {argv[0]}: {e.strerror}") from None
        deadline = t0 + timeout_s
        try:
            while True:
                pid, status, ru = os.wait4(p.pid, os.WNOHANG)
                if pid:
                    break
                if time.monotonic() > deadline:
                    raise Failed(f"{name}: no end after {timeout_s:.0f} s: {' '.join(argv)}")
                time.sleep(0.05)
        except BaseException:  # a time limit, or this tool stopped: the child's whole group goes too
            os.killpg(p.pid, signal.SIGKILL)
            os.wait4(p.pid, 0)
            p.returncode = -9
            raise
        p.returncode = rc = os.waitstatus_to_exitcode(status)
        wall = time.monotonic() - t0
        out.seek(0)
        text = out.read().decode("utf-8", errors="replace")
    if rc not in ok_codes:
        raise Failed(f"{name}: exit status {rc}: {' '.join(argv)}\n{text[-3000:]}")
    step = Step(name, wall, ru.ru_utime + ru.ru_stime, ru.ru_maxrss / 1024.0, text, rc)
    print(f"{'ok  ' if rc == 0 else 'FAIL'} {name} ({wall:.1f} s wall, {step.cpu_s:.1f} s CPU, "
          f"{step.peak_rss_mib:.0f} MiB peak)", flush=True)
    return step


def quiet(argv: list[str], timeout_s: float = 60, **kw) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, **kw)
    except subprocess.TimeoutExpired:
        raise Failed(f"no end after {timeout_s:.0f} s: {' '.join(argv)}") from None
    except OSError as e:
        raise Failed(f"cannot run {argv[0]}: {e.strerror}") from None


# ---------------------------------------------------------------- host

def ensure_host(no_apt: bool) -> dict:
    """The host packages and the binfmt_misc entry; returns what the instruction count can use."""
    if platform.machine() not in ("x86_64", "AMD64"):
        raise Failed(f"this tool emulates aarch64 on an x86_64 host; this one is {platform.machine()}")
    if os.geteuid() != 0:
        raise Failed("run it as root: debootstrap, chroot and mount need it")
    missing = sorted({pkg for exe, pkg in HOST_PACKAGES.items() if shutil.which(exe) is None})
    want = list(missing)
    if shutil.which(COUNTER_PACKAGE[0]) is None:
        want.append(COUNTER_PACKAGE[1])
    if want and not no_apt:
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        quiet(["apt-get", "update", "-q"], 600, env=env)  # a failed update still leaves the old lists
        r = quiet(["apt-get", "install", "-y", "-q", "--no-install-recommends", *want], 900, env=env)
        if r.returncode != 0 and missing:
            raise Failed(f"apt-get install {' '.join(want)}: exit status {r.returncode}: {r.stderr.strip()[-500:]}")
        missing = sorted({pkg for exe, pkg in HOST_PACKAGES.items() if shutil.which(exe) is None})
    if missing:
        raise Failed(f"missing host packages: {' '.join(missing)} (apt-get install {' '.join(missing)})")
    binfmt = Path("/proc/sys/fs/binfmt_misc")
    if not (binfmt / "status").exists():
        r = quiet(["mount", "-t", "binfmt_misc", "binfmt_misc", str(binfmt)], 30)
        if r.returncode != 0:
            raise Failed(f"cannot mount binfmt_misc on {binfmt}: {r.stderr.strip()}")
    entry = binfmt / "qemu-aarch64"
    if not entry.exists() or "enabled" not in entry.read_text():
        r = quiet(["update-binfmts", "--enable", "qemu-aarch64"], 60)
        if r.returncode != 0 or not entry.exists():
            raise Failed(f"update-binfmts --enable qemu-aarch64: {r.stderr.strip() or 'no entry'}")
    text = entry.read_text()
    flags = re.search(r"^flags: *(\S*)", text, re.M)
    if "enabled" not in text or not flags or "F" not in flags.group(1):
        raise Failed(f"{entry}: not enabled with the F flag (needed to start aarch64 programs in a chroot): "
                     f"{' '.join(text.split())}")
    return {"counter_qemu": shutil.which(COUNTER_PACKAGE[0]), "gcc": shutil.which("gcc") or shutil.which("cc")}


def mounts_under(root: Path) -> list[str]:
    out = []
    for line in Path("/proc/self/mountinfo").read_text().splitlines():
        point = line.split()[4].replace("\\040", " ")
        if point == str(root) or point.startswith(str(root) + "/"):
            out.append(point)
    return out


def ensure_root(root: Path, mirror: str) -> tuple[bool, float | None]:
    """Build the arm64 root unless a finished one is there: (reused, debootstrap seconds)."""
    done = (root / "usr" / "bin" / "python3").exists() and not (root / "debootstrap").exists()
    built = root / ROOT_RECORD.lstrip("/")
    if done:
        try:
            boot_s = json.loads(built.read_text())["debootstrap_s"]
        except (OSError, ValueError, KeyError, TypeError):
            boot_s = None  # built by hand or by an older version of this tool
        print(f"ok   arm64 root reused: {root}", flush=True)
        return True, boot_s
    if root.exists() and any(root.iterdir()):
        if not (root / "debootstrap").is_dir():
            raise Failed(f"--root {root}: not empty and not a debootstrap root; give an empty or absent directory")
        if mounts_under(root):
            raise Failed(f"--root {root}: an unfinished root with file systems mounted under it "
                         f"({', '.join(mounts_under(root))}); unmount them first")
        print(f"note an unfinished debootstrap in {root}: starting again", flush=True)
        shutil.rmtree(root)
    root.parent.mkdir(parents=True, exist_ok=True)
    step = run_measured("debootstrap arm64 bookworm minbase",
                        ["debootstrap", "--arch=arm64", "--variant=minbase",
                         "--include=python3,python3-venv,python3-pip", SUITE, str(root), mirror], 2400)
    built.write_text(json.dumps({"debootstrap_s": round(step.wall_s, 1), "cpu_s": round(step.cpu_s, 1),
                                 "date_utc": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")}) + "\n")
    return False, step.wall_s


class Mounts:
    """proc, dev and the host's pip directories (read-only) under the root, unmounted at the end."""

    def __init__(self, root: Path, bind_ro: list[Path]):
        self.root, self.bind_ro, self.done = root, bind_ro, []

    def _mount(self, argv: list[str], point: Path) -> None:
        r = quiet(["mount", *argv, str(point)], 30)
        if r.returncode != 0:
            raise Failed(f"mount {' '.join(argv)} {point}: {r.stderr.strip()}")
        self.done.append(point)

    def __enter__(self):
        stale = mounts_under(self.root)
        for point in sorted(stale, reverse=True):  # left by an interrupted run
            quiet(["umount", "-l", point], 30)
        self._mount(["-t", "proc", "proc"], self.root / "proc")
        self._mount(["--bind", "/dev"], self.root / "dev")
        for d in self.bind_ro:
            point = self.root / d.relative_to("/")
            point.mkdir(parents=True, exist_ok=True)
            self._mount(["--bind", str(d)], point)
            r = quiet(["mount", "-o", "remount,bind,ro", str(point)], 30)
            if r.returncode != 0:
                raise Failed(f"remount read-only {point}: {r.stderr.strip()}")
        return self

    def __exit__(self, *exc):
        for point in reversed(self.done):
            r = quiet(["umount", str(point)], 30)
            if r.returncode != 0:
                quiet(["umount", "-l", str(point)], 30)
        self.done = []


def guest_env(extra: dict | None = None) -> dict:
    env = {"PATH": GUEST_PATH, "HOME": "/root", "LANG": "C.UTF-8", "TMPDIR": "/tmp",
           "NUMBA_CACHE_DIR": GUEST_NUMBA_CACHE}
    env.update({k: v for k, v in os.environ.items() if k.startswith("PIP_")})
    env.update(extra or {})
    return env


def in_root(root: Path, *argv: str) -> list[str]:
    return ["chroot", str(root), *argv]


def copy_in(root: Path, src: Path, dst: str | None = None) -> None:
    target = root / (dst or str(src)).lstrip("/")
    target.parent.mkdir(parents=True, exist_ok=True)
    if target.is_symlink() or target.exists():
        target.unlink()
    shutil.copy2(src, target)


def versions_in(root: Path, python: str) -> dict:
    code = ("import sys, numpy, numba, llvmlite, platform; "
            "print(platform.python_version(), numpy.__version__, numba.__version__, llvmlite.__version__, "
            "platform.machine())")
    r = quiet(in_root(root, python, "-c", code), 300, env=guest_env())
    if r.returncode != 0:
        raise Failed(f"the guest's versions: {r.stderr.strip()[-500:]}")
    py, np_, nb, ll, mach = r.stdout.split()
    return {"python": py, "numpy": np_, "numba": nb, "llvmlite": ll, "machine": mach}


def build_counter(root: Path, tools: dict) -> tuple[list[str] | None, str | None]:
    """The x86 qemu-aarch64 with its libraries and the counting plugin under ROOT/opt/qemu-count, so
    that it runs inside the chroot (native x86 code, the guest's paths): ``(argv prefix, None)`` or
    ``(None, why not)``."""
    qemu, cc = tools.get("counter_qemu"), tools.get("gcc")
    if not qemu:
        return None, "no dynamically linked qemu-aarch64 (package qemu-user); qemu-user-static has no -plugin"
    if not cc:
        return None, "no C compiler to build the counting plugin"
    r = quiet([qemu, "-plugin", "help"], 30)
    if "unknown option" in r.stdout + r.stderr:
        return None, f"{qemu} has no -plugin option"
    dest = root / COUNTER_DIR.lstrip("/")
    shutil.rmtree(dest, ignore_errors=True)
    (dest / "lib").mkdir(parents=True)
    src = dest / "count.c"
    src.write_text(COUNTER_C)
    r = quiet([cc, "-shared", "-fPIC", "-O2", "-o", str(dest / "libcount.so"), str(src)], 120)
    if r.returncode != 0:
        return None, f"the counting plugin does not compile: {r.stderr.strip()[-300:]}"
    ldd = quiet(["ldd", qemu], 30)
    loader = None
    for line in ldd.stdout.splitlines():
        m = re.search(r"=>\s*(/\S+)", line) or re.match(r"\s*(/\S+ld-linux\S*)", line)
        if m:
            lib = Path(m.group(1))
            shutil.copy2(lib, dest / "lib" / lib.name)
            if "ld-linux" in lib.name:
                loader = lib.name
    if loader is None:
        return None, f"no dynamic loader in ldd {qemu}"
    shutil.copy2(qemu, dest / "qemu-aarch64")
    return [f"{COUNTER_DIR}/lib/{loader}", "--library-path", f"{COUNTER_DIR}/lib", f"{COUNTER_DIR}/qemu-aarch64",
            "-plugin"], None


def machine() -> dict:
    from _results import cpu_model  # a sibling module in tools/

    return {"cpu": cpu_model(), "cores": os.cpu_count(), "kernel": platform.release(),
            "host": platform.node()}


# ---------------------------------------------------------------- the run

def check(a: argparse.Namespace) -> dict:
    res: dict = {"date_utc": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                 "load_average_start": [round(x, 2) for x in os.getloadavg()], "machine": machine(),
                 "mode": "quick" if a.quick else "full", "duration_s": a.duration_s, "steps": []}
    tools = ensure_host(a.no_apt)
    try:
        import numba
        import numpy

        import scipy  # noqa: F401  (the simulator's)
    except ImportError as e:
        raise Failed(f"the host interpreter {sys.executable} lacks {e.name}: run the tool with the "
                     f"checkout's venv (.venv/bin/python tools/aarch64_check.py)") from None
    qemu_v = quiet(["qemu-aarch64-static", "--version"], 30).stdout.splitlines()[0].strip()
    reused, boot_s = ensure_root(a.root, a.mirror)
    res["root"] = {"path": str(a.root), "reused": reused, "debootstrap_s": boot_s}

    # pip's configuration and the resolver's into the root
    listed = quiet([sys.executable, "-m", "pip", "config", "list"], 120).stdout
    files, dirs = pip_config_paths(listed, Path.home(), dict(os.environ))
    for f in files:
        copy_in(a.root, f)
    copy_in(a.root, Path("/etc/resolv.conf").resolve(), "/etc/resolv.conf")

    work_host = a.root / GUEST_WORK.lstrip("/")
    shutil.rmtree(work_host, ignore_errors=True)
    work_host.mkdir(parents=True)
    import check_install  # a sibling module in tools/

    tmp = Path(tempfile.mkdtemp(prefix="locomon-aarch64-"))
    try:
        wheel = check_install.build_wheel(tmp, sys.executable)
        shutil.copy2(wheel, work_host / wheel.name)
    except check_install.Failed as e:
        raise Failed(f"building the wheel: {e}") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"ok   wheel {wheel.name} built on the host", flush=True)

    # the recordings and the x86 reports, on this machine
    durations = [a.duration_s] if a.quick else [a.duration_s, round(a.duration_s / 3.0, 1)]
    steps = res["steps"]
    for d in durations:
        steps.append(run_measured(f"x86: simulate {d:g} s", [
            sys.executable, str(ROOT_DIR / "tools" / "simulate.py"), str(SCENARIO), "--out",
            str(work_host / f"rec-{d:g}s"), "--duration-s", str(d), "--no-progress"], 900))
    rec = f"{GUEST_WORK}/rec-{a.duration_s:g}s/recording.blf"
    x86_report = work_host / REPORTS["x86"]
    steps.append(run_measured(f"x86: analyze {a.duration_s:g} s", [
        sys.executable, "-m", "locomon_edge", "analyze", str(a.root / rec.lstrip("/")), "--report",
        str(x86_report), "--no-progress"], 1800))
    # the same machine with another BLAS kernel: how far rounding alone moves the estimates
    steps.append(run_measured(f"x86: analyze {a.duration_s:g} s, OPENBLAS_CORETYPE={OTHER_BLAS_KERNEL}", [
        sys.executable, "-m", "locomon_edge", "analyze", str(a.root / rec.lstrip("/")), "--report",
        str(work_host / REPORTS["x86_other_blas"]), "--no-progress"], 1800,
        env={**os.environ, "OPENBLAS_CORETYPE": OTHER_BLAS_KERNEL}))
    res["work_dir"] = str(work_host)

    res["versions"] = {"qemu": qemu_v, "host_python": platform.python_version(), "host_numpy": numpy.__version__,
                       "host_numba": numba.__version__,
                       "guest_debian": (a.root / "etc" / "debian_version").read_text().strip()}
    py, exe = f"{GUEST_VENV}/bin/python", f"{GUEST_VENV}/bin/locomon-edge"
    with Mounts(a.root, dirs):
        shutil.rmtree(a.root / GUEST_VENV.lstrip("/"), ignore_errors=True)
        shutil.rmtree(a.root / GUEST_NUMBA_CACHE.lstrip("/"), ignore_errors=True)
        env = guest_env()
        steps.append(run_measured("python3 -m venv", in_root(a.root, "/usr/bin/python3", "-m", "venv", GUEST_VENV),
                                  600, env))
        steps.append(run_measured("pip install the wheel (aarch64 wheels from the registry)", in_root(
            a.root, py, "-m", "pip", "install", "-q", "--only-binary=:all:", f"{GUEST_WORK}/{wheel.name}"),
            2400, env))
        guest = versions_in(a.root, py)
        if guest["machine"] != "aarch64":
            raise Failed(f"the guest interpreter reports machine {guest['machine']!r}, not aarch64")
        res["versions"].update({f"guest_{k}": v for k, v in guest.items() if k != "machine"})
        where = run_measured("the installed package, without scipy", in_root(a.root, py, "-c", (
            "import locomon_edge, importlib.util as u; print(locomon_edge.__file__); "
            "print('scipy', 'importable' if u.find_spec('scipy') else 'absent')")), 600, env)
        if not where.output.split()[0].startswith(GUEST_VENV) or "scipy absent" not in where.output:
            raise Failed(f"the venv's package or its scipy: {where.output.strip()}")
        steps.append(run_measured("locomon-edge --version", in_root(a.root, exe, "--version"), 600, env))
        steps.append(run_measured("check-config (bundled config)", in_root(a.root, exe, "check-config"), 900, env))
        if not re.search(r"locomon\.yaml: OK", steps[-1].output):
            raise Failed(f"check-config: no 'OK' line:\n{steps[-1].output[-1500:]}")
        for name, which in (("analyze, empty numba cache", "aarch64_cold"), ("analyze, warm cache", "aarch64_warm")):
            out = f"{GUEST_WORK}/{REPORTS[which]}"
            steps.append(run_measured(name, in_root(a.root, exe, "analyze", rec, "--report", out, "--no-progress"),
                                      3600, env))
        cold, warm = steps[-2], steps[-1]
        res["numba_compile_upper_bound_s"] = round(cold.wall_s - warm.wall_s, 1)
        res["numba_compile_cpu_upper_bound_s"] = round(cold.cpu_s - warm.cpu_s, 1)  # less load-dependent
        res.update(comparisons(work_host, a.tolerance))

        res["instructions"] = {"per_s_of_data": None, "reason": "not measured by --quick"}
        res["tests"] = {"reason": "not run by --quick"}
        if not a.quick:
            res["instructions"] = count_instructions(a.root, tools, durations, env, steps)
            res["tests"] = core_tests(a.root, py, env, steps)
    res["steps"] = [s.record() for s in steps]
    res["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    return res


def comparisons(work: Path, tolerance: float) -> dict:
    """The comparisons of the reports in ``work`` (``REPORTS``): aarch64 warm against x86 (gating),
    x86 with another BLAS kernel against x86 (rounding alone, on one machine), aarch64 cold against
    warm (the cache must not change a bit)."""
    try:
        r = {k: json.loads((work / name).read_text()) for k, name in REPORTS.items()
             if k != "x86_other_blas" or (work / name).is_file()}
    except (OSError, ValueError) as e:
        raise Failed(f"the analyze reports in {work}: {e}") from None
    out = {"comparison": compare_reports(r["x86"], r["aarch64_warm"], tolerance),
           "x86_other_blas_kernel": None}
    if "x86_other_blas" in r:
        out["x86_other_blas_kernel"] = {**compare_reports(r["x86"], r["x86_other_blas"], tolerance),
                                        "kernel": OTHER_BLAS_KERNEL}
    cw = compare_reports(r["aarch64_cold"], r["aarch64_warm"], 0.0)
    out["comparison"]["cold_vs_warm_aarch64"] = max(cw["max_rel_diff"], cw["unidentifiable_max_rel_diff"])
    return out


def count_instructions(root: Path, tools: dict, durations: list[float], env: dict, steps: list) -> dict:
    prefix, why = build_counter(root, tools)
    if prefix is None:
        print(f"note no instruction count: {why}", flush=True)
        return {"per_s_of_data": None, "reason": why}
    counts: dict[float, int] = {}
    for d in durations:
        out = f"{GUEST_WORK}/count-{d:g}s.txt"
        steps.append(run_measured(f"analyze {d:g} s, warm, under the counting qemu", in_root(
            root, *prefix, f"{COUNTER_DIR}/libcount.so,out={out}", f"{GUEST_VENV}/bin/python", "-m", "locomon_edge",
            "analyze", f"{GUEST_WORK}/rec-{d:g}s/recording.blf", "--report", f"{GUEST_WORK}/count-{d:g}s.json",
            "--no-progress"), 3600, env))
        try:
            counts[d] = int((root / out.lstrip("/")).read_text())
        except (OSError, ValueError) as e:
            return {"per_s_of_data": None, "reason": f"the counting plugin wrote no count ({e})"}
    return {"per_s_of_data": instructions_per_s(counts), "counts": {f"{k:g}": v for k, v in counts.items()},
            "reason": None, "how": "aarch64 instructions of whole analyze processes counted per executed "
                                   "translation block by a qemu TCG plugin; slope between two recording lengths"}


def core_tests(root: Path, py: str, env: dict, steps: list) -> dict:
    steps.append(run_measured("pip install pytest scipy (for the tests only)", in_root(
        root, py, "-m", "pip", "install", "-q", "--only-binary=:all:", *TEST_EXTRAS), 2400, env))
    dest = root / GUEST_WORK.lstrip("/") / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for rel in (*TEST_SUPPORT, *CORE_TESTS):  # the tests only: the package is the installed one
        s, t = ROOT_DIR / rel, dest / rel
        t.parent.mkdir(parents=True, exist_ok=True)
        shutil.copytree(s, t, ignore=ignore) if s.is_dir() else shutil.copy2(s, t)
    step = run_measured("pytest the core tests", in_root(
        root, "/bin/sh", "-c", f"cd {GUEST_WORK}/src && exec {py} -m pytest -q -p no:cacheprovider "
                               + " ".join(CORE_TESTS)), 3600, env, ok_codes=(0, 1))
    steps.append(step)
    lines = step.output.strip().splitlines()
    summary = next((x.strip("= ") for x in reversed(lines) if re.search(r"\d+ (passed|failed)", x)),
                   lines[-1] if lines else "no output")
    if step.returncode != 0:  # the page is still written; the exit status says it
        print(f"FAIL the core tests under emulation: {summary}\n{step.output[-3000:]}", flush=True)
    return {"summary": summary, "files": list(CORE_TESTS), "passed": step.returncode == 0}


def _stop(signum, frame):
    raise KeyboardInterrupt  # so that the mounts under the root are undone on the way out


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    signal.signal(signal.SIGTERM, _stop)
    if a.page_from:
        try:
            res = json.loads(a.page_from.read_text(encoding="utf-8"))
            work = Path(res.get("work_dir") or a.root / GUEST_WORK.lstrip("/"))
            if all((work / REPORTS[k]).is_file() for k in ("x86", "aarch64_cold", "aarch64_warm")):
                res.update(comparisons(work, res["comparison"]["tolerance"]))
                res["passed"] = res["comparison"]["agree"] and res["tests"].get("passed", True)
                a.page_from.write_text(json.dumps(res, indent=1, sort_keys=True) + "\n", encoding="utf-8")
            write_results(res, PAGE, None)
        except (OSError, ValueError, KeyError, TypeError, Failed) as e:
            print(f"aarch64_check: --page-from {a.page_from}: not a results file of this tool ({e!r})", file=sys.stderr)
            return 1
        print(f"{PAGE.relative_to(ROOT_DIR)} rewritten from {a.page_from}")
        return 0
    t0 = time.monotonic()
    try:
        res = check(a)
    except Failed as e:
        print(f"aarch64_check: FAIL {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("aarch64_check: interrupted", file=sys.stderr)
        return 1
    res["total_wall_s"] = round(time.monotonic() - t0, 1)
    c = res["comparison"]
    print(f"estimates: {c['estimates_compared']} compared with x86, max relative difference {c['max_rel_diff']:.2e} "
          f"({c['worst_estimate']}), tolerance {c['tolerance']:g}; alarms {'same' if c['alarms_same'] else 'DIFFER'}")
    print(f"numba compile (emulated, upper bound): {res['numba_compile_upper_bound_s']} s; instructions per s of "
          f"data: {res['instructions'].get('per_s_of_data') or 'null (' + str(res['instructions']['reason']) + ')'}")
    res["passed"] = ok = c["agree"] and res["tests"].get("passed", True)
    write_results(res, PAGE if a.page else None, a.json or (PAGE_JSON if a.page else None))
    print(f"aarch64 check {'passed' if ok else 'FAILED'} in {res['total_wall_s']:.0f} s")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
