"""The core's fused engine: the index and weight tables of
:func:`~locomon_edge.core.fused_kernel.core_block`, its counters and workspace, and the call that
runs one block of channels through it (the staged path of :mod:`locomon_edge.core.monitor` is
its twin: the same state, so checkpoints move between the two)."""

from __future__ import annotations

import numpy as np

from . import fused_kernel as ck


def _csr(c, cols):
    return (np.ascontiguousarray(c.indptr, np.int64),
            np.ascontiguousarray(np.asarray(cols, np.int64)[c.indices], np.int64),
            np.ascontiguousarray(c.data, np.float64))


class FusedStep:
    """One :func:`~locomon_edge.core.fused_kernel.core_block` call per block for a channel-driven
    core with plain estimators. Built once from the core's modules, kinematics and front end; it
    updates in place the core's flat arrays (held channel values, every RLS's packed state,
    known-term sums, compliance histories) and its own gating counters."""

    def __init__(self, core, rls_offsets, *, last: np.ndarray, known_flat: np.ndarray, rls_flat: np.ndarray,
                 comp_flat: np.ndarray) -> None:
        """``core``: the :class:`~locomon_edge.core.MonitoringCore` being built (its modules,
        kinematics, front end, needs and gating settings); ``rls_offsets``: where each module's
        RLS state starts in ``rls_flat``. ``last`` (held channel values), ``known_flat``,
        ``rls_flat`` and ``comp_flat`` are the core's arrays the kernel updates in place (the
        core never rebinds them while it runs fused)."""
        kin, front = core.kin, core.front
        n_q = len(core.quantity_names)
        self.modules = core.modules
        self.chain, self.gchain = front.chain, front.gchain
        self.last = last
        self.known_flat, self.rls_flat, self.comp_flat = known_flat, rls_flat, comp_flat
        self.a_csr = _csr(kin.Q_sparse, kin.Q_sparse.cols)
        qslot = np.full(n_q, 2, np.int64)  # the one slot of the chain each quantity feeds
        for m in self.modules:
            qslot[m.q_cols] = m.slots
            qslot[m.known_cols] = m.known_slots
            qslot[m.q_out] = 2
        self.qslot = qslot
        # M acts on the chain's slot qslot[row] of each used channel: column = slot * n_used + channel
        self.used_ch = np.ascontiguousarray(kin.used, np.int64)
        m_ptr, m_col, m_dat = _csr(kin.M_sparse, np.arange(kin.used.size))
        rows = np.repeat(np.arange(n_q), np.diff(m_ptr))
        self.m_csr = (m_ptr, np.ascontiguousarray(qslot[rows] * kin.used.size + m_col, np.int64), m_dat)
        # N acts on the gravity chain's slot qslot[row] of each angle: column = slot * n_ang + angle
        g_ptr, g_col, g_dat = _csr(kin.N_sparse, kin.N_sparse.cols)
        rows = np.repeat(np.arange(n_q), np.diff(g_ptr))
        self.g_csr = (g_ptr, np.ascontiguousarray(qslot[rows] * kin.N_sparse.shape[1] + g_col, np.int64), g_dat)
        chain = self.chain
        self.zi = np.ascontiguousarray(chain.zi, np.float64)
        g = self.gchain
        if g is not None:
            if not (np.array_equal(g.integ, chain.integ) and np.array_equal(g.hp, chain.hp)):
                raise ValueError("fused core: the gravity chain must share the main chain's integrators")
            self.gsos, self.gsos_state, self.gfo_state = g.sos, g.sos_state, g.fo_state
        else:
            self.gsos, self.gsos_state, self.gfo_state = np.zeros((0, 6)), np.zeros((0, 0, 2)), np.zeros((5, 0, 2))
        n_mod = len(self.modules)
        tab = np.zeros((n_mod, ck.T_N), np.int64)
        par_q, par_scale, kn_q, col_idx = [], [], [], []
        need_bus = np.zeros((n_mod, len(core.bogie_names)), bool)
        for i, m in enumerate(self.modules):
            need, cols = core.needs[m.key]
            need_bus[i, need] = True
            tab[i, ck.T_NP] = len(m.q_cols)
            tab[i, ck.T_NK] = len(m.known_cols)
            tab[i, ck.T_QOUT] = m.q_out
            tab[i, ck.T_RLS_OFF] = rls_offsets[i]
            tab[i, ck.T_PAR_OFF] = len(par_q)
            tab[i, ck.T_KN_OFF] = len(kn_q)
            tab[i, ck.T_ACC_OFF] = m.known_off
            tab[i, ck.T_COL_OFF] = len(col_idx)
            par_q.extend(int(q) for q in m.q_cols)
            par_scale.extend(float(x) for x in m.scale)
            kn_q.extend(int(q) for q in m.known_cols)
            col_idx.extend(int(c) for c in cols)
            tab[i, ck.T_COL_END] = len(col_idx)
        self.tab = tab
        self.need_bus = need_bus
        self.col_idx = np.array(col_idx, np.int64)
        self.par_q = np.array(par_q, np.int64)
        self.par_scale = np.array(par_scale, np.float64)
        self.kn_q = np.array(kn_q, np.int64)
        self.inertia = np.array([m.inertia for m in self.modules], np.float64)
        self.lam = np.array([m.rls.forgetting_factor for m in self.modules], np.float64)
        comp_mod, comp_hoff, comp_q, comp_slot, comp_c = [], [], [], [], []
        for m in self.modules:
            if m.comp is None:
                comp_mod.append(-1)
                comp_hoff.append(0)
                continue
            q_bear, q_mz, cx, cy = m.comp
            comp_mod.append(len(comp_q))
            comp_hoff.append(m.comp_off)
            comp_q.extend([int(q) for q in q_bear] + [int(q_mz)])
            comp_slot.extend([int(k) for k in m.slots] + [2])
            comp_c.extend([float(c) for c in cx] + [float(cy)])
        self.comp_tabs = (np.array(comp_mod, np.int64), np.array(comp_hoff, np.int64), np.array(comp_q, np.int64),
                          np.array(comp_slot, np.int64), np.array(comp_c, np.float64))
        self.comp_k = np.array([0.5 * core.fs_hz, core.fs_hz * core.fs_hz])
        # gating counters (ck.K_*) and, per module, ticks since the last bad stretch, its open gap
        # run and the ticks its RLS used in the last block
        self.ctr = np.zeros(ck.K_N, np.int64)
        self.ctr[ck.K_SETTLE] = core.settle_ticks
        self.ctr[ck.K_GAP] = core.gap_ticks
        self.ctr[ck.K_SHORT_GAP] = core.short_gap_ticks
        self.since_bad = np.full(n_mod, 10**12, np.int64)
        self.gap_run = np.zeros(n_mod, np.int64)
        self.used = np.zeros(n_mod, np.int64)
        self.n_q = n_q
        self.per_tick = int(sum(len(m.q_cols) + len(m.known_cols) + 2 for m in self.modules))
        self.work = np.zeros(0)
        self.cw = np.zeros(0)
        self.work_ticks = 0
        self.grow(256)

    def grow(self, n_ticks: int) -> None:
        """Workspace for blocks of up to ``n_ticks``."""
        size = ck.workspace_len(n_ticks, self.n_q, self.a_csr[0].shape[0] - 1, len(self.last),
                                self.chain.sos.shape[0], self.gsos.shape[0], self.per_tick, self.used_ch.size)
        self.work = np.zeros(size)
        self.cw = np.zeros(2 * n_ticks)
        self.work_ticks = n_ticks

    @property
    def started(self) -> bool:
        return bool(self.ctr[ck.K_STARTED])

    def counters(self) -> tuple[int, bool, list[int], list[int]]:
        """(ticks since the chain's (re)start, started, per module ticks since its last bad
        stretch, per module invalid ticks in a row at the end of the last block)."""
        return (int(self.ctr[ck.K_SINCE_RESET]), bool(self.ctr[ck.K_STARTED]),
                [int(x) for x in self.since_bad], [int(x) for x in self.gap_run])

    def set_counters(self, since_reset: int, started: bool, since_bad, gap_run) -> None:
        """The inverse of :meth:`counters` (a restored checkpoint)."""
        self.ctr[ck.K_SINCE_RESET] = since_reset
        self.ctr[ck.K_STARTED] = int(started)
        for i, (s, g) in enumerate(zip(since_bad, gap_run)):
            self.since_bad[i] = s
            self.gap_run[i] = g

    def run(self, values, valid, reset: bool) -> None:
        """One block: ``values`` (n, n_channels) C-contiguous float64, ``valid`` (n, n_buses)
        bool, ``reset`` restarts the chain at the block's first tick."""
        n = values.shape[0]
        if n > self.work_ticks:
            self.grow(max(n, 2 * self.work_ticks))
        restart = bool(reset) or not self.ctr[ck.K_STARTED]
        chain, g = self.chain, self.gchain
        code = ck.core_block(
            values, valid, restart, self.last, self.used_ch, *self.m_csr, *self.a_csr, *self.g_csr,
            chain.sos, self.zi, chain.sos_state, chain.integ, chain.hp, chain.fo_state,
            self.gsos, self.gsos_state, self.gfo_state,
            self.ctr, self.since_bad, self.gap_run, self.need_bus, self.col_idx, self.tab,
            self.par_q, self.par_scale, self.kn_q, self.inertia, self.lam,
            self.known_flat, self.rls_flat, self.cw, self.work, self.used,
            *self.comp_tabs, self.comp_flat, self.comp_k)
        if code < 0:
            raise RuntimeError(f"fused core kernel: an estimator refused the block (code {code})")
        if restart:
            chain.n_ticks = 0
            if g is not None:
                g.n_ticks = 0
        chain.n_ticks += n
        if g is not None:
            g.n_ticks += n
        for m, u in zip(self.modules, self.used.tolist()):
            if u:
                m.rls.mark_updated()
            m.frozen = u == 0
