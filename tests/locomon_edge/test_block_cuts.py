"""The core's state after a stream of ticks does not depend on how the ticks are cut into blocks.

Same inputs, same bits: the whole state (filters, estimators, known-term sums, gating counters)
and every estimate are compared with ``==`` (NaN equal to NaN), not with a tolerance, for block
lengths 1, 7, 10, 37, 200 and 1000 and for seeded random cuts, through the fused and the staged
engine. This is what lets the daemon (10 ms blocks cut at diagnosis instants) and ``analyze``
(200-tick blocks) agree to the bit on any CPU, whatever vector width its kernels were compiled for.
"""

import numpy as np
import pytest

from locomon_edge.config import load_config
from locomon_edge.core import MonitoringCore
from locomon_edge.ticks import TickBlock

from .test_core import channels  # noqa: F401  (fixture: 8 s of rigid-body motion as channel values)
from .test_core_kernel import disturbed


@pytest.fixture(scope="module")
def cfg():
    return load_config(None, {"sensors.layout": "recommended", "estimator.min_used_s": 1.0})


def cuts_fixed(n, size):
    return list(range(0, n, size)) + [n]


def cuts_random(n, seed):
    rng = np.random.default_rng(seed)
    edges, a = [0], 0
    while a < n:
        a = min(n, a + int(rng.choice([1, 2, 3, 7, 10, 16, 17, 37, 64, 100, 128, 129, 200, 333, 1000])))
        edges.append(a)
    return edges


def run(cfg, vals, valid, edges, fused, reset_at=()):
    core = MonitoringCore(cfg, fused=fused)
    for a, b in zip(edges[:-1], edges[1:]):
        core.step(TickBlock(np.arange(a, b), vals[a:b], valid[a:b], np.zeros((b - a, 2), np.uint8), a in reset_at))
    return core


def assert_same_bits(ca, cb, what):
    sa, sb = ca.state_dict(), cb.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        a, b = np.asarray(sa[k]), np.asarray(sb[k])
        assert a.shape == b.shape, (what, k)
        if a.dtype.kind == "f":
            same = (a == b) | (np.isnan(a) & np.isnan(b))
            assert same.all(), (what, k, float(np.nanmax(np.abs(a - b))))
        else:
            assert np.array_equal(a, b), (what, k)
    ea, eb = ca.estimates(), cb.estimates()
    assert [e.name for e in ea] == [e.name for e in eb]
    for x, y in zip(ea, eb):
        for field in ("estimate", "std"):
            u, v = getattr(x, field), getattr(y, field)
            assert u == v or (u != u and v != v), (what, x.bogie, x.module, x.name, field, u, v)
        assert (x.settled, x.frozen, x.identifiable) == (y.settled, y.frozen, y.identifiable), (what, x.name)


@pytest.mark.parametrize("fused", [True, False], ids=["fused", "staged"])
def test_state_is_bit_identical_for_any_block_cut(cfg, channels, fused):
    vals, valid = disturbed(channels)
    n = vals.shape[0]
    reset_at = (6000,)  # a restart mid-stream: every cut below has a block starting there
    plans = {f"{size}-tick": cuts_fixed(n, size) for size in (1, 7, 10, 37, 200, 1000)}
    plans.update({f"random seed {s}": cuts_random(n, s) for s in (1, 2, 3)})
    for name in plans:
        plans[name] = sorted(set(plans[name]) | set(reset_at))
    reference = run(cfg, vals, valid, plans.pop("10-tick"), fused, reset_at)
    assert min(m.rls.n_updates for m in reference.modules) > 1000  # the estimators really ran
    for name, edges in plans.items():
        assert_same_bits(reference, run(cfg, vals, valid, edges, fused, reset_at), name)


@pytest.mark.parametrize("overrides", [{"estimator.forgetting_factor": 0.9995},
                                       {"estimator.algorithm": "bias_compensated"}],
                         ids=["forgetting", "bias-compensated"])
def test_state_is_bit_identical_for_any_block_cut_in_other_configurations(channels, overrides):
    cfg = load_config(None, {"sensors.layout": "recommended", "estimator.min_used_s": 1.0, **overrides})
    vals, valid = disturbed(channels)
    n = vals.shape[0]
    reference = run(cfg, vals, valid, cuts_fixed(n, 10), True)
    for fused, edges in ((True, cuts_random(n, 4)), (True, cuts_fixed(n, 1000)), (False, cuts_random(n, 5))):
        assert_same_bits(reference, run(cfg, vals, valid, edges, fused), f"fused={fused}")


def test_fused_and_staged_engines_give_the_same_bits(cfg, channels):
    vals, valid = disturbed(channels)
    n = vals.shape[0]
    assert_same_bits(run(cfg, vals, valid, cuts_random(n, 6), True), run(cfg, vals, valid, cuts_random(n, 7), False),
                     "fused vs staged")
