"""The commissioning record (vehicle.parse_commissioning / apply_commissioning): measured sensor gains
and surveyed positions applied to the channels, used by the kinematics; bad records name key and value."""

import copy
from pathlib import Path

import numpy as np
import pytest

from locomon_edge.config import DEFAULT_CONFIG, load_config, load_yaml, parse_config
from locomon_edge.core import MonitoringCore
from locomon_edge.errors import ConfigError
from locomon_edge.kinematics import DofIndex, Kinematics


def write_record(path: Path, vehicle_id: str, channels: dict) -> Path:
    lines = ["schema_version: 1", f"vehicle_id: {vehicle_id}", "uncertainty: {gain: 0.001, position_m: 0.001}",
             "channels:"]
    for name, c in channels.items():
        parts = [f"gain: {c['gain']!r}"]
        for key in ("at_m", "axis"):
            if key in c:
                parts.append(f"{key}: [" + ", ".join(repr(float(x)) for x in c[key]) + "]")
        lines.append(f"  {name}: {{{', '.join(parts)}}}")
    path.write_text("\n".join(lines) + "\n")
    return path


def readings(vehicle, acc, gains, points, axes):
    """Independent forward model of the installed sensors: gain * n . (a_cg + alpha x (P - cg))."""
    idx = DofIndex(vehicle)
    out = np.full((acc.shape[0], len(vehicle.channels_all)), np.nan)
    for j, c in enumerate(vehicle.channels_all):
        if not c.fitted:
            continue
        o = idx.offset[c.body]
        r = np.asarray(points[c.name]) - np.asarray(vehicle.bodies[c.body].cg_m)
        out[:, j] = gains[c.name] * ((acc[:, o:o + 3] + np.cross(acc[:, o + 3:o + 6], r)) @ axes[c.name])
    return out


@pytest.fixture(scope="module")
def installed():
    """A vehicle whose sensors have 1 % gain errors, 5 mm mounting offsets and 0.5 deg misalignments."""
    cfg = load_config(None, {"sensors.layout": "recommended"})
    rng = np.random.default_rng(7)
    gains, points, axes = {}, {}, {}
    for c in cfg.vehicle.channels:
        gains[c.name] = 1.0 + rng.uniform(-0.01, 0.01)
        off = rng.uniform(-5e-3, 5e-3, 3)
        points[c.name] = np.asarray(c.point_m) + off
        n = np.asarray(c.direction) + rng.uniform(-0.006, 0.006, 3)
        axes[c.name] = n / np.linalg.norm(n)
    return cfg, gains, points, axes


def record_of(installed):
    _, gains, points, axes = installed
    return {n: {"gain": gains[n], "at_m": points[n], "axis": axes[n]} for n in gains}


def test_gain_position_and_axis_errors_are_corrected_by_the_commissioning_record(installed, tmp_path):
    cfg, gains, points, axes = installed
    rec = write_record(tmp_path / "rec.yaml", cfg.vehicle.id, record_of(installed))
    cal = load_config(None, {"sensors.layout": "recommended", "commissioning.file": str(rec)})
    assert cal.commissioning is not None and len(cal.commissioning.channels) == len(gains)
    ch = cal.vehicle.channel("A.carbody_lateral.y")
    assert ch.gain == gains[ch.name] and ch.installed_m == tuple(points[ch.name])
    np.testing.assert_allclose(ch.installed_axis, axes[ch.name], rtol=0, atol=1e-15)
    assert ch.point_m == cfg.vehicle.channel(ch.name).point_m  # design point kept (diagnosis pairs by it)
    assert cal.config_hash != cfg.config_hash
    core = MonitoringCore(cfg)
    rng = np.random.default_rng(3)
    acc = rng.normal(size=(40, core.index.n))
    # motions the layout observes (an offset sensor also reads DOFs no channel resolves, which no
    # survey can correct); axle boxes do not turn with the wheelset's spin (pitch)
    idx = DofIndex(cfg.vehicle)
    seen = Kinematics(cfg.vehicle, np.eye(idx.n), [idx.name(i) for i in range(idx.n)]).observed_dof
    acc[:, ~seen] = 0.0
    # an axle-hung motor moves with its wheelset (its bearings) except for its pitch about the axle;
    # with its one vertical channel offset from the link point it reads that roll and pitch too
    for name, body in cfg.vehicle.bodies.items():
        if body.kind != "traction_motor":
            continue
        om, ow = idx.offset[name], idx.offset[f"{body.bogie}.wheelset_{body.axle}"]
        alpha = np.stack([acc[:, ow + 3], rng.normal(size=acc.shape[0]), acc[:, ow + 5]], axis=1)
        r = np.subtract(body.cg_m, cfg.vehicle.bodies[f"{body.bogie}.wheelset_{body.axle}"].cg_m)
        acc[:, om:om + 3] = acc[:, ow:ow + 3] + np.cross(alpha, r)
        acc[:, om + 3:om + 6] = alpha
    want = acc @ core.functionals.T
    s = readings(cfg.vehicle, acc, gains, points, axes)
    full = np.array([q.observed_fraction > 1 - 1e-9 for q in core.kin.quantities])
    raw = Kinematics(cfg.vehicle, core.functionals, core.quantity_names).accelerations(s)
    fixed = Kinematics(cal.vehicle, core.functionals, core.quantity_names).accelerations(s)
    scale = np.abs(want).max()
    assert np.abs(raw - want)[:, full].max() > 1e-3 * scale  # the injected errors are visible ...
    np.testing.assert_allclose(fixed[:, full], want[:, full], rtol=1e-9, atol=1e-9 * scale)  # ... and corrected
    # the secondary lateral deflection (carbody minus frame lateral: Ksy's regressor) in particular
    i = core.quantity_names.index("A.lateral.Ksy")
    assert abs(raw[:, i] - want[:, i]).max() > 1e-3 * abs(want[:, i]).max()
    assert abs(fixed[:, i] - want[:, i]).max() < 1e-9 * abs(want[:, i]).max()
    # and the motor link (Kmz's regressor), which needs the motor's roll and pitch beside its one channel
    i = core.quantity_names.index("A.vertical.Kmz1")
    assert abs(raw[:, i] - want[:, i]).max() > 1e-3 * abs(want[:, i]).max()
    assert abs(fixed[:, i] - want[:, i]).max() < 1e-9 * abs(want[:, i]).max()


def test_a_record_keeps_what_the_layout_observes(installed, tmp_path):
    cfg = installed[0]
    rec = write_record(tmp_path / "rec.yaml", cfg.vehicle.id, record_of(installed))
    cal = load_config(None, {"sensors.layout": "recommended", "commissioning.file": str(rec)})
    idx = DofIndex(cfg.vehicle)
    a = Kinematics(cfg.vehicle, np.eye(idx.n), [idx.name(i) for i in range(idx.n)])
    b = Kinematics(cal.vehicle, np.eye(idx.n), [idx.name(i) for i in range(idx.n)])
    assert a.unobserved_dofs == b.unobserved_dofs  # mm offsets do not make an unseen DOF "observed"


def test_no_record_leaves_the_channels_nominal():
    cfg = load_config()
    assert cfg.commissioning is None
    assert all(c.gain == 1.0 and c.installed_m == c.point_m for c in cfg.vehicle.channels_all)


def test_a_partial_record_changes_only_its_channels(tmp_path):
    cfg = load_config()
    rec = write_record(tmp_path / "rec.yaml", cfg.vehicle.id, {"B.frame_FL.y": {"gain": 1.02}})
    cal = load_config(None, {"commissioning.file": str(rec)})
    for a, b in zip(cfg.vehicle.channels_all, cal.vehicle.channels_all):
        assert (a == b) == (a.name != "B.frame_FL.y")
    assert cal.vehicle.channel("B.frame_FL.y").gain == 1.02
    assert cal.vehicle.channel("B.frame_FL.y").installed_m == cfg.vehicle.channel("B.frame_FL.y").point_m


def test_bad_record_names_every_key_and_value_at_once(tmp_path):
    cfg = load_config()
    far = np.asarray(cfg.vehicle.channel("A.frame_RL.z").point_m) + [0.0, 0.2, 0.0]
    rec = write_record(tmp_path / "bad.yaml", "loco-9999", {
        "A.axlebox_1L.z": {"gain": 2.0},
        "A.axlebox_9L.z": {"gain": 1.0},
        "A.frame_RL.z": {"gain": 1.0, "at_m": far},
        "A.frame_RL.y": {"gain": 1.0, "axis": [0.0, 0.9, 0.1]},
        "A.frame_FL.y": {"gain": 1.0, "axis": [0.0, 0.9848, 0.1736]},
    })
    rec.write_text(rec.read_text() + "  A.motor_1.z: {gian: 1.0}\n")
    data = load_yaml(DEFAULT_CONFIG)
    data = copy.deepcopy(data)
    data["commissioning"] = {"file": str(rec)}
    with pytest.raises(ConfigError) as info:
        parse_config(data, DEFAULT_CONFIG)
    text = str(info.value)
    assert "commissioning[bad.yaml].vehicle_id" in text and "'loco-9999'" in text
    assert "commissioning[bad.yaml].channels.A.axlebox_1L.z.gain" in text and "(got 2.0)" in text
    assert "commissioning[bad.yaml].channels.A.axlebox_9L.z: unknown channel (got 'A.axlebox_9L.z')" in text
    assert "commissioning[bad.yaml].channels.A.frame_RL.z.at_m: surveyed point is 0.200 m" in text
    assert "commissioning[bad.yaml].channels.A.motor_1.z.gain: missing required key" in text
    assert "commissioning[bad.yaml].channels.A.frame_RL.y.axis: must be a unit vector" in text
    assert "commissioning[bad.yaml].channels.A.frame_FL.y.axis: is 10.0 deg from the design axis y" in text
    assert len(info.value.problems) == 7


def test_missing_record_file_and_bad_file_key(tmp_path):
    data = copy.deepcopy(load_yaml(DEFAULT_CONFIG))
    data["commissioning"] = {"file": str(tmp_path / "nope.yaml"), "fil": 1}
    with pytest.raises(ConfigError) as info:
        parse_config(data, DEFAULT_CONFIG)
    text = str(info.value)
    assert "commissioning.file: file not found" in text and "nope.yaml" in text
    assert "commissioning.fil: unknown key" in text
