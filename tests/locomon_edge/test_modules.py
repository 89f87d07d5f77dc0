"""The paper's modules as data: config errors, regressors with known parameters, identifiability."""

import copy

import numpy as np
import pytest

from locomon_edge.config import DEFAULT_CONFIG, load_yaml, parse_config
from locomon_edge.core import MonitoringCore
from locomon_edge.errors import ConfigError
from locomon_edge.identifiability import analyse_module


@pytest.fixture(scope="module")
def raw():
    return load_yaml(DEFAULT_CONFIG)


def parse(data):
    return parse_config(data, DEFAULT_CONFIG)


def test_default_modules_are_the_papers(raw):
    cfg = parse(copy.deepcopy(raw))
    mods = {m.name: m for m in cfg.modules.modules}
    assert len(mods["vertical"].parameters) == 22
    assert mods["lateral"].names == ("Kpy1", "Kpy2", "Kpy3", "Ksy", "Csy")
    assert mods["yaw"].names == ("Kpx1", "Kpx2", "Kpx3", "Kpy1", "Kpy3", "Ksx", "Ksy", "Csx")
    g = cfg.modules.geometry
    assert g["dp"] == pytest.approx(1.0) and g["lp"] == pytest.approx(2.1)
    assert g["ds"] == pytest.approx(1.0) and g["ls"] == pytest.approx(1.2) and g["dd"] == pytest.approx(1.35)
    yaw = {p.name: p for p in mods["yaw"].parameters}
    assert yaw["Kpy3"].sign == -1 and yaw["Csx"].scale == pytest.approx(2.7)


@pytest.mark.parametrize(
    "module, index, key, value, expect",
    [
        ("lateral", 0, "scale", "4", "modules.lateral.parameters[0].scale"),  # Kpy1 is 2 D, not 4 D
        ("yaw", 4, "sign", 1, "modules.yaw.parameters[4].sign"),  # Kpy3 enters yaw with -
        ("yaw", 7, "scale", "2 dq", "unknown geometry symbol 'dq'"),
        ("vertical", 0, "positions", ["4L"], "modules.vertical.parameters[0].positions"),
        ("lateral", 4, "direction", "x", "modules.lateral.parameters[4].direction"),
        ("yaw", 0, "motion", "speed", "modules.yaw.parameters[0].motion"),
    ],
)
def test_a_config_error_in_the_modules_names_its_key_and_value(raw, module, index, key, value, expect):
    data = copy.deepcopy(raw)
    data["modules"][module]["parameters"][index][key] = value
    with pytest.raises(ConfigError) as info:
        parse(data)
    text = str(info.value)
    assert expect in text
    assert repr(value) in text or str(value) in text


def test_signal_chain_and_estimator_errors_name_their_keys(raw):
    data = copy.deepcopy(raw)
    data["signal_chain"]["band_hz"] = [30.0, 20.0]
    data["signal_chain"]["derivative_form"] = False
    data["signal_chain"]["highpass_order"] = 2
    data["estimator"]["algorithm"] = "kalman"
    data["estimator"]["forgetting_factor"] = 1.5
    data["modules"]["yaw"]["known"][0]["value"] = "lateral.Cxx"
    with pytest.raises(ConfigError) as info:
        parse(data)
    text = str(info.value)
    assert "signal_chain.band_hz" in text and "[30.0, 20.0]" in text
    assert "signal_chain.highpass_order" in text  # gravity correction in the plain form needs >= 3
    assert "estimator.algorithm" in text and "'kalman'" in text
    assert "estimator.forgetting_factor" in text
    assert "modules.yaw.known[0].value" in text and "lateral.Cxx" in text


def _synthetic_run(cfg, theta_by_module, n=30000, seed=5, block=500):
    """Drive the modules with random relative motions and an output that obeys the module
    equations exactly with the given parameters; returns the core."""
    core = MonitoringCore(cfg, source="motions")
    rng = np.random.default_rng(seed)
    nq = len(core.quantity_names)
    # smooth random signals (the common filter keeps the regression identity sample by sample)
    sig = rng.normal(size=(n, nq))
    ker = np.hanning(40)
    sig = np.apply_along_axis(lambda x: np.convolve(x, ker, "same"), 0, sig)
    for m in core.modules:
        th = theta_by_module[(m.bogie, m.spec.name)]
        force = sig[:, m.q_cols] @ th
        for k in range(m.known_cols.size):
            force += m.known_ref[k] * sig[:, m.known_cols[k]]
        sig[:, m.q_out] = force / m.inertia
    idx = np.arange(n)
    for a in range(0, n, block):
        core.step_motions(idx[a : a + block], sig[a : a + block])
    return core


def test_rls_recovers_known_parameters_through_the_modules(raw):
    data = copy.deepcopy(raw)
    data["modules"]["yaw"]["known"][0]["value"] = "reference"  # the synthetic output uses the reference Csy
    cfg = parse(data)
    probe = MonitoringCore(cfg, source="motions")
    rng = np.random.default_rng(11)
    thetas = {(m.bogie, m.spec.name): m.reference * rng.uniform(0.5, 1.5, len(m.reference)) for m in probe.modules}
    core = _synthetic_run(cfg, thetas)
    est = {(e.bogie, e.module, e.name): e for e in core.estimates()}
    weights = core.combination_weights()
    n_checked = 0
    for m in core.modules:
        th = thetas[(m.bogie, m.spec.name)]
        for j, p in enumerate(m.spec.parameters):
            e = est[(m.bogie, m.spec.name, p.name)]
            if m.ident.identifiable[j]:
                assert e.estimate == pytest.approx(th[j], rel=1e-6), (m.key, p.name)
                n_checked += 1
            else:
                assert not e.identifiable
        for c in m.ident.combinations:
            w, _ = weights[(m.bogie, m.spec.name, c.name)]
            assert est[(m.bogie, m.spec.name, c.name)].estimate == pytest.approx(w @ th, rel=1e-6, abs=1e-3 * abs(th).max())
    # the paper's three modules (18 + 5 + 6 identifiable) and each enabled per-motor module's Kmz, Cmz
    n_motor = sum(m.spec.about == "axle" for m in core.modules) // 2  # per bogie
    assert n_checked == 2 * (18 + 5 + 6 + 2 * n_motor)


def test_identifiability_finds_the_secondary_spring_twist_and_the_ksx_ksy_combination(raw):
    core = MonitoringCore(parse(copy.deepcopy(raw)))
    vert = next(m for m in core.modules if m.key == "A.vertical")
    ksz = [vert.spec.names.index(f"Ksz{i}") for i in (1, 2, 3, 4)]
    assert not vert.ident.identifiable[ksz].any()
    assert vert.ident.identifiable[[i for i in range(22) if i not in ksz]].all()
    N = vert.ident.null_vectors
    assert N.shape[0] == 1
    v = N[0][ksz] / N[0][ksz][0]  # FL, FR, RL, RR
    assert np.allclose(v, [1, -1, -1, 1], atol=1e-6)
    names = {c.name: c for c in vert.ident.combinations}
    assert set(names) == {"Ksz_mean", "Ksz_front_minus_rear", "Ksz_left_minus_right"}
    assert np.allclose(names["Ksz_mean"].weights[ksz], 0.25)
    yaw = next(m for m in core.modules if m.key == "A.yaw")
    i, j = yaw.spec.names.index("Ksx"), yaw.spec.names.index("Ksy")
    assert not yaw.ident.identifiable[[i, j]].any()
    (comb,) = yaw.ident.combinations
    ds, ls = 1.0, 1.2  # 4 ds^2 Ksx + 4 ls^2 Ksy enter the yaw balance
    assert comb.weights[i] / comb.weights[j] == pytest.approx(ds**2 / ls**2, rel=1e-6)
    assert comb.weights.sum() == pytest.approx(1.0)


def test_analyse_module_on_a_hand_made_rank_deficiency():
    # three columns over two DOFs: c3 = c1 + c2 -> null (1, 1, -1)
    C = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    res = analyse_module(C, [0, 0, 0], ("K1", "K2", "K3"), ("q", "q", "q"), (("FL",), ("RL",), ("FR",)))
    assert not res.identifiable.any()
    n = res.null_vectors[0] / res.null_vectors[0][0]
    assert np.allclose(n, [1, 1, -1])
    for c in res.combinations:
        assert abs(c.weights @ res.null_vectors[0]) < 1e-9
    # a velocity column never cancels a displacement column
    res2 = analyse_module(C, [0, 0, 1], ("K1", "K2", "C3"), ("k", "k", "c"), (("1",), ("2",), ("3",)))
    assert res2.identifiable.all()


def test_tracking_follows_a_change_that_starts_in_service(raw):
    """With estimator.tracking the published estimate restarts on a confirmed change (here the
    lateral dampers drop to 20 % after 30 s); the growing memory alone stays far off."""
    data = copy.deepcopy(raw)
    data["modules"]["yaw"]["known"][0]["value"] = "reference"
    res = {}
    for tracking in (False, True):
        data["estimator"]["tracking"]["enabled"] = tracking
        data["estimator"]["tracking"]["z_threshold"] = 3.0
        cfg = parse(copy.deepcopy(data))
        core = MonitoringCore(cfg, source="motions")
        rng = np.random.default_rng(4)
        n = 90000
        sig = np.apply_along_axis(lambda x: np.convolve(x, np.hanning(40), "same"), 0,
                                  rng.normal(size=(n, len(core.quantity_names))))
        for m in core.modules:
            th = np.tile(m.reference, (n, 1))
            if m.spec.name == "lateral":
                th[30000:, m.spec.names.index("Csy")] *= 0.2
            force = np.einsum("ij,ij->i", sig[:, m.q_cols], th)
            for k in range(m.known_cols.size):
                force += m.known_ref[k] * sig[:, m.known_cols[k]]
            sig[:, m.q_out] = force / m.inertia
        idx = np.arange(n)
        for a in range(0, n, 500):
            core.step_motions(idx[a : a + 500], sig[a : a + 500])
        est = {(e.bogie, e.module, e.name): e.estimate for e in core.estimates()}
        res[tracking] = est[("A", "lateral", "Csy")] / 75e3
        if tracking:
            lat = next(m for m in core.modules if m.key == "A.lateral")
            assert lat.rls.n_restarts == 1 and 30000 < lat.rls.restart_ticks[0] < 60000
            assert next(m for m in core.modules if m.key == "A.vertical").rls.n_restarts == 0
    assert res[True] == pytest.approx(0.2, abs=0.01)
    assert res[False] > 0.45  # the growing memory averages before and after


def test_unobserved_dofs_names_the_motion_a_column_needs_that_no_sensor_sees():
    from locomon_edge.identifiability import unobserved_dofs

    names = ["frame.y", "carbody.y", "carbody.roll"]
    observed_frame_only = np.diag([1.0, 0.0, 0.0])
    # carbody lateral minus frame lateral at a point 1 m above the carbody's centre
    c = np.array([-1.0, 1.0, -1.0])
    assert unobserved_dofs(c, observed_frame_only, names) == ("carbody.y", "carbody.roll")
    assert unobserved_dofs(c, np.eye(3), names) == ()
    assert unobserved_dofs(np.array([1.0, 0.0, 0.0]), observed_frame_only, names) == ()
    assert unobserved_dofs(np.zeros(3), observed_frame_only, names) == ()


@pytest.mark.parametrize("layout", ["paper", "recommended"])
def test_what_the_layout_cannot_see_is_not_resolvable_and_never_settled(raw, layout):
    data = copy.deepcopy(raw)
    data["sensors"]["layout"] = layout
    core = MonitoringCore(parse(data))
    flagged = {(e.bogie, e.module, e.name): e for e in core.estimates() if not e.resolvable}
    if layout == "recommended":
        assert not flagged  # carbody lateral, roll and yaw at each bogie are observed
        return
    for b in "AB":
        # no carbody lateral, roll or yaw channel at the bogie: the secondary lateral and yaw deflections
        assert {n for (bb, m, n) in flagged if bb == b and m in ("lateral", "yaw")} == {"Ksy", "Ksx", "Ksx_Ksy_combined"}
        assert "carbody.y" in flagged[(b, "lateral", "Ksy")].resolvable_reason
        # roll cancels in the mean and the front-rear contrast of the secondary springs, not left-right
        vert = {n for (bb, m, n) in flagged if bb == b and m == "vertical"}
        assert vert == {"Ksz1", "Ksz2", "Ksz3", "Ksz4", "Ksz_left_minus_right"}
        assert all("carbody.roll" in flagged[(b, "vertical", n)].resolvable_reason for n in vert)
    # damping (velocity) rows stay resolvable; nothing flagged is ever settled
    assert not [k for k in flagged if k[2].startswith("C")]
    assert not any(e.settled for e in flagged.values())
    from locomon_edge.protocol import estimate_dict

    d = estimate_dict(flagged[("A", "lateral", "Ksy")])
    assert d["resolvable"] is False and "carbody.y" in d["resolvable_reason"]


def _without_factors(raw):
    """The config with every parameter's ``scale`` and ``sign`` key removed (and ``geometry:``)."""
    data = copy.deepcopy(raw)
    for name, mod in data["modules"].items():
        if name == "geometry":
            continue
        for p in mod["parameters"]:
            p.pop("scale", None)
            p.pop("sign", None)
    data["modules"].pop("geometry")
    return data


def test_the_factors_are_computed_from_the_geometry_and_build_the_same_modules(raw):
    """Without a single scale/sign key (nor the geometry symbols) the modules are built from the
    element positions alone, and every matrix the core regresses on is the same, bit for bit."""
    given, computed = parse(copy.deepcopy(raw)), parse(_without_factors(raw))
    for mg, mc in zip(given.modules.modules, computed.modules.modules):
        assert mg.name == mc.name
        for pg, pc in zip(mg.parameters, mc.parameters):
            assert (pg.name, pg.scale, pg.sign) == (pc.name, pc.scale, pc.sign), (mg.name, pg.name)
    yaw = {p.name: p for p in computed.modules.module("yaw").parameters}
    assert yaw["Kpy3"].sign == -1 and yaw["Kpy1"].sign == 1 and yaw["Csx"].scale == pytest.approx(2.7)
    assert yaw["Kpy3"].scale == pytest.approx(2 * 2.1) and yaw["Ksx"].scale == pytest.approx(4 * 1.0)
    link = computed.modules.module("motor_link_2").parameters[1]
    assert (link.scale, link.sign) == (pytest.approx(0.95), -1.0)
    a, b = MonitoringCore(given), MonitoringCore(computed)
    assert a.quantity_names == b.quantity_names
    np.testing.assert_array_equal(a.functionals, b.functionals)
    np.testing.assert_array_equal(a.kin.H, b.kin.H)
    assert [m.key for m in a.modules] == [m.key for m in b.modules]
    for ma, mb in zip(a.modules, b.modules):
        for field in ("q_cols", "slots", "reference", "scale", "known_cols", "known_slots", "known_ref"):
            x, y = getattr(ma, field), getattr(mb, field)
            if x is None:
                assert y is None
            else:
                np.testing.assert_array_equal(x, y, err_msg=f"{ma.key}.{field}")
        assert (ma.q_out, ma.inertia, ma.elements, ma.comp is None) == (mb.q_out, mb.inertia, mb.elements, mb.comp is None)
        if ma.comp is not None:
            for x, y in zip(ma.comp, mb.comp):
                np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize(
    "module, index, key, value, computed",
    [
        ("yaw", 3, "sign", -1, "+1"),  # Kpy1: end-1 axle, a lateral force gives +lp yaw moment
        ("motor_link_1", 0, "sign", 1, "-1"),  # the nose points to -x of the axle
        ("lateral", 3, "scale", "2", "4"),  # four secondary springs
        ("yaw", 7, "scale", "2 ds", "2.7"),  # the yaw dampers are at dd = 1.35 m, not ds = 1.0 m
    ],
)
def test_a_factor_that_contradicts_the_geometry_is_one_error_naming_module_column_and_both_values(
        raw, module, index, key, value, computed):
    data = copy.deepcopy(raw)
    param = data["modules"][module]["parameters"][index]
    param[key] = value
    with pytest.raises(ConfigError) as info:
        parse(data)
    problems = info.value.problems
    assert len(problems) == 1, problems
    text = problems[0]
    assert f"modules.{module}.parameters[{index}].{key}" in text
    assert f"module {module}, column {param['name']}" in text
    assert f"given {value:+d}" in text if key == "sign" else f"given {value!r}" in text, text
    assert f"the geometry gives {computed}" in text or f"= {computed}" in text, text


def test_an_asymmetric_geometry_symbol_is_an_error_only_where_a_scale_uses_it(raw):
    data = _without_factors(raw)
    data["modules"]["geometry"] = {"dq": {"kind": "motor_link", "coordinate": "x"}}  # 2.1-0.95, 0.95, ... not symmetric
    parse(data)  # unused: fine
    data["modules"]["yaw"]["parameters"][7]["scale"] = "2 dq"
    with pytest.raises(ConfigError) as info:
        parse(data)
    assert "'dq' has no single value" in str(info.value) and "not symmetric" in str(info.value)


# --- the second vehicle (config/vehicles/loco-0002.yaml): inclined dampers between frame and carbody

SECOND = DEFAULT_CONFIG.parent / "vehicles" / "loco-0002.yaml"


def _uncovered_forces(cfg, module):
    """(element id, component, motion) of monitored elements that push on the module's output DOF
    (lever g_e != 0) and that neither a parameter column nor a known term of the module holds."""
    from locomon_edge.modules import element_component, module_lever, parameter_elements

    v, bogie = cfg.vehicle, cfg.vehicle.bogies[0].name
    held = set()
    for p in tuple(module.parameters) + tuple(k.as_parameter() for k in module.known):
        for e in parameter_elements(v, bogie, p):
            held.add((e.id, element_component(e, p.direction), p.motion))
    missing = []
    for e in v.elements:
        if e.bogie != bogie or not e.monitored:
            continue
        for j, u in enumerate(e.directions):
            try:
                g = module_lever(v, bogie, module, e, u)
            except ValueError:
                break
            for motion, vals in (("displacement", e.stiffness_n_per_m), ("velocity", e.damping_n_s_per_m)):
                if abs(g) > 1e-9 and vals[j] > 0 and (e.id, j, motion) not in held:
                    missing.append((e.id, "xyz"[j], motion))
    return missing


def test_every_monitored_force_on_a_frame_module_dof_is_in_its_equation_on_the_second_vehicle():
    # loco-0002's lateral dampers rise 20 deg and its yaw dampers 10 deg from frame to carbody: their
    # vertical force on the frame was missing from the vertical module, whose left and right Kpz then
    # read apart (ground-truth-driven Kpz -15 ... +17 %); the nose links come from their own modules
    cfg = load_config_file(SECOND)
    mods = {m.name: m for m in cfg.modules.modules}
    for name in ("vertical", "lateral", "yaw"):
        assert _uncovered_forces(cfg, mods[name]) == [], name
    vertical = {k.name: k.value for k in mods["vertical"].known}
    assert vertical == {"Csy_from_lateral": "lateral.Csy", "Csx_from_yaw": "yaw.Csx",
                        **{f"{q}{i}_from_motor_link_{i}": f"motor_link_{i}.{q}{i}" for i in (1, 2, 3) for q in ("Kmz", "Cmz")}}
    yaw = {k.name: k.value for k in mods["yaw"].known}
    # the middle axle sits 2 cm off the frame cg in x: its lateral bushings' yaw moment, Kpy2 from lateral
    assert yaw == {"Csy_yaw_moment": "lateral.Csy", "Kpy2_from_lateral": "lateral.Kpy2"}
    assert mods["lateral"].known == ()


def test_the_shipped_vehicle_gets_no_added_known_term_and_the_switch_turns_them_off(raw):
    cfg = parse(copy.deepcopy(raw))
    assert {m.name: [k.name for k in m.known] for m in cfg.modules.modules if m.known} == {"yaw": ["Csy_yaw_moment"]}
    data = load_yaml(SECOND)
    data["modules"]["vertical"]["known_from_other_modules"] = False
    off = {m.name: m for m in parse_config(data, SECOND).modules.modules}
    assert off["vertical"].known == ()
    assert ("A.secondary_lateral_damper.F", "x", "velocity") in _uncovered_forces(parse_config(data, SECOND), off["vertical"])


def test_an_inclined_damper_is_its_axial_damping_and_names_its_main_axis():
    from locomon_edge.modules import column_factor

    cfg = load_config_file(SECOND)
    mods = {m.name: m for m in cfg.modules.modules}
    csy = next(p for p in mods["lateral"].parameters if p.name == "Csy")
    scale, _ = column_factor(cfg.vehicle, "A", mods["lateral"], csy)
    assert scale == pytest.approx(2 * 0.76 / np.hypot(0.76, 0.28))  # two dampers, u_y of the 20 deg axis
    data = load_yaml(SECOND)
    data["modules"]["lateral"]["parameters"][4]["direction"] = "z"  # it acts mainly along y
    with pytest.raises(ConfigError, match=r"modules\.lateral\.parameters\[4\]\.direction"):
        parse_config(data, SECOND)


def load_config_file(path):
    return parse_config(load_yaml(path), path)
