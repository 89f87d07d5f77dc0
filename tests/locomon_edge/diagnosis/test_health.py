import json

import pytest

from locomon_edge.diagnosis.health import FAULT, NOT_IDENTIFIABLE, OK, SENSOR_FAULT, SETTLING, WATCH, HealthTracker, Judgement
from locomon_edge.diagnosis.settings import Band, Verdict

FS = 1000.0
BANDS = (
    Band("failed", "fault", 0.60, None, "critical", "reduce speed", True),
    Band("degraded", "fault", 0.75, None, "maintenance", "depot", False),
    Band("low", "watch", 0.85, None, "advisory", "", False),
)
VERDICT = Verdict(max_relative_std=0.1, confidence_sigma=2.0, hysteresis=0.05, raise_evaluations=3, raise_s=3.0,
                  clear_evaluations=4, clear_s=5.0)


def run(tracker, ratios, std=0.02, t0=0, dt_s=1.0, **kw):
    states = []
    for i, r in enumerate(ratios):
        states.append(tracker.evaluate(Judgement(r, std, **kw), int(t0 + i * dt_s * FS)))
    return states


def tracker():
    return HealthTracker(BANDS, VERDICT, FS)


def test_no_verdict_until_settled_and_std_small():
    t = tracker()
    assert run(t, [0.3] * 10, settled=False) == [SETTLING] * 10
    assert run(t, [0.3] * 10, std=0.2) == [SETTLING] * 10  # settled but std 20 % of reference
    assert not t.has_verdict
    # a healthy value gives ok at once, a fault only after debouncing
    assert run(tracker(), [1.0]) == [OK]
    assert run(tracker(), [0.3] * 5) == [SETTLING, SETTLING, SETTLING, FAULT, FAULT]


def test_debounce_needs_evaluations_and_seconds():
    t = tracker()
    run(t, [1.0])
    # evaluations every 0.5 s: 3 evaluations are not 3 s; 7 evaluations span 3 s
    states = run(t, [0.7] * 8, t0=1000, dt_s=0.5)
    assert states.index(FAULT) == 6
    # a single outlier never raises
    t = tracker()
    assert FAULT not in run(t, [1.0, 0.7, 1.0, 0.7, 1.0, 0.7, 1.0, 0.7])


def test_confidence_a_value_inside_its_std_is_no_fault():
    t = tracker()
    run(t, [1.0])
    # 0.72 +- 2*0.02 = 0.76 is not confidently below 0.75
    assert FAULT not in run(t, [0.72] * 10, std=0.02, t0=1000)
    assert run(t, [0.72] * 10, std=0.01, t0=20000)[-1] == FAULT


def test_hysteresis_and_clear_debounce():
    t = tracker()
    run(t, [1.0] + [0.70] * 5)
    assert t.state == FAULT and t.band.name == "degraded"
    # back above the limit but not by the hysteresis: stays
    assert run(t, [0.78] * 10, t0=10_000) == [FAULT] * 10
    # well back: cleared after clear_evaluations spanning clear_s (evaluations every second)
    states = run(t, [0.95] * 8, t0=30_000)
    assert states[:5] == [FAULT] * 5 and states[5] == OK


def test_watch_band_and_escalation_to_a_more_severe_band():
    t = tracker()
    assert run(t, [0.80] * 5)[-1] == WATCH
    t = tracker()
    run(t, [1.0] + [0.70] * 5)
    assert t.band.name == "degraded"
    run(t, [0.4] * 5, t0=10_000)
    assert t.band.name == "failed" and t.state == FAULT


def test_latching_band_is_left_only_by_reset():
    t = tracker()
    run(t, [1.0] + [0.4] * 5)
    assert t.band.name == "failed"
    assert run(t, [1.0] * 50, t0=10_000)[-1] == FAULT
    t.reset()
    assert run(t, [1.0], t0=100_000) == [OK]


def test_states_not_identifiable_sensor_fault_and_hold():
    t = tracker()
    assert run(t, [1.0], identifiable=False) == [NOT_IDENTIFIABLE]
    run(t, [1.0] + [0.7] * 5, t0=1000)
    assert t.state == FAULT
    assert run(t, [1.0] * 20, t0=10_000, sensor_fault=True) == [SENSOR_FAULT] * 20
    assert t.band.name == "degraded"  # held, not cleared
    # an estimate that restarts (unsettled) holds the last verdict
    assert run(t, [1.0] * 20, t0=40_000, settled=False) == [FAULT] * 20 and t.held


def test_state_dict_round_trip_continues_debounce():
    a, b = tracker(), tracker()
    run(a, [1.0, 0.7, 0.7])
    b.load_state_dict(a.state_dict())
    assert run(b, [0.7, 0.7], t0=3000) == run(a, [0.7, 0.7], t0=3000)
    assert b.state == FAULT


def test_verdict_waits_min_settled_s_after_the_core_settles(production_config):
    from locomon_edge.diagnosis import Diagnoser

    from ._streams import csx

    d = Diagnoser(production_config)
    need = production_config.diagnosis.verdict.min_settled_s
    assert need > 0
    states = []
    for i in range(20):
        d.update([csx(0.3, sample_index=i * 1000, settled=i >= 2)], i * 1000, speed_mps=27.0)
        states.append(d.health()[0]["state"])
    first_fault = states.index("fault")
    # settled at i = 2, counted after need s, then raise_evaluations spanning raise_s
    v = production_config.diagnosis.verdict
    assert first_fault == 2 + int(need) + max(v.raise_evaluations - 1, int(v.raise_s))
    assert set(states[: 2 + int(need)]) == {"settling"}


def _states(d, ratios, t0=0):
    from ._streams import csx

    out = []
    for i, r in enumerate(ratios):
        s = (t0 + i) * 1000
        d.update([csx(r, rel_std=0.01, sample_index=s)], s, speed_mps=27.0)
        out.append(d.health()[0]["state"])
    return out


def test_a_settled_estimate_still_moving_gets_no_verdict(production_config):
    from locomon_edge.diagnosis import Diagnoser

    v = production_config.diagnosis.verdict
    assert v.max_drift_relative > 0
    step = 2.0 * v.max_drift_relative / v.min_settled_s  # per second: twice the allowed drift
    # converging from below towards nominal (as Kpx/Kpy do): small std, but moving
    moving = [min(1.0, 0.85 + step * i) for i in range(40)]
    states = _states(Diagnoser(production_config), moving)
    first = states.index("ok")
    stop = next(i for i, r in enumerate(moving) if r >= 1.0)  # stops moving here
    # no verdict while it moves by more than the limit over the window
    assert set(states[:first]) == {"settling"}
    assert first > stop and moving[first] == 1.0
    # the same record holding still gets its verdict after min_settled_s
    still = _states(Diagnoser(production_config), [0.95] * 20)
    assert still.index("ok") == int(v.min_settled_s)


def test_a_failing_estimate_moving_deeper_into_its_fault_band_is_not_delayed(production_config):
    from locomon_edge.diagnosis import Diagnoser

    v = production_config.diagnosis.verdict
    # a yaw damper pair estimate converging 0.55 -> 0.45: moving, but confidently "failed" throughout
    falling = [max(0.45, 0.55 - 0.01 * i) for i in range(30)]
    still = [0.45] * 30
    assert _states(Diagnoser(production_config), falling).index("fault") == \
        _states(Diagnoser(production_config), still).index("fault")
    # while moving out of every band (0.45 -> 0.95 in 5 s) it is not judged: the verdict is held
    d = Diagnoser(production_config)
    _states(d, still)
    rising = [0.45 + 0.1 * i for i in range(1, 6)]
    _states(d, rising, t0=30)
    assert d.health()[0]["held"] and d.health()[0]["state"] == "fault"


def test_drift_history_survives_a_checkpoint(production_config):
    from locomon_edge.diagnosis import Diagnoser

    a = Diagnoser(production_config)
    _states(a, [0.95] * 10)
    b = Diagnoser(production_config)
    b.load_state_dict(json.loads(json.dumps(a.state_dict())))
    # restored: judged at once, as the original would be
    assert _states(b, [0.95], t0=10) == _states(a, [0.95], t0=10) == ["ok"]


@pytest.mark.parametrize("ratio, rel_std, alarmed", [(0.05, 0.02, True), (0.28, 0.04, True), (0.45, 0.07, False),
                                                     (0.65, 0.03, False), (1.5, 0.05, False)])
def test_a_failed_motor_link_damper_is_alarmed_and_named_a_weak_low_reading_is_not(config, ratio, rel_std, alarmed):
    from locomon_edge.diagnosis import Diagnoser

    from ._streams import est

    c_mz = 16.0e3
    d = Diagnoser(config)
    events = []
    for i in range(10):
        rec = est("Cmz2", "vertical", "motor_link_vertical_damping", ["B.motor_link.5"], ratio * c_mz,
                  rel_std * c_mz, c_mz, unit="N s/m", bogie="B", sample_index=i * 1000)
        events += d.update([rec], i * 1000, speed_mps=30.0)
    raised = [e.alarm for e in events if e.event == "raised"]
    if alarmed:
        assert [(a.components, a.condition, a.kind) for a in raised] == [(("B.motor_link.5",), "failed", "suspension")]
    else:
        assert raised == [] and d.health()[0]["state"] in ("ok", "watch")
