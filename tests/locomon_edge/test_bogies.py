"""Any subset of bogies instrumented, each with its own layout; a dead or absent channel takes away
exactly the estimates whose regressions read it, each null with a reason naming the channel.

The recordings are real: 20 s of the fault-free scenario from the simulator, its BLF, and that
BLF with bogie B's frames dropped (what a vehicle with only bogie A instrumented records)."""

import json
import math
import shutil

import numpy as np
import pytest

from locomon_edge.analyze import analyze
from locomon_edge.cli import main as cli_main
from locomon_edge.config import DEFAULT_CONFIG, load_config
from locomon_edge.core import MonitoringCore
from locomon_edge.errors import ConfigError
from locomon_edge.frames.dbc import codec_for, write_dbc
from locomon_edge.frames.recordings import read_frames, write_frames
from locomon_edge.pipeline.availability import Availability
from locomon_edge.protocol import estimate_dict

ONE_BOGIE = {"vehicle.bogies.B": {"instrumented": False}}
# bogie A's layout without any carbody sensor: a two-bogie vehicle with this layout on bogie B sees
# the carbody from bogie A's sensors only, as a vehicle with only bogie A instrumented does
BOGIE_ONLY = ["axlebox_1L", "axlebox_1R", "axlebox_2L", "axlebox_2R", "axlebox_3L", "axlebox_3R",
              "motor_1", "motor_2", "motor_3", "frame_FL", "frame_RL", "frame_FR"]


def one_bogie_config_file(tmp_path):
    """The shipped config directory copied, with bogie B declared not instrumented (one line)."""
    shutil.copytree(DEFAULT_CONFIG.parent, tmp_path, dirs_exist_ok=True)
    path = tmp_path / "locomon.yaml"
    text = path.read_text()
    old = "    B: {pivot_x_m: -5.6, bus: can1}\n"
    assert old in text
    path.write_text(text.replace(old, "    B: {instrumented: false}            # only bogie A carries sensors\n"))
    return path


def flat(report):
    return {(b, m, e["name"]): e for b, mods in report["bogies"].items() for m, body in mods.items()
            for part in ("parameters", "combinations") for e in body[part]}


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """(two-bogie BLF, the same with bogie B's frames dropped, channel table) of 20 s fault-free."""
    from simulator.run import simulate, write_outputs
    from simulator.scenario import load_scenario

    out = tmp_path_factory.mktemp("bogies20")
    scn = load_scenario(DEFAULT_CONFIG.parent / "scenarios" / "fault-free.yaml", {"duration_s": 20, "layout": "recommended"})
    write_outputs(simulate(scn, progress=False), out, progress=False)
    frames = read_frames(out / "recording.blf")
    write_frames(out / "bogie_a_only.blf", frames.take(np.nonzero(frames.channel == 0)[0]))
    return out / "recording.blf", out / "bogie_a_only.blf", out / "channels.npz"


# ---------------------------------------------------------------------------------------------
# config


def test_one_bogie_config_has_only_that_bogie(tmp_path, capsys):
    path = one_bogie_config_file(tmp_path)
    cfg = load_config(path)
    v = cfg.vehicle
    assert [b.name for b in v.bogies] == ["A"] and v.uninstrumented == ("B",)
    assert {c.bogie for c in v.channels_all} == {"A"} and len(v.channels) == 27
    assert not [x for x in (*v.bodies, *(e.id for e in v.elements)) if x.startswith("B.")]
    assert cfg.can.messages == {"A": "BogieA_Samples"}
    # the decoder, from the shipped two-bogie DBC or generated, has only bogie A's frame
    assert list(codec_for(cfg.can.dbc_path, v, cfg.can.messages)[0].layouts) == ["A"]
    assert list(codec_for(None, v, cfg.can.messages)[0].layouts) == ["A"]
    # the DBC written for it has one sample message
    import cantools

    write_dbc(v, tmp_path / "one.dbc")
    assert [m.name for m in cantools.database.load_file(str(tmp_path / "one.dbc")).messages] == ["BogieA_Samples"]
    # no module, and so no estimate, of bogie B
    assert {m.bogie for m in MonitoringCore(cfg).modules} == {"A"}
    assert cli_main(["check-config", str(path)]) == 0
    out = capsys.readouterr().out
    assert "bogie A on can0" in out and "bogie B" not in out.replace("bogie B: not instrumented", "")
    assert "bogie B: not instrumented" in out


def test_each_bogie_names_its_own_layout():
    cfg = load_config(None, {"vehicle.bogies.B.layout": "paper"})
    v = cfg.vehicle
    assert v.bogie_layouts == {"A": "recommended", "B": "paper"} and v.layout == "A=recommended,B=paper"
    fitted = {b: {c.sensor for c in v.channels if c.bogie == b} for b in "AB"}
    assert "carbody_lateral" in fitted["A"] and "carbody_lateral" not in fitted["B"]
    assert len(v.frame_channels("A")) == len(v.frame_channels("B"))  # the same frame, fewer slots filled


def test_existing_two_bogie_config_is_unchanged():
    cfg = load_config(None)
    v = cfg.vehicle
    assert [b.name for b in v.bogies] == ["A", "B"] and v.uninstrumented == ()
    assert v.layout == "recommended" and v.bogie_layouts == {"A": "recommended", "B": "recommended"}
    assert set(cfg.can.messages) == {"A", "B"}


@pytest.mark.parametrize("overrides, message", [
    ({"vehicle.bogies.B": {"instrumented": False, "bus": "can1"}}, "vehicle.bogies.B.bus: bogie B is not instrumented"),
    ({"vehicle.bogies.B.layout": "papr"}, "vehicle.bogies.B.layout: must be one of ['paper', 'recommended']"),
    ({"vehicle.bogies.A": {"instrumented": False}, "vehicle.bogies.B": {"instrumented": False}},
     "vehicle.bogies.A: no bogie is instrumented"),
])
def test_bad_bogie_declarations_are_one_clear_problem(overrides, message):
    with pytest.raises(ConfigError) as e:
        load_config(None, overrides)
    assert len(e.value.problems) == 1 and message in e.value.problems[0], e.value.problems


# ---------------------------------------------------------------------------------------------
# a one-bogie vehicle analyses on its own


def test_one_bogie_vehicle_analyses_its_recording_as_the_two_bogie_run_does(recording):
    """The one-bogie config on the recording with bogie B's frames dropped gives bogie A the
    estimates a two-bogie run gives it when nothing of bogie B feeds bogie A (bogie B fitted
    without carbody sensors): every identifiable and resolvable estimate within 1e-9 of its nominal
    (the kinematics' pseudo-inverse has fewer bodies: the same equations, rounded differently;
    measured 3e-13). Not-identifiable parameters move in their null space and are not compared."""
    two_blf, one_blf, _ = recording
    lay = {"sensors.layouts.bogie_only": BOGIE_ONLY}
    one, *_ = analyze(one_blf, load_config(None, {**lay, **ONE_BOGIE}), progress=False)
    two, *_ = analyze(two_blf, load_config(None, {**lay, "vehicle.bogies.B.layout": "bogie_only"}), progress=False)
    f1, f2 = flat(one), flat(two)
    assert one["bogies_monitored"] == {"A": "recommended"} and one["bogies_not_instrumented"] == ["B"]
    assert set(one["bogies"]) == {"A"} and set(f1) == {k for k in f2 if k[0] == "A"}
    assert one["missing_channels"] == [] and one["frames"]["frames_by_bus"] == {"0": 20000}
    assert not any(a["alarm"]["bogie"] == "B" or "B." in json.dumps(a["alarm"]["components"]) for a in one["alarms"])
    compared = 0
    for k, e in f1.items():
        assert e["reason"] is None, (k, e["reason"])  # every module of bogie A carries on
        if e["identifiable"]:
            # an identifiable value resting on a carbody motion no sensor sees (resolvable false) is
            # near-dependent and carries the rounding further (measured 3e-8 of its nominal)
            tol = 1e-9 if e["resolvable"] else 1e-6
            assert abs(e["estimate"] - f2[k]["estimate"]) <= tol * abs(e["nominal"] or f2[k]["estimate"]), k
            assert e["settled"] == f2[k]["settled"] and e["resolvable"] == f2[k]["resolvable"], k
            compared += 1
    assert compared >= 35


# ---------------------------------------------------------------------------------------------
# a dead channel takes away exactly the modules that read it


def _with_dead_channel(table, channel, tmp_path):
    with np.load(table) as z:
        cols = {k: np.array(z[k]) for k in z.files}
    cols[channel][:] = 0.0  # a dead sensor: a flat zero while its peers vibrate
    out = tmp_path / "dead.npz"
    np.savez(out, **cols)
    return out


@pytest.mark.parametrize("channel", ["B.carbody_L.z", "A.frame_FR.z"])
def test_dead_channel_takes_away_exactly_the_modules_that_read_it(recording, tmp_path, channel):
    cfg = load_config(None)
    core = MonitoringCore(cfg)
    col = [c.name for c in cfg.vehicle.channels_all].index(channel)
    readers = {m.key for m in core.modules if col in set(core.channel_columns(m.key).tolist())}
    assert readers and len(readers) < len(core.modules)
    report, *_ = analyze(_with_dead_channel(recording[2], channel, tmp_path), cfg, progress=False)
    by_module: dict = {}
    for (b, m, _), e in flat(report).items():
        by_module.setdefault(f"{b}.{m}", []).append(e)
    gone = {k for k, es in by_module.items() if all(e["estimate"] is None or not math.isfinite(e["estimate"]) for e in es)}
    assert gone == readers
    for k, es in by_module.items():
        for e in es:
            if k in readers:
                assert e["reason"].startswith(f"unavailable: channel {channel} "), (k, e["reason"])
                assert not e["settled"]
            else:
                assert e["reason"] is None and math.isfinite(e["estimate"]), (k, e["name"], e["reason"])
    # the sensor alarm names the same estimates as frozen
    sensor = [a["alarm"] for a in report["alarms"] if a["event"] == "raised" and a["alarm"]["kind"] == "sensor"]
    assert [a["components"] for a in sensor] == [[channel]]
    assert {".".join(k.split(".")[:2]) for k in sensor[0]["frozen_estimates"]} == readers


def test_module_whose_output_the_layout_does_not_see_is_unavailable_not_fitted():
    """Bogie B fitted without its third motor's sensor: its motor-link module of axle 6 has no
    value from the start, every other module of both bogies carries on."""
    no_motor = [s for s in BOGIE_ONLY if s != "motor_3"] + ["carbody_pivot", "carbody_lateral", "carbody_L", "carbody_R"]
    cfg = load_config(None, {"sensors.layouts.no_motor_3": no_motor, "vehicle.bogies.B.layout": "no_motor_3"})
    core = MonitoringCore(cfg)
    av = Availability(core)
    assert av.not_fitted == {"B.motor_link_3": "unavailable: channel B.motor_6.z not fitted (layout 'no_motor_3' of bogie B)"}
    assert Availability(MonitoringCore(load_config(None, {"sensors.layout": "paper"}))).not_fitted == {}
    ests = av.apply(core.estimates())
    for e in ests:
        d = estimate_dict(e)
        if (e.bogie, e.module) == ("B", "motor_link_3"):
            assert d["estimate"] is None and d["std"] is None and d["reason"] == av.not_fitted["B.motor_link_3"]
        else:
            assert d["reason"] == "no data"  # nothing stepped yet: the ordinary reason


def test_simulator_refuses_a_config_without_the_whole_vehicle(tmp_path):
    """The simulator models every body from the config: with bogie B not instrumented it would put
    the carbody on one bogie, so it refuses, naming how to make a one-bogie recording instead."""
    import dataclasses

    from simulator.run import simulate
    from simulator.scenario import load_scenario

    scn = load_scenario(DEFAULT_CONFIG.parent / "scenarios" / "fault-free.yaml", {"duration_s": 1})
    scn = dataclasses.replace(scn, config_path=one_bogie_config_file(tmp_path))
    with pytest.raises(ConfigError) as e:
        simulate(scn, progress=False)
    assert "bogie B is not instrumented" in e.value.problems[0] and "drop the frames" in e.value.problems[0]


def test_two_bogie_config_on_a_one_bogie_recording_names_the_fix(recording, capsys):
    """Bogie A's frames alone under the two-bogie config (the old empty-channel workaround): bogie
    A's modules that read bogie B's carbody channels have no value, each saying which channel, and
    the warning names the one-line config change."""
    report, *_ = analyze(recording[1], load_config(None), progress=False, check_layout=False)
    assert report["bogies_without_data"] == ["B"]
    err = capsys.readouterr().err
    assert "bogie B carried no value" in err and "vehicle.bogies.B: {instrumented: false}" in err
    a_vertical = [e for e in report["bogies"]["A"]["vertical"]["parameters"]]
    assert all(e["estimate"] is None or not math.isfinite(e["estimate"]) for e in a_vertical)
    assert all("B.carbody_" in e["reason"] for e in a_vertical), {e["reason"] for e in a_vertical}
    motor = report["bogies"]["A"]["motor_link_1"]["parameters"]
    assert all(e["reason"] is None and math.isfinite(e["estimate"]) for e in motor)
