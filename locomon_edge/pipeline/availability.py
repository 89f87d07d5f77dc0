"""Which estimates a dead or absent sensor takes away, and why (pure, built once per core).

A module of a bogie is *unavailable* when a channel its regression reads carries no usable value:

- **dead**: the sensor monitor has confirmed a fault on a channel the module reads (any of its
  conditions: dead, missing, stuck, saturated, noisy...). :class:`~.processing.Processing` feeds
  such a channel to the core as lost, so exactly the modules reading it (:attr:`MonitoringCore.needs`,
  through the kinematics, the shared carbody channels included) stop updating; here their
  estimates become null with the reason ``"unavailable: channel A.carbody_L.z dead"``.
- **not fitted**: the module's output (the acceleration its equation balances: a frame DOF, a
  motor's moment about its axle) is seen only in part by the fitted channels, where the layout
  with every defined sensor fitted would see it whole. Its estimates are null from the start,
  with the reason naming the defined channels the layout lacks
  (``"unavailable: channel A.motor_3.z not fitted"``).

Every other estimate carries on untouched (the same record objects). A regressor that rests on
an unobserved motion is the resolvability check's concern (``ParameterEstimate.resolvable``), not
this one: the module still has its equation, only that value is not resolved.

    av = Availability(core)
    av.channel_modules             # {channel: ("A.vertical", ...)}: the modules that read it
    av.unavailable_modules(faults) # {"A.motor_link_3": "unavailable: channel A.motor_3.z not fitted", ...}
    av.apply(estimates, faults)    # the records, those of unavailable modules null with the reason
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..kinematics import Kinematics


def _join(names: list[str]) -> str:
    return ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")


class Availability:
    """See the module docstring. ``core``: a :class:`~locomon_edge.core.MonitoringCore` (a stand-in
    without ``needs`` has every module available and no channel map)."""

    def __init__(self, core, rtol: float = 1e-3):
        self.vehicle = getattr(core, "vehicle", None)
        modules = list(getattr(core, "modules", ()) or ())
        needs = getattr(core, "needs", None)
        chans = self.vehicle.channels_all if self.vehicle is not None else ()
        self.channel_modules: dict[str, tuple[str, ...]] = {}
        self._columns: dict[str, frozenset] = {}
        if needs is not None:
            for m in modules:
                cols = frozenset(int(c) for c in np.asarray(needs[m.key][1]).tolist())
                self._columns[m.key] = cols
            for j, c in enumerate(chans):
                mods = tuple(k for k, cols in self._columns.items() if j in cols)
                if mods:
                    self.channel_modules[c.name] = mods
        self.not_fitted: dict[str, str] = {}
        kin = getattr(core, "kin", None)
        if kin is not None and modules:
            self.not_fitted = self._unobserved_outputs(core, kin, modules, rtol)

    def _unobserved_outputs(self, core, kin, modules, rtol: float) -> dict[str, str]:
        """{module key: reason} of the modules whose output the layout sees only in part: the
        output row as this layout's kinematics resolves it, c P (P the projector on what the
        fitted channels observe), against the same row with every defined channel of the
        instrumented bogies fitted, c P_all; ``||c (P_all - P)|| > rtol ||c P_all||`` takes the
        module away, naming the channels that the full layout would read for it and this one lacks."""
        v = self.vehicle
        missing = [j for j, c in enumerate(v.channels_all) if not c.fitted]
        if not missing:
            return {}
        full = Kinematics(v, core.functionals, core.quantity_names, channel_mask=np.ones(len(v.channels_all), bool))
        P = kin.Hp @ kin.H
        P_all = full.Hp @ full.H
        col_of = {int(c): i for i, c in enumerate(full.used)}
        out = {}
        for m in modules:
            c = np.asarray(core.functionals[m.q_out], float)
            seen_all = c @ P_all
            norm = float(np.linalg.norm(seen_all))
            if norm == 0.0 or float(np.linalg.norm(seen_all - c @ P)) <= rtol * norm:
                continue
            w = np.abs(full.M[m.q_out])
            wanted = [v.channels_all[j].name for j in missing if j in col_of and w[col_of[j]] > 1e-9 * max(w.max(), 1e-300)]
            layouts = sorted({v.bogie(m.bogie).layout})
            out[m.key] = (f"unavailable: channel{'s' if len(wanted) != 1 else ''} {_join(wanted) or '(none defined)'} "
                          f"not fitted (layout {layouts[0]!r} of bogie {m.bogie})")
        return out

    def unavailable_modules(self, faults: dict | None = None) -> dict[str, str]:
        """{module key: reason} of every unavailable module: the not-fitted ones, then those reading
        a channel of ``faults`` ({channel: condition}, the sensor monitor's confirmed faults)."""
        out = dict(self.not_fitted)
        if faults:
            per: dict[str, list[str]] = {}
            for ch, cond in faults.items():
                for key in self.channel_modules.get(ch, ()):
                    per.setdefault(key, []).append(f"channel {ch} {cond}")
            for key, what in per.items():
                if key not in out:
                    out[key] = "unavailable: " + "; ".join(sorted(what))
        return out

    def apply(self, estimates: list, faults: dict | None = None) -> list:
        """``estimates`` with the records of unavailable modules replaced: estimate and std NaN
        (null in every payload), not settled, frozen, ``reason`` the module's. The same list when
        no module is unavailable."""
        gone = self.unavailable_modules(faults)
        if not gone:
            return estimates
        out = []
        for e in estimates:
            why = gone.get(f"{e.bogie}.{e.module}")
            out.append(e if why is None else dataclasses.replace(e, estimate=math.nan, std=math.nan, settled=False,
                                                                 frozen=True, reason=why))
        return out
