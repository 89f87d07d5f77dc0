"""Estimation: RLS kernels and estimators.

:class:`RecursiveLeastSquares` (information-form RLS with gating, forgetting, honest std and
optional bias compensation) and :class:`TrackingRLS` (a long-memory estimate that follows a
change starting after hours in service, via a parallel short-memory estimate and a change test).
"""

from .rls import RecursiveLeastSquares
from .tracking import TrackingRLS

__all__ = ["RecursiveLeastSquares", "TrackingRLS"]
