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
