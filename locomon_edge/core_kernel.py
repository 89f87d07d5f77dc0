"""The core's fused per-block kernel: channels in, RLS state updated, in one jitted call.

``MonitoringCore.step`` (channel source, plain RLS) spends its time in one call of
:func:`core_block`, which does per tick exactly what the reference pipeline of
:mod:`locomon_edge.core` does with one kernel call per stage:

    hold:        f_c = s_c if finite, else the last held value (0 before any)        (NaN hold)
    kinematics:  q = M f,  alpha = Q f                                                (kinematics.py)
    chain:       slot_k(q) = T^(2-k) Hc^2 F [q],  slot_k^(T^2 F)(alpha)               (dsp.py)
    gravity:     x_i = slot_k(i)(q)_i - (N slot_k(i)(alpha))_i  for the one slot k(i) quantity i needs
    gating:      w = valid buses & no lost channel read & settled & gap settled       (core._weights)
    regressors:  X[t, j] = theta_ref_j x_q(j),  Y = inertia x_out                      (core._run)
                 (a module with bearing compliance: A^2 / D1 of its slots, core._compliant_xy)
    RLS:         rls_update_slice per module; known-term sums r += sum w lam^after x_known x

Each stage keeps the arithmetic (operation order) of its reference kernel, so the fused path
equals the staged one to rounding (tested: tests/locomon_edge/test_core_kernel.py). The
staged path (``MonitoringCore(..., fused=False)``) is this kernel's twin; each stage's own
kernel has its plain-Python twin in its module. Filter states keep the layout of
:class:`~locomon_edge.dsp.MotionChain` (checkpoints unchanged); inside the block they are
transposed to (section, k, channel) so that the chain vectorises across channels.

Why one call: a jitted call costs about 0.1-0.3 us per array argument and the staged path made
about 25 calls and 50 numpy operations per block, ~300 us of fixed cost per block in the
daemon's 10-tick blocks.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .estimation.rls import rls_update_slice

# ctr layout (int64)
K_SINCE_RESET, K_STARTED, K_SETTLE, K_GAP, K_SHORT_GAP, K_N = 0, 1, 2, 3, 4, 8
# module table columns (int64, one row per module)
T_NP, T_NK, T_QOUT, T_RLS_OFF, T_PAR_OFF, T_KN_OFF, T_ACC_OFF, T_COL_OFF, T_COL_END = range(9)
T_N = 9


CHUNK_TICKS = 32  # ticks per pass of the products (their rows stay in L1)


def workspace_len(n_ticks: int, n_q: int, n_ang: int, n_ch: int, n_sec: int, n_gsec: int, per_tick: int) -> int:
    """Floats of the kernel's workspace for a block of ``n_ticks`` (``per_tick`` = sum over
    modules of n_params + n_known + 2)."""
    fixed = 2 * n_sec * n_q + 10 * n_q + 2 * n_gsec * n_ang + 10 * n_ang + 4 * n_q + 4 * n_ang + n_ch + 8
    chunk = CHUNK_TICKS * (n_ch + 2 * n_q + 4 * n_ang + 1)
    return fixed + chunk + n_ticks * (per_tick + n_ch)


@njit(cache=True)
def _chain_tick(n_ch, x, sos, zs, integ, hp, fo, o0, o1, o2):
    """One tick of :func:`~locomon_edge.dsp.motion_chain_block` over all channels; x (n_ch,)
    is overwritten with the band-passed u. zs (n_sec, 2, n_ch), fo (5, 2, n_ch) states."""
    gi0 = integ[0]
    gi1 = integ[1]
    ai = integ[2]
    gh0 = hp[0]
    gh1 = hp[1]
    ah = hp[2]
    for s in range(sos.shape[0]):
        b0 = sos[s, 0]
        b1 = sos[s, 1]
        b2 = sos[s, 2]
        a1 = sos[s, 4]
        a2 = sos[s, 5]
        z0 = zs[s, 0]
        z1 = zs[s, 1]
        for c in range(n_ch):
            v = x[c]
            out = b0 * v + z0[c]
            z0[c] = b1 * v - a1 * out + z1[c]
            z1[c] = b2 * v - a2 * out
            x[c] = out
    f0x = fo[0, 0]
    f0y = fo[0, 1]
    f1x = fo[1, 0]
    f1y = fo[1, 1]
    f2x = fo[2, 0]
    f2y = fo[2, 1]
    f3x = fo[3, 0]
    f3y = fo[3, 1]
    f4x = fo[4, 0]
    f4y = fo[4, 1]
    for c in range(n_ch):
        u = x[c]
        v1 = gi0 * u + gi1 * f0x[c] + ai * f0y[c]  # Tl(u)
        f0x[c] = u
        f0y[c] = v1
        d = gi0 * v1 + gi1 * f1x[c] + ai * f1y[c]  # Tl(Tl u)
        f1x[c] = v1
        f1y[c] = d
        vel = gh0 * v1 + gh1 * f2x[c] + ah * f2y[c]  # Hc(Tl u)
        f2x[c] = v1
        f2y[c] = vel
        w = gh0 * u + gh1 * f3x[c] + ah * f3y[c]  # Hc(u)
        f3x[c] = u
        f3y[c] = w
        acc = gh0 * w + gh1 * f4x[c] + ah * f4y[c]  # Hc(Hc u)
        f4x[c] = w
        f4y[c] = acc
        o0[c] = d
        o1[c] = vel
        o2[c] = acc


@njit(cache=True)
def _to_local(state, local):
    """(a, n_ch, 2) -> (a, 2, n_ch)."""
    for a in range(state.shape[0]):
        for c in range(state.shape[1]):
            local[a, 0, c] = state[a, c, 0]
            local[a, 1, c] = state[a, c, 1]


@njit(cache=True)
def _from_local(local, state):
    for a in range(state.shape[0]):
        for c in range(state.shape[1]):
            state[a, c, 0] = local[a, 0, c]
            state[a, c, 1] = local[a, 1, c]


@njit(cache=True)
def _csr_row(ptr, col, dat, r, x):
    acc = 0.0
    for j in range(ptr[r], ptr[r + 1]):
        acc += dat[j] * x[col[j]]
    return acc


@njit(cache=True)
def _csr_ticks(ptr, col, dat, xT, outT, acc, subtract, n):
    """outT[r, :n] = sum_j dat[j] xT[col[j], :n] (or outT[r, :n] -= that sum), j in row r, over
    n ticks at once (the inner loop runs along contiguous ticks and vectorises). Per element the
    sum is taken in j order from 0.0, as :func:`~locomon_edge.kinematics.csr_apply` does per
    tick, so both give the same bits."""
    for r in range(ptr.shape[0] - 1):
        for t in range(n):
            acc[t] = 0.0
        for j in range(ptr[r], ptr[r + 1]):
            d = dat[j]
            xr = xT[col[j]]
            for t in range(n):
                acc[t] += d * xr[t]
        o = outT[r]
        if subtract:
            for t in range(n):
                o[t] -= acc[t]
        else:
            for t in range(n):
                o[t] = acc[t]


@njit(cache=True)
def core_block(values, valid, reset, hold,
               m_ptr, m_col, m_dat, a_ptr, a_col, a_dat, g_ptr, g_col, g_dat, qslot,
               sos, zi, sos_state, integ, hp, fo_state, gsos, gsos_state, gfo_state,
               ctr, since_bad, gap_run, need_bus, col_idx, tab, par_q, par_scale, kn_q, inertia, lam,
               known_acc, rls_flat, cw, work, used,
               comp_mod, comp_hoff, comp_q, comp_slot, comp_c, comp_hist, comp_k):
    """One block through the whole channel pipeline, all state in place (see module docstring).

    values (n, n_ch) SI with NaN = lost; valid (n, n_bus) bool; reset: restart the filters in
    the steady state of the first held row; hold (n_ch,) last held values. M/Q/N as CSR
    (ptr, col, dat) with cols in the input's index; qslot (n_q,) the slot each quantity feeds.
    sos/zi/sos_state/integ/hp/fo_state: the main chain (MotionChain arrays), gsos/gsos_state/
    gfo_state the gravity chain (0 sections: no gravity correction). ctr (K_N,) int64 counters
    and settings; since_bad, gap_run (n_mod,) int64; need_bus (n_mod, n_bus) bool; col_idx the
    channels each module reads (tab[m, T_COL_OFF:T_COL_END]); tab (n_mod, T_N) module table;
    par_q/par_scale the modules' regressor quantities and scales, kn_q their known terms;
    inertia, lam (n_mod,); known_acc flat (sum n_k n_p); rls_flat packed RLS states at
    tab[m, T_RLS_OFF]; cw (>= 2 n) and work (:func:`workspace_len`) scratch. used (n_mod,)
    receives the ticks each RLS used. Bearing compliance (core._compliant_xy): comp_mod (n_mod,) the
    module's offset into comp_q/comp_slot/comp_c (-1: none), entries n_p column rows (second
    derivatives; slot of the column, cx) then the motor's vertical acceleration (cy); comp_hoff
    (n_mod,) offset of its (2, 2 n_p + 2) history in comp_hist; comp_k = (fs/2, fs^2). Returns 0 (or
    the first negative RLS code)."""
    n, n_ch = values.shape
    n_bus = valid.shape[1]
    n_q = qslot.shape[0]
    n_ang = a_ptr.shape[0] - 1
    n_sec = sos.shape[0]
    n_gsec = gsos.shape[0]
    gravity = n_gsec > 0 and n_ang > 0
    n_mod = tab.shape[0]
    # -- carve the workspace
    o = 0
    zs = work[o:o + n_sec * 2 * n_q].reshape((n_sec, 2, n_q))
    o += n_sec * 2 * n_q
    fo = work[o:o + 10 * n_q].reshape((5, 2, n_q))
    o += 10 * n_q
    gzs = work[o:o + n_gsec * 2 * n_ang].reshape((n_gsec, 2, n_ang))
    o += n_gsec * 2 * n_ang
    gfo = work[o:o + 10 * n_ang].reshape((5, 2, n_ang))
    o += 10 * n_ang
    xq = work[o:o + n_q]
    o += n_q
    s0 = work[o:o + n_q]
    o += n_q
    s1 = work[o:o + n_q]
    o += n_q
    s2 = work[o:o + n_q]
    o += n_q
    xa = work[o:o + n_ang]
    o += n_ang
    g0 = work[o:o + n_ang]
    o += n_ang
    g1 = work[o:o + n_ang]
    o += n_ang
    g2 = work[o:o + n_ang]
    o += n_ang
    f = work[o:o + n_ch]
    o += n_ch
    CH = CHUNK_TICKS
    fT = work[o:o + n_ch * CH].reshape((n_ch, CH))  # held channels of a chunk, transposed
    o += n_ch * CH
    qT = work[o:o + n_q * CH].reshape((n_q, CH))  # q = M f
    o += n_q * CH
    xT = work[o:o + n_q * CH].reshape((n_q, CH))  # the slot each quantity needs, gravity corrected
    o += n_q * CH
    aT = work[o:o + n_ang * CH].reshape((n_ang, CH))
    o += n_ang * CH
    gT = work[o:o + 3 * n_ang * CH].reshape((3 * n_ang, CH))  # gravity chain slots k * n_ang + a
    o += 3 * n_ang * CH
    acc = work[o:o + CH]
    o += CH
    bad = work[o:o + n * n_ch].reshape((n, n_ch))  # 1.0 where a value was lost
    o += n * n_ch
    base = o
    # -- restart: the band-pass in the steady state of the first held row (the reference _fill)
    if reset or ctr[K_STARTED] == 0:
        for c in range(n_ch):
            v = values[0, c]
            if not math.isfinite(v):
                v = hold[c]
            f[c] = v if math.isfinite(v) else 0.0
        for r in range(n_q):
            x0 = _csr_row(m_ptr, m_col, m_dat, r, f)
            for s in range(n_sec):
                sos_state[s, r, 0] = zi[s, 0] * x0
                sos_state[s, r, 1] = zi[s, 1] * x0
        fo_state[...] = 0.0
        comp_hist[...] = 0.0
        gsos_state[...] = 0.0
        gfo_state[...] = 0.0
        ctr[K_SINCE_RESET] = 0
        ctr[K_STARTED] = 1
    _to_local(sos_state, zs)
    _to_local(fo_state, fo)
    if gravity:
        _to_local(gsos_state, gzs)
        _to_local(gfo_state, gfo)
    nbad_block = 0
    o_mod = base
    for t0 in range(0, n, CH):
        m_t = min(CH, n - t0)
        # -- NaN hold
        for i in range(m_t):
            t = t0 + i
            for c in range(n_ch):
                v = values[t, c]
                if math.isfinite(v):
                    bad[t, c] = 0.0
                else:
                    bad[t, c] = 1.0
                    nbad_block += 1
                    v = hold[c]
                    if not math.isfinite(v):
                        v = 0.0
                fT[c, i] = v
                hold[c] = v
        # -- kinematics q = M f, alpha = Q f (the chunk's ticks at once)
        _csr_ticks(m_ptr, m_col, m_dat, fT, qT, acc, False, m_t)
        if gravity:
            _csr_ticks(a_ptr, a_col, a_dat, fT, aT, acc, False, m_t)
        # -- chains, tick by tick, vectorised across channels
        for i in range(m_t):
            for r in range(n_q):
                xq[r] = qT[r, i]
            _chain_tick(n_q, xq, sos, zs, integ, hp, fo, s0, s1, s2)
            for r in range(n_q):
                k = qslot[r]
                xT[r, i] = s0[r] if k == 0 else (s1[r] if k == 1 else s2[r])
            if gravity:
                for a in range(n_ang):
                    xa[a] = aT[a, i]
                _chain_tick(n_ang, xa, gsos, gzs, integ, hp, gfo, g0, g1, g2)
                for a in range(n_ang):
                    gT[a, i] = g0[a]
                    gT[n_ang + a, i] = g1[a]
                    gT[2 * n_ang + a, i] = g2[a]
        if gravity:
            # x_r -= N_r . slot_k(r)(alpha): the slot offset k * n_ang is folded into g_col
            _csr_ticks(g_ptr, g_col, g_dat, gT, xT, acc, True, m_t)
        # -- regressors of every module for the chunk
        o = o_mod
        for m in range(n_mod):
            n_p = tab[m, T_NP]
            n_k = tab[m, T_NK]
            X = work[o:o + n * n_p].reshape((n, n_p))
            o += n * n_p
            Y = work[o:o + n]
            o += 2 * n  # Y, W
            K = work[o:o + n * n_k].reshape((n, n_k))
            o += n * n_k
            p0 = tab[m, T_PAR_OFF]
            k0 = tab[m, T_KN_OFF]
            im = inertia[m]
            qo = tab[m, T_QOUT]
            cm = comp_mod[m]
            if cm < 0:
                for i in range(m_t):
                    t = t0 + i
                    for j in range(n_p):
                        X[t, j] = xT[par_q[p0 + j], i] * par_scale[p0 + j]
                    Y[t] = im * xT[qo, i]
                    for j in range(n_k):
                        K[t, j] = xT[kn_q[k0 + j], i]
            else:
                nr = 2 * n_p + 2
                h0 = comp_hist[comp_hoff[m]:comp_hoff[m] + nr]  # t-1
                h1 = comp_hist[comp_hoff[m] + nr:comp_hoff[m] + 2 * nr]  # t-2
                hd = comp_k[0]
                fs2 = comp_k[1]
                for i in range(m_t):
                    t = t0 + i
                    for j in range(n_p):
                        x0 = xT[par_q[p0 + j], i]
                        x1 = h0[j]
                        x2 = h1[j]
                        a2 = (0.25 * x0 + 0.5 * x1) + 0.25 * x2
                        b0 = xT[comp_q[cm + j], i]
                        b1 = h0[n_p + 1 + j]
                        b2 = h1[n_p + 1 + j]
                        if comp_slot[cm + j] == 0:
                            corr = (0.25 * b0 + 0.5 * b1) + 0.25 * b2
                        else:
                            corr = (b0 - b2) * hd
                        X[t, j] = (a2 + comp_c[cm + j] * corr) * par_scale[p0 + j]
                        h1[j] = x1
                        h0[j] = x0
                        h1[n_p + 1 + j] = b1
                        h0[n_p + 1 + j] = b0
                    y0 = xT[qo, i]
                    y1 = h0[n_p]
                    y2 = h1[n_p]
                    z0 = xT[comp_q[cm + n_p], i]
                    z1 = h0[nr - 1]
                    z2 = h1[nr - 1]
                    Y[t] = im * ((0.25 * y0 + 0.5 * y1) + 0.25 * y2) + comp_c[cm + n_p] * (((z0 - 2.0 * z1) + z2) * fs2)
                    h1[n_p] = y1
                    h0[n_p] = y0
                    h1[nr - 1] = z1
                    h0[nr - 1] = z0
                    for j in range(n_k):
                        K[t, j] = xT[kn_q[k0 + j], i]
    _from_local(zs, sos_state)
    _from_local(fo, fo_state)
    if gravity:
        _from_local(gzs, gsos_state)
        _from_local(gfo, gfo_state)
    # -- gating per module
    block_clean = nbad_block == 0
    if block_clean:
        for t in range(n):
            for b in range(n_bus):
                if not valid[t, b]:
                    block_clean = False
    since_reset = ctr[K_SINCE_RESET]
    settle = ctr[K_SETTLE]
    gap_ticks = ctr[K_GAP]
    short_gap = ctr[K_SHORT_GAP]
    code = 0
    o = base
    for m in range(n_mod):
        n_p = tab[m, T_NP]
        n_k = tab[m, T_NK]
        X = work[o:o + n * n_p].reshape((n, n_p))
        o += n * n_p
        Y = work[o:o + n]
        o += n
        W = work[o:o + n]
        o += n
        K = work[o:o + n * n_k].reshape((n, n_k))
        o += n * n_k
        s_ = since_bad[m]
        gap = gap_run[m]
        c0 = tab[m, T_COL_OFF]
        c1 = tab[m, T_COL_END]
        if block_clean and gap == 0:  # the common case: every tick ok, no gap to restart the count
            for t in range(n):
                s_ += 1
                W[t] = 1.0 if (since_reset + t + 1 > settle and s_ > gap_ticks) else 0.0
        for t in range(0 if not (block_clean and gap == 0) else n, n):
            ok = True
            for b in range(n_bus):
                if need_bus[m, b] and not valid[t, b]:
                    ok = False
            if ok and nbad_block > 0:
                for j in range(c0, c1):
                    if bad[t, col_idx[j]] != 0.0:
                        ok = False
                        break
            # only a gap longer than short_gap restarts the gap_settle count (core._weights)
            if ok:
                if gap > short_gap:
                    s_ = 0
                gap = 0
            else:
                gap += 1
            s_ += 1
            W[t] = 1.0 if (ok and since_reset + t + 1 > settle and s_ > gap_ticks) else 0.0
        since_bad[m] = s_
        gap_run[m] = gap
        # -- the estimator
        k_used = rls_update_slice(X, Y, W, cw, rls_flat, tab[m, T_RLS_OFF], 0)
        if k_used < 0:
            code = k_used
            used[m] = 0
            continue
        used[m] = k_used
        if n_k > 0 and k_used > 0:
            # r_k = disc r_k + sum_t x_known[t] w_t lam^(used ticks after t) X[t]  (core._run)
            lm = lam[m]
            disc = lm ** k_used if lm < 1.0 else 1.0
            a0 = tab[m, T_ACC_OFF]
            for j in range(n_k):
                for p in range(n_p):
                    known_acc[a0 + j * n_p + p] *= disc
            after = 0
            for t in range(n - 1, -1, -1):
                wt = W[t]
                if wt == 0.0:
                    continue
                fac = wt * (lm ** after) if lm < 1.0 else wt
                after += 1
                for j in range(n_k):
                    xk = K[t, j]
                    for p in range(n_p):
                        known_acc[a0 + j * n_p + p] += xk * (X[t, p] * fac)
    ctr[K_SINCE_RESET] = since_reset + n
    return code
