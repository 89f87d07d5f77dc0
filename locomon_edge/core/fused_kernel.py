"""The core's fused per-block kernel: channels in, RLS state updated, in one jitted call.

``MonitoringCore.step`` (channel source, plain RLS) spends its time in one call of
:func:`core_block`, which does per tick exactly what the reference pipeline of
:mod:`locomon_edge.core.monitor` does with one kernel call per stage:

    hold:        f_c = s_c if finite, else the last held value (0 before any)        (NaN hold)
    chain:       slot_k(f_c) = T^(2-k) Hc^2 F [f_c] of every used channel c          (dsp.py)
    kinematics:  x_i = M_i slot_k(i)(f)  for the one slot k(i) quantity i needs      (kinematics.py)
    gravity:     x_i -= (N slot_k(i)^(T^2 F)(alpha))_i,  alpha = Q f
    gating:      w = valid buses & no lost channel read & settled & gap settled       (core._weights)
    regressors:  X[t, j] = theta_ref_j x_q(j),  Y = inertia x_out                      (core._run)
                 (a module with bearing compliance: A^2 / D1 of its slots, core._compliant_xy)
    RLS:         rls_update_slice per module; known-term sums r += sum w lam^after x_known x

The chain is linear and time-invariant, so it runs on the channels and the kinematics after it
(:class:`~locomon_edge.kinematics.MotionFrontEnd`: fewer channels than quantities). Each stage
keeps the arithmetic (operation order) of its reference kernel, so the fused path equals the
staged one to rounding (tested: tests/locomon_edge/test_core_kernel.py). The staged path
(``MonitoringCore(..., fused=False)``) is this kernel's twin; each stage's own kernel has its
plain-Python reference (``tests/oracles/``). Filter states keep the layout of
:class:`~locomon_edge.dsp.MotionChain`; inside the block they are transposed to (section, k,
channel) and (value, channel) so that the chain (:func:`~locomon_edge.dsp.chain_tick`) vectorises
across channels.

Why one call: a jitted call costs about 0.1-0.3 us per array argument and the staged path made
about 25 calls and 50 numpy operations per block, ~300 us of fixed cost per block in the
daemon's 10-tick blocks.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .._packing import L_COLS, L_OFF, L_ROWS
from .._packing import mat as _mat
from .._packing import vec as _vec
from ..dsp import chain_tick, fo_from_local, fo_to_local, states_from_local, states_to_local
from ..estimation.rls_kernels import rls_update_slice

# ctr layout (int64)
K_SINCE_RESET, K_STARTED, K_SETTLE, K_GAP, K_SHORT_GAP, K_N = 0, 1, 2, 3, 4, 8
# module table columns (int64, one row per module)
T_NP, T_NK, T_QOUT, T_RLS_OFF, T_PAR_OFF, T_KN_OFF, T_ACC_OFF, T_COL_OFF, T_COL_END = range(9)
T_N = 9



# ----------------------------------------------------------------------------------------
# The kernel's arrays, packed
#
# The tables and counters :class:`~locomon_edge.core.fused.FusedStep` owns live in two flat
# buffers, ``ibuf`` (int64) and ``fbuf`` (float64). The layout table ``lay`` (int64, one row per
# field, rows F_*) says where each field is: ``lay[f, L_OFF]`` its offset in its buffer,
# ``lay[f, L_ROWS]`` and ``lay[f, L_COLS]`` its shape (L_COLS 1 for a vector). The kernel carves
# the fields as views (:func:`_vec`, :func:`_mat`, inlined, so that carving costs no call); the
# Python side holds numpy views of the same memory, carved by the same code. The state the core
# and its chains own (held values, filter states, RLS states, known-term sums, compliance
# histories) stays in their own arrays: the checkpoint reads and writes them there. So the kernel
# takes 15 arrays: numba's dispatcher unboxes every array argument on each call.

I64, F64 = range(2)  # the buffers by dtype
DTYPES = (np.int64, np.float64)

# rows of the layout table: ibuf (tables, then counters), then fbuf
(F_USED_CH, F_M_PTR, F_M_COL, F_A_PTR, F_A_COL, F_G_PTR, F_G_COL, F_NEED_BUS, F_COL_IDX, F_TAB, F_PAR_Q,
 F_KN_Q, F_COMP_MOD, F_COMP_HOFF, F_COMP_Q, F_COMP_SLOT, F_CTR, F_SINCE_BAD, F_GAP_RUN, F_USED,
 F_SINCE_RESTART,
 F_M_DAT, F_A_DAT, F_G_DAT, F_SOS, F_ZI, F_INTEG, F_HP, F_GSOS, F_PAR_SCALE, F_INERTIA, F_LAM, F_COMP_C,
 F_COMP_K) = range(34)
N_FIELDS = 34
FIELD_KIND = (I64,) * 21 + (F64,) * 13  # the buffer of each row
FIELD_NDIM = tuple(2 if f in (F_NEED_BUS, F_TAB, F_SOS, F_ZI, F_GSOS) else 1 for f in range(N_FIELDS))


def pack(fields: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ibuf, fbuf, lay) holding ``fields`` (row -> array of its row's dtype and number of
    dimensions, every row once), laid out one after the other in their buffers."""
    assert sorted(fields) == list(range(N_FIELDS)), "pack: every layout row once"
    lay = np.zeros((N_FIELDS, 3), np.int64)
    size = [0, 0]
    for f in range(N_FIELDS):
        a = np.asarray(fields[f])
        assert a.ndim == FIELD_NDIM[f], f"pack: layout row {f} has {a.ndim} dimensions"
        r, c = (a.shape[0], 1) if a.ndim == 1 else a.shape
        k = FIELD_KIND[f]
        lay[f, L_OFF], lay[f, L_ROWS], lay[f, L_COLS] = size[k], r, c
        size[k] += r * c
    bufs = tuple(np.zeros(size[k], DTYPES[k]) for k in range(2))
    for f in range(N_FIELDS):
        o, n = lay[f, L_OFF], lay[f, L_ROWS] * lay[f, L_COLS]
        bufs[FIELD_KIND[f]][o:o + n] = np.asarray(fields[f]).reshape(-1)
    return bufs[I64], bufs[F64], lay


def view(ibuf: np.ndarray, fbuf: np.ndarray, lay: np.ndarray, f: int) -> np.ndarray:
    """Field ``f`` as a numpy view of its buffer, carved by the kernel's own code."""
    buf = ibuf if FIELD_KIND[f] == I64 else fbuf
    return (_vec if FIELD_NDIM[f] == 1 else _mat).py_func(buf, lay, f)


def _check_layout() -> None:
    """The rows, their buffers and the carving agree: on fields of distinct sizes, each view is
    its own field's values, dtype and shape at its offset."""
    rng = np.random.default_rng(0)
    fields = {}
    for f in range(N_FIELDS):
        shape = (f + 1,) if FIELD_NDIM[f] == 1 else (f + 1, 3)
        fields[f] = rng.integers(0, 1000, shape).astype(DTYPES[FIELD_KIND[f]])
    ibuf, fbuf, lay = pack(fields)
    for f in range(N_FIELDS):
        v = view(ibuf, fbuf, lay, f)
        buf = ibuf if FIELD_KIND[f] == I64 else fbuf
        offset = (v.__array_interface__["data"][0] - buf.__array_interface__["data"][0]) // buf.itemsize
        assert v.dtype == fields[f].dtype and np.array_equal(v, fields[f]) and offset == lay[f, L_OFF], \
            f"layout row {f}"


_check_layout()

CHUNK_TICKS = 16  # ticks per pass of the products (measured: 16 ~1.5x faster than 32 or 12 on this core)


def workspace_len(n_ticks: int, n_q: int, n_ang: int, n_ch: int, n_sec: int, n_gsec: int, per_tick: int,
                  n_used: int) -> int:
    """Floats of the kernel's workspace for a block of ``n_ticks`` (``per_tick`` = sum over
    modules of n_params + n_known + 2; ``n_used`` channels through the chain; 2 n_ticks of
    them the estimators' scratch)."""
    fixed = 2 * n_sec * n_used + 6 * n_used + 2 * n_gsec * n_ang + 6 * n_ang + n_used + n_ang + n_ch
    chunk = CHUNK_TICKS * (3 * n_used + n_q + 3 * n_ang + 1)
    return fixed + chunk + n_ticks * (per_tick + n_ch + 3)


@njit(cache=True)
def _carve1(work, o, a):
    """work[o:o + a] and the offset after it (the kernel's workspace, carved in order)."""
    return work[o:o + a], o + a


@njit(cache=True)
def _carve2(work, o, a, b):
    return work[o:o + a * b].reshape((a, b)), o + a * b


@njit(cache=True)
def _carve3(work, o, a, b, c):
    return work[o:o + a * b * c].reshape((a, b, c)), o + a * b * c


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
def known_accumulate(K, X, W, lam, k_used, acc):
    """Known-term sums of one module over a block, in place (the staged path calls it too):

        for each used tick t in order:   r_j <- lam r_j + K[t, j] (X[t] W_t)

    K (n, n_k) the known terms' regressors, X (n, n_p) the module's regressors, W (n,) weights
    (0: not used; such a tick is skipped, no discount either, as in the RLS), acc (n_k, n_p) the
    sums r. Tick by tick in tick order, so the sums after a stream do not depend on how it was
    cut into blocks. ``k_used`` (the ticks the RLS used) is kept for the callers' signature."""
    n, n_k = K.shape
    n_p = X.shape[1]
    for t in range(n):
        wt = W[t]
        if wt == 0.0:
            continue
        for j in range(n_k):
            xk = K[t, j]
            if lam < 1.0:
                for p in range(n_p):
                    acc[j, p] = lam * acc[j, p] + xk * (X[t, p] * wt)
            else:
                for p in range(n_p):
                    acc[j, p] += xk * (X[t, p] * wt)


@njit(cache=True)
def core_block(values, valid, reset, hold, sos_state, fo_state, gsos_state, gfo_state, known_acc, rls_flat,
               comp_hist, ibuf, fbuf, lay, work):
    """One block through the whole channel pipeline, all state in place (see module docstring).

    values (n, n_ch) SI with NaN = lost; valid (n, n_bus) bool; reset: restart the filters in
    the steady state of the first held row; hold (n_ch,) last held values; sos_state/fo_state
    the main chain's states (MotionChain arrays, one channel per used channel), gsos_state/
    gfo_state the gravity chain's; known_acc flat (sum n_k n_p) known-term sums; rls_flat packed
    RLS states at tab[m, T_RLS_OFF]; comp_hist the bearing-compliance histories; work scratch
    (:func:`workspace_len`). ibuf/fbuf/lay the packed tables and counters, fields (rows F_*):

    used_ch (n_used,) the channels through the chain. M as CSR (m_ptr, m_col, m_dat) over the
    chain's stacked slots (col = k(row) n_used + used channel number: each quantity's one slot
    folded in), Q (a_*) over the channels, N (g_*) over the gravity chain's stacked slots (col =
    k(row) n_ang + angle). sos/zi/integ/hp: the main chain's design, gsos the gravity chain's (0
    sections: no gravity correction). ctr (K_N,) counters and settings; since_bad, gap_run
    (n_mod,); need_bus (n_mod, n_bus) 1 where the module needs the bus; col_idx the channels each
    module reads (tab[m, T_COL_OFF:T_COL_END]); tab (n_mod, T_N) module table; par_q/par_scale
    the modules' regressor quantities and scales, kn_q their known terms; inertia, lam (n_mod,).
    used (n_mod,) receives the ticks each RLS used; since_restart (n_mod,) the ticks since each
    module's filters last restarted (this kernel's restart, or its bogie's own:
    :meth:`~locomon_edge.core.fused.FusedStep.restart_bogies`), its settling gate. Bearing compliance (core._compliant_xy):
    comp_mod (n_mod,) the module's offset into comp_q/comp_slot/comp_c (-1: none), entries n_p
    column rows (second derivatives; slot of the column, cx) then the motor's vertical
    acceleration (cy); comp_hoff (n_mod,) offset of its (2, 2 n_p + 2) history in comp_hist;
    comp_k = (fs/2, fs^2). Returns 0 (or the first negative RLS code)."""
    used_ch = _vec(ibuf, lay, F_USED_CH)
    m_ptr = _vec(ibuf, lay, F_M_PTR)
    m_col = _vec(ibuf, lay, F_M_COL)
    a_ptr = _vec(ibuf, lay, F_A_PTR)
    a_col = _vec(ibuf, lay, F_A_COL)
    g_ptr = _vec(ibuf, lay, F_G_PTR)
    g_col = _vec(ibuf, lay, F_G_COL)
    need_bus = _mat(ibuf, lay, F_NEED_BUS)
    col_idx = _vec(ibuf, lay, F_COL_IDX)
    tab = _mat(ibuf, lay, F_TAB)
    par_q = _vec(ibuf, lay, F_PAR_Q)
    kn_q = _vec(ibuf, lay, F_KN_Q)
    comp_mod = _vec(ibuf, lay, F_COMP_MOD)
    comp_hoff = _vec(ibuf, lay, F_COMP_HOFF)
    comp_q = _vec(ibuf, lay, F_COMP_Q)
    comp_slot = _vec(ibuf, lay, F_COMP_SLOT)
    ctr = _vec(ibuf, lay, F_CTR)
    since_bad = _vec(ibuf, lay, F_SINCE_BAD)
    gap_run = _vec(ibuf, lay, F_GAP_RUN)
    used = _vec(ibuf, lay, F_USED)
    since_restart = _vec(ibuf, lay, F_SINCE_RESTART)
    m_dat = _vec(fbuf, lay, F_M_DAT)
    a_dat = _vec(fbuf, lay, F_A_DAT)
    g_dat = _vec(fbuf, lay, F_G_DAT)
    sos = _mat(fbuf, lay, F_SOS)
    zi = _mat(fbuf, lay, F_ZI)
    integ = _vec(fbuf, lay, F_INTEG)
    hp = _vec(fbuf, lay, F_HP)
    gsos = _mat(fbuf, lay, F_GSOS)
    par_scale = _vec(fbuf, lay, F_PAR_SCALE)
    inertia = _vec(fbuf, lay, F_INERTIA)
    lam = _vec(fbuf, lay, F_LAM)
    comp_c = _vec(fbuf, lay, F_COMP_C)
    comp_k = _vec(fbuf, lay, F_COMP_K)
    n, n_ch = values.shape
    n_bus = valid.shape[1]
    n_u = used_ch.shape[0]
    n_q = m_ptr.shape[0] - 1
    n_ang = a_ptr.shape[0] - 1
    n_sec = sos.shape[0]
    n_gsec = gsos.shape[0]
    gravity = n_gsec > 0 and n_ang > 0
    n_mod = tab.shape[0]
    CH = CHUNK_TICKS
    # -- carve the workspace
    cw, o = _carve1(work, 0, 2 * n)  # the estimators' scratch
    zs, o = _carve3(work, o, n_sec, 2, n_u)  # chain states, tick-local layout
    fo, o = _carve2(work, o, 6, n_u)
    gzs, o = _carve3(work, o, n_gsec, 2, n_ang)
    gfo, o = _carve2(work, o, 6, n_ang)
    xc, o = _carve1(work, o, n_u)  # a tick's used channels
    xa, o = _carve1(work, o, n_ang)
    f, o = _carve1(work, o, n_ch)  # a tick's held channels
    cT, o = _carve2(work, o, 3 * n_u, CH)  # the chain's slots of a chunk, transposed: k * n_u + c
    cT0, cT1, cT2 = cT[:n_u], cT[n_u:2 * n_u], cT[2 * n_u:]
    xT, o = _carve2(work, o, n_q, CH)  # the slot each quantity needs, gravity corrected
    gT, o = _carve2(work, o, 3 * n_ang, CH)  # gravity chain slots k * n_ang + a
    gT0, gT1, gT2 = gT[:n_ang], gT[n_ang:2 * n_ang], gT[2 * n_ang:]
    acc, o = _carve1(work, o, CH)
    bad, o = _carve2(work, o, n, n_ch)  # 1.0 where a value was lost (rows of ticks with tbad only)
    tbad, o = _carve1(work, o, n)  # 1.0: the tick lost a value
    base = o
    # -- restart: the band-pass in the steady state of the first held row (the reference _fill)
    if reset or ctr[K_STARTED] == 0:
        for c in range(n_ch):
            v = values[0, c]
            if not math.isfinite(v):
                v = hold[c]
            f[c] = v if math.isfinite(v) else 0.0
        for u in range(n_u):
            x0 = f[used_ch[u]]
            for s in range(n_sec):
                sos_state[s, u, 0] = zi[s, 0] * x0
                sos_state[s, u, 1] = zi[s, 1] * x0
        fo_state[...] = 0.0
        comp_hist[...] = 0.0
        gsos_state[...] = 0.0
        gfo_state[...] = 0.0
        ctr[K_SINCE_RESET] = 0
        ctr[K_STARTED] = 1
        for m in range(tab.shape[0]):
            since_restart[m] = 0
    states_to_local(sos_state, zs)
    fo_to_local(fo_state, fo)
    if gravity:
        states_to_local(gsos_state, gzs)
        fo_to_local(gfo_state, gfo)
    nbad_block = 0
    for c in range(n_ch):
        f[c] = hold[c]  # f: the held row, carried from tick to tick (hold written back at the end)
    o_mod = base
    for t0 in range(0, n, CH):
        m_t = min(CH, n - t0)
        for i in range(m_t):
            t = t0 + i
            # -- NaN hold
            nb = 0
            for c in range(n_ch):
                v = values[t, c]
                if math.isfinite(v):
                    f[c] = v
                else:
                    nb += 1
                    if not math.isfinite(f[c]):
                        f[c] = 0.0
            tbad[t] = 1.0 if nb > 0 else 0.0
            if nb > 0:  # rare: which channels
                nbad_block += nb
                for c in range(n_ch):
                    bad[t, c] = 0.0 if math.isfinite(values[t, c]) else 1.0
            # -- the chain on the used channels, vectorised across channels
            for u in range(n_u):
                xc[u] = f[used_ch[u]]
            chain_tick(n_u, xc, sos, zs, integ, hp, fo, cT0, cT1, cT2, i)
            if gravity:  # alpha = Q f through the gravity chain
                for a in range(n_ang):
                    xa[a] = _csr_row(a_ptr, a_col, a_dat, a, f)
                chain_tick(n_ang, xa, gsos, gzs, integ, hp, gfo, gT0, gT1, gT2, i)
        # -- kinematics x = M slot(f) (the chunk's ticks at once; the slot folded into m_col)
        _csr_ticks(m_ptr, m_col, m_dat, cT, xT, acc, False, m_t)
        if gravity:
            # x_r -= N_r . slot_k(r)(alpha): the slot offset k * n_ang is folded into g_col
            _csr_ticks(g_ptr, g_col, g_dat, gT, xT, acc, True, m_t)
        # -- regressors of every module for the chunk
        o = o_mod
        for m in range(n_mod):
            n_p = tab[m, T_NP]
            n_k = tab[m, T_NK]
            X, o = _carve2(work, o, n, n_p)  # the module's block rows: X, Y, W, K (as below)
            Y, o = _carve1(work, o, n)
            o += n  # W: filled by the gating below
            K, o = _carve2(work, o, n, n_k)
            p0 = tab[m, T_PAR_OFF]
            k0 = tab[m, T_KN_OFF]
            im = inertia[m]
            qo = tab[m, T_QOUT]
            cm = comp_mod[m]
            if cm < 0:  # column by column: each reads one contiguous row of the chunk
                for j in range(n_p):
                    q = par_q[p0 + j]
                    sj = par_scale[p0 + j]
                    for i in range(m_t):
                        X[t0 + i, j] = xT[q, i] * sj
                for i in range(m_t):
                    Y[t0 + i] = im * xT[qo, i]
                for j in range(n_k):
                    q = kn_q[k0 + j]
                    for i in range(m_t):
                        K[t0 + i, j] = xT[q, i]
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
    for c in range(n_ch):
        hold[c] = f[c]
    states_from_local(zs, sos_state)
    fo_from_local(fo, fo_state)
    if gravity:
        states_from_local(gzs, gsos_state)
        fo_from_local(gfo, gfo_state)
    # -- gating per module
    block_clean = nbad_block == 0
    if block_clean:
        for t in range(n):
            for b in range(n_bus):
                if not valid[t, b]:
                    block_clean = False
    settle = ctr[K_SETTLE]
    gap_ticks = ctr[K_GAP]
    short_gap = ctr[K_SHORT_GAP]
    code = 0
    o = base
    for m in range(n_mod):
        n_p = tab[m, T_NP]
        n_k = tab[m, T_NK]
        X, o = _carve2(work, o, n, n_p)
        Y, o = _carve1(work, o, n)
        W, o = _carve1(work, o, n)
        K, o = _carve2(work, o, n, n_k)
        s_ = since_bad[m]
        gap = gap_run[m]
        since_reset = since_restart[m]
        since_restart[m] = since_reset + n
        c0 = tab[m, T_COL_OFF]
        c1 = tab[m, T_COL_END]
        if block_clean and gap == 0:  # the common case: every tick ok, no gap to restart the count
            for t in range(n):
                s_ += 1
                W[t] = 1.0 if (since_reset + t + 1 > settle and s_ > gap_ticks) else 0.0
        for t in range(0 if not (block_clean and gap == 0) else n, n):
            ok = True
            for b in range(n_bus):
                if need_bus[m, b] != 0 and not valid[t, b]:
                    ok = False
            if ok and tbad[t] != 0.0:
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
            a0 = tab[m, T_ACC_OFF]
            known_accumulate(K, X, W, lam[m], k_used, known_acc[a0:a0 + n_k * n_p].reshape((n_k, n_p)))
    ctr[K_SINCE_RESET] += n
    return code


@njit(cache=True)
def combination_stats(W, cov_n, P_n, scale, d0, std_out, res_out):
    """Uncertainty and resolution of combinations w (rows of W) of one module's parameters
    (:meth:`~locomon_edge.core.MonitoringCore.estimates`): with cov = S cov_n S, P = S P_n S
    (S = diag(scale), each element (a_ij s_i) s_j) and the prior's diagonal d0,

        std = sqrt(max(w^T cov w, 0)),   res = sqrt(max(w^T P w, 0) / (w^T diag(d0) w))  (1 if den <= 0)

    sums taken in index order (i outer, j inner) from 0.0."""
    n = W.shape[1]
    for r in range(W.shape[0]):
        qc = 0.0
        qp = 0.0
        den = 0.0
        for i in range(n):
            wi = W[r, i]
            si = scale[i]
            ac = 0.0
            ap = 0.0
            for j in range(n):
                sj = scale[j]
                ac += ((cov_n[i, j] * si) * sj) * W[r, j]
                ap += ((P_n[i, j] * si) * sj) * W[r, j]
            qc += wi * ac
            qp += wi * ap
            den += (wi * d0[i]) * wi
        std_out[r] = math.sqrt(max(qc, 0.0))
        res_out[r] = math.sqrt(max(qp, 0.0) / den) if den > 0 else 1.0


# estimate_rows tables (int64): per module with combinations, per module
C_MAT, C_N, C_VEC, C_LO, C_HI, C_W = range(6)
E_USED, E_LO, E_HI = range(3)


@njit(cache=True)
def _max0(x):
    """np.maximum(x, 0.0): NaN propagates."""
    return x if (x > 0.0 or x != x) else 0.0


@njit(cache=True, error_model="numpy")  # x / 0 is inf or NaN, as in numpy (not ZeroDivisionError)
def estimate_rows(vals, cov, P, diag, sc, d0, par_rows, comb, comb_w, mods, stats_flat, min_used, ident, rows, settled):
    """The numbers of :meth:`~locomon_edge.core.MonitoringCore.estimates`' rows from the packed
    solutions (cov, P flat, diag the index of each parameter's diagonal entry; vals = theta
    scale, sc scale, d0 the prior's diagonal, all (n_par,) in module order): rows[0/1/2, r] =
    estimate / std / resolution of row r and settled[r] (used, identifiable, resolution < 0.5).

    Parameter j (row par_rows[j]): std = sqrt(max((cov_jj s_j) s_j, 0)), res = sqrt(max((P_jj
    s_j) s_j, 0) / d0_j); the estimate is left to vals (rows[0, par_rows] = vals). Combinations of
    module comb[k] (rows C_LO..C_HI, weights comb_w[C_W:] row by row): std and res by
    :func:`combination_stats` (their estimates rows[0] are the caller's, w @ theta). A module
    (mods[m]: E_USED index of its used-tick count in stats_flat, rows E_LO..E_HI) is used when
    that count >= min_used. Its numpy reference: ``estimate_rows_py`` in ``tests/oracles/core.py``."""
    for j in range(par_rows.shape[0]):
        r = par_rows[j]
        s = sc[j]
        rows[0, r] = vals[j]
        rows[1, r] = math.sqrt(_max0((cov[diag[j]] * s) * s))
        rows[2, r] = math.sqrt(_max0((P[diag[j]] * s) * s) / d0[j])
    for k in range(comb.shape[0]):
        mo = comb[k, C_MAT]
        n = comb[k, C_N]
        a = comb[k, C_VEC]
        lo = comb[k, C_LO]
        hi = comb[k, C_HI]
        wo = comb[k, C_W]
        combination_stats(comb_w[wo:wo + (hi - lo) * n].reshape((hi - lo, n)), cov[mo:mo + n * n].reshape((n, n)),
                          P[mo:mo + n * n].reshape((n, n)), sc[a:a + n], d0[a:a + n], rows[1, lo:hi], rows[2, lo:hi])
    for m in range(mods.shape[0]):
        used = stats_flat[mods[m, E_USED]] >= min_used
        for r in range(mods[m, E_LO], mods[m, E_HI]):
            settled[r] = used and ident[r] and rows[2, r] < 0.5


# known_correct table columns (int64, one row per known term)
KT_VEC, KT_MAT, KT_N, KT_SRC, KT_SRC_DIAG = range(5)
# known_correct float columns: reference value, source scale, then scratch (c, var_c)
KF_REF, KF_SCALE, KF_C, KF_VAR = range(4)


@njit(cache=True)
def known_correct(theta, cov, kt, kf, G, with_cov):
    """Known-term corrections of :meth:`~locomon_edge.core.MonitoringCore.estimates` on the
    packed solutions (theta flat, cov flat n x n blocks), in place: per term t of the module at
    kt[t] (theta at KT_VEC, cov at KT_MAT, n = KT_N) with g = G[t, :n] = P r (the caller's
    product) and its coefficient c = theta[KT_SRC] s (s = kf[t, KF_SCALE]; KT_SRC < 0: c = the
    reference kf[t, KF_REF]) of variance var_c = cov[KT_SRC_DIAG] s^2 (0 for a reference):

        theta -= c g,    cov += var_c (g g^T)   (if with_cov)

    every c and var_c read before any correction (as the per-module path reads its sources).
    Its numpy reference: ``known_correct_py`` in ``tests/oracles/core.py``."""
    for t in range(kt.shape[0]):
        src = kt[t, KT_SRC]
        if src < 0:
            kf[t, KF_C] = kf[t, KF_REF]
            kf[t, KF_VAR] = 0.0
        else:
            s = kf[t, KF_SCALE]
            kf[t, KF_C] = theta[src] * s
            kf[t, KF_VAR] = cov[kt[t, KT_SRC_DIAG]] * (s * s) if with_cov else 0.0
    for t in range(kt.shape[0]):
        v = kt[t, KT_VEC]
        mo = kt[t, KT_MAT]
        n = kt[t, KT_N]
        c = kf[t, KF_C]
        for r in range(n):
            theta[v + r] -= c * G[t, r]
        if with_cov:
            var_c = kf[t, KF_VAR]
            for r in range(n):
                for q in range(n):
                    cov[mo + r * n + q] += var_c * (G[t, r] * G[t, q])


@njit(cache=True)
def online_row_stats(Ju, prior_diag, P, theta, U, kappa, vif):
    """:func:`~locomon_edge.identifiability.row_statistics` of one module in one call, with J
    given by its upper triangle ``Ju`` (the RLS keeps only that one current) and the prior's part
    of J by its diagonal: per row u of U (into kappa, vif)

        E = max(theta^T J theta - theta^T diag(prior_diag) theta, 0)
        kappa = sqrt(max(u^T P u, 0) E),   VIF = max(u^T P u, 0) max(u^T J u, 0) / (u^T u)^2

    (VIF inf for u = 0); sums in index order, zero weights skipped."""
    n = theta.shape[0]
    e = 0.0
    prior = 0.0
    for i in range(n):
        s = 0.0
        for k in range(n):
            s += (Ju[i, k] if k >= i else Ju[k, i]) * theta[k]
        e += theta[i] * s
        prior += (theta[i] * prior_diag[i]) * theta[i]
    energy = max(e - prior, 0.0)
    for r in range(U.shape[0]):
        upu = 0.0
        uju = 0.0
        uu = 0.0
        for i in range(n):
            ui = U[r, i]
            if ui == 0.0:
                continue
            uu += ui * ui
            ap = 0.0
            aj = 0.0
            for k in range(n):
                uk = U[r, k]
                if uk == 0.0:
                    continue
                ap += P[i, k] * uk
                aj += (Ju[i, k] if k >= i else Ju[k, i]) * uk
            upu += ui * ap
            uju += ui * aj
        upu = max(upu, 0.0)
        uju = max(uju, 0.0)
        kappa[r] = math.sqrt(upu * energy)
        vif[r] = upu * uju / (uu * uu) if uu > 0.0 else math.inf
