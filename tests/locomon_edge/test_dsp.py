"""Filter design against scipy, streaming filters against sosfilt, kernels against their
interpreted forms and the stage-by-stage oracle,
and the motion chain's common-filter identity."""

import numpy as np
import pytest
import scipy.signal as ss

from locomon_edge import dsp
from locomon_edge import filter_design as fd
from tests.oracles import dsp as oracle

FS = 1000.0


def _resp(sos, w):
    return ss.sosfreqz(sos, w, fs=FS)[1]


@pytest.mark.parametrize(
    "kind,args",
    [
        ("bandpass", (4, 0.5, 20.0)),
        ("bandpass", (2, 0.3, 30.0)),
        ("bandpass", (3, 1.0, 100.0)),
        ("bandpass", (1, 1.0, 10.0)),
        ("highpass", (2, 0.5)),
        ("highpass", (3, 0.2)),
        ("lowpass", (4, 20.0)),
        ("lowpass", (5, 40.0)),
    ],
)
def test_butter_matches_scipy(kind, args):
    ours = getattr(fd, f"butter_{kind}_sos")(*args, FS)
    wn = [args[1], args[2]] if kind == "bandpass" else args[1]
    ref = ss.butter(args[0], wn, kind, fs=FS, output="sos")
    assert ours.shape == ref.shape
    w = np.geomspace(0.01, FS / 2 * 0.999, 3000)
    h_ours, h_ref = _resp(ours, w), _resp(ref, w)
    assert np.max(np.abs(h_ours - h_ref)) / np.max(np.abs(h_ref)) < 1e-9
    # same poles as scipy's design
    assert np.allclose(np.sort_complex(fd.sos_poles(ours)), np.sort_complex(fd.sos_poles(ref)), atol=1e-10)


def test_design_rejects_bad_corners():
    with pytest.raises(ValueError, match="corner"):
        fd.butter_bandpass_sos(2, 0.5, 600.0, FS)
    with pytest.raises(ValueError, match="low_hz < high_hz"):
        fd.butter_bandpass_sos(2, 20.0, 0.5, FS)
    with pytest.raises(ValueError, match="order"):
        fd.butter_lowpass_sos(0, 10.0, FS)


def test_sosfilt_zi_matches_scipy():
    for sos in (fd.butter_bandpass_sos(3, 0.5, 20.0, FS), fd.butter_lowpass_sos(4, 20.0, FS)):
        assert np.allclose(fd.sosfilt_zi(sos), ss.sosfilt_zi(sos), rtol=1e-12, atol=1e-15)


def test_sos_differentiate_is_bilinear_derivative():
    sos = fd.butter_bandpass_sos(2, 0.5, 20.0, FS)
    d = fd.sos_differentiate(sos, FS)
    w = np.array([0.7, 3.0, 11.0, 50.0])
    ratio = _resp(d, w) / _resp(sos, w)
    assert np.allclose(ratio, 2 * FS * 1j * np.tan(np.pi * w / FS), rtol=1e-9)
    with pytest.raises(ValueError, match="z = -1"):
        fd.sos_differentiate(fd.butter_highpass_sos(2, 1.0, FS), FS)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(1)
    return rng.standard_normal((3000, 3)) + np.array([9.81, 0.0, -1.0])


def test_sos_filter_equals_sosfilt_block_and_tick(data):
    sos = fd.butter_bandpass_sos(3, 0.5, 20.0, FS)
    ref = ss.sosfilt(sos, data, axis=0)
    f = dsp.SosFilter(sos, 3)
    assert np.allclose(f.process(data), ref, rtol=0, atol=1e-12 * np.max(np.abs(ref)))
    f.reset()
    ticks = np.vstack([f.process(data[i : i + 1]).copy() for i in range(len(data))])
    assert np.array_equal(ticks, f.reset() or f.process(data).copy())  # bitwise: same recursion
    assert np.allclose(ticks, ref, rtol=0, atol=1e-12 * np.max(np.abs(ref)))


def test_sos_filter_reset_to_steady_matches_sosfilt_zi(data):
    sos = fd.butter_bandpass_sos(2, 0.5, 20.0, FS)
    zi = ss.sosfilt_zi(sos)  # (n_sections, 2)
    x0 = data[0]
    ref, _ = ss.sosfilt(sos, data, axis=0, zi=zi[:, :, None] * x0[None, None, :])
    f = dsp.SosFilter(sos, 3)
    f.reset_to_steady(x0)
    assert np.allclose(f.process(data), ref, rtol=0, atol=1e-12)


def test_sos_kernel_equals_its_interpreted_form(data):
    sos = fd.butter_bandpass_sos(2, 0.5, 20.0, FS)
    x = data[:400]
    s1 = np.random.default_rng(2).standard_normal((sos.shape[0], 3, 2))
    s2 = s1.copy()
    y1, y2 = np.empty_like(x), np.empty_like(x)
    dsp.sos_filter_block(sos, s1, x, y1)
    dsp.sos_filter_block.py_func(sos, s2, x, y2)
    assert np.allclose(y1, y2, rtol=1e-13, atol=1e-13) and np.allclose(s1, s2, rtol=1e-13, atol=1e-13)


def test_sos_filter_state_dict_round_trip(data):
    sos = fd.butter_bandpass_sos(2, 0.5, 20.0, FS)
    f = dsp.SosFilter(sos, 3)
    f.process(data[:1000])
    saved = f.state_dict()
    cont = f.process(data[1000:]).copy()
    g = dsp.SosFilter(sos, 3)
    g.load_state_dict(saved)
    assert np.array_equal(g.process(data[1000:]), cont)
    with pytest.raises(ValueError, match="different coefficients"):
        dsp.SosFilter(fd.butter_bandpass_sos(2, 0.6, 20.0, FS), 3).load_state_dict(saved)
    with pytest.raises(ValueError, match="shape"):
        f.process(np.zeros((5, 2)))


def test_integrator_trapezoid_and_leak():
    dt = 1e-3
    t = np.arange(2000) * dt
    x = np.cos(2 * np.pi * 3.0 * t)[:, None]
    pure = dsp.Integrator(1, dt, 0.0)
    y = pure.process(x)[:, 0]
    # pure trapezoid equals the cumulative trapezoid rule (starting from x[-1] = 0)
    ref = np.concatenate([[x[0, 0] * dt / 2], x[0, 0] * dt / 2 + np.cumsum((x[1:, 0] + x[:-1, 0]) * dt / 2)])
    assert np.allclose(y, ref, atol=1e-12)
    # leaky: y[n] = a y[n-1] + dt/2 (x[n] + x[n-1]), and bounded on a constant input
    leaky = dsp.Integrator(1, dt, 0.5)
    a = np.exp(-2 * np.pi * 0.5 * dt)
    yl = leaky.process(x)[:, 0].copy()
    yy, xp = 0.0, 0.0
    for n in range(len(x)):
        yy = a * yy + dt / 2 * (x[n, 0] + xp)
        xp = x[n, 0]
        assert abs(yy - yl[n]) < 1e-12
    leaky.reset()
    yc = leaky.process(np.ones((20000, 1)))[:, 0]
    assert abs(yc[-1] - dt / (1 - a)) < 1e-6 * dt / (1 - a)  # converges to dt(1+1)/2/(1-a)
    tw = np.zeros((1, 2))
    out = np.empty_like(x)
    dsp.first_order_block.py_func(leaky.coef, tw, x, out)
    assert np.allclose(out[:, 0], yl, atol=1e-14)


@pytest.mark.parametrize("derivative", [False, True])
def test_motion_chain_common_filter_identity(derivative):
    """slot1 = T[slot2] and slot0 = T[slot1] exactly (T = pure trapezoid from rest)."""
    rng = np.random.default_rng(3)
    acc = rng.standard_normal((4000, 2))
    ch = dsp.MotionChain(2, FS, band_hz=(0.5, 20.0), order=2, leak_corner_hz=0.2, derivative=derivative)
    s0, s1, s2 = (s.copy() for s in ch.process(acc))
    trap = dsp.Integrator(2, 1 / FS, 0.0)
    t2 = trap.process(s2).copy()
    trap.reset()
    t1 = trap.process(s1).copy()
    assert np.allclose(t2, s1, rtol=0, atol=1e-9 * np.max(np.abs(s1)))
    assert np.allclose(t1, s0, rtol=0, atol=1e-9 * np.max(np.abs(s0)))


def test_motion_chain_recovers_sine_kinematics():
    """A 3 Hz sine displacement: slot outputs match H-filtered d, v, a (gain/phase of H known)."""
    w = 2 * np.pi * 3.0
    t = np.arange(50000) / FS
    d_true = 1e-3 * np.sin(w * t)
    a_true = -(w**2) * d_true
    ch = dsp.MotionChain(1, FS, band_hz=(0.5, 20.0), order=2, leak_corner_hz=0.1)
    s0, s1, s2 = (s[:, 0].copy() for s in ch.process(a_true[:, None]))
    tail = slice(40000, None)  # start-up transient of H (0.1 Hz leaks) gone
    # displacement-slot / acceleration-slot = T^2 = -(1/w^2) * warping^2, a real ratio
    warp = (w / FS / 2) / np.tan(w / FS / 2)
    assert np.allclose(s0[tail], s2[tail] * (-(warp**2) / w**2), atol=1e-7 * np.max(np.abs(s0[tail])))
    # the acceleration slot is H[a]: amplitude |H(3 Hz)| times the true amplitude
    z = np.exp(1j * w / FS)
    a = ch.hp[2]
    hc = (1 - 1 / z) / (1 - a / z)
    hmag = abs(hc**2 * ss.sosfreqz(ch.sos, [3.0], fs=FS)[1][0])
    assert abs(np.max(np.abs(s2[tail])) / np.max(np.abs(a_true)) - hmag) < 1e-3


def test_motion_chain_kernel_equals_stage_by_stage_oracle_and_blocks():
    rng = np.random.default_rng(4)
    acc = rng.standard_normal((600, 3))
    ch = dsp.MotionChain(3, FS, derivative=True)
    ref = [s.copy() for s in ch.process(acc)]
    ch.reset()
    parts = [[s.copy() for s in ch.process(acc[i : i + 37])] for i in range(0, 600, 37)]
    for k in range(3):
        assert np.array_equal(np.vstack([p[k] for p in parts]), ref[k])
    ss_, fo = np.zeros_like(ch.sos_state), np.zeros_like(ch.fo_state)
    outs = [np.empty_like(acc) for _ in range(3)]
    oracle.motion_chain_block(ch.sos, ss_, ch.integ, ch.hp, fo, acc, *outs)
    for k in range(3):
        assert np.allclose(outs[k], ref[k], rtol=1e-12, atol=1e-12 * np.max(np.abs(ref[k])))


def test_motion_chain_no_drift_on_offset_and_state_dict():
    ch = dsp.MotionChain(1, FS, band_hz=(0.5, 20.0), order=2, leak_corner_hz=0.1)
    ch.reset(acc0=[9.81])
    s0, s1, s2 = ch.process(np.full((50000, 1), 9.81))
    assert np.max(np.abs(s0)) < 1e-9 and np.max(np.abs(s2)) < 1e-9
    ch.reset()
    rng = np.random.default_rng(5)
    acc = rng.standard_normal((2000, 1))
    ch.process(acc[:1000])
    saved = ch.state_dict()
    cont = [s.copy() for s in ch.process(acc[1000:])]
    other = dsp.MotionChain(1, FS, band_hz=(0.5, 20.0), order=2, leak_corner_hz=0.1)
    other.load_state_dict(saved)
    for a, b in zip(other.process(acc[1000:]), cont):
        assert np.array_equal(a, b)
    with pytest.raises(ValueError, match="different filter"):
        dsp.MotionChain(1, FS, derivative=True).load_state_dict(saved)


def test_motion_chain_noise_gain_matches_simulation():
    ch = dsp.MotionChain(1, FS, band_hz=(0.5, 20.0), order=2, leak_corner_hz=0.2)
    g = ch.noise_gain()
    rng = np.random.default_rng(6)
    n = rng.standard_normal((400000, 1))
    outs = [s[:, 0].copy() for s in ch.process(n)]
    o = np.array(outs)[:, 20000:]
    emp = o @ o.T / o.shape[1]
    assert np.allclose(np.diag(emp), np.diag(g), rtol=0.1)
    assert ch.settling_time_s() > 1.0  # leaks at 0.2 Hz: several seconds


@pytest.mark.parametrize("derivative", [False, True])
def test_motion_chain_regression_recovers_stiffness_and_damping(derivative):
    """M a_body = K d + C v, with d, v known only through their acceleration: passing the
    element's relative acceleration and the body acceleration through the same chain and
    regressing slot 2 (output) on slots 0 and 1 recovers K and C (plain and derivative form)."""
    from locomon_edge.estimation import RecursiveLeastSquares

    mass, k_true, c_true = 1000.0, 1.0e6, 2.0e4
    rng = np.random.default_rng(9)
    t = np.arange(int(30 * FS)) / FS
    f = rng.uniform(1.0, 15.0, 40)
    amp = 1e-3 / np.sqrt(40) * rng.uniform(0.5, 1.5, 40)
    ph = rng.uniform(0, 2 * np.pi, 40)
    w = 2 * np.pi * f
    arg = np.outer(t, w) + ph
    d = np.sin(arg) @ amp
    v = np.cos(arg) @ (amp * w)
    a_rel = -(np.sin(arg) @ (amp * w**2))
    a_body = (k_true * d + c_true * v) / mass
    ch = dsp.MotionChain(2, FS, band_hz=(0.5, 20.0), order=2, leak_corner_hz=0.2, derivative=derivative)
    s0, s1, s2 = ch.process(np.column_stack([a_rel, a_body]))
    settle = int(ch.settling_time_s() * FS)
    X = np.column_stack([s0[:, 0], s1[:, 0]])
    Y = mass * s2[:, 1]
    wgt = np.ones(len(t))
    wgt[:settle] = 0.0
    est = RecursiveLeastSquares(2, p0=[1e16, 1e12])
    est.update(X, Y, wgt)
    assert abs(est.theta[0] / k_true - 1) < 3e-3
    assert abs(est.theta[1] / c_true - 1) < 3e-3
