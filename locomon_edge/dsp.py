"""Causal signal chain: SOS IIR filters, leaky trapezoid integrators and the motion chain.

All kernels are ``@njit(cache=True)``, work on a block of ticks ``x[n_ticks, n_channels]``,
update their state arrays in place and write into a preallocated output. The tests check
each kernel against its interpreted form (``kernel.py_func``), against ``scipy.signal.sosfilt``
and against the stage-by-stage oracle in ``tests/oracles/dsp.py``. The classes own the arrays
and offer ``reset``/``state_dict``/``load_state_dict`` for checkpoints.

Motion chain design: identical filtering of regressors and output
-----------------------------------------------------------------
The regression of one module is ``Y = X theta`` with Y = M * a_body and the columns of X
relative displacements D and velocities V. It is linear, so a common LTI filter H applied
to Y *and to every column of X* leaves theta unchanged:  H[Y] = H[X] theta. What must not
happen is that D, V and A see *different* filters. From an acceleration ``a`` the chain builds, with

    F(z)   the band-pass (Butterworth SOS; zeros at z = 1 remove DC, bias and quasi-static
           parts; zeros at z = -1 remove flexible / local modes above the band),
    T(z)   = dt/2 (1 + z^-1)/(1 - z^-1)           trapezoid integrator (bilinear 1/s),
    Tl(z)  = dt/2 (1 + z^-1)/(1 - a z^-1)          leaky trapezoid, a = exp(-2 pi f_c dt),
    Hc(z)  = (1 - z^-1)/(1 - a z^-1) = Tl / T      the leak's own first-order high-pass,

and u = F[a]:

    slot 0 (displacement)  d = Tl[Tl[u]]  = Hc^2 F T^2 [a]
    slot 1 (velocity)      v = Hc[Tl[u]]  = Hc^2 F T   [a]
    slot 2 (acceleration)  A = Hc[Hc[u]]  = Hc^2 F     [a]

so all three are T^2, T, 1 of the *same* filtered signal ``H[a]`` with H = Hc^2 F: the
displacement path gets two leaks (drift control, stable for any f_c > 0), and the velocity
and acceleration paths get the same leak factors as explicit first-order high-passes. This
is an exact identity of transfer functions, not an approximation (tested). The only
approximation left is T ~ 1/s: trapezoid's warping is a real factor (no phase error)
(w dt/2)/tan(w dt/2) ~ 1 - (w dt)^2/12, i.e. 0.033 % at 10 Hz and 0.13 % at 20 Hz, 1 kHz.

Quasi-static rejection: seen from the displacement, H[d] = Hc^2 F [d''] has a high-pass of
order ``order + 2`` (F's ``order`` zeros at z = 1 plus the two leak factors), so curving,
cant and traction/braking offsets (steps and ramps in displacement, constants in acceleration
such as gravity or sensor bias) do not reach any slot. The chain is linear, so the difference
of two channels' outputs equals the output of their difference (to rounding): relative
motions may be formed before or after the chain.

Derivative form (paper Fig. 4): differentiate every regressor and the output once. The chain
does this "one integration fewer": the band-pass F is replaced by F' = S F, where
S = 2/dt (1 - z^-1)/(1 + z^-1) is the *exact inverse* of T (bilinear differentiator). S alone
has a pole at Nyquist, but F's low-pass skirt has a zero at z = -1 that cancels it, so F'
is an ordinary stable SOS (:func:`locomon_edge.filter_design.sos_differentiate`). The same
chain then yields slot 0 = velocity, slot 1 = acceleration, slot 2 = jerk, all equal to
T^1, T^0, T^-1 of the same H[a]. A causal first difference (1 - z^-1)/dt of all three slots
would be as consistent (a common filter) but adds a half-sample delay and still needs the
double integral; with S the chain is exactly the plain chain shifted by one power of T,
integrates once less (less integrated sensor noise, the point of the derivative form) and
warps like the plain chain.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .filter_design import butter_bandpass_sos, sos_differentiate, sosfilt_zi

__all__ = [
    "sos_filter_block",
    "first_order_block",
    "chain_tick",
    "motion_chain_block",
    "SosFilter",
    "Integrator",
    "MotionChain",
]


# --------------------------------------------------------------------------------------
# kernels
# --------------------------------------------------------------------------------------


@njit(cache=True)
def sos_filter_block(sos, state, x, y):
    """DF-II-transposed SOS cascade over a block, in place.

    sos (n_sections, 6) with a0 = 1; state (n_sections, n_channels, 2); x, y (n_ticks,
    n_channels), y may be x. Per section: out = b0 v + z0; z0 = b1 v - a1 out + z1;
    z1 = b2 v - a2 out (scipy's sosfilt recursion).
    """
    n_ticks, n_ch = x.shape
    n_sec = sos.shape[0]
    for t in range(n_ticks):
        for c in range(n_ch):
            y[t, c] = x[t, c]
        for s in range(n_sec):
            b0 = sos[s, 0]
            b1 = sos[s, 1]
            b2 = sos[s, 2]
            a1 = sos[s, 4]
            a2 = sos[s, 5]
            for c in range(n_ch):
                v = y[t, c]
                out = b0 * v + state[s, c, 0]
                state[s, c, 0] = b1 * v - a1 * out + state[s, c, 1]
                state[s, c, 1] = b2 * v - a2 * out
                y[t, c] = out


@njit(cache=True)
def first_order_block(coef, state, x, y):
    """First-order section y[n] = b0 x[n] + b1 x[n-1] + a y[n-1] over a block, in place.

    coef = (b0, b1, a); state (n_channels, 2) = (x[n-1], y[n-1]); x, y (n_ticks, n_channels).
    Leaky trapezoid integrator: (dt/2, dt/2, a); its high-pass Hc: (1, -1, a).
    """
    n_ticks, n_ch = x.shape
    b0 = coef[0]
    b1 = coef[1]
    a = coef[2]
    for t in range(n_ticks):
        for c in range(n_ch):
            xn = x[t, c]
            yn = b0 * xn + b1 * state[c, 0] + a * state[c, 1]
            state[c, 0] = xn
            state[c, 1] = yn
            y[t, c] = yn


@njit(cache=True)
def chain_tick(n_ch, x, sos, zs, integ, hp, fo, o0, o1, o2, i):
    """One tick of the motion chain over channels 0..n_ch-1 (the body of
    :func:`motion_chain_block`, shared with the core's fused kernel): x (n_ch,) in, overwritten
    with the band-passed u; o0/o1/o2 (n_ch, >i) receive Tl Tl u, Hc Tl u, Hc Hc u in column i
    (a transposed view of tick-major outputs, or the kernel's channel-major chunk). States in the
    tick-local layouts zs (n_sections, 2, n_ch) (:func:`states_to_local`) and fo (6, n_ch)
    (:func:`fo_to_local`), so that every loop runs along contiguous channels."""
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
    u0 = fo[0]  # the five first-order stages' distinct states (fo_to_local)
    v10 = fo[1]
    d0 = fo[2]
    vel0 = fo[3]
    w0 = fo[4]
    acc0 = fo[5]
    for c in range(n_ch):
        u = x[c]
        v1 = gi0 * u + gi1 * u0[c] + ai * v10[c]  # Tl(u)
        d = gi0 * v1 + gi1 * v10[c] + ai * d0[c]  # Tl(Tl u)
        vel = gh0 * v1 + gh1 * v10[c] + ah * vel0[c]  # Hc(Tl u)
        w = gh0 * u + gh1 * u0[c] + ah * w0[c]  # Hc(u)
        acc = gh0 * w + gh1 * w0[c] + ah * acc0[c]  # Hc(Hc u)
        u0[c] = u
        v10[c] = v1
        d0[c] = d
        vel0[c] = vel
        w0[c] = w
        acc0[c] = acc
        o0[c, i] = d
        o1[c, i] = vel
        o2[c, i] = acc


@njit(cache=True)
def states_to_local(state, local):
    """(a, n_ch, 2) (the classes' state layout) -> (a, 2, n_ch) (:func:`chain_tick`'s)."""
    for a in range(state.shape[0]):
        for c in range(state.shape[1]):
            local[a, 0, c] = state[a, c, 0]
            local[a, 1, c] = state[a, c, 1]


@njit(cache=True)
def states_from_local(local, state):
    """Inverse of :func:`states_to_local`."""
    for a in range(state.shape[0]):
        for c in range(state.shape[1]):
            state[a, c, 0] = local[a, 0, c]
            state[a, c, 1] = local[a, 1, c]


@njit(cache=True)
def fo_to_local(fo_state, local):
    """fo_state (5, n_ch, 2) -> local (6, n_ch): the chain's five first-order stages hold only six
    distinct values, (x[n-1], y[n-1]) = Tl(u): (u, v1), Tl(v1): (v1, d), Hc(v1): (v1, vel),
    Hc(u): (u, w), Hc(w): (w, acc); local rows u, v1, d, vel, w, acc (at n-1)."""
    for c in range(fo_state.shape[1]):
        local[0, c] = fo_state[0, c, 0]
        local[1, c] = fo_state[0, c, 1]
        local[2, c] = fo_state[1, c, 1]
        local[3, c] = fo_state[2, c, 1]
        local[4, c] = fo_state[3, c, 1]
        local[5, c] = fo_state[4, c, 1]


@njit(cache=True)
def fo_from_local(local, fo_state):
    """Inverse of :func:`fo_to_local` (the duplicated values written to each stage)."""
    for c in range(fo_state.shape[1]):
        fo_state[0, c, 0] = local[0, c]
        fo_state[0, c, 1] = local[1, c]
        fo_state[1, c, 0] = local[1, c]
        fo_state[1, c, 1] = local[2, c]
        fo_state[2, c, 0] = local[1, c]
        fo_state[2, c, 1] = local[3, c]
        fo_state[3, c, 0] = local[0, c]
        fo_state[3, c, 1] = local[4, c]
        fo_state[4, c, 0] = local[4, c]
        fo_state[4, c, 1] = local[5, c]


@njit(cache=True)
def motion_chain_block(sos, sos_state, integ, hp, fo_state, x, out0, out1, out2):
    """Fused motion chain over a block (see module docstring), in place: :func:`chain_tick`
    tick by tick.

    sos_state (n_sections, n_ch, 2); integ = (dt/2, dt/2, a) leaky trapezoid; hp = (1, -1, a);
    fo_state (5, n_ch, 2) = states of [Tl(u), Tl(Tl u), Hc(Tl u), Hc(u), Hc(Hc u)] as
    (x[n-1], y[n-1]). Outputs: out0 = Tl Tl u, out1 = Hc Tl u, out2 = Hc Hc u.
    """
    n_ticks, n_ch = x.shape
    zs = np.empty((sos.shape[0], 2, n_ch))
    fo = np.empty((6, n_ch))
    u = np.empty(n_ch)
    o0, o1, o2 = out0.T, out1.T, out2.T
    states_to_local(sos_state, zs)
    fo_to_local(fo_state, fo)
    for t in range(n_ticks):
        for c in range(n_ch):
            u[c] = x[t, c]
        chain_tick(n_ch, u, sos, zs, integ, hp, fo, o0, o1, o2, t)
    states_from_local(zs, sos_state)
    fo_from_local(fo, fo_state)


# --------------------------------------------------------------------------------------
# classes
# --------------------------------------------------------------------------------------


def _as_block(x, n_channels: int, what: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1 and n_channels == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[1] != n_channels:
        raise ValueError(f"{what}: expected a block of shape (n_ticks, {n_channels}), got {x.shape}")
    return np.ascontiguousarray(x)


class _Buffers:
    """Output buffers reused across calls, grown on demand."""

    def __init__(self, n_out: int, n_channels: int):
        self._n_out = n_out
        self._n_ch = n_channels
        self._buf = np.empty((n_out, 0, n_channels))

    def get(self, n_ticks: int) -> np.ndarray:
        if self._buf.shape[1] < n_ticks:
            self._buf = np.empty((self._n_out, max(n_ticks, 2 * self._buf.shape[1]), self._n_ch))
        return self._buf[:, :n_ticks, :]


class SosFilter:
    """Streaming SOS IIR filter over ``n_channels`` (DF-II transposed, scipy's sosfilt).

    ``process(x)`` returns a view of an internal buffer valid until the next call (copy it
    to keep it).
    """

    def __init__(self, sos, n_channels: int):
        sos = np.ascontiguousarray(np.asarray(sos, dtype=np.float64))
        if sos.ndim != 2 or sos.shape[1] != 6 or sos.shape[0] < 1:
            raise ValueError(f"sos must have shape (n_sections, 6), got {sos.shape}")
        if not np.allclose(sos[:, 3], 1.0):
            sos = sos / sos[:, 3:4]
        if int(n_channels) < 1:
            raise ValueError(f"n_channels must be >= 1 (got {n_channels!r})")
        self.sos = sos
        self.n_channels = int(n_channels)
        self.state = np.zeros((sos.shape[0], self.n_channels, 2))
        self._zi = sosfilt_zi(sos)
        self._buf = _Buffers(1, self.n_channels)

    def process(self, x) -> np.ndarray:
        x = _as_block(x, self.n_channels, "SosFilter.process")
        y = self._buf.get(x.shape[0])[0]
        sos_filter_block(self.sos, self.state, x, y)
        return y

    def reset(self) -> None:
        """Zero state (output as if the input had been 0 forever)."""
        self.state[...] = 0.0

    def reset_to_steady(self, x0) -> None:
        """State of a filter that has seen the constant input ``x0`` (per channel) forever."""
        x0 = np.broadcast_to(np.asarray(x0, dtype=np.float64), (self.n_channels,))
        self.state[...] = self._zi[:, None, :] * x0[None, :, None]

    def state_dict(self) -> dict:
        return {"sos": self.sos.copy(), "state": self.state.copy()}

    def load_state_dict(self, d: dict) -> None:
        if not np.array_equal(np.asarray(d["sos"]), self.sos):
            raise ValueError("SosFilter.load_state_dict: checkpoint was made with different coefficients")
        st = np.asarray(d["state"], dtype=np.float64)
        if st.shape != self.state.shape:
            raise ValueError(f"SosFilter.load_state_dict: state shape {st.shape} != {self.state.shape}")
        self.state[...] = st


def leak_coefficient(leak_corner_hz: float, dt_s: float) -> float:
    """a = exp(-2 pi f_c dt); f_c = 0 gives a = 1 (pure trapezoid)."""
    if leak_corner_hz < 0 or not math.isfinite(leak_corner_hz):
        raise ValueError(f"leak corner must be >= 0 Hz (got {leak_corner_hz!r})")
    return math.exp(-2.0 * math.pi * leak_corner_hz * dt_s)


class Integrator:
    """Leaky trapezoid integrator y[n] = a y[n-1] + dt/2 (x[n] + x[n-1]), a = exp(-2 pi f_c dt).

    ``leak_corner_hz = 0`` gives the pure trapezoid rule (drifts on any offset).
    """

    def __init__(self, n_channels: int, dt_s: float, leak_corner_hz: float):
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0 (got {dt_s!r})")
        self.n_channels = int(n_channels)
        self.dt_s = float(dt_s)
        self.leak_corner_hz = float(leak_corner_hz)
        a = leak_coefficient(leak_corner_hz, dt_s)
        self.coef = np.array([dt_s / 2.0, dt_s / 2.0, a])
        self.state = np.zeros((self.n_channels, 2))
        self._buf = _Buffers(1, self.n_channels)

    def process(self, x) -> np.ndarray:
        x = _as_block(x, self.n_channels, "Integrator.process")
        y = self._buf.get(x.shape[0])[0]
        first_order_block(self.coef, self.state, x, y)
        return y

    def reset(self) -> None:
        self.state[...] = 0.0

    def state_dict(self) -> dict:
        return {"coef": self.coef.copy(), "state": self.state.copy()}

    def load_state_dict(self, d: dict) -> None:
        if not np.array_equal(np.asarray(d["coef"]), self.coef):
            raise ValueError("Integrator.load_state_dict: checkpoint was made with different dt / leak")
        self.state[...] = np.asarray(d["state"], dtype=np.float64)


class MotionChain:
    """Accelerations -> (slot0, slot1, slot2) band-passed through one common filter H.

    Plain form: (displacement [m], velocity [m/s], acceleration [m/s^2]).
    Derivative form: (velocity, acceleration, jerk [m/s^3]) — every slot differentiated once.
    A regression module takes its stiffness columns from slot 0, damping columns from
    slot 1 and its output (mass * body acceleration) from slot 2 of the *same* chain
    configuration. See the module docstring for the filter algebra.

    Parameters: ``n_channels``; ``fs_hz`` sampling rate; ``band_hz = (low, high)`` band-pass
    corners; ``order`` Butterworth prototype order of the band-pass (high-pass and low-pass
    skirts each of this order); ``leak_corner_hz`` f_c of the leaky integrators (drift control,
    > 0, well below ``low``); ``derivative`` selects the derivative form; ``sos`` overrides
    the band-pass design (precomputed coefficients).
    """

    def __init__(
        self,
        n_channels: int,
        fs_hz: float,
        band_hz=(0.5, 20.0),
        order: int = 2,
        leak_corner_hz: float = 0.1,
        derivative: bool = False,
        sos=None,
    ):
        if not fs_hz > 0:
            raise ValueError(f"fs_hz must be > 0 (got {fs_hz!r})")
        if not leak_corner_hz > 0:
            raise ValueError(f"leak_corner_hz must be > 0 for drift control (got {leak_corner_hz!r})")
        self.n_channels = int(n_channels)
        self.fs_hz = float(fs_hz)
        self.dt_s = 1.0 / self.fs_hz
        self.band_hz = (float(band_hz[0]), float(band_hz[1]))
        self.order = int(order)
        self.leak_corner_hz = float(leak_corner_hz)
        self.derivative = bool(derivative)
        base = butter_bandpass_sos(order, band_hz[0], band_hz[1], fs_hz) if sos is None else np.asarray(sos, float)
        self.bandpass_sos = np.ascontiguousarray(base)
        self.sos = np.ascontiguousarray(sos_differentiate(base, fs_hz) if self.derivative else base)
        a = leak_coefficient(leak_corner_hz, self.dt_s)
        self.integ = np.array([self.dt_s / 2.0, self.dt_s / 2.0, a])
        self.hp = np.array([1.0, -1.0, a])
        self.sos_state = np.zeros((self.sos.shape[0], self.n_channels, 2))
        self.fo_state = np.zeros((5, self.n_channels, 2))
        self._zi = sosfilt_zi(self.sos)
        self._buf = _Buffers(3, self.n_channels)
        self.n_ticks = 0  # ticks processed since reset
        self._impulse = None

    @property
    def zi(self) -> np.ndarray:
        """(n_sections, 2) steady state of :attr:`sos` for a unit step (``sosfilt_zi``): a (re)start
        at value x0 sets each section's state to ``zi * x0``."""
        return self._zi

    @property
    def slot_names(self) -> tuple[str, str, str]:
        return ("velocity", "acceleration", "jerk") if self.derivative else ("displacement", "velocity", "acceleration")

    def process(self, acc):
        """acc (n_ticks, n_channels) [m/s^2] -> (slot0, slot1, slot2), views of internal buffers
        valid until the next call."""
        x = _as_block(acc, self.n_channels, "MotionChain.process")
        buf = self._buf.get(x.shape[0])
        motion_chain_block(self.sos, self.sos_state, self.integ, self.hp, self.fo_state, x, buf[0], buf[1], buf[2])
        self.n_ticks += x.shape[0]
        return buf[0], buf[1], buf[2]

    def reset(self, acc0=None) -> None:
        """Zero state; with ``acc0`` (per channel) the band-pass starts in the steady state of
        the constant input acc0 (e.g. gravity on a vertical sensor), so that no step transient
        enters the integrators."""
        self.fo_state[...] = 0.0
        if acc0 is None:
            self.sos_state[...] = 0.0
        else:
            x0 = np.broadcast_to(np.asarray(acc0, dtype=np.float64), (self.n_channels,))
            self.sos_state[...] = self._zi[:, None, :] * x0[None, :, None]
        self.n_ticks = 0

    def impulse_response(self, n_ticks: int | None = None) -> np.ndarray:
        """(3, n_ticks) responses of the three slots to a unit acceleration impulse at tick 0."""
        if n_ticks is None:
            n_ticks = int(20.0 * self.fs_hz / (2.0 * math.pi * min(self.leak_corner_hz, self.band_hz[0]))) + 1
        if self._impulse is not None and self._impulse.shape[1] == n_ticks:
            return self._impulse
        x = np.zeros((n_ticks, 1))
        x[0, 0] = 1.0
        out = np.zeros((3, n_ticks, 1))
        motion_chain_block(
            self.sos, np.zeros((self.sos.shape[0], 1, 2)), self.integ, self.hp, np.zeros((5, 1, 2)), x, out[0], out[1], out[2]
        )
        self._impulse = out[:, :, 0]
        return self._impulse

    def settling_time_s(self, tol: float = 1e-3) -> float:
        """Time after which every slot's impulse response stays below ``tol`` times its peak:
        gate the estimator (weight 0) for this long after a reset."""
        h = self.impulse_response()
        last = 0
        for row in h:
            big = np.nonzero(np.abs(row) > tol * np.max(np.abs(row)))[0]
            last = max(last, int(big[-1]) if big.size else 0)
        return (last + 1) * self.dt_s

    def noise_gain(self) -> np.ndarray:
        """G (3, 3): for white acceleration noise of variance s2 per sample on a channel, the
        covariance of its (slot_i, slot_j) outputs is s2 * G[i, j] (sum of h_i h_j): how sensor
        noise reaches the regressor noise covariance that bias compensation subtracts."""
        h = self.impulse_response()
        return h @ h.T

    def state_dict(self) -> dict:
        return {
            "sos": self.sos.copy(),
            "integ": self.integ.copy(),
            "sos_state": self.sos_state.copy(),
            "fo_state": self.fo_state.copy(),
            "n_ticks": int(self.n_ticks),
        }

    def load_state_dict(self, d: dict) -> None:
        if not (np.array_equal(np.asarray(d["sos"]), self.sos) and np.array_equal(np.asarray(d["integ"]), self.integ)):
            raise ValueError("MotionChain.load_state_dict: checkpoint was made with a different filter configuration")
        for name in ("sos_state", "fo_state"):
            arr = np.asarray(d[name], dtype=np.float64)
            if arr.shape != getattr(self, name).shape:
                raise ValueError(f"MotionChain.load_state_dict: {name} shape {arr.shape} != {getattr(self, name).shape}")
            getattr(self, name)[...] = arr
        self.n_ticks = int(d["n_ticks"])
