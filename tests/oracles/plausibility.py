"""numpy formulation of the frame-plausibility kernel :func:`locomon_edge.plausibility.plausibility_block`."""

import numpy as np

from locomon_edge.plausibility import (P_FLOOR, P_JUMP, P_MINFRAC, P_RALPHA, P_RTHR, P_TAU, P_WARMFRAC, _JUMP, _RESID,
                                       _SAT)


def plausibility_block(v, valid, reset, last, scale, seen, warmup_ticks, rng, par, fit_ptr, fit_cols, frame_ptr,
                         frame_cols, r_ptr, r_col, r_dat, r_sd, r_bogie, r_mean, counts, out_v, out_valid):
    """Same contract as :func:`locomon_edge.plausibility.plausibility_block`, vectorised over ticks
    where the kernel loops (the residual offset is sequential by nature)."""
    n, n_ch = v.shape
    n_bus = valid.shape[1]
    if reset:
        last[:] = np.nan
    d = np.abs(np.diff(np.vstack([last[None, :], v]), axis=0))
    if seen >= warmup_ticks:
        lim = par[P_JUMP] * np.maximum(scale, par[P_FLOOR])
    else:
        lim = par[P_WARMFRAC] * rng
    with np.errstate(invalid="ignore"):
        at_range = np.abs(v) >= 0.99 * rng[None, :]
    flag = np.zeros((n, n_bus), np.int64)
    for b in range(n_bus):
        cols = fit_cols[fit_ptr[b]:fit_ptr[b + 1]]
        if cols.size == 0:
            continue
        db = d[:, cols]
        known = np.isfinite(db) & np.isfinite(lim[cols])[None, :]
        big = (db > lim[cols][None, :]) & known
        nk = known.sum(axis=1)
        nv = np.isfinite(v[:, cols]).sum(axis=1)
        flag[:, b] |= np.where((nk >= 2) & (big.sum(axis=1) >= par[P_MINFRAC] * np.maximum(nk, 1)), _JUMP, 0)
        flag[:, b] |= np.where((nv >= 2) & (at_range[:, cols].sum(axis=1) >= par[P_MINFRAC] * np.maximum(nv, 1)), _SAT, 0)
    thr = par[P_RTHR]
    n_res = len(r_ptr) - 1
    if thr > 0 and n_res > 0:
        res = np.empty((n, n_res))
        for i in range(n_res):
            sl = slice(r_ptr[i], r_ptr[i + 1])
            res[:, i] = v[:, r_col[sl]] @ r_dat[sl]  # NaN where a channel is lost
        for t in range(n):
            z = np.full(n_res, -1.0)
            for i in range(n_res):
                r = res[t, i]
                if not np.isfinite(r):
                    continue
                if not np.isfinite(r_mean[i]):
                    r_mean[i] = r
                    continue
                inc = r - r_mean[i]
                z[i] = abs(inc) / r_sd[i]
                r_mean[i] += par[P_RALPHA] * float(np.clip(inc, -thr * r_sd[i], thr * r_sd[i]))
            i = int(np.argmax(z))
            if z[i] > thr:
                flag[t, r_bogie[i]] |= _RESID
    good = ~(flag != 0).any(axis=1)
    if good.any():
        with np.errstate(invalid="ignore"):
            dd = np.where(good[:, None] & np.isfinite(d), d, np.nan)
            cnt = np.isfinite(dd).sum(axis=0)
            mean = np.where(cnt > 0, np.nansum(dd, axis=0) / np.maximum(cnt, 1), np.nan)
        a = np.minimum(1.0, cnt / par[P_TAU])
        upd = cnt > 0
        fresh = upd & ~np.isfinite(scale)
        scale[fresh] = mean[fresh]
        old = upd & ~fresh
        scale[old] = (1 - a[old]) * scale[old] + a[old] * mean[old]
    out_v[...] = v
    out_valid[...] = valid
    for b in range(n_bus):
        rows = np.flatnonzero(flag[:, b])
        counts[0, b] += rows.size
        for k in range(counts.shape[0] - 1):
            counts[1 + k, b] += int(np.count_nonzero(flag[:, b] & (1 << k)))
        if rows.size:
            out_v[np.ix_(rows, frame_cols[frame_ptr[b]:frame_ptr[b + 1]])] = np.nan
            out_valid[rows, b] = False
    ok = np.isfinite(out_v[-1])
    last[ok] = out_v[-1][ok]
    return int(np.count_nonzero(flag))
