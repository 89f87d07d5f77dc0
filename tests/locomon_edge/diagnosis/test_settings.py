import copy

import pytest

from locomon_edge.schema import Problems
from locomon_edge.config import DEFAULT_CONFIG, parse_config
from locomon_edge.diagnosis.settings import parse_diagnosis
from locomon_edge.errors import ConfigError


def test_default_section_has_bands_for_every_monitored_kind(config):
    kinds = {e.kind for e in config.vehicle.elements if e.monitored}
    assert {k for k, _ in config.diagnosis.bands} == kinds
    yaw = config.diagnosis.bands_for("yaw_damper", "damping")
    assert yaw[0].below == 0.60 and yaw[0].severity == "critical" and "reduce speed" in yaw[0].advice
    assert yaw[0].latch
    pvd = config.diagnosis.bands_for("primary_vertical_damper", "damping")
    assert {b.severity for b in pvd if b.level == "fault"} == {"maintenance"}


def test_errors_name_the_key_and_are_collected(raw_config):
    data = copy.deepcopy(raw_config)
    sec = data["diagnosis"]
    sec["components"]["yaw_dampr"] = {"damping": []}
    sec["components"]["yaw_damper"]["damping"][0]["below"] = "60 %"
    sec["components"]["yaw_damper"]["damping"][1]["severity"] = "urgent"
    sec["gating"]["hold_conditions"] = ["curving", "rain"]
    sec["verdict"]["raise_s"] = -1.0
    with pytest.raises(ConfigError) as info:
        parse_config(data, DEFAULT_CONFIG)
    text = str(info.value)
    assert "diagnosis.components.yaw_dampr: not a monitored element kind" in text
    assert "diagnosis.components.yaw_damper.damping[0].below: must be a number (got '60 %')" in text
    assert "diagnosis.components.yaw_damper.damping[1].severity: must be one of" in text
    assert "diagnosis.gating.hold_conditions: unknown condition 'rain'" in text
    assert "diagnosis.verdict.raise_s: must be >= 0.0" in text


def test_band_needs_exactly_one_limit_and_fault_advice(config):
    p = Problems()
    parse_diagnosis({"components": {"yaw_damper": {"damping": [{"name": "x", "below": 0.5, "above": 2.0},
                                                               {"name": "y", "below": 0.5}]}}},
                    config.vehicle, p)
    assert any("[0].below: give exactly one" in i for i in p.items)
    assert any("[1].advice: a fault band needs advice" in i for i in p.items)


def test_quantity_overrides_and_tracking_are_parsed_and_checked(config, raw_config):
    d = config.diagnosis
    assert d.tracking.enabled and d.tracking.window_s == 30.0
    soft = d.bands_for("secondary_spring", "stiffness", "secondary_lateral_stiffness")
    assert soft and all(b.level == "watch" for b in soft)
    assert d.bands_for("secondary_spring", "stiffness", "secondary_vertical_stiffness") == \
        d.bands_for("secondary_spring", "stiffness")
    data = copy.deepcopy(raw_config)
    data["diagnosis"]["tracking"]["window_s"] = 0.0
    data["diagnosis"]["tracking"]["windw_s"] = 10.0
    data["diagnosis"]["quantities"]["primary_vertical_stiffness"]["stiffnes"] = []
    with pytest.raises(ConfigError) as info:
        parse_config(data, DEFAULT_CONFIG)
    text = str(info.value)
    assert "diagnosis.tracking.window_s: must be > 0 (got 0.0)" in text
    assert "diagnosis.tracking.windw_s: unknown key" in text
    assert "diagnosis.quantities.primary_vertical_stiffness.stiffnes: must be one of" in text
