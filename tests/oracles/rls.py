"""Plain-Python references for :mod:`locomon_edge.estimation` (imported only by tests)."""

from __future__ import annotations

import numpy as np

from locomon_edge.estimation.rls_kernels import C_BATCH, C_BC, C_BCRATIO, C_DECAY, C_LAM, C_REG


def rls_update_block_py(X, Y, w, cfg, prior_info, prior_b, sigma_xx, sigma_xy, st):
    """Plain-Python reference of :func:`~locomon_edge.estimation.rls_kernels.rls_update_block`: the
    recursion of its docstring tick by tick, with numpy solves.

    ``st`` is a dict with J (full symmetric), G (discounted data of the current batch),
    b, theta, theta_ref, g, omega and the scalars of the stats vector by name."""
    lam, reg, batch, decay = cfg[C_LAM], cfg[C_REG] != 0, cfg[C_BATCH], cfg[C_DECAY]
    use_bc, ratio = cfg[C_BC] != 0, cfg[C_BCRATIO]
    j0 = np.diag(prior_info)
    used = 0

    def solve():
        jm = st["J"]
        plain = np.linalg.solve(jm, st["b"])
        alpha = 0.0
        if use_bc:
            def pivots(a):
                dd = 1 / np.sqrt(np.diag(jm))
                m = (jm - a * st["SW"] * sigma_xx) * np.outer(dd, dd)
                piv = np.empty(len(m))
                for i in range(len(m)):  # Schur complements = Cholesky pivots (squared diag)
                    piv[i] = np.linalg.det(m[: i + 1, : i + 1]) / (np.linalg.det(m[:i, :i]) if i else 1.0)
                return piv
            p_plain = pivots(0.0)
            if np.all(pivots(1.0) >= ratio * p_plain):
                alpha = 1.0
            else:
                lo, hi = 0.0, 1.0
                for _ in range(20):
                    mid = 0.5 * (lo + hi)
                    if np.all(pivots(mid) >= ratio * p_plain):
                        lo = mid
                    else:
                        hi = mid
                alpha = lo
        st["ALPHA"] = alpha
        if alpha == 0.0:
            return plain
        sh = alpha * st["SW"]
        return np.linalg.solve(jm - sh * sigma_xx, st["b"] - sh * sigma_xy)

    for i in range(X.shape[0]):
        wi = float(w[i])
        if wi <= 0:
            continue
        used += 1
        x, y = X[i].astype(float), float(Y[i])
        e = y - x @ st["theta_ref"]
        st["J"] = lam * st["J"] + (1 - lam) * j0 * reg + wi * np.outer(x, x)
        st["b"] = lam * st["b"] + (1 - lam) * prior_b * reg + wi * x * y
        st["G"] = lam * st["G"] + wi * np.outer(x, x)
        if not reg:
            st["PRIOR_W"] *= lam
        st["SW"] = lam * st["SW"] + wi
        st["g"] = st["g"] + wi * e * x
        st["B_E2"] += wi * e * e
        st["B_W"] += wi
        st["FILL"] += 1
        if st["FILL"] >= batch:
            th = solve()
            d = th - st["theta_ref"]
            s = st["g"] - st["G"] @ d
            if st["ALPHA"] != 0:
                s = s + st["ALPHA"] * st["B_W"] * (sigma_xx @ th - sigma_xy)
            e2 = st["B_E2"] - 2 * d @ st["g"] + d @ st["G"] @ d
            st["omega"] = decay * st["omega"] + np.outer(s, s)
            st["OM_NORM"] = decay * st["OM_NORM"] + 1
            st["E2_ACC"] = decay * st["E2_ACC"] + max(e2, 0.0)
            st["W_ACC"] = decay * st["W_ACC"] + st["B_W"]
            st["W2"] = lam ** (2 * batch) * st["W2"] + 1
            st["N_BATCHES"] += 1
            st["theta_ref"] = th
            st["g"] = np.zeros_like(st["g"])
            st["G"] = np.zeros_like(st["G"])
            st["B_E2"] = st["B_W"] = st["FILL"] = 0.0
    if used:
        st["theta"] = solve()
    st["N_USED"] += used
    return used
