"""A short-window estimate from a growing-memory estimate stream, and a change test on it.

With lambda = 1 a fault that starts after hours in service moves the published estimate only
slowly. With stationary excitation the information of a growing-memory least-squares estimate
grows with the data used, so the estimate over the last window is, with n the seconds of data the
estimate rests on (counted here from the first settled record; a checkpointed diagnoser keeps
counting across journeys)::

    theta_w = (theta2 n2 - theta1 n1) / (n2 - n1),      std_w = std2 sqrt(n2 / (n2 - n1))

(theta1, n1 at the start of the window of ``window_s``, theta2, n2 now). The published std is not
used as the information: the honest batch-means std grows when the residual grows, i.e. exactly
when a fault starts. ``theta_w`` rests on the window's data only, independent of ``theta1``, so the
change test is ``z = |theta_w - theta1| / sqrt(std_w^2 + std1^2)``. After ``confirm_evaluations``
consecutive z > ``z_change`` the record is replaced, for the diagnosis, by the window estimate with
its own std (name unchanged); it goes back to the growing-memory record when z < ``z_change / 2``.
An unsettled record (the core restarted or reset the estimator) restarts the count; a record that
did not change since the last call (the core did not update: frozen, gated) adds no data.
Approximate where the excitation varies a lot within a window (the weights are time, not
information).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

from ..records import ParameterEstimate
from .isolation import estimate_key, evolve


class WindowTracker:
    def __init__(self, window_s: float, z_change: float, confirm_evaluations: int, sample_rate_hz: float):
        self.window_ticks = int(round(window_s * sample_rate_hz))
        self.fs = float(sample_rate_hz)
        self.z_change = float(z_change)
        self.confirm = int(confirm_evaluations)
        self.hist: dict[str, deque] = {}  # key -> (sample, theta, std, n_s)
        self.count: dict[str, int] = {}
        self.changed: set[str] = set()
        self.last_z: dict[str, float] = {}

    def window_estimate(self, key: str) -> tuple[float, float, float, float] | None:
        """(theta_w, std_w, theta1, std1) over the last window, None until a window is full."""
        h = self.hist.get(key)
        if not h or len(h) < 2:
            return None
        s1, th1, sd1, n1 = h[0]
        s2, th2, sd2, n2 = h[-1]
        if s2 - s1 < 0.9 * self.window_ticks or not n2 - n1 > 0 or not n1 > 0:
            return None
        dn = n2 - n1
        return (th2 * n2 - th1 * n1) / dn, sd2 * math.sqrt(n2 / dn), th1, sd1

    def process(self, estimates: Sequence[ParameterEstimate]) -> list[ParameterEstimate]:
        out = []
        for e in estimates:
            key = estimate_key(e)
            ok = e.settled and math.isfinite(e.estimate) and math.isfinite(e.std) and e.std > 0
            if not ok or e.frozen:
                if not ok and not e.frozen:
                    self._forget(key)  # unsettled: restarted or not yet converged
                out.append(e)
                continue
            h = self.hist.get(key)
            if h and e.sample_index < h[-1][0]:
                self._forget(key)  # the counter went back: a different vehicle clock
                h = None
            if h is None:
                h = self.hist[key] = deque()
            if not h:
                h.append((int(e.sample_index), float(e.estimate), float(e.std), 0.0))
            elif e.sample_index > h[-1][0]:
                s0, th0, sd0, n0 = h[-1]
                moved = e.estimate != th0 or e.std != sd0
                n = n0 + ((e.sample_index - s0) / self.fs if moved else 0.0)
                h.append((int(e.sample_index), float(e.estimate), float(e.std), n))
            while len(h) >= 2 and h[1][0] <= e.sample_index - self.window_ticks:
                h.popleft()
            w = self.window_estimate(key)
            if w is None:
                out.append(e)
                continue
            th_w, sd_w, th1, sd1 = w
            z = abs(th_w - th1) / math.sqrt(sd_w**2 + sd1**2)
            self.last_z[key] = z
            if z > self.z_change:
                self.count[key] = self.count.get(key, 0) + 1
                if self.count[key] >= self.confirm:
                    self.changed.add(key)
            else:
                self.count[key] = 0
                if z < self.z_change / 2:
                    self.changed.discard(key)
            out.append(evolve(e, estimate=th_w, std=sd_w) if key in self.changed else e)
        return out

    def _forget(self, key: str) -> None:
        self.hist.pop(key, None)
        self.count.pop(key, None)
        self.changed.discard(key)

    def state_dict(self) -> dict:
        return {
            "hist": {k: [list(x) for x in v] for k, v in self.hist.items()},
            "count": dict(self.count),
            "changed": sorted(self.changed),
        }

    def load_state_dict(self, d: dict) -> None:
        self.hist = {k: deque((int(a), float(b), float(c), float(n)) for a, b, c, n in v) for k, v in d["hist"].items()}
        self.count = {k: int(v) for k, v in d["count"].items()}
        self.changed = set(d["changed"])
