"""The fused core kernel against its twin, the staged pipeline (``MonitoringCore(fused=False)``):
same filter, estimator, known-term and gating state on clean data, lost channels, invalid ticks,
absurd frames, restarts and any block split; checkpoints interchangeable between the two."""

import numpy as np
import pytest

from locomon_edge.config import load_config
from locomon_edge.core import MonitoringCore
from locomon_edge.ticks import TickBlock

from .test_core import channels  # noqa: F401  (fixture: 8 s of rigid-body motion as channel values)


@pytest.fixture(scope="module")
def cfg():
    return load_config(None, {"sensors.layout": "recommended", "estimator.min_used_s": 1.0})


def disturbed(channels):
    """Clean channels with every case the gating must handle."""
    vals = channels.copy()
    n = vals.shape[0]
    valid = np.ones((n, 2), bool)
    valid[1500:1504, 0] = False  # a short bridged stretch on bus A (shorter than SHORT_GAP_S ... and longer)
    valid[2600:2700, 1] = False  # a long one on bus B
    vals[3100:3103, 5] = np.nan  # a lost channel
    vals[4000, :] *= 40.0  # an absurd frame (blanked by the plausibility guard)
    vals[4500:4510, :] = np.nan  # everything lost
    return vals, valid


def stream(vals, valid, sizes, reset_at=()):
    n = vals.shape[0]
    a, k = 0, 0
    while a < n:
        b = min(n, a + sizes[k % len(sizes)])
        k += 1
        yield TickBlock(np.arange(a, b), vals[a:b], valid[a:b], np.zeros((b - a, 2), np.uint8), a in reset_at)
        a = b


def state(core):
    return {k: np.asarray(v) for k, v in core.state_dict().items()}


def assert_states_close(sa, sb, rtol=1e-9):
    assert sa.keys() == sb.keys()
    for k in sa:
        a, b = sa[k], sb[k]
        if a.dtype.kind == "f":
            scale = np.maximum(np.maximum(np.abs(a), np.abs(b)), 1e-300)
            close = (a == b) | (np.isnan(a) & np.isnan(b)) | (np.abs(a - b) <= rtol * np.maximum(scale, np.abs(a).max(initial=0)))
            assert close.all(), (k, np.max(np.abs(a - b)))
        else:
            assert np.array_equal(a, b), k


@pytest.mark.parametrize("sizes", [[250], [1, 7, 200, 33, 10]])
def test_fused_kernel_equals_the_staged_pipeline(cfg, channels, sizes):
    vals, valid = disturbed(channels)
    cores = {}
    for fused in (False, True):
        core = MonitoringCore(cfg, fused=fused)
        assert core.fused == fused
        for blk in stream(vals, valid, sizes, reset_at=(6000,)):
            core.step(blk)
        cores[fused] = core
    assert_states_close(state(cores[False]), state(cores[True]))
    ea, eb = cores[False].estimates(), cores[True].estimates()
    ident = [e.identifiable for e in ea]
    a = np.array([e.estimate for e in ea])
    b = np.array([e.estimate for e in eb])
    assert np.allclose(a[ident], b[ident], rtol=1e-9, atol=1e-9 * np.abs(a).max())
    assert [(e.settled, e.frozen) for e in ea] == [(e.settled, e.frozen) for e in eb]
    # something happened: the estimators ran, were gated and the guard blanked the absurd frame
    used = [m.rls.n_updates for m in cores[True].modules]
    assert min(used) > 1000 and max(used) < vals.shape[0] - cores[True].settle_ticks
    assert cores[True].plausibility.health()["A"]["implausible_frames"] >= 1


def test_fused_checkpoint_continues_in_either_engine(cfg, channels):
    vals, valid = disturbed(channels)
    gen = list(stream(vals, valid, [250]))
    full = MonitoringCore(cfg)
    for blk in gen:
        full.step(blk)
    first = MonitoringCore(cfg, fused=True)
    for blk in gen[:13]:
        first.step(blk)
    for fused in (True, False):
        second = MonitoringCore(cfg, fused=fused)
        second.load_state_dict(first.state_dict())
        for blk in gen[13:]:
            second.step(blk)
        assert_states_close(state(second), state(full))


@pytest.mark.parametrize("overrides", [{f"modules.motor_link_{i}.enabled": True for i in (1, 2, 3)},  # the default
                                       {f"modules.motor_link_{i}.enabled": False for i in (1, 2, 3)},  # paper's three
                                       {"estimator.forgetting_factor": 0.9995},  # discounted known terms
                                       {"estimator.algorithm": "bias_compensated"},
                                       {"signal_chain.gravity_correction": False}])
def test_fused_kernel_equals_the_staged_pipeline_in_other_configurations(channels, overrides):
    cfg = load_config(None, {"sensors.layout": "recommended", "estimator.min_used_s": 1.0, **overrides})
    vals, valid = disturbed(channels)
    cores = []
    for fused in (False, True):
        core = MonitoringCore(cfg, fused=fused)
        for blk in stream(vals, valid, [97, 300]):
            core.step(blk)
        cores.append(core)
    assert_states_close(state(cores[0]), state(cores[1]))
    assert any(m.known_acc.any() for m in cores[1].modules)


@pytest.mark.parametrize("overrides", [{}, {"signal_chain.derivative_form": False}])
def test_fused_kernel_equals_the_staged_pipeline_with_bearing_compliance(channels, overrides):
    """The motor modules' bearing-compliance terms (two-tick history across any block split and a
    restart mid-stream) are the same in both engines; their history is part of the state."""
    on = {f"modules.motor_link_{i}.enabled": True for i in (1, 2, 3)}
    cfg = load_config(None, {"sensors.layout": "recommended", "estimator.min_used_s": 1.0, **on, **overrides})
    vals, valid = disturbed(channels)
    cores = []
    for fused in (False, True):
        core = MonitoringCore(cfg, fused=fused)
        for blk in stream(vals, valid, [1, 7, 200, 33, 10], reset_at=(2216,)):
            core.step(blk)
        cores.append(core)
    sa, sb = state(cores[0]), state(cores[1])
    assert sum(k.startswith("compliance/") for k in sa) == 6
    assert all(np.any(sa[k] != 0.0) for k in sa if k.startswith("compliance/"))
    assert_states_close(sa, sb)


def test_tracking_estimators_take_the_staged_path():
    cfg = load_config(None, {"sensors.layout": "recommended", "estimator.tracking.enabled": True})
    assert not MonitoringCore(cfg).fused


def test_estimate_records_are_ordinary_frozen_records(cfg, channels):
    import dataclasses

    from locomon_edge.records import ParameterEstimate

    core = MonitoringCore(cfg)
    for blk in stream(channels[:3000], np.ones((3000, 2), bool), [500]):
        core.step(blk)
    est = core.estimates()
    assert len(est) > 60
    for e in est:
        made = ParameterEstimate(**{f.name: getattr(e, f.name) for f in dataclasses.fields(e)})
        assert type(e) is ParameterEstimate and e == made and hash(e) == hash(made) and repr(e) == repr(made)
    with pytest.raises(dataclasses.FrozenInstanceError):
        est[0].estimate = 1.0


def test_combination_stats_equals_its_twin_and_the_quadratic_forms():
    from locomon_edge.core.fused_kernel import combination_stats

    rng = np.random.default_rng(3)
    n = 7
    A = rng.normal(size=(n, n))
    cov_n, P_n = A @ A.T, np.linalg.inv(A @ A.T + np.eye(n))
    scale = rng.uniform(1e3, 1e7, n)
    d0 = rng.uniform(0.5, 2.0, n) * scale * scale
    W = rng.normal(size=(4, n))
    W[3] = 0.0  # den = 0: resolution 1
    outs = []
    for f in (combination_stats, combination_stats.py_func):
        sd, rs = np.empty(4), np.empty(4)
        f(W, cov_n, P_n, scale, d0, sd, rs)
        outs.append((sd, rs))
    assert np.array_equal(outs[0][0], outs[1][0]) and np.array_equal(outs[0][1], outs[1][1])
    S = np.diag(scale)
    cov, P = S @ cov_n @ S, S @ P_n @ S
    want_sd = [np.sqrt(w @ cov @ w) for w in W]
    want_rs = [np.sqrt((w @ P @ w) / ((w * d0) @ w)) for w in W[:3]] + [1.0]
    assert np.allclose(outs[0][0], want_sd, rtol=1e-12) and np.allclose(outs[0][1], want_rs, rtol=1e-12)


@pytest.mark.parametrize("lam", [1.0, 0.999])
def test_known_accumulate_equals_its_twin_and_the_discounted_sum(lam):
    from locomon_edge.core.fused_kernel import known_accumulate

    rng = np.random.default_rng(5)
    n, n_k, n_p = 40, 2, 3
    K, X = rng.normal(size=(n, n_k)), rng.normal(size=(n, n_p))
    W = (rng.random(n) > 0.3).astype(float)
    used = int((W > 0).sum())
    acc0 = rng.normal(size=(n_k, n_p))
    outs = []
    for f in (known_accumulate, known_accumulate.py_func):
        acc = acc0.copy()
        f(K, X, W, lam, used, acc)
        outs.append(acc)
    if lam == 1.0:
        assert np.array_equal(outs[0], outs[1])
    else:  # numba's float ** int (repeated products) and Python's pow() round differently
        assert np.allclose(outs[0], outs[1], rtol=1e-13, atol=0)
    after = np.cumsum((W > 0)[::-1])[::-1] - (W > 0)  # used ticks after each tick
    want = lam ** used * acc0 + K.T @ (X * (W * lam ** after)[:, None])
    assert np.allclose(outs[0], want, rtol=1e-12, atol=1e-12)


def test_an_old_checkpoint_is_refused_with_its_version():
    cfg = load_config(None, {"sensors.layout": "recommended"})
    core = MonitoringCore(cfg)
    st = core.state_dict()
    st["meta/version"] = np.array(1)
    with pytest.raises(ValueError, match="state version 1"):
        MonitoringCore(cfg).load_state_dict(st)


def test_estimate_rows_equals_its_numpy_twin_to_the_bit():
    """Rows of two modules (4 and 3 parameters, the first with two combinations) interleaved as
    estimates() orders them; negative and NaN diagonals, a zero prior diagonal, a module not used."""
    from locomon_edge.core.fused_kernel import estimate_rows
    from tests.oracles.core import estimate_rows_py

    rng = np.random.default_rng(9)
    sizes = (4, 3)
    mats = [rng.normal(size=(n, n)) for n in sizes]
    cov = np.concatenate([(A @ A.T).ravel() for A in mats])
    P = np.concatenate([np.linalg.inv(A @ A.T + np.eye(len(A))).ravel() for A in mats])
    cov[0] = -1e-9  # a rounding-negative variance
    cov[16 + 4] = np.nan
    P[5] = -2e-12
    diag = np.array([0, 5, 10, 15, 16, 20, 24])
    sc = rng.uniform(1e3, 1e7, 7)
    d0 = rng.uniform(0.5, 2.0, 7) * sc * sc
    d0[6] = 0.0
    vals = rng.normal(size=7) * sc
    par_rows = np.array([0, 1, 2, 3, 6, 7, 8])  # module 0: rows 0-5 (4 parameters, 2 combinations), module 1: 6-8
    W = rng.normal(size=(2, 4))
    comb = np.array([[0, 4, 0, 4, 6, 0]], np.int64)
    stats_flat = np.array([0.0, 7.0, 3.0])
    mods = np.array([[1, 0, 6], [2, 6, 9]], np.int64)  # used counts 7 and 3 against min_used 5
    ident = np.array([1, 1, 0, 1, 1, 1, 1, 0, 1], bool)
    outs = []
    for f in (estimate_rows, estimate_rows_py):
        rows, settled = np.full((3, 9), 5.0), np.zeros(9, bool)
        rows[0, 4:6] = [1.5, 2.5]  # the combinations' estimates: the caller's
        with np.errstate(invalid="ignore", divide="ignore"):
            f(vals, cov, P, diag, sc, d0, par_rows, comb, W.ravel(), mods, stats_flat, 5.0, ident, rows, settled)
        outs.append((rows, settled))
    assert outs[0][0].tobytes() == outs[1][0].tobytes() and np.array_equal(outs[0][1], outs[1][1])
    rows, settled = outs[0]
    assert np.array_equal(rows[0], np.r_[vals[:4], 1.5, 2.5, vals[4:]])
    assert rows[1, 0] == 0.0 and np.isnan(rows[1, 7]) and rows[2, 1] == 0.0 and np.isinf(rows[2, 8])
    assert not settled[6:].any() and not settled[2]  # module 1 not used; row 2 not identifiable
    assert np.array_equal(settled[:6], ident[:6] & (rows[2, :6] < 0.5)) and settled[:6].any()


@pytest.mark.parametrize("with_cov", [True, False])
def test_known_correct_equals_its_numpy_twin_to_the_bit(with_cov):
    """Three terms: module 1 (n 3) has a reference term and one from module 0's parameter 1,
    module 0 (n 2) one from module 1's parameter 2, which must be read before module 1 is corrected."""
    from locomon_edge.core.fused_kernel import known_correct
    from tests.oracles.core import known_correct_py

    rng = np.random.default_rng(4)
    theta = rng.normal(size=5)  # module 0: 0-1, module 1: 2-4
    cov = rng.normal(size=4 + 9)  # module 0: 0-3, module 1: 4-12
    kt = np.array([[2, 4, 3, -1, 0], [2, 4, 3, 1, 3], [0, 0, 2, 4, 12]], np.int64)
    kf = np.array([[1.7e5, 1.0, 0, 0], [0.0, 2.5e4, 0, 0], [0.0, 3.0e3, 0, 0]])
    G = rng.normal(size=(3, 3))
    outs = []
    for f in (known_correct, known_correct_py):
        th, cv, k = theta.copy(), cov.copy(), kf.copy()
        f(th, cv, kt, k, G, with_cov)
        outs.append((th, cv))
    assert outs[0][0].tobytes() == outs[1][0].tobytes() and outs[0][1].tobytes() == outs[1][1].tobytes()
    th, cv = outs[0]
    c = [1.7e5, theta[1] * 2.5e4, theta[4] * 3.0e3]  # sources before any correction
    want = theta.copy()
    want[2:] -= c[0] * G[0] + c[1] * G[1]
    want[:2] -= c[2] * G[2, :2]
    assert np.allclose(th, want, rtol=1e-12, atol=0)
    if with_cov:
        assert np.allclose(cv[:4], cov[:4] + (cov[12] * 3.0e3**2) * np.outer(G[2, :2], G[2, :2]).ravel(), rtol=1e-12)
    else:
        assert np.array_equal(cv, cov)
