"""tools/bench.py: the check fails only on ratio figures below half their baseline; the quick run
writes valid JSON naming every figure of issue 7 (measured or with the reason it was not).
Not a timed test: no figure's value is asserted beyond being a finite positive number."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

_env = dict(os.environ)
import bench  # noqa: E402  (its bench_rls import pins BLAS threads in os.environ: undo for other tests)

os.environ.clear()
os.environ.update(_env)


def _figures(**over):
    fig = {k: 1.0 for k in bench.TARGETS}
    fig.update(rls_speedup_vs_padasip=100.0, rls_peak_fraction=0.4, core_x_realtime=300.0, simulate_108s_s=10.0)
    fig.update(over)
    return fig


def test_check_fails_only_when_a_ratio_falls_below_half(tmp_path):
    base = tmp_path / "base.json"
    base.write_text(json.dumps(_figures()))
    assert bench.check(_figures(rls_speedup_vs_padasip=50.0), base) == []  # exactly half: passes
    bad = bench.check(_figures(rls_speedup_vs_padasip=49.0), base)
    assert len(bad) == 1 and "rls_speedup_vs_padasip" in bad[0]
    assert bench.check(_figures(core_x_realtime=100.0, rls_peak_fraction=0.1), base) != []
    # absolute times are never checked, however much worse
    slow = _figures(simulate_108s_s=1e6, daemon_cpu_pct=1e3, latency_p99_ms=1e4, core_us_per_sample=1e5)
    assert bench.check(slow, base) == []
    # a figure missing on either side is not a failure (e.g. vcan not measured on the host)
    assert bench.check({k: v for k, v in _figures().items() if k != "core_x_realtime"}, base) == []
    assert set(bench.RATIO_KEYS) <= set(bench.TARGETS)
    assert not {"simulate_108s_s", "daemon_cpu_pct", "latency_p99_ms", "rss_mib"} & set(bench.RATIO_KEYS)


def test_main_exit_status_follows_the_check(tmp_path, monkeypatch):
    base = tmp_path / "base.json"
    base.write_text(json.dumps({"figures": _figures()}))  # a wrapped baseline is read too
    fig = _figures(machine={"python": "3", "cores": 2}, started_utc="t", not_measured={})
    monkeypatch.setattr(bench, "run", lambda *a, **k: dict(fig))
    out = tmp_path / "out.json"
    assert bench.main(["--check", str(base), "--json", str(out)]) == 0
    assert json.loads(out.read_text())["rls_speedup_vs_padasip"] == 100.0
    fig["rls_speedup_vs_numpy"] = 0.2
    assert bench.main(["--check", str(base)]) == 1


def test_table_marks_targets_and_unmeasured():
    fig = _figures(core_x_realtime=100.0, not_measured={"vcan_receive_ratio": "no guest"})
    del fig["vcan_receive_ratio"]
    rows = {r.split("|")[1].strip(): r for r in bench.table(fig)[2:]}
    assert set(rows) == {f"`{k}`" for k in bench.TARGETS}
    assert "| NO |" in rows["`core_x_realtime`"] and "| yes |" in rows["`rls_speedup_vs_padasip`"]
    assert "not measured: no guest" in rows["`vcan_receive_ratio`"]
    # the Pi 4 estimate slows rates and lengthens times by the stated factors
    lo, hi = bench.PI4_SLOWDOWN
    assert bench.pi4_estimate("core_x_realtime", 300.0) == f"{bench._fmt(300 / hi)}-{bench._fmt(300 / lo)}"
    assert bench.pi4_estimate("daemon_cpu_pct", 2.0) == f"{bench._fmt(2 * lo)}-{bench._fmt(2 * hi)}"
    w = bench.BLOCK_WAIT_MS  # only the latency beyond the block's fill time scales with the CPU
    assert bench.pi4_estimate("latency_p99_ms", w + 2.0) == f"{bench._fmt(w + 2 * lo)}-{bench._fmt(w + 2 * hi)}"


def test_results_table_goes_between_the_markers_only(tmp_path):
    page = tmp_path / "performance.md"
    page.write_text("# x\n\n## Performance\n\nintro\n<!-- bench:begin -->\nold\n<!-- bench:end -->\n\n## Next\nkeep\n")
    bench.write_page(page, ["| a |", "| b |"])
    text = page.read_text()
    assert "old" not in text and "| a |\n| b |" in text and text.endswith("## Next\nkeep\n") and "intro" in text


def test_default_results_page_has_the_bench_markers():
    page = bench.RESULTS_DIR / "performance.md"
    assert page == ROOT / "docs" / "results" / "performance.md"
    text = page.read_text()
    assert text.count("<!-- bench:begin -->") == 1 and text.count("<!-- bench:end -->") == 1


def test_a_page_without_markers_is_one_clear_error(tmp_path):
    page = tmp_path / "performance.md"
    page.write_text("# no markers\n")
    with pytest.raises(SystemExit, match="no <!-- bench:begin --> ... <!-- bench:end --> markers"):
        bench.write_page(page, ["| a |"])
    assert page.read_text() == "# no markers\n"


@pytest.mark.slow
def test_quick_run_writes_json_with_every_figure(tmp_path):
    out = tmp_path / "bench.json"
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "bench.py"), "--quick", "--skip", "daemon",
                           "--skip", "analyze", "--json", str(out)], capture_output=True, text=True, timeout=600,
                          cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    fig = json.loads(out.read_text())
    for key in bench.TARGETS:  # every figure: measured, or the reason it was not
        assert key in fig or key in fig["not_measured"], key
    for key in ("rls_speedup_vs_padasip", "rls_speedup_vs_numpy", "rls_peak_fraction", "core_us_per_sample",
                "core_x_realtime", "simulate_108s_s"):
        assert isinstance(fig[key], float) and math.isfinite(fig[key]) and fig[key] > 0, key
    assert fig["not_measured"]["daemon_cpu_pct"].startswith("skipped")
    assert fig["machine"]["cores"] >= 1 and "cpu" in fig["machine"]
    assert "| `core_x_realtime` |" in proc.stdout


def test_skip_simulate_skips_everything_that_needs_the_recording(tmp_path):
    out = tmp_path / "bench.json"
    assert bench.main(["--skip", "rls", "--skip", "simulate", "--json", str(out)]) == 0
    fig = json.loads(out.read_text())
    for key in bench.TARGETS:
        assert key in fig["not_measured"], key
    assert fig["not_measured"]["simulate_108s_s"].startswith("skipped")


def test_thread_cpu_puts_a_busy_worker_outside_the_main_thread():
    import threading
    import time

    done = threading.Event()

    def spin_then_wait():
        end = time.thread_time() + 0.3
        while time.thread_time() < end:
            pass
        done.wait(30)

    before = bench.proc_thread_cpu_s(os.getpid())
    t = threading.Thread(target=spin_then_wait)
    t.start()
    try:
        deadline = time.monotonic() + 30
        while bench.proc_thread_cpu_s(os.getpid()).get(t.native_id, 0.0) < 0.25 and time.monotonic() < deadline:
            time.sleep(0.05)
        after = bench.proc_thread_cpu_s(os.getpid())
    finally:
        done.set()
        t.join()
    assert t.native_id not in before and after[t.native_id] >= 0.25
    assert after[os.getpid()] - before[os.getpid()] < 0.15  # the main thread only polled


def test_rss_parts_add_up_to_the_resident_size():
    import numpy as np

    a = np.ones(64 * 1024 * 1024 // 8)  # 64 MiB of anonymous memory, touched
    parts = bench.proc_rss_parts_mib(os.getpid())
    assert parts["rss_anon_mib"] >= 60.0
    assert abs(parts["rss_anon_mib"] + parts["rss_file_mib"] + parts.get("rss_shmem_mib", 0.0)
               - parts["rss_now_mib"]) < 2.0
    del a
