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


# -- the kinematic residual check on the simulator's gain fault ------------------------------------

GAIN_CHANNEL = "A.carbody_L.z"
GAIN_ONSET_S = 10.0


def simulated_table(config, seconds, speed_kmh, seed, sensor_faults=()):
    """The channel values (n, n_channels_all) of fault-free.yaml (recommended layout) at a speed and
    seed, with the simulator's own sensor faults applied (its ``sensor_faults``)."""
    from simulator.run import channel_table, simulate
    from simulator.scenario import load_scenario

    from locomon_edge.config import DEFAULT_CONFIG

    scn = load_scenario(DEFAULT_CONFIG.parent / "scenarios" / "fault-free.yaml",
                        {"duration_s": seconds, "layout": "recommended", "speed_kmh": speed_kmh, "seed": seed,
                         "sensor_faults": list(sensor_faults)})
    cols = channel_table(simulate(scn, progress=False))
    return np.column_stack([np.asarray(cols[c.name], np.float64) if c.name in cols
                            else np.full(len(cols["t"]), np.nan) for c in config.vehicle.channels_all])


def run_residual(config, values, block=10):
    """The daemon's chain over the table; the alarm events and the largest relative error the
    residual check judged in any window after the onset (with its suspect)."""
    proc = Processing(config)
    n = values.shape[0]
    valid = np.ones((n, len(config.vehicle.bogies)), bool)
    events, worst, seen = [], (0.0, None), None
    for s in range(0, n, block):
        e = min(n, s + block)
        proc.step(TickBlock(np.arange(s, e), values[s:e], valid[s:e], np.zeros((e - s, valid.shape[1]), np.uint8),
                            s == 0))
        if proc.due():
            events += proc.diagnose()
        h = proc.sensors.residual.health()["carbody"]
        if h["sample_index"] != seen and h["sample_index"] is not None and h["sample_index"] >= GAIN_ONSET_S * 1000:
            seen = h["sample_index"]
            if h["relative_error"] is not None and h["relative_error"] > worst[0]:
                worst = (h["relative_error"], h["suspect"])
    events += proc.diagnose()
    return proc, [ev.to_dict() for ev in events], worst


@pytest.fixture(scope="module")
def rec_config():
    from locomon_edge.config import load_config

    return load_config(None, {"sensors.layout": "recommended"})


@pytest.mark.slow
def test_a_20_percent_gain_error_raises_a_sensor_alarm_naming_the_channel(rec_config):
    limit = rec_config.diagnosis.sensors.residual_relative_limit
    values = simulated_table(rec_config, 30.0, 100.0, 21,
                             [{"channel": GAIN_CHANNEL, "kind": "gain", "value": 1.2, "onset_s": GAIN_ONSET_S}])
    proc, events, worst = run_residual(rec_config, values)
    raised = [e["alarm"] for e in events if e["event"] == "raised"]
    assert [(a["kind"], a["components"], a["condition"]) for a in raised] == \
        [("sensor", [GAIN_CHANNEL], "inconsistent")], raised  # one sensor alarm, no suspension alarm
    a = raised[0]
    raised_s = a["first_seen"]["sample_index"] / 1000.0
    lim = rec_config.diagnosis.sensors
    assert GAIN_ONSET_S < raised_s <= GAIN_ONSET_S + (lim.raise_windows + 1) * lim.window_s + 1.0, a
    assert worst[1] == GAIN_CHANNEL and worst[0] > 2 * limit
    h = proc.sensors.residual.health()["carbody"]
    assert h["confirmed"] == GAIN_CHANNEL and 0.17 < h["gain_error"] < 0.25, h
    # the estimates fed by the channel (through the kinematics: the carbody is solved from both
    # bogies' carbody channels) are frozen before it biases them, and the alarm names exactly those
    col = [c.name for c in rec_config.vehicle.channels_all].index(GAIN_CHANNEL)
    readers = {m.key for m in proc.core.modules if col in proc.core.channel_columns(m.key).tolist()}
    assert "A.vertical" in readers and {".".join(k.split(".")[:2]) for k in a["frozen_estimates"]} == readers, a
    assert all(e.frozen for e in proc.estimates() if f"{e.bogie}.{e.module}" in readers)


@pytest.mark.slow
def test_a_5_percent_gain_error_is_measured_but_below_the_limit(rec_config):
    """5 %: the check names the channel and reads its error, which is below the configured
    ``residual_relative_limit`` (8 %): no alarm (the limit stays clear of the sensors' own
    scale-factor tolerance, 1 % in the simulator, which reads up to about 2 % fault-free)."""
    limit = rec_config.diagnosis.sensors.residual_relative_limit
    values = simulated_table(rec_config, 30.0, 100.0, 22,
                             [{"channel": GAIN_CHANNEL, "kind": "gain", "value": 1.05, "onset_s": GAIN_ONSET_S}])
    proc, events, worst = run_residual(rec_config, values)
    assert not [e for e in events if e["event"] == "raised"], events
    h = proc.sensors.residual.health()["carbody"]
    assert h["suspect"] == GAIN_CHANNEL and h["confirmed"] is None
    assert 0.03 < h["gain_error"] < limit and worst[0] < limit, (h, worst)


@pytest.mark.slow
@pytest.mark.parametrize("speed_kmh,seed", [(80.0, 23), (120.0, 24)])
def test_fault_free_runs_raise_no_sensor_alarm(rec_config, speed_kmh, seed):
    limit = rec_config.diagnosis.sensors.residual_relative_limit
    values = simulated_table(rec_config, 30.0, speed_kmh, seed)
    proc, events, worst = run_residual(rec_config, values)
    assert not [e for e in events if e["event"] == "raised"], events
    assert worst[0] < 0.5 * limit, worst
