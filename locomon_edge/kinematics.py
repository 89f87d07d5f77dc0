"""Sensor channels -> rigid-body accelerations -> element relative motions, and the gravity
correction for tilting horizontal sensors at the right stage of the filter chain.

Rigid-body model (small angles, vehicle coordinates, every body b with 6 DOFs at its cg:
translations x, y, z and rotations roll, pitch, yaw = Theta). A channel on body b at point P
along the body axis d measures the specific force

    s = d . (a_cg + alpha x r) + g (d_y Theta_x - d_x Theta_y),     r = P - cg              (1)

(``d . (alpha x r) = alpha . (r x d)``; the centripetal term is second order; the constant +g
of a vertical axis is removed by the band-pass). A lateral axis sees +g*roll, a longitudinal
one -g*pitch. Stacking the fitted channels: ``s = H a + g G Theta``. The least-squares
(minimum-norm) solution ``a_hat = H^+ s`` recovers every DOF the layout observes; DOFs in the
null space of H are *unobserved* and come out as 0 (the paper's "carbody motion is small").
Any quantity q = c^T a (an element's relative acceleration along its axis, the frame's output
acceleration) is observed iff c lies in the row space of H; :class:`Kinematics` reports which
unobserved DOFs each quantity would need.

Gravity correction. The horizontal channels carry g*Theta, an *angle*, i.e.
the double integral of the angular acceleration. Everything is linear, so with q = M s,
M = C H^+ and the angular accelerations alpha = Q s (Q = the rows of H^+ for the tilting
angles, which in both layouts come from vertical channels only: checked, ``gravity_feedback``):

    q_true = M s - g N Theta,       N = C H^+ G_angles.

The correction must see *exactly* the filter the regressors see. The motion chain makes slot k
= T^(2-k) H_c^2 F [x] (dsp.py). For Theta = T^2 alpha, slot k of Theta is T^(2-k) H_c^2 (T^2 F)
[alpha]: the same chain with its band-pass F replaced by T^2 F, where two of F's zeros at
z = 1 are traded exactly for two trapezoid integrators (:func:`sos_integrate2`). So

    slot_k(q_true) = slot_k(M s) - g N slot_k^(T^2 F)(alpha)

with no approximation: not "band-pass the roll, then band-pass again" (which applies the
filter twice to the correction but once to the signal and leaves a signal-correlated error near
the band edge). T^2 F keeps a zero at z = 1 when F has >= 3 of them (high-pass order >= 3, or
the derivative form), so an accelerometer offset cannot leak through the integrated roll.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from numba import njit

from .dsp import MotionChain
from .filter_design import butter_highpass_sos, butter_lowpass_sos
from .vehicle import G, Body, Vehicle

DOF_NAMES = ("x", "y", "z", "roll", "pitch", "yaw")


class DofIndex:
    """Global DOF vector: 6 DOFs per body, bodies in ``Vehicle.bodies`` order."""

    def __init__(self, vehicle: Vehicle):
        self.bodies = tuple(vehicle.bodies)
        self.offset = {name: 6 * i for i, name in enumerate(self.bodies)}
        self.n = 6 * len(self.bodies)

    def name(self, i: int) -> str:
        return f"{self.bodies[i // 6]}.{DOF_NAMES[i % 6]}"

    def index(self, body: str, dof: str) -> int:
        return self.offset[body] + DOF_NAMES.index(dof)


def point_row(body: Body, point, direction) -> np.ndarray:
    """(6,) coefficients of body DOFs in the motion of ``point`` along ``direction``:
    d . (u_cg + Theta x r) = d . u_cg + Theta . (r x d)."""
    d = np.asarray(direction, dtype=float)
    r = np.asarray(point, dtype=float) - np.asarray(body.cg_m, dtype=float)
    return np.concatenate([d, np.cross(r, d)])


def gravity_row(direction) -> np.ndarray:
    """(6,) coefficients of body angles in the tilt term of (1): g (d_y roll - d_x pitch)."""
    d = np.asarray(direction, dtype=float)
    return np.array([0.0, 0.0, 0.0, G * d[1], -G * d[0], 0.0])


def relative_row(index: DofIndex, vehicle: Vehicle, body_other: str, p_other, body_frame: str, p_frame, u) -> np.ndarray:
    """(n_dof,) functional: motion of body_other at p_other minus body_frame at p_frame, along u."""
    row = np.zeros(index.n)
    o = index.offset[body_other]
    f = index.offset[body_frame]
    row[o : o + 6] += point_row(vehicle.bodies[body_other], p_other, u)
    row[f : f + 6] -= point_row(vehicle.bodies[body_frame], p_frame, u)
    return row


RIGID_KINDS = ("motor_bearing",)  # elements stiff enough to tie their bodies together kinematically


def _rigid_rows(index: DofIndex, vehicle: Vehicle) -> np.ndarray:
    """(n, n_dof) rows of the relative motion along each direction of every RIGID_KINDS element."""
    rows = [relative_row(index, vehicle, e.body_b, e.point_b_m, e.body_a, e.point_a_m, u)
            for e in vehicle.elements if e.kind in RIGID_KINDS for u in e.directions]
    return np.array(rows) if rows else np.zeros((0, index.n))


def sos_integrate2(sos: np.ndarray, fs_hz: float) -> np.ndarray:
    """T^2 F: trade two zeros at z = 1 of the cascade for two trapezoid integrators
    T = dt/2 (1 + z^-1)/(1 - z^-1), exactly (factor (1 - q) -> dt/2 (1 + q), q = z^-1)."""
    sos = np.array(sos, dtype=float, copy=True)
    half_dt = 0.5 / fs_hz
    for _ in range(2):
        best, best_err = -1, np.inf
        for s in range(sos.shape[0]):
            b0, b1, b2 = sos[s, :3]
            err = abs(b0 + b1 + b2) / max(abs(b0) + abs(b1) + abs(b2), 1e-300)
            if err < best_err:
                best, best_err = s, err
        if best < 0 or best_err > 1e-9:
            raise ValueError("sos_integrate2: the cascade needs two zeros at z = 1 (a high-pass of order >= 2)")
        b0, b1, b2 = sos[best, :3]
        # b0 + b1 q + b2 q^2 = (1 - q)(c0 + c1 q): c0 = b0, c1 = -b2
        c0, c1 = b0, -b2
        sos[best, :3] = half_dt * np.array([c0, c0 + c1, c1])
    return sos


def bandpass_sos(band_hz, highpass_order: int, lowpass_order: int, fs_hz: float) -> np.ndarray:
    """Band-pass F as a Butterworth high-pass of ``highpass_order`` cascaded with a low-pass."""
    return np.ascontiguousarray(
        np.vstack([butter_highpass_sos(highpass_order, band_hz[0], fs_hz), butter_lowpass_sos(lowpass_order, band_hz[1], fs_hz)])
    )


@dataclass(frozen=True)
class QuantityObservability:
    name: str
    observed_fraction: float  # |c projected on the row space of H| / |c|
    unobserved_dofs: tuple[str, ...]  # DOFs the quantity needs that no channel sees (taken as 0)


@njit(cache=True)
def csr_apply(x, cols, indptr, indices, data, out, sign, accumulate):
    """out[t, r] (+)= sign * sum_j data[j] * x[t, cols[indices[j]]], j in indptr[r]:indptr[r+1].

    The block-times-matrix product of the kinematics as a sparse numba kernel: BLAS would do it
    faster on an idle machine, but its thread pool can stall for milliseconds when the few cores
    of an on-board computer are busy, and each row of these matrices has only a few nonzeros."""
    n_t = x.shape[0]
    n_r = indptr.shape[0] - 1
    for t in range(n_t):
        for r in range(n_r):
            acc = 0.0
            for j in range(indptr[r], indptr[r + 1]):
                acc += data[j] * x[t, cols[indices[j]]]
            if accumulate:
                out[t, r] += sign * acc
            else:
                out[t, r] = sign * acc


class Csr:
    """A dense (n_rows, n_in) matrix in CSR form for :func:`csr_apply`; ``cols`` maps its input
    index to a column of the block it is applied to."""

    def __init__(self, A: np.ndarray, cols=None):
        A = np.asarray(A, dtype=float)
        self.shape = A.shape
        self.cols = np.ascontiguousarray(np.arange(A.shape[1]) if cols is None else cols, dtype=np.int64)
        nz = [np.nonzero(row)[0] for row in A]
        self.indptr = np.concatenate([[0], np.cumsum([len(z) for z in nz])]).astype(np.int64)
        self.indices = np.concatenate(nz).astype(np.int64) if nz and self.indptr[-1] else np.zeros(0, np.int64)
        self.data = np.concatenate([A[i, z] for i, z in enumerate(nz)]) if self.indptr[-1] else np.zeros(0)

    def apply(self, x: np.ndarray, out: np.ndarray | None = None, sign: float = 1.0, accumulate: bool = False):
        x = np.ascontiguousarray(x, dtype=np.float64)
        if out is None:
            out = np.empty((x.shape[0], self.shape[0]))
        csr_apply(x, self.cols, self.indptr, self.indices, self.data, out, float(sign), bool(accumulate))
        return out


def _clean(A: np.ndarray, rtol: float = 1e-12) -> np.ndarray:
    """Zero the pseudo-inverse's rounding dust (|a| < rtol * row max): dust would feed the IIR
    states values that decay into denormal numbers, which are far slower to compute with."""
    A = np.array(A, dtype=float)
    if A.size:
        tol = rtol * np.max(np.abs(A), axis=1, keepdims=True)
        A[np.abs(A) < tol] = 0.0
    return A


class Kinematics:
    """Precomputed matrices from the fitted channels to quantities q = C a.

    ``functionals`` (n_q, n_dof) rows c_i over :class:`DofIndex`; ``names`` one per row.
    ``channel_mask`` (n_channels_all,) bool: which channels to use (default: the fitted ones).
    """

    def __init__(self, vehicle: Vehicle, functionals: np.ndarray, names, channel_mask=None, rcond: float = 1e-9):
        self.vehicle = vehicle
        self.index = DofIndex(vehicle)
        C = np.atleast_2d(np.asarray(functionals, dtype=float))
        if C.shape[1] != self.index.n:
            raise ValueError(f"functionals must have {self.index.n} columns (got {C.shape})")
        self.names = tuple(names)
        chans = vehicle.channels_all
        mask = np.array([c.fitted for c in chans]) if channel_mask is None else np.asarray(channel_mask, bool)
        self.used = np.nonzero(mask)[0]
        self.n_channels_all = len(chans)
        H = np.zeros((self.used.size, self.index.n))
        Gm = np.zeros_like(H)
        Hd = np.zeros_like(H)
        for r, ci in enumerate(self.used):
            c = chans[ci]
            o = self.index.offset[c.body]
            # commissioning: the reading is gain * (1) at the surveyed point along the commissioned axis
            # (Channel.installed_m, installed_axis), so the rows carry the measured gain and H^+ divides by it
            H[r, o : o + 6] = c.gain * point_row(vehicle.bodies[c.body], c.installed_m, c.installed_axis)
            Gm[r, o : o + 6] = c.gain * gravity_row(c.installed_axis)
            Hd[r, o : o + 6] = point_row(vehicle.bodies[c.body], c.point_m, c.direction)
        self.H = H
        Hdp = np.linalg.pinv(Hd, rcond=rcond) if H.size else np.zeros((self.index.n, 0))
        proj = Hdp @ Hd  # projector on the design row space (observed DOF space)
        # what the layout observes is a property of its design rows: a commissioning record's gains
        # and millimetre offsets change H^+ H by ~1e-3, which must not read as "unobserved motion"
        self.design_projector = proj
        if np.array_equal(H, Hd):
            self.Hp = Hdp
        else:
            # calibrated rows, solved within the design's observed DOF space: millimetre survey offsets
            # must not make a DOF the layout cannot see "observed" through a tiny singular value. An
            # offset sensor also reads unobserved DOFs (a motor's roll and pitch beside its one vertical
            # channel): those are completed from the observed ones through the stiff motor bearings
            # (relative motion 0 at each bearing), a = T a_obs, so the offset is accounted for.
            T = proj @ np.eye(self.index.n)
            K = _rigid_rows(self.index, vehicle)
            if K.size:
                U = np.eye(self.index.n) - proj
                T = proj - U @ np.linalg.pinv(K @ U, rcond=1e-9) @ K @ proj
            self.Hp = T @ np.linalg.pinv(H @ T, rcond=rcond)
        self.observed_dof = np.diag(proj) > 1.0 - 1e-6  # fully observed (not only in a combination)
        if np.array_equal(H, Hd):
            # design rows: a quantity that needs DOFs no channel resolves but the stiff motor bearings
            # tie to observed ones (a motor's moment balance about its axle needs its pitch) is
            # completed through them, C -> C T (the calibrated path's T is already in Hp). Only such
            # rows change; every other row is used as given (bit-identical).
            K = _rigid_rows(self.index, vehicle)
            if K.size:
                U = np.eye(self.index.n) - proj
                T = proj - U @ np.linalg.pinv(K @ U, rcond=1e-9) @ K @ proj
                dC = C @ (T - proj)  # what the completion adds to each row
                rows = np.nonzero(np.abs(dC).max(axis=1) > 1e-9 * np.maximum(np.abs(C).max(axis=1), 1e-300))[0]
                if rows.size:
                    C = C.copy()
                    C[rows] = C[rows] @ T
        self.C = C
        self.M = _clean(C @ self.Hp)  # (n_q, n_used)
        # tilting angles seen by the fitted horizontal channels that some quantity needs
        angle = np.nonzero(np.any(np.abs(Gm) > 0, axis=0))[0]
        N = _clean(C @ self.Hp @ Gm[:, angle])
        keep = np.any(N != 0, axis=0) & self.observed_dof[angle]
        self.angle_dofs = angle[keep]
        Ga = Gm[:, self.angle_dofs]
        self.Q = _clean(self.Hp[self.angle_dofs, :])  # (n_ang, n_used): angular accelerations
        self.N = N[:, keep]  # (n_q, n_ang), includes g
        self._M = Csr(self.M, self.used)  # applied to full channel blocks
        self._Q = Csr(self.Q, self.used)
        self._N = Csr(self.N)
        # gravity entering the angle estimates themselves (0 when angles come from vertical channels)
        fb = self.Q @ Ga
        self.gravity_feedback = float(np.max(np.abs(fb))) / G if fb.size else 0.0
        self.quantities = []
        null = np.eye(self.index.n) - proj
        for i, name in enumerate(self.names):
            c = C[i]
            norm = np.linalg.norm(c)
            resid = c @ null
            frac = 1.0 - np.linalg.norm(resid) / norm if norm > 0 else 1.0
            unobs = tuple(self.index.name(j) for j in np.nonzero(np.abs(resid) > 1e-6 * max(norm, 1e-12))[0]
                          if not self.observed_dof[j])
            self.quantities.append(QuantityObservability(name, float(frac), unobs))

    @property
    def M_sparse(self) -> Csr:
        """:attr:`M` in sparse rows over the used channels (as :meth:`accelerations` applies it)."""
        return self._M

    @property
    def Q_sparse(self) -> Csr:
        """:attr:`Q` in sparse rows over the used channels (the angular accelerations)."""
        return self._Q

    @property
    def N_sparse(self) -> Csr:
        """:attr:`N` in sparse rows over the angles (the gravity correction)."""
        return self._N

    @property
    def unobserved_dofs(self) -> tuple[str, ...]:
        """Body DOFs no fitted channel sees (wholly or as part of a combination)."""
        return tuple(self.index.name(j) for j in range(self.index.n) if not self.observed_dof[j])

    def _block(self, values) -> np.ndarray:
        v = np.asarray(values, dtype=float)
        if v.ndim != 2 or v.shape[1] != self.n_channels_all:
            raise ValueError(f"channel block must have shape (n_ticks, {self.n_channels_all}) (got {v.shape})")
        return v[:, self.used]

    def body_accelerations(self, values) -> np.ndarray:
        """(n_ticks, n_dof) least-squares rigid-body accelerations (unobserved DOFs 0; horizontal
        ones still carry g * tilt)."""
        return self._block(values) @ self.Hp.T

    def _check(self, values) -> np.ndarray:
        v = np.ascontiguousarray(values, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != self.n_channels_all:
            raise ValueError(f"channel block must have shape (n_ticks, {self.n_channels_all}) (got {v.shape})")
        return v

    def accelerations(self, values) -> np.ndarray:
        """(n_ticks, n_q) quantities q = C H^+ s (before the gravity correction)."""
        return self._M.apply(self._check(values))

    def angular_accelerations(self, values) -> np.ndarray:
        """(n_ticks, n_ang) angular accelerations of the tilting angles (``angle_dofs``)."""
        return self._Q.apply(self._check(values))

    def subtract_gravity(self, slot: np.ndarray, angle_slot: np.ndarray) -> None:
        """slot -= angle_slot @ N.T, in place (the filtered-domain gravity correction)."""
        self._N.apply(angle_slot, slot, -1.0, True)


class MotionFrontEnd:
    """Channel blocks -> the three filtered slots of every quantity, gravity corrected.

    slot 0/1/2 = displacement/velocity/acceleration (plain form) or velocity/acceleration/jerk
    (derivative form) of H[q], H the common filter of :class:`~locomon_edge.dsp.MotionChain`.
    The chain is linear and time-invariant, so it runs on the fitted channels (``kin.used``,
    fewer than the quantities) and the kinematics after it: slot_k(q) = M slot_k(s)
    (``chain`` has one channel per used channel). ``process(values)`` returns views valid
    until the next call.
    """

    def __init__(self, kin: Kinematics, fs_hz: float, band_hz, highpass_order: int, lowpass_order: int,
                 leak_corner_hz: float, derivative: bool, gravity_correction: bool):
        self.kin = kin
        self.fs_hz = float(fs_hz)
        base = bandpass_sos(band_hz, highpass_order, lowpass_order, fs_hz)
        self.chain = MotionChain(kin.used.size, fs_hz, band_hz, max(highpass_order, lowpass_order), leak_corner_hz,
                                 derivative, sos=base)
        self.gravity = bool(gravity_correction) and kin.angle_dofs.size > 0
        self.gchain = None
        if self.gravity:
            self.gchain = MotionChain(kin.angle_dofs.size, fs_hz, band_hz, max(highpass_order, lowpass_order),
                                      leak_corner_hz, False, sos=sos_integrate2(self.chain.sos, fs_hz))
        self._m_local = Csr(kin.M)  # M over the used channels' own index (the chain's columns)
        self._out = np.zeros((3, 0, len(kin.names)))

    @property
    def slot_names(self):
        return self.chain.slot_names

    def settling_time_s(self, tol: float) -> float:
        """Settling of the main chain after a restart. The gravity chain restarts at rest (zero
        angular acceleration, its mean), so only its response to the first ticks' roll enters,
        which the main chain's settling time covers for the band-limited part."""
        return self.chain.settling_time_s(tol)

    def reset(self, values0=None) -> None:
        """Restart the filters; with a first channel row, in the steady state of that constant input."""
        if values0 is None:
            self.chain.reset()
            if self.gchain is not None:
                self.gchain.reset()
            return
        row = self.kin._check(np.asarray(values0, dtype=float)[None, :])
        self.chain.reset(row[0, self.kin.used])
        if self.gchain is not None:
            self.gchain.reset()  # angular accelerations have zero mean: start at rest

    def process(self, values):
        values = self.kin._check(values)
        n = values.shape[0]
        if self._out.shape[1] < n:
            self._out = np.zeros((3, max(n, 2 * self._out.shape[1]), len(self.kin.names)))
        c = self.chain.process(np.ascontiguousarray(values[:, self.kin.used]))
        s0, s1, s2 = (self._m_local.apply(c[k], self._out[k, :n]) for k in range(3))
        if self.gchain is not None:
            alpha = np.ascontiguousarray(self.kin.angular_accelerations(values))
            g0, g1, g2 = self.gchain.process(alpha)
            self.kin.subtract_gravity(s0, g0)
            self.kin.subtract_gravity(s1, g1)
            self.kin.subtract_gravity(s2, g2)
        return s0, s1, s2

    def state_dict(self) -> dict:
        d = {"chain": self.chain.state_dict()}
        if self.gchain is not None:
            d["gchain"] = self.gchain.state_dict()
        return d

    def load_state_dict(self, d: dict) -> None:
        self.chain.load_state_dict(d["chain"])
        if self.gchain is not None:
            self.gchain.load_state_dict(d["gchain"])
