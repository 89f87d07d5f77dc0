import numpy as np
import pytest

from locomon_edge.diagnosis.isolation import coefficients, families, isolate

from ._streams import CORNERS, csx, ksz_combinations, kpy1, cpz


@pytest.mark.parametrize("factor", [2.0, 0.5])
@pytest.mark.parametrize("corner", CORNERS)
def test_each_single_secondary_spring_is_named_from_the_combinations(corner, factor):
    rng = np.random.default_rng(CORNERS.index(corner) * 10 + int(factor * 10))
    (fam,) = families(ksz_combinations({corner: factor}, rel_std=0.01, rng=rng))
    iso = isolate(fam, evidence_chi2=25, ambiguity_chi2=9)
    assert iso.components == (f"A.secondary_spring.{corner}",)
    assert iso.resolved
    assert iso.ratio == pytest.approx(factor, abs=4 * iso.ratio_std)
    assert iso.chi2_runner_up - iso.chi2_best > 9


def test_uniform_change_names_the_whole_group():
    (fam,) = families(ksz_combinations({c: 0.6 for c in CORNERS}))
    iso = isolate(fam, 25, 9)
    assert iso.components == tuple(f"A.secondary_spring.{c}" for c in CORNERS)
    assert iso.ratio == pytest.approx(0.6)


def test_no_fault_and_weak_evidence_name_the_whole_family():
    rng = np.random.default_rng(1)
    (fam,) = families(ksz_combinations({}, rel_std=0.01, rng=rng))
    iso = isolate(fam, 25, 9)
    assert len(iso.components) == 4 and not iso.resolved
    assert iso.ratio == pytest.approx(1.0, abs=0.05)
    # FR x1.1 with 5 % std: the pattern cannot be told apart -> whole group
    (fam,) = families(ksz_combinations({"FR": 1.1}, rel_std=0.05))
    assert len(isolate(fam, 25, 9).components) == 4


def test_axle_average_and_damper_pair_stay_groups():
    fams = families([kpy1(1.5, module="lateral"), kpy1(1.5, module="yaw"), csx(0.5), cpz(1, "1L", 0.0)])
    by = {f.quantity: f for f in fams}
    assert len(by["primary_lateral_stiffness"].estimates) == 2  # lateral and yaw Kpy1 join one family
    iso = isolate(by["primary_lateral_stiffness"], 25, 9)
    assert iso.components == ("A.primary_spring.1L", "A.primary_spring.1R") and iso.ratio == pytest.approx(1.5)
    iso = isolate(by["yaw_damping"], 25, 9)
    assert iso.components == ("A.yaw_damper.L", "A.yaw_damper.R") and iso.ratio == pytest.approx(0.5)
    iso = isolate(by["primary_vertical_damping"], 25, 9)
    assert iso.components == ("A.primary_vertical_damper.1L",) and iso.ratio == pytest.approx(0.0)


def test_non_identifiable_records_are_left_out():
    from ._streams import est

    single = est("Ksz1", "vertical", "secondary_vertical_stiffness", ["A.secondary_spring.FL"], 3e6, 1e5, 10e6,
                 identifiable=False)
    (fam,) = families(ksz_combinations({"FR": 2.0}) + [single])
    assert all(e.name != "Ksz1" for e in fam.estimates)


def test_combination_coefficients_follow_positions():
    mean, fr, lr = ksz_combinations()
    assert coefficients(mean) == [0.25] * 4
    assert coefficients(fr) == [0.5, 0.5, -0.5, -0.5]  # FL FR RL RR
    assert coefficients(lr) == [0.5, -0.5, 0.5, -0.5]


def test_the_two_bogies_are_separate_families():
    fams = families(ksz_combinations({"FR": 2.0}, bogie="A") + ksz_combinations({}, bogie="B"))
    assert [f.bogie for f in fams] == ["A", "B"]
    assert isolate(fams[0], 25, 9).components == ("A.secondary_spring.FR",)
    assert isolate(fams[1], 25, 9).ratio == pytest.approx(1.0)


def _view(fams):
    return [(f.key, f.kind, f.prop, [(e.name, e.estimate) for e in f.estimates]) for f in fams]


def test_family_cache_matches_families_and_follows_a_new_record_layout():
    from locomon_edge.diagnosis.isolation import FamilyCache

    cache = FamilyCache()
    first = ksz_combinations({"FR": 2.0}) + [csx(0.5), kpy1(1.0), kpy1(1.1, module="yaw"), cpz()]
    assert _view(cache(first)) == _view(families(first))
    # same layout, new values: the values are the new ones
    second = ksz_combinations({"RL": 0.5}) + [csx(0.9), kpy1(1.0), kpy1(1.2, module="yaw"), cpz(ratio=0.2)]
    assert _view(cache(second)) == _view(families(second))
    # a different layout (a record missing, another bogie): regrouped
    third = ksz_combinations(bogie="B") + [csx(0.9), kpy1(1.0)]
    assert _view(cache(third)) == _view(families(third))
    assert len(cache(third)) != len(cache(second))


def test_cached_prediction_rows_and_hypotheses_give_the_fresh_result():
    """isolate caches p_j(h) per family layout: every call must equal a call on an empty cache,
    also when a member drops out (NaN std) and the cached all-row vectors do not apply."""
    import dataclasses

    from locomon_edge.diagnosis import isolation

    rng = np.random.default_rng(21)
    for k in range(12):
        fams = families(ksz_combinations({CORNERS[k % 4]: 0.5 + 0.2 * k}, rel_std=0.02, rng=rng)
                        + [kpy1(1.0 + 0.1 * k, module="lateral"), kpy1(1.2, module="yaw"), csx(0.4 + 0.05 * k)])
        for fam in fams:
            if k % 3 == 2 and len(fam.estimates) > 1:
                fam.estimates[1] = dataclasses.replace(fam.estimates[1], std=float("nan"))
            warm = isolate(fam, 25, 9, nominals={x: 1e6 for x in fam.elements})
            isolation._ROWS_CACHE.clear()
            fresh = isolate(fam, 25, 9, nominals={x: 1e6 for x in fam.elements})
            assert warm == fresh
            if k == 0:
                continue
            assert isolate(fam, 25, 9, nominals={x: 1e6 for x in fam.elements}) == fresh


def test_evolve_equals_dataclasses_replace():
    import dataclasses

    from locomon_edge.diagnosis.isolation import evolve

    e = csx(0.7)
    for changes in ({"settled": False}, {"estimate": 1.0, "std": 2.0}, {"name": "Csx2"}):
        a, b = evolve(e, **changes), dataclasses.replace(e, **changes)
        assert a == b and type(a) is type(b) and a is not e
        assert hash(a) == hash(b)
    with pytest.raises(TypeError):
        evolve(e, no_such_field=1)
    with pytest.raises(dataclasses.FrozenInstanceError):
        evolve(e, settled=False).settled = True
