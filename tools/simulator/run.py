"""Run a scenario: track, model, static equilibrium, time integration, sensors, frames and truth.

``simulate(scenario)`` returns a :class:`Result` in memory; ``write_outputs(result, out_dir)`` writes
recording.blf (and recording.log), channels.npz, truth.npz and truth.json.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from locomon_edge.config import load_config
from locomon_edge.frames import load_codec

from . import output
from .model import DOF_NAMES, Model, build_model, run_block, static_equilibrium
from .scenario import Scenario
from .sensors import build_sensors, filter_initial_state
from .track import FRA_CLASSES, build_track

BLOCK_TICKS = 1000


@dataclass
class Result:
    scenario: Scenario
    cfg: object
    model: Model
    t: np.ndarray
    speed: np.ndarray
    s_c: np.ndarray
    sensor_names: list[str]
    sensors: np.ndarray  # (n, nch) before quantisation, m/s^2
    q: np.ndarray
    qd: np.ndarray
    acc: np.ndarray
    elem: np.ndarray  # (n, n_rows, 3) d, v, f
    wheel: np.ndarray  # (n, 6, 4) Q_left, Q_right, Y_left, Y_right
    q_static: np.ndarray
    sensor_errors: dict
    frames: dict = field(default_factory=dict)  # bogie -> (n, 64) uint8
    codec: object = None
    timing: dict = field(default_factory=dict)
    truth_every: int = 1


def _duration(scn: Scenario) -> float:
    if scn.duration_s is not None:
        return scn.duration_s
    length = scn.length_m if scn.length_m is not None else scn.route_length_m
    if scn.constant_speed:
        return length / scn.speed_profile[0][1]
    # integrate the profile until the distance is reached
    dt = 0.01
    t = np.arange(0.0, 36000.0, dt)
    s = np.cumsum(scn.speed_at(t)) * dt
    i = int(np.searchsorted(s, length))
    if i >= len(t):
        raise ValueError("speed profile never covers length_m")
    return float(t[i])


def simulate(scn: Scenario, progress: bool = True, save_truth: bool = True, truth_every: int = 1) -> Result:
    """Run the scenario. ``truth_every`` keeps every n-th tick of the truth arrays (a divisor of 1000),
    for long runs whose full truth would not fit in memory; the recording always has every tick."""
    if truth_every < 1 or BLOCK_TICKS % truth_every:
        raise ValueError(f"truth_every must divide {BLOCK_TICKS} (got {truth_every})")
    t_start = time.perf_counter()
    overrides = {"sensors.layout": scn.layout} if scn.layout else None
    cfg = load_config(scn.config_path, overrides=overrides)
    vehicle = cfg.vehicle
    if vehicle.uninstrumented:  # the model would have a carbody on one bogie: refuse, naming the way
        from locomon_edge.errors import ConfigError

        raise ConfigError([f"vehicle.bogies: bogie {', '.join(vehicle.uninstrumented)} is not instrumented, and the "
                           f"simulator models the whole vehicle from the config: simulate with the config declaring "
                           f"every bogie (pivot_x_m, bus), then drop the frames of the bogies without sensors"],
                          str(cfg.path))
    for f in scn.faults:
        try:
            vehicle.element(f.element)
        except KeyError:
            from locomon_edge.errors import ConfigError

            raise ConfigError([f"faults: unknown element {f.element!r}"], str(scn.path)) from None
    fs = scn.sample_rate_hz
    sub = scn.substeps
    n = int(round(_duration(scn) * fs))
    dt = 1.0 / (fs * sub)
    n_int = n * sub
    t_int = np.arange(n_int) * dt
    V_int = scn.speed_at(t_int)
    Vd_int = np.gradient(V_int, dt) if not scn.constant_speed else np.zeros(n_int)
    s_int = np.concatenate([[0.0], np.cumsum(0.5 * (V_int[1:] + V_int[:-1]) * dt)])
    half = max(abs(b.cg_m[0]) for b in vehicle.bodies.values()) + 30.0
    track = build_track(scn, -half, float(s_int[-1]) + half if n_int else half)
    model = build_model(vehicle, scn, track)
    wr = scn.wheel_rail
    w_max = math.sqrt((wr.contact_stiffness_n_per_m + wr.track_stiffness_n_per_m) / wr.rail_mass_kg)
    if w_max * dt > 1.0:  # leapfrog (velocity Verlet) is stable below 2, accurate to a few % below 1
        raise ValueError(f"step {dt * 1e3:.3f} ms too long for the rail mass on its contact (omega {w_max:.0f} rad/s): "
                         f"use substeps >= {math.ceil(w_max / scn.sample_rate_hz)}")
    q = static_equilibrium(model, float(V_int[0]) if n_int else 27.0)
    q_static = q.copy()
    qd = np.zeros(model.ndof)
    sens = build_sensors(vehicle, model, scn)
    nch = len(sens.names)
    # initial filter state = the static sensor reading (no start-up transient)
    F, sf, _, _, _ = model.force(q, qd, 0.0, float(V_int[0]), float(Vd_int[0]), 0.0)
    x0 = channel_values(sens, q, F * model.inv_m, sf)
    zi = filter_initial_state(sens.sos, x0)
    qdd_prev = F * model.inv_m  # a_(-1) for the integrator's velocity prediction (static: about 0)
    ne = model.e_a.shape[0]
    nw = model.w_body.shape[0]
    out_sens = np.zeros((n, nch))
    f32 = np.float32
    nt = -(-n // truth_every) if save_truth else 0
    out_q = np.zeros((nt, model.ndof), f32)
    out_qd = np.zeros_like(out_q)
    out_acc = np.zeros_like(out_q)
    out_e = np.zeros((nt, ne, 3), f32)
    out_w = np.zeros((nt, nw, 4), f32)
    rng = np.random.default_rng([scn.seed, 4242])
    b_q = np.zeros((BLOCK_TICKS, model.ndof))
    b_qd = np.zeros_like(b_q)
    b_acc = np.zeros_like(b_q)
    b_e = np.zeros((BLOCK_TICKS, ne, 3))
    b_w = np.zeros((BLOCK_TICKS, nw, 4))
    b_s = np.zeros((BLOCK_TICKS, nch))
    bar = None
    if progress and n > 5 * BLOCK_TICKS:
        from tqdm import tqdm

        bar = tqdm(total=n, unit="tick", desc=f"simulate {scn.name}", unit_scale=True)
    t_int_start = time.perf_counter()
    for k0 in range(0, n, BLOCK_TICKS):
        m = min(BLOCK_TICKS, n - k0)
        i0, i1 = k0 * sub, (k0 + m) * sub
        noise = rng.standard_normal((m * sub, nch)) * sens.noise_sigma
        run_block(m, sub, dt, k0 / fs, V_int[i0:i1], Vd_int[i0:i1], s_int[i0:i1], q, qd, qdd_prev, *model.args(),
                  sens.body, sens.r, sens.n, sens.pitch, sens.gain, sens.bias, sens.sos, zi, noise,
                  b_s, b_q, b_qd, b_acc, b_e, b_w, save_truth)
        out_sens[k0:k0 + m] = b_s[:m]
        if save_truth:
            sl = slice(k0 // truth_every, -(-(k0 + m) // truth_every))
            out_q[sl] = b_q[:m:truth_every]
            out_qd[sl] = b_qd[:m:truth_every]
            out_acc[sl] = b_acc[:m:truth_every]
            out_e[sl] = b_e[:m:truth_every]
            out_w[sl] = b_w[:m:truth_every]
        if not np.all(np.isfinite(q)):
            raise ValueError(f"simulation diverged near t = {k0 / fs:.3f} s (step {dt * 1e3:.3f} ms too long for "
                             f"the contact stiffness? increase substeps, now {sub})")
        if bar is not None:
            bar.update(m)
    if bar is not None:
        bar.close()
    t_int_end = time.perf_counter()
    t = np.arange(n) / fs
    res = Result(scn, cfg, model, t, V_int[::sub].copy(), s_int[::sub].copy(), sens.names, out_sens, out_q, out_qd,
                 out_acc, out_e, out_w, q_static, sens.errors)
    res.truth_every = truth_every
    apply_sensor_faults(res, np.random.default_rng([scn.seed, 5151]))
    encode(res)
    res.timing = {"setup_s": t_int_start - t_start, "integration_s": t_int_end - t_int_start,
                  "total_s": time.perf_counter() - t_start, "ticks": n, "internal_steps": n_int}
    return res


def apply_sensor_faults(res: Result, rng: np.random.Generator) -> None:
    """Sensor faults of the scenario on the sampled values (before quantisation), from their onsets."""
    from locomon_edge.errors import ConfigError

    names = res.sensor_names
    bad = [f"sensor_faults: channel {f.channel!r} is not fitted in layout {res.cfg.vehicle.layout!r}"
           for f in res.scenario.sensor_faults if f.channel not in names]
    bad += [f"sensor_faults: swap partner {f.value!r} is not fitted" for f in res.scenario.sensor_faults
            if f.kind == "swap" and f.value not in names]
    if bad:
        raise ConfigError(bad, str(res.scenario.path))
    clean = res.sensors.copy()
    for f in res.scenario.sensor_faults:
        c = names.index(f.channel)
        k0 = int(math.ceil(f.onset_s * res.scenario.sample_rate_hz - 1e-9))
        x = res.sensors[k0:, c]
        n = x.shape[0]
        if n == 0:
            continue
        if f.kind == "disconnected":
            x[:] = np.nan
        elif f.kind == "stuck":
            x[:] = x[0]
        elif f.kind == "dead":
            x[:] = res.sensor_errors[f.channel]["bias_m_s2"] + rng.normal(0.0, 5e-4, n)
        elif f.kind == "noisy":
            x += rng.normal(0.0, f.value, n)
        elif f.kind == "gain":
            x *= f.value
        elif f.kind == "offset":
            x += f.value
        elif f.kind == "inverted":
            x *= -1.0
        elif f.kind == "swap":
            x[:] = clean[k0:, names.index(f.value)]


def channel_values(sens, q, qdd, sf_ref) -> np.ndarray:
    """Plain-Python twin of the kernel's sensor equation (before noise and filter)."""
    out = np.zeros(len(sens.names))
    for c in range(len(sens.names)):
        j = 6 * sens.body[c]
        r = sens.r[c]
        p = sens.pitch[c]
        alpha = np.array([qdd[j + 3], p * qdd[j + 4], qdd[j + 5] + sf_ref[sens.body[c], 3]])
        f = qdd[j:j + 3] + np.cross(alpha, r) + sf_ref[sens.body[c], :3]
        theta = q[j + 3:j + 6] * np.array([1.0, p, 1.0])
        nn = sens.n[c] + np.cross(theta, sens.n[c])
        out[c] = sens.gain[c] * nn.dot(f) + sens.bias[c]
    return out


def encode(res: Result) -> None:
    """Frames per bogie from the sensor values: 16-bit wrapping counter, status 0, codec quantises/clips."""
    cfg = res.cfg
    codec = load_codec(cfg.can.dbc_path, cfg.vehicle, cfg.can.messages)
    res.codec = codec
    col = {name: i for i, name in enumerate(res.sensor_names)}
    n = len(res.t)
    counter = (np.arange(n) & 0xFFFF).astype(np.uint16)
    for bg in cfg.vehicle.bogies:
        chans = cfg.vehicle.frame_channels(bg.name)
        vals = np.full((n, len(chans)), np.nan)
        for j, ch in enumerate(chans):
            if ch.fitted:
                vals[:, j] = res.sensors[:, col[ch.name]]
        res.frames[bg.name] = codec.encode(bg.name, counter, np.zeros(n, np.uint8), vals)


def channel_table(res: Result) -> dict[str, np.ndarray]:
    """t plus one array per channel (all slots), exactly what the frames carry (NaN = not fitted)."""
    out = {"t": res.t}
    for bg in res.cfg.vehicle.bogies:
        lay = res.codec.layouts[bg.name]
        dec = res.codec.decode(lay.frame_id, res.frames[bg.name])
        for j, name in enumerate(lay.channel_names):
            out[name] = dec.values[:, j]
    return out


def truth_arrays(res: Result) -> dict[str, np.ndarray]:
    m = res.model
    k = res.truth_every
    out = {"t": res.t[::k], "speed_m_s": res.speed[::k], "s_m": res.s_c[::k]}
    for i, name in enumerate(m.body_names):
        sl = slice(6 * i, 6 * i + 6)
        out[f"body.{name}.disp"] = res.q[:, sl]
        out[f"body.{name}.vel"] = res.qd[:, sl]
        out[f"body.{name}.acc"] = res.acc[:, sl]
    for eid, (a, b) in zip(m.e_ids, m.e_slices):
        for j, key in enumerate("dvf"):
            arr = res.elem[:, a:b, j]
            out[f"elem.{eid}.{key}"] = arr if b - a > 1 else arr[:, 0]
    for iw, axle in enumerate(m.w_axles):
        j = m.rail_dof(iw, "L")
        out[f"rail.{axle}.z"] = res.q[:, j:j + 2]
        out[f"wheel.{axle}.Q"] = res.wheel[:, iw, 0:2]
        out[f"wheel.{axle}.Y"] = res.wheel[:, iw, 2:4]
    return out


def static_wheel_loads(res: Result) -> dict[str, float]:
    F, sf, e, w, T = res.model.force(res.q_static, np.zeros(res.model.ndof), 0.0, float(res.speed[0]), 0.0, 0.0,
                                     save=True)
    out = {}
    for iw, axle in enumerate(res.model.w_axles):
        out[f"{axle}L"] = float(w[iw, 0])
        out[f"{axle}R"] = float(w[iw, 1])
    return out


def truth_document(res: Result) -> dict:
    scn = res.scenario
    cfg = res.cfg
    m = res.model
    vehicle = cfg.vehicle
    faults_by_el: dict[str, list] = {}
    for f in scn.faults:
        faults_by_el.setdefault(f.element, []).append(f)
    elements = {}
    for e, (a, b) in zip(vehicle.elements, m.e_slices):
        par = m.e_par[a:b]
        k_at0 = np.where(par[:, 4] <= 0.0, par[:, 2], par[:, 0])
        c_at0 = np.where(par[:, 4] <= 0.0, par[:, 3], par[:, 1])

        def pack(vals):
            return {ax: float(v) for ax, v in zip("xyz", vals)} if e.type == "bushing" else float(vals[0])

        d = {
            "bogie": e.bogie,
            "kind": e.kind,
            "type": e.type,
            "monitored": e.monitored,
            "k_n_per_m": pack(k_at0),
            "c_n_s_per_m": pack(c_at0),
            "blow_off_force_n": float(par[0, 5]),
            "static_force_n": pack(par[:, 7]),
        }
        if e.id in faults_by_el:
            d["fault"] = {
                "onset_s": float(par[0, 4]),
                "before": {"k_n_per_m": pack(par[:, 0]), "c_n_s_per_m": pack(par[:, 1])},
                "after": {"k_n_per_m": pack(par[:, 2]), "c_n_s_per_m": pack(par[:, 3])},
            }
        elements[e.id] = d
    loads = static_wheel_loads(res)
    leading = "A" if scn.direction == "end1_leading" else "B"
    wr = scn.wheel_rail
    cc = m.contact
    return {
        "scenario": {"name": scn.name, "file": str(scn.path) if scn.path else None, "raw": scn.raw},
        "vehicle_id": vehicle.id,
        "config_file": str(cfg.path),
        "config_hash": cfg.config_hash,
        "layout": vehicle.layout,
        "direction": scn.direction,
        "leading_bogie": leading,
        "speed": {"constant": scn.constant_speed,
                  "profile_t_s_speed_m_s": [list(p) for p in scn.speed_profile],
                  "speed_kmh": scn.speed_profile[0][1] * 3.6 if scn.constant_speed else None},
        "sample_rate_hz": scn.sample_rate_hz,
        "samples": len(res.t),
        "truth_every_ticks": res.truth_every,
        "duration_s": len(res.t) / scn.sample_rate_hz,
        "integration": {"method": "velocity Verlet (predicted damper velocity)", "dt_s": 1.0 / (scn.sample_rate_hz * scn.substeps),
                        "substeps": scn.substeps},
        "track": {"class": scn.track_class, "spectrum": "FRA (Hamid & Yang 1981)" if scn.track_class else "none",
                  "A_v_A_a_cm2_rad_per_m": FRA_CLASSES.get(scn.track_class),
                  "scale": scn.irregularity_scale,
                  "wavelengths_m": [scn.wavelength_min_m, scn.wavelength_max_m], "seed": scn.seed,
                  "route": [s.__dict__ for s in scn.route]},
        "wheel_rail": dict(wr.__dict__, f11_n=cc.f11_n, f22_n=cc.f22_n, contact_a_m=cc.a_m, contact_b_m=cc.b_m,
                           reference_wheel_load_n=cc.normal_load_n),
        "elements": elements,
        "faults": [{"element": f.element, "scale": f.raw, "onset_s": f.onset_s} for f in scn.faults],
        "sensor_faults": [{"channel": f.channel, "kind": f.kind, "value": f.value, "onset_s": f.onset_s}
                          for f in scn.sensor_faults],
        "static": {"wheel_loads_n": loads, "sum_wheel_loads_n": sum(loads.values()),
                   "weight_n": vehicle.total_mass_kg * 9.80665},
        "sensor_errors": {"settings": scn.sensor_errors.__dict__, "channels": res.sensor_errors},
        "truth_npz": {"dof_columns": list(DOF_NAMES),
                      "notes": "body.<name>.disp|vel (n,6): relative to the config geometry (= static equilibrium "
                               "of the nominal vehicle) in the body's track-following frame; acc: inertial "
                               "acceleration in those axes (no gravity); elem.<id>.d|v|f: along the element axis "
                               "(bushing (n,3) x,y,z; axial (n,)), point_b relative to point_a from the static "
                               "geometry, f = k d + c v the dynamic force (force on body_b = -(f + static_force_n)); "
                               "wheel.<axle>.Q|Y (n,2) left,right vertical load (with static) and lateral force "
                               "(vehicle y) on the wheelset; rail.<axle>.z (n,2) left,right rail mass displacement"},
        "timing": res.timing,
    }


def commissioning_record(res: Result) -> dict:
    """The commissioning record this installation would give (schema: vehicle.parse_commissioning).

    Per fitted channel, the sensitivity a tilt/flip test against +-1 g measures along the sensor's own
    axis, (1 + scale factor)(1 + e_g); the axis as installed (its tilt toward vertical from a static
    reading on level track with the flip test's bias removed, in-plane from the survey of the mounting
    face), the true misaligned axis + e_a per component, renormalised; and per sensor package the
    surveyed point, design + mounting error + e_p per coordinate. e_g, e_a, e_p normal with the
    scenario's ``commissioning`` 1-sigma, drawn from the seed (their own stream: the recording does
    not change)."""
    scn = res.scenario
    cs = scn.commissioning
    rng = np.random.default_rng([scn.seed, 7373])
    sg = cs.gain_uncertainty_pct * 1e-2
    sp = cs.position_uncertainty_mm * 1e-3
    sa = math.radians(cs.axis_uncertainty_deg)
    survey: dict[str, np.ndarray] = {}
    chans = {}
    for ch in res.cfg.vehicle.channels:
        err = res.sensor_errors[ch.name]
        gain = (1.0 + err["scale_factor"]) * (1.0 + sg * rng.standard_normal())
        axis = np.asarray(err["axis_in_body"]) + sa * rng.standard_normal(3)
        axis /= np.linalg.norm(axis)
        key = f"{ch.bogie}.{ch.sensor}"
        if key not in survey:
            survey[key] = np.array(ch.point_m) + np.array(err["position_error_m"]) + sp * rng.standard_normal(3)
        chans[ch.name] = {"gain": float(gain), "at_m": [float(x) for x in survey[key]],
                          "axis": [float(x) for x in axis]}
    return {
        "schema_version": 1,
        "vehicle_id": res.cfg.vehicle.id,
        "date": "simulated",
        "method": (f"simulated installation (scenario {scn.name}, seed {scn.seed}): tilt/flip test against +-1 g, "
                   f"survey of the mounting points"),
        "uncertainty": {"gain": sg, "position_m": sp, "axis_rad": sa},
        "channels": chans,
    }


def write_commissioning(path: Path, rec: dict) -> None:
    """The record as YAML, one flow mapping per channel."""
    lines = ["# Commissioning record (simulated installation; schema: locomon_edge/vehicle.py parse_commissioning)",
             f"schema_version: {rec['schema_version']}", f"vehicle_id: {rec['vehicle_id']}", f"date: {rec['date']}",
             f"method: \"{rec['method']}\"",
             "uncertainty: {" + ", ".join(f"{k}: {v:.6g}" for k, v in rec["uncertainty"].items()) + "}",
             "channels:"]
    for name, c in rec["channels"].items():
        at = ", ".join(f"{x:.5f}" for x in c["at_m"])
        ax = ", ".join(f"{x:.7f}" for x in c["axis"])
        lines.append(f"  {name}: {{gain: {c['gain']:.6f}, at_m: [{at}], axis: [{ax}]}}")
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def write_outputs(res: Result, out_dir: Path, candump: bool = False, progress: bool = True) -> dict[str, float]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    times = {}
    t0 = time.perf_counter()
    cfg = res.cfg
    blf_frames = []
    log_frames = []
    for i, bg in enumerate(cfg.vehicle.bogies):
        lay = res.codec.layouts[bg.name]
        blf_frames.append((i, lay.frame_id, res.frames[bg.name]))
        log_frames.append((bg.bus, lay.frame_id, res.frames[bg.name]))
    output.write_blf(out_dir / "recording.blf", res.t, blf_frames)
    times["blf_s"] = time.perf_counter() - t0
    if candump:
        output.write_candump(out_dir / "recording.log", res.t, log_frames)
    t0 = time.perf_counter()
    np.savez(out_dir / "channels.npz", **channel_table(res))
    if res.q.shape[0]:
        np.savez(out_dir / "truth.npz", **truth_arrays(res))
    times["npz_s"] = time.perf_counter() - t0
    output.write_json(out_dir / "truth.json", truth_document(res))
    write_commissioning(out_dir / "commissioning.yaml", commissioning_record(res))
    return times
