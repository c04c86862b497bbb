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
    alpha_i' = clip(wrap(g alpha_cmd,i + b_i - alpha_i) / tau_s, +-rate)   servo lag + slew limit

* F_B, M_B: sum over rotors of F_i a_i(alpha_i) and p_i x F_i a_i + kappa_i F_i a_i with
  F_i = k_f omega_i^2 from the ACTUAL rotor speed and tilt (:func:`loads` is the compiled
  twin of :func:`vehicle_model.rotor_geometry.body_wrench`, tested equal to 1e-12).
* g, b_i: the servo's gain and bias (``tilt.gain``, ``tilt.bias_deg``; 1 and 0 for the nominal
  vehicle; a drawn TRUE vehicle of a Monte Carlo case has others, which the controller, flying
  the nominal config, does not know).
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
  for the counter-rotating pairs (1,2 CCW vs 3,4 CW); tiltsil keeps the spin sign. It also uses
  the exact tilted axis a_i of rotor_geometry: eq. (5)'s s_alpha terms pair rotors 1,3 with Y_B
  and 2,4 with X_B, which does not match eq. (7), where rotors 1,2 tilt along x and 3,4 along y.
  For spin +1 and alpha = 0 the sign agrees with eq. (5): -Omega x (-I_r w e_z) = I_r w Omega x Z_B.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from tiltsil.config import VehicleConfig
from tiltsil.frames import dcm_elements, euler_to_quat, quat_derivative_elements, quat_to_dcm, quat_to_euler

from .actuator_map import tilt_max_rad
from .rotor_geometry import RotorGeometry
from .state import I_OMEGA, I_POS, I_QUAT, I_ROTOR, I_TILT, I_VEL, NX

# ---- parameter vector p: scalars, then J, J^-1 (row-major 3x3), rotor geometry ----
K_MASS, K_G, K_DLIN, K_DQUAD, K_IR, K_KF, K_TAU_M, K_WMAX, K_TAU_S, K_RATE_S, K_TILT_MAX, K_TILT_WRAP = range(12)
P_J, P_JINV, P_POS, P_TDIR, P_KAPPA, P_SPIN = 12, 21, 30, 42, 54, 58
P_TGAIN, P_TBIAS = 62, 66  # servo i settles at gain_i * command_i + bias_i (tilt.gain, tilt.bias_deg)
NP = 70
# ---- input vector u (held constant over a call of simulate) ----
U_CMD_W, U_CMD_T, U_WIND, U_DF, U_DM = 0, 4, 8, 11, 14
NU = 17

TWO_PI = 2.0 * math.pi


def pack_params(cfg: VehicleConfig, geom: RotorGeometry) -> np.ndarray:
    """The kernels' parameter vector p (NP,) from the vehicle config and rotor geometry (one
    flat array: one argument to unbox per compiled call)."""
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
    p[P_J : P_J + 9] = J.reshape(-1)
    p[P_JINV : P_JINV + 9] = np.linalg.inv(J).reshape(-1)
    p[P_POS : P_POS + 12] = np.asarray(geom.position, dtype=float).reshape(-1)
    p[P_TDIR : P_TDIR + 12] = np.asarray(geom.tilt_dir, dtype=float).reshape(-1)
    p[P_KAPPA : P_KAPPA + 4] = geom.kappa
    p[P_SPIN : P_SPIN + 4] = geom.spin
    p[P_TGAIN : P_TGAIN + 4] = cfg.tilt.gain
    p[P_TBIAS : P_TBIAS + 4] = np.radians(np.asarray(cfg.tilt.bias_deg, dtype=float))
    return p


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
def _loads_into(x, u, p, lo):
    """:func:`_loads_core` and R(q) as a new (3, 3) array (for the callers that need R)."""
    _loads_core(x, u, p, lo)
    return quat_to_dcm(x[I_QUAT : I_QUAT + 4])


@njit(cache=True)
def _loads_core(x, u, p, lo):
    """Writes lo[0:3] = total non-gravitational force [N] in NED, lo[3:6] = total moment [N m]
    in FRD (rotors + d_m + gyroscopic, without (J Omega) x Omega); returns nothing (R(q) as an
    array, for the callers that need it, comes from :func:`_loads_into`).

    The rotor part is the compiled twin of ``rotor_geometry.rotor_wrenches`` summed over the
    rotors (a_i = s_alpha tilt_dir_i - c_alpha e_z, f_i = F_i a_i, m_i = p_i x f_i +
    kappa_i f_i, eqs. (6)-(7)), written scalar by scalar to avoid temporaries; tests check it
    equal to ``rotor_geometry.body_wrench`` to 1e-12. No allocation (it runs 4x per RK4
    step): R(q) comes as scalars from :func:`tiltsil.frames.dcm_elements`."""
    qw = x[I_QUAT]
    qx = x[I_QUAT + 1]
    qy = x[I_QUAT + 2]
    qz = x[I_QUAT + 3]
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = dcm_elements(qw, qx, qy, qz)
    kf = p[K_KF]
    ir = p[K_IR]
    f0 = u[U_DF]
    f1 = u[U_DF + 1]
    f2 = u[U_DF + 2]
    m0 = u[U_DM]
    m1 = u[U_DM + 1]
    m2 = u[U_DM + 2]
    h0 = 0.0
    h1 = 0.0
    h2 = 0.0
    for i in range(4):
        s = math.sin(x[I_TILT + i])
        c = math.cos(x[I_TILT + i])
        t3 = P_TDIR + 3 * i
        p3 = P_POS + 3 * i
        ax = s * p[t3]
        ay = s * p[t3 + 1]
        az = s * p[t3 + 2] - c
        kap = p[P_KAPPA + i]
        w = x[I_ROTOR + i]
        th = kf * w * w
        fx = th * ax
        fy = th * ay
        fz = th * az
        f0 += fx
        f1 += fy
        f2 += fz
        m0 += p[p3 + 1] * fz - p[p3 + 2] * fy + kap * fx
        m1 += p[p3 + 2] * fx - p[p3] * fz + kap * fy
        m2 += p[p3] * fy - p[p3 + 1] * fx + kap * fz
        k = ir * w * p[P_SPIN + i]
        h0 += k * ax
        h1 += k * ay
        h2 += k * az
    # gyroscopic torque -Omega x H
    w0 = x[I_OMEGA]
    w1 = x[I_OMEGA + 1]
    w2 = x[I_OMEGA + 2]
    lo[3] = m0 - (w1 * h2 - w2 * h1)
    lo[4] = m1 - (w2 * h0 - w0 * h2)
    lo[5] = m2 - (w0 * h1 - w1 * h0)
    # body force to NED, plus air-relative drag (eq. (4) and the quadratic wind/drag model)
    vr0 = x[I_VEL] - u[U_WIND]
    vr1 = x[I_VEL + 1] - u[U_WIND + 1]
    vr2 = x[I_VEL + 2] - u[U_WIND + 2]
    k = p[K_DLIN] + p[K_DQUAD] * math.sqrt(vr0 * vr0 + vr1 * vr1 + vr2 * vr2)
    lo[0] = r00 * f0 + r01 * f1 + r02 * f2 - k * vr0
    lo[1] = r10 * f0 + r11 * f1 + r12 * f2 - k * vr1
    lo[2] = r20 * f0 + r21 * f1 + r22 * f2 - k * vr2


@njit(cache=True)
def loads(x, u, p):
    """(f_ned, m_frd, r): total non-gravitational force [N] in NED, total moment [N m] in FRD
    (rotors + d_m + gyroscopic, without the (J Omega) x Omega term), and R(q)."""
    lo = np.empty(6)
    r = _loads_into(x, u, p, lo)
    return lo[0:3].copy(), lo[3:6].copy(), r


@njit(cache=True)
def _derivative_into(x, u, p, grounded, lo, dx):
    """dx/dt into ``dx`` (NX,); ``lo`` (6,) is scratch. With ``grounded`` the rigid body is held
    by the ground (only the actuators move); see :func:`simulate`."""
    if grounded:
        for j in range(I_ROTOR):
            dx[j] = 0.0
    else:
        _loads_core(x, u, p, lo)
        inv_m = 1.0 / p[K_MASS]
        for j in range(3):
            dx[I_POS + j] = x[I_VEL + j]
            dx[I_VEL + j] = lo[j] * inv_m
        dx[I_VEL + 2] += p[K_G]
        w0 = x[I_OMEGA]
        w1 = x[I_OMEGA + 1]
        w2 = x[I_OMEGA + 2]
        # tiltsil.frames.quat_derivative (0.5 q (x) [0, Omega]) term by term, without arrays
        q0 = x[I_QUAT]
        q1 = x[I_QUAT + 1]
        q2 = x[I_QUAT + 2]
        q3 = x[I_QUAT + 3]
        dq = quat_derivative_elements(q0, q1, q2, q3, w0, w1, w2)
        dx[I_QUAT], dx[I_QUAT + 1], dx[I_QUAT + 2], dx[I_QUAT + 3] = dq[0], dq[1], dq[2], dq[3]
        jw0 = p[P_J] * w0 + p[P_J + 1] * w1 + p[P_J + 2] * w2
        jw1 = p[P_J + 3] * w0 + p[P_J + 4] * w1 + p[P_J + 5] * w2
        jw2 = p[P_J + 6] * w0 + p[P_J + 7] * w1 + p[P_J + 8] * w2
        # J Omega' = (J Omega) x Omega + M
        t0 = jw1 * w2 - jw2 * w1 + lo[3]
        t1 = jw2 * w0 - jw0 * w2 + lo[4]
        t2 = jw0 * w1 - jw1 * w0 + lo[5]
        for j in range(3):
            dx[I_OMEGA + j] = p[P_JINV + 3 * j] * t0 + p[P_JINV + 3 * j + 1] * t1 + p[P_JINV + 3 * j + 2] * t2
    inv_tm = 1.0 / p[K_TAU_M]
    inv_ts = 1.0 / p[K_TAU_S]
    rate = p[K_RATE_S]
    wrap = p[K_TILT_WRAP] > 0.5
    for i in range(4):
        dx[I_ROTOR + i] = (u[U_CMD_W + i] - x[I_ROTOR + i]) * inv_tm
        e = p[P_TGAIN + i] * u[U_CMD_T + i] + p[P_TBIAS + i] - x[I_TILT + i]  # gain 1, bias 0: the command itself
        if wrap:
            e = wrap_pi(e)
        dx[I_TILT + i] = min(rate, max(-rate, e * inv_ts))


@njit(cache=True)
def derivative(x, u, p, grounded):
    """dx/dt (NX,) as a new array (see :func:`_derivative_into`)."""
    dx = np.empty(NX)
    _derivative_into(x, u, p, grounded, np.empty(6), dx)
    return dx


@njit(cache=True)
def _rk4_into(x, u, p, dt, grounded, ws, xn, lo=None):
    """One classical RK4 step of length dt [s] from x into xn, ``ws`` (5, NX) scratch (``lo``
    (6,) too, allocated if not given); then q renormalised and actuators kept in their ranges
    (rotor speed in [0, omega_max], tilt in [-alpha_max, alpha_max] or wrapped into (-pi, pi])."""
    k1 = ws[0]
    k2 = ws[1]
    k3 = ws[2]
    k4 = ws[3]
    xt = ws[4]
    if lo is None:
        lo = np.empty(6)
    _derivative_into(x, u, p, grounded, lo, k1)
    h2 = 0.5 * dt
    for j in range(NX):
        xt[j] = x[j] + h2 * k1[j]
    _derivative_into(xt, u, p, grounded, lo, k2)
    for j in range(NX):
        xt[j] = x[j] + h2 * k2[j]
    _derivative_into(xt, u, p, grounded, lo, k3)
    for j in range(NX):
        xt[j] = x[j] + dt * k3[j]
    _derivative_into(xt, u, p, grounded, lo, k4)
    h6 = dt / 6.0
    for j in range(NX):
        xn[j] = x[j] + h6 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
    if not grounded:  # tiltsil.frames.quat_normalize, in place
        q0 = xn[I_QUAT]
        q1 = xn[I_QUAT + 1]
        q2 = xn[I_QUAT + 2]
        q3 = xn[I_QUAT + 3]
        nq = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
        sq = 1.0 / nq if q0 >= 0.0 else -1.0 / nq
        xn[I_QUAT] = q0 * sq
        xn[I_QUAT + 1] = q1 * sq
        xn[I_QUAT + 2] = q2 * sq
        xn[I_QUAT + 3] = q3 * sq
    wmax = p[K_WMAX]
    amax = p[K_TILT_MAX]
    for i in range(4):
        xn[I_ROTOR + i] = min(wmax, max(0.0, xn[I_ROTOR + i]))
        if p[K_TILT_WRAP] > 0.5:
            xn[I_TILT + i] = wrap_pi(xn[I_TILT + i])
        else:
            xn[I_TILT + i] = min(amax, max(-amax, xn[I_TILT + i]))


@njit(cache=True)
def rk4_step(x, u, p, dt, grounded):
    """One RK4 step (see :func:`_rk4_into`), returning the new state."""
    xn = np.empty(NX)
    _rk4_into(x, u, p, dt, grounded, np.empty((5, NX)), xn)
    return xn


@njit(cache=True)
def specific_force(x, u, p, grounded):
    """Specific force (non-gravitational force / m) in FRD [m/s^2]: R^T f_ned / m in the air,
    R^T (-G) when held by the ground (the ground carries the weight)."""
    if grounded:
        r = quat_to_dcm(x[I_QUAT : I_QUAT + 4])
        return _mtv(r, np.array([0.0, 0.0, -p[K_G]]))
    lo = np.empty(6)
    r = _loads_into(x, u, p, lo)
    return _mtv(r, lo[0:3]) / p[K_MASS]


@njit(cache=True)
def simulate(x, u, p, dt, n, ground, grounded):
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
    return simulate_into(x, u, p, dt, n, ground, grounded, np.zeros(5), np.empty((7, NX)))


@njit(cache=True)
def simulate_into(x, u, p, dt, n, ground, grounded, out, work):
    """:func:`simulate` with caller-owned buffers: ``out`` (5,) receives (and is returned as) the
    result, ``work`` (7, NX) is scratch; a compiled loop that calls it every tick allocates
    nothing. The same arithmetic as :func:`simulate`."""
    td = -1.0
    weight = p[K_MASS] * p[K_G]
    ws = work[0:5]  # RK4 scratch (5 rows), next state, loads
    xn = work[5]
    lo = work[6]
    for _ in range(n):
        if ground and grounded:
            _loads_core(x, u, p, lo)
            if lo[2] + weight < 0.0:
                grounded = False
        _rk4_into(x, u, p, dt, grounded, ws, xn, lo)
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
    # specific_force(x, u, p, grounded), the same arithmetic without its temporaries
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = dcm_elements(x[I_QUAT], x[I_QUAT + 1], x[I_QUAT + 2], x[I_QUAT + 3])
    if grounded:  # R^T (-G)
        v0 = 0.0
        v1 = 0.0
        v2 = -p[K_G]
        out[1] = r00 * v0 + r10 * v1 + r20 * v2
        out[2] = r01 * v0 + r11 * v1 + r21 * v2
        out[3] = r02 * v0 + r12 * v1 + r22 * v2
    else:  # R^T f_ned / m
        _loads_core(x, u, p, lo)
        m = p[K_MASS]
        out[1] = (r00 * lo[0] + r10 * lo[1] + r20 * lo[2]) / m
        out[2] = (r01 * lo[0] + r11 * lo[1] + r21 * lo[2]) / m
        out[3] = (r02 * lo[0] + r12 * lo[1] + r22 * lo[2]) / m
    out[0] = 1.0 if grounded else 0.0
    out[4] = td
    return out


def effectiveness_from_kernel(cfg: VehicleConfig, geom: RotorGeometry) -> np.ndarray:
    """Eq. (10)'s 6x8 matrix M evaluated from the simulator's own compiled force/moment kernel.

    Column 2i (f_h,i) is the body wrench the physics produces with rotor i at thrust 1 N and
    tilt 90 deg, column 2i+1 (f_v,i) at tilt 0 -- level attitude, at rest, no wind, no rotor
    inertia effects. The allocator uses this matrix, so the allocation and the simulated
    vehicle are one model by construction (tests/test_feasibility.py also checks it against
    eq. (10) as printed and against :func:`rotor_geometry.effectiveness_matrix`)."""
    p = pack_params(cfg, geom)
    p[K_IR] = 0.0  # the gyroscopic term is not part of M
    u = np.zeros(NU)
    m = np.zeros((6, 8))
    speed = math.sqrt(1.0 / cfg.kf)
    for i in range(4):
        for col, alpha in ((2 * i, math.pi / 2), (2 * i + 1, 0.0)):
            x = np.zeros(NX)
            x[I_QUAT] = 1.0
            x[I_ROTOR + i] = speed
            x[I_TILT + i] = alpha
            f_ned, m_frd, r = loads(x, u, p)
            m[:3, col] = r.T @ f_ned
            m[3:, col] = m_frd
    m[np.abs(m) < 1e-12] = 0.0
    return m
