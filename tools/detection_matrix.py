"""Detection matrix (the diagnosis acceptance): simulator -> MonitoringCore -> Diagnoser, per layout.

    python tools/detection_matrix.py [--full] [--commissioning] [--layouts recommended paper] [--json OUT.json]
                                     [--page [docs/results/detection-matrix.md]] [--vehicle loco-0001|loco-0002]

For each layout it runs, with the simulator's default sensor errors:

* fault-free runs on seeds never used for tuning (40, 70 and 80-120 km/h, track classes 4 and 5, a route
  with curves with cant and a speed profile with traction and braking): false alarms, the worst
  deviation-to-threshold ratio max |r - 1| / |limit - 1| over settled verdicts and fault bands
  (goal <= 0.5), and the false-alarm rate per 10,000 km; a training run (seed 1, the paper's
  track) is reported apart;
* the paper fault case: each injected fault's group named, and nothing else;
* a sweep of single faults on each bogie (``sweep_cases``): each damper kind failed (one yaw
  damper, the yaw pair, one lateral damper, one primary vertical damper, one motor-link damping)
  and each spring or bushing kind x2 and x0.5 (a primary spring in all directions, a secondary
  spring in all directions, a motor link's stiffness; bogie B at other positions); a miss is listed as undetectable only when the final std of its group
  is at least a third of the fault's size on that group;
* time to alarm at 100 km/h for the yaw pair and one yaw damper failed from the start, and for one
  yaw damper failing in service ``--onset-s`` into a run after the core and diagnoser state were
  restored from a checkpoint of an earlier healthy run.

``--commissioning``: the core of each run gets that simulated installation's commissioning record
(tilt/flip-test gains, surveyed points; ``simulator.run.commissioning_record``), as a commissioned
vehicle in service has; without it the sensor errors reach the core uncorrected.

The reduced default (minutes) uses shorter runs and fewer fault-free seeds than ``--full``; the
JSON and the results page say which. The speed is given to the diagnoser (its gating uses it);
curves are *not* reported as a condition, so the estimates must stay quiet through them.

``--vehicle`` picks the vehicle's config (``VEHICLES``); another vehicle than the default loco-0001
(config/locomon.yaml) writes its own JSON and page beside the first (detection_matrix-<vehicle>.json,
detection-matrix-<vehicle>.md).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

import numpy as np  # noqa: E402
from _results import RESULTS_DIR, replace_between  # noqa: E402

BEGIN = "<!-- detection-matrix:begin -->"
END = "<!-- detection-matrix:end -->"

# The sweep's single faults, per bogie: each damper kind failed, each spring or bushing kind x2 and
# x0.5 (one element at a time). Bogie B uses other positions (a middle axle, the other side, the
# rear) so that the sweep covers more than one column of each module.
SWEEP_ELEMENTS = {
    "A": {"yaw": ("L", "R"), "lateral_damper": "F", "primary_damper": "1L", "motor_damping": "1",
          "primary_spring": "1L", "secondary_spring": "FR", "motor_stiffness": "1"},
    "B": {"yaw": ("L", "R"), "lateral_damper": "R", "primary_damper": "5R", "motor_damping": "5",
          "primary_spring": "6R", "secondary_spring": "RL", "motor_stiffness": "6"},
}


def sweep_cases(bogie: str) -> list[tuple[str, list]]:
    """(case name, [(element, scale)]) of the single-fault sweep on one bogie."""
    e = SWEEP_ELEMENTS[bogie]
    b = bogie
    cases = [
        (f"{b}: one yaw damper failed", [(f"{b}.yaw_damper.{e['yaw'][0]}", {"c": 0.0})]),
        (f"{b}: yaw damper pair failed", [(f"{b}.yaw_damper.{e['yaw'][0]}", {"c": 0.0}),
                                          (f"{b}.yaw_damper.{e['yaw'][1]}", {"c": 0.0})]),
        (f"{b}: one lateral damper failed ({e['lateral_damper']})",
         [(f"{b}.secondary_lateral_damper.{e['lateral_damper']}", {"c": 0.0})]),
        (f"{b}: primary vertical damper {e['primary_damper']} failed",
         [(f"{b}.primary_vertical_damper.{e['primary_damper']}", {"c": 0.0})]),
        (f"{b}: motor link {e['motor_damping']} damping failed", [(f"{b}.motor_link.{e['motor_damping']}", {"c": 0.0})]),
    ]
    for name, el, key in ((f"primary spring {e['primary_spring']}", f"{b}.primary_spring.{e['primary_spring']}", None),
                          (f"secondary spring {e['secondary_spring']}", f"{b}.secondary_spring.{e['secondary_spring']}", None),
                          (f"motor link {e['motor_stiffness']} stiffness", f"{b}.motor_link.{e['motor_stiffness']}", "k")):
        for fac in (2.0, 0.5):
            cases.append((f"{b}: {name} x{fac:g}", [(el, {key: fac} if key else fac)]))
    return cases


PAPER_FAULTS = [
    ("A.yaw_damper.L", {"c": 0.0}), ("A.yaw_damper.R", {"c": 0.0}),
    ("A.secondary_lateral_damper.F", {"c": 0.0}), ("A.secondary_lateral_damper.R", {"c": 0.0}),
    ("A.secondary_spring.FR", {"z": 2.0}), ("A.primary_spring.1R", {"x": 2.0, "y": 2.0}),
]
CURVY_ROUTE = [
    {"straight": 400},
    {"curve": {"radius_m": 1200, "cant_mm": 100, "length_m": 400, "transition_m": 80, "direction": "left"}},
    {"straight": 300},
    {"curve": {"radius_m": 900, "cant_mm": 120, "length_m": 300, "transition_m": 80, "direction": "right"}},
    {"straight": 3000},
]


CONFIG = ROOT / "config" / "locomon.yaml"  # main() points this at a snapshot
# vehicle -> (config, suffix of its JSON and page names)
VEHICLES = {"loco-0001": (ROOT / "config" / "locomon.yaml", ""),
            "loco-0002": (ROOT / "config" / "vehicles" / "loco-0002.yaml", "-loco-0002")}


def snapshot_config(src: Path, dst_dir: Path) -> Path:
    """Copy the config and its DBC into dst_dir: a matrix run must not see a config edited under it."""
    import shutil

    dst_dir.mkdir(parents=True, exist_ok=True)
    for f in src.parent.iterdir():
        if f.is_file() and f.suffix in (".yaml", ".dbc", ".json", ".json5"):
            shutil.copy2(f, dst_dir / f.name)
    return dst_dir / src.name


def scenario(name, seed, layout, duration_s, speed_kmh=100.0, track_class=5, route=None, profile=None, faults=()):
    d = {
        "name": name,
        "config": str(CONFIG),
        "direction": "end1_leading",
        "route": route or [{"straight": 6000}],
        "track_class": track_class,
        "seed": seed,
        "layout": layout,
        "duration_s": duration_s,
        "faults": [{"element": e, "scale": s, **({"onset_s": o} if o else {})} for e, s, o in
                   [(f[0], f[1], f[2] if len(f) > 2 else 0.0) for f in faults]],
    }
    if profile:
        d["speed_profile"] = profile
    else:
        d["speed_kmh"] = speed_kmh
    return d


def speed_at(scn_dict, t_s: float) -> float:
    prof = scn_dict.get("speed_profile")
    if not prof:
        return scn_dict["speed_kmh"] / 3.6
    ts = [p[0] for p in prof]
    vs = [p[1] for p in prof]
    return float(np.interp(t_s, ts, vs)) / 3.6


COMMISSIONING = False  # main(): apply each simulated installation's commissioning record


def simulate(scn_dict, with_record: bool = False):
    """The recording's channel table (and, with_record, the commissioning record of its simulated
    installation: tilt/flip-test gains and surveyed points, simulator.run.commissioning_record)."""
    from simulator.run import channel_table, commissioning_record
    from simulator.run import simulate as sim
    from simulator.scenario import parse_scenario

    res = sim(parse_scenario(scn_dict, None), progress=False)
    return (channel_table(res), commissioning_record(res)) if with_record else channel_table(res)


def commissioned_config(cfg, record: dict, layout: str):
    """The config with this installation's commissioning record applied (as on a vehicle in service)."""
    import tempfile

    from locomon_edge.config import load_config
    from simulator.run import write_commissioning

    path = Path(tempfile.mkdtemp(prefix="commissioning_", dir=CONFIG.parent)) / "commissioning.yaml"
    write_commissioning(path, record)
    return load_config(CONFIG, overrides={"sensors.layout": layout, "commissioning.file": str(path)})


def blocks_from_table(cols, vehicle, offset: int, block_ticks: int = 200):
    from locomon_edge.ticks import TickBlock

    t = cols["t"]
    n = t.shape[0]
    values = np.full((n, len(vehicle.channels_all)), np.nan)
    for j, c in enumerate(vehicle.channels_all):
        if c.name in cols:
            values[:, j] = cols[c.name]
    idx = offset + np.arange(n, dtype=np.int64)
    nb = len(vehicle.bogies)
    for a in range(0, n, block_ticks):
        b = min(n, a + block_ticks)
        yield TickBlock(idx[a:b], values[a:b], np.ones((b - a, nb), bool), np.zeros((b - a, nb), np.uint8),
                        reset=(a == 0 and offset > 0))


def fault_limits(settings, kind, prop, quantity=None):
    """(lower, upper) fault limits closest to 1 of a group's bands (None if none)."""
    bands = settings.bands_for(kind, prop, quantity)
    lo = [b.below for b in bands if b.level == "fault" and b.below is not None]
    hi = [b.above for b in bands if b.level == "fault" and b.above is not None]
    return (max(lo) if lo else None, min(hi) if hi else None)


def run_case(cfg, scn_dict, core_state=None, diag_state=None, offset=0, eval_s=1.0, commissioning=None):
    """Simulate, run core + diagnoser; returns a summary dict (and final states). ``commissioning``:
    apply the installation's record (None: the module's COMMISSIONING)."""
    from locomon_edge.core import MonitoringCore
    from locomon_edge.diagnosis import Diagnoser

    t0 = time.perf_counter()
    if COMMISSIONING if commissioning is None else commissioning:
        cols, record = simulate(scn_dict, with_record=True)
        cfg = commissioned_config(cfg, record, scn_dict["layout"])
    else:
        cols = simulate(scn_dict)
    t_sim = time.perf_counter() - t0
    core = MonitoringCore(cfg)
    diag = Diagnoser(cfg)
    if core_state is not None:
        core.load_state_dict(core_state)
    if diag_state is not None:
        diag.load_state_dict(diag_state)
    fs = cfg.can.sample_rate_hz
    every = int(round(eval_s * fs))
    events, worst, worst_c, k = [], {}, {}, 0
    t1 = time.perf_counter()
    for blk in blocks_from_table(cols, cfg.vehicle, offset):
        core.step(blk)
        k += len(blk)
        if k % every:
            continue
        t_s = k / fs
        evs = diag.update(core.estimates(), int(blk.sample_index[-1]), speed_mps=speed_at(scn_dict, t_s))
        events += [dict(t_s=t_s, event=e.event, components=list(e.alarm.components), severity=e.alarm.severity,
                        condition=e.alarm.condition, ratio=e.alarm.ratio, kind=e.alarm.kind,
                        quantity=e.alarm.quantity) for e in evs]
        for h in diag.health():
            if h.get("state") not in ("ok", "watch", "fault") or h.get("held") or "ratio" not in h:
                continue
            lo, hi = fault_limits(cfg.diagnosis, *diag._tracker_kind[h["key"]])
            k_sig = cfg.diagnosis.verdict.confidence_sigma
            r, sd = h["ratio"], h["ratio_std"]
            q = qc = 0.0  # point estimate / decision statistic (r -+ k std) over the limit's distance
            if lo is not None and r < 1:
                q, qc = (1 - r) / (1 - lo), (1 - r - k_sig * sd) / (1 - lo)
            if hi is not None and r > 1:
                q, qc = (r - 1) / (hi - 1), (r - k_sig * sd - 1) / (hi - 1)
            if q > worst.get(h["key"], (0.0,))[0]:
                worst[h["key"]] = (q, r, t_s)
            if qc > worst_c.get(h["key"], (0.0,))[0]:
                worst_c[h["key"]] = (qc, r, sd, t_s)
    t_run = time.perf_counter() - t1
    duration = k / fs
    dist_km = sum(speed_at(scn_dict, t) for t in np.arange(0, duration, 1.0)) / 1000.0
    return {
        "name": scn_dict["name"],
        "seed": scn_dict["seed"],
        "duration_s": duration,
        "distance_km": dist_km,
        "events": events,
        "raised": [e for e in events if e["event"] == "raised"],
        "worst": sorted(([k_, *v] for k_, v in worst.items()), key=lambda x: -x[1])[:5],
        "worst_decision": sorted(([k_, *v] for k_, v in worst_c.items()), key=lambda x: -x[1])[:5],
        "health": diag.health(),
        "timing_s": {"simulate": round(t_sim, 2), "core_and_diagnosis": round(t_run, 2)},
        "_core_state": core.state_dict(),
        "_diag_state": diag.state_dict(),
    }


def public(res):
    return {k: v for k, v in res.items() if not k.startswith("_") and k != "health"}


def groups_for(health, element):
    """Families (health entries) containing an element, and the group each would name for it."""
    out = []
    for h in health:
        if element in h["elements"]:
            names = " ".join(h["parameters"])
            resolvable = "_front_minus_rear" in names and "_left_minus_right" in names
            out.append((h, [element] if resolvable else list(h["elements"])))
    return out


def judge_fault_run(res, faults, cfg):
    """Per injected element: detected (an alarm containing it), group named (an alarm naming
    exactly its ambiguity group), undetectable (std >= fault size / 3 on every family)."""
    raised = [e for e in res["raised"] if e["kind"] == "suspension"]
    faulted = {e for e, _ in faults}
    rows = []
    for el, scale in faults:
        fams = groups_for(res["health"], el)
        expected = [g for _, g in fams]
        hits = [e for e in raised if el in e["components"]]
        named = [e for e in hits if e["components"] in expected]
        size_std = []
        for h, g in fams:
            f = _scale_for(scale, h["quantity"])
            if f is None:
                continue
            size = abs(f - 1.0) / (len(g) if len(g) > 1 else 1)
            size_std.append((size, h.get("ratio_std", math.nan), h["key"]))
        undetectable = bool(size_std) and all(s[1] >= s[0] / 3 for s in size_std if s[0] > 0)
        # families whose bands raise no alarm (configured health-only: weak estimates)
        alarming = [h for h, _ in fams if _scale_for(scale, h["quantity"]) is not None
                    and any(b.level == "fault" for b in cfg.diagnosis.bands_for(*_kind_prop(h), h["quantity"]))]
        health_only = [f"{h['key'].split(':')[0]}: {h['state']}" for h, _ in fams
                       if _scale_for(scale, h["quantity"]) is not None and h not in alarming]
        rows.append({
            "element": el, "scale": scale, "detected": bool(hits), "group_named": bool(named),
            "first_alarm_s": min((e["t_s"] for e in hits), default=None),
            "alarms": [e["components"] for e in hits],
            "expected_groups": expected,
            "undetectable_by_std": undetectable and not hits,
            "health_only": health_only if not alarming else [],
            "fault_size_vs_std": [(round(s, 3), round(sd, 4) if sd == sd else None, k) for s, sd, k in size_std],
        })
    others = [e for e in raised if not (set(e["components"]) & faulted)]
    return rows, others


def _kind_prop(h):
    kinds = {x.split(".")[1] for x in h["elements"]}
    return ("+".join(sorted(kinds)), "damping" if h["quantity"].endswith("damping") else "stiffness")


def _scale_for(scale, quantity):
    """The factor a fault spec applies to a quantity (None: not affected)."""
    axis = {"longitudinal": "x", "lateral": "y", "vertical": "z", "yaw": None}
    prop = "c" if quantity.endswith("damping") else "k"
    if isinstance(scale, (int, float)):
        return float(scale)
    if prop in scale:
        return float(scale[prop])
    for word, ax in axis.items():
        if f"_{word}_" in quantity or quantity.startswith(word):
            key = ax if prop == "k" else f"c{ax}"
            if ax and key in scale:
                return float(scale[key])
    if prop == "c" and quantity == "yaw_damping" and "c" in scale:
        return float(scale["c"])
    return None


def run_layout(layout, full, onset_s, log):
    from locomon_edge.config import load_config

    cfg = load_config(CONFIG, overrides={"sensors.layout": layout})
    dur = 150.0 if full else 60.0
    out = {"layout": layout}
    # --- fault-free
    if full:
        # 80, 90, 100, 110 and 120 km/h on track classes 4 and 5; every fourth run the curvy route (and 40, 70 below)
        specs = [(80 + 10 * (i % 5), 4 + (i % 2), i % 4 == 3) for i in range(20)]
    else:
        specs = [(80, 4, False), (120, 5, False), (100, 5, True)]
    # low speed: 40 and 70 km/h (excitation moves below the band; estimates must say they have not
    # settled rather than alarm)
    specs += [(40, 4, False), (70, 5, False)] + ([(40, 5, False), (70, 4, False)] if full else [])
    ff = []
    for i, (v, cls, curvy) in enumerate(specs):
        seed = 301 + i  # never used for tuning (training: seeds 1-7)
        if curvy:
            # traction 80 -> 100 km/h at 0.37 m/s^2 (60 s run), service braking 100 -> 70 km/h at 0.69 m/s^2
            prof = [[0, 80], [dur * 0.25, 100], [dur * 0.5, 100], [dur * 0.7, 70], [dur, 70]]
            scn = scenario(f"ff-{seed}-curves", seed, layout, dur, route=CURVY_ROUTE, profile=prof, track_class=cls)
        else:
            scn = scenario(f"ff-{seed}-{v}kmh-c{cls}", seed, layout, dur, speed_kmh=v, track_class=cls)
        r = run_case(cfg, scn)
        log(f"  {layout} {scn['name']}: {len(r['raised'])} alarms, worst {r['worst'][:1]}  {r['timing_s']}")
        ff.append(public(r))
    train = run_case(cfg, scenario("training-seed1", 1, layout, dur))
    log(f"  {layout} training: {len(train['raised'])} alarms, worst {train['worst'][:1]}")
    km = sum(r["distance_km"] for r in ff)
    n_false = sum(len(r["raised"]) for r in ff)
    worst = max((w[1] for r in ff for w in r["worst"]), default=0.0)
    worst_c = max((w[1] for r in ff for w in r["worst_decision"]), default=0.0)
    where = max(([w[1], w[0]] for r in ff for w in r["worst"]), default=[0.0, None])[1]
    out["fault_free"] = {"runs": ff, "false_alarms": n_false, "distance_km": km,
                         "false_alarms_per_10000_km": n_false / km * 1e4 if km else None,
                         "worst_deviation_to_threshold": worst, "worst_group": where,
                         "worst_decision_to_threshold": worst_c, "training": public(train)}
    # --- paper case
    r = run_case(cfg, scenario("paper-fault-case", 1, layout, dur, faults=PAPER_FAULTS))
    rows, others = judge_fault_run(r, PAPER_FAULTS, cfg)
    out["paper_case"] = {"rows": rows, "unexpected_alarms": others, "run": public(r)}
    log(f"  {layout} paper case: named {[x['group_named'] for x in rows]}, unexpected {len(others)}")
    # --- sweep
    sweep = []
    cases = sweep_cases("A") + sweep_cases("B")
    for n, faults in cases:
        r = run_case(cfg, scenario(f"sweep {n}", 7, layout, dur, faults=faults))
        rows, others = judge_fault_run(r, faults, cfg)
        sweep.append({"case": n, "rows": rows, "unexpected_alarms": others, "timing_s": r["timing_s"]})
        log(f"  {layout} sweep {n}: detected {[x['detected'] for x in rows]} named {[x['group_named'] for x in rows]}"
            f" t {[x['first_alarm_s'] for x in rows]} unexpected {len(others)}")
    out["sweep"] = sweep
    tta = {}
    for n in ("one yaw damper failed", "yaw damper pair failed"):
        case = next(s for s in sweep if s["case"] == f"A: {n}")
        tta[n] = min((x["first_alarm_s"] for x in case["rows"] if x["first_alarm_s"] is not None), default=None)
    # --- in service: healthy run, checkpoint, new run with onset
    # without a commissioning record: the two journeys are simulated on different seeds, i.e. with
    # different sensor errors, and a core checkpoint belongs to one config (the record is part of it)
    first = run_case(cfg, scenario("in-service part 1 (healthy)", 31, layout, dur), commissioning=False)
    offset = int(first["duration_s"] * cfg.can.sample_rate_hz)
    second = run_case(cfg, scenario("in-service part 2", 32, layout, onset_s + 90.0,
                                    faults=[("A.yaw_damper.L", {"c": 0.0}, onset_s)]),
                      core_state=first["_core_state"], diag_state=first["_diag_state"], offset=offset,
                      commissioning=False)
    hits = [e for e in second["raised"] if "A.yaw_damper.L" in e["components"]]
    tta["one yaw damper failing in service (after checkpoint restore)"] = (
        min(e["t_s"] for e in hits) - onset_s if hits else None)
    out["in_service"] = {"onset_s": onset_s, "commissioning": False, "run": public(second),
                         "early_alarms": [e for e in second["raised"] if e["t_s"] < onset_s]}
    out["time_to_alarm_s"] = tta
    log(f"  {layout} time to alarm: {tta}")
    return out


def _fmt(x, nd=2):
    return "—" if x is None else (f"{x:.{nd}f}" if isinstance(x, float) else str(x))


def markdown(result) -> str:
    veh = result.get("vehicle", "loco-0001")
    lines = ([f"Vehicle {veh}; {result['machine']}.", ""] if "machine" in result else []) + [
             f"Generated by `python tools/detection_matrix.py{' --full' if result['full'] else ''}"
             f"{' --commissioning' if result.get('commissioning') else ''}"
             f"{'' if veh == 'loco-0001' else ' --vehicle ' + veh}` "
             f"(config {result['config_hash']}, {result['generated_utc'][:10]}); JSON: `{result['json']}`."
             + (" Each run with its simulated installation's commissioning record (`--commissioning`)."
                if result.get("commissioning") else " Sensor errors uncorrected (no commissioning record).")]
    if not result["full"]:
        lines.append(f"**Reduced run**: {result['reduced']}")
    lines += ["", "| | " + " | ".join(r["layout"] for r in result["layouts"]) + " |",
              "|---|" + "---|" * len(result["layouts"])]

    def row(label, f):
        lines.append(f"| {label} | " + " | ".join(f(r) for r in result["layouts"]) + " |")

    row("fault-free runs / km", lambda r: f"{len(r['fault_free']['runs'])} / {r['fault_free']['distance_km']:.1f}")
    row("false alarms (unseen seeds)", lambda r: str(r["fault_free"]["false_alarms"]))
    row("false alarms per 10,000 km", lambda r: _fmt(r["fault_free"]["false_alarms_per_10000_km"], 0))
    row("worst deviation / threshold (goal ≤ 0.5)", lambda r: _fmt(r["fault_free"]["worst_deviation_to_threshold"]))
    row("worst decision statistic (r ∓ 2 std) / threshold (alarm at 1)",
        lambda r: _fmt(r["fault_free"]["worst_decision_to_threshold"]))
    row("worst group", lambda r: (r["fault_free"]["worst_group"] or "—").split(":")[0])
    row("training run: alarms", lambda r: str(len(r["fault_free"]["training"]["raised"])))
    row("paper case: groups named / faults", lambda r: f"{sum(x['group_named'] for x in r['paper_case']['rows'])}"
        f" / {len(r['paper_case']['rows'])}")
    row("paper case: other alarms", lambda r: str(len(r["paper_case"]["unexpected_alarms"])))
    for i, case in enumerate(result["layouts"][0]["sweep"]):
        def cell(r, i=i):
            s = r["sweep"][i]
            rows = s["rows"]
            det = all(x["detected"] for x in rows)
            nam = all(x["group_named"] for x in rows)
            und = all(x["undetectable_by_std"] for x in rows if not x["detected"])
            ho = all(x.get("health_only") for x in rows if not x["detected"])
            t = min((x["first_alarm_s"] for x in rows if x["first_alarm_s"] is not None), default=None)
            txt = ("named" if nam else "detected" if det else "undetectable (std)" if und else
                   "health only (" + ", ".join(h.split(": ")[1] for h in rows[0]["health_only"]) + "), no alarm"
                   if ho else "**missed**")
            extra = f", +{len(s['unexpected_alarms'])} other" if s["unexpected_alarms"] else ""
            return f"{txt} {_fmt(t, 0)} s{extra}" if t is not None else txt + extra
        row(f"sweep: {case['case']}", cell)
    for k in result["layouts"][0]["time_to_alarm_s"]:
        row(f"time to alarm: {k}", lambda r, k=k: _fmt(r["time_to_alarm_s"][k], 0) + " s")
    return "\n".join(lines)


def write_page(page: Path, block: str) -> None:
    """The matrix between the detection-matrix markers of the results page."""
    replace_between(page, BEGIN, END, block)


def main(layouts=("recommended", "paper"), full=False, json_path=None, page=None, onset_s=None,
         progress=True, commissioning=False, vehicle="loco-0001") -> int:
    from locomon_edge.config import load_config
    from accuracy_table import machine_and_load

    import tempfile

    global CONFIG, COMMISSIONING
    COMMISSIONING = bool(commissioning)
    log = print if progress else (lambda *a, **k: None)
    CONFIG = snapshot_config(VEHICLES[vehicle][0], Path(tempfile.mkdtemp(prefix="detection_matrix_")))
    onset = onset_s if onset_s is not None else (600.0 if full else 120.0)
    json_path = Path(json_path or RESULTS_DIR / f"detection_matrix{VEHICLES[vehicle][1]}.json")
    t0 = time.perf_counter()
    result = {
        "full": full,
        "reduced": None if full else (
            "5 unseen fault-free runs of 60 s, two at 40 and 70 km/h (full: 24 of 150 s), one training run, the sweep on both bogies "
            f"with runs of 60 s, in-service onset at {onset:g} s after a 60 s healthy "
            "run (full: 600 s)"),
        "commissioning": COMMISSIONING,
        "vehicle": vehicle,
        "config_hash": load_config(CONFIG).config_hash,
        "generated_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "json": json_path.name,
        "layouts": [run_layout(lay, full, onset, log) for lay in layouts],
    }
    result["wall_time_s"] = round(time.perf_counter() - t0, 1)
    result["machine"] = machine_and_load()
    json_path.write_text(json.dumps(result, indent=1, default=float), encoding="utf-8")
    block = markdown(result)
    if page:
        write_page(Path(page), block)
    log(block)
    log(f"wall time {result['wall_time_s']} s -> {json_path}")
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="the acceptance matrix (20 unseen runs, 150 s runs, onset 600 s)")
    ap.add_argument("--layouts", nargs="+", default=["recommended", "paper"], choices=["recommended", "paper"])
    ap.add_argument("--json", type=Path, default=None, help="JSON output (default docs/results/detection_matrix.json)")
    ap.add_argument("--page", "--readme", dest="page", type=Path, nargs="?", const=RESULTS_DIR / "detection-matrix.md",
                    help="results page to write the matrix into (default docs/results/detection-matrix.md)")
    ap.add_argument("--onset-s", type=float, default=None, help="in-service onset time (default 120, full 600)")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--commissioning", action="store_true",
                    help="apply each simulated installation's commissioning record (measured gains and positions)")
    ap.add_argument("--vehicle", choices=sorted(VEHICLES), default="loco-0001",
                    help="the vehicle's config; another than loco-0001 writes its own JSON and page")
    a = ap.parse_args()
    page = a.page
    if page == RESULTS_DIR / "detection-matrix.md" and a.vehicle != "loco-0001":
        page = RESULTS_DIR / f"detection-matrix{VEHICLES[a.vehicle][1]}.md"
    sys.exit(main(a.layouts, a.full, a.json, page, a.onset_s, not a.quiet, a.commissioning, a.vehicle))
