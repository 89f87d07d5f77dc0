"""Frame plausibility: the kernel against the numpy oracle, the kinematic residual check (redundant
carbody channels), counts by reason, checkpoints and the config section."""

import numpy as np
import pytest

from locomon_edge.config import load_config
from locomon_edge.errors import ConfigError
from locomon_edge.kinematics import DofIndex, gravity_row, point_row
from locomon_edge.core import MonitoringCore
from locomon_edge.plausibility import REASONS, FramePlausibility, PlausibilitySettings, residual_rows
from locomon_edge.ticks import TickBlock
from tests.oracles import plausibility as oracle


@pytest.fixture(scope="module")
def cfg():
    return load_config(None, {"sensors.layout": "recommended"})


@pytest.fixture(scope="module")
def kin(cfg):
    return MonitoringCore(cfg).kin


def rigid_channels(v, n, seed=3, noise=0.02):
    """Smooth random rigid-body motion of every body as channel values (+ g on z, white noise)."""
    idx = DofIndex(v)
    rng = np.random.default_rng(seed)
    acc = np.apply_along_axis(lambda x: np.convolve(x, np.hanning(60), "same"), 0, rng.normal(size=(n, idx.n))) * 0.1
    ang = np.cumsum(np.cumsum(acc, axis=0), axis=0) * 1e-6
    out = np.full((n, len(v.channels_all)), np.nan)
    for j, c in enumerate(v.channels_all):
        if c.fitted:
            o = idx.offset[c.body]
            out[:, j] = acc[:, o:o + 6] @ point_row(v.bodies[c.body], c.point_m, c.direction)
            out[:, j] += ang[:, o:o + 6] @ gravity_row(c.direction) + 9.80665 * c.direction[2]
    return out + rng.normal(0, noise, out.shape) * np.isfinite(out)


def run_guard(guard, vals, size=10, valid=None):
    n = vals.shape[0]
    valid = np.ones((n, 2), bool) if valid is None else valid
    out_v, out_ok = np.empty_like(vals), np.empty_like(valid)
    for s in range(0, n, size):
        blk = TickBlock(np.arange(s, s + size), vals[s:s + size], valid[s:s + size], np.zeros((size, 2), np.uint8), s == 0)
        res = guard.check(blk)
        out_v[s:s + size], out_ok[s:s + size] = res.values, res.valid
    return out_v, out_ok


def test_the_carbody_is_the_redundant_body_of_the_recommended_layout(cfg, kin):
    rows, R = residual_rows(kin)
    names = [cfg.vehicle.channels_all[c].name for c in rows]
    assert names and all("carbody" in n and n.endswith(".z") for n in names)
    assert {n[0] for n in names} == {"A", "B"}  # seen from both buses
    # R annihilates every rigid motion: residuals of a rigid, noise-free carbody are 0
    vals = rigid_channels(cfg.vehicle, 500, noise=0.0)
    assert np.abs(vals @ np.nan_to_num(R).T).max() < 1e-9


def test_kernel_matches_the_numpy_oracle(cfg, kin):
    v = cfg.vehicle
    guard = FramePlausibility(v, 1000.0, kinematics=kin)
    twin = FramePlausibility(v, 1000.0, kinematics=kin)
    vals = rigid_channels(v, 3000)
    rng = np.random.default_rng(1)
    car = [j for j, c in enumerate(v.channels_all) if c.name == "B.carbody_L.z"][0]
    fitted_a = [j for j, c in enumerate(v.channels_all) if c.bogie == "A" and c.fitted]
    vals[700, car] += 8.0  # one carbody channel wrong: kinematic residual (bus B)
    vals[1200, fitted_a] = rng.uniform(-30, 30, len(fitted_a))  # absurd frame: jumps (bus A)
    vals[1800, fitted_a] = [c.range_m_s2 for c in np.array(v.channels_all)[fitted_a]]  # saturated
    vals[2100:2105, 3] = np.nan
    valid = np.ones((3000, 2), bool)
    valid[2500:2510, 1] = False
    got_v, got_ok = run_guard(guard, vals, 20, valid)
    exp_v, exp_ok = np.empty_like(vals), np.empty_like(valid)
    nb = len(twin.bogies)
    for s in range(0, 3000, 20):
        ov, oo = np.empty((20, vals.shape[1])), np.empty((20, nb), bool)
        oracle.plausibility_block(vals[s:s + 20], valid[s:s + 20], s == 0, twin.last, twin.scale, twin.seen,
                                  twin.warmup_ticks, twin.range, twin._par, twin._fit_ptr, twin._fit_cols,
                                  twin._frame_ptr, twin._frame_cols, twin._r_ptr, twin._r_col, twin._r_dat, twin._r_sd,
                                  twin._r_bogie, twin.r_mean, twin._counts, ov, oo)
        twin.seen += 20
        exp_v[s:s + 20], exp_ok[s:s + 20] = ov, oo
    assert np.array_equal(got_ok, exp_ok)
    assert np.array_equal(np.isnan(got_v), np.isnan(exp_v))
    assert np.allclose(guard.scale, twin.scale, rtol=1e-12) and np.allclose(guard.r_mean, twin.r_mean, rtol=1e-9)
    assert guard.health() == twin.health()
    c = guard.counts
    assert set(c) == set(REASONS) and c["kinematic_residual"] >= 1 and c["jump"] >= 1 and c["saturated"] >= 1
    assert not got_ok[700, 1] and got_ok[700, 0]  # the residual names the bus of the wrong channel
    assert np.isnan(got_v[700, guard.frame_cols[1]]).all() and not np.isnan(got_v[700, fitted_a]).any()


def test_clean_rigid_motion_passes_and_a_threshold_of_zero_switches_the_check_off(cfg, kin):
    v = cfg.vehicle
    vals = rigid_channels(v, 4000, seed=5)
    guard = FramePlausibility(v, 1000.0, kinematics=kin)
    _, ok = run_guard(guard, vals)
    assert ok.all() and sum(guard.counts.values()) == 0
    car = [j for j, c in enumerate(v.channels_all) if c.name == "A.carbody_pivot.z"][0]
    vals[2000, car] += 5.0
    off = FramePlausibility(v, 1000.0, PlausibilitySettings(kinematic_residual_m_s2=0.0), kinematics=kin)
    on = FramePlausibility(v, 1000.0, kinematics=kin)
    assert run_guard(off, vals)[1].all()
    ok = run_guard(on, vals)[1]
    assert not ok[2000, 0] and ok.sum() == ok.size - 1


def test_a_lasting_offset_is_learned_and_a_state_round_trip_continues(cfg, kin):
    v = cfg.vehicle
    vals = rigid_channels(v, 6000, seed=9)
    car = [j for j, c in enumerate(v.channels_all) if c.name == "B.carbody_R.z"][0]
    vals[1000:, car] += 3.0  # a bias step of 3 thresholds: flagged for a few tau, then learned
    guard = FramePlausibility(v, 1000.0, kinematics=kin)
    ok = run_guard(guard, vals)[1]
    assert not ok[1000, 1] and ok[5000:].all() and not (~ok[:1000]).any()
    a = FramePlausibility(v, 1000.0, kinematics=kin)
    run_guard(a, vals[:3000])
    b = FramePlausibility(v, 1000.0, kinematics=kin)
    b.load_state_dict(a.state_dict())
    ok_b = np.vstack([run_guard(b, vals[3000:])[1]])
    assert np.array_equal(ok_b, ok[3000:]) and b.health() == guard.health()


def test_old_checkpoints_without_reason_counts_load(cfg, kin):
    g = FramePlausibility(cfg.vehicle, 1000.0, kinematics=kin)
    d = g.state_dict()
    d.pop("reason_counts")
    d.pop("residual_mean")
    d["counts"] = np.array([3, 1])
    g.load_state_dict(d)
    assert g.health()["A"]["implausible_frames"] == 3 and sum(g.counts.values()) == 0


@pytest.mark.parametrize("key, value, fragment", [
    ("plausibility.kinematic_residual_m_s2", -1.0, "kinematic_residual_m_s2"),
    ("plausibility.jump_factor", "big", "jump_factor"),
    ("plausibility.min_fraction", 1.5, "min_fraction"),
    ("plausibility.residual_m_s2", 1.0, "plausibility.residual_m_s2: unknown key"),
])
def test_config_errors_name_the_key_and_the_value(key, value, fragment):
    with pytest.raises(ConfigError) as e:
        load_config(None, {key: value})
    msg = str(e.value)
    assert fragment in msg and (str(value) in msg or "unknown key" in msg)


def test_config_thresholds_reach_the_core():
    cfg = load_config(None, {"sensors.layout": "recommended", "plausibility.kinematic_residual_m_s2": 0.5,
                             "plausibility.jump_factor": 20.0})
    core = MonitoringCore(cfg)
    assert core.plausibility.settings.kinematic_residual_m_s2 == 0.5 and core.plausibility.jump_factor == 20.0
    assert len(core.plausibility.residual_channels) == 6
