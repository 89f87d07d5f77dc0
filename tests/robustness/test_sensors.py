"""Sensor faults on a simulated run (core + sensor monitor + Diagnoser through the daemon's
Processing, on modified channel tables): a channel dead, stuck, saturated, ten times noisier, or a
whole concentrator missing gives a sensor alarm naming it, no suspension alarm, the estimates that
depend on it frozen, and recovery when it returns."""

from __future__ import annotations

import numpy as np
import pytest

from locomon_edge.pipeline.processing import Processing
from locomon_edge.ticks import TickBlock

FAULT_S = (10.0, 17.0)
CHANNEL = "B.axlebox_5L.z"


@pytest.fixture(scope="module")
def table(config, fault_free):
    with np.load(fault_free / "channels.npz") as z:
        cols = [np.asarray(z[c.name], np.float64) for c in config.vehicle.channels_all]
        t = np.asarray(z["t"])
    return t, np.column_stack(cols)


def run_table(config, values, valid, block=10):
    proc = Processing(config)
    n = values.shape[0]
    events, frozen_during, during_vals = [], None, []
    fs = config.can.sample_rate_hz
    for s in range(0, n, block):
        e = min(n, s + block)
        proc.step(TickBlock(np.arange(s, e), values[s:e], valid[s:e], np.zeros((e - s, valid.shape[1]), np.uint8),
                            s == 0))
        if proc.due():
            events += proc.diagnose()
        if s == int((FAULT_S[1] - 1.0) * fs):  # late in the fault
            frozen_during = {(x.bogie, x.module, x.name): x for x in proc.estimates()}
        if s == int((FAULT_S[1] - 3.0) * fs):
            during_vals = {(x.bogie, x.module, x.name): x.estimate for x in proc.estimates()}
    events += proc.diagnose()
    return proc, [ev.to_dict() for ev in events], frozen_during, during_vals


def inject(kind, t, values, valid, config, rng):
    v, ok = values.copy(), valid.copy()
    names = [c.name for c in config.vehicle.channels_all]
    j = names.index(CHANNEL)
    m = (t >= FAULT_S[0]) & (t < FAULT_S[1])
    x = v[m, j]
    rng_m_s2 = config.vehicle.channels_all[j].range_m_s2
    if kind == "dead":
        v[m, j] = x.mean() + rng.normal(0, 2e-4, m.sum())
    elif kind == "stuck":
        v[m, j] = x[0]
    elif kind == "saturated":
        v[m, j] = np.clip((x - x.mean()) * 1e3, -rng_m_s2, rng_m_s2)
    elif kind == "noisy":
        v[m, j] = x + rng.normal(0, 10 * x.std(), m.sum())
    elif kind == "concentrator":
        b = [bg.name for bg in config.vehicle.bogies].index("B")
        bcols = [k for k, c in enumerate(config.vehicle.channels_all) if c.bogie == "B"]
        ok[m, b] = False
        v[np.ix_(m, bcols)] = np.nan
    return v, ok


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["dead", "stuck", "saturated", "noisy", "concentrator"])
def test_sensor_fault_alarm_freeze_and_recovery(kind, config, table):
    t, values = table
    valid = np.ones((len(t), len(config.vehicle.bogies)), bool)
    v, ok = inject(kind, t, values, valid, config, np.random.default_rng(3))
    proc, events, during, during_vals = run_table(config, v, ok)
    raised = [e for e in events if e["event"] == "raised"]
    assert not [e for e in raised if e["alarm"]["kind"] == "suspension"], raised  # no suspension alarm
    sensor = [e for e in raised if e["alarm"]["kind"] == "sensor"]
    name = "B.concentrator" if kind == "concentrator" else CHANNEL
    assert any(name in e["alarm"]["components"] for e in sensor), [e["alarm"]["components"] for e in sensor]
    # the estimates that depend on it are frozen late in the fault ...
    dep = proc.core.needs
    deps = [m.key for m in proc.core.modules if (kind == "concentrator" and m.bogie == "B") or
            (kind != "concentrator" and [c.name for c in config.vehicle.channels_all].index(CHANNEL) in dep[m.key][1])]
    assert deps
    for k, e in during.items():
        if f"{k[0]}.{k[1]}" in deps:
            assert e.frozen, k
            assert e.estimate == during_vals[k] or np.isnan(e.estimate), k
    # ... and recover when it returns
    assert any(e["event"] == "cleared" and name in e["alarm"]["components"] for e in events), \
        [(e["event"], e["alarm"]["components"]) for e in events]
    assert not any(e.frozen for e in proc.estimates())
