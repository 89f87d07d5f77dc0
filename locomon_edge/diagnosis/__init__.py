"""Fault detection and isolation: estimates -> component health -> alarms (pure code).

``Diagnoser(config)`` (or ``Diagnoser(settings, vehicle)``) is fed, after each core step or at a
slower rate, the list of :class:`~locomon_edge.records.ParameterEstimate` and optionally the vehicle
speed, operating conditions and a :class:`~locomon_edge.diagnosis.sensors.SensorReport`; it
returns the alarm events that happened (on change only). Per family of estimates
(:mod:`.isolation`) a single-fault hypothesis test names the ambiguity group and its ratio to the
reference; a :class:`~.health.HealthTracker` turns that into a debounced state; fault states
become alarms (:mod:`.alarms`). Sensor faults raise sensor alarms, freeze (hold) the health of
the estimates of the modules that depend on the channel, and never become suspension alarms.

Tracking estimates (faults that start in service): the core may (a) restart an estimate after its
change test fires (the record then reads ``settled=False`` until the short-memory estimate
converges: the last verdict is held, then the new estimate is judged with its own std), and/or
(b) publish the short-memory estimate as a separate record with the same bogie, quantity and
elements (any name): it joins the same family, and the hypothesis test weighs each record by its
own std, so a settled short-memory estimate with an honest std moves the verdict at once while a
stale growing-memory one with a tiny std would hold it back. Therefore for (b) a family uses,
per module and parameter *name stem*, only the most recent-information record: records whose
name ends in ``@tracking`` replace the record of the same name without the suffix while they are
settled (see :func:`select_tracking`).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from .. import __version__
from ..records import ParameterEstimate
from .alarms import (
    ACKNOWLEDGED,
    CLEARED,
    CLOSED,
    RAISED,
    SENSOR,
    SUSPENSION,
    Alarm,
    AlarmBook,
    AlarmEvent,
    Seen,
)
from .health import FAULT, SETTLING, HealthTracker, Judgement
from .isolation import Family, FamilyCache, element_kind, estimate_key, estimate_property, evolve, isolate
from .sensors import SensorMonitor, SensorReport, default_channel_modules, self_test
from .settings import DiagnosisSettings, parse_diagnosis
from .tracking import WindowTracker

__all__ = [
    "Diagnoser",
    "Alarm",
    "AlarmEvent",
    "SensorMonitor",
    "SensorReport",
    "DiagnosisSettings",
    "parse_diagnosis",
    "self_test",
    "select_tracking",
    "RAISED",
    "ACKNOWLEDGED",
    "CLEARED",
    "CLOSED",
]

TRACKING_SUFFIX = "@tracking"


def select_tracking(estimates: Sequence[ParameterEstimate]) -> list[ParameterEstimate]:
    """Keep, per (bogie, module, name), the ``<name>@tracking`` record when it is settled, else
    the growing-memory record; the chosen record keeps the plain name."""
    by_key: dict[tuple[str, str, str], ParameterEstimate] = {}
    tracking: dict[tuple[str, str, str], ParameterEstimate] = {}
    for e in estimates:
        if e.name.endswith(TRACKING_SUFFIX):
            tracking[(e.bogie, e.module, e.name[: -len(TRACKING_SUFFIX)])] = e
        else:
            by_key[(e.bogie, e.module, e.name)] = e
    out = []
    for k, e in by_key.items():
        t = tracking.get(k)
        if t is not None and t.settled and not t.frozen:
            e = evolve(t, name=e.name)
        out.append(e)
    for k, t in tracking.items():
        if k not in by_key:
            out.append(evolve(t, name=k[2]))
    return out


def _nominals_from_vehicle(vehicle) -> dict[str, dict[str, float]]:
    """element id -> {"Kx".."Kz", "Cx".."Cz" or "K", "C"}: the configured (Table 1) values."""
    out: dict[str, dict[str, float]] = {}
    for el in getattr(vehicle, "elements", ()):
        d: dict[str, float] = {}
        axes = "xyz" if el.type == "bushing" else ("",)
        for ax, k, c in zip(axes, el.stiffness_n_per_m, el.damping_n_s_per_m):
            d[f"K{ax}"] = k
            d[f"C{ax}"] = c
        out[el.id] = d
    return out


class Diagnoser:
    """Component health and alarms of one vehicle (see module docstring)."""

    def __init__(
        self,
        config: Any,
        vehicle: Any = None,
        *,
        sample_rate_hz: float | None = None,
        config_hash: str | None = None,
        software_version: str = __version__,
        channel_modules: Mapping[str, Iterable[str]] | None = None,
    ):
        if isinstance(config, DiagnosisSettings):
            settings = config
            if vehicle is None:
                raise ValueError("Diagnoser(settings, vehicle): the vehicle is needed with bare settings")
        else:  # a locomon_edge.config.Config
            settings = config.diagnosis
            vehicle = vehicle if vehicle is not None else config.vehicle
            sample_rate_hz = sample_rate_hz or config.can.sample_rate_hz
            config_hash = config_hash or config.config_hash
        self.settings = settings
        self.vehicle = vehicle
        self.sample_rate_hz = float(sample_rate_hz or 1000.0)
        self.book = AlarmBook(vehicle.id, software_version, config_hash or "")
        self.channel_modules = default_channel_modules(vehicle)
        if channel_modules is not None:
            self.channel_modules.update({k: tuple(v) for k, v in channel_modules.items()})
        self._vehicle_nominals = _nominals_from_vehicle(vehicle)
        self.trackers: dict[str, HealthTracker] = {}
        self._tracker_kind: dict[str, tuple[str, str]] = {}
        self._modules: dict[str, tuple[str, ...]] = {}
        self._health: dict[str, dict] = {}
        self._onset: dict[str, Seen] = {}  # family key -> first evaluation of its pending band
        self._settled_since: dict[str, int] = {}  # estimate key -> sample it became settled
        self._drift_hist: dict[str, deque] = {}  # estimate key -> (sample, estimate) over min_settled_s
        self._family_nominals: dict[str, dict[str, float]] = {}
        self.baselines: dict[str, float] = {}  # estimate key -> re-baselined reference
        self._rebaseline: dict[str, dict] = {}  # family key -> {"since": sample, "reset_seen": bool}
        self._last_speed: tuple[int, float] | None = None
        self._hold_until = -1
        tr = settings.tracking
        self.window = (WindowTracker(tr.window_s, tr.z_change, tr.confirm_evaluations, self.sample_rate_hz)
                       if tr.enabled else None)
        self.hold_reasons: tuple[str, ...] = ()
        self._families = FamilyCache()

    # -- public API ------------------------------------------------------------------------
    def update(
        self,
        estimates: Sequence[ParameterEstimate],
        sample_index: int,
        utc: Any = None,
        position: Any = None,
        speed_mps: float | None = None,
        sensor_report: SensorReport | None = None,
        conditions: Iterable[str] | None = None,
    ) -> list[AlarmEvent]:
        """Judge the latest estimates; returns the alarm events (on change only).

        ``conditions``: operating conditions the vehicle reports (``curving``, ``traction``,
        ``braking``, ``standstill``...); those listed in ``gating.hold_conditions`` hold every
        suspension verdict, as do a speed below ``gating.min_speed_m_s`` and |dv/dt| above
        ``gating.max_longitudinal_accel_m_s2`` (from successive ``speed_mps``), for
        ``gating.hold_after_s`` after they end."""
        seen = Seen(int(sample_index), utc, position)
        events: list[AlarmEvent] = []
        estimates = select_tracking(list(estimates))
        moving = self._drifting(estimates, int(sample_index))
        estimates = self._settle_time(estimates, int(sample_index))
        if self.window is not None:
            estimates = self.window.process(estimates)
        if moving:  # still moving: no verdict on it (a window estimate after a change is judged on its own)
            changed = self.window.changed if self.window is not None else ()
            estimates = [evolve(e, settled=False) if (k := estimate_key(e)) in moving and k not in changed
                         else e for e in estimates]
        frozen_modules = self._sensor_alarms(estimates, sensor_report, seen, events)
        held = self._gate(int(sample_index), speed_mps, conditions)
        # one scan of the alarm book (which keeps up to max_closed closed alarms) instead of one per
        # family: each family only raises or clears its own source, after looking it up
        active: dict[str, Alarm] = {}
        for a in self.book.alarms.values():
            if a.active:
                active.setdefault(a.source, a)
        for fam in self._families(estimates):
            self._judge_family(fam, seen, held, frozen_modules, events, active)
        return events

    def active_alarms(self) -> list[Alarm]:
        return self.book.active()

    def alarms(self) -> list[Alarm]:
        """Every alarm kept (active, cleared and the most recent closed ones)."""
        return sorted(self.book.alarms.values(), key=lambda a: a.raised_sequence)

    def health(self) -> list[dict]:
        """Latest health per family: key, bogie, quantity, kind, components, state, band, ratio..."""
        return [dict(v) for _, v in sorted(self._health.items())]

    def acknowledge(self, alarm_id: str, sample_index: int | None = None, utc: Any = None) -> AlarmEvent | None:
        """Driver acknowledgement in the cab: silences the cab only (the alarm stays active)."""
        a = self.book.alarms.get(alarm_id)
        if a is None:
            raise KeyError(f"no alarm {alarm_id!r}")
        return self.book.acknowledge(alarm_id, Seen(a.last_seen.sample_index if sample_index is None else sample_index, utc))

    def close(self, alarm_id: str, action: str, note: str = "", sample_index: int | None = None,
              utc: Any = None) -> AlarmEvent:
        """Depot action recorded. ``replaced``/``repaired``: the event carries a ``reset_request``
        for the core (reset those modules); the group's health restarts and its reference is
        re-baselined on the first settled estimate after the reset (if it is inside the bands)."""
        a = self.book.alarms.get(alarm_id)
        if a is None:
            raise KeyError(f"no alarm {alarm_id!r}")
        seen = Seen(a.last_seen.sample_index if sample_index is None else int(sample_index), utc)
        ev = self.book.close(alarm_id, action, note, seen, self._modules.get(a.source, ()))
        tracker = self.trackers.get(a.source)
        if tracker is not None:
            tracker.reset()
            if ev.reset_request is not None:
                self._rebaseline[a.source] = {"since": seen.sample_index, "reset_seen": False}
        return ev

    def state_dict(self) -> dict:
        """JSON-serialisable state: alarms and the sequence number, health trackers, baselines."""
        return {
            "version": 1,
            "vehicle": self.vehicle.id,
            "alarms": self.book.state_dict(),
            "trackers": {k: {"kind": self._tracker_kind[k], **t.state_dict()} for k, t in self.trackers.items()},
            "modules": {k: list(v) for k, v in self._modules.items()},
            "baselines": dict(self.baselines),
            "rebaseline": {k: dict(v) for k, v in self._rebaseline.items()},
            "last_speed": list(self._last_speed) if self._last_speed else None,
            "hold_until": self._hold_until,
            "settled_since": dict(self._settled_since),
            "drift_history": {k: [list(x) for x in v] for k, v in self._drift_hist.items()},
            "window": self.window.state_dict() if self.window is not None else None,
        }

    def load_state_dict(self, d: Mapping[str, Any]) -> None:
        if d.get("version") != 1:
            raise ValueError(f"diagnoser state version {d.get('version')!r} is not 1")
        self.book.load_state_dict(d["alarms"])
        self.trackers.clear()
        self._tracker_kind.clear()
        for k, t in d["trackers"].items():
            kind, prop, quantity = (list(t["kind"]) + [None])[:3]
            tr = self._tracker(k, kind, prop, quantity)
            tr.load_state_dict(t)
        self._modules = {k: tuple(v) for k, v in d.get("modules", {}).items()}
        self.baselines = {k: float(v) for k, v in d["baselines"].items()}
        self._rebaseline = {k: dict(v) for k, v in d["rebaseline"].items()}
        ls = d.get("last_speed")
        self._last_speed = (int(ls[0]), float(ls[1])) if ls else None
        self._hold_until = int(d.get("hold_until", -1))
        self._settled_since = {k: int(v) for k, v in d.get("settled_since", {}).items()}
        self._drift_hist = {k: deque((int(a), float(b), float(c)) for a, b, c in v) for k, v in d.get("drift_history", {}).items()}
        if self.window is not None and d.get("window"):
            self.window.load_state_dict(d["window"])

    # -- internals ---------------------------------------------------------------------------
    def _tracker(self, key: str, kind: str, prop: str, quantity: str | None = None) -> HealthTracker:
        t = self.trackers.get(key)
        if t is None:
            bands = self.settings.bands_for(kind, prop, quantity)
            t = HealthTracker(bands, self.settings.verdict, self.sample_rate_hz)
            self.trackers[key] = t
            self._tracker_kind[key] = (kind, prop, quantity)
        return t

    def _settle_time(self, estimates: list[ParameterEstimate], sample_index: int) -> list[ParameterEstimate]:
        """Records settled for less than ``verdict.min_settled_s`` are treated as unsettled (the
        first seconds after the core's settled flag are the least accurate)."""
        need = int(round(self.settings.verdict.min_settled_s * self.sample_rate_hz))
        out = []
        for e in estimates:
            key = estimate_key(e)
            if not e.settled:
                self._settled_since.pop(key, None)
            else:
                since = self._settled_since.setdefault(key, sample_index)
                if sample_index - since < need:
                    e = evolve(e, settled=False)
            out.append(e)
        return out

    def _drifting(self, estimates: list[ParameterEstimate], sample_index: int) -> set[str]:
        """Keys of core-settled records still moving: the estimate changed by more than
        ``verdict.max_drift_relative`` of its reference over the last ``verdict.min_settled_s``
        (a growing-memory estimate converging from one side has a small std long before it stops
        moving). They get no verdict (held if they had one), except a record confidently inside
        the same fault band at both ends of that window (its movement cannot change the verdict;
        a failed damper converging towards 0 is not delayed). A combination whose reference is 0
        (``*_front_minus_rear``) is measured against the largest reference of its bogie and
        quantity. Off when ``min_settled_s`` is 0."""
        v = self.settings.verdict
        need = int(round(v.min_settled_s * self.sample_rate_hz))
        if need <= 0:
            self._drift_hist.clear()
            return set()
        scale: dict[tuple[str, str], float] | None = None  # built when a reference of 0 needs it
        moving = set()
        for e in estimates:
            key = estimate_key(e)
            if not e.settled or not math.isfinite(e.estimate):
                self._drift_hist.pop(key, None)  # unsettled at the core: start again
                continue
            h = self._drift_hist.get(key)
            if h is None or (h and sample_index < h[-1][0]):
                h = self._drift_hist[key] = deque()
            if not h or sample_index > h[-1][0]:
                h.append((sample_index, float(e.estimate), float(e.std)))
            while len(h) >= 2 and h[1][0] <= sample_index - need:
                h.popleft()
            ref = abs(e.reference)
            if not ref:
                if scale is None:
                    scale = {}
                    for x in estimates:
                        k = (x.bogie, x.quantity)
                        scale[k] = max(scale.get(k, 0.0), abs(x.reference))
                ref = scale.get((e.bogie, e.quantity), 0.0)
            if sample_index - h[0][0] < need:
                moving.add(key)  # not yet a full window of history (e.g. just restored)
            elif ref > 0 and abs(e.estimate - h[0][1]) > v.max_drift_relative * ref:
                if not (e.reference and self._same_fault_band(e, h[0][1], h[0][2])):
                    moving.add(key)
        return moving

    def _same_fault_band(self, e: ParameterEstimate, old_estimate: float, old_std: float) -> bool:
        """Is record e confidently inside one fault band now and with (old_estimate, old_std)?"""
        kind = "+".join(sorted({element_kind(x) for x in e.elements}))
        bands = self.settings.bands_for(kind, estimate_property(e), e.quantity)
        ref, k = abs(e.reference), self.settings.verdict.confidence_sigma
        return any(b.level == FAULT and b.entered(e.estimate / ref, e.std / ref, k)
                   and b.entered(old_estimate / ref, old_std / ref, k) for b in bands)

    def _gate(self, sample_index: int, speed: float | None, conditions: Iterable[str] | None) -> bool:
        g = self.settings.gating
        reasons = []
        if speed is not None and math.isfinite(speed):
            if abs(speed) < g.min_speed_m_s:
                reasons.append("low_speed")
            if self._last_speed is not None and sample_index > self._last_speed[0]:
                dt = (sample_index - self._last_speed[0]) / self.sample_rate_hz
                accel = (abs(speed) - abs(self._last_speed[1])) / dt
                if abs(accel) > g.max_longitudinal_accel_m_s2:
                    reasons.append("traction" if accel > 0 else "braking")
            self._last_speed = (sample_index, float(speed))
        reasons += [c for c in (conditions or ()) if c in g.hold_conditions]
        if reasons:
            self._hold_until = sample_index + int(round(g.hold_after_s * self.sample_rate_hz))
        held = bool(reasons) or sample_index < self._hold_until
        self.hold_reasons = tuple(reasons) if reasons else (("hold_after",) if held else ())
        return held

    def _sensor_alarms(self, estimates, report: SensorReport | None, seen: Seen, events: list) -> set[str]:
        faults = dict(report.faults) if report is not None else {}
        dep = dict(report.dependent_modules) if report is not None else {}
        frozen: set[str] = set()
        for ch, cond in faults.items():
            mods = tuple(dep.get(ch) or self.channel_modules.get(ch, ()))
            frozen.update(mods)
            frozen_est = tuple(sorted(estimate_key(e) for e in estimates if f"{e.bogie}.{e.module}" in mods))
            source = f"sensor:{ch}"
            fields = dict(
                severity=self.settings.sensors.severity,
                condition=cond,
                advice=self.settings.sensors.advice,
                frozen_estimates=frozen_est,
                components=(ch,),
            )
            a = self.book.active_for(source)
            if a is None:
                events.append(
                    self.book.raise_alarm(
                        seen, bogie=ch.split(".")[0] if "." in ch else None, kind=SENSOR, quantity="sensor_channel",
                        parameters=(), estimate=math.nan, std=math.nan, reference=math.nan, ratio=math.nan,
                        source=source, **fields,
                    )
                )
            else:
                ev = self.book.update(a, seen, **fields)
                if ev:
                    events.append(ev)
        for a in list(self.book.active()):
            if a.kind == SENSOR and a.source[len("sensor:"):] not in faults and report is not None:
                events.append(self.book.clear(a, seen))
        return frozen

    def _judge_family(self, fam: Family, seen: Seen, held: bool, frozen_modules: set[str], events: list,
                      active_by_source: Mapping[str, Alarm] | None = None) -> None:
        iso_cfg = self.settings.isolation
        tracker = self.trackers.get(fam.key) or self._tracker(fam.key, fam.kind, fam.prop, fam.quantity)
        if fam.key not in self._modules:
            self._modules[fam.key] = tuple(sorted({e.module for e in fam.estimates}))
        nominals = self._family_nominals.get(fam.key)
        if nominals is None:  # configured element values, the fallback where no record gives one
            nominals = {}
            prop_letter = "C" if fam.prop == "damping" else "K"
            axis = next((e.name[2] for e in fam.estimates if len(e.name) > 2 and e.name[2] in "xyz"), "")
            for x in fam.elements:
                d = self._vehicle_nominals.get(x, {})
                v = d.get(f"{prop_letter}{axis}", d.get(prop_letter))
                if v:
                    nominals[x] = v
            self._family_nominals[fam.key] = nominals
        if frozen_modules:
            sensor_fault = any(e.frozen or f"{e.bogie}.{e.module}" in frozen_modules for e in fam.estimates)
        else:
            sensor_fault = any(e.frozen for e in fam.estimates)
        # judge on the settled members (a restarted tracking estimate, or a module still settling,
        # drops out until it settles); unsettled when none is
        ready = [e for e in fam.estimates if e.settled]
        settled = bool(ready)
        if ready and len(ready) < len(fam.estimates):
            fam = Family(fam.key, fam.bogie, fam.quantity, fam.kind, fam.prop, fam.elements, ready)
        iso = isolate(fam, iso_cfg.evidence_chi2, iso_cfg.ambiguity_chi2, self.baselines or None, nominals)
        info = self._health.setdefault(fam.key, {})
        info.update(
            key=fam.key, bogie=fam.bogie, quantity=fam.quantity, kind=fam.kind, elements=list(fam.elements),
            parameters=[estimate_key(e) for e in fam.estimates], sample_index=seen.sample_index,
        )
        if iso is None:
            info.update(state=tracker.state, held=True)
            return
        # re-baselining after a depot replacement: wait for the reset (unsettled), then settled
        rb = self._rebaseline.get(fam.key)
        if rb is not None:
            if not settled:
                rb["reset_seen"] = True
            elif rb["reset_seen"] and iso.ratio_std <= self.settings.verdict.max_relative_std and not sensor_fault:
                del self._rebaseline[fam.key]
                cand = tracker.candidate(iso.ratio, iso.ratio_std)
                if cand is None or cand.level != FAULT:
                    for e in fam.estimates:
                        self.baselines[estimate_key(e)] = e.estimate
                    iso = isolate(fam, iso_cfg.evidence_chi2, iso_cfg.ambiguity_chi2, self.baselines, nominals)
        if held:
            tracker.held = True
        else:
            tracker.evaluate(Judgement(iso.ratio, iso.ratio_std, settled, True, sensor_fault), seen.sample_index)
            if tracker.pending and tracker.pending_count == 1:
                self._onset[fam.key] = seen  # first evaluation of a new candidate band: the onset
        k_ref = [self._element_reference(fam, x) for x in iso.components]
        ref = float(sum(k_ref) / len(k_ref)) if k_ref else math.nan
        band = tracker.band
        info.update(
            state=tracker.state, held=tracker.held or held, band=band.name if band else None,
            level=tracker.level, components=list(iso.components if tracker.level == FAULT or iso.resolved else fam.elements),
            ratio=iso.ratio, ratio_std=iso.ratio_std, resolved=iso.resolved,
            chi2_no_fault=iso.chi2_no_fault, chi2_best=iso.chi2_best, chi2_runner_up=iso.chi2_runner_up,
        )
        active = self.book.active_for(fam.key) if active_by_source is None else active_by_source.get(fam.key)
        if tracker.level == FAULT and band is not None:
            fields = dict(
                severity=band.severity, condition=band.name, advice=band.advice,
                components=tuple(iso.components), estimate=iso.ratio * ref, std=iso.ratio_std * ref,
                reference=ref, ratio=iso.ratio,
            )
            if active is None:
                onset = self._onset.pop(fam.key, seen)
                events.append(
                    self.book.raise_alarm(
                        onset, bogie=fam.bogie, kind=SUSPENSION, quantity=fam.quantity,
                        parameters=tuple(estimate_key(e) for e in fam.estimates), source=fam.key, **fields,
                    )
                )
                events[-1].alarm.last_seen = seen
                self.book.alarms[events[-1].alarm.id].last_seen = seen
            else:
                if held or tracker.held or tracker.state != FAULT:
                    fields = {}  # keep the values of the last verdict
                ev = self.book.update(active, seen, **fields)
                if ev:
                    events.append(ev)
        elif active is not None and not held and tracker.state not in (SETTLING,) and not tracker.held \
                and tracker.has_verdict:
            events.append(self.book.clear(active, seen))

    def _element_reference(self, fam: Family, element: str) -> float:
        for e in fam.estimates:
            if element in e.elements and not e.name.endswith(("_front_minus_rear", "_left_minus_right")):
                return abs(self.baselines.get(estimate_key(e), e.reference)) if self.baselines else abs(e.reference)
        d = self._vehicle_nominals.get(element, {})
        return next((v for v in d.values() if v), math.nan)
