"""tools/motor_link_compliance.py on a short simulation: the bearing-compliance correction brings each
motor's Kmz/Cmz (sensors, default errors, with the record) within the +-3 % the rigid completion misses."""

import pytest

from locomon_edge.config import DEFAULT_CONFIG


@pytest.mark.slow
def test_compliant_bearings_put_every_link_within_3_pct(tmp_path):
    from motor_link_compliance import fit
    from simulator.run import simulate, write_outputs
    from simulator.scenario import load_scenario

    scn = load_scenario(DEFAULT_CONFIG.parent / "scenarios" / "fault-free.yaml", {"duration_s": 30, "layout": "recommended"})
    write_outputs(simulate(scn, progress=False), tmp_path, progress=False)
    res = fit(tmp_path)
    assert len(res) == 6
    for key, r in res.items():
        k, c = r["compliant"]
        assert abs(k) < 1.0 and abs(c) < 3.0, (key, r)
    # the rigid completion is what the correction removes: the worst link is clearly off without it
    assert max(abs(r["rigid"][1]) for r in res.values()) > 2 * max(abs(r["compliant"][1]) for r in res.values())
