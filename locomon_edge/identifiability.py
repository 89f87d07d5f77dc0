"""What the sensors and the geometry cannot separate, and the combinations they can.

A module's column j is a fixed linear functional of the body motions: X_j = slot_k(c_j a), with
c_j the column's row over the body DOFs (:mod:`locomon_edge.kinematics`), projected on what
the layout observes (c_j P, P the projector on the row space of the observation matrix).
Columns of one slot (displacements, or velocities) that are linearly dependent *as functionals*
are dependent for every excitation: sum_j n_j X_j = 0 for the null vectors n of

    F = [c_1 P; c_2 P; ...]^T        (n_dof x n_params, per slot)

and theta is identifiable only on the orthogonal complement of null(F) (estimability in a
linear model: w^T theta is estimable iff w is orthogonal to every null vector). Displacement
and velocity columns never cancel each other (a signal and its derivative are uncorrelated
for a stationary excitation), so the two slots are analysed apart.

Two cases the paper's modules meet:
* secondary vertical springs: with rigid frame and carbody the deflections at (+-ls, +-ds) obey
  FL - FR - RL + RR = 0: singles are not identifiable; the mean, front-rear and left-right are;
* Ksx and Ksy in the yaw module both multiply the relative yaw angle (4 ds^2 Ksx + 4 ls^2 Ksy):
  one weighted mean only.

For each group of parameters tied by null vectors the readable candidates (weighted mean,
front minus rear, left minus right) orthogonal to the null space are kept; if they do not
span the group's identifiable subspace, generic orthonormal combinations complete it.

A column can be structurally identifiable from what the layout observes and still wrong: when
its motion needs a DOF no sensor measures (the secondary lateral deflection without a carbody
lateral channel; a left-right secondary vertical contrast without carbody roll), the chain takes
that motion as zero (c P instead of c). :func:`unobserved_dofs` names those DOFs; a deflection
(displacement) column or combination that rests on one is reported ``resolvable: false``.

Online, :func:`resolution` compares the RLS covariance with the prior along a combination: a
direction the data have not yet pinned down (posterior std above half the prior's) is not
"settled" even if it is structurally identifiable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Combination:
    """w^T theta over a module's parameters (w indexed like the module's parameters)."""

    name: str
    quantity: str
    weights: np.ndarray
    members: tuple[int, ...]
    identifiable: bool


@dataclass(frozen=True)
class ModuleIdentifiability:
    identifiable: np.ndarray  # (n_params,) bool: single parameter estimable
    null_vectors: np.ndarray  # (n_null, n_params) orthonormal
    combinations: tuple[Combination, ...]


def _null_space(F: np.ndarray, rtol: float) -> np.ndarray:
    """Orthonormal basis (rows) of the null space of F (n_rows x n_cols)."""
    n = F.shape[1]
    if n == 0:
        return np.zeros((0, 0))
    _, s, vt = np.linalg.svd(F, full_matrices=True)
    smax = s[0] if s.size else 0.0
    rank = int(np.sum(s > rtol * max(smax, 1e-300)))
    return vt[rank:]


def _base_name(names) -> str:
    stripped = {n.rstrip("0123456789") for n in names}
    return stripped.pop() if len(stripped) == 1 else "_".join(names)


def _side(position: str, kind: str) -> float:
    """+1 front/left, -1 rear/right, 0 neither, for kind 'fr' or 'lr'."""
    if kind == "lr":
        return 1.0 if position.endswith("L") else (-1.0 if position.endswith("R") else 0.0)
    if position[:1] == "F":
        return 1.0
    if position[:1] == "R" and len(position) > 1:
        return -1.0
    return 0.0


def _axle_front_rear(positions) -> list[float] | None:
    slots = [int(p[0]) if p[:1].isdigit() else None for p in positions]
    if any(s is None for s in slots) or len(set(slots)) < 2:
        return None
    lo, hi = min(slots), max(slots)
    return [1.0 if s == lo else (-1.0 if s == hi else 0.0) for s in slots]


def _normalise_contrast(v: np.ndarray) -> np.ndarray:
    """Mean of the + members minus mean of the - members."""
    out = np.zeros_like(v)
    pos, neg = v > 0, v < 0
    if pos.any():
        out[pos] = 1.0 / pos.sum()
    if neg.any():
        out[neg] = -1.0 / neg.sum()
    return out


def analyse_module(columns: np.ndarray, slots, names, quantities, positions, rtol: float = 1e-8) -> ModuleIdentifiability:
    """``columns`` (n_params, n_dof): each column's functional (already projected on the observed
    DOFs); ``slots`` (n_params,) 0 displacement / 1 velocity; ``positions`` per parameter a tuple
    of bogie-local positions (one for a single element)."""
    C = np.asarray(columns, dtype=float)
    n = C.shape[0]
    slots = np.asarray(slots)
    nulls = []
    for k in np.unique(slots):
        idx = np.nonzero(slots == k)[0]
        F = C[idx].T
        # scale columns to unit norm so that mm and m/s columns weigh alike; map back afterwards
        norms = np.linalg.norm(F, axis=0)
        safe = np.where(norms > 0, norms, 1.0)
        ns = _null_space(F / safe, rtol)
        for v in ns:
            w = np.zeros(n)
            w[idx] = v / safe  # null vector in physical theta
            nulls.append(w / np.linalg.norm(w))
    N = np.array(nulls) if nulls else np.zeros((0, n))
    if N.shape[0] > 1:  # re-orthonormalise (physical scaling mixed them)
        q, _ = np.linalg.qr(N.T)
        N = q.T
    tol = 1e-6
    ident = np.array([np.all(np.abs(N[:, j]) < tol) for j in range(n)]) if N.size else np.ones(n, bool)

    # groups: parameters tied together by null vectors (connected components of the supports)
    parent = list(range(n))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for v in N:
        sup = np.nonzero(np.abs(v) > tol)[0]
        for a in sup[1:]:
            parent[find(a)] = find(sup[0])
    groups: dict[int, list[int]] = {}
    for j in range(n):
        if not ident[j]:
            groups.setdefault(find(j), []).append(j)

    combos: list[Combination] = []
    for members in groups.values():
        m = np.array(members)
        gnames = [names[j] for j in members]
        base = _base_name(gnames)
        same_q = len({quantities[j] for j in members}) == 1
        quantity = quantities[members[0]] if same_q else "+".join(dict.fromkeys(quantities[j] for j in members))
        scale = np.linalg.norm(C[m], axis=1)
        cands: list[tuple[str, np.ndarray]] = []
        if same_q:
            cands.append(("mean", np.full(len(members), 1.0 / len(members))))
        if scale.sum() > 0:
            cands.append(("mean" if same_q else "combined", scale / scale.sum()))
        single_pos = [positions[j][0] if len(positions[j]) == 1 else "" for j in members]
        if all(single_pos):
            fr = [_side(p, "fr") for p in single_pos]
            if not any(fr):
                fr = _axle_front_rear(single_pos) or fr
            if any(v > 0 for v in fr) and any(v < 0 for v in fr):
                cands.append(("front_minus_rear", _normalise_contrast(np.array(fr))))
            lr = [_side(p, "lr") for p in single_pos]
            if any(v > 0 for v in lr) and any(v < 0 for v in lr):
                cands.append(("left_minus_right", _normalise_contrast(np.array(lr))))
        Nm = N[:, m]
        kept: list[np.ndarray] = []
        for label, wl in cands:
            w = np.zeros(n)
            w[m] = wl
            ok = np.all(np.abs(Nm @ wl) < tol * max(np.linalg.norm(wl), 1e-300))
            if ok and any(c.name == f"{base}_{label}" and c.members == tuple(members) for c in combos):
                continue
            if ok:
                kept.append(wl)
                combos.append(Combination(f"{base}_{label}", quantity, w, tuple(members), True))
        # complete the identifiable subspace of the group with generic combinations
        rowspace = _null_space(Nm, 1e-10) if Nm.size else np.eye(len(members))  # orthonormal rows
        have = np.array(kept) if kept else np.zeros((0, len(members)))
        k = 0
        for v in rowspace:
            if have.shape[0] >= rowspace.shape[0]:
                break
            trial = np.vstack([have, v])
            if np.linalg.matrix_rank(trial, tol=1e-8) > have.shape[0]:
                have = trial
                k += 1
                w = np.zeros(n)
                w[m] = v / (np.sum(v) if abs(np.sum(v)) > 1e-6 else 1.0)
                combos.append(Combination(f"{base}_combination{k}", quantity, w, tuple(members), True))
    return ModuleIdentifiability(ident, N, tuple(combos))


def unobserved_dofs(functional: np.ndarray, projector: np.ndarray, dof_names, rtol: float = 1e-3) -> tuple[str, ...]:
    """The body DOFs a column's motion needs that the layout does not observe.

    ``functional`` (n_dof,) is the column's row c over the body DOFs before projection and
    ``projector`` P the projector on what the layout observes (the chain computes c P). The part
    it cannot see is u = c (I - P); when ||u|| > ``rtol`` ||c|| the column rests on motion no
    sensor measures, taken as zero, and the DOFs named are those carrying at least 5 % of u
    (largest first). Empty: the column is fully observed."""
    c = np.asarray(functional, dtype=float)
    norm = float(np.linalg.norm(c))
    if norm == 0.0:
        return ()
    u = c - c @ projector
    nu = float(np.linalg.norm(u))
    if nu <= rtol * norm:
        return ()
    order = np.argsort(-np.abs(u))
    return tuple(dof_names[i] for i in order if abs(u[i]) >= 0.05 * nu)


def resolution(P: np.ndarray, P0: np.ndarray, w: np.ndarray) -> float:
    """Posterior / prior std along w (1 = the data have told nothing, -> 0 well resolved)."""
    num = float(w @ P @ w)
    den = float(w @ P0 @ w)
    return float(np.sqrt(max(num, 0.0) / den)) if den > 0 else 1.0


@dataclass(frozen=True)
class RowResolution:
    """How well the data so far pin down one estimate row (see :func:`near_dependence`)."""

    error_gain: float  # kappa: |change of the value| / reference per unit relative equation error
    variance_inflation: float  # VIF: (u^T P u)(u^T J u) / (u^T u)^2, 1 = orthogonal to every other column
    partner: str | None  # the parameter most correlated with it a posteriori (None for a combination)
    correlation: float  # their posterior correlation (0 without a partner)
    well_determined: tuple[tuple[float, str], ...]  # (weight, parameter) of the best determined combination


def near_dependence(J: np.ndarray, J_prior: np.ndarray, P: np.ndarray, theta: np.ndarray, rows: np.ndarray,
                    names, quantities=None, wanted=None, group_correlation: float = 0.5) -> list[RowResolution]:
    """Numerical near-dependence of a module's estimate rows from its RLS state, in the
    normalised parameters theta' = theta / reference (every reference 1).

    ``J`` the information (data plus prior, symmetric), ``J_prior`` the prior's part of it,
    ``P`` = J^-1, ``theta`` theta', ``rows`` (n_rows, n) each row u with u^T theta' = value /
    reference of the row. With the data's information J_d = J - J_prior = X'^T W X' and the
    fitted output energy E = theta'^T J_d theta' (= sum w yhat^2):

        kappa(u) = sqrt(u^T P u * E)

    An error e in the module's equation (an unmodelled force, a gain error of a channel,
    anything that leaves Y - X theta != 0 systematically) moves the row by P X'^T W e, whose size
    is at most sqrt(u^T P u) ||e|| (Cauchy-Schwarz), i.e. by kappa * (||e|| / ||yhat||) of its
    reference. kappa is large when the row's column is nearly a combination of the others
    (variance inflation) or carries little of the output (a weak signal), and it does not
    grow or shrink with time for a steady excitation (P ~ 1/t, E ~ t): it measures the
    excitation's information, not how long it has been gathered.

    VIF(u) = (u^T P u)(u^T J u) / (u^T u)^2 (for a parameter, P_jj J_jj = 1 / (1 - R_j^2) of
    its column on the others). For a parameter j the partner is the parameter k with the largest
    |rho_jk| = |P_jk| / sqrt(P_jj P_kk), and the well-determined combination is the
    eigenvector of P over j and every k of the same quantity (``quantities``, per parameter;
    None: any) with |rho_jk| >= ``group_correlation`` whose posterior variance is smallest, scaled
    to weights summing to 1 (a mean; a contrast keeps its largest weight at 1). ``wanted``
    (callable (kappa, vif) -> bool, None: always) says for which rows to look for that
    combination (an eigendecomposition each)."""
    kappa, vif = row_statistics(J, J_prior, P, theta, rows)
    corr = posterior_correlation(P)
    single = single_parameter(rows)
    partner_of = best_partner(corr)
    out = []
    for r, j in enumerate(single):
        partner, rho, combo = None, 0.0, ()
        if j >= 0 and partner_of[j] >= 0:
            k = int(partner_of[j])
            partner, rho = names[k], float(corr[j, k])
            if wanted is None or wanted(float(kappa[r]), float(vif[r])):
                combo = well_determined_combination(np.asarray(P, float), corr, int(j), names, quantities, group_correlation)
        out.append(RowResolution(float(kappa[r]), float(vif[r]), partner, rho, combo))
    return out


def row_statistics(J, J_prior, P, theta, rows):
    """(kappa, VIF) per row of :func:`near_dependence`, vectorised. ``J_prior`` the prior's part of
    J, a matrix or its diagonal."""
    P = np.asarray(P, float)
    J = np.asarray(J, float)
    th = np.asarray(theta, float)
    U = np.asarray(rows, float)
    Jp = np.asarray(J_prior, float)
    prior = float(th @ Jp @ th) if Jp.ndim == 2 else float((th * Jp) @ th)
    energy = max(float(th @ J @ th) - prior, 0.0)
    uPu = np.maximum(np.einsum("ij,ij->i", U @ P, U), 0.0)
    uJu = np.maximum(np.einsum("ij,ij->i", U @ J, U), 0.0)
    uu = np.einsum("ij,ij->i", U, U)
    kappa = np.sqrt(uPu * energy)
    with np.errstate(divide="ignore", invalid="ignore"):
        vif = np.where(uu > 0, uPu * uJu / (uu * uu), np.inf)
    return kappa, vif


def posterior_correlation(P) -> np.ndarray:
    """rho_jk = P_jk / sqrt(P_jj P_kk)."""
    P = np.asarray(P, float)
    d = np.sqrt(np.maximum(np.diag(P), 1e-300))
    return P / np.outer(d, d)


def single_parameter(rows) -> np.ndarray:
    """Per row the index of its one parameter, -1 for a combination of several."""
    U = np.asarray(rows, float)
    nz = U != 0
    return np.where(nz.sum(axis=1) == 1, np.argmax(nz, axis=1), -1)


def best_partner(corr) -> np.ndarray:
    """Per parameter the other parameter most correlated with it a posteriori (-1 alone)."""
    c = np.abs(np.asarray(corr, float)).copy()
    if c.shape[0] < 2:
        return np.full(c.shape[0], -1)
    np.fill_diagonal(c, -1.0)
    return np.argmax(c, axis=1)


def well_determined_combination(P, corr, j, names, quantities, group_correlation):
    """The least-variance combination of parameter j and its correlated partners (see
    :func:`near_dependence`), as ((weight, name), ...) largest first; () without partners."""
    n = P.shape[0]
    group = [j] + [i for i in range(n) if i != j and abs(corr[j, i]) >= group_correlation
                   and (quantities is None or quantities[i] == quantities[j])]
    if len(group) < 2:
        return ()
    g = np.array(group)
    _, vecs = np.linalg.eigh(P[np.ix_(g, g)])
    v = vecs[:, 0]
    s = float(v.sum())
    v = v / s if abs(s) > 1e-3 * float(np.abs(v).max()) else v / float(v[np.argmax(np.abs(v))])
    return tuple((float(w), names[int(i)]) for w, i in sorted(zip(v, g), key=lambda t: -abs(t[0])) if abs(w) >= 0.005)


def describe_combination(combo) -> str:
    """'0.41 Ksx + 0.59 Ksy' (weights on values relative to their references)."""
    parts = []
    for i, (w, name) in enumerate(combo):
        sign = "-" if w < 0 else "+"
        parts.append(f"{'-' if w < 0 else ''}{abs(w):.2f} {name}" if i == 0 else f"{sign} {abs(w):.2f} {name}")
    return " ".join(parts)
