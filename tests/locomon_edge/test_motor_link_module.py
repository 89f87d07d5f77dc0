"""The per-motor nose-link modules (``modules.motor_link_<slot>``, off by default): geometry from the
vehicle config, config errors, kinematic completion of the motor's pitch through its bearings,
identifiability, exact recovery on synthetic data, fused = staged, the ground-truth drive and a
failed nose-link damper on a short simulation."""

import copy

import numpy as np
import pytest

from locomon_edge.config import DEFAULT_CONFIG, ConfigError, load_config, load_yaml, parse_config
from locomon_edge.core import MonitoringCore
from locomon_edge.kinematics import _rigid_rows
from locomon_edge.modules import bearing_compliance_terms, element_direction, module_lever, output_weights, parameter_elements

from .test_core import cfg, channels  # noqa: F401  (fixtures: 8 s of rigid-body motion as channel values)
from .test_core_kernel import assert_states_close, disturbed, state, stream

ON = {f"modules.motor_link_{i}.enabled": True for i in (1, 2, 3)}


@pytest.fixture(scope="module")
def raw():
    return load_yaml(DEFAULT_CONFIG)


def _enabled(data):
    for i in (1, 2, 3):
        data["modules"][f"motor_link_{i}"]["enabled"] = True
    return data


def test_the_motor_modules_are_shipped_on_and_parse(raw):
    cfg = parse_config(copy.deepcopy(raw), DEFAULT_CONFIG)
    mods = {m.name: m for m in cfg.modules.modules}
    for i in (1, 2, 3):
        m = mods[f"motor_link_{i}"]
        assert m.enabled and m.bearing_compliance
        assert (m.output_body, m.output_axle_slot, m.output_dof, m.about) == ("traction_motor", i, "pitch", "axle")
        assert m.names == (f"Kmz{i}", f"Cmz{i}")
    keys = {m.key for m in MonitoringCore(cfg).modules}
    assert {f"{b}.motor_link_{i}" for b in "AB" for i in (1, 2, 3)} <= keys


def test_moment_about_the_axle_from_the_vehicle_geometry():
    """I_axle = I_pitch + m dx^2 (dx: motor cg to axle centre); w . a = (I_pitch alpha + m dx a_z) / I_axle
    for a cg behind the axle (-x) at axle height; link lever -(link x - axle x), on both bogies."""
    cfg = load_config(None, ON)
    v = cfg.vehicle
    for bogie in ("A", "B"):
        for i, axle in enumerate(v.bogie(bogie).axles, start=1):
            spec = cfg.modules.module(f"motor_link_{i}")
            motor = v.bodies[f"{bogie}.traction_motor_{axle}"]
            ws = v.bodies[f"{bogie}.wheelset_{axle}"]
            dx = motor.cg_m[0] - ws.cg_m[0]
            assert motor.cg_m[2] == pytest.approx(ws.cg_m[2])
            body, w, inertia = output_weights(v, bogie, spec)
            assert body == motor.name
            assert inertia == pytest.approx(motor.inertia_kg_m2[1] + motor.mass_kg * dx**2)
            assert w[4] * inertia == pytest.approx(motor.inertia_kg_m2[1])
            assert w[2] * inertia == pytest.approx(-motor.mass_kg * dx)  # pitch + is z down at +x
            assert w[0] == w[1] == w[3] == w[5] == 0.0
            (e,) = parameter_elements(v, bogie, spec.parameters[1])
            lx = e.point_a_m[0] - ws.cg_m[0]  # the link's motor end
            assert module_lever(v, bogie, spec, e, element_direction(e, "z")) == pytest.approx(lx)
            assert lx < 0  # the nose points to -x: g = -0.95 m, sign -1 in the config


@pytest.mark.parametrize(
    "edit, expect",
    [
        (lambda m: m["parameters"][0].update(scale="1.2"), "modules.motor_link_2.parameters[0].scale"),
        (lambda m: m["parameters"][1].update(sign=1), "modules.motor_link_2.parameters[1].sign"),
        (lambda m: m["parameters"][0].update(kind="primary_spring", positions=["2L"]), "modules.motor_link_2.parameters[0].kind"),
        (lambda m: m["output"].pop("axle_slot"), "modules.motor_link_2.output.axle_slot"),
        (lambda m: m["output"].update(about="nose"), "modules.motor_link_2.output.about"),
        (lambda m: m["output"].update(body="carbody"), "modules.motor_link_2.output.body"),
        (lambda m: m.update(bearing_compliance="yes"), "modules.motor_link_2.bearing_compliance"),
        (lambda m: m["output"].update(dof="z"), "modules.motor_link_2.bearing_compliance"),
    ],
)
def test_a_wrong_motor_module_names_its_key(raw, edit, expect):
    data = _enabled(copy.deepcopy(raw))
    edit(data["modules"]["motor_link_2"])
    with pytest.raises(ConfigError) as info:
        parse_config(data, DEFAULT_CONFIG)
    assert expect in str(info.value)


@pytest.mark.parametrize("layout", ["recommended", "paper"])
def test_the_motor_pitch_is_completed_through_its_bearings_and_nothing_else_changes(layout):
    """One vertical accelerometer a motor sees z + 0.5 pitch only; the moment balance needs z and pitch
    apart: the kinematics completes the output rows through the stiff motor bearings (fully
    observed afterwards); every other quantity row is used exactly as given."""
    core = MonitoringCore(load_config(None, {**ON, "sensors.layout": layout}))
    changed = {n for n, a, b in zip(core.quantity_names, core.functionals, core.kin.C) if not np.array_equal(a, b)}
    # (and the bearing-compliance rows of the motor's vertical acceleration at its cg)
    assert changed == {f"{b}.motor_link_{i}.{row}" for b in "AB" for i in (1, 2, 3) for row in ("output", "bearing.motor_z")}
    obs = {q.name: q for q in core.kin.quantities}
    for name in changed:
        assert obs[name].observed_fraction == pytest.approx(1.0) and not obs[name].unobserved_dofs
    # the completed row is the same functional on any motion that keeps the bearings rigid
    R = _rigid_rows(core.index, core.vehicle)
    rng = np.random.default_rng(3)
    a = rng.normal(size=core.index.n)
    a -= np.linalg.pinv(R) @ (R @ a)  # a motion with the bearings rigid
    for name in changed:
        i = core.quantity_names.index(name)
        assert core.kin.C[i] @ a == pytest.approx(core.functionals[i] @ a, rel=1e-9, abs=1e-9)
    # paper modules bit-identical to a core without the motor modules
    base = MonitoringCore(load_config(None, {"sensors.layout": layout}))
    for n, row in zip(base.quantity_names, base.kin.M):
        assert np.array_equal(row, core.kin.M[core.quantity_names.index(n)]), n


def test_bearing_compliance_on_a_frame_module_names_its_key(raw):
    data = copy.deepcopy(raw)
    data["modules"]["vertical"]["bearing_compliance"] = True
    with pytest.raises(ConfigError) as info:
        parse_config(data, DEFAULT_CONFIG)
    assert "modules.vertical.bearing_compliance" in str(info.value)


def test_bearing_compliance_terms_from_the_configured_bearings():
    """c_axle = -m dx - I_axle / lm (the output's weight on the motor's z at the axle line, link end
    held), k_b = the motor's bearings' summed vertical stiffness, the link levers -lm; default on."""
    cfg = load_config(None, ON)
    v = cfg.vehicle
    for bogie in ("A", "B"):
        for i, axle in enumerate(v.bogie(bogie).axles, start=1):
            spec = cfg.modules.module(f"motor_link_{i}")
            assert spec.bearing_compliance
            motor, c_axle, kb, mass, levers = bearing_compliance_terms(v, bogie, spec)
            m = v.bodies[motor]
            ws = v.bodies[f"{bogie}.wheelset_{axle}"]
            (e,) = parameter_elements(v, bogie, spec.parameters[0])
            lm = abs(e.point_a_m[0] - ws.cg_m[0])
            _, _, inertia = output_weights(v, bogie, spec)
            assert c_axle == pytest.approx(-m.mass_kg * (m.cg_m[0] - ws.cg_m[0]) - inertia / lm)
            bearings = [b for b in v.elements if b.kind == "motor_bearing" and motor in (b.body_a, b.body_b)]
            assert len(bearings) == 2 and kb == pytest.approx(sum(b.stiffness_n_per_m[2] for b in bearings))
            assert mass == m.mass_kg and levers == pytest.approx((-lm, -lm))


def test_bearing_compliance_changes_only_the_motor_modules_and_checkpoints(channels):  # noqa: F811
    """Rigid (bearing_compliance: false) and compliant cores give the same estimates for every other
    module; the compliant one checkpoints its two-tick history (and only it), and a core restored
    from a mid-stream checkpoint ends where the uninterrupted one does, in either engine."""
    base = {**ON, "sensors.layout": "recommended", "estimator.min_used_s": 1.0}
    rigid = load_config(None, {**base, **{f"modules.motor_link_{i}.bearing_compliance": False for i in (1, 2, 3)}})
    comp = load_config(None, base)
    vals, valid = disturbed(channels)
    blocks = list(stream(vals, valid, [97, 300]))
    cores = {}
    for name, cfg in (("rigid", rigid), ("comp", comp)):
        core = MonitoringCore(cfg)
        for blk in blocks:
            core.step(blk)
        cores[name] = core
    er = {(e.bogie, e.module, e.name): e.estimate for e in cores["rigid"].estimates()}
    ec = {(e.bogie, e.module, e.name): e.estimate for e in cores["comp"].estimates()}
    assert er.keys() == ec.keys()
    diff = {k for k in er if er[k] != ec[k]}
    assert diff and all(k[1].startswith("motor_link") for k in diff)
    assert not any(k.startswith("compliance/") for k in cores["rigid"].state_dict())
    assert sum(k.startswith("compliance/") for k in cores["comp"].state_dict()) == 6
    half = len(blocks) // 2
    for fused_a, fused_b in ((True, False), (False, True)):
        a = MonitoringCore(comp, fused=fused_a)
        for blk in blocks[:half]:
            a.step(blk)
        b = MonitoringCore(comp, fused=fused_b)
        b.load_state_dict(a.state_dict())
        for blk in blocks[half:]:
            b.step(blk)
        assert_states_close(state(b), state(cores["comp"]))


def test_each_motor_module_identifies_its_two_link_parameters():
    core = MonitoringCore(load_config(None, ON))
    mots = [m for m in core.modules if m.spec.name.startswith("motor_link")]
    assert len(mots) == 6
    for m in mots:
        assert m.ident.identifiable.all() and not m.ident.combinations


def test_rls_recovers_the_link_parameters_exactly_on_synthetic_data():
    """Random relative motions, output from the module equation with chosen Kmz/Cmz: exact."""
    cfg = load_config(None, ON)
    core = MonitoringCore(cfg, source="motions")
    rng = np.random.default_rng(8)
    n = 20000
    sig = rng.normal(size=(n, len(core.quantity_names)))
    ker = np.hanning(40)
    sig = np.apply_along_axis(lambda x: np.convolve(x, ker, "same"), 0, sig)
    want = {}
    for m in core.modules:
        th = m.reference * rng.uniform(0.3, 1.6, len(m.reference))
        if m.spec.name.startswith("motor_link"):
            want[m.key] = th
        force = sig[:, m.q_cols] @ th + sum(m.known_ref[k] * sig[:, m.known_cols[k]] for k in range(m.known_cols.size))
        sig[:, m.q_out] = force / m.inertia
    idx = np.arange(n)
    for a in range(0, n, 400):
        core.step_motions(idx[a:a + 400], sig[a:a + 400])
    est = {(e.bogie, e.module, e.name): e.estimate for e in core.estimates()}
    for key, th in want.items():
        b, mod = key.split(".")
        spec = cfg.modules.module(mod)
        for j, name in enumerate(spec.names):
            assert est[(b, mod, name)] == pytest.approx(th[j], rel=1e-6), (key, name)


def _simulate(tmp_path_factory, name, faults, speed_kmh=100):
    from simulator.run import simulate, write_outputs
    from simulator.scenario import load_scenario

    out = tmp_path_factory.mktemp(name)
    scn = load_scenario(DEFAULT_CONFIG.parent / "scenarios" / "fault-free.yaml",
                        {"duration_s": 25, "layout": "recommended", "speed_kmh": speed_kmh, "faults": faults})
    write_outputs(simulate(scn, progress=False), out, progress=False)
    return out


@pytest.fixture(scope="module")
def failed_link_run(tmp_path_factory):
    """25 s at 110 km/h, A.motor_link.2 damping failed, default sensor errors."""
    return _simulate(tmp_path_factory, "mlfail", [{"element": "A.motor_link.2", "scale": {"c": 0.0}}], 110)


def _entries(rep):
    return {(b, m, e["name"]): e for b, mods in rep["bogies"].items() for m, body in mods.items()
            for e in body["parameters"]}


@pytest.mark.slow
def test_ground_truth_drive_of_the_motor_modules(failed_link_run):
    """True motions: each motor's Kmz/Cmz within 1.5 % of nominal (the failed one reads ~0); the
    left-over is what the module leaves out (largest share suspected: the traction controller's
    torque reaction on the motor housing)."""
    from truth_drive import truth_drive

    from locomon_edge.analyze import load_truth

    rep, _, _ = truth_drive(failed_link_run, load_config(None, ON), truth_json=load_truth(failed_link_run / "truth.json"))
    e = _entries(rep)
    n = 0
    for (b, mod, name), x in e.items():
        if mod.startswith("motor_link"):
            assert abs(x["error_pct"]) < 1.5, (b, mod, name, x["error_pct"])
            n += 1
    assert n == 12
    assert e[("A", "motor_link_2", "Cmz2")]["true"] == 0.0


@pytest.mark.slow
def test_a_failed_nose_link_damper_reads_near_zero_on_its_own_motor(failed_link_run):
    """Sensors (default errors) + the run's commissioning record, 25 s at 110 km/h: with the bearing
    compliance terms (the default of a module about the axle) every healthy Kmz within 1 % and Cmz
    within 4 % of the simulated value, the failed link's Cmz below 0.05 of nominal; with the bearings
    taken as rigid (``bearing_compliance: false``) the healthy Cmz read high (the worst > 8 %)."""
    from locomon_edge.analyze import analyze, load_truth

    errs = {}
    for comp in (True, False):
        cfg = load_config(None, {**ON, **{f"modules.motor_link_{i}.bearing_compliance": comp for i in (1, 2, 3)},
                                 "commissioning.file": str((failed_link_run / "commissioning.yaml").resolve())})
        rep, _, _ = analyze(failed_link_run / "channels.npz", cfg, load_truth(failed_link_run / "truth.json"), progress=False)
        e = _entries(rep)
        errs[comp] = {}
        for b in "AB":
            for i in (1, 2, 3):
                k, c = e[(b, f"motor_link_{i}", f"Kmz{i}")], e[(b, f"motor_link_{i}", f"Cmz{i}")]
                errs[comp][(b, i)] = (k["error_pct"], c["error_pct"], c["estimate"] / c["nominal"])
    for (b, i), (ek, ec, ratio) in errs[True].items():
        assert abs(ek) < 1.0, (b, i, ek)
        if (b, i) == ("A", 2):
            assert abs(ratio) < 0.05, ratio
        else:
            assert abs(ec) < 4.0, (b, i, ec)
    assert max(ec for (b, i), (_, ec, _) in errs[False].items() if (b, i) != ("A", 2)) > 8.0, errs[False]
