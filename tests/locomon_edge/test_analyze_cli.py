"""``locomon-edge analyze`` (and ``run``) driven as a user drives them, in a subprocess: a recording of
another sensor layout, estimates without data, bad CSV tables, a truncated recording and output
paths that cannot be written. Each case asserts the exit status, one message on stderr and no
traceback; a value with no data is null with a reason, never 0."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from subprocs import LOCOMON_EDGE

from locomon_edge.config import DEFAULT_CONFIG


def cli(*args, env=None, timeout=900):
    p = subprocess.run([LOCOMON_EDGE, *map(str, args)], capture_output=True, text=True, timeout=timeout,
                       env={**os.environ, "PYTHONWARNINGS": "ignore", **(env or {})})
    assert "Traceback" not in p.stderr, p.stderr
    return p


def one_message(p) -> str:
    """stderr without the warning lines: exactly one line."""
    lines = [ln for ln in p.stderr.splitlines() if ln.strip() and "warning" not in ln]
    assert len(lines) == 1, p.stderr
    return lines[0]


def simulated(out: Path, layout: str, seconds: float, scenario: str = "fault-free") -> Path:
    from simulator.run import simulate, write_outputs
    from simulator.scenario import load_scenario

    scn = load_scenario(DEFAULT_CONFIG.parent / "scenarios" / f"{scenario}.yaml",
                        {"duration_s": seconds, "layout": layout})
    write_outputs(simulate(scn, progress=False), out, progress=False)
    return out


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    """8 s of the fault-free scenario recorded with the paper layout (the config uses recommended)."""
    return simulated(tmp_path_factory.mktemp("paper8"), "paper", 8.0)


@pytest.fixture(scope="module")
def rec_run(tmp_path_factory):
    """8 s recorded with the config's own layout."""
    return simulated(tmp_path_factory.mktemp("rec8"), "recommended", 8.0)


def entries(report):
    return {(b, m, e["name"]): e for b, mods in report["bogies"].items() for m, body in mods.items()
            for part in ("parameters", "combinations") for e in body[part]}


# ---------------------------------------------------------------------------------------------
# the layout


@pytest.mark.slow
def test_a_recording_of_another_layout_is_refused_naming_the_layout_that_fits(paper_run, tmp_path):
    rep = tmp_path / "r.json"
    p = cli("analyze", paper_run / "recording.blf", "--report", rep, "--no-progress")
    assert p.returncode == 1
    msg = one_message(p)
    assert "--layout paper" in msg and "A.carbody_lateral.y" in msg, msg
    assert not rep.exists()  # no report of 0.0 estimates
    # the same with truth.json: refused before the work, from the layout it records
    p = cli("analyze", paper_run / "recording.blf", "--report", rep, "--truth", paper_run / "truth.json",
            "--no-progress")
    assert p.returncode == 1 and "--layout paper" in one_message(p) and not rep.exists()
    # a channel table whose carbody columns are empty: refused the same way
    p = cli("analyze", paper_run / "channels.npz", "--report", rep, "--no-progress")
    assert p.returncode == 1 and "--layout paper" in one_message(p)
    # with the layout given, the recording is analysed on the channels it has
    p = cli("analyze", paper_run / "recording.blf", "--report", rep, "--layout", "paper", "--no-progress")
    assert p.returncode == 0, p.stderr
    report = json.loads(rep.read_text())
    assert report["layout"] == "paper" and report["missing_channels"] == []
    assert all(e["estimate"] is not None for e in entries(report).values())
    # what the paper layout cannot see is said, never a settled number
    ksy = entries(report)[("A", "lateral", "Ksy")]
    assert ksy["resolvable"] is False and ksy["settled"] is False and "carbody.y" in ksy["resolvable_reason"], ksy
    assert entries(report)[("A", "lateral", "Csy")]["resolvable"] is True


def test_run_takes_the_same_layout_choice_as_analyze(tmp_path):
    p = cli("run", "--layout", "no-such-layout", "--replay", tmp_path / "none.blf", "--state-dir", tmp_path / "s",
            timeout=120)
    assert p.returncode == 1
    assert "sensors.layout" in p.stderr and "'paper'" in p.stderr and "'recommended'" in p.stderr, p.stderr
    assert "--layout" in cli("run", "--help", timeout=120).stdout


# ---------------------------------------------------------------------------------------------
# estimates without data: null with a reason


@pytest.mark.slow
def test_estimates_without_data_are_null_with_the_missing_sensor_named(rec_run, tmp_path):
    with np.load(rec_run / "channels.npz") as z:
        cols = {k: z[k].copy() for k in z.files}
    cols["A.frame_FR.z"][:] = np.nan  # a dead sensor (no other layout fits: analysed, not refused)
    np.savez(tmp_path / "dead.npz", **cols)
    rep = tmp_path / "r.json"
    p = cli("analyze", tmp_path / "dead.npz", "--report", rep, "--no-progress", "--plots", tmp_path / "plots")
    assert p.returncode == 0, p.stderr
    assert "A.frame_FR.z" in p.stderr  # the warning names it
    report = json.loads(rep.read_text())
    e = entries(report)
    for name in ("Kpz1", "Ksz_mean"):
        x = e[("A", "vertical", name)]
        assert x["estimate"] is None and x["std"] is None, x
        assert x["reason"] == "unavailable: channel A.frame_FR.z missing", x
        assert x["settling_time_s"] is None and not x["settled"]
    x = e[("B", "vertical", "Kpz1")]  # the other bogie is unaffected: a value, no reason
    assert isinstance(x["estimate"], float) and x["estimate"] != 0.0 and x["reason"] is None
    assert (tmp_path / "plots" / "A_vertical_parameters.png").stat().st_size > 0


@pytest.mark.slow
def test_zenoh_estimate_payload_carries_null_and_the_reason():
    from locomon_edge.config import load_config
    from locomon_edge.core import MonitoringCore
    from locomon_edge.protocol import estimate_dict

    cfg = load_config()
    core = MonitoringCore(cfg)
    d = {(x["bogie"], x["module"], x["name"]): x for x in map(estimate_dict, core.estimates())}
    x = d[("A", "vertical", "Kpz1")]
    assert x["estimate"] is None and x["std"] is None and x["ratio"] is None and x["reason"] == "no data"
    json.dumps(d[("A", "yaw", "Csx")], allow_nan=False)


# ---------------------------------------------------------------------------------------------
# CSV tables


def _csv(path: Path, header: list[str], rows: list[list[str]], sep=",", bom=False):
    text = sep.join(header) + "\n" + "".join(sep.join(r) + "\n" for r in rows)
    path.write_bytes((b"\xef\xbb\xbf" if bom else b"") + text.encode())
    return path


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    """A valid 300-tick comma CSV of every channel of the config (zeros but for t)."""
    from locomon_edge.config import load_config

    names = ["t"] + [c.name for c in load_config().vehicle.channels_all]
    rows = [[f"{i / 1000:.3f}"] + ["0.0"] * (len(names) - 1) for i in range(300)]
    return names, rows


@pytest.mark.parametrize("case", ["text", "empty_cell", "short_row"])
def test_a_bad_csv_cell_is_an_error_naming_line_and_column(table, tmp_path, case):
    names, rows = table
    rows = [list(r) for r in rows]
    j = names.index("A.axlebox_1L.z")
    if case == "text":
        rows[1][j] = "abc"
    elif case == "empty_cell":
        rows[1][j] = ""
    else:
        rows[1] = rows[1][:-1]
    path = _csv(tmp_path / "bad.csv", names, rows)
    p = cli("analyze", path, "--report", tmp_path / "r.json", "--no-progress")
    assert p.returncode == 1
    msg = one_message(p)
    assert "line 3" in msg, msg
    if case != "short_row":
        assert f"column {j + 1} (A.axlebox_1L.z)" in msg, msg
        assert ("'abc' is not a number" if case == "text" else "empty cell") in msg
    assert not (tmp_path / "r.json").exists()


def test_an_empty_or_header_only_csv_gives_one_message(table, tmp_path):
    (tmp_path / "empty.csv").write_bytes(b"")
    p = cli("analyze", tmp_path / "empty.csv", "--report", tmp_path / "r.json", "--no-progress")
    assert p.returncode == 1 and "empty channel table" in one_message(p)
    path = _csv(tmp_path / "head.csv", table[0], [])
    p = cli("analyze", path, "--report", tmp_path / "r.json", "--no-progress")
    assert p.returncode == 1 and "no data rows" in one_message(p)


def test_an_excel_style_csv_is_read_or_refused_in_one_line(table, tmp_path):
    names, rows = table
    rows = [[c.replace(".", ",") for c in r] for r in rows]
    rows[5][3] = "1,5E-03"
    path = _csv(tmp_path / "excel.csv", names, rows, sep=";", bom=True)
    rep = tmp_path / "r.json"
    p = cli("analyze", path, "--report", rep, "--no-progress")
    assert p.returncode == 0, p.stderr
    assert json.loads(rep.read_text())["samples"] == 300
    rows[7][4] = "2.5"  # a decimal point in a decimal-comma file: ambiguous
    path = _csv(tmp_path / "mixed.csv", names, rows, sep=";")
    p = cli("analyze", path, "--report", tmp_path / "r2.json", "--no-progress")
    assert p.returncode == 1
    assert "ambiguous" in one_message(p) and not (tmp_path / "r2.json").exists()


# ---------------------------------------------------------------------------------------------
# a truncated recording


@pytest.mark.slow
def test_a_truncated_recording_is_analysed_up_to_the_damage(rec_run, tmp_path):
    data = (rec_run / "recording.blf").read_bytes()
    cut = tmp_path / "half.blf"
    cut.write_bytes(data[:len(data) // 2])
    rep = tmp_path / "r.json"
    p = cli("analyze", cut, "--report", rep, "--no-progress")
    assert p.returncode == 3, p.stderr
    report = json.loads(rep.read_text())
    d = report["recording_damage"]
    assert report["complete"] is False and "truncated" in d["what"]
    assert 2.0 < d["stopped_at_sample_time_s"] < 6.0 and report["samples"] > 2000
    assert d["file_bytes"] == len(data) // 2 and 0 < d["byte_offset"] <= len(data) // 2
    assert 0 < d["lost_bytes"] <= len(data) // 2 + 70000 and d["lost_frames"] > 0 and 2.0 < d["lost_seconds"] < 6.0
    line = [ln for ln in p.stderr.splitlines() if "damaged recording" in ln]
    assert len(line) == 1 and "analysed up to sample time" in line[0] and "lost after it" in line[0], p.stderr
    assert any(e["estimate"] is not None for e in entries(report).values())


# ---------------------------------------------------------------------------------------------
# output paths checked before the work


def test_report_and_plots_paths_are_checked_before_the_analysis(tmp_path):
    missing_input = tmp_path / "never-read.blf"  # the check comes first: the input is not even opened
    p = cli("analyze", missing_input, "--report", tmp_path, timeout=120)
    assert p.returncode == 1 and "is a directory" in one_message(p)
    (tmp_path / "afile").write_text("x")
    p = cli("analyze", missing_input, "--report", tmp_path / "afile" / "r.json", timeout=120)
    assert p.returncode == 1 and "is a file, not a directory" in one_message(p)
    p = cli("analyze", missing_input, "--report", tmp_path / "r.json", "--plots", tmp_path / "afile", timeout=120)
    assert p.returncode == 1 and "--plots" in one_message(p)
    # no matplotlib: a package of that name that cannot be imported
    shim = tmp_path / "shim" / "matplotlib"
    shim.mkdir(parents=True)
    (shim / "__init__.py").write_text("raise ModuleNotFoundError(\"No module named 'matplotlib'\", name='matplotlib')\n")
    p = cli("analyze", missing_input, "--report", tmp_path / "r.json", "--plots", tmp_path / "plots",
            env={"PYTHONPATH": str(shim.parent)}, timeout=120)
    assert p.returncode == 1
    msg = one_message(p)
    assert "matplotlib" in msg and "never-read" not in msg, msg
