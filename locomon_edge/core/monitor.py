"""The monitoring core: tick blocks in, parameter estimates out. The daemon and ``analyze`` both
call exactly this, so live and offline cannot disagree.

    core = MonitoringCore(config)
    core.step(block)             # TickBlock: (n_ticks, n_channels_all) in SI, valid flags, reset
    core.estimates()             # list[ParameterEstimate]: every parameter and combination
    core.estimate_values()       # their estimates only (ndarray, same order and bits; cheap)
    core.estimate_keys()         # (bogie, module, name) of each row
    core.state_dict()            # flat {str: numpy array}: np.savez-able checkpoint
    core.load_state_dict(d)      # restore (same config hash, else ValueError)
    core.reset(bogie=None, module=None)   # restart estimators (after a replacement)

Per block: channels -> (NaN hold) -> common motion chain on the used channels -> kinematics
(q = C H^+ s of each slot; the chain is LTI, so slot_k(q) = M slot_k(s)) (+ exact gravity
correction) -> per bogie and module the paper's regression Y = X theta (columns from
:mod:`locomon_edge.modules`) -> RLS (:mod:`locomon_edge.estimation.rls`) with tick weights 0
for bridged/invalid ticks, for the chain's settling time after a (re)start and for
``gap_settle_s`` after an invalid tick.

Parameters are estimated relative to their reference (column j scaled by theta_ref_j), which
keeps the RLS well conditioned across 1e4 N s/m dampers and 3e7 N/m bushings.

The channel path runs as one jitted call per block (:class:`~locomon_edge.core.fused.FusedStep`: every RLS
is a view into one packed array); ``fused=False`` keeps the staged form above, stage by stage,
as its twin (same state layout, so checkpoints move between the two). Frame plausibility
(:mod:`locomon_edge.plausibility`, ``core.plausibility.counts``: implausible frames by reason)
runs first.

``source="motions"`` drives the same modules from true relative motions instead of channels
(the simulator's ground truth, :meth:`step_motions`): the sensor chain's error separates from
the model's own error, because both paths see the same filter H.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

import numpy as np

from .._blas import single_threaded_blas
from ..dsp import MotionChain
from ..estimation.rls import RecursiveLeastSquares, packed_layout
from ..estimation.tracking import TrackingRLS
from ..estimation.rls_kernels import PRIOR_W as RLS_PRIOR_W
from ..identifiability import (analyse_module, best_partner, describe_combination, posterior_correlation,
                               single_parameter, unobserved_dofs, well_determined_combination)
from ..kinematics import DofIndex, Kinematics, MotionFrontEnd, bandpass_sos
from ..plausibility import FramePlausibility
from ..records import ParameterEstimate
from ..ticks import TickBlock
from . import fused_kernel as ck
from .fused import FusedStep
from .layout import ModuleRuntime, estimate_layout, known_sources, module_needs, module_quantities, noise_model
from .packed import PackedEstimates
from .restart import BogieRestart
from .state import flatten, restore, unflatten

STATE_VERSION = 2  # 2: the motion chain runs on the used channels (its states are per channel)


class _SignalFrontEnd:
    """Front end for true motions: each quantity arrives as the signal its column needs
    (displacement, velocity, acceleration) and gets slot 2 of the same chain, i.e. the common
    filter H (derivative form: H of its derivative)."""

    def __init__(self, n_q, fs_hz, sc):
        sos = bandpass_sos(sc.band_hz, sc.highpass_order, sc.lowpass_order, fs_hz)
        self.chain = MotionChain(n_q, fs_hz, sc.band_hz, max(sc.highpass_order, sc.lowpass_order),
                                 sc.leak_corner_hz, sc.derivative_form, sos=sos)
        self.gravity = False

    def settling_time_s(self, tol):
        return self.chain.settling_time_s(tol)

    def reset(self, first=None):
        self.chain.reset(None if first is None else np.asarray(first, float))

    def process(self, signals):
        _, _, s2 = self.chain.process(np.ascontiguousarray(signals))
        return s2, s2, s2

    def state_dict(self):
        return {"chain": self.chain.state_dict()}

    def load_state_dict(self, d):
        self.chain.load_state_dict(d["chain"])


class MonitoringCore:
    """See the module docstring. ``source``: ``"channels"`` (sensors) or ``"motions"`` (truth)."""

    def __init__(self, config, source: str = "channels", baseline: dict | None = None, fused: bool = True):
        with single_threaded_blas():  # the geometry's matrices must not depend on BLAS's thread split
            self._build(config, source, baseline, fused)

    def _build(self, config, source: str, baseline: dict | None, fused: bool) -> None:
        """``baseline``: reference values {"<bogie>.<module>.<name>": value} replacing Table 1
        (default: the config's ``reference.baseline``, read from ``reference.baseline_file``). ``fused``:
        run channel blocks through the one-call kernel of :mod:`locomon_edge.core.fused_kernel`
        (channel source with plain RLS; tracking estimators always take the staged path);
        False keeps the staged reference path (the fused kernel's twin, same results)."""
        if source not in ("channels", "motions"):
            raise ValueError(f"source must be 'channels' or 'motions' (got {source!r})")
        if config.modules is None:
            raise ValueError("config has no parsed modules section")
        self.config = config
        self.source = source
        self.baseline = dict(config.reference.baseline if baseline is None else baseline)
        v = config.vehicle
        self.vehicle = v
        sc, es = config.signal_chain, config.estimator
        self.fs_hz = float(config.can.sample_rate_hz)
        self.index = DofIndex(v)
        self.modules = []
        self.functionals, self.quantity_names, pending = module_quantities(v, self.index, config.modules, source)
        names = self.quantity_names
        n_q = len(names)
        if source == "channels":
            self.kin = Kinematics(v, self.functionals, names)
            self.front = MotionFrontEnd(self.kin, self.fs_hz, sc.band_hz, sc.highpass_order, sc.lowpass_order,
                                        sc.leak_corner_hz, sc.derivative_form, sc.gravity_correction)
            proj = self.kin.Hp @ self.kin.H
            observed = self.kin.design_projector  # the layout's observed DOF space (without the record's offsets)
        else:
            self.kin = None
            self.front = _SignalFrontEnd(n_q, self.fs_hz, sc)
            proj = np.eye(self.index.n)
            observed = proj
        settle_s = es.settle_s if es.settle_s is not None else self.front.settling_time_s(sc.settle_tol)
        self.settle_ticks = int(round(settle_s * self.fs_hz))
        self.gap_ticks = int(round(sc.gap_settle_s * self.fs_hz))
        self.min_used_ticks = int(round(es.min_used_s * self.fs_hz))
        noise = noise_model(es, self.fs_hz, self.kin, self.front) if (source == "channels" and es.algorithm == "bias_compensated") else None
        self.fused = bool(fused) and source == "channels" and not es.tracking
        # the fused kernel updates every module's RLS in one array (each RLS a view into it)
        rls_offsets = []
        total = 0
        for _, spec, *_ in pending:
            rls_offsets.append(total)
            total += packed_layout(len(spec.parameters))[-1]
        self._rls_flat = np.zeros(total)
        n_known_total = sum(len(spec.known) * len(spec.parameters) for _, spec, *_ in pending)
        self._known_flat = np.zeros(n_known_total)
        n_comp_total = sum(2 * (2 * len(spec.parameters) + 2) for _, spec, *_, comp in pending if comp is not None)
        self._comp_flat = np.zeros(n_comp_total)  # compliance histories (empty without such modules)
        comp_off = 0
        known_off = 0
        dof_names = [self.index.name(i) for i in range(self.index.n)]
        for mi, (bogie, spec, base, elements, refs, inertia, comp) in enumerate(pending):
            n_p = len(spec.parameters)
            n_k = len(spec.known)
            q_cols = np.arange(base, base + n_p)
            slots = np.array([0 if p.motion == "displacement" else 1 for p in spec.parameters])
            known_refs = refs[n_p:]
            elements = elements[:n_p]
            refs = refs[:n_p]
            scale = np.where(np.abs(refs) > 0, np.abs(refs), 1.0)
            theta0 = np.zeros(n_p) if es.theta0 == "zero" else refs / scale
            positions = tuple(p.positions for p in spec.parameters)
            quantities = tuple(p.quantity for p in spec.parameters)
            ident = analyse_module(self.functionals[q_cols] @ proj, slots, spec.names, quantities, positions)
            common = dict(batch_ticks=max(1, int(round(es.batch_s * self.fs_hz))),
                          bias_compensation=noise is not None, bc_min_pivot_ratio=es.bc_min_pivot_ratio)
            if es.tracking:  # parameters are relative to the reference: min_change is a fraction
                rls = TrackingRLS(n_p, self.fs_hz, es.tracking_short_memory_s, theta0, es.p0_std_relative**2,
                                  spec.names, long_forgetting_factor=es.forgetting_factor,
                                  z_threshold=es.tracking_z_threshold, confirm_s=es.tracking_confirm_s,
                                  # the change test ignores directions the data cannot resolve
                                  min_change=np.where(ident.identifiable, es.tracking_min_change_relative, 1e300),
                                  **common)
            else:
                o = rls_offsets[mi]
                rls = RecursiveLeastSquares(n_p, es.forgetting_factor, theta0, es.p0_std_relative**2,
                                            names=spec.names, buffer=self._rls_flat[o:o + packed_layout(n_p)[-1]],
                                            **common)
            m = ModuleRuntime(bogie, spec, q_cols, slots, base + n_p + n_k, inertia, refs, scale, elements, rls)
            m.known_cols = np.arange(base + n_p, base + n_p + n_k)
            m.known_slots = np.array([0 if k.motion == "displacement" else 1 for k in spec.known], dtype=int)
            m.known_ref = known_refs
            m.known_acc = self._known_flat[known_off:known_off + n_k * n_p].reshape(n_k, n_p)  # a view
            m.known_off = known_off
            known_off += n_k * n_p
            m.slot_index = [(np.nonzero(slots == k)[0], q_cols[slots == k]) for k in (0, 1)]
            if comp is not None:
                size = 2 * (2 * n_p + 2)
                m.comp = comp
                m.comp_hist = self._comp_flat[comp_off:comp_off + size].reshape(2, 2 * n_p + 2)  # a view
                m.comp_off = comp_off
                comp_off += size
            if noise is not None:
                sxx, sxy = noise(m)
                rls.set_noise_covariance(sxx, sxy)
            m.ident = ident
            m.resolvability = _resolvability(self.functionals[q_cols], observed, slots, ident, dof_names)
            self.modules.append(m)
        self.bogie_names = tuple(bg.name for bg in v.bogies)
        self._bogie_columns = {b: np.array([i for i, c in enumerate(v.channels_all) if c.bogie == b], np.int64)
                               for b in self.bogie_names}
        self._needs = module_needs(self.modules, v, self.bogie_names, self.kin, self.front)
        self._last = np.full(len(v.channels_all) if source == "channels" else n_q, np.nan)
        self._since_reset = 0
        self._since_restart = {m.key: 0 for m in self.modules}  # ticks since the module's filters restarted
        self._since_bad = {m.key: 10**12 for m in self.modules}
        self._gap_run = {m.key: 0 for m in self.modules}  # invalid ticks in a row at the end of the last block
        self.short_gap_ticks = int(round(sc.short_gap_s * self.fs_hz))  # daemon.short_gap_ms, via config.py
        self._started = False
        self.sample_index = -1
        self.n_ticks = 0
        # the last tick's channels with a value and buses with a valid frame (after the
        # plausibility check): what names a frozen module's reason; not part of the state
        self._last_ok: np.ndarray | None = None
        # the last block's frame validity (n, n_bogies) after the plausibility check: a frame it
        # blanked is False here (the sensor monitor's kinematic residual skips those ticks)
        self.checked_valid: np.ndarray | None = None
        self._bus_ok: np.ndarray | None = None
        # well-formed but physically implausible frames are blanked like lost ones (README, robustness)
        self.plausibility = (FramePlausibility(v, self.fs_hz, getattr(config, "plausibility", None), self.kin)
                             if source == "channels" else None)
        # one bogie's restart (its frames back after a gap beyond the bridge limit) restarts only its filters
        self.bogie_restart = BogieRestart(self) if source == "channels" else None
        self._fused_step = (FusedStep(self, rls_offsets, last=self._last, known_flat=self._known_flat,
                                      rls_flat=self._rls_flat, comp_flat=self._comp_flat) if self.fused else None)
        # estimates() solves every plain estimator in one call (rls_solve_many); tracking ones per module
        self._packed = (PackedEstimates(self.modules, rls_offsets, self._rls_flat, self.baseline, self.min_used_ticks)
                        if (self.modules and not es.tracking) else None)

    @property
    def needs(self) -> Mapping[str, tuple[np.ndarray, np.ndarray]]:
        """Per module key (:attr:`modules`' ``key``, "<bogie>.<module>"): (the buses it reads, as
        indices into :attr:`bogie_names`; the columns it reads: channels of
        ``Vehicle.channels_all``, or quantities for ``source="motions"``). A bridged frame or a
        lost value gates exactly the modules that read it."""
        return MappingProxyType(self._needs)  # read-only (a view made per call: the core stays deep-copyable)

    def channel_columns(self, module_key: str) -> np.ndarray:
        """The columns module ``module_key`` reads (see :attr:`needs`)."""
        return self._needs[module_key][1]

    def _fused_to_attrs(self) -> None:
        """Counters of the fused engine -> the attributes the staged path and checkpoints use."""
        since_reset, started, since_bad, gap_run, since_restart = self._fused_step.counters()
        self._since_reset = since_reset
        self._started = started
        for m, s, g, r in zip(self.modules, since_bad, gap_run, since_restart):
            self._since_bad[m.key] = s
            self._gap_run[m.key] = g
            self._since_restart[m.key] = r

    def _attrs_to_fused(self) -> None:
        self._fused_step.set_counters(self._since_reset, self._started, [self._since_bad[m.key] for m in self.modules],
                                      [self._gap_run[m.key] for m in self.modules],
                                      [self._since_restart[m.key] for m in self.modules])

    def _fill(self, values: np.ndarray):
        """Forward-fill NaN per column (hold the last finite value); bad (n, n_cols) mask."""
        bad = ~np.isfinite(values)
        if not bad.any():
            self._last = values[-1].copy()
            return values, bad
        n = values.shape[0]
        idx = np.where(bad, -1, np.arange(n)[:, None])
        idx = np.maximum.accumulate(idx, axis=0)
        cols = np.arange(values.shape[1])[None, :]
        filled = np.where(idx >= 0, values[np.maximum(idx, 0), cols], self._last[None, :])
        filled = np.where(np.isfinite(filled), filled, 0.0)
        self._last = filled[-1].copy()
        return filled, bad

    def _weights(self, valid: np.ndarray, bad: np.ndarray) -> dict[str, np.ndarray]:
        """Per module: 1 for a tick that enters its RLS, 0 for a bridged/invalid tick of a bus it
        reads, a lost value of a channel it reads, the chain's settling after a (re)start and
        ``gap_settle_s`` after any such stretch longer than ``daemon.short_gap_ms``."""
        n = valid.shape[0]
        if (all(s >= self.settle_ticks for s in self._since_restart.values()) and valid.all() and not bad.any()
                and not any(self._gap_run.values())):
            # the common case: a clean block after settling (no per-module work)
            ones = np.ones(n)
            out = {}
            for m in self.modules:
                k = m.key
                since = self._since_bad[k]
                if since >= self.gap_ticks:
                    out[k] = ones
                else:
                    out[k] = (since + np.arange(1, n + 1) > self.gap_ticks).astype(np.float64)
                self._since_bad[k] = since + n
                self._since_restart[k] += n
            self._since_reset += n
            return out
        out = {}
        for m in self.modules:
            settled = self._since_restart[m.key] + np.arange(1, n + 1) > self.settle_ticks
            self._since_restart[m.key] += n
            need, cols = self._needs[m.key]
            ok = np.all(valid[:, need], axis=1)
            if cols.size:
                ok &= ~np.any(bad[:, cols], axis=1)
            # only a gap longer than daemon.short_gap_ms restarts the gap_settle_s count (a lone
            # lost frame is gated itself; 1 % random loss would otherwise gate nearly every tick)
            gap = self._gap_run.get(m.key, 0)
            if gap == 0 and ok.all():
                since = self._since_bad[m.key] + np.arange(1, n + 1)
            else:
                since = np.empty(n, np.int64)
                s_ = self._since_bad[m.key]
                for i in range(n):
                    if ok[i]:
                        if gap > self.short_gap_ticks:
                            s_ = 0
                        gap = 0
                    else:
                        gap += 1
                    s_ += 1
                    since[i] = s_
                self._gap_run[m.key] = gap
            self._since_bad[m.key] = int(since[-1])
            out[m.key] = (ok & settled & (since > self.gap_ticks)).astype(np.float64)
        self._since_reset += n
        return out

    def _run(self, sample_index, values, valid, reset: bool, bogies=None) -> None:
        """The staged path of one block; ``reset`` restarts the chain at its first tick (every
        bogie's, or with ``bogies``, a bool per bogie, only theirs: :mod:`.restart`)."""
        n = values.shape[0]
        if n == 0:
            return
        filled, bad = self._fill(values)
        if reset and bogies is not None and self._started and self.bogie_restart is not None and not all(bogies):
            for i in (self.bogie_restart.apply(bogies, filled[0], filled[0]) if any(bogies) else ()):
                self._since_restart[self.modules[i].key] = 0
        elif reset or not self._started:
            self.front.reset(filled[0])
            self._comp_flat[...] = 0.0
            self._since_reset = 0
            for k in self._since_restart:
                self._since_restart[k] = 0
            self._started = True
        s = self.front.process(filled)
        w = self._weights(valid, bad)
        for m in self.modules:
            X = np.empty((n, len(m.q_cols)))
            for k, (where, q) in enumerate(m.slot_index):
                if where.size:
                    X[:, where] = s[k][:, q]
            if m.comp is not None:
                X, Y = self._compliant_xy(m, s, X)
            else:
                X *= m.scale
                Y = m.inertia * s[2][:, m.q_out]
            wb = w[m.key]
            if isinstance(m.rls, TrackingRLS):
                before = m.rls.n_updates_total
                if m.rls.update(X, Y, wb):  # restarted after this block: known terms restart too
                    m.known_acc[...] = 0.0
                    m.frozen = False
                    continue
                used = m.rls.n_updates_total - before
            else:
                used = m.rls.update(X, Y, wb)
            m.frozen = used == 0
            if m.known_cols.size and used:  # discounted by used ticks after each (weight-0 ticks do not forget)
                K = np.empty((n, m.known_cols.size))
                for k in range(m.known_cols.size):
                    K[:, k] = s[m.known_slots[k]][:, m.known_cols[k]]
                ck.known_accumulate(K, np.ascontiguousarray(X), np.ascontiguousarray(wb, np.float64),
                                    float(m.rls.forgetting_factor), int(used), m.known_acc)
        self.sample_index = int(sample_index[-1])
        self.n_ticks += n

    def _compliant_xy(self, m: ModuleRuntime, s, Xraw):
        """Regressors and output of a module with bearing compliance (modules.bearing_compliance_terms):

            Y = I A2[y] + cy D1^2[a_z],   X_j = theta_ref_j (A2[x_j] + cx_j x_j'')

        y, x_j, a_z the chain's slots (output, columns, the motor's vertical acceleration), x_j''
        the second derivative of column j's row: A2[slot 2] for a displacement column, A D1[slot 2]
        for a velocity column, a_z'' = D1^2[slot 2] (slot k = T^(2-k) H[a]). A = (1 + z^-1)/2 and
        D1 = (1 - z^-1)/dt = S A (S the bilinear differentiator, exact), so A2 = A^2 is one more
        common filter of the whole module and no differentiator sees a pole at Nyquist. Updates
        the module's two-tick history in place (the fused kernel's twin)."""
        q_bear, q_mz, cx, cy = m.comp
        n, n_p = Xraw.shape
        R = np.empty((n + 2, 2 * n_p + 2))
        R[0] = m.comp_hist[1]
        R[1] = m.comp_hist[0]
        R[2:, :n_p] = Xraw
        R[2:, n_p] = s[2][:, m.q_out]
        R[2:, n_p + 1:2 * n_p + 1] = s[2][:, q_bear]
        R[2:, 2 * n_p + 1] = s[2][:, q_mz]
        x0, x1, x2 = R[2:], R[1:-1], R[:-2]
        a2 = (0.25 * x0 + 0.5 * x1) + 0.25 * x2
        hd, fs2 = 0.5 * self.fs_hz, self.fs_hz * self.fs_hz
        b = slice(n_p + 1, 2 * n_p + 1)
        corr = np.where(m.slots == 0, a2[:, b], (x0[:, b] - x2[:, b]) * hd)
        X = (a2[:, :n_p] + cx * corr) * m.scale
        mz = 2 * n_p + 1
        Y = m.inertia * a2[:, n_p] + cy * (((x0[:, mz] - 2.0 * x1[:, mz]) + x2[:, mz]) * fs2)
        m.comp_hist[0] = R[-1]
        m.comp_hist[1] = R[-2]
        return X, Y

    # -- public ------------------------------------------------------------------------------
    def step(self, block: TickBlock) -> None:
        """Consume a block of ticks (channel values in SI, ``Vehicle.channels_all`` columns)."""
        if self.source != "channels":
            raise ValueError("this core is driven by motions: use step_motions()")
        values = np.asarray(block.values, dtype=np.float64)
        if values.ndim != 2 or values.shape[1] != len(self.vehicle.channels_all):
            raise ValueError(f"TickBlock.values must be (n, {len(self.vehicle.channels_all)}) (got {values.shape})")
        if values.shape[0] == 0:
            return
        valid = np.asarray(block.valid, bool).reshape(values.shape[0], -1)
        if valid.shape[1] != len(self.bogie_names):
            raise ValueError(f"TickBlock.valid must be (n, {len(self.bogie_names)}) (got {np.shape(block.valid)})")
        if self.fused:
            values = np.ascontiguousarray(values, np.float64)
            valid = np.ascontiguousarray(valid, np.bool_)
            reset, bogies = self._restart_of(block)
            if self.plausibility is not None:
                values, valid = self.plausibility.check_arrays(values, valid, reset)
            self._last_ok, self._bus_ok = np.isfinite(values[-1]), valid[-1].copy()
            self.checked_valid = valid.copy()
            self._fused_step.run(values, valid, bool(block.reset), bogies)
            self.sample_index = int(block.sample_index[-1])
            self.n_ticks += values.shape[0]
        else:
            reset, bogies = self._restart_of(block)
            if self.plausibility is not None:
                checked = self.plausibility.check(TickBlock(block.sample_index, values, valid, block.status, reset))
                values, valid = checked.values, checked.valid
            self._last_ok, self._bus_ok = np.isfinite(values[-1]), np.asarray(valid[-1], bool).copy()
            self.checked_valid = np.array(valid, dtype=bool, copy=True)
            self._run(np.asarray(block.sample_index), values, valid, bool(block.reset), bogies)

    def _restart_of(self, block: TickBlock) -> tuple[bool, tuple | None]:
        """(whole-vehicle restart of the plausibility state, the bogies restarting alone or None)
        of a block. One bogie's restart forgets only its channels' previous values in the
        plausibility check; the rest of its restart is :mod:`.restart`'s."""
        bogies = getattr(block, "reset_bogies", None)
        started = self._fused_step.started if self.fused else self._started
        if not block.reset or bogies is None or all(bogies) or not started:
            return bool(block.reset), None
        if self.plausibility is not None:
            for b, r in zip(self.bogie_names, bogies):
                if r:
                    self.plausibility.last[self._bogie_columns[b]] = np.nan
        return False, tuple(bool(r) for r in bogies)

    def motion_signals(self, displacement, velocity, acceleration) -> np.ndarray:
        """(n, n_q) inputs of :meth:`step_motions` from true body DOF motions (n, n_dof) in
        :class:`~locomon_edge.kinematics.DofIndex` order: stiffness columns take displacement,
        damping columns velocity, outputs acceleration."""
        out = np.empty((np.shape(displacement)[0], len(self.quantity_names)))
        kinds = self._quantity_kinds()
        for kind, src in (("d", displacement), ("v", velocity), ("a", acceleration)):
            sel = kinds == kind
            out[:, sel] = np.asarray(src, float) @ self.functionals[sel].T
        return out

    def _quantity_kinds(self) -> np.ndarray:
        kinds = np.empty(len(self.quantity_names), dtype="<U1")
        for m in self.modules:
            kinds[m.q_cols] = np.where(m.slots == 0, "d", "v")
            if m.known_cols.size:
                kinds[m.known_cols] = np.where(m.known_slots == 0, "d", "v")
            kinds[m.q_out] = "a"
        return kinds

    def step_motions(self, sample_index, signals, valid=None, reset: bool = False) -> None:
        """Ground-truth path: ``signals`` (n, n_q) per :attr:`quantity_names` (see
        :meth:`motion_signals`)."""
        if self.source != "motions":
            raise ValueError("this core is driven by channels: use step()")
        signals = np.asarray(signals, dtype=np.float64)
        n = signals.shape[0]
        valid = np.ones((n, len(self.bogie_names)), bool) if valid is None else np.asarray(valid, bool)
        self._run(np.asarray(sample_index), signals, valid, reset)

    def _solutions(self, with_cov: bool = True):
        """Per module (theta SI, cov, P) in module order: the RLS solution, corrected for known
        terms theta' = theta_rls' - c P' r' (r' = sum w x' x_known), exact for lambda = 1.
        ``with_cov=False`` (values only): cov and P are None (P is then read only for modules
        with known terms); theta is the same array of the same bits either way."""
        mods = self.modules
        thetas = [m.rls.theta for m in mods]  # read-only views, valid until the next update
        covs = [m.rls.covariance() for m in mods] if with_cov else None
        out = []
        for i, m in enumerate(mods):
            th = thetas[i]
            cov = covs[i] if with_cov else None
            P = m.rls.P if (with_cov or m.spec.known) else None
            if m.spec.known:
                th = th.copy()
                if with_cov:
                    cov = cov.copy()
                for k, (src, j, c_ref) in enumerate(known_sources(self.modules, m)):
                    if src is None:
                        c, var_c = c_ref, 0.0
                    else:
                        c = float(thetas[src][j] * mods[src].scale[j])
                        var_c = float(covs[src][j, j] * mods[src].scale[j] ** 2) if with_cov else 0.0
                    g = P @ m.known_acc[k]
                    th -= c * g
                    if with_cov:
                        cov += var_c * np.outer(g, g)
            out.append((th * m.scale, cov, P))
        return out

    def _reason(self, m: ModuleRuntime) -> str | None:
        """Why module ``m`` has no value (no tick has entered its estimator) or is frozen; None
        for a value updated in the last block. A sensor or bus it reads that carried nothing on
        the last tick is named first, then the filters' settling after a (re)start."""
        has_value = m.rls.n_updates > 0
        if has_value and not m.frozen:
            return None
        if self.n_ticks == 0:
            return "no data"
        need, cols = self._needs[m.key]
        if self.source == "channels" and self._last_ok is not None:
            lost = [self.vehicle.channels_all[c].name for c in cols if not self._last_ok[c]]
            if lost:
                names = ", ".join(lost[:3]) + (f" and {len(lost) - 3} more" if len(lost) > 3 else "")
                return f"frozen: sensor{'s' if len(lost) > 1 else ''} {names} missing"
            buses = [self.bogie_names[b] for b in need if not self._bus_ok[b]]
            if buses:
                return f"frozen: frames of bogie {', '.join(buses)} missing"
        since_reset = self._fused_step.counters()[0] if self.fused else self._since_reset
        if since_reset < self.settle_ticks:
            return "not settled"
        return "frozen: gated after a gap in the data" if has_value else "no data"

    def estimate_keys(self) -> list[tuple[str, str, str]]:
        """(bogie, module, name) of every row of :meth:`estimates`, in its order (static)."""
        keys = []
        for m in self.modules:
            keys.extend((t["bogie"], t["module"], t["name"]) for t in estimate_layout(m, self.baseline)[2])
        return keys

    def estimate_values(self) -> np.ndarray:
        """The ``estimate`` of every row of :meth:`estimates` (same order, same values to the bit)
        without the uncertainties and records: what a history of the estimates needs."""
        if self._packed is not None:
            return self._packed.values()
        return self._estimate_values_per_module()

    def _estimate_values_per_module(self) -> np.ndarray:
        """:meth:`estimate_values` module by module (the reference twin of the packed path)."""
        parts = []
        for m, (theta, _, _) in zip(self.modules, self._solutions(with_cov=False)):
            rows = estimate_layout(m, self.baseline)[1]
            if m.rls.n_updates == 0:  # no value: the prior is not an estimate
                parts.append(np.full(theta.shape[0] + len(rows), np.nan))
                continue
            parts.append(theta)
            if rows:
                parts.append(np.array([float(w @ theta) for w in rows]))
        return np.concatenate(parts) if parts else np.zeros(0)

    def estimates(self) -> list[ParameterEstimate]:
        """Every parameter, then every identifiable combination, of every bogie and module.

        Per module (S = diag(scale); cov = S C S, P = S P_n S, P0 = S diag(p0) S from the scaled
        solution): std_j = sqrt(cov_jj); a combination w: w theta, sqrt(w^T cov w); settled when
        used, identifiable and resolution sqrt(w^T P w / w^T P0 w) < 0.5, and (:meth:`_judge_online`)
        resolvable by the data with std <= ``estimator.settled_std_relative`` of the reference. Plain estimators are
        solved in one call (:class:`~locomon_edge.core.packed.PackedEstimates`), the records built from flat lists; tracking
        estimators go module by module (:meth:`_estimates_per_module`, the twin: same bits)."""
        if self._packed is not None:
            out = self._packed.records(self.sample_index, [self._reason(m) for m in self.modules])
            self._judge_online(out)
            return out
        return self._estimates_per_module()

    def _judge_online(self, records: list[ParameterEstimate]) -> None:
        """What the data so far resolve, per row, from each plain module's RLS state (in place on
        the records, which the core has just built): a row whose error gain or variance
        inflation (:func:`~locomon_edge.identifiability.near_dependence`) exceeds
        ``estimator.max_error_gain`` / ``max_variance_inflation`` is ``resolvable: false`` with
        the reason and the well-determined combination; a row is settled only when, besides the
        core's test, it is resolvable and its honest std is at most
        ``estimator.settled_std_relative`` of its reference (the information gathered, not the
        time). Rows that are not identifiable or rest on an unobserved DOF keep their static
        reason. Tracking estimators are left as they are."""
        es = self.config.estimator
        a = 0
        for m in self.modules:
            n_rows = len(m.spec.parameters) + len(m.ident.combinations)
            rows = records[a:a + n_rows]
            a += n_rows
            if isinstance(m.rls, TrackingRLS) or m.rls.n_updates == 0:
                for e in rows:
                    e.__dict__["settled"] = False if m.rls.n_updates == 0 else e.settled
                continue
            U, denom, single = self._row_weights(m)
            P = m.rls.P
            kappa, vif = self._online_stats(m, U, P)
            flag_arr = (kappa > es.max_error_gain) | (vif > es.max_variance_inflation)
            corr = posterior_correlation(P) if flag_arr.any() else None
            partner = best_partner(corr) if corr is not None else None
            # plain Python values in the row loop (numpy scalars cost several times more per use)
            flag = flag_arr.tolist()
            std_lim = (es.settled_std_relative * denom).tolist()
            for r, e in enumerate(rows):
                d = e.__dict__
                if flag[r] and d["identifiable"] and d["resolvable"]:
                    d["resolvable"] = False
                    d["resolvable_reason"] = self._unresolved_reason(m, P, corr, int(single[r]), partner,
                                                                     float(kappa[r]), float(vif[r]))
                if d["settled"]:
                    d["settled"] = bool(d["resolvable"] and d["std"] <= std_lim[r])

    def warm_up_kernels(self) -> None:
        """Compile (or load from the numba cache) the kernel that :meth:`estimates` calls only once
        a module has used data (the online judgement), on the first plain module's own arrays, so
        that the argument types are those of the live call (``locomon-edge prime-cache`` runs this:
        the daemon never compiles it while it monitors)."""
        for m in self.modules:
            if isinstance(m.rls, TrackingRLS):
                continue
            U, _, _ = self._row_weights(m)
            self._online_stats(m, U, m.rls.P)
            return

    @staticmethod
    def _online_stats(m: ModuleRuntime, U: np.ndarray, P) -> tuple[np.ndarray, np.ndarray]:
        """(kappa, VIF) per row of module m (:func:`~.fused_kernel.online_row_stats`). The RLS's
        arrays are passed as fresh writable C-contiguous copies (n <= 22: a few hundred
        doubles), so the kernel has one signature whatever views the estimator hands out."""
        kappa, vif = np.empty(U.shape[0]), np.empty(U.shape[0])
        prior = m.rls.stats[RLS_PRIOR_W] * m.rls.prior_info  # a new array already
        ck.online_row_stats(np.array(m.rls.J, np.float64), prior, np.array(P, np.float64),
                            np.array(m.rls.theta, np.float64), np.ascontiguousarray(U, np.float64), kappa, vif)
        return kappa, vif

    def _unresolved_reason(self, m: ModuleRuntime, P, corr, j: int, partner, kappa: float, vif: float) -> str:
        """The text of a row the data do not resolve (see :meth:`_judge_online`)."""
        es = self.config.estimator
        names = m.spec.names
        if vif > es.max_variance_inflation:
            what = f"near-dependent (variance inflation {vif:.3g} > {es.max_variance_inflation:g}"
            what += f", posterior correlation {corr[j, partner[j]]:+.2f} with {names[partner[j]]})" if j >= 0 else ")"
        else:
            what = "weakly determined by the data"
        why = (f"{what}: an error of 0.1 % of the module's output can move it by {0.1 * kappa:.2g} % "
               f"of its reference (error gain {kappa:.3g}, limit {es.max_error_gain:g})")
        if j >= 0:
            combo = well_determined_combination(np.asarray(P), corr, j, names, [p.quantity for p in m.spec.parameters], 0.5)
            if combo:
                why += f"; well determined: {describe_combination(combo)}"
        return why

    def _row_weights(self, m: ModuleRuntime) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per row of module m (parameters, then combinations): u with u^T theta' = value /
        denominator (theta' the RLS's reference-normalised parameters), the denominator (the
        row's reference, or for a contrast, reference near 0, the mean reference of its members)
        and the row's one parameter (-1 for a combination). Built once."""
        cached = m.online_rows
        if cached is not None:
            return cached
        n = len(m.spec.parameters)
        W = [np.eye(n)[j] for j in range(n)] + [c.weights for c in m.ident.combinations]
        U, den = [], []
        for w in W:
            ws = np.asarray(w, float) * m.scale  # weights on theta'
            ref = float(w @ m.reference)
            mag = float(np.sum(np.abs(ws)))
            dn = abs(ref) if abs(ref) > 0.1 * mag else 0.5 * mag
            U.append(ws / dn if dn > 0 else ws)
            den.append(dn)
        U = np.array(U)
        m.online_rows = (U, np.array(den), single_parameter(U))
        return m.online_rows

    def _estimates_per_module(self) -> list[ParameterEstimate]:
        """:meth:`estimates` module by module through the estimators' lazy properties: the
        parameters' rows elementwise over all modules at once, the combinations' quadratic forms
        in one kernel call a module (:func:`~locomon_edge.core.fused_kernel.combination_stats`)."""
        sols = self._solutions()
        si = self.sample_index
        mods = self.modules
        # the parameters' rows of every module at once (elementwise, so the same bits as per module)
        sc = np.concatenate([m.scale for m in mods])
        d0 = (sc * np.concatenate([m.rls.p0 for m in mods])) * sc
        vals_all = np.concatenate([th for th, _, _ in sols])
        stds_all = np.sqrt(np.maximum((np.concatenate([cov.diagonal() for _, cov, _ in sols]) * sc) * sc, 0.0)).tolist()
        ress_all = np.sqrt(np.maximum((np.concatenate([P.diagonal() for _, _, P in sols]) * sc) * sc, 0.0) / d0).tolist()
        vl = vals_all.tolist()
        out = []
        new = object.__new__
        a = 0
        for m, (theta, cov_n, P_n) in zip(mods, sols):
            W, wrows, templates, idents = estimate_layout(m, self.baseline)
            n = theta.shape[0]
            vals, stds, ress = vl[a:a + n], stds_all[a:a + n], ress_all[a:a + n]
            if wrows:
                vals.extend([float(w @ theta) for w in wrows])  # as estimate_values
                sd = np.empty(len(wrows))
                rs = np.empty(len(wrows))
                ck.combination_stats(W, np.ascontiguousarray(cov_n), np.ascontiguousarray(P_n), m.scale, d0[a:a + n], sd, rs)
                stds.extend(sd.tolist())
                ress.extend(rs.tolist())
            a += n
            has_value = m.rls.n_updates > 0
            used = has_value and m.rls.n_updates >= self.min_used_ticks
            frozen = bool(m.frozen)
            reason = self._reason(m)
            for tmpl, ident, v, sd, r in zip(templates, idents, vals, stds, ress):
                e = new(ParameterEstimate)  # filled field by field (see layout.ESTIMATE_FIELDS)
                d = e.__dict__
                d.update(tmpl)
                d["estimate"] = v if has_value else np.nan  # no value: the prior is not an estimate
                d["std"] = sd if has_value else np.nan
                d["settled"] = bool(used and ident and r < 0.5)
                d["sample_index"] = si
                d["frozen"] = frozen
                d["reason"] = reason
                out.append(e)
        self._judge_online(out)
        return out

    def combination_weights(self) -> dict[tuple[str, str, str], tuple[np.ndarray, tuple[str, ...]]]:
        """(bogie, module, name) -> (weights over the module's parameters, parameter names)."""
        out = {}
        for m in self.modules:
            for j, p in enumerate(m.spec.parameters):
                w = np.zeros(len(m.spec.parameters))
                w[j] = 1.0
                out[(m.bogie, m.spec.name, p.name)] = (w, m.spec.names)
            for c in m.ident.combinations:
                out[(m.bogie, m.spec.name, c.name)] = (c.weights, m.spec.names)
        return out

    def reset(self, bogie: str | None = None, module: str | None = None) -> None:
        """Restart the estimators of the matching modules at their prior (filters keep running)."""
        for m in self.modules:
            if (bogie is None or m.bogie == bogie) and (module is None or m.spec.name == module):
                m.rls.reset()
                m.known_acc[...] = 0.0

    # -- checkpoints ---------------------------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        """Flat ``{key: numpy array}`` of all filter and estimator state (``np.savez``-able)."""
        if self.fused:
            self._fused_to_attrs()
        nested = {
            "meta": {"version": STATE_VERSION, "config_hash": self.config.config_hash, "source": self.source,
                     "since_reset": self._since_reset, "started": int(self._started),
                     "sample_index": self.sample_index, "n_ticks": self.n_ticks, "last": self._last.copy()},
            "since_bad": dict(self._since_bad),
            "since_restart": dict(self._since_restart),
            "front": self.front.state_dict(),
            "rls": {m.key: m.rls.state_dict() for m in self.modules},
            "frozen": {m.key: int(m.frozen) for m in self.modules},
            "known": {m.key: m.known_acc.copy() for m in self.modules},
            "gap_run": dict(self._gap_run),
        }
        if self._comp_flat.size:  # only with bearing-compliance modules (layout unchanged without)
            nested["compliance"] = {m.key: m.comp_hist.copy() for m in self.modules if m.comp is not None}
        if self.plausibility is not None:
            nested["plausibility"] = self.plausibility.state_dict()
        return flatten(nested)

    def load_state_dict(self, flat: dict) -> None:
        d = unflatten(flat)
        meta = d["meta"]
        if str(meta["config_hash"]) != self.config.config_hash:
            raise ValueError(f"checkpoint was made with config {meta['config_hash']}, this core runs {self.config.config_hash}")
        if str(meta["source"]) != self.source or int(meta["version"]) != STATE_VERSION:
            raise ValueError(f"checkpoint was made by a different core (source {str(meta['source'])!r}, state version "
                             f"{int(meta['version'])}; this core: {self.source!r}, version {STATE_VERSION})")
        self.front.load_state_dict(restore(d["front"]))
        for m in self.modules:
            m.rls.load_state_dict(restore(d["rls"][m.key]))
            m.frozen = bool(int(d["frozen"][m.key]))
            acc = np.asarray(d["known"][m.key], float)
            if acc.shape != m.known_acc.shape:
                raise ValueError(f"checkpoint known-term state of {m.key} has shape {acc.shape}, expected {m.known_acc.shape}")
            m.known_acc[...] = acc
        for m in self.modules:
            if m.comp is not None:
                h = np.asarray(d.get("compliance", {}).get(m.key, np.zeros(0)), float)
                if h.shape != m.comp_hist.shape:
                    raise ValueError(f"checkpoint bearing-compliance state of {m.key} has shape {h.shape}, expected {m.comp_hist.shape}")
                m.comp_hist[...] = h
        for m in self.modules:
            self._since_bad[m.key] = int(d["since_bad"][m.key])
            self._gap_run[m.key] = int(d["gap_run"][m.key])
        if self.plausibility is not None:
            self.plausibility.load_state_dict(restore(d["plausibility"]))
        self._since_reset = int(meta["since_reset"])
        restarted = d.get("since_restart", {})  # absent before bogies restarted alone: the chain's count
        for m in self.modules:
            self._since_restart[m.key] = int(restarted.get(m.key, self._since_reset))
        self._started = bool(int(meta["started"]))
        self.sample_index = int(meta["sample_index"])
        self.n_ticks = int(meta["n_ticks"])
        self._last[...] = np.asarray(meta["last"], float)
        if self.fused:
            self._attrs_to_fused()


def _resolvability(functionals: np.ndarray, projector: np.ndarray, slots: np.ndarray, ident, dof_names) -> tuple:
    """Per estimate row (the parameters, then the identifiable combinations): (resolvable,
    reason). A deflection (displacement) row whose functional w^T C rests on a DOF the layout does
    not observe is not resolvable: a suspended body's unseen motion is largest at the low
    frequencies that dominate a displacement. A velocity row weighs the band's higher
    frequencies, where that motion is small (in the simulator the paper layout's Csy reads
    within 3 % while its Ksy reads -48...-131 %), so it stays resolvable."""
    rows = [(functionals[j], int(slots[j])) for j in range(len(slots))]  # a parameter's row is its column's functional
    rows += [(c.weights @ functionals, int(slots[c.members[0]])) for c in ident.combinations]
    out = []
    for row, slot in rows:
        missing = unobserved_dofs(row, projector, dof_names) if slot == 0 else ()
        out.append((False, f"deflection needs {', '.join(missing)}, which no sensor of the layout observes")
                   if missing else (True, None))
    return tuple(out)

