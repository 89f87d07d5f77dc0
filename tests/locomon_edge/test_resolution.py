"""What the data resolve, online: near-dependence and weak excitation from the RLS information
(identifiability.near_dependence, MonitoringCore._judge_online), settling on the information
gathered (estimator.settled_std_relative), and the static check with a commissioning record."""

import copy

import numpy as np
import pytest

from locomon_edge.config import DEFAULT_CONFIG, load_yaml, parse_config
from locomon_edge.core import MonitoringCore
from locomon_edge.errors import ConfigError
from locomon_edge.identifiability import describe_combination, near_dependence


@pytest.fixture(scope="module")
def raw():
    return load_yaml(DEFAULT_CONFIG)


def _regression(n=4000, eps=0.02, seed=1):
    rng = np.random.default_rng(seed)
    x1 = rng.normal(size=n)
    X = np.column_stack([x1, x1 + eps * rng.normal(size=n), rng.normal(size=n)])
    y = X @ np.ones(3) + 0.01 * rng.normal(size=n)
    return X, y


def test_near_dependence_measures_inflation_correlation_and_the_error_bound():
    X, y = _regression()
    Jd = X.T @ X
    J0 = 1e-6 * np.eye(3)
    J = Jd + J0
    P = np.linalg.inv(J)
    theta = P @ (X.T @ y)
    rows = np.eye(3)
    res = near_dependence(J, J0, P, theta, rows, ("K1", "K2", "K3"), ("k", "k", "k"))
    # the two collinear columns: VIF = 1 / (1 - R^2) of each on the others, about 1 / eps^2
    for j in (0, 1):
        others = [k for k in range(3) if k != j]
        beta = np.linalg.lstsq(X[:, others], X[:, j], rcond=None)[0]
        r2 = 1 - np.sum((X[:, j] - X[:, others] @ beta) ** 2) / np.sum(X[:, j] ** 2)
        assert res[j].variance_inflation == pytest.approx(1 / (1 - r2), rel=1e-3)
        assert res[j].variance_inflation > 1000
        assert res[j].partner == ("K2", "K1")[j] and res[j].correlation < -0.99
        # the well-determined combination is their mean
        w = dict((name, wt) for wt, name in res[j].well_determined)
        assert set(w) == {"K1", "K2"} and w["K1"] == pytest.approx(0.5, abs=0.01)
    assert res[2].variance_inflation < 1.01 and res[2].error_gain < 3
    assert res[0].error_gain > 30 * res[2].error_gain
    # the bound: an equation error e moves theta_j by P X^T e, at most kappa_j ||e|| / ||yhat||,
    # and the error along the row's own direction reaches it
    yhat2 = float(theta @ Jd @ theta)
    rng = np.random.default_rng(3)
    for j in range(3):
        aligned = X @ P[:, j]
        for e in (rng.normal(size=y.size), aligned):
            e = 0.001 * np.sqrt(yhat2) * e / np.linalg.norm(e)  # 0.1 % of the output
            shift = abs((P @ (X.T @ e))[j])
            assert shift <= res[j].error_gain * 0.001 * (1 + 1e-9)
        assert shift == pytest.approx(res[j].error_gain * 0.001, rel=1e-6)
    assert describe_combination(((0.5, "K1"), (-0.5, "K2"))) == "0.50 K1 - 0.50 K2"


def _drive(cfg, make_signals, n=30000, seed=4, truth=None):
    """The core on synthetic true motions: smoothed noise per quantity (each column divided by its
    reference), edited by ``make_signals(core, sig)``, the output the reference forces plus 5 %
    noise; ``truth`` {(module key, parameter): factor of its reference} for a faulty element."""
    core = MonitoringCore(cfg, source="motions")
    rng = np.random.default_rng(seed)
    sig = np.apply_along_axis(lambda x: np.convolve(x, np.hanning(40), "same"), 0,
                              rng.normal(size=(n, len(core.quantity_names))))
    for m in core.modules:  # every parameter carries a like share of its module's output
        sig[:, m.q_cols] /= m.scale
    make_signals(core, sig)
    for m in core.modules:
        theta = m.reference * np.array([(truth or {}).get((m.key, p), 1.0) for p in m.spec.names])
        force = sig[:, m.q_cols] @ theta
        for k in range(m.known_cols.size):
            force += m.known_ref[k] * sig[:, m.known_cols[k]]
        force += 0.05 * np.std(force) * np.convolve(rng.normal(size=n), np.hanning(40), "same") / 4
        sig[:, m.q_out] = force / m.inertia
    idx = np.arange(n)
    for a in range(0, n, 1000):
        core.step_motions(idx[a:a + 1000], sig[a:a + 1000])
    return core, {(e.bogie, e.module, e.name): e for e in core.estimates()}


def _quantity(core, bogie, module, name):
    m = next(m for m in core.modules if m.bogie == bogie and m.spec.name == module)
    return m.q_cols[m.spec.names.index(name)]


def test_near_dependent_estimates_are_not_resolvable_and_name_the_combination(raw):
    data = copy.deepcopy(raw)
    data["modules"]["yaw"]["known"][0]["value"] = "reference"
    cfg = parse_config(data, DEFAULT_CONFIG)
    rng = np.random.default_rng(9)

    def collinear(core, sig):  # bogie A's middle-axle lateral column nearly equals the leading one's
        q1, q2 = _quantity(core, "A", "lateral", "Kpy1"), _quantity(core, "A", "lateral", "Kpy2")
        sig[:, q2] = sig[:, q1] * (1 + 0.003 * rng.normal(size=sig.shape[0]))

    core, est = _drive(cfg, collinear)
    r1, r2 = est[("A", "lateral", "Kpy1")].reference, est[("A", "lateral", "Kpy2")].reference
    # one column carries Kpy1 + Kpy2: their sum is determined, i.e. r1 Kpy1' + r2 Kpy2' in the
    # values relative to their references, as weights summing to 1
    combo = f"well determined: {r1 / (r1 + r2):.2f} Kpy1 + {r2 / (r1 + r2):.2f} Kpy2"
    for name in ("Kpy1", "Kpy2"):
        e = est[("A", "lateral", name)]
        assert e.identifiable and not e.resolvable and not e.settled
        assert "near-dependent" in e.resolvable_reason and combo in e.resolvable_reason
        assert ("Kpy2" if name == "Kpy1" else "Kpy1") in e.resolvable_reason
        assert est[("B", "lateral", name)].resolvable  # bogie B untouched
    for name in ("Kpy3", "Ksy", "Csy"):
        assert est[("A", "lateral", name)].resolvable
    assert est[("A", "lateral", "Kpy3")].settled and est[("B", "lateral", "Kpy1")].settled
    # the packed and the per-module paths judge alike
    again = core._estimates_per_module()
    assert [(e.resolvable, e.resolvable_reason, e.settled) for e in again] == \
        [(e.resolvable, e.resolvable_reason, e.settled) for e in core.estimates()]
    from locomon_edge.protocol import estimate_dict

    d = estimate_dict(est[("A", "lateral", "Kpy2")])
    assert d["resolvable"] is False and "well determined" in d["resolvable_reason"]


def test_settled_follows_the_information_gathered_not_the_time(raw):
    """A weakly excited column has used every tick (more than min_used_s) but its std is above
    settled_std_relative of its reference: not settled; the same data with a looser threshold is."""
    data = copy.deepcopy(raw)
    data["modules"]["yaw"]["known"][0]["value"] = "reference"
    data["estimator"]["max_error_gain"] = 1e12  # only the std decides here
    data["estimator"]["max_variance_inflation"] = 1e12

    def weak(core, sig):
        sig[:, _quantity(core, "A", "lateral", "Csy")] *= 3e-3

    states = {}
    for std_rel in (0.02, 1.0):
        data["estimator"]["settled_std_relative"] = std_rel
        core, est = _drive(parse_config(copy.deepcopy(data), DEFAULT_CONFIG), weak)
        csy = est[("A", "lateral", "Csy")]
        assert csy.resolvable and core.modules[0].rls.n_updates >= core.min_used_ticks
        states[std_rel] = (csy.settled, csy.std / csy.reference, est[("A", "lateral", "Kpy1")].settled)
    assert states[0.02][1] > 0.02 and states[0.02][0] is False and states[0.02][2] is True
    assert states[1.0][0] is True


@pytest.mark.parametrize("key, value", [("max_error_gain", -1), ("max_variance_inflation", 0.5),
                                        ("settled_std_relative", 0)])
def test_resolution_thresholds_are_checked(raw, key, value):
    data = copy.deepcopy(raw)
    data["estimator"][key] = value
    with pytest.raises(ConfigError, match=f"estimator.{key}: must be"):
        parse_config(data, DEFAULT_CONFIG)


def test_a_commissioning_record_does_not_make_observed_motion_unresolvable(raw, tmp_path):
    """The layout observes what its design rows observe: a record's gains and millimetre offsets
    (which change H^+ H by ~1e-3) must not flag deflections as resting on unobserved DOFs."""
    import yaml

    data = copy.deepcopy(raw)
    data["sensors"]["layout"] = "recommended"
    cfg = parse_config(copy.deepcopy(data), DEFAULT_CONFIG)
    chans = {}
    for i, c in enumerate(ch for ch in cfg.vehicle.channels_all if ch.fitted):
        chans[c.name] = {"gain": 1.0 + 0.002 * ((i % 5) - 2),
                         "at_m": [float(v) + 0.002 * ((i + k) % 3 - 1) for k, v in enumerate(c.point_m)]}
    rec = tmp_path / "commissioning.yaml"
    rec.write_text(yaml.safe_dump({"schema_version": 1, "vehicle_id": cfg.vehicle.id, "channels": chans}))
    data["commissioning"] = {"file": str(rec)}
    cfg = parse_config(data, DEFAULT_CONFIG)
    assert any(c.gain != 1.0 for c in cfg.vehicle.channels_all)  # the record is applied
    core = MonitoringCore(cfg)
    assert not [(m.key, ok) for m in core.modules for ok, _ in m.resolvability if not ok]


def test_the_one_sided_lateral_module_names_the_failed_damper(raw):
    """modules.lateral_one_sided (off by default) estimates the two secondary lateral dampers apart:
    with the front one failed it reads ~0 and the rear one its reference, each record naming its
    own element, resolvable and settled; the pair in the paper's module reads the mean."""
    data = copy.deepcopy(raw)
    data["modules"]["yaw"]["known"][0]["value"] = "reference"
    assert data["modules"]["lateral_one_sided"]["enabled"] is False
    data["modules"]["lateral_one_sided"]["enabled"] = True
    core, est = _drive(parse_config(data, DEFAULT_CONFIG), lambda c, s: None,
                       truth={("A.lateral_one_sided", "Csy_F"): 0.0, ("A.lateral", "Csy"): 0.5})
    front, rear = est[("A", "lateral_one_sided", "Csy_F")], est[("A", "lateral_one_sided", "Csy_R")]
    assert front.elements == ("A.secondary_lateral_damper.F",) and rear.elements == ("A.secondary_lateral_damper.R",)
    assert abs(front.estimate) < 0.03 * front.reference and rear.estimate == pytest.approx(rear.reference, rel=0.03)
    assert front.resolvable and rear.resolvable and front.settled and rear.settled
    pair = est[("A", "lateral", "Csy")]
    assert pair.estimate == pytest.approx(0.5 * pair.reference, rel=0.03)


def test_online_row_stats_kernel_equals_the_numpy_statistics():
    """The core's one-call kernel gives identifiability.row_statistics's kappa and VIF (J from
    its upper triangle only: the lower one is stale in the RLS state)."""
    from locomon_edge.core.fused_kernel import online_row_stats
    from locomon_edge.identifiability import row_statistics

    rng = np.random.default_rng(4)
    n = 7
    X = rng.normal(size=(300, n))
    X[:, 3] = X[:, 2] + 1e-3 * rng.normal(size=300)  # a near-dependent pair
    J = X.T @ X
    prior = np.full(n, 0.5)
    J_full = J + np.diag(prior)
    P = np.linalg.inv(J_full)
    theta = rng.normal(size=n)
    U = np.vstack([np.eye(n), [[0.5, 0.5, 0, 0, 0, 0, 0]], np.zeros((1, n))])
    Ju = np.triu(J_full) + np.tril(rng.normal(size=(n, n)), -1)  # garbage below the diagonal
    kappa, vif = np.empty(len(U)), np.empty(len(U))
    online_row_stats(Ju, prior, P, theta, U, kappa, vif)
    k_ref, v_ref = row_statistics(J_full, prior, P, theta, U)
    assert np.allclose(kappa, k_ref, rtol=1e-10, atol=0)
    assert np.allclose(vif[:-1], v_ref[:-1], rtol=1e-10, atol=0)
    assert np.isinf(vif[-1]) and kappa[-1] == 0.0
    assert vif[2] > 100 and vif[0] < 10  # the pair is what stands out
