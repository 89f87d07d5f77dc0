"""A recording in which bogie B's concentrator dies for 3 s and comes back, through the daemon's
whole chain (assembler with the daemon's gap policy, block grid, processing with the sensor
monitor, fused core): bogie A's state is bit-identical to the run of the same recording in which
B never stopped (to the last bit; the estimators of A's motor links but for the pinv dust of the
carbody angle, see test_bogie_restart), and B's filters restarted when its frames came back."""

from __future__ import annotations

import numpy as np
import pytest

from locomon_edge.config import load_config
from locomon_edge.frames import bus_number, read_frames
from locomon_edge.pipeline import build, expected_bogie

DEAD_S = (4.0, 7.0)  # bogie B's frames missing over this stretch of the recording


@pytest.fixture(scope="module")
def recording(simulated):
    return read_frames(simulated("fault-free", 12) / "recording.blf")


def replay(cfg, frames, chunk=200):
    pipe = build.pipeline(cfg, build.processing(cfg))
    b2b = build.bus_to_bogie(cfg.vehicle)
    for a in range(0, len(frames), chunk):
        batch = frames.take(slice(a, a + chunk))
        pipe.push(batch, expected_bogie(batch.channel, b2b))
    pipe.flush(final_diagnosis=False)
    return pipe


def test_bogie_b_dying_and_returning_leaves_bogie_a_bit_identical(recording):
    from ..test_bogie_restart import a_only_modules, a_state, assert_same

    cfg = load_config(None, {"sensors.layout": "recommended"})
    t = recording.timestamp - recording.timestamp.min()
    bus_b = bus_number(cfg.vehicle.bogies[1].bus)
    gone = (recording.channel == bus_b) & (t >= DEAD_S[0]) & (t < DEAD_S[1])
    assert gone.sum() > 2500
    ref = replay(cfg, recording)
    cut = replay(cfg, recording.take(~gone))
    h = cut.assembler.health()
    assert h["resets"] == 2 and ref.assembler.health()["resets"] == 1  # the start, then B's return
    assert h["bogies"]["B"]["lost_ticks"] >= 2900 and h["bogies"]["A"]["lost_ticks"] == 0
    core_ref, core_cut = ref.processing.core, cut.processing.core
    assert core_ref.sample_index == core_cut.sample_index
    mods = a_only_modules(core_ref)
    assert len(mods) >= 3 and min(m.rls.n_updates for m in mods) > 1000
    # bogie A: as if nothing had happened (its motor links' estimators to the last bit but the pinv
    # dust of the carbody angle: see test_bogie_restart)
    assert_same(a_state(core_ref), a_state(core_cut), dust=True)
    ea = {(e.bogie, e.module, e.name): e.estimate for e in core_ref.estimates()}
    names = {m.spec.name for m in mods}
    n_a = 0
    for e in core_cut.estimates():
        if e.bogie == "A" and e.module in names:
            r = ea[(e.bogie, e.module, e.name)]
            assert e.estimate == r or (e.estimate != e.estimate and r != r) or abs(e.estimate - r) <= 1e-12 * abs(r), \
                (e.name, e.estimate, r)
            n_a += 1
    assert n_a >= 6  # three motor links, two parameters each
    # bogie B restarted when its frames came back (its settling gate counts from there), A did not
    core_cut._fused_to_attrs()
    b_mods = [m for m in core_cut.modules if m.bogie == "B" and 0 not in core_cut.needs[m.key][0].tolist()]
    first_index = core_cut.sample_index - core_cut.n_ticks + 1  # A kept the ticks going: no index jump
    back_s = (core_cut.sample_index + 1 - min(core_cut._since_restart[m.key] for m in b_mods) - first_index) / 1000.0
    assert DEAD_S[1] - 0.1 <= back_s < 11.0, back_s  # at B's return (or later, a masked channel back)
    assert all(core_cut._since_restart[m.key] == core_cut._since_reset == core_cut.n_ticks for m in mods)
