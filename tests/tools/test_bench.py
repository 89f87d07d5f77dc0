"""tools/bench.py: the check fails on ratio figures below half their baseline and on instruction
counts above their baseline's tolerance; the quick run writes valid JSON naming every figure
(measured or with the reason it was not). Not a timed test: no figure's value is asserted beyond
being a finite positive number (or, for the callgrind count, within orders of magnitude)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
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
                           "--skip", "analyze", "--skip", "callgrind", "--json", str(out)], capture_output=True,
                          text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    fig = json.loads(out.read_text())
    for key in bench.TARGETS:  # every figure: measured, or the reason it was not
        assert key in fig or key in fig["not_measured"], key
    for key in ("rls_speedup_vs_padasip", "rls_speedup_vs_numpy", "rls_peak_fraction", "rls_update_one_us",
                "core_us_per_sample", "core_x_realtime", "simulate_run_s", "simulate_run_wall_s"):
        assert isinstance(fig[key], float) and math.isfinite(fig[key]) and fig[key] > 0, key
    assert fig["not_measured"]["daemon_cpu_pct"].startswith("skipped")
    assert fig["not_measured"]["daemon_instructions_per_s"].startswith("skipped")
    # the 12 s run is not scaled to the 108 s case: start-up would be multiplied with it
    assert "simulate_108s_s" not in fig and "not scaled" in fig["not_measured"]["simulate_108s_s"]
    assert set(fig["load_avg_by_stage"]) >= {"rls", "simulate", "core"}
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


# ----------------------------------------------------------------------------------------------
# instruction counts (tools/bench_callgrind.py) and their gate

import bench_callgrind  # noqa: E402

_CALLGRIND_DUMP = """# callgrind format
version: 1
creator: callgrind-3.19.0
pid: 4242
cmd:  python tools/bench_callgrind.py core
part: 1
desc: Trigger: Client Request
positions: line
events: Ir
summary: 243928834

fn=(1) main
0 243928834
totals: 243929038
"""


def test_callgrind_totals_are_read_from_the_dump():
    assert bench_callgrind.parse_totals(_CALLGRIND_DUMP) == {"Ir": 243929038}
    # an older file with only a summary line, and several events
    assert bench_callgrind.parse_totals("events: Ir Dr\nsummary: 10 4\n") == {"Ir": 10, "Dr": 4}
    for bad in ("", "events: Ir\n", "totals: 12\n", "events: Ir\ntotals:\n"):
        with pytest.raises(ValueError):
            bench_callgrind.parse_totals(bad)


_SPLIT_DUMP = """# callgrind format
positions: line
events: Ir

ob=(1) /usr/lib/libpython3.11.so.1.0
fl=(1) ceval.c
fn=(1) _PyEval_EvalFrameDefault
10 700
+2 300
cob=(2) ???
cfi=(2) ???
cfn=(2) 0x0000000021a4b000
calls=3 0
* 5000
-1 100
ob=(2)
fl=(2)
fn=(2)
0 5000
ob=(3) /site-packages/numpy/_core/_multiarray_umath.so
fl=(3) ctors.c
fn=(3) PyArray_NewFromDescr_int
5 40
totals: 6140
"""


def test_callgrind_split_by_object_counts_each_instruction_once():
    split = bench_callgrind.self_cost_by_part(_SPLIT_DUMP)
    # the call's inclusive 5000 is charged once, to the kernel's own lines (an object named where
    # its id first appears, in a cob= line); the interpreter keeps its own 700 + 300 + 100
    assert split["numba kernels (compiled code)"] == 5000
    assert split["CPython interpreter"] == 1100
    assert split["numpy"] == 40
    assert sum(split.values()) == bench_callgrind.parse_totals(_SPLIT_DUMP)["Ir"]


def test_read_window_takes_the_window_dump_and_refuses_a_native_run(tmp_path):
    (tmp_path / "callgrind.out.4242").write_text("events: Ir\nsummary: 18446744073465608073\ntotals: 12080\n")
    (tmp_path / "callgrind.out.4242.1").write_text(_CALLGRIND_DUMP)
    (tmp_path / "callgrind.out.4242.2").write_text("not callgrind output")
    marker = tmp_path / "window.json"
    marker.write_text(json.dumps({"si_on": 3009, "si_off": 6009, "window_wall_s": 12.5, "on_valgrind": 1}))
    assert bench_callgrind.read_window(tmp_path, marker) == (243929038, 3009, 6009, 12.5)
    marker.write_text(json.dumps({"si_on": 3009, "si_off": 6009, "on_valgrind": 0}))
    with pytest.raises(RuntimeError, match="outside valgrind"):
        bench_callgrind.read_window(tmp_path, marker)
    with pytest.raises(RuntimeError, match="no marker"):
        bench_callgrind.read_window(tmp_path, tmp_path / "missing.json")


def test_counts_per_second_of_data_and_per_tick():
    r = bench_callgrind.per_unit(300_000_000, 3009, 6009, 1000.0)
    assert r["ticks"] == 3000 and r["seconds_of_data"] == 3.0
    assert r["instructions_per_s"] == 100_000_000 and r["instructions_per_tick"] == 100_000
    with pytest.raises(ValueError, match="empty window"):
        bench_callgrind.per_unit(1, 10, 10, 1000.0)
    assert bench_callgrind.spread([100.0, 103.0, 101.0]) == pytest.approx(3.0 / 101.0)
    assert bench_callgrind.spread([100.0]) is None
    # f = I / (IPC x clock): 1e8 instructions/s at IPC 2 and 1 on a 1.5 GHz core
    assert bench_callgrind.pi4_core_fraction(1.5e8, (1.0, 2.0), 1.5e9) == pytest.approx((0.05, 0.1))


def test_client_requests_are_harmless_outside_valgrind(tmp_path):
    if os.uname().machine != "x86_64":
        pytest.skip("the client request is x86_64 code")
    req = bench_callgrind.ClientRequests()
    assert req.running_on_valgrind() == 0 and req(bench_callgrind.DUMP_STATS) == 0
    win = bench_callgrind.Window(100, 200, tmp_path / "w.json")
    for si in (9, 99, 109, 150, 209, 219):
        win.at(si)
    assert json.loads((tmp_path / "w.json").read_text())["si_on"] == 109
    m = json.loads((tmp_path / "w.json").read_text())
    assert (m["si_on"], m["si_off"], m["on_valgrind"]) == (109, 209, 0)


def _costs(**over):
    fig = _figures(daemon_instructions_per_s=1.0e8, core_instructions_per_tick=8.0e4,
                   cost_method={"window_samples": [3000, 6000], "numba_cpu_name": "haswell", "numba": "0.68.1"})
    fig.update(over)
    return fig


def test_check_gates_instruction_counts_tightly_and_only_upward(tmp_path):
    base = tmp_path / "base.json"
    base.write_text(json.dumps(_costs()))
    tol = bench_callgrind.DEFAULT_TOLERANCE
    assert bench.check(_costs(daemon_instructions_per_s=1.0e8 * (1 + tol) * 0.999), base) == []
    bad = bench.check(_costs(daemon_instructions_per_s=1.0e8 * (1 + tol) * 1.001), base)
    assert len(bad) == 1 and "daemon_instructions_per_s" in bad[0]
    assert len(bench.check(_costs(core_instructions_per_tick=9.0e4), base)) == 1
    notes = []
    assert bench.check(_costs(core_instructions_per_tick=4.0e4), base, notes) == []  # cheaper never fails
    assert any("refresh the baseline" in n for n in notes)
    # a daemon that fell behind the replay under valgrind counted other wake-ups: not compared
    notes = []
    assert bench.check(_costs(daemon_instructions_per_s=2e8, daemon_callgrind_kept_up=False), base, notes) == []
    assert any("fell behind" in n for n in notes)
    assert len(bench.check(_costs(core_instructions_per_tick=9e4, daemon_callgrind_kept_up=False), base)) == 1
    # the baseline's own tolerance wins
    base.write_text(json.dumps(_costs(cost_tolerance=0.20)))
    assert bench.check(_costs(core_instructions_per_tick=9.0e4), base) == []


def test_check_compares_counts_only_when_measured_the_same_way(tmp_path):
    base = tmp_path / "base.json"
    base.write_text(json.dumps(_costs()))
    notes = []
    other = _costs(daemon_instructions_per_s=5e8, cost_method={"window_samples": [3000, 6000],
                                                               "numba_cpu_name": "haswell", "numba": "0.69.0"})
    assert bench.check(other, base, notes) == []
    assert len(notes) == 1 and "measured differently" in notes[0] and "0.69.0" in notes[0]
    # valgrind missing: the counts are null with their reason, the reason is printed, nothing fails
    fig = {k: v for k, v in _costs().items() if k not in bench.COST_KEYS}
    fig["not_measured"] = {k: "valgrind is not installed" for k in bench.COST_KEYS}
    notes = []
    assert bench.check(fig, base, notes) == []
    assert "valgrind is not installed" in notes[0]
    base.write_text(json.dumps({k: v for k, v in _figures().items() if k not in bench.COST_KEYS}))  # an old baseline
    notes = []
    assert bench.check(_costs(), base, notes) == [] and "baseline has none" in notes[0]


def test_costs_without_valgrind_are_null_with_the_reason(tmp_path, monkeypatch):
    monkeypatch.setattr(bench_callgrind.shutil, "which", lambda name: None)
    assert "valgrind is not installed" in bench_callgrind.valgrind_missing()
    with pytest.raises(RuntimeError, match="valgrind is not installed"):
        bench.bench_costs(tmp_path / "none.blf", tmp_path)


def test_table_shows_counts_and_the_pi4_fraction_range():
    fig = _costs(pi4_core_fraction_est=0.074, pi4_core_fraction_est_range=[0.033, 0.074], rls_update_one_us=1.7)
    rows = {r.split("|")[1].strip(): r for r in bench.table(fig)[2:]}
    assert "100,000,000 instr/s" in rows["`daemon_instructions_per_s`"]
    assert "0.033-0.074" in rows["`pi4_core_fraction_est`"] and "| yes |" in rows["`pi4_core_fraction_est`"]
    assert "| yes |" in rows["`rls_update_one_us`"]


def test_simulator_figures_never_scale_a_short_run_to_108_s():
    out = "paper-fault-case: 12000 samples (12.0 s), integration 3.92 s, total simulate 10.98 s, BLF 0.38 s"
    short = bench.simulate_figures(12.0, 22.0, 34.0, out)
    assert "simulate_108s_s" not in short and "simulate_108s_wall_s" not in short
    assert short["simulate_run_s"] == 22.0 and short["simulate_run_wall_s"] == 34.0
    assert short["simulate_integration_wall_s"] == 3.92
    assert short["simulate_integration_x_realtime_wall"] == pytest.approx(12.0 / 3.92)
    whole = bench.simulate_figures(bench.PAPER_CASE_S, 12.9, 13.5, "no timing line")
    assert whole["simulate_108s_s"] == 12.9 and whole["simulate_108s_wall_s"] == 13.5
    assert "simulate_integration_wall_s" not in whole


def test_wall_figures_are_listed_beside_cpu_and_load():
    fig = _figures(core_x_realtime=450.0, core_x_realtime_wall=300.0, simulate_run_s=22.0, simulate_run_wall_s=34.0,
                   simulate_run_duration_s=12.0, start_to_first_estimate_s=1.2, start_to_first_estimate_cpu_s=1.1,
                   start_to_first_estimate_cold_s=60.0, start_to_first_estimate_cold_cpu_s=55.0, daemon_cpu_pct=7.0,
                   daemon_window_s=10.0, load_avg_by_stage={"core": [2.5, 3.0], "daemon": [4.0, 4.5]})
    line = bench.wall_beside_cpu(fig)
    assert "core CPU 450x / wall 300x real time (load 2.5-3.0)" in line
    assert "wall 1.20 s / CPU 1.10 s" in line and "(load 4.0-4.5)" in line
    assert "CPU 22.0 s / wall 34.0 s" in line and "load not recorded" in line  # simulate's load missing


@pytest.mark.slow
@pytest.mark.skipif(bench_callgrind.valgrind_missing() is not None, reason="valgrind is not installed")
def test_callgrind_counts_the_frame_path_window_only(tmp_path):
    rec = bench.make_recording(tmp_path, 3.0)
    env, target, _ = bench.callgrind_env()
    r = bench_callgrind.run_core(bench.PY, env, bench.CONFIG, Path(rec["recording"]), 1000, 1500, tmp_path, 1000.0,
                                 timeout_s=900)
    assert 500 <= r["ticks"] <= 520  # from the first slice at or after sample 1000 to the first at or after 1500
    # start-up (imports, kernel loading: billions of instructions) is not in the count: per tick it
    # would be millions; the frame path costs tens of thousands
    assert 1e4 < r["instructions_per_tick"] < 1e6, r
    assert target["NUMBA_CPU_NAME"]
    # the split by object file accounts for every counted instruction, most of them in the kernels
    # and the interpreter
    assert sum(r["split"].values()) == pytest.approx(r["instructions"], rel=1e-4)
    assert r["split"]["numba kernels (compiled code)"] > 0.2 * r["instructions"]


def test_cost_config_stretches_only_the_heartbeat(tmp_path, monkeypatch):
    from locomon_edge.config import load_config

    cfg = bench.cost_config(tmp_path, speed=0.1)
    ours, shipped = load_config(cfg), load_config(bench.CONFIG)
    assert ours.shell.daemon.health_interval_ms == 10 * shipped.shell.daemon.health_interval_ms
    assert ours.shell.daemon.publish_interval_ms == shipped.shell.daemon.publish_interval_ms
    assert ours.vehicle.layout == shipped.vehicle.layout
    bare = tmp_path / "bare" / "locomon.yaml"
    bare.parent.mkdir()
    bare.write_text("daemon: {}\n")
    monkeypatch.setattr(bench, "CONFIG", bare)
    with pytest.raises(RuntimeError, match="no daemon.health_interval_ms line"):
        bench.cost_config(tmp_path / "w2")


def test_busy_load_runs_until_stopped_and_the_daemon_gets_the_units_nice(tmp_path):
    assert bench.unit_nice() == -10  # the shipped unit's Nice=, which the daemon stage applies
    bare = tmp_path / "bare.service"
    bare.write_text("[Service]\nExecStart=/bin/true\n")
    assert bench.unit_nice(bare) == 0
    load = bench.BusyLoad(1, 60.0)
    load.start()
    try:
        deadline = time.monotonic() + 30.0
        while load.cpu_share() <= 0.0 and time.monotonic() < deadline:  # CPU counted in clock ticks
            time.sleep(0.1)
        assert load.cpu_share() > 0.0
        assert all(c.poll() is None for c in load.children)
    finally:
        load.stop()
    assert load.children and all(c.poll() is not None for c in load.children)
