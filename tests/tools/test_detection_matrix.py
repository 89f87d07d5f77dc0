"""Detection matrix pieces on short simulated recordings (simulator -> core -> diagnosis)."""

import json

import numpy as np
import pytest

import detection_matrix as dm
from locomon_edge.config import load_config
from locomon_edge.core import MonitoringCore
from locomon_edge.diagnosis import Diagnoser, SensorMonitor


@pytest.fixture(scope="module")
def cfg():
    return load_config(overrides={"sensors.layout": "recommended"})


@pytest.mark.slow
def test_in_service_yaw_damper_failure_after_checkpoint_restore_alarms_within_60_s(cfg):
    first = dm.run_case(cfg, dm.scenario("healthy", 31, "recommended", 40.0))
    assert first["raised"] == []
    core_state = {k: np.array(v) for k, v in first["_core_state"].items()}  # as from an npz checkpoint
    diag_state = json.loads(json.dumps(first["_diag_state"]))
    onset = 40.0
    second = dm.run_case(cfg, dm.scenario("onset", 32, "recommended", onset + 70.0,
                                          faults=[("A.yaw_damper.L", {"c": 0.0}, onset)]),
                         core_state=core_state, diag_state=diag_state, offset=int(first["duration_s"] * 1000))
    before = [e for e in second["raised"] if e["t_s"] <= onset]
    assert before == []
    hits = [e for e in second["events"] if e["components"] == ["A.yaw_damper.L", "A.yaw_damper.R"]]
    assert hits, f"no yaw damper alarm; events {second['events']}"
    assert onset < hits[0]["t_s"] <= onset + 60.0
    assert all(e["kind"] == "suspension" for e in second["raised"])


@pytest.mark.slow
def test_stuck_channel_on_a_recording_gives_a_sensor_alarm_and_no_suspension_alarm(cfg):
    cols = dm.simulate(dm.scenario("stuck", 33, "recommended", 40.0))
    stuck = "A.frame_FL.y"
    cols[stuck] = cols[stuck].copy()
    cols[stuck][15000:] = cols[stuck][15000]  # the channel freezes 15 s in
    core, diag = MonitoringCore(cfg), Diagnoser(cfg)
    mon = SensorMonitor(cfg.diagnosis.sensors, cfg.vehicle, cfg.can.sample_rate_hz)
    events, k = [], 0
    for blk in dm.blocks_from_table(cols, cfg.vehicle, 0):
        core.step(blk)
        report = mon.process(blk)
        k += len(blk)
        if k % 1000 == 0:
            events += diag.update(core.estimates(), int(blk.sample_index[-1]), speed_mps=27.8, sensor_report=report)
    assert [(e.event, e.alarm.kind, e.alarm.components) for e in events] == [("raised", "sensor", (stuck,))]
    a = events[0].alarm
    assert a.condition == "stuck" and 15 < a.first_seen.sample_index / 1000 < 18
    assert "A.yaw.Csx" in a.frozen_estimates and "A.lateral.Csy" in a.frozen_estimates
    assert not any(x.startswith("A.vertical") or x.startswith("B.") for x in a.frozen_estimates)
    states = {h["key"]: h["state"] for h in diag.health()}
    assert states["A.yaw_damping:A.yaw_damper.L,A.yaw_damper.R"] == "sensor_fault"
    assert states["B.yaw_damping:B.yaw_damper.L,B.yaw_damper.R"] == "ok"


def test_results_table_goes_between_the_markers_of_its_page(tmp_path):
    page = tmp_path / "detection-matrix.md"
    page.write_text(f"# x\n\ntext\n\n{dm.BEGIN}\nold\n{dm.END}\n\n## Next\n\nmore\n")
    dm.write_page(page, "TABLE 1")
    dm.write_page(page, "TABLE 2")
    text = page.read_text()
    assert text.count(dm.BEGIN) == 1 and text.count(dm.END) == 1
    assert "TABLE 2" in text and "TABLE 1" not in text and "old" not in text
    assert text.index("text") < text.index("TABLE 2") < text.index("## Next")


def test_the_saved_matrix_renders_into_its_results_page():
    """The committed JSON sits beside its page, and the page's block is what the JSON renders to."""
    results = dm.RESULTS_DIR
    saved = json.loads((results / "detection_matrix.json").read_text(encoding="utf-8"))
    page = (results / "detection-matrix.md").read_text(encoding="utf-8")
    block = page[page.index(dm.BEGIN) + len(dm.BEGIN):page.index(dm.END)].strip("\n")
    assert block == dm.markdown(saved)


def test_the_second_vehicles_matrix_renders_into_its_own_page():
    results = dm.RESULTS_DIR
    saved = json.loads((results / "detection_matrix-loco-0002.json").read_text(encoding="utf-8"))
    page = (results / "detection-matrix-loco-0002.md").read_text(encoding="utf-8")
    block = page[page.index(dm.BEGIN) + len(dm.BEGIN):page.index(dm.END)].strip("\n")
    assert saved["vehicle"] == "loco-0002" and block == dm.markdown(saved)


@pytest.mark.slow
def test_commissioning_self_test_on_a_simulated_run(cfg):
    from locomon_edge.diagnosis import self_test

    cols = dm.simulate(dm.scenario("selftest", 34, "recommended", 30.0))
    names = [c.name for c in cfg.vehicle.channels_all]
    x = np.column_stack([cols.get(n, np.full(len(cols["t"]), np.nan)) for n in names])
    lim = cfg.diagnosis.sensors
    # polarity: the mean of each channel (vertical ones read +g as specific force)
    clean = {f["channels"][0]: f["result"] for f in self_test(x, cfg.vehicle, lim, standstill=True)}
    assert set(clean.values()) == {"ok"}
    bad = x.copy()
    bad[:, names.index("B.motor_5.z")] *= -1.0
    res = {f["channels"][0]: f["result"] for f in self_test(bad, cfg.vehicle, lim, standstill=True)}
    assert {k for k, r in res.items() if r != "ok"} == {"B.motor_5.z"} and res["B.motor_5.z"] == "inverted"
    # placement: left/right of an axle box pair swapped
    pairs = {tuple(f["channels"]): f["result"] for f in self_test(x, cfg.vehicle, lim, standstill=False)}
    assert "swapped" not in pairs.values()
    a, b = names.index("A.axlebox_3L.z"), names.index("A.axlebox_3R.z")
    sw = x.copy()
    sw[:, [a, b]] = sw[:, [b, a]]
    pairs = {tuple(f["channels"]): f["result"] for f in self_test(sw, cfg.vehicle, lim, standstill=False)}
    assert pairs[("A.axlebox_3L.z", "A.axlebox_3R.z")] == "swapped"
    assert [k for k, r in pairs.items() if r == "swapped"] == [("A.axlebox_3L.z", "A.axlebox_3R.z")]


def test_the_sweep_covers_each_bogie_each_damper_failed_and_each_spring_kind_doubled_and_halved(cfg):
    ids = {e.id for e in cfg.vehicle.elements}
    for bogie in ("A", "B"):
        cases = dm.sweep_cases(bogie)
        faults = [f for _, fs in cases for f in fs]
        assert all(el in ids and el.startswith(f"{bogie}.") for el, _ in faults)
        failed = {el.split(".")[1] for el, s in faults if s == {"c": 0.0}}
        assert failed == {"yaw_damper", "secondary_lateral_damper", "primary_vertical_damper", "motor_link"}
        assert any(len(fs) == 2 and all(el.split(".")[1] == "yaw_damper" for el, _ in fs) for _, fs in cases)
        scaled = {}
        for el, s in faults:
            if s != {"c": 0.0}:
                factor = s if isinstance(s, float) else s["k"]
                scaled.setdefault(el.split(".")[1], set()).add(factor)
        assert scaled == {k: {2.0, 0.5} for k in ("primary_spring", "secondary_spring", "motor_link")}
    assert {c for c, _ in dm.sweep_cases("A")}.isdisjoint({c for c, _ in dm.sweep_cases("B")})


@pytest.mark.slow
def test_commissioned_config_carries_the_simulated_installations_gains(cfg, tmp_path, monkeypatch):
    monkeypatch.setattr(dm, "CONFIG", dm.snapshot_config(dm.CONFIG, tmp_path / "cfg"))
    cols, record = dm.simulate(dm.scenario("comm", 35, "recommended", 2.0), with_record=True)
    assert set(record["channels"]) <= set(cols)
    c2 = dm.commissioned_config(cfg, record, "recommended")
    assert c2.commissioning is not None
    gains = {c.name: c.gain for c in c2.vehicle.channels_all if c.name in record["channels"]}
    assert gains == pytest.approx({n: v["gain"] for n, v in record["channels"].items()}, rel=1e-5)
    assert max(abs(g - 1.0) for g in gains.values()) > 1e-3  # the installation's 1 % scale factors
