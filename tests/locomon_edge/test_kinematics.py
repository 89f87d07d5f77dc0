"""Kinematics: exact rigid-body reconstruction, observability, and the gravity correction
validated on a tilt-only input."""

import numpy as np
import pytest

from locomon_edge.config import load_config
from locomon_edge.core import MonitoringCore
from locomon_edge.dsp import MotionChain
from locomon_edge.kinematics import DofIndex, Kinematics, MotionFrontEnd, bandpass_sos, sos_integrate2
from locomon_edge.vehicle import G

FS = 1000.0


@pytest.fixture(scope="module", params=["recommended", "paper"])
def cfg(request):
    return load_config(None, {"sensors.layout": request.param})


def channels_from_motion(vehicle, acc, angles=None):
    """Independent forward model: s = d . (a_cg + alpha x r) + g (d_y roll - d_x pitch)."""
    idx = DofIndex(vehicle)
    n = acc.shape[0]
    out = np.full((n, len(vehicle.channels_all)), np.nan)
    for j, c in enumerate(vehicle.channels_all):
        if not c.fitted:
            continue
        o = idx.offset[c.body]
        a = acc[:, o : o + 3]
        alpha = acc[:, o + 3 : o + 6]
        r = np.array(c.point_m) - np.array(vehicle.bodies[c.body].cg_m)
        point = a + np.cross(alpha, r)
        d = np.array(c.direction)
        out[:, j] = point @ d
        if angles is not None:
            th = angles[:, o + 3 : o + 6]
            out[:, j] += G * (d[1] * th[:, 0] - d[0] * th[:, 1])
    return out


def test_rigid_body_accelerations_are_reconstructed_exactly(cfg):
    v = cfg.vehicle
    idx = DofIndex(v)
    kin = Kinematics(v, np.eye(idx.n), [idx.name(i) for i in range(idx.n)])
    rng = np.random.default_rng(1)
    acc = rng.normal(size=(50, idx.n))
    est = kin.body_accelerations(channels_from_motion(v, acc))
    obs = kin.observed_dof
    assert obs.sum() > 40
    # every fully observed DOF comes back exactly; unobserved ones are listed, not invented
    assert np.allclose(est[:, obs], acc[:, obs], atol=1e-9)
    unobs = set(kin.unobserved_dofs)
    assert {"carbody.x", "A.bogie_frame.x", "A.traction_motor_1.roll"} <= unobs
    assert "A.bogie_frame.yaw" not in unobs and "A.wheelset_1.y" not in unobs
    if v.layout == "paper":
        assert {"carbody.y", "carbody.roll", "carbody.yaw"} <= unobs
    else:
        assert not {"carbody.y", "carbody.roll", "carbody.yaw"} & unobs


def test_element_relative_accelerations_exact_where_observed(cfg):
    core = MonitoringCore(cfg)
    kin = core.kin
    rng = np.random.default_rng(2)
    acc = rng.normal(size=(40, core.index.n))
    q = kin.accelerations(channels_from_motion(cfg.vehicle, acc))
    want = acc @ core.functionals.T
    # the per-motor modules' rows take the motor at its axle from the wheelset through the motor
    # bearings (rigid there): exact only for motion obeying that, checked in test_motor_link_module
    motor = np.array([".motor_link_" in name for name in core.quantity_names])
    full = np.array([qo.observed_fraction > 1 - 1e-9 for qo in kin.quantities]) & ~motor
    assert full.sum() >= (60 if cfg.vehicle.layout == "recommended" else 50)
    assert np.allclose(q[:, full], want[:, full], rtol=1e-9, atol=1e-9)
    # the motor link sees the motor only at its sensor (= the link point): observed although the
    # motor's z and pitch are not separately
    i = core.quantity_names.index("A.vertical.Kmz1")
    assert full[i]
    if cfg.vehicle.layout == "paper":
        j = core.quantity_names.index("A.lateral.Csy")
        assert not full[j] and "carbody.y" in kin.quantities[j].unobserved_dofs


def test_sos_integrate2_is_exactly_T_squared_F():
    sos = bandpass_sos((0.4, 25.0), 3, 2, FS)
    s2 = sos_integrate2(sos, FS)
    f = np.array([0.3, 1.0, 4.0, 20.0, 100.0])
    z = np.exp(2j * np.pi * f / FS)

    def resp(s):
        h = np.ones_like(z)
        for b0, b1, b2, _, a1, a2 in s:
            h *= (b0 + b1 / z + b2 / z**2) / (1 + a1 / z + a2 / z**2)
        return h

    T = (0.5 / FS) * (1 + 1 / z) / (1 - 1 / z)
    assert np.allclose(resp(s2), T**2 * resp(sos), rtol=1e-9)
    with pytest.raises(ValueError, match="two zeros"):
        sos_integrate2(bandpass_sos((0.4, 25.0), 1, 2, FS), FS)


def _tilt_only(cfg, n, exact):
    """Frame of bogie A rolls only: returns (channels, true body accelerations)."""
    v = cfg.vehicle
    idx = DofIndex(v)
    t = np.arange(n) / FS
    o = idx.offset["A.bogie_frame"] + 3
    rng = np.random.default_rng(3)
    acc = np.zeros((n, idx.n))
    ang = np.zeros((n, idx.n))
    if exact:
        # alpha random, phi its trapezoid double integral: the discrete identity the chain uses
        a = np.convolve(rng.normal(size=n), np.hanning(60), "same") * 0.05
        w = np.concatenate([[0.0], np.cumsum(0.5 / FS * (a[1:] + a[:-1]))])
        phi = np.concatenate([[0.0], np.cumsum(0.5 / FS * (w[1:] + w[:-1]))])
    else:
        fr = np.array([0.7, 1.3, 2.9, 6.1])
        amp = 2e-3 * np.array([1.0, 0.7, 0.4, 0.2])
        ph = rng.uniform(0, 2 * np.pi, 4)
        phi = (amp * np.sin(2 * np.pi * fr * t[:, None] + ph)).sum(axis=1)
        a = -(amp * (2 * np.pi * fr) ** 2 * np.sin(2 * np.pi * fr * t[:, None] + ph)).sum(axis=1)
    acc[:, o] = a
    ang[:, o] = phi
    return channels_from_motion(v, acc, ang), acc


@pytest.mark.parametrize("derivative", [True, False])
@pytest.mark.parametrize("exact", [True, False])
def test_gravity_correction_cancels_a_tilt_only_input(cfg, derivative, exact):
    """Issue 3 item 8a: with the correction applied at the right stage, a pure roll of the frame
    leaves exactly the true (kinematic) motions in every slot; without it, g*phi shows up as
    lateral motion. Reference: the same chain on the true quantities (no gravity)."""
    core = MonitoringCore(cfg)
    kin = core.kin
    n = 60000
    skip = 40000  # the rolling body's initial angular velocity leaves a slow start-up transient
    vals, acc = _tilt_only(cfg, n, exact)
    vals = np.nan_to_num(vals)
    q_true = np.ascontiguousarray(acc @ core.functionals.T)
    out = {}
    for grav in (True, False):
        fe = MotionFrontEnd(kin, FS, (0.4, 25.0), 3, 2, 0.1, derivative, grav)
        fe.reset(vals[0])
        out[grav] = [x.copy() for x in fe.process(vals)]
    # the same chain (MotionFrontEnd's filters) on the quantities themselves
    ref_chain = MotionChain(len(core.quantity_names), FS, (0.4, 25.0), 3, 0.1, derivative,
                            sos=bandpass_sos((0.4, 25.0), 3, 2, FS))
    ref = [x.copy() for x in ref_chain.process(q_true)]
    checked = 0
    for name in ("A.lateral.output", "A.lateral.Kpy1", "A.yaw.Kpy3", "A.lateral.Csy"):
        col = core.quantity_names.index(name)
        if kin.quantities[col].unobserved_dofs:
            continue
        for k in range(3):
            err_on = np.sqrt(np.mean((out[True][k][skip:, col] - ref[k][skip:, col]) ** 2))
            err_off = np.sqrt(np.mean((out[False][k][skip:, col] - ref[k][skip:, col]) ** 2))
            assert err_off > 0
            assert err_on < (1e-3 if exact else 0.01) * err_off, (name, k, err_on, err_off)
            checked += 1
    assert checked >= 9
    # vertical motions are untouched by the correction
    iz = core.quantity_names.index("A.vertical.output")
    assert np.allclose(out[True][2][:, iz], out[False][2][:, iz])


def test_gravity_feedback_is_zero_for_both_layouts(cfg):
    """The tilt angles come from vertical channels only, so the correction is not circular."""
    assert MonitoringCore(cfg).kin.gravity_feedback < 1e-9


def test_csr_kernel_equals_its_interpreted_form_and_the_dense_product():
    from locomon_edge.kinematics import Csr, csr_apply

    rng = np.random.default_rng(4)
    A = rng.normal(size=(7, 5)) * (rng.random((7, 5)) < 0.5)
    cols = np.array([4, 0, 6, 2, 3])
    x = rng.normal(size=(9, 8))
    c = Csr(A, cols)
    got = c.apply(x)
    assert np.allclose(got, x[:, cols] @ A.T, rtol=1e-12, atol=1e-12)
    twin = np.zeros_like(got)
    csr_apply.py_func(x, c.cols, c.indptr, c.indices, c.data, twin, 1.0, False)
    assert np.array_equal(twin, got) or np.allclose(twin, got, rtol=1e-15, atol=1e-15)
    acc = got.copy()
    c.apply(x, acc, -2.0, True)
    assert np.allclose(acc, -got, atol=1e-12)
    twin_acc = got.copy()
    csr_apply.py_func(x, c.cols, c.indptr, c.indices, c.data, twin_acc, -2.0, True)
    assert np.allclose(twin_acc, acc, rtol=1e-15, atol=1e-15)


@pytest.mark.parametrize("derivative", [True, False])
def test_front_end_on_channels_equals_the_chain_on_the_quantities(cfg, derivative):
    """The chain runs on the used channels and M after it (slot_k(M s) = M slot_k(s), the chain
    being LTI): the same as filtering the quantities themselves, restart included, to rounding."""
    core = MonitoringCore(cfg)
    kin = core.kin
    rng = np.random.default_rng(11)
    vals = np.zeros((3000, kin.n_channels_all))
    vals[:, kin.used] = np.cumsum(rng.normal(size=(3000, kin.used.size)), axis=0) * 0.01 + 9.8
    fe = MotionFrontEnd(kin, FS, (0.4, 25.0), 3, 2, 0.1, derivative, False)
    assert fe.chain.n_channels == kin.used.size < len(kin.names)
    fe.reset(vals[0])
    first = [x.copy() for x in fe.process(vals[:1700])]  # views of the front end's buffers: copy
    got = [np.concatenate([a, b]) for a, b in zip(first, fe.process(vals[1700:]))]
    ref_chain = MotionChain(len(kin.names), FS, (0.4, 25.0), 3, 0.1, derivative, sos=bandpass_sos((0.4, 25.0), 3, 2, FS))
    q = kin.accelerations(vals)
    ref_chain.reset(q[0])
    ref = ref_chain.process(q)
    for k in range(3):
        scale = np.abs(ref[k]).max()
        assert scale > 0 and np.abs(got[k] - ref[k]).max() <= 1e-9 * scale, k
