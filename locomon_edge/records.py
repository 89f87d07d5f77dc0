"""Plain records passed between the core's stages and out to the shell (no behaviour).

These are the contracts between estimation, diagnosis and the publishers: the shell turns
them into JSON, the diagnosis reads them, the report writer prints them.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ParameterEstimate:
    """One estimated parameter, or identifiable combination of parameters, of one module.

    ``estimate``, ``std`` and ``reference`` are SI (N/m or N s/m, per element as in Table 1).
    ``elements`` are the element ids the value concerns (one for a single element, several for
    an axle average, a damper pair or a combination).

    ``estimate`` and ``std`` are NaN when the module has no value at all (no tick has entered its
    estimator since the start or the last reset): the estimator's prior is not an estimate.
    ``reason`` says why there is no value, or why a held value is not being updated (``frozen``):
    "no data", "not settled" (the filters still settling after a start), "frozen: sensor
    A.frame_FL.z missing", ...; None for a value updated in the last block.

    ``resolvable`` is False when the value is identifiable from what the layout observes but
    rests on a body motion no sensor measures (the chain takes it as zero;
    :func:`~locomon_edge.identifiability.unobserved_dofs`), or when the data gathered so far do not
    separate it: near-dependent on other columns or weakly determined, its error gain or variance
    inflation beyond the ``estimator`` limits (:func:`~locomon_edge.identifiability.near_dependence`).
    Such a value is never ``settled`` and diagnosis does not act on it; ``resolvable_reason`` says
    which motion is missing, or how far an equation error can move the value and which combination
    is well determined instead. ``settled`` also needs the honest std within
    ``estimator.settled_std_relative`` of the reference."""

    bogie: str  # "A" | "B"
    module: str  # "vertical" | "lateral" | "yaw"
    name: str  # e.g. "Kpz1", "Csx", "Ksz_mean"
    quantity: str  # e.g. "primary_vertical_stiffness", "yaw_damping"
    elements: tuple[str, ...]
    estimate: float
    std: float
    reference: float
    unit: str  # "N/m" | "N s/m"
    identifiable: bool
    settled: bool
    sample_index: int  # unwrapped vehicle sample counter of the last update
    frozen: bool = False  # not being updated (sensor fault, gating, standstill)
    reason: str | None = None  # why estimate is NaN, or why it is frozen (see above)
    resolvable: bool = True  # False: the sensors cannot see what this value needs (never settled)
    resolvable_reason: str | None = None  # why not, e.g. "deflection needs carbody.y, not observed"
