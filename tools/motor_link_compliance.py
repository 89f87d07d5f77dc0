"""Offline check of the per-motor nose-link equation with and without the motor bearings' compliance.

    python tools/motor_link_compliance.py RUN_DIR [--no-record] [--truth]

RUN_DIR: a simulator run (channels.npz, commissioning.yaml, truth.npz). The core's kinematics (the
recommended layout, with the run's commissioning record unless ``--no-record``) turns the channels
into body accelerations; then, per motor (scipy, not the product's chain: 1.5-25 Hz Butterworth
order 3, derivative form, trapezoid integration, batch least squares), the moment balance about the
axle (docs/estimation.md, per-motor modules)

    Y = I_axle (w . a_motor) = -lm (Kmz Dmz + Cmz Vmz)

is fitted twice: *rigid* (the motor's motion at the axle taken from the wheelset, as the core with
``bearing_compliance: false``), and *compliant*: the bearing deflection from the motor's vertical
balance with the configured bearing stiffness and nominal link values (the prototype of the core's
``bearing_compliance`` terms, which move the same correction into the regression exactly, without
nominal values: :func:`locomon_edge.modules.bearing_compliance_terms`),

    delta = -(m a_cg,z + F_link) / k_bearings,   Y += c_axle * delta'',   c_axle = -m dx_cg - I_axle / lm

c_axle being the output's weight on the motor's vertical acceleration at the axle line (126 kg on
this vehicle: Y = I_axle/lm * a_nose + c_axle * a_axle). ``--truth`` fits the true motions instead (body accelerations and link motions from
truth.npz). Prints error_pct of Kmz and Cmz against the simulated elements.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def fit(run_dir: Path, record: bool = True, truth: bool = False) -> dict:
    """{"<bogie>.motor_link_<slot>": {"rigid": (Kmz %, Cmz %), "compliant": (Kmz %, Cmz %)}} in % of
    the simulated element values (a failed damper: in % of its nominal)."""
    import json

    import numpy as np
    from scipy import signal

    from locomon_edge.config import load_config
    from locomon_edge.core import MonitoringCore
    from locomon_edge.modules import output_weights, parameter_elements

    on = {f"modules.motor_link_{i}.enabled": True for i in (1, 2, 3)}
    ov = {"sensors.layout": "recommended", **on}
    if record:
        ov["commissioning.file"] = str((run_dir / "commissioning.yaml").resolve())
    cfg = load_config(None, ov)
    core = MonitoringCore(cfg)
    v = core.vehicle
    fs = core.fs_hz
    sos = signal.butter(3, list(cfg.signal_chain.band_hz), "bandpass", fs=fs, output="sos")

    def bp(x):
        return signal.sosfilt(sos, x)

    def deriv(x):
        return np.gradient(x) * fs

    def integ(x):  # trapezoid, zero phase error against 1/(j w)
        return np.concatenate([[0.0], np.cumsum((x[1:] + x[:-1]) / 2.0)]) / fs

    tr = np.load(run_dir / "truth.npz")
    elem_truth = json.loads((run_dir / "truth.json").read_text()).get("elements", {})
    if not truth:
        ch = np.load(run_dir / "channels.npz")
        kin = core.kin
        X = np.column_stack([np.asarray(ch[c.name], float) if c.name in ch.files else np.zeros(len(ch["t"]))
                             for c in v.channels_all])[:, kin.used]
        q = X @ kin.M.T  # quantity accelerations
        A = X @ kin.Hp.T  # body accelerations (completed through the bearings)
    skip = int(round(5.0 * fs))
    out = {}
    for m in core.modules:
        if not m.spec.name.startswith("motor_link"):
            continue
        body, w, inertia = output_weights(v, m.bogie, m.spec)
        motor = v.bodies[body]
        (link,) = parameter_elements(v, m.bogie, m.spec.parameters[0])
        ws = v.bodies[body.replace("traction_motor", "wheelset")]
        dx = motor.cg_m[0] - ws.cg_m[0]
        lm = abs(link.point_a_m[0] - ws.cg_m[0])
        c_axle = -motor.mass_kg * dx - inertia / lm  # output weight on the motor's z at the axle line
        bearings = [e for e in v.elements if e.kind == "motor_bearing" and body in (e.body_a, e.body_b)]
        kb = sum(e.stiffness_n_per_m[2] for e in bearings)
        g = -lm
        if truth:
            a = np.asarray(tr[f"body.{body}.acc"], float)
            ws_a = np.asarray(tr[f"body.{ws.name}.acc"], float)
            # the rigid variant on true motions: nose from the motor, axle line from the wheelset
            nose = a[:, 2] + (link.point_a_m[0] - motor.cg_m[0]) * -a[:, 4]
            y_rigid = (inertia / lm) * (nose - ws_a[:, 2]) - motor.mass_kg * dx * ws_a[:, 2]
            acg = a[:, 2]
            d = -np.asarray(tr[f"elem.{link.id}.d"], float).reshape(len(a), -1)[:, 0]
            xa = g * deriv(deriv(d))
            y_use = y_rigid
        else:
            o = core.index.offset[body]
            y_use = inertia * q[:, m.q_out]
            acg = A[:, o + 2]
            xa = q[:, m.q_cols[0]]  # g * the link's relative acceleration
        xa = xa - xa[:skip].mean()
        xv = integ(xa)  # g * relative velocity
        y_d = bp(deriv(y_use))
        k_col, c_col = bp(xv), bp(xa)
        k_nom, c_nom = link.stiffness_n_per_m[0], link.damping_n_s_per_m[0]
        f_link_d = (k_nom * k_col + c_nom * c_col) / g  # d/dt of the link force (filtered)
        delta_d = -(motor.mass_kg * deriv(bp(acg)) + f_link_d) / kb
        y_c = y_d + c_axle * deriv(deriv(delta_d))
        et = elem_truth.get(link.id, {})
        ref = np.array([k_nom, c_nom])
        tru = np.array([et.get("k_n_per_m", k_nom), et.get("c_n_s_per_m", c_nom)], float)
        cols = np.c_[k_col, c_col][skip:]
        res = {}
        for label, y in (("rigid", y_d), ("compliant", y_c)):
            th, *_ = np.linalg.lstsq(cols, y[skip:], rcond=None)
            res[label] = tuple(float(x) for x in 100.0 * (th - tru) / ref)
        out[m.key] = res
    return out


def main(run_dir: Path, record: bool, truth: bool) -> int:
    for key, res in fit(run_dir, record, truth).items():
        print(f"{key}: rigid Kmz {res['rigid'][0]:+.2f} Cmz {res['rigid'][1]:+.2f} %   "
              f"compliant Kmz {res['compliant'][0]:+.2f} Cmz {res['compliant'][1]:+.2f} %")
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--no-record", action="store_true", help="analyse without the run's commissioning record")
    ap.add_argument("--truth", action="store_true", help="fit the true motions (truth.npz)")
    a = ap.parse_args()
    sys.exit(main(a.run_dir, not a.no_record, a.truth))
