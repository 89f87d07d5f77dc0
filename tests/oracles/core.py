"""Plain numpy references for :mod:`locomon_edge.core` (imported only by tests)."""

from __future__ import annotations

import numpy as np

from locomon_edge.core.fused_kernel import (E_HI, E_LO, E_USED, KF_REF, KF_SCALE, KT_SRC, KT_SRC_DIAG,
                                            combination_stats)


def estimate_rows_py(vals, cov, P, diag, sc, d0, par_rows, comb, comb_w, mods, stats_flat, min_used, ident, rows,
                     settled):
    """numpy reference of :func:`~locomon_edge.core.fused_kernel.estimate_rows` (the per-module
    estimates path's expressions)."""
    rows[0, par_rows] = vals
    rows[1, par_rows] = np.sqrt(np.maximum((cov[diag] * sc) * sc, 0.0))
    rows[2, par_rows] = np.sqrt(np.maximum((P[diag] * sc) * sc, 0.0) / d0)
    for k in range(comb.shape[0]):
        mo, n, a, lo, hi, wo = (int(x) for x in comb[k])
        combination_stats.py_func(comb_w[wo:wo + (hi - lo) * n].reshape(hi - lo, n), cov[mo:mo + n * n].reshape(n, n),
                             P[mo:mo + n * n].reshape(n, n), sc[a:a + n], d0[a:a + n], rows[1, lo:hi], rows[2, lo:hi])
    for m in range(mods.shape[0]):
        used = bool(stats_flat[mods[m, E_USED]] >= min_used)
        for r in range(int(mods[m, E_LO]), int(mods[m, E_HI])):
            settled[r] = bool(used and ident[r] and rows[2, r] < 0.5)


def known_correct_py(theta, cov, kt, kf, G, with_cov):
    """numpy reference of :func:`~locomon_edge.core.fused_kernel.known_correct` (the per-module
    estimates path's expressions)."""
    cs = []
    for t in range(kt.shape[0]):
        src = int(kt[t, KT_SRC])
        if src < 0:
            cs.append((float(kf[t, KF_REF]), 0.0))
        else:
            s = kf[t, KF_SCALE]
            cs.append((float(theta[src] * s), float(cov[kt[t, KT_SRC_DIAG]] * s ** 2) if with_cov else 0.0))
    for t, (c, var_c) in enumerate(cs):
        v, mo, n = (int(x) for x in kt[t, :3])
        g = G[t, :n]
        theta[v:v + n] -= c * g
        if with_cov:
            cov[mo:mo + n * n] += (var_c * np.outer(g, g)).ravel()
