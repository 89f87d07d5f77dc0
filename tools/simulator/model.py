"""The rigid-body model of the locomotive: arrays built from the vehicle config, and numba kernels.

Bodies (15): carbody, per bogie a frame, three wheelsets, three traction motors. Each body has 6
generalised coordinates at its cg, q = (x, y, z, roll, pitch, yaw), small angles, *relative to its
own track-following frame* (the design track at the body's nominal position along the route, canted
with the track). A wheelset's pitch is its spin perturbation beta about the rolling speed V / r0
(inertia = the config's wheelset pitch inertia); the axle boxes, bearings and the sensors on them do
not turn with it. The motor's torque r0 T acts on the spin and -r0 T on the motor housing (carried by
the nose link). Plus two rail masses per wheelset (vertical), on the track bed's stiffness.

Elements act between their real 3-D attachment points. For a direction n, attachment point p on a
body with cg c, the generalised displacement row is G = [n, (p - c) x n] (small-angle rigid-body
kinematics: u(p) = u_cg + theta x (p - c)). Element deflection along n, point_b relative to point_a,
measured from the free (config) geometry:

    d = G_b . Q_b - G_a . Q_a,   v = G_b . Qd_b - G_a . Qd_a,   f = k d + c v (or bilinear c)
    force on body_b = -f n at p_b, on body_a = +f n at p_a           (Element's sign convention)

with Q = q + q_ref: q_ref is the pose of the body's track frame in the carbody-centre track frame
(curves: relative yaw, lateral offset, relative cant), so curving loads the suspension.

Equations of motion, per body in its own frame (Coriolis terms of the slowly rotating frame neglected):

    m (q_dd + a_ref') = F_elements + F_wheel_rail + m g'        g' = (0, -g sin phi, -g cos phi)
    a_ref' = (s V_dot, a_c cos phi, -a_c sin phi), a_c = s V^2 kappa  (s = travel sign, phi = cant roll)
    I_z (psi_dd + V_dot kappa + V^2 kappa') = M_z

Wheel-rail per wheelset (travel coordinates, y_r = y - alignment, psi relative to the track):

    xi_y = (y_dot + r0 phi_dot - V psi) / V,   xi_x,L/R = (x_dot - r0 beta_dot)/V -+ [a (psi_dot + V kappa)/V + lambda y_c / r0]
    y_c = y_r + r0 phi (contact points shift by r0 phi when the wheelset rolls)
    F = -f11 xi_x, -f22 xi_y per wheel, saturated (contact.py); M_z = -a (F_xL - F_xR), M_beta = -r0 (F_xL + F_xR)
    N_L = max(0, N0_L + kH dL + cH dL_dot),  dL = z_railL - z - a phi + lambda (y_r + r0 phi)
    (right: signs of a phi and lambda (...) flip); z_rail = a rail mass on the track bed's stiffness and damping,
    the vertical irregularity and cross-level being the geometry of the bed
    lateral from the tilted normals (gravitational stiffness): -N_L (lambda + phi) + N_R (lambda - phi)
    flange: -k_f (y_r -+ clearance) beyond the clearance; lateral forces act at rail level (z = -r0)

Integrator: velocity Verlet (leapfrog with the dampers' velocity predicted at the force instant,
see ``run_block``) at dt = 1 / (sample_rate * substeps).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numba import njit

from locomon_edge.vehicle import G as GRAVITY

from .contact import contact_constants

DOF_NAMES = ("x", "y", "z", "roll", "pitch", "yaw")

# indices into the scalar parameter vector `sc`
SC_TRAVEL, SC_G, SC_S0, SC_DS, SC_MTOT, SC_KC, SC_CC, SC_CURVED, SC_NTRACK = range(9)
SC_LEN = 9
# indices into the wheel-rail parameter vector `wr`
(
    WR_LAMBDA,
    WR_R0,
    WR_A,
    WR_KH,
    WR_CH,
    WR_F11,
    WR_F22,
    WR_N0,
    WR_MU,
    WR_CLEAR,
    WR_KFLANGE,
    WR_VMIN,
    WR_MRAIL,
    WR_KTRACK,
    WR_CTRACK,
) = range(15)
WR_LEN = 15
# element parameter columns
EP_K0, EP_C0, EP_K1, EP_C1, EP_ONSET, EP_FB, EP_RB, EP_F0 = range(8)
# track table rows (see track.Track.ROWS)
TR_ZV, TR_CL, TR_AL, TR_TH, TR_THI, TR_KAP, TR_PHI = range(7)


# ------------------------------------------------------------------------------------------
# kernels


@njit(cache=True)
def _interp(trk, row, s, s0, ds, n):
    """Linear interpolation of track row at s; returns (value, slope d/ds)."""
    u = (s - s0) / ds
    i = int(math.floor(u))
    if i < 0:
        i = 0
        u = 0.0
    elif i > n - 2:
        i = n - 2
        u = n - 1.0
    w = u - i
    a = trk[row, i]
    b = trk[row, i + 1]
    return a + w * (b - a), (b - a) / ds


@njit(cache=True)
def forces(
    q, qd, t, V, Vdot, s_c,
    inv_m, mass, inertia_z, bx0, bh,
    e_a, e_b, e_G, e_par,
    w_body, w_motor, wr, w_pre,
    trk, sc,
    F, sf_ref, e_out, w_out, save,
):
    """Generalised forces F (ndof) at state (q, qd), time t, speed V, acceleration Vdot, carbody-centre
    track position s_c. Also fills sf_ref (nb, 5): the specific force of each body's track frame
    (x, y, z), its yaw acceleration and its cant roll angle; if ``save``: e_out (ne, 3) = d, v, f and
    w_out (nw, 4) = N_left, N_right, Y_left, Y_right (vehicle left/right)."""
    nb = mass.shape[0]
    ndof = q.shape[0]  # 6 per body, then 2 rail masses per wheelset
    s_t = sc[SC_TRAVEL]
    g = sc[SC_G]
    s0 = sc[SC_S0]
    ds = sc[SC_DS]
    ntr = int(sc[SC_NTRACK])
    curved = sc[SC_CURVED] > 0.5
    for i in range(ndof):
        F[i] = 0.0
    Q = np.empty(ndof)
    Qd = np.empty(ndof)
    for i in range(ndof):
        Q[i] = q[i]
        Qd[i] = qd[i]
    # --- track frames: reference pose in the centre frame, specific force of each frame
    th_c, k_c = _interp(trk, TR_TH, s_c, s0, ds, ntr)
    thi_c, _ = _interp(trk, TR_THI, s_c, s0, ds, ntr)
    ph_c, dph_c = _interp(trk, TR_PHI, s_c, s0, ds, ntr)
    for ib in range(nb):
        xt = s_t * bx0[ib]  # travel-coordinate offset of the body from the carbody centre
        si = s_c + xt
        phi_i = 0.0
        kap_i = 0.0
        dkap_i = 0.0
        if curved:
            th_i, kap_i = _interp(trk, TR_TH, si, s0, ds, ntr)
            thi_i, _ = _interp(trk, TR_THI, si, s0, ds, ntr)
            ph_i, dph_i = _interp(trk, TR_PHI, si, s0, ds, ntr)
            kap_i, dkap_i = _interp(trk, TR_KAP, si, s0, ds, ntr)
            phi_i = s_t * ph_i
            y_t = thi_i - thi_c - th_c * xt
            yd_t = V * (th_i - th_c - k_c * xt)
            r_rel = s_t * (ph_i - ph_c)
            rd_rel = s_t * V * (dph_i - dph_c)
            j = 6 * ib
            Q[j + 1] += s_t * y_t - bh[ib] * r_rel
            Qd[j + 1] += s_t * yd_t - bh[ib] * rd_rel
            Q[j + 3] += r_rel
            Qd[j + 3] += rd_rel
            Q[j + 5] += th_i - th_c
            Qd[j + 5] += V * (kap_i - k_c)
        a_c = s_t * V * V * kap_i
        cp = math.cos(phi_i)
        sp = math.sin(phi_i)
        sf_ref[ib, 0] = s_t * Vdot
        sf_ref[ib, 1] = a_c * cp + g * sp
        sf_ref[ib, 2] = -a_c * sp + g * cp
        sf_ref[ib, 3] = Vdot * kap_i + V * V * dkap_i
        sf_ref[ib, 4] = phi_i
        m = mass[ib]
        j = 6 * ib
        F[j + 0] -= m * sf_ref[ib, 0]
        F[j + 1] -= m * sf_ref[ib, 1]
        F[j + 2] -= m * sf_ref[ib, 2]
        F[j + 5] -= inertia_z[ib] * sf_ref[ib, 3]
    # --- suspension elements
    ne = e_a.shape[0]
    for ie in range(ne):
        ja = 6 * e_a[ie]
        jb = 6 * e_b[ie]
        d = 0.0
        v = 0.0
        for k in range(6):
            d += e_G[ie, 6 + k] * Q[jb + k] - e_G[ie, k] * Q[ja + k]
            v += e_G[ie, 6 + k] * Qd[jb + k] - e_G[ie, k] * Qd[ja + k]
        if t >= e_par[ie, EP_ONSET]:
            kk = e_par[ie, EP_K1]
            cc = e_par[ie, EP_C1]
        else:
            kk = e_par[ie, EP_K0]
            cc = e_par[ie, EP_C0]
        fd = cc * v
        fb = e_par[ie, EP_FB]
        if fb > 0.0 and abs(fd) > fb:
            # bilinear (blow-off) damper: slope ratio * c beyond the blow-off force
            vb = fb / cc
            fd = math.copysign(fb + e_par[ie, EP_RB] * cc * (abs(v) - vb), v)
        f = kk * d + fd
        ft = f + e_par[ie, EP_F0]  # plus the static preload at the config (loaded) geometry
        for k in range(6):
            F[jb + k] -= ft * e_G[ie, 6 + k]
            F[ja + k] += ft * e_G[ie, k]
        if save:
            e_out[ie, 0] = d
            e_out[ie, 1] = v
            e_out[ie, 2] = f
    # --- wheel-rail contact
    lam = wr[WR_LAMBDA]
    r0 = wr[WR_R0]
    a = wr[WR_A]
    kH = wr[WR_KH]
    cH = wr[WR_CH]
    mu = wr[WR_MU]
    clear = wr[WR_CLEAR]
    kf = wr[WR_KFLANGE]
    Vc = max(V, wr[WR_VMIN])
    nw = w_body.shape[0]
    xbar = 0.0
    xdbar = 0.0
    for iw in range(nw):
        j = 6 * w_body[iw]
        xbar += q[j] / nw
        xdbar += qd[j] / nw
        si = s_c + s_t * bx0[w_body[iw]]
        zv, dzv = _interp(trk, TR_ZV, si, s0, ds, ntr)
        cl, dcl = _interp(trk, TR_CL, si, s0, ds, ntr)
        al, dal = _interp(trk, TR_AL, si, s0, ds, ntr)
        kap = 0.0
        if curved:
            kap, _ = _interp(trk, TR_KAP, si, s0, ds, ntr)
        # travel coordinates of the wheelset relative to its track frame
        y = s_t * q[j + 1]
        yd = s_t * qd[j + 1]
        z = q[j + 2]
        zd = qd[j + 2]
        ph = s_t * q[j + 3]
        phd = s_t * qd[j + 3]
        psi = q[j + 5]
        psid = qd[j + 5]
        yr = y - al
        yrd = yd - V * dal
        # lateral shift of the treads on the rails: rolling about the axle moves the contact points by r0 phi
        yc = yr + r0 * ph
        ycd = yrd + r0 * phd
        # rail masses under the travel-left / travel-right wheel on the track's vertical stiffness;
        # the irregularity is the geometry of the track bed under them
        jr = 6 * nb + 2 * iw
        jl = jr if s_t > 0 else jr + 1
        jrr = jr + 1 if s_t > 0 else jr
        zrL = q[jl]
        zrR = q[jrr]
        dL = zrL - z - a * ph + lam * yc  # Hertz compression beyond the static one
        dR = zrR - z + a * ph - lam * yc
        dLd = qd[jl] - zd - a * phd + lam * ycd
        dRd = qd[jrr] - zd + a * phd - lam * ycd
        N0L = w_pre[iw, 0] if s_t > 0 else w_pre[iw, 1]
        N0R = w_pre[iw, 1] if s_t > 0 else w_pre[iw, 0]
        NL = N0L + kH * dL + cH * dLd
        NR = N0R + kH * dR + cH * dRd
        if NL < 0.0:
            NL = 0.0
        if NR < 0.0:
            NR = 0.0
        kT = wr[WR_KTRACK]
        cT = wr[WR_CTRACK]
        F[jl] += -(NL - N0L) - kT * (zrL - (zv + 0.5 * cl)) - cT * (qd[jl] - V * (dzv + 0.5 * dcl))
        F[jrr] += -(NR - N0R) - kT * (zrR - (zv - 0.5 * cl)) - cT * (qd[jrr] - V * (dzv - 0.5 * dcl))
        xi_y = (yd + r0 * phd - V * psi) / Vc
        # longitudinal: common mode from the spin perturbation (x_dot - r0 beta_dot), differential from yaw
        # rate and rolling-radius difference
        xs = (s_t * qd[j] - r0 * s_t * qd[j + 4]) / Vc
        xdiff = -a * (psid + V * kap) / Vc - lam * yc / r0
        xi_xL = xs + xdiff
        xi_xR = xs - xdiff
        FxL = 0.0
        FyL = 0.0
        FxR = 0.0
        FyR = 0.0
        if NL > 0.0:
            sc23 = (NL / wr[WR_N0]) ** (2.0 / 3.0)
            FxL = -wr[WR_F11] * sc23 * xi_xL
            FyL = -wr[WR_F22] * sc23 * xi_y
            fl = math.sqrt(FxL * FxL + FyL * FyL)
            lim = mu * NL
            u = fl / lim
            fac = 1.0 - u / 3.0 + u * u / 27.0 if u < 3.0 else 1.0 / u
            FxL *= fac
            FyL *= fac
        if NR > 0.0:
            sc23 = (NR / wr[WR_N0]) ** (2.0 / 3.0)
            FxR = -wr[WR_F11] * sc23 * xi_xR
            FyR = -wr[WR_F22] * sc23 * xi_y
            fl = math.sqrt(FxR * FxR + FyR * FyR)
            lim = mu * NR
            u = fl / lim
            fac = 1.0 - u / 3.0 + u * u / 27.0 if u < 3.0 else 1.0 / u
            FxR *= fac
            FyR *= fac
        YL = FyL - NL * (lam + ph)
        YR = FyR + NR * (lam - ph)
        if yr > clear:
            YL -= kf * (yr - clear)  # left flange (travel left) against the left rail
        elif yr < -clear:
            YR -= kf * (yr + clear)
        Fy = YL + YR
        Fz = NL + NR
        Mx = a * (NL - NR) + r0 * Fy
        Mz = -a * (FxL - FxR)
        F[j + 1] += s_t * Fy
        F[j + 2] += Fz
        F[j + 3] += s_t * Mx
        F[j + 5] += Mz
        F[j] += s_t * (FxL + FxR)
        F[j + 4] -= r0 * s_t * (FxL + FxR)  # contact forces at rail level act on the spin
        if save:
            if s_t > 0:
                w_out[iw, 0] = NL
                w_out[iw, 1] = NR
                w_out[iw, 2] = YL
                w_out[iw, 3] = YR
            else:  # travel-left is the vehicle's right; lateral forces in vehicle y
                w_out[iw, 0] = NR
                w_out[iw, 1] = NL
                w_out[iw, 2] = -YR
                w_out[iw, 3] = -YL
    # --- traction: keeps the vehicle on the speed profile (weak controller on the mean axle x)
    T = sc[SC_MTOT] / nw * (s_t * Vdot - sc[SC_KC] * xbar - sc[SC_CC] * xdbar)
    for iw in range(nw):
        F[6 * w_body[iw] + 4] += r0 * T  # axle torque from the motor
        F[6 * w_motor[iw] + 4] -= r0 * T  # its reaction on the motor housing
    return T


@njit(cache=True)
def run_block(
    n_out, sub, dt, t0, V_arr, Vd_arr, s_arr,
    q, qd, qdd_prev,
    inv_m, mass, inertia_z, bx0, bh,
    e_a, e_b, e_G, e_par,
    w_body, w_motor, wr, w_pre,
    trk, sc,
    ch_body, ch_r, ch_n, ch_pitch, ch_gain, ch_bias, sos, zi, noise,
    out_sens, out_q, out_qd, out_acc, out_e, out_w, save_truth,
):
    """Advance the model n_out output ticks of ``sub`` internal steps each (velocity Verlet).

    State: q at the step instants t_n, qd = the half-step velocity u_(n-1/2), qdd_prev = a_(n-1)
    (all updated in place, so blocks chain). Per step, velocity Verlet with a predicted velocity for
    the velocity-dependent forces (dampers, creep): v_n = u_(n-1/2) + dt/2 a_(n-1) (error O(dt^2)),
    a_n = F(q_n, v_n) / m, u_(n+1/2) = u_(n-1/2) + dt a_n, q_(n+1) = q_n + dt u_(n+1/2). So q, v and a
    of one instant belong together: (q_(n+1) - q_(n-1)) / 2 dt = v_n + O(dt^2), and a trapezoid
    integral of a reproduces v. (Plain symplectic Euler fed the dampers u_(n-1/2), half a step
    behind the acceleration the sensors see.) Stability as symplectic Euler for the undamped part.

    V_arr, Vd_arr, s_arr: speed, acceleration and carbody-centre track position at each internal
    step of the block (n_out * sub). At each output tick (before stepping) the truth (q_n, v_n, a_n,
    element d, v, f) is stored and the anti-aliased sensor values sampled. Sensors: specific force of
    the mounting point along the sensor's tilted axis, out = gain * n'.(a_rel + alpha x r + sf_ref)
    + bias + noise, then SOS filter."""
    nb = mass.shape[0]
    ndof = q.shape[0]
    ne = e_a.shape[0]
    nw = w_body.shape[0]
    nch = ch_body.shape[0]
    nsec = sos.shape[0]
    F = np.zeros(ndof)
    qdd = np.zeros(ndof)
    v = np.zeros(ndof)
    half = 0.5 * dt
    sf_ref = np.zeros((nb, 5))
    e_tmp = np.zeros((ne, 3))
    w_tmp = np.zeros((nw, 4))
    for k in range(n_out):
        for m in range(sub):
            idx = k * sub + m
            t = t0 + idx * dt
            V = V_arr[idx]
            Vd = Vd_arr[idx]
            save = save_truth and m == 0
            for i in range(ndof):
                v[i] = qd[i] + half * qdd_prev[i]
            forces(q, v, t, V, Vd, s_arr[idx], inv_m, mass, inertia_z, bx0, bh, e_a, e_b, e_G, e_par,
                   w_body, w_motor, wr, w_pre, trk, sc, F, sf_ref, e_tmp, w_tmp, save)
            for i in range(ndof):
                qdd[i] = F[i] * inv_m[i]
            # sensors at the internal rate, through the anti-alias filter
            for c in range(nch):
                ib = ch_body[c]
                j = 6 * ib
                rx = ch_r[c, 0]
                ry = ch_r[c, 1]
                rz = ch_r[c, 2]
                # angular acceleration (body + frame yaw) x r; axle-box sensors do not turn with the spin
                pdd = qdd[j + 4] * ch_pitch[c]
                ax_ = pdd * rz - (qdd[j + 5] + sf_ref[ib, 3]) * ry
                ay_ = (qdd[j + 5] + sf_ref[ib, 3]) * rx - qdd[j + 3] * rz
                az_ = qdd[j + 3] * ry - pdd * rx
                fx = qdd[j] + ax_ + sf_ref[ib, 0]
                fy = qdd[j + 1] + ay_ + sf_ref[ib, 1]
                fz = qdd[j + 2] + az_ + sf_ref[ib, 2]
                # the axis tilts with the body: n' = n + theta x n
                nx = ch_n[c, 0]
                ny = ch_n[c, 1]
                nz = ch_n[c, 2]
                tx = q[j + 3]
                ty = q[j + 4] * ch_pitch[c]
                tz = q[j + 5]
                mx = nx + ty * nz - tz * ny
                my = ny + tz * nx - tx * nz
                mz = nz + tx * ny - ty * nx
                x = ch_gain[c] * (mx * fx + my * fy + mz * fz) + ch_bias[c] + noise[idx, c]
                # SOS cascade, transposed direct form II
                for s in range(nsec):
                    y = sos[s, 0] * x + zi[c, s, 0]
                    zi[c, s, 0] = sos[s, 1] * x - sos[s, 4] * y + zi[c, s, 1]
                    zi[c, s, 1] = sos[s, 2] * x - sos[s, 5] * y
                    x = y
                if m == 0:
                    out_sens[k, c] = x
            if save:
                for i in range(ndof):
                    out_q[k, i] = q[i]
                    out_qd[k, i] = v[i]
                    out_acc[k, i] = qdd[i]
                for ib in range(nb):
                    # absolute (inertial) acceleration in the body's track-frame axes, gravity removed
                    out_acc[k, 6 * ib] += sf_ref[ib, 0]
                    out_acc[k, 6 * ib + 1] += sf_ref[ib, 1] - sc[SC_G] * math.sin(sf_ref[ib, 4])
                    out_acc[k, 6 * ib + 2] += sf_ref[ib, 2] - sc[SC_G] * math.cos(sf_ref[ib, 4])
                    out_acc[k, 6 * ib + 5] += sf_ref[ib, 3]
                for ie in range(ne):
                    for i in range(3):
                        out_e[k, ie, i] = e_tmp[ie, i]
                for iw in range(nw):
                    for i in range(4):
                        out_w[k, iw, i] = w_tmp[iw, i]
            # velocity Verlet (leapfrog form): u_(n+1/2) = u_(n-1/2) + dt a_n, q_(n+1) = q_n + dt u_(n+1/2)
            for i in range(ndof):
                qd[i] += dt * qdd[i]
                q[i] += dt * qd[i]
                qdd_prev[i] = qdd[i]


# ------------------------------------------------------------------------------------------
# building the model from the vehicle


@dataclass
class Model:
    """Arrays of the model (see the module docstring) plus names for the outputs."""

    body_names: list[str]
    inv_m: np.ndarray
    mass: np.ndarray
    inertia_z: np.ndarray
    bx0: np.ndarray
    bh: np.ndarray
    cg: np.ndarray
    e_ids: list[str]  # one per element
    e_slices: list[tuple[int, int]]  # rows of each element in the direction arrays
    e_dir_names: list[str]  # per row: x|y|z (bushing) or axis (axial)
    e_a: np.ndarray
    e_b: np.ndarray
    e_G: np.ndarray
    e_par: np.ndarray
    w_body: np.ndarray
    w_motor: np.ndarray
    w_axles: list[int]
    wr: np.ndarray
    w_pre: np.ndarray  # (nw, 2) static wheel loads left, right (vehicle sides), N
    sc: np.ndarray
    trk: np.ndarray
    contact: object = None
    static_sag: np.ndarray | None = None  # the unloaded model's static sag (solved once in set_preloads)

    @property
    def ndof(self) -> int:
        return 6 * len(self.body_names) + 2 * len(self.w_body)

    def rail_dof(self, iw: int, side: str) -> int:
        return 6 * len(self.body_names) + 2 * iw + (0 if side == "L" else 1)

    def body_index(self, name: str) -> int:
        return self.body_names.index(name)

    def args(self):
        return (self.inv_m, self.mass, self.inertia_z, self.bx0, self.bh, self.e_a, self.e_b, self.e_G,
                self.e_par, self.w_body, self.w_motor, self.wr, self.w_pre, self.trk, self.sc)

    def force(self, q, qd, t=0.0, V=27.0, Vdot=0.0, s_c=0.0, save=False, trk=None, sc=None, kernel=None, wr=None):
        """Python entry to the force kernel: returns (F, sf_ref, e_out, w_out, traction_n).
        ``kernel=forces.py_func`` runs the plain-Python twin."""
        nb = len(self.body_names)
        F = np.zeros(self.ndof)
        sf = np.zeros((nb, 5))
        e_out = np.zeros((self.e_a.shape[0], 3))
        w_out = np.zeros((self.w_body.shape[0], 4))
        fn = kernel or forces
        args = list(self.args()[:13])
        if wr is not None:
            args[11] = wr
        T = fn(np.ascontiguousarray(q, dtype=float), np.ascontiguousarray(qd, dtype=float), float(t),
               float(V), float(Vdot), float(s_c), *args, self.trk if trk is None else trk,
               self.sc if sc is None else sc, F, sf, e_out, w_out, save)
        return F, sf, e_out, w_out, T

    def free_dofs(self) -> np.ndarray:
        return np.nonzero(self.inv_m > 0)[0]


def _body_order(vehicle) -> list[str]:
    names = ["carbody"]
    for bg in vehicle.bogies:
        names.append(f"{bg.name}.bogie_frame")
        names += [f"{bg.name}.wheelset_{a}" for a in bg.axles]
        names += [f"{bg.name}.traction_motor_{a}" for a in bg.axles]
    return names


def element_values(vehicle, scenario):
    """Per element id: (k0, c0, k1, c1, onset) tuples per direction after applying the faults."""
    out = {}
    for e in vehicle.elements:
        out[e.id] = [list(e.stiffness_n_per_m), list(e.damping_n_s_per_m), list(e.stiffness_n_per_m),
                     list(e.damping_n_s_per_m), math.inf]
    for f in scenario.faults:
        v = out[f.element]
        n = len(v[0])
        if n == 1:  # axial: any of x/y/z/k names its one stiffness
            ks = [s for s in f.scale_k if s != 1.0]
            cs = [s for s in f.scale_c if s != 1.0]
            sk = [ks[0] if ks else 1.0]
            scc = [cs[0] if cs else 1.0]
        else:
            sk = list(f.scale_k)
            scc = list(f.scale_c)
        v[2] = [k * s for k, s in zip(v[2], sk)]
        v[3] = [c * s for c, s in zip(v[3], scc)]
        v[4] = min(v[4], f.onset_s)
    return out


def build_model(vehicle, scenario, track) -> Model:
    """Arrays for the kernels from the vehicle, the scenario (faults, wheel-rail, blow-off) and the track."""
    names = _body_order(vehicle)
    nb = len(names)
    idx = {n: i for i, n in enumerate(names)}
    mass = np.zeros(nb)
    n_ws = sum(1 for n in names if ".wheelset_" in n)
    inv_m = np.zeros(6 * nb + 2 * n_ws)
    inertia_z = np.zeros(nb)
    bx0 = np.zeros(nb)
    bh = np.zeros(nb)
    cg = np.zeros((nb, 3))
    for i, n in enumerate(names):
        b = vehicle.bodies[n]
        mass[i] = b.mass_kg
        inertia_z[i] = b.inertia_kg_m2[2]
        cg[i] = b.cg_m
        bx0[i] = b.cg_m[0]
        bh[i] = b.cg_m[2]
        diag = [b.mass_kg] * 3 + list(b.inertia_kg_m2)
        for k in range(6):
            inv_m[6 * i + k] = 1.0 / diag[k]
        # wheelset pitch = spin perturbation about the rolling speed V / r0 (inertia: config pitch)
    if set(idx) != set(vehicle.bodies):
        raise ValueError(f"bodies of the config {sorted(vehicle.bodies)} differ from the model's {names}")

    values = element_values(vehicle, scenario)
    rows_G, rows_p, ea, eb, ids, slices, dirn = [], [], [], [], [], [], []
    for e in vehicle.elements:
        ia, ib = idx[e.body_a], idx[e.body_b]
        ra = np.array(e.point_a_m) - cg[ia]
        rb = np.array(e.point_b_m) - cg[ib]
        k0, c0, k1, c1, onset = values[e.id]
        fb, rbr = e.blow_off_force_n, e.blow_off_damping_ratio
        for key in (e.kind, e.id):
            if key in scenario.blow_off:
                fb, rbr = scenario.blow_off[key]
        start = len(rows_G)
        for j, n in enumerate(e.directions):
            n = np.array(n)
            row = np.concatenate([n, np.cross(ra, n), n, np.cross(rb, n)])
            # elements on a wheelset sit on its axle boxes or bearings, which do not turn with the spin
            if vehicle.bodies[e.body_a].kind == "wheelset":
                row[4] = 0.0
            if vehicle.bodies[e.body_b].kind == "wheelset":
                row[10] = 0.0
            rows_G.append(row)
            rows_p.append([k0[j], c0[j], k1[j], c1[j], onset, fb if c0[j] > 0 else 0.0, rbr, 0.0])
            ea.append(ia)
            eb.append(ib)
            dirn.append("xyz"[j] if e.type == "bushing" else "axis")
        ids.append(e.id)
        slices.append((start, len(rows_G)))

    # wheel-rail
    wsets = [n for n in names if ".wheelset_" in n]
    w_body = np.array([idx[n] for n in wsets], dtype=np.int64)
    w_motor = np.array([idx[n.replace("wheelset", "traction_motor")] for n in wsets], dtype=np.int64)
    w_axles = [int(n.rsplit("_", 1)[1]) for n in wsets]
    total = vehicle.total_mass_kg
    n0 = total * GRAVITY / (2 * len(wsets))
    wrs = scenario.wheel_rail
    cc = contact_constants(n0, vehicle.wheel_radius_m, wrs.rail_crown_radius_m, wrs.kalker_factor)
    wr = np.zeros(WR_LEN)
    wr[WR_LAMBDA] = wrs.conicity
    wr[WR_R0] = vehicle.wheel_radius_m
    wr[WR_A] = vehicle.contact_semi_spacing_m
    wr[WR_KH] = wrs.contact_stiffness_n_per_m
    wr[WR_CH] = wrs.contact_damping_n_s_per_m
    wr[WR_F11] = cc.f11_n
    wr[WR_F22] = cc.f22_n
    wr[WR_N0] = n0
    wr[WR_MU] = wrs.friction
    wr[WR_CLEAR] = wrs.flange_clearance_mm * 1e-3
    wr[WR_KFLANGE] = wrs.flange_stiffness_n_per_m
    wr[WR_VMIN] = wrs.min_creep_speed_m_s
    wr[WR_MRAIL] = wrs.rail_mass_kg
    wr[WR_KTRACK] = wrs.track_stiffness_n_per_m
    wr[WR_CTRACK] = wrs.track_damping_n_s_per_m
    inv_m[6 * nb:] = 1.0 / wrs.rail_mass_kg

    sc = np.zeros(SC_LEN)
    sc[SC_TRAVEL] = scenario.travel_sign
    sc[SC_G] = GRAVITY
    sc[SC_S0] = track.s0
    sc[SC_DS] = track.ds
    sc[SC_MTOT] = total
    w_c = 2 * math.pi * 0.2  # longitudinal position controller: 0.2 Hz, critically damped
    sc[SC_KC] = w_c * w_c
    sc[SC_CC] = 2.0 * w_c
    sc[SC_CURVED] = 1.0 if track.curved else 0.0
    sc[SC_NTRACK] = track.table.shape[1]
    model = Model(
        body_names=names,
        inv_m=inv_m,
        mass=mass,
        inertia_z=inertia_z,
        bx0=bx0,
        bh=bh,
        cg=cg,
        e_ids=ids,
        e_slices=slices,
        e_dir_names=dirn,
        e_a=np.array(ea, dtype=np.int64),
        e_b=np.array(eb, dtype=np.int64),
        e_G=np.ascontiguousarray(rows_G, dtype=float),
        e_par=np.ascontiguousarray(rows_p, dtype=float),
        w_body=w_body,
        w_motor=w_motor,
        w_axles=w_axles,
        wr=wr,
        w_pre=np.zeros((len(wsets), 2)),
        sc=sc,
        trk=np.ascontiguousarray(track.table),
        contact=cc,
    )
    set_preloads(model)
    return model


def set_preloads(model: Model) -> None:
    """Make the config geometry the static equilibrium of the nominal vehicle on perfect straight track.

    Solve the free (unpreloaded) model for its static sag, then store each element's static force
    (nominal stiffness, t < every onset) as its preload and each wheel's static load as the contact
    preload, so that q = 0 is the equilibrium. A fault later changes k and c but keeps the preload
    (the ride height), i.e. a stiffer spring shimmed to the same height."""
    trk0 = np.zeros((model.trk.shape[0], 4))
    sc0 = model.sc.copy()
    sc0[SC_CURVED] = 0.0
    sc0[SC_NTRACK] = 4
    sc0[SC_S0] = -1e6
    sc0[SC_DS] = 1e6
    model.e_par[:, EP_F0] = 0.0
    # with zero preload the contact must start compressed: give the wheels the static load first
    model.w_pre[:] = model.sc[SC_MTOT] * model.sc[SC_G] / (2 * len(model.w_body))
    q = static_equilibrium(model, 20.0, t=-1.0, trk=trk0, sc=sc0)
    _, _, e, w, _ = model.force(q, np.zeros(model.ndof), -1.0, 20.0, 0.0, 0.0, save=True, trk=trk0, sc=sc0)
    model.e_par[:, EP_F0] = e[:, 2]
    model.w_pre[:, 0] = w[:, 0]
    model.w_pre[:, 1] = w[:, 1]
    model.static_sag = q


def static_equilibrium(model: Model, V: float, t: float = 0.0, s_c: float = 0.0, iters: int = 60, trk=None, sc=None):
    """Solve F(q, 0) = 0 for the free coordinates by Newton's method (numerical Jacobian), at rest:
    without creep forces (a rolling wheelset's creep balance needs spin velocities, not a static state).

    Returns q."""
    wr = model.wr.copy()
    wr[WR_F11] = 0.0
    wr[WR_F22] = 0.0
    free = model.free_dofs()  # the spin angles are null directions (lstsq); their balance pins the traction
    q = np.zeros(model.ndof)
    qd = np.zeros(model.ndof)
    # start from rails on their bed and wheelsets on their rails
    table = model.trk if trk is None else trk
    scv = model.sc if sc is None else sc
    s_t = scv[SC_TRAVEL]
    for iw, ib in enumerate(model.w_body):
        si = s_c + s_t * model.bx0[ib]
        zv = np.interp(si, scv[SC_S0] + scv[SC_DS] * np.arange(table.shape[1]), table[TR_ZV])
        cl = np.interp(si, scv[SC_S0] + scv[SC_DS] * np.arange(table.shape[1]), table[TR_CL])
        left, right = zv + 0.5 * s_t * cl, zv - 0.5 * s_t * cl  # vehicle left / right
        q[model.rail_dof(iw, "L")] = left
        q[model.rail_dof(iw, "R")] = right
        q[6 * ib + 2] = zv
        q[6 * ib + 3] = (left - right) / (2 * model.wr[WR_A])
    J = None
    for it in range(iters):
        F = model.force(q, qd, t, V, 0.0, s_c, trk=trk, sc=sc, wr=wr)[0]
        res = F[free]
        if np.max(np.abs(res)) < 1e-10 * model.mass.sum() * 9.81:
            break
        if J is None or it < 8 or it % 4 == 0:
            J = jacobian(model, q, qd, V, t, s_c, wrt="q", trk=trk, sc=sc, wr=wr)[np.ix_(free, free)]
        # least squares (QR with column pivoting): the spin angles are null directions
        dq = scipy.linalg.lstsq(J, -res, cond=1e-12, lapack_driver="gelsy")[0]
        step = np.max(np.abs(dq))
        if step > 0.05:
            dq *= 0.05 / step
        q[free] += dq
    return q


def jacobian(model: Model, q, qd, V, t=0.0, s_c=0.0, wrt="q", eps=None, trk=None, sc=None, wr=None):
    """dF/dq or dF/dqd by central differences (ndof x ndof)."""
    n = model.ndof
    J = np.zeros((n, n))
    base = q if wrt == "q" else qd
    h = eps if eps is not None else (1e-7 if wrt == "q" else 1e-6)
    for i in range(n):
        p = base.copy()
        m = base.copy()
        p[i] += h
        m[i] -= h
        if wrt == "q":
            Fp = model.force(p, qd, t, V, 0.0, s_c, trk=trk, sc=sc, wr=wr)[0]
            Fm = model.force(m, qd, t, V, 0.0, s_c, trk=trk, sc=sc, wr=wr)[0]
        else:
            Fp = model.force(q, p, t, V, 0.0, s_c, trk=trk, sc=sc, wr=wr)[0]
            Fm = model.force(q, m, t, V, 0.0, s_c, trk=trk, sc=sc, wr=wr)[0]
        J[:, i] = (Fp - Fm) / (2 * h)
    return J
