"""Compiled rigid-body + actuator dynamics of the tilt-rotor quadrotor (eqs. (1)-(7)).

Everything here is ``@njit(cache=True)`` over flat float64 arrays (state layout in
:mod:`vehicle_model.state`). The Python side (:mod:`vehicle_model.simulator`) packs the
parameters once with :func:`pack_params` and calls :func:`simulate` once per ``advance``.

Equations (NED world, FRD body, R = R(q) body -> world, eq. (3)):

    p' = v
    v' = [R (F_B + d_f) + F_d + F_w] / m + G                          G = [0, 0, g]
    q' = q (x) [0, Omega] / 2
    J Omega' = (J Omega) x Omega + M_B + d_m + M_gyro
    omega_i' = (omega_cmd,i - omega_i) / tau_m                         motor lag
    alpha_i' = clip(wrap(alpha_cmd,i - alpha_i) / tau_s, +-rate)      servo lag + slew limit

* F_B, M_B: sum over rotors of F_i a_i(alpha_i) and p_i x F_i a_i + kappa_i F_i a_i with
  F_i = k_f omega_i^2 from the ACTUAL rotor speed and tilt (:func:`rotor_wrench` is the
  compiled twin of :func:`vehicle_model.rotor_geometry.rotor_wrenches`, tested equal to 1e-12).
* d_f [N], d_m [N m]: body-frame disturbances of eq. (3). The paper writes ``R d_f`` next to
  ``F_B/m`` as an acceleration; here d_f is a force (N) and is divided by m.
* F_d = -D_b v_b (eq. (4)) with v_b the AIR-relative velocity R^T (v - v_wind); rotated to NED
  it is -D_b (v - v_wind) (D_b is isotropic).
* F_w = -1/2 rho A C_d |v_rel| v_rel, v_rel = v - v_wind: the quadratic aerodynamic drag whose
  magnitude is the paper's wind model (§III-C, text before eq. (56)). A wind blowing FROM the
  north (v_wind pointing south) pushes a vehicle at rest south.
* M_gyro = -Omega x sum_i H_i, H_i = I_r omega_i spin_i a_i(alpha_i): the reaction of the
  rotors' angular momentum carried round by the body rotation. The paper's eq. (5) sums
  ``I_r omega_i`` terms without the spin direction spin_i, so as written it would not cancel
  for the counter-rotating pairs (1,2 CCW vs 3,4 CW); tiltsil keeps the spin sign (and uses the
  exact tilted axis a_i rather than eq. (5)'s split into c_alpha Z_B and s_alpha X_B/Y_B terms,
  which also drops eq. (5)'s axis assignment of the tilt direction in favour of geom.tilt_dir).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from tiltsil.config import VehicleConfig
from tiltsil.frames import euler_to_quat, quat_derivative, quat_normalize, quat_to_dcm, quat_to_euler

from .actuator_map import tilt_max_rad
from .rotor_geometry import RotorGeometry
from .state import I_OMEGA, I_POS, I_QUAT, I_ROTOR, I_TILT, I_VEL, NX

# ---- scalar parameter vector p ----
K_MASS, K_G, K_DLIN, K_DQUAD, K_IR, K_KF, K_TAU_M, K_WMAX, K_TAU_S, K_RATE_S, K_TILT_MAX, K_TILT_WRAP = range(12)
NP = 12
# ---- input vector u (held constant over a call of simulate) ----
U_CMD_W, U_CMD_T, U_WIND, U_DF, U_DM = 0, 4, 8, 11, 14
NU = 17

TWO_PI = 2.0 * math.pi


def pack_params(cfg: VehicleConfig, geom: RotorGeometry):
    """(p, J, Jinv, pos, tdir, kappa, spin): the kernels' parameters from the vehicle config."""
    a, env = cfg.airframe, cfg.environment
    p = np.zeros(NP)
    p[K_MASS] = a.mass_kg
    p[K_G] = env.gravity_m_s2
    p[K_DLIN] = a.linear_drag_kg_s
    p[K_DQUAD] = 0.5 * env.air_density_kg_m3 * a.reference_area_m2 * a.aero_drag_coefficient
    p[K_IR] = cfg.rotor.inertia_kg_m2
    p[K_KF] = cfg.kf
    p[K_TAU_M] = cfg.rotor.time_constant_s
    p[K_WMAX] = cfg.rotor.max_speed_rad_s
    p[K_TAU_S] = cfg.tilt.time_constant_s
    p[K_RATE_S] = math.radians(cfg.tilt.rate_limit_deg_s)
    p[K_TILT_MAX] = tilt_max_rad(cfg)
    p[K_TILT_WRAP] = 0.0 if cfg.tilt_limited else 1.0
    J = np.diag(np.asarray(a.inertia_kg_m2, dtype=float))
    return (
        p,
        J,
        np.linalg.inv(J),
        np.ascontiguousarray(geom.position, dtype=float),
        np.ascontiguousarray(geom.tilt_dir, dtype=float),
        np.ascontiguousarray(geom.kappa, dtype=float),
        np.ascontiguousarray(geom.spin, dtype=float),
    )


@njit(cache=True)
def _mv(a, v):
    """3x3 matrix times 3-vector (explicit: avoids a BLAS call per product)."""
    out = np.empty(3)
    for i in range(3):
        out[i] = a[i, 0] * v[0] + a[i, 1] * v[1] + a[i, 2] * v[2]
    return out


@njit(cache=True)
def _mtv(a, v):
    """a^T v for a 3x3 matrix."""
    out = np.empty(3)
    for i in range(3):
        out[i] = a[0, i] * v[0] + a[1, i] * v[1] + a[2, i] * v[2]
    return out


@njit(cache=True)
def wrap_pi(a):
    """Angle wrapped into (-pi, pi] [rad]."""
    return a - TWO_PI * math.ceil((a - math.pi) / TWO_PI)


@njit(cache=True)
def rotor_wrench(thrust, alpha, pos, tdir, kappa):
    """Per-rotor body force and moment (4, 3) each [N, N m], FRD; the compiled twin of
    ``rotor_geometry.rotor_wrenches``: a_i = s_alpha tilt_dir_i - c_alpha e_z, f_i = F_i a_i,
    m_i = p_i x f_i + kappa_i f_i (eqs. (6), (7))."""
    f = np.empty((4, 3))
    m = np.empty((4, 3))
    for i in range(4):
        s = math.sin(alpha[i])
        c = math.cos(alpha[i])
        fx = thrust[i] * (s * tdir[i, 0])
        fy = thrust[i] * (s * tdir[i, 1])
        fz = thrust[i] * (s * tdir[i, 2] - c)
        f[i, 0] = fx
        f[i, 1] = fy
        f[i, 2] = fz
        m[i, 0] = pos[i, 1] * fz - pos[i, 2] * fy + kappa[i] * fx
        m[i, 1] = pos[i, 2] * fx - pos[i, 0] * fz + kappa[i] * fy
        m[i, 2] = pos[i, 0] * fy - pos[i, 1] * fx + kappa[i] * fz
    return f, m


@njit(cache=True)
def rotor_momentum(omega, alpha, tdir, spin, i_r):
    """Total rotor angular momentum sum_i I_r omega_i spin_i a_i(alpha_i) [N m s], FRD."""
    h = np.zeros(3)
    for i in range(4):
        k = i_r * omega[i] * spin[i]
        s = math.sin(alpha[i])
        c = math.cos(alpha[i])
        h[0] += k * s * tdir[i, 0]
        h[1] += k * s * tdir[i, 1]
        h[2] += k * (s * tdir[i, 2] - c)
    return h


@njit(cache=True)
def rotor_sums(omega, alpha, kf, i_r, pos, tdir, kappa, spin):
    """(F_B, M_B, H) [N, N m, N m s], FRD: the rotor wrench summed over rotors with
    F_i = k_f omega_i^2 (same formula as :func:`rotor_wrench`, fused into one pass), and the
    rotors' total angular momentum H = sum_i I_r omega_i spin_i a_i."""
    fb = np.zeros(3)
    mb = np.zeros(3)
    h = np.zeros(3)
    for i in range(4):
        s = math.sin(alpha[i])
        c = math.cos(alpha[i])
        ax = s * tdir[i, 0]
        ay = s * tdir[i, 1]
        az = s * tdir[i, 2] - c
        th = kf * omega[i] * omega[i]
        fx = th * ax
        fy = th * ay
        fz = th * az
        fb[0] += fx
        fb[1] += fy
        fb[2] += fz
        mb[0] += pos[i, 1] * fz - pos[i, 2] * fy + kappa[i] * fx
        mb[1] += pos[i, 2] * fx - pos[i, 0] * fz + kappa[i] * fy
        mb[2] += pos[i, 0] * fy - pos[i, 1] * fx + kappa[i] * fz
        k = i_r * omega[i] * spin[i]
        h[0] += k * ax
        h[1] += k * ay
        h[2] += k * az
    return fb, mb, h


@njit(cache=True)
def loads(x, u, p, pos, tdir, kappa, spin):
    """(f_ned, m_frd, r): total non-gravitational force [N] in NED, total moment [N m] in FRD
    (rotors + d_m + gyroscopic, without the (J Omega) x Omega term), and R(q)."""
    r = quat_to_dcm(x[I_QUAT : I_QUAT + 4])
    fb, mb, h = rotor_sums(x[I_ROTOR : I_ROTOR + 4], x[I_TILT : I_TILT + 4], p[K_KF], p[K_IR], pos, tdir, kappa, spin)
    for j in range(3):
        fb[j] += u[U_DF + j]
        mb[j] += u[U_DM + j]
    # gyroscopic torque -Omega x H
    w0, w1, w2 = x[I_OMEGA], x[I_OMEGA + 1], x[I_OMEGA + 2]
    mb[0] -= w1 * h[2] - w2 * h[1]
    mb[1] -= w2 * h[0] - w0 * h[2]
    mb[2] -= w0 * h[1] - w1 * h[0]
    # body force to NED, plus air-relative drag (eq. (4) and the quadratic wind/drag model)
    fn = _mv(r, fb)
    vr0 = x[I_VEL] - u[U_WIND]
    vr1 = x[I_VEL + 1] - u[U_WIND + 1]
    vr2 = x[I_VEL + 2] - u[U_WIND + 2]
    k = p[K_DLIN] + p[K_DQUAD] * math.sqrt(vr0 * vr0 + vr1 * vr1 + vr2 * vr2)
    fn[0] -= k * vr0
    fn[1] -= k * vr1
    fn[2] -= k * vr2
    return fn, mb, r


@njit(cache=True)
def derivative(x, u, p, J, Jinv, pos, tdir, kappa, spin, grounded):
    """dx/dt (NX,). With ``grounded`` the rigid body is held by the ground (only the actuators
    move); see :func:`simulate`."""
    dx = np.zeros(NX)
    if not grounded:
        fn, mb, r = loads(x, u, p, pos, tdir, kappa, spin)
        inv_m = 1.0 / p[K_MASS]
        for j in range(3):
            dx[I_POS + j] = x[I_VEL + j]
            dx[I_VEL + j] = fn[j] * inv_m
        dx[I_VEL + 2] += p[K_G]
        w = x[I_OMEGA : I_OMEGA + 3]
        dq = quat_derivative(x[I_QUAT : I_QUAT + 4], w)
        for j in range(4):
            dx[I_QUAT + j] = dq[j]
        jw = _mv(J, w)
        # J Omega' = (J Omega) x Omega + M
        tq = np.empty(3)
        tq[0] = jw[1] * w[2] - jw[2] * w[1] + mb[0]
        tq[1] = jw[2] * w[0] - jw[0] * w[2] + mb[1]
        tq[2] = jw[0] * w[1] - jw[1] * w[0] + mb[2]
        wd = _mv(Jinv, tq)
        for j in range(3):
            dx[I_OMEGA + j] = wd[j]
    inv_tm = 1.0 / p[K_TAU_M]
    inv_ts = 1.0 / p[K_TAU_S]
    rate = p[K_RATE_S]
    for i in range(4):
        dx[I_ROTOR + i] = (u[U_CMD_W + i] - x[I_ROTOR + i]) * inv_tm
        e = u[U_CMD_T + i] - x[I_TILT + i]
        if p[K_TILT_WRAP] > 0.5:
            e = wrap_pi(e)
        d = e * inv_ts
        dx[I_TILT + i] = min(rate, max(-rate, d))
    return dx


@njit(cache=True)
def rk4_step(x, u, p, J, Jinv, pos, tdir, kappa, spin, dt, grounded):
    """One classical RK4 step of length dt [s]; then q renormalised and actuators kept in
    their ranges (rotor speed in [0, omega_max], tilt in [-alpha_max, alpha_max] or wrapped)."""
    k1 = derivative(x, u, p, J, Jinv, pos, tdir, kappa, spin, grounded)
    xt = np.empty(NX)
    h2 = 0.5 * dt
    for j in range(NX):
        xt[j] = x[j] + h2 * k1[j]
    k2 = derivative(xt, u, p, J, Jinv, pos, tdir, kappa, spin, grounded)
    for j in range(NX):
        xt[j] = x[j] + h2 * k2[j]
    k3 = derivative(xt, u, p, J, Jinv, pos, tdir, kappa, spin, grounded)
    for j in range(NX):
        xt[j] = x[j] + dt * k3[j]
    k4 = derivative(xt, u, p, J, Jinv, pos, tdir, kappa, spin, grounded)
    xn = np.empty(NX)
    h6 = dt / 6.0
    for j in range(NX):
        xn[j] = x[j] + h6 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
    if not grounded:
        qn = quat_normalize(xn[I_QUAT : I_QUAT + 4])
        for j in range(4):
            xn[I_QUAT + j] = qn[j]
    wmax = p[K_WMAX]
    amax = p[K_TILT_MAX]
    for i in range(4):
        xn[I_ROTOR + i] = min(wmax, max(0.0, xn[I_ROTOR + i]))
        if p[K_TILT_WRAP] > 0.5:
            xn[I_TILT + i] = wrap_pi(xn[I_TILT + i])
        else:
            xn[I_TILT + i] = min(amax, max(-amax, xn[I_TILT + i]))
    return xn


@njit(cache=True)
def specific_force(x, u, p, pos, tdir, kappa, spin, grounded):
    """Specific force (non-gravitational force / m) in FRD [m/s^2]: R^T f_ned / m in the air,
    R^T (-G) when held by the ground (the ground carries the weight)."""
    if grounded:
        r = quat_to_dcm(x[I_QUAT : I_QUAT + 4])
        return _mtv(r, np.array([0.0, 0.0, -p[K_G]]))
    fn, mb, r = loads(x, u, p, pos, tdir, kappa, spin)
    return _mtv(r, fn) / p[K_MASS]


@njit(cache=True)
def simulate(x, u, p, J, Jinv, pos, tdir, kappa, spin, dt, n, ground, grounded):
    """Advance ``x`` in place by ``n`` RK4 steps of ``dt`` [s] with inputs ``u`` held.

    Ground contact (flat ground at z = 0, NED) when ``ground``: a latched constraint.
    * Resting (``grounded``): the airframe is held (position, level attitude, zero velocity and
      rates; static friction is unbounded, so it never slides); the actuators keep moving.
      Each step starts by testing lift-off: if the upward component of the non-gravitational
      force exceeds m g the latch releases and the full dynamics run.
    * Airborne: after a step that ends below ground (z > 0), touchdown is perfectly inelastic:
      z = 0, v = 0, Omega = 0, roll = pitch = 0 (yaw kept), latch set. No bounce.

    Returns out (5,): [grounded (0/1), specific force FRD (3), largest touchdown speed [m/s] in
    this call (-1 if none)]."""
    out = np.zeros(5)
    td = -1.0
    weight = p[K_MASS] * p[K_G]
    for _ in range(n):
        if ground and grounded:
            fn, mb, r = loads(x, u, p, pos, tdir, kappa, spin)
            if fn[2] + weight < 0.0:
                grounded = False
        xn = rk4_step(x, u, p, J, Jinv, pos, tdir, kappa, spin, dt, grounded)
        if ground and (not grounded) and xn[I_POS + 2] > 0.0:
            speed = math.sqrt(xn[I_VEL] ** 2 + xn[I_VEL + 1] ** 2 + xn[I_VEL + 2] ** 2)
            td = max(td, speed)
            xn[I_POS + 2] = 0.0
            eul = quat_to_euler(xn[I_QUAT : I_QUAT + 4])
            ql = euler_to_quat(0.0, 0.0, eul[2])
            for j in range(4):
                xn[I_QUAT + j] = ql[j]
            for j in range(3):
                xn[I_VEL + j] = 0.0
                xn[I_OMEGA + j] = 0.0
            grounded = True
        for j in range(NX):
            x[j] = xn[j]
    sf = specific_force(x, u, p, pos, tdir, kappa, spin, grounded)
    out[0] = 1.0 if grounded else 0.0
    out[1] = sf[0]
    out[2] = sf[1]
    out[3] = sf[2]
    out[4] = td
    return out
