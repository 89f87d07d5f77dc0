"""Acceptance table of the estimation core, generated, not typed.

    python tools/accuracy_table.py [--work DIR] [--duration-s S] [--reuse] [--page PAGE.md | --no-page] [--json OUT.json]
                                   [--systematic-draws K] [--vehicle loco-0001|loco-0002]
    python tools/accuracy_table.py --speeds [--work DIR] [--reuse]      # the 40-120 km/h sweep only (loco-0001)

Simulates (with the default sensor errors on) `fault-free` (track seeds 1 and 2) and
`paper-fault-case` (plus, as one-line quasi-static checks, `curve-left-r600` and
`traction-braking`), every fitted channel of the `recommended` layout recorded, then runs
``analyze`` with both layouts (`paper` uses its subset of the channels), each without and with
the run's commissioning record (``commissioning.yaml``, which the simulator writes: the sensor
gains and positions its installation's tilt/flip test and survey would give; config key
``commissioning.file``), and the ground-truth drive (tools/truth_drive.py) on each run, plus the
effect of a 2 % error in the configured frame mass and yaw inertia, and the per-motor nose-link
modules (shipped on) against the vertical module's single Kmz/Cmz. Writes a JSON file (docs/results/accuracy.json) and the markdown tables into
docs/results/accuracy.md between the ``<!-- accuracy-table:begin -->`` and
``<!-- accuracy-table:end -->`` markers.

Acceptance bounds: |error_pct| <= 3 for the strong-signal parameters (Kpx, end-axle
Kpy, Csy, Kmz, Cmz, Ksz mean), <= 5 for Kpz, Cpz and the yaw damper Csx, <= 10 for the weak-signal
ones (middle-axle Kpy, Ksy); on `paper-fault-case` the bound applies to (sensor-driven -
ground-truth-driven) estimate error.

``--vehicle`` picks the vehicle (``VEHICLES``: its config and its scenario directory); the default,
loco-0001, is the shipped config/locomon.yaml and writes accuracy.md / accuracy.json; another vehicle
writes its own page and JSON beside them (accuracy-<vehicle>.md / .json) and uses its own work
directory, so the two vehicles' tables stand side by side.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

from _results import RESULTS_DIR, cpu_model, replace_between  # noqa: E402

BEGIN = "<!-- accuracy-table:begin -->"
END = "<!-- accuracy-table:end -->"

CASES = [
    ("fault-free", "fault-free.yaml", {"seed": 1}),
    ("fault-free seed 2", "fault-free.yaml", {"seed": 2}),
    ("paper-fault-case", "paper-fault-case.yaml", {}),
]
# quasi-static checks (no bound in the issue; summarised in one line each): curving with cant,
# traction and braking
EXTRA_CASES = [
    ("curve R600 with cant", "curve-left-r600.yaml", {}),
    ("traction and braking", "traction-braking.yaml", {}),
]


# vehicle -> (config, scenario directory, results page stem); main() sets CONFIG_PATH and SCENARIOS
VEHICLES = {
    "loco-0001": (ROOT / "config" / "locomon.yaml", ROOT / "config" / "scenarios", "accuracy"),
    "loco-0002": (ROOT / "config" / "vehicles" / "loco-0002.yaml", ROOT / "config" / "scenarios" / "loco-0002",
                  "accuracy-loco-0002"),
}
CONFIG_PATH: Path | None = None  # None: the bundled default config
SCENARIOS = ROOT / "config" / "scenarios"


def bound_of(module: str, name: str) -> float | None:
    """Acceptance bound in % of nominal, None if the issue sets none."""
    if name in ("Kpx1", "Kpx2", "Kpx3", "Kpy1", "Kpy3", "Csy", "Kmz1", "Kmz2", "Kmz3", "Cmz1", "Cmz2", "Cmz3", "Ksz_mean"):
        return 3.0
    if name.startswith(("Kpz", "Cpz")) or name == "Csx":
        return 5.0
    if name == "Kpy2" or (name == "Ksy" and module == "lateral"):
        return 10.0
    return None


def simulate(case_dir: Path, scenario: str, overrides: dict, duration_s: float | None, reuse: bool) -> float:
    from simulator.run import simulate as run_sim
    from simulator.run import write_outputs
    from simulator.scenario import load_scenario

    if reuse and all((case_dir / f).is_file() for f in ("truth.json", "channels.npz", "commissioning.yaml")):
        return 0.0
    ov = dict(overrides, layout="recommended")
    if duration_s:
        ov["duration_s"] = duration_s
    t0 = time.perf_counter()
    scn = load_scenario(SCENARIOS / scenario, ov)
    res = run_sim(scn, progress=False)
    write_outputs(res, case_dir, progress=False)
    return time.perf_counter() - t0


def entries(report: dict) -> dict:
    out = {}
    for b, mods in report["bogies"].items():
        for m, body in mods.items():
            for part in ("parameters", "combinations"):
                for e in body[part]:
                    out[(b, m, e["name"])] = e
    return out


# the per-motor nose-link modules are shipped on; kept explicit so the table does not depend on the default
MOTOR_LINK_ON = {f"modules.motor_link_{i}.enabled": True for i in (1, 2, 3)}
# the same with the motor bearings taken as rigid (the core before the bearing-compliance terms)
MOTOR_LINK_RIGID = {**MOTOR_LINK_ON, **{f"modules.motor_link_{i}.bearing_compliance": False for i in (1, 2, 3)}}

# analysed variants: (report key, layout, with the run's commissioning record)
VARIANTS = (("recommended", "recommended", False), ("recommended cal", "recommended", True),
            ("paper", "paper", False), ("paper cal", "paper", True))


def config_for(layout: str, commissioning: Path | None, extra: dict | None = None):
    from locomon_edge.config import load_config

    ov = dict(extra or {}, **{"sensors.layout": layout})
    if commissioning is not None:
        ov["commissioning.file"] = str(commissioning.resolve())
    return load_config(CONFIG_PATH, ov)


def perturbed_records(record: Path, draws: int, seed: int = 99) -> list[Path]:
    """``draws`` copies of a commissioning record with every gain and surveyed point redrawn within the
    record's own stated 1-sigma uncertainty (one draw per sensor package for the points)."""
    import numpy as np

    from locomon_edge.config import load_yaml

    base = load_yaml(record)
    ug = float(base.get("uncertainty", {}).get("gain", 0.0))
    up = float(base.get("uncertainty", {}).get("position_m", 0.0))
    ua = float(base.get("uncertainty", {}).get("axis_rad", 0.0))
    rng = np.random.default_rng(seed)
    out = []
    for k in range(draws):
        rec = {**base, "channels": {}}
        shift: dict[str, np.ndarray] = {}
        for name, c in base["channels"].items():
            c = dict(c)
            c["gain"] = float(c["gain"] * (1.0 + ug * rng.standard_normal()))
            if "at_m" in c:
                pkg = name.rsplit(".", 1)[0]
                if pkg not in shift:
                    shift[pkg] = up * rng.standard_normal(3)
                c["at_m"] = [float(x) for x in np.asarray(c["at_m"], float) + shift[pkg]]
            if "axis" in c:
                n = np.asarray(c["axis"], float) + ua * rng.standard_normal(3)
                c["axis"] = [float(x) for x in n / np.linalg.norm(n)]
            rec["channels"][name] = c
        lines = [f"schema_version: {rec['schema_version']}", f"vehicle_id: {rec['vehicle_id']}",
                 f"uncertainty: {{gain: {ug!r}, position_m: {up!r}, axis_rad: {ua!r}}}", "channels:"]
        for name, c in rec["channels"].items():
            at = f", at_m: [{', '.join(repr(x) for x in c['at_m'])}]" if "at_m" in c else ""
            ax = f", axis: [{', '.join(repr(x) for x in c['axis'])}]" if "axis" in c else ""
            lines.append(f"  {name}: {{gain: {c['gain']!r}{at}{ax}}}")
        path = record.with_name(f"{record.stem}_draw{k}.yaml")
        path.write_text("\n".join(lines) + "\n")
        out.append(path)
    return out


def run(work: Path, duration_s: float | None, reuse: bool, draws: int = 0) -> dict:
    import numpy as np

    from locomon_edge.analyze import analyze, load_truth
    from truth_drive import truth_drive

    results: dict = {"cases": {}, "timing_s": {}}
    for label, scenario, ov in CASES:
        d = work / label.replace(" ", "_")
        results["timing_s"][f"simulate {label}"] = simulate(d, scenario, ov, duration_s, reuse)
        truth = load_truth(d / "truth.json")
        case = {"duration_s": truth["duration_s"], "faults": truth.get("faults", []), "reports": {}}
        for key, lay, cal in VARIANTS:
            cfg = config_for(lay, d / "commissioning.yaml" if cal else None)
            t0 = time.perf_counter()
            rep, _, _ = analyze(d / "channels.npz", cfg, truth, progress=False)
            results["timing_s"][f"analyze {label} {key}"] = time.perf_counter() - t0
            case["reports"][key] = rep
        t0 = time.perf_counter()
        rep, _, _ = truth_drive(d, config_for("recommended", None), truth_json=truth)
        results["timing_s"][f"truth-drive {label}"] = time.perf_counter() - t0
        case["reports"]["truth"] = rep
        if draws:
            # systematic std: the spread of the calibrated estimates over records redrawn within the
            # commissioning's stated tolerances, added in quadrature to the random std
            t0 = time.perf_counter()
            case["systematic"] = {}
            for key, lay, cal in VARIANTS:
                if not cal:
                    continue
                vals: dict[str, list[float]] = {}
                for rec in perturbed_records(d / "commissioning.yaml", draws):
                    rep, _, _ = analyze(d / "channels.npz", config_for(lay, rec), truth, progress=False)
                    for (b, m, name), e in entries(rep).items():
                        vals.setdefault(f"{b}.{m}.{name}", []).append(e["estimate"])
                case["systematic"][key] = {k: float(np.std(v, ddof=1)) for k, v in vals.items()}
            results["timing_s"][f"systematic {label} ({draws} draws)"] = time.perf_counter() - t0
        # the per-motor nose-link modules: recommended layout with the record, and truth
        case["motor_link"] = {
            "rec cal": analyze(d / "channels.npz", config_for("recommended", d / "commissioning.yaml", MOTOR_LINK_ON),
                               truth, progress=False)[0],
            "rec cal rigid": analyze(d / "channels.npz",
                                     config_for("recommended", d / "commissioning.yaml", MOTOR_LINK_RIGID),
                                     truth, progress=False)[0],
            "truth": truth_drive(d, config_for("recommended", None, MOTOR_LINK_ON), truth_json=truth)[0]}
        results["cases"][label] = case
    results["extra"] = {}
    for label, scenario, ov in EXTRA_CASES:
        d = work / label.replace(" ", "_")
        results["timing_s"][f"simulate {label}"] = simulate(d, scenario, ov, duration_s, reuse)
        truth = load_truth(d / "truth.json")
        for key, cal in (("", False), (" cal", True)):
            cfg = config_for("recommended", d / "commissioning.yaml" if cal else None)
            rep, _, _ = analyze(d / "channels.npz", cfg, truth, progress=False)
            results["extra"][label + key] = {"duration_s": truth["duration_s"], "report": rep}
    # 2 % error in the configured frame mass and yaw inertia (fault-free, recommended)
    d = work / "fault-free"
    truth = load_truth(d / "truth.json")
    base = config_for("recommended", None)
    m = base.vehicle.bodies["A.bogie_frame"]
    sens = {}
    for label, ov in (("mass +2 %", {"vehicle.bodies.bogie_frame.mass_kg": m.mass_kg * 1.02}),
                      ("yaw inertia +2 %", {"vehicle.bodies.bogie_frame.inertia_kg_m2.yaw": m.inertia_kg_m2[2] * 1.02})):
        cfg = config_for("recommended", None, ov)
        rep, _, _ = analyze(d / "channels.npz", cfg, truth, progress=False)
        sens[label] = rep
    results["inertia_error"] = sens
    return results


def _fmt(x, nd=1):
    return "—" if x is None else f"{x:+.{nd}f}"


def summarise(results: dict) -> tuple[str, dict]:
    """Markdown tables + a compact JSON summary."""
    lines = []
    summary: dict = {"cases": {}}
    keys = [k for k, _, _ in VARIANTS]
    short = {"recommended": "rec", "recommended cal": "rec cal", "paper": "paper", "paper cal": "paper cal"}
    mark = {None: "", True: "yes", False: "**no**"}
    for label, case in results["cases"].items():
        reps = {k: entries(v) for k, v in case["reports"].items()}
        fault = label == "paper-fault-case"
        lines.append(f"#### {label} ({case['duration_s']:.0f} s, default sensor errors)")
        lines.append("")
        lines.append("error_pct of the final estimate; *cal* = analysed with the run's commissioning record "
                     "(measured sensor gains, surveyed positions); truth = ground-truth-driven."
                     + (" Δ = sensor-driven − ground-truth-driven error, the quantity the bound applies to."
                        if fault else ""))
        lines.append("")
        head = ["bogie", "module", "parameter", "true", "bound"]
        for k in keys:
            head.append(short[k])
            if fault:
                head.append(f"Δ {short[k]}")
        head += ["truth"] + [f"pass ({short[k]})" for k in keys]
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "---|" * len(head))
        counts = {k: [0, 0] for k in keys}
        rows = []
        for key, e in reps["recommended"].items():
            b, m, name = key
            bound = bound_of(m, name)
            if not e["identifiable"] and bound is None:
                continue
            ep = {k: reps[k].get(key, {}).get("error_pct") for k in keys + ["truth"]}
            row = {"bogie": b, "module": m, "name": name, "true": e.get("true"), "bound": bound, **ep}
            verdict = {}
            for k in keys:
                val = ep[k]
                if fault and val is not None and ep["truth"] is not None:
                    val = val - ep["truth"]
                    row[f"delta_{k}"] = val
                ok = None if (bound is None or val is None) else abs(val) <= bound
                verdict[k] = ok
                if ok is not None:
                    counts[k][0 if ok else 1] += 1
            row["pass"] = verdict
            row["std"] = {k: reps[k].get(key, {}).get("std") for k in keys + ["truth"]}
            row["std_systematic"] = {k: v.get(f"{b}.{m}.{name}") for k, v in case.get("systematic", {}).items()}
            rows.append(row)
            true_s = "—" if e.get("true") is None else f"{e['true']:.4g}"
            bnd = "—" if bound is None else f"±{bound:g}"
            cells = [b, m, name, true_s, bnd]
            for k in keys:
                cells.append(_fmt(ep[k]))
                if fault:
                    cells.append(_fmt(row.get(f"delta_{k}")))
            cells += [_fmt(ep["truth"])] + [mark[verdict[k]] for k in keys]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
        lines.append("Within bounds: " + ", ".join(f"{k} {counts[k][0]}/{sum(counts[k])}" for k in keys) + ".")
        cover = {}
        for k in keys + ["truth"]:
            z = [abs(e["estimate"] - e["true"]) / e["std"] for e in reps[k].values()
                 if e["identifiable"] and e.get("true") is not None and e["std"] and e["std"] > 0]
            cover[k] = (sum(v <= 2.0 for v in z), len(z))
        lines.append("Truth within ±2 std: " + ", ".join(f"{k} {a}/{b}" for k, (a, b) in cover.items()) + ".")
        cover_tot = {}
        for k, sys_std in case.get("systematic", {}).items():
            z = [abs(e["estimate"] - e["true"]) / math.hypot(e["std"], sys_std.get(f"{b}.{m}.{name}", 0.0))
                 for (b, m, name), e in reps[k].items()
                 if e["identifiable"] and e.get("true") is not None and e["std"] and e["std"] > 0]
            cover_tot[k] = (sum(v <= 2.0 for v in z), len(z))
        if cover_tot:
            lines.append("Truth within ±2 total std (random ⊕ commissioning tolerance, by perturbation): "
                         + ", ".join(f"{k} {a}/{b}" for k, (a, b) in cover_tot.items()) + ".")
        lines.append("")
        summary["cases"][label] = {"rows": rows, "within_bounds": counts, "truth_within_2std": cover,
                                   "truth_within_2_total_std": cover_tot}
    lines.extend(motor_link_lines(results, summary))
    lines.append("#### Quasi-static checks (recommended layout, same bounds, informational)")
    lines.append("")
    summary["extra"] = {}
    for label, case in results.get("extra", {}).items():
        ok, fails = 0, []
        for (b, m, name), e in entries(case["report"]).items():
            bound = bound_of(m, name)
            if bound is None or e.get("error_pct") is None:
                continue
            if abs(e["error_pct"]) <= bound:
                ok += 1
            else:
                fails.append(f"{b}.{name} {e['error_pct']:+.1f}")
        summary["extra"][label] = {"within": ok, "total": ok + len(fails), "fails": fails}
        lines.append(f"- {label} ({case['duration_s']:.0f} s): {ok}/{ok + len(fails)} within bounds; outside: "
                     + (", ".join(fails) if fails else "none") + ".")
    lines.append("")
    # inertia errors
    base = entries(results["cases"]["fault-free"]["reports"]["recommended"])
    lines.append("#### 2 % error in the configured frame mass / yaw inertia (fault-free, recommended)")
    lines.append("")
    lines.append("Change of error_pct (percentage points) against the correct inertia, bogie A:")
    lines.append("")
    lines.append("| parameter | module | mass +2 % | yaw inertia +2 % |")
    lines.append("|---|---|---|---|")
    sens = {k: entries(v) for k, v in results["inertia_error"].items()}
    summary["inertia_error"] = {}
    for key, e in base.items():
        b, m, name = key
        if b != "A" or (not e["identifiable"]):
            continue
        d = {}
        for lab, ents in sens.items():
            x = ents.get(key, {}).get("error_pct")
            d[lab] = None if (x is None or e.get("error_pct") is None) else x - e["error_pct"]
        summary["inertia_error"][f"{b}.{m}.{name}"] = d
        lines.append(f"| {name} | {m} | {_fmt(d['mass +2 %'], 2)} | {_fmt(d['yaw inertia +2 %'], 2)} |")
    lines.append("")
    return "\n".join(lines), summary


def motor_link_lines(results: dict, summary: dict) -> list[str]:
    """Markdown: single Kmz/Cmz of the vertical module against the per-motor modules (recommended
    layout with the record, and their ground-truth drive), each case; bound +-3 % (on the fault
    case: of sensor-driven minus ground-truth-driven, as above)."""
    cases = {k: c for k, c in results["cases"].items() if "motor_link" in c}
    if not cases:
        return []
    lines = ["#### Per-motor nose-link modules (on by default; recommended layout with the record)",
             "",
             "error_pct of single Kmz/Cmz from the 22-parameter `vertical` module and from the per-motor "
             "`motor_link_N` modules (docs/estimation.md; *motor*: with the bearing-compliance terms, "
             "*motor rigid*: `bearing_compliance: false`, bearings taken as rigid); *motor truth* = the motor "
             "modules ground-truth-driven.",
             ""]
    head = ["bogie", "parameter"]
    for label in cases:
        head += [f"{label}: vertical", f"{label}: motor", f"{label}: motor rigid", f"{label}: motor truth"]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    counts = {label: {"vertical": [0, 0], "motor": [0, 0], "motor rigid": [0, 0]} for label in cases}
    summary["motor_link"] = {label: {"rows": []} for label in cases}
    for b in ("A", "B"):
        for kind in ("Kmz", "Cmz"):
            for i in (1, 2, 3):
                name = f"{kind}{i}"
                cells = [b, name]
                for label, case in cases.items():
                    vert = entries(case["reports"]["recommended cal"]).get((b, "vertical", name), {}).get("error_pct")
                    mot = entries(case["motor_link"]["rec cal"]).get((b, f"motor_link_{i}", name), {}).get("error_pct")
                    rig = entries(case["motor_link"].get("rec cal rigid", {"bogies": {}})).get(
                        (b, f"motor_link_{i}", name), {}).get("error_pct")
                    tru = entries(case["motor_link"]["truth"]).get((b, f"motor_link_{i}", name), {}).get("error_pct")
                    vt = entries(case["reports"]["truth"]).get((b, "vertical", name), {}).get("error_pct")
                    fault = label == "paper-fault-case"
                    for what, val, ref in (("vertical", vert, vt), ("motor", mot, tru), ("motor rigid", rig, tru)):
                        if val is None:
                            continue
                        judged = val - ref if (fault and ref is not None) else val
                        counts[label][what][0 if abs(judged) <= 3.0 else 1] += 1
                    summary["motor_link"][label]["rows"].append(
                        {"bogie": b, "name": name, "vertical": vert, "motor": mot, "motor_rigid": rig, "motor_truth": tru})
                    cells += [_fmt(vert), _fmt(mot), _fmt(rig), _fmt(tru)]
                lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Within ±3 %: " + "; ".join(
        f"{label}: vertical {c['vertical'][0]}/{sum(c['vertical'])}, motor {c['motor'][0]}/{sum(c['motor'])}, "
        f"motor rigid {c['motor rigid'][0]}/{sum(c['motor rigid'])}"
        for label, c in counts.items()) + ".")
    lines.append("")
    for label, c in counts.items():
        summary["motor_link"][label]["within_3pct"] = c
    return lines


def machine_and_load() -> str:
    """One line: the CPU, the cores, Python and the 1-min load average as the tables were written."""
    import os
    import platform

    cpu = cpu_model()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (f"machine {cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, "
            f"1-min load {load:.2f} at the end, generated {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")


def write_page(table: str, page: Path) -> None:
    """The tables between the accuracy-table markers of the results page."""
    replace_between(page, BEGIN, END, table)


def main(work: Path, duration_s: float | None, reuse: bool, page: Path | None, json_out: Path, draws: int = 0,
         vehicle: str = "loco-0001") -> int:
    global CONFIG_PATH, SCENARIOS
    cfg_path, SCENARIOS, _ = VEHICLES[vehicle]
    CONFIG_PATH = None if vehicle == "loco-0001" else cfg_path
    t0 = time.perf_counter()
    results = run(work, duration_s, reuse, draws)
    table, summary = summarise(results)
    summary["timing_s"] = results["timing_s"]
    summary["vehicle"] = vehicle
    summary["machine"] = machine_and_load()
    summary["total_s"] = time.perf_counter() - t0
    json_out.parent.mkdir(parents=True, exist_ok=True)
    json_out.write_text(json.dumps(summary, indent=1))
    if page:
        write_page(f"Vehicle {vehicle}; {summary['machine']}.\n\n" + table, page)
    print(table)
    print(f"-> {json_out} ({summary['total_s']:.0f} s)")
    return 0


# --speeds: the fault-free run at 40-120 km/h (scenarios fault-free-<v>kmh.yaml and fault-free.yaml),
# recommended layout with the run's commissioning record: a settled estimate must meet its class
SPEED_CASES = [(40, "fault-free-40kmh.yaml"), (70, "fault-free-70kmh.yaml"), (100, "fault-free.yaml"),
               (120, "fault-free-120kmh.yaml")]
SPEEDS_BEGIN = "<!-- accuracy-speeds:begin -->"
SPEEDS_END = "<!-- accuracy-speeds:end -->"


def speed_sweep(work: Path, duration_s: float | None, reuse: bool) -> dict:
    """Per speed: every bounded estimate's error, settled and resolvable flags (recommended layout,
    with the record)."""
    from locomon_edge.analyze import analyze, load_truth

    out: dict = {"speeds": {}, "timing_s": {}}
    for v, scenario in SPEED_CASES:
        d = work / f"speed_{v}kmh"
        out["timing_s"][f"simulate {v} km/h"] = simulate(d, scenario, {}, duration_s, reuse)
        truth = load_truth(d / "truth.json")
        t0 = time.perf_counter()
        rep, _, _ = analyze(d / "channels.npz", config_for("recommended", d / "commissioning.yaml"), truth, progress=False)
        out["timing_s"][f"analyze {v} km/h"] = time.perf_counter() - t0
        rows = {}
        for (b, m, name), e in entries(rep).items():
            bound = bound_of(m, name)
            if bound is None or e.get("error_pct") is None:
                continue
            rows[f"{b}.{m}.{name}"] = {"error_pct": e["error_pct"], "bound_pct": bound, "settled": e["settled"],
                                       "resolvable": e["resolvable"], "resolvable_reason": e["resolvable_reason"]}
        out["speeds"][str(v)] = {"duration_s": truth["duration_s"], "rows": rows}
    return out


def summarise_speeds(res: dict) -> str:
    """One line per speed (settled within / outside the class, not settled, not resolvable) and the
    misses named."""
    lines = [f"Generated by `python tools/accuracy_table.py --speeds` on {res.get('machine', '?')}, "
             f"{res.get('date', '?')}, 1-min load average {res.get('load', '?')} at the start "
             f"({res.get('total_s', 0):.0f} s).", "",
             "| speed | run | bounded estimates | settled, within class | **settled, outside class** | not settled | "
             "not resolvable | outside class but not settled (named) |", "|---|---|---|---|---|---|---|---|"]
    for v, case in res["speeds"].items():
        rows = case["rows"]
        ok = [k for k, r in rows.items() if r["settled"] and abs(r["error_pct"]) <= r["bound_pct"]]
        bad = [k for k, r in rows.items() if r["settled"] and abs(r["error_pct"]) > r["bound_pct"]]
        unres = [k for k, r in rows.items() if not r["resolvable"]]
        unset = [k for k, r in rows.items() if not r["settled"] and r["resolvable"]]
        held = [f"{k} {rows[k]['error_pct']:+.1f}" for k in rows
                if not rows[k]["settled"] and abs(rows[k]["error_pct"]) > rows[k]["bound_pct"]]
        named_bad = ", ".join(f"{k} {rows[k]['error_pct']:+.1f}" for k in bad)
        lines.append(f"| {v} km/h | {case['duration_s']:.0f} s | {len(rows)} | {len(ok)} | {len(bad)}"
                     + (f" ({named_bad})" if bad else "") + f" | {len(unset)} | {len(unres)} | {', '.join(held) or '—'} |")
    return "\n".join(lines)


def main_speeds(work: Path, duration_s: float | None, reuse: bool, page: Path | None, json_out: Path) -> int:
    import datetime
    import os
    import platform

    t0 = time.perf_counter()
    load = os.getloadavg()[0]
    res = speed_sweep(work, duration_s, reuse)
    res["total_s"] = time.perf_counter() - t0
    res["machine"] = f"{cpu_model(platform.machine())}, {os.cpu_count()} cores, Python {platform.python_version()}"
    res["date"] = datetime.date.today().isoformat()
    res["load"] = f"{load:.1f}"
    table = summarise_speeds(res)
    json_out.parent.mkdir(parents=True, exist_ok=True)
    json_out.write_text(json.dumps(res, indent=1))
    if page:
        replace_between(page, SPEEDS_BEGIN, SPEEDS_END, table)
    print(table)
    print(f"-> {json_out} ({res['total_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicle", choices=sorted(VEHICLES), default="loco-0001",
                    help="the vehicle: its config, scenarios, work directory and results page (default loco-0001)")
    ap.add_argument("--work", type=Path, default=None, help="default /tmp/locomon_accuracy[_<vehicle>]")
    ap.add_argument("--duration-s", type=float, default=None, help="shorten the runs (default: the scenarios' 3000 m)")
    ap.add_argument("--reuse", action="store_true", help="reuse simulated runs found in --work")
    ap.add_argument("--page", type=Path, default=None, help="results page to write the tables into "
                    "(default docs/results/accuracy.md, accuracy-<vehicle>.md for another vehicle)")
    ap.add_argument("--no-page", "--no-readme", dest="no_page", action="store_true", help="write only the JSON")
    ap.add_argument("--json", type=Path, default=None, help="default docs/results/accuracy[-<vehicle>].json")
    ap.add_argument("--systematic-draws", type=int, default=6, metavar="K",
                    help="commissioning records redrawn within their tolerance per run for the systematic std (0: off)")
    ap.add_argument("--speeds", action="store_true",
                    help="only the speed sweep (fault-free at 40, 70, 100, 120 km/h; its own block and JSON)")
    a = ap.parse_args()
    stem = VEHICLES[a.vehicle][2]
    work = a.work or Path("/tmp/locomon_accuracy" + ("" if a.vehicle == "loco-0001" else f"_{a.vehicle}"))
    page = a.page or RESULTS_DIR / f"{stem}.md"
    if a.speeds:
        if a.vehicle != "loco-0001":
            ap.error("--speeds: the speed sweep is of the shipped vehicle (loco-0001) only")
        sys.exit(main_speeds(work, a.duration_s, a.reuse, None if a.no_page else page,
                             a.json or RESULTS_DIR / "accuracy_speeds.json"))
    sys.exit(main(work, a.duration_s, a.reuse, None if a.no_page else page, a.json or RESULTS_DIR / f"{stem}.json",
                  a.systematic_draws, a.vehicle))
