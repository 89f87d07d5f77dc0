"""An estimator that follows a change starting after hours in service (:class:`TrackingRLS`):
a long-memory :class:`~locomon_edge.estimation.rls.RecursiveLeastSquares`, a short-memory one
beside it and a change test between the two."""

from __future__ import annotations

import numpy as np

from .rls import RecursiveLeastSquares, _vector


class TrackingRLS:
    """Long-memory RLS that follows a change starting after hours in service.

    Two estimators see the same ticks: ``long`` (forgetting factor ``long_forgetting_factor``,
    default 1: growing memory, the published estimate) and ``short`` (exponential window of
    ``short_memory_s``: lambda = 1 - 1/(short_memory_s * fs_hz)). Every ``check_interval_s``
    the change test compares them parameter by parameter:

        z_i = |theta_short_i - theta_long_i| / sqrt(var_short_i + var_long_i)

    with the honest (batch-means) variances. A parameter counts as changed when z_i >
    ``z_threshold`` *and* the difference exceeds ``min_change[i]`` (absolute, e.g. 10 % of the
    reference: keeps a perfectly resolved but irrelevant drift from restarting the estimate).
    When some parameter stays changed for ``confirm_s`` (consecutive checks) the long estimator
    is *restarted*: its information goes back to the prior, re-centred on the short estimate,
    so that from then on it averages post-change data only; it then converges again at the
    speed of a fresh start (see the test: a step at t0 is detected within a few short
    memories and the long estimate is back within 5 % of the new value some tens of seconds
    later). After a restart the test is held off for ``holdoff_s``. The short estimator keeps
    running throughout.

    Contract: ``update(X, Y, weight=None) -> bool`` (True when a restart happened in this call);
    ``theta`` / ``std()`` / ``covariance()`` / ``P`` / ``n_updates`` are the long estimate's,
    as are ``forgetting_factor``, ``p0``, ``n_batches``, ``n_nonfinite``, ``n_unresolved``,
    ``compensation_factor``, ``sigma_xx``, ``sigma_xy``, ``std_white()`` and ``residual_variance()``
    (so it stands in for a RecursiveLeastSquares);
    ``theta_short``, ``std_short()``;
    ``z`` the last test statistic per parameter; ``n_restarts``; ``restart_ticks``: for each
    restart, the number of used ticks since reset (counted by the short estimator, which is
    never restarted) at which it happened.
    """

    def __init__(
        self,
        n_params: int,
        fs_hz: float,
        short_memory_s: float = 10.0,
        theta0=None,
        p0=1e6,
        names=None,
        *,
        long_forgetting_factor: float = 1.0,
        z_threshold: float = 5.0,
        confirm_s: float = 2.0,
        check_interval_s: float = 0.5,
        holdoff_s: float | None = None,
        min_change=0.0,
        batch_ticks: int | None = None,
        **rls_kwargs,
    ):
        if not fs_hz > 0:
            raise ValueError(f"fs_hz must be > 0 (got {fs_hz!r})")
        if not short_memory_s * fs_hz > 1.0:
            raise ValueError(f"short_memory_s must exceed one tick (got {short_memory_s!r})")
        if not z_threshold > 0:
            raise ValueError(f"z_threshold must be > 0 (got {z_threshold!r})")
        self.n_params = int(n_params)
        self.fs_hz = float(fs_hz)
        self.short_memory_s = float(short_memory_s)
        self.z_threshold = float(z_threshold)
        self.confirm_ticks = int(round(confirm_s * fs_hz))
        self.check_ticks = max(1, int(round(check_interval_s * fs_hz)))
        self.holdoff_ticks = int(round((2.0 * short_memory_s if holdoff_s is None else holdoff_s) * fs_hz))
        self.min_change = _vector(min_change, self.n_params, "min_change")
        if batch_ticks is None:  # several batches per short memory, so its std is honest
            batch_ticks = max(50, int(round(short_memory_s * fs_hz / 10.0)))
        lam_short = 1.0 - 1.0 / (short_memory_s * fs_hz)
        common = dict(theta0=theta0, p0=p0, names=names, batch_ticks=batch_ticks, **rls_kwargs)
        self.long = RecursiveLeastSquares(self.n_params, long_forgetting_factor, **common)
        self.short = RecursiveLeastSquares(self.n_params, lam_short, **common)
        self.names = self.long.names
        self.z = np.zeros(self.n_params)
        self.n_restarts = 0
        self.restart_ticks: list[int] = []
        self._since_check = 0
        self._exceed_ticks = 0
        self._since_restart = 0

    # -- estimates -------------------------------------------------------------------------
    @property
    def theta(self) -> np.ndarray:
        return self.long.theta

    @property
    def P(self) -> np.ndarray:
        return self.long.P

    def std(self) -> np.ndarray:
        return self.long.std()

    @property
    def theta_short(self) -> np.ndarray:
        return self.short.theta

    def std_short(self) -> np.ndarray:
        return self.short.std()

    @property
    def n_updates(self) -> int:
        """Ticks in the current (long) estimate: restarts from 0 at a restart."""
        return self.long.n_updates

    @property
    def n_updates_total(self) -> int:
        """Used ticks since reset (the short estimator is never restarted)."""
        return self.short.n_updates

    def covariance(self) -> np.ndarray:
        return self.long.covariance()

    @property
    def bias_compensation(self) -> bool:
        return self.long.bias_compensation

    @bias_compensation.setter
    def bias_compensation(self, on: bool) -> None:
        self.long.bias_compensation = on
        self.short.bias_compensation = on

    def set_noise_covariance(self, sigma_xx, sigma_xy=None) -> None:
        self.long.set_noise_covariance(sigma_xx, sigma_xy)
        self.short.set_noise_covariance(sigma_xx, sigma_xy)

    # the rest of RecursiveLeastSquares' read side, as the long estimator's (a drop-in for it)
    @property
    def forgetting_factor(self) -> float:
        return self.long.forgetting_factor

    @property
    def p0(self) -> np.ndarray:
        return self.long.p0

    @property
    def n_batches(self) -> int:
        return self.long.n_batches

    @property
    def n_nonfinite(self) -> int:
        return self.long.n_nonfinite

    @property
    def n_unresolved(self) -> int:
        return self.long.n_unresolved

    @property
    def compensation_factor(self) -> float:
        return self.long.compensation_factor

    @property
    def sigma_xx(self) -> np.ndarray:
        return self.long.sigma_xx

    @property
    def sigma_xy(self) -> np.ndarray:
        return self.long.sigma_xy

    def std_white(self) -> np.ndarray:
        return self.long.std_white()

    def residual_variance(self) -> float:
        return self.long.residual_variance()

    # -- update ----------------------------------------------------------------------------
    def update(self, X, Y, weight=None) -> bool:
        """Feed both estimators; run the change test every check interval. Returns True when
        the long estimator was restarted in this call."""
        k = self.short.update(X, Y, weight)
        self.long.update(X, Y, weight)
        self._since_check += k
        self._since_restart += k
        if self._since_check < self.check_ticks:
            return False
        elapsed = self._since_check
        self._since_check = 0
        ready = self.short.n_batches >= 3 and self.long.n_batches >= 3 and self._since_restart >= self.holdoff_ticks
        if not ready:
            self._exceed_ticks = 0
            return False
        d = self.short.theta - self.long.theta
        var = np.diag(self.short.covariance()) + np.diag(self.long.covariance())
        self.z = np.abs(d) / np.sqrt(np.maximum(var, 1e-300))
        changed = (self.z > self.z_threshold) & (np.abs(d) > self.min_change)
        self._exceed_ticks = self._exceed_ticks + elapsed if changed.any() else 0
        if self._exceed_ticks >= self.confirm_ticks:
            self.restart()
            return True
        return False

    def restart(self) -> None:
        """Restart the long estimator from the prior re-centred on the short estimate."""
        self.long.reset(theta0=np.array(self.short.theta))
        self.n_restarts += 1
        self.restart_ticks.append(self.short.n_updates)  # = n_updates_total
        self._exceed_ticks = 0
        self._since_restart = 0

    def reset(self) -> None:
        self.long.reset()
        self.short.reset()
        self.z[...] = 0.0
        self._since_check = self._exceed_ticks = self._since_restart = 0

    # -- checkpoints -----------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "long": self.long.state_dict(),
            "short": self.short.state_dict(),
            "z": self.z.copy(),
            "n_restarts": self.n_restarts,
            "restart_ticks": list(self.restart_ticks),
            "counters": [self._since_check, self._exceed_ticks, self._since_restart],
        }

    def load_state_dict(self, d: dict) -> None:
        self.long.load_state_dict(d["long"])
        self.short.load_state_dict(d["short"])
        self.z[...] = np.asarray(d["z"], dtype=np.float64)
        self.n_restarts = int(d["n_restarts"])
        self.restart_ticks = [int(t) for t in d["restart_ticks"]]
        self._since_check, self._exceed_ticks, self._since_restart = (int(c) for c in d["counters"])
