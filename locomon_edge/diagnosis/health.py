"""Component health: a debounced, hysteretic verdict on one judged value.

A judged value is the ratio r = estimate / reference of an ambiguity group (see isolation.py),
with its std. Rules, in order, at each evaluation:

1. sensor fault (an estimate it depends on is frozen by a sensor alarm): state ``sensor_fault``,
   the band held (no raise, no clear);
2. not identifiable: state ``not_identifiable``;
3. not settled, or std(r) > ``max_relative_std``: state ``settling`` until the first verdict; after
   a verdict the last verdict is *held* (a tracking estimator that restarts after a change test
   reports unsettled for a while: that must neither clear nor raise);
4. else the candidate band: the first configured band r is confidently beyond
   (r + k std < below, or r - k std > above), or the current band while r has not come back
   ``hysteresis`` inside it, or none (ok);
5. debounce: a new candidate is confirmed after ``raise_evaluations`` consecutive evaluations
   spanning ``raise_s`` (``clear_*`` when leaving a fault band); a latching band is left only by
   :meth:`HealthTracker.reset` (depot action).

States reported: ok, watch, fault, settling, not_identifiable, sensor_fault.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .settings import Band, Verdict

OK, WATCH, FAULT = "ok", "watch", "fault"
SETTLING, NOT_IDENTIFIABLE, SENSOR_FAULT = "settling", "not_identifiable", "sensor_fault"
STATES = (OK, WATCH, FAULT, SETTLING, NOT_IDENTIFIABLE, SENSOR_FAULT)


@dataclass(slots=True)
class Judgement:
    """The value one health tracker judges at one evaluation."""

    ratio: float
    ratio_std: float
    settled: bool = True
    identifiable: bool = True
    sensor_fault: bool = False


class HealthTracker:
    """Debounced band state of one ambiguity group. Time is the vehicle sample index."""

    def __init__(self, bands: tuple[Band, ...], verdict: Verdict, sample_rate_hz: float = 1000.0):
        self.bands = bands
        self.verdict = verdict
        self.sample_rate_hz = float(sample_rate_hz)
        self.reset()

    # -- state ---------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget everything (after a depot replacement the module restarts settling)."""
        self.state = SETTLING
        self.band: Band | None = None  # confirmed band (None = ok)
        self.has_verdict = False
        self.held = False
        self._pending: str | None = None  # name of the candidate band, "" = ok
        self._pending_count = 0
        self._pending_since = 0

    def _band(self, name: str | None) -> Band | None:
        for b in self.bands:
            if b.name == name:
                return b
        return None

    def state_dict(self) -> dict:
        return {
            "state": self.state,
            "band": self.band.name if self.band else None,
            "has_verdict": self.has_verdict,
            "held": self.held,
            "pending": self._pending,
            "pending_count": self._pending_count,
            "pending_since": self._pending_since,
        }

    def load_state_dict(self, d: dict) -> None:
        self.state = d["state"]
        self.band = self._band(d["band"])
        self.has_verdict = bool(d["has_verdict"])
        self.held = bool(d["held"])
        self._pending = d["pending"]
        self._pending_count = int(d["pending_count"])
        self._pending_since = int(d["pending_since"])

    @property
    def pending(self) -> str | None:
        """Name of the candidate band being debounced ("" = ok), None when nothing is pending."""
        return self._pending

    @property
    def pending_count(self) -> int:
        return self._pending_count

    @property
    def level(self) -> str:
        return self.band.level if self.band else OK

    # -- rules -----------------------------------------------------------------------------
    def candidate(self, ratio: float, ratio_std: float) -> Band | None:
        """Rule 4: the band r belongs in now, before debouncing."""
        v = self.verdict
        for b in self.bands:
            if b.entered(ratio, ratio_std, v.confidence_sigma):
                # a more severe band (earlier in the list) than the current one, or the current one
                if self.band is None or self.bands.index(b) <= self.bands.index(self.band):
                    return b
                break
        if self.band is not None and self.band.still_in(ratio, v.hysteresis):
            return self.band
        for b in self.bands:  # a less severe band entered after leaving the current one
            if b is not self.band and b.entered(ratio, ratio_std, v.confidence_sigma):
                return b
        return None

    def evaluate(self, j: Judgement, sample_index: int) -> str:
        """Apply rules 1-5; returns the state."""
        self.held = False
        if j.sensor_fault:
            self.state = SENSOR_FAULT
            self._pending = None
            return self.state
        if not j.identifiable:
            self.state = NOT_IDENTIFIABLE
            self._pending = None
            return self.state
        usable = (
            j.settled
            and math.isfinite(j.ratio)
            and math.isfinite(j.ratio_std)
            and j.ratio_std <= self.verdict.max_relative_std
        )
        if not usable:
            if self.has_verdict:
                self.held = True
                self.state = self.level
            else:
                self.state = SETTLING
            return self.state
        cand = self.candidate(j.ratio, j.ratio_std)
        if self.band is not None and self.band.latch and cand is not self.band:
            # latched: only a more severe band may replace it
            if cand is None or self.bands.index(cand) > self.bands.index(self.band):
                cand = self.band
        if not self.has_verdict:
            # first verdict: a fault must still be debounced, ok is immediate
            if cand is None or cand.level == WATCH:
                self._confirm(cand)
                return self.state
            self.state = SETTLING
        name = cand.name if cand else ""
        confirmed = self.band.name if self.band else ""
        if name == confirmed and self.has_verdict:
            self._pending = None
            self._pending_count = 0
            self.state = self.level
            return self.state
        if self._pending != name:
            self._pending = name
            self._pending_count = 0
            self._pending_since = int(sample_index)
        self._pending_count += 1
        leaving_fault = self.band is not None and self.band.level == FAULT and (cand is None or cand.level != FAULT)
        n, secs = (
            (self.verdict.clear_evaluations, self.verdict.clear_s)
            if leaving_fault
            else (self.verdict.raise_evaluations, self.verdict.raise_s)
        )
        elapsed_s = (int(sample_index) - self._pending_since) / self.sample_rate_hz
        if self._pending_count >= n and elapsed_s >= secs:
            self._confirm(cand)
        elif self.has_verdict:
            self.state = self.level
        return self.state

    def _confirm(self, band: Band | None) -> None:
        self.band = band
        self.has_verdict = True
        self._pending = None
        self._pending_count = 0
        self.state = self.level
