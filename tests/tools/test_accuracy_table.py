"""tools/accuracy_table.py: commissioning-record perturbation and the summary counts (synthetic reports)."""

import numpy as np
import pytest

from accuracy_table import VARIANTS, perturbed_records, summarise
from locomon_edge.config import load_config, load_yaml


def test_perturbed_records_redraw_within_the_stated_tolerance(tmp_path):
    cfg = load_config()
    names = [c.name for c in cfg.vehicle.channels]
    lines = ["schema_version: 1", f"vehicle_id: {cfg.vehicle.id}", "uncertainty: {gain: 0.002, position_m: 0.001}",
             "channels:"]
    for n in names:
        p = ", ".join(repr(x) for x in cfg.vehicle.channel(n).point_m)
        lines.append(f"  {n}: {{gain: 1.01, at_m: [{p}]}}")
    rec = tmp_path / "commissioning.yaml"
    rec.write_text("\n".join(lines) + "\n")
    paths = perturbed_records(rec, 4)
    assert len(paths) == 4 and len(set(paths)) == 4
    rel, dp = [], []
    for p in paths:
        c = load_config(None, {"commissioning.file": str(p)})  # every draw is a valid record
        d = load_yaml(p)["channels"]
        rel += [d[n]["gain"] / 1.01 - 1 for n in names]
        dp += [np.subtract(d[n]["at_m"], cfg.vehicle.channel(n).point_m) for n in names]
        # one survey shift per sensor package
        assert c.vehicle.channel("A.axlebox_1L.z").installed_m == c.vehicle.channel("A.axlebox_1L.x").installed_m
    assert np.std(rel) == pytest.approx(0.002, rel=0.2)
    assert np.std(dp) == pytest.approx(0.001, rel=0.3)


def _report(errs: dict, std: float) -> dict:
    params = [{"name": n, "identifiable": True, "estimate": 1.0 + e / 100, "true": 1.0, "std": std, "error_pct": e}
              for n, e in errs.items()]
    return {"bogies": {"A": {"vertical": {"parameters": [p for p in params if p["name"].startswith("K")],
                                          "combinations": []},
                             "lateral": {"parameters": [p for p in params if p["name"] == "Csy"], "combinations": []}}}}


def test_summary_counts_bounds_per_variant_and_total_std_coverage():
    errs = {"recommended": {"Kpz1": 6.0, "Kmz1": 1.0, "Csy": 4.0},
            "recommended cal": {"Kpz1": 4.0, "Kmz1": 1.0, "Csy": 2.0},
            "paper": {"Kpz1": 6.0, "Kmz1": 9.0, "Csy": 4.0},
            "paper cal": {"Kpz1": 1.0, "Kmz1": 1.0, "Csy": 1.0},
            "truth": {"Kpz1": 0.0, "Kmz1": 0.0, "Csy": 0.0}}
    reports = {k: _report(v, 0.001) for k, v in errs.items()}
    sys_std = {"recommended cal": {"A.vertical.Kpz1": 0.03, "A.vertical.Kmz1": 0.0, "A.lateral.Csy": 0.0}}
    results = {"cases": {"fault-free": {"duration_s": 10.0, "reports": reports, "systematic": sys_std}},
               "extra": {}, "inertia_error": {"mass +2 %": reports["recommended"],
                                               "yaw inertia +2 %": reports["recommended"]}}
    table, summary = summarise(results)
    c = summary["cases"]["fault-free"]
    assert c["within_bounds"] == {"recommended": [1, 2], "recommended cal": [3, 0], "paper": [0, 3],
                                  "paper cal": [3, 0]}
    assert [k for k, _, _ in VARIANTS] == list(c["within_bounds"])
    # random std 0.001 covers none of the >= 1 % errors; + 0.03 systematic covers Kpz1 (4 % < 2 x 3 %)
    assert c["truth_within_2std"]["recommended cal"] == (0, 3)
    assert c["truth_within_2_total_std"]["recommended cal"] == (1, 3)
    assert "Within bounds: recommended 1/3, recommended cal 3/3, paper 0/3, paper cal 3/3." in table


def _motor_report(vert: dict, motor: dict) -> dict:
    def par(n, e):
        return {"name": n, "identifiable": True, "estimate": 1.0 + e / 100, "true": 1.0, "std": 0.01, "error_pct": e}

    mods = {"vertical": {"parameters": [par(n, e) for n, e in vert.items()], "combinations": []}}
    for n, e in motor.items():
        mods.setdefault(f"motor_link_{n[-1]}", {"parameters": [], "combinations": []})["parameters"].append(par(n, e))
    return {"bogies": {"A": mods}}


def test_motor_link_section_counts_vertical_and_motor_singles_within_3_pct():
    vert = {"Cmz1": -3.6, "Cmz2": 5.1, "Kmz1": 0.5}
    mot = {"Cmz1": 7.0, "Cmz2": 2.0, "Kmz1": 1.8}
    rigid = {"Cmz1": 9.0, "Cmz2": 4.0, "Kmz1": 2.5}
    zero = {k: 0.0 for k in vert}
    reports = {k: _motor_report(vert, {}) for k, _, _ in VARIANTS}
    reports["truth"] = _motor_report(zero, {})
    case = {"duration_s": 10.0, "reports": reports,
            "motor_link": {"rec cal": _motor_report({}, mot), "rec cal rigid": _motor_report({}, rigid),
                           "truth": _motor_report({}, {k: 0.5 for k in mot})}}
    results = {"cases": {"fault-free": case}, "extra": {},
               "inertia_error": {"mass +2 %": reports["recommended"], "yaw inertia +2 %": reports["recommended"]}}
    table, summary = summarise(results)
    m = summary["motor_link"]["fault-free"]
    assert m["within_3pct"] == {"vertical": [1, 2], "motor": [2, 1], "motor rigid": [1, 2]}
    assert "| A | Cmz1 | -3.6 | +7.0 | +9.0 | +0.5 |" in table
    assert "Within ±3 %: fault-free: vertical 1/3, motor 2/3, motor rigid 1/3." in table


def test_tables_go_between_the_markers_of_the_results_page(tmp_path):
    import accuracy_table

    default = accuracy_table.RESULTS_DIR / "accuracy.md"
    text = default.read_text(encoding="utf-8")
    assert text.count(accuracy_table.BEGIN) == 1 and text.count(accuracy_table.END) == 1
    page = tmp_path / "accuracy.md"
    page.write_text(f"# x\n\nprose\n{accuracy_table.BEGIN}\nold\n{accuracy_table.END}\n\n## After\n", encoding="utf-8")
    accuracy_table.write_page("| new |", page)
    out = page.read_text(encoding="utf-8")
    assert "old" not in out and "| new |" in out and out.endswith("## After\n") and "prose" in out
