"""The chain the daemon drives after the tick assembler: core, sensor monitor, diagnosis (sync, pure).

    proc = Processing(config)
    proc.step(block)                          # MonitoringCore.step + SensorMonitor.process
    events = proc.diagnose(utc)               # Diagnoser.update on the latest estimates

Diagnosis runs on sample time (every ``diagnosis_interval_ticks``, default one second of samples,
decided by the caller with :meth:`due`), never on wall time, so a replay at any speed gives the
same alarms. Once a second is what a depot needs (alarm latency target 1.5 s, in-service faults
within 60 s; the debounce is in seconds, ``verdict.raise_s``) and costs a quarter of the 250-tick
rate it replaced. ``analyze`` drives the same class, so offline and live judge the same samples.

:meth:`estimates` is cached until the next :meth:`step` / reset / restore (a core ``estimates()``
call is the most expensive read of the core state), so the diagnosis, the publication and the snapshot
share one. Any :class:`Core` can stand in for :class:`~locomon_edge.core.MonitoringCore`; the sensor-fault
roll-back needs its per-module RLS (``modules``), so a stand-in without them is not rolled back.
"""

from __future__ import annotations

import logging
from collections import deque
from typing import Any, Protocol

import numpy as np

from ..diagnosis import Diagnoser, SensorMonitor
from .availability import Availability

log = logging.getLogger(__name__)


class Core(Protocol):
    """What :class:`Processing` needs of the monitoring core (:class:`~locomon_edge.core.MonitoringCore`
    or a test's stand-in)."""

    modules: list
    """The estimated modules, each with ``key`` ("<bogie>.<module>"), ``rls`` (``state_dict()`` /
    ``load_state_dict()``) and ``known_acc`` (ndarray); empty when the core has none."""

    def channel_columns(self, module_key: str) -> np.ndarray:
        """The channel columns (``Vehicle.channels_all`` order) the module reads."""

    def step(self, block) -> None:
        """Take one TickBlock of samples into the state."""

    def estimates(self) -> list:
        """The parameter estimates (:class:`~locomon_edge.records.ParameterEstimate`) of the state."""

    def reset(self, bogie: str | None = None, module: str | None = None) -> None:
        """Start the estimation of one module (or a bogie's, or all) again (after a repair)."""

    def state_dict(self) -> dict:
        """A checkpoint of the state (arrays by name)."""

    def load_state_dict(self, flat: dict) -> None:
        """Restore a :meth:`state_dict`."""


class Processing:
    def __init__(self, config, core: Core | None = None, diagnose: bool = True,
                 diagnosis_interval_ticks: int | None = None):
        self.config = config
        if core is None:
            from ..core import MonitoringCore

            core = MonitoringCore(config)
        self.core = core
        self.diagnoser = None
        self.sensors = None
        self.report = None
        # the modules each channel feeds (a sensor fault names exactly those) and those the layout
        # cannot serve: their estimates are null with the reason (availability.py)
        self.availability = Availability(core)
        if diagnose:
            fed = {c.name: self.availability.channel_modules.get(c.name, ()) for c in config.vehicle.channels}
            self.diagnoser = Diagnoser(config, channel_modules=fed if self.availability.channel_modules else None)
            self.sensors = SensorMonitor(config.diagnosis.sensors, config.vehicle, config.can.sample_rate_hz,
                                         channel_modules=self.diagnoser.channel_modules)
        if diagnosis_interval_ticks is None:  # one second of samples
            diagnosis_interval_ticks = int(round(float(config.can.sample_rate_hz)))
        self.interval = int(diagnosis_interval_ticks)
        if self.interval < 1:
            raise ValueError(f"diagnosis_interval_ticks must be >= 1 (got {diagnosis_interval_ticks!r})")
        self._next_diag: int | None = None
        self.sample_index = -1
        self._version = 0  # bumped whenever the core state changes (estimates cache key)
        self._cached: tuple[int, int, list] | None = None  # (version, sample_index, estimates)
        self._col_of = {c.name: j for j, c in enumerate(config.vehicle.channels_all)}
        bogie_index = {b.name: i for i, b in enumerate(config.vehicle.bogies)}
        self._bogie_of_col = [bogie_index.get(c.bogie, -1) for c in config.vehicle.channels_all]
        self._n_bogies = len(config.vehicle.bogies)
        self._masked: list[int] = []  # columns masked in the last block (confirmed sensor faults)
        self._mask_for: dict = {}  # the faults those columns were computed from
        # sensor-fault roll-back: each module's RLS state at the last window ends, the faults known
        n_keep = int(self.sensors.limits.raise_windows) + 1 if self.sensors is not None else 1
        self._snapshots: deque = deque(maxlen=n_keep)
        self._known_faults: set[str] = set()

    def step(self, block) -> None:
        self._version += 1
        self.core.step(self._mask_faulty(block))
        if self.sensors is not None:
            before = self.sensors.ticks_in_window
            self.report = self.sensors.process(block, checked_valid=getattr(self.core, "checked_valid", None))
            self._roll_back_new_faults(before)
        self.sample_index = int(block.sample_index[-1])

    def _roll_back_new_faults(self, ticks_before: int) -> None:
        """robustness fix: a sensor fault is confirmed only after ``raise_windows`` bad windows, and
        with lambda = 1 what those windows put into the RLS stays there (a saturated or noisy channel
        then raised false suspension alarms after it recovered). The RLS state of each module is kept
        at every window end; when a fault is newly confirmed, the modules reading that channel go
        back to their state from before its first bad window."""
        modules = self.core.modules
        if not modules:
            return
        faults = self.report.faults if self.report is not None else None
        if not faults and not self._known_faults:  # the usual case: no fault before or now
            new = ()
        else:
            faults = set(faults or ())
            new = faults - self._known_faults
            self._known_faults = faults
        if new and len(self._snapshots) >= self.sensors.limits.raise_windows:
            cols = {self._col_of[ch] for ch in new if ch in self._col_of}
            snap = self._snapshots[-int(self.sensors.limits.raise_windows)]
            for m in modules:
                if m.key in snap and cols & set(np.asarray(self.core.channel_columns(m.key)).tolist()):
                    rls_state, known = snap[m.key]
                    self._version += 1
                    m.rls.load_state_dict(rls_state)
                    m.known_acc[...] = known
                    log.info("sensor fault on %s: %s rolled back to before its first bad window",
                             ", ".join(sorted(new)), m.key)
        if self.sensors.ticks_in_window < ticks_before or new:  # a window ended: keep the state
            self._snapshots.append({m.key: (m.rls.state_dict(), m.known_acc.copy()) for m in modules})

    def _mask_faulty(self, block):
        """robustness fix: channels with a confirmed sensor fault reach the core as lost (NaN), so
        the modules reading them are gated (their estimates freeze) until the sensor recovers; the
        sensor monitor keeps seeing the real values to notice the recovery."""
        faults = self.report.faults if self.report is not None else None
        if not faults and not self._masked:  # the usual case: nothing masked before or now
            return block
        if faults == self._mask_for:
            cols, changed = self._masked, False
        else:
            self._mask_for = dict(faults or {})
            cols = sorted({self._col_of[ch] for ch in faults or () if ch in self._col_of})
            # the filters of its bogie restart when a channel is masked or comes back (the held value of
            # a faulty channel would otherwise step back to the real one through the chain)
            changed = cols != self._masked
            moved = set(cols) ^ set(self._masked)
            self._masked = cols
        if not cols and not changed:
            return block
        values = np.array(block.values, dtype=np.float64, copy=True)
        values[:, cols] = np.nan
        bogies = getattr(block, "reset_bogies", None)
        if changed:  # the bogies of the channels masked or back restart, with the block's own
            mine = [False] * self._n_bogies
            for c in moved:
                b = self._bogie_of_col[c]
                if b < 0:
                    mine = [True] * self._n_bogies
                    break
                mine[b] = True
            if block.reset:
                mine = [True] * self._n_bogies if bogies is None else [a or b for a, b in zip(bogies, mine)]
            bogies = None if all(mine) else tuple(mine)
        return type(block)(block.sample_index, values, block.valid, block.status, bool(block.reset or changed),
                           bogies)

    def due(self) -> bool:
        """True when the sample clock has passed the next diagnosis instant."""
        if self.diagnoser is None or self.sample_index < 0:
            return False
        if self._next_diag is None:
            self._next_diag = (self.sample_index // self.interval + 1) * self.interval
            return False
        return self.sample_index >= self._next_diag

    def diagnose(self, utc: Any = None) -> list:
        """Judge the latest estimates; returns AlarmEvents. Applies reset requests to the core."""
        if self.diagnoser is None:
            return []
        self._next_diag = (self.sample_index // self.interval + 1) * self.interval
        ests = self.estimates()
        events = self.diagnoser.update(ests, self.sample_index, utc=utc, sensor_report=self.report)
        for ev in events:
            req = ev.reset_request
            if req:
                for module in req.get("modules", ()) or (None,):
                    self._reset_core(req.get("bogie"), module)
        return events

    def _reset_core(self, bogie, module) -> None:
        self._version += 1
        self.core.reset(bogie=bogie, module=module)

    def invalidate(self) -> None:
        """The core was stepped or changed without :meth:`step` (benchmarks): drop the cache."""
        self._version += 1

    def estimates(self) -> list:
        """The core's estimates of its current state (cached until the state changes)."""
        c = self._cached
        if c is not None and c[0] == self._version and c[1] == self.sample_index:
            return c[2]
        ests = self.availability.apply(self.core.estimates(), self.report.faults if self.report is not None else None)
        self._cached = (self._version, self.sample_index, ests)
        return ests

    def alarms(self) -> list:
        return self.diagnoser.active_alarms() if self.diagnoser is not None else []

    def sensor_states(self) -> dict:
        return self.report.to_dict() if self.report is not None else {}

    def acknowledge(self, alarm_id: str, utc: Any = None):
        """The cab's acknowledgement; None for an unknown or already acknowledged alarm."""
        if self.diagnoser is None:
            return None
        try:
            return self.diagnoser.acknowledge(alarm_id, self.sample_index, utc)
        except (KeyError, ValueError):
            return None

    def close(self, alarm_id: str, action: str, note: str = "", utc: Any = None):
        """The depot's maintenance action; a repeated close (or an unknown alarm) is a no-op (None).
        A replacement/repair resets the modules concerned."""
        if self.diagnoser is None:
            return None
        a = self.diagnoser.book.alarms.get(alarm_id)
        if a is None or a.state == "closed":
            return None
        try:
            ev = self.diagnoser.close(alarm_id, action, note, self.sample_index, utc)
        except (KeyError, ValueError):
            return None
        req = ev.reset_request
        if req:
            for module in req.get("modules", ()) or (None,):
                self._reset_core(req.get("bogie"), module)
        return ev

    def state_dict(self) -> dict:
        d = {"core": self.core.state_dict(), "sample_index": self.sample_index}
        if self.diagnoser is not None:
            d["diagnoser"] = self.diagnoser.state_dict()
        if self.sensors is not None:
            d["sensors"] = self.sensors.state_dict()
        return d

    def load_state_dict(self, d: dict) -> None:
        self._version += 1
        self.core.load_state_dict(d["core"])
        if self.diagnoser is not None and "diagnoser" in d:
            self.diagnoser.load_state_dict(d["diagnoser"])
        if self.sensors is not None and "sensors" in d:
            self.sensors.load_state_dict(d["sensors"])
