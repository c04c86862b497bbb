"""PX4's AUTO-mode setpoint shaping: a waypoint becomes a jerk-limited trajectory.

PX4 v1.15 (``../shared/reference/px4-flight-stack.md`` §2) runs ``FlightTaskAuto`` in every AUTO
mode (mission, hold, take-off, land); its ``PositionSmoothing`` and ``VelocitySmoothing`` turn the
target into position, velocity and acceleration setpoints for ``mc_pos_control``. This module is
that pipeline for one target at a time, as pure compiled functions of a state vector, so the
mission executor's per-tick path and the compiled loop (``missions.fast_loop``) call the very
same code (bit-identical flights). Offboard setpoints are *not* shaped in PX4 and are not here.

Per control tick, :func:`auto_setpoint` does what ``PositionSmoothing::generateSetpoints`` does:

1. **Velocity target** toward the target from the trajectory's own position (not the vehicle's):
   direction ``u = (target - x_traj) / |.|``; horizontal speed ``min(cruise,
   v_max(d_xy))``, vertical ``min(MPC_Z_V_AUTO_UP/DN, v_max(d_z))`` with ``v_max`` of
   :func:`max_speed_from_distance` (arrival speed 0: tiltsil's waypoints are reached at rest,
   ``speed_tolerance_m_s``); the vector ``u |(v_xy, v_z)|`` is scaled down, direction kept,
   until both its horizontal and vertical parts are within those speeds (PX4's
   ``clampToXYNorm`` / ``clampToZNorm``).
2. **Integration** of the three per-axis jerk-limited profiles over ``dt`` times the *time
   stretch* ``1 - min(e_xy / MPC_XY_ERR_MAX, 1)`` (``e_xy`` the vehicle's horizontal lag behind
   the trajectory; no stretch when the vehicle is ahead): the outputs are the trajectory's
   position, velocity and acceleration after this step.
3. **New durations** toward the velocity target, per axis (``VelocitySmoothing`` minimum time:
   a jerk phase T1 at ``+-j``, a constant-acceleration phase T2 at ``<= a_max``, a jerk phase T3
   back to zero acceleration), then **time synchronisation**: every axis is re-planned to end
   with the slowest one (so the path is the straight line to the target).

Limits (vehicle config ``[position_control]``, PX4's names and defaults; a mission may override
them): horizontal ``MPC_XY_CRUISE`` (target speed), ``MPC_XY_VEL_MAX``, ``MPC_ACC_HOR``;
vertical ``MPC_Z_V_AUTO_UP/DN``, ``MPC_ACC_UP_MAX/DOWN_MAX`` (``MPC_TKO_SPEED`` and
``MPC_TKO_SPEED / MPC_TKO_RAMP_T`` during a take-off, PX4's take-off below ``MPC_LAND_ALT1``);
jerk ``MPC_JERK_AUTO`` on every axis.

Not modelled (documented gaps): corner speeds between waypoints (tiltsil's ``goto`` steps end at
rest, so PX4's corner speed is 0 for them), the L1 "turning" crossing point, emergency braking,
yaw shaping (the attitude reference is the mission's own, the paper's eq. (57)).

State vector ``traj`` (:data:`NTRAJ`, float64): per axis k the block ``TJ_AXIS * k`` holds the
current (x, v, a) [m, m/s, m/s^2, NED], the state at the last re-plan, T1, T2, T3 [s], the jerk
direction (-1, 0, 1) and the local time since the re-plan [s]; ``TJ_T_LAST`` is the sim time of
the last call [us] (-1: never called).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# ---- per-axis block of the state vector
TJ_X, TJ_V, TJ_A, TJ_X0, TJ_V0, TJ_A0, TJ_T1, TJ_T2, TJ_T3, TJ_DIR, TJ_TLOC = range(11)
TJ_AXIS = 11
TJ_T_LAST = 3 * TJ_AXIS  # sim time of the last call [us] (-1: none)
NTRAJ = TJ_T_LAST + 1

# ---- limits vector (:func:`limits_vector`)
(L_XY_CRUISE, L_XY_VMAX, L_ACC_XY, L_JERK, L_Z_UP, L_Z_DN, L_ACC_UP, L_ACC_DN, L_TKO_SPEED, L_TKO_ACC,
 L_ERR_MAX) = range(11)
NLIM = 11

_EPS = 1.1920929e-07  # FLT_EPSILON, PX4's threshold of "no acceleration" / "no velocity change"


def limits_vector(pc, cruise_m_s: float | None = None) -> np.ndarray:
    """The :data:`NLIM` limits of a ``tiltsil.config.PositionControl``; ``cruise_m_s`` overrides
    ``MPC_XY_CRUISE`` (PX4: a mission's DO_CHANGE_SPEED), capped at ``MPC_XY_VEL_MAX`` as PX4
    caps it."""
    lim = np.zeros(NLIM)
    cruise = pc.MPC_XY_CRUISE if cruise_m_s is None else float(cruise_m_s)
    lim[L_XY_CRUISE] = min(cruise, pc.MPC_XY_VEL_MAX)
    lim[L_XY_VMAX] = pc.MPC_XY_VEL_MAX
    lim[L_ACC_XY] = pc.MPC_ACC_HOR
    lim[L_JERK] = pc.MPC_JERK_AUTO
    lim[L_Z_UP] = pc.MPC_Z_V_AUTO_UP
    lim[L_Z_DN] = pc.MPC_Z_V_AUTO_DN
    lim[L_ACC_UP] = pc.MPC_ACC_UP_MAX
    lim[L_ACC_DN] = pc.MPC_ACC_DOWN_MAX
    lim[L_TKO_SPEED] = min(pc.MPC_TKO_SPEED, pc.MPC_Z_V_AUTO_UP)
    lim[L_TKO_ACC] = min(pc.MPC_ACC_UP_MAX, pc.MPC_TKO_SPEED / pc.MPC_TKO_RAMP_T)
    lim[L_ERR_MAX] = pc.MPC_XY_ERR_MAX
    return lim


@njit(cache=True)
def traj_reset(traj, pos, vel, acc):
    """Start the trajectory at (pos, vel, acc) with no plan (PX4 resets it to the vehicle's
    state when an AUTO task starts)."""
    for k in range(3):
        b = TJ_AXIS * k
        traj[b + TJ_X] = pos[k]
        traj[b + TJ_V] = vel[k]
        traj[b + TJ_A] = acc[k]
        traj[b + TJ_X0] = pos[k]
        traj[b + TJ_V0] = vel[k]
        traj[b + TJ_A0] = acc[k]
        traj[b + TJ_T1] = 0.0
        traj[b + TJ_T2] = 0.0
        traj[b + TJ_T3] = 0.0
        traj[b + TJ_DIR] = 0.0
        traj[b + TJ_TLOC] = 0.0
    traj[TJ_T_LAST] = -1.0


@njit(cache=True)
def max_speed_from_distance(jerk, accel, dist, final_speed):
    """Largest speed [m/s] from which a jerk- and acceleration-limited braking still ends at
    ``final_speed`` within ``dist`` [m] (PX4's ``computeMaxSpeedFromDistance``):
    ``max(v_f, (-b + sqrt(b^2 + 8 a d + 4 v_f^2)) / 2)`` with ``b = 4 a^2 / j``."""
    b = 4.0 * accel * accel / jerk
    c = -2.0 * accel * dist - final_speed * final_speed
    v = 0.5 * (-b + math.sqrt(b * b - 4.0 * c))
    return max(v, final_speed)


@njit(cache=True)
def _poly(jerk, a0, v0, x0, t):
    """State after ``t`` [s] of constant jerk from (a0, v0, x0): (a, v, x)."""
    a = a0 + jerk * t
    v = v0 + a0 * t + 0.5 * jerk * t * t
    x = x0 + v0 * t + 0.5 * a0 * t * t + jerk * t * t * t / 6.0
    return a, v, x


@njit(cache=True)
def _integrate(traj, b, jmax, dt):
    """Advance axis block ``b`` by ``dt`` [s] along its plan (T1 at +dir j, T2 at 0, T3 at
    -dir j, then constant acceleration), evaluated from the state at the last re-plan."""
    t = traj[b + TJ_TLOC] + dt
    traj[b + TJ_TLOC] = t
    j = traj[b + TJ_DIR] * jmax
    a, v, x = traj[b + TJ_A0], traj[b + TJ_V0], traj[b + TJ_X0]
    t1 = min(t, traj[b + TJ_T1])
    a, v, x = _poly(j, a, v, x, t1)
    rem = t - t1
    if rem > 0.0:
        t2 = min(rem, traj[b + TJ_T2])
        a, v, x = _poly(0.0, a, v, x, t2)
        rem -= t2
    if rem > 0.0:
        t3 = min(rem, traj[b + TJ_T3])
        a, v, x = _poly(-j, a, v, x, t3)
        rem -= t3
    if rem > 0.0:
        a, v, x = _poly(0.0, a, v, x, rem)
    traj[b + TJ_A] = a
    traj[b + TJ_V] = v
    traj[b + TJ_X] = x


@njit(cache=True)
def _sign(v):
    return 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)


@njit(cache=True)
def _direction(v, a, v_sp, jmax):
    """Jerk direction of the next plan: toward ``v_sp`` from the velocity the axis would reach
    if its acceleration were cancelled at once (at ``jmax``)."""
    v_zero_acc = v
    if abs(a) > _EPS:
        jz = -_sign(a) * jmax
        tz = -a / jz
        v_zero_acc = v + a * tz + 0.5 * jz * tz * tz
    d = _sign(v_sp - v_zero_acc)
    if d == 0.0:
        d = _sign(a)
    return d


@njit(cache=True)
def _t1_saturated(a0, j, t1, amax):
    """T1 shortened so that the acceleration a0 + j T1 stays within +-amax."""
    acc = a0 + j * t1
    if acc > amax:
        t1 = (amax - a0) / j
    elif acc < -amax:
        t1 = (-amax - a0) / j
    return t1


@njit(cache=True)
def _plan_min_time(traj, b, v_sp, jmax, amax):
    """Minimum-time plan of axis ``b`` from its current state to velocity ``v_sp``.

    With the signed jerk ``j = dir jmax``, ``dv = v_sp - v0``: T1 solves
    ``j T1^2 + 2 a0 T1 + (a0^2 / (2 j) - dv) = 0`` (no constant phase), clipped so that
    ``|a0 + j T1| <= amax``; T3 = a0 / j + T1 brings the acceleration back to 0; T2 is the
    constant-acceleration time that closes the remaining velocity change."""
    a0, v0 = traj[b + TJ_A], traj[b + TJ_V]
    traj[b + TJ_X0] = traj[b + TJ_X]
    traj[b + TJ_V0] = v0
    traj[b + TJ_A0] = a0
    traj[b + TJ_TLOC] = 0.0
    d = _direction(v0, a0, v_sp, jmax)
    traj[b + TJ_DIR] = d
    if d == 0.0:
        traj[b + TJ_T1] = 0.0
        traj[b + TJ_T2] = 0.0
        traj[b + TJ_T3] = 0.0
        return
    j = d * jmax
    dv = v_sp - v0
    disc = 2.0 * a0 * a0 + 4.0 * j * dv
    t1 = 0.0
    if disc >= 0.0:
        sq = math.sqrt(disc)
        tp = (-a0 + 0.5 * sq) / j
        tm = (-a0 - 0.5 * sq) / j
        if tp >= 0.0 and a0 / j + tp >= 0.0:
            t1 = tp
        elif tm >= 0.0 and a0 / j + tm >= 0.0:
            t1 = tm
    t1 = max(_t1_saturated(a0, j, t1, amax), 0.0)
    t3 = max(a0 / j + t1, 0.0)
    a1 = a0 + j * t1
    t2 = 0.0
    if abs(a1) > _EPS:
        # dv = a0 T1 + j T1^2 / 2 + a1 T2 + a1 T3 - j T3^2 / 2
        t2 = (dv - a0 * t1 - 0.5 * j * t1 * t1 - a1 * t3 + 0.5 * j * t3 * t3) / a1
    traj[b + TJ_T1] = t1
    traj[b + TJ_T2] = max(t2, 0.0)
    traj[b + TJ_T3] = t3


@njit(cache=True)
def _plan_given_time(traj, b, v_sp, total, jmax, amax):
    """Re-plan axis ``b`` (already planned by :func:`_plan_min_time`) to reach ``v_sp`` in
    ``total`` [s]: T1 + T2 + T3 = total with T3 = a0 / j + T1, i.e. T1 solves
    ``-j T1^2 + (j total - a0) T1 + (a0 total - a0^2 / (2 j) - dv) = 0``, the root whose
    T1 + T3 fits in ``total``; then clipped to the acceleration limit. Where no such root
    exists (the axis would have to keep its present acceleration past ``v_sp``) the axis keeps
    its minimum-time plan, so that it never overshoots its speed limit (tiltsil's choice)."""
    d = traj[b + TJ_DIR]
    if d == 0.0:
        return
    j = d * jmax
    a0, v0 = traj[b + TJ_A0], traj[b + TJ_V0]
    dv = v_sp - v0
    qa = -j
    qb = j * total - a0
    disc = total * total * j * j + 2.0 * total * a0 * j - a0 * a0 - 4.0 * j * dv
    if disc < 0.0:
        return  # no profile of this shape takes ``total``: keep the minimum-time plan
    sq = math.sqrt(disc)
    tp = max((-qb + sq) / (2.0 * qa), 0.0)
    tm = max((-qb - sq) / (2.0 * qa), 0.0)
    if tp + a0 / j + tp > total:
        t1 = tm
    elif tm + a0 / j + tm > total:
        t1 = tp
    else:
        return
    if a0 / j + t1 < 0.0 or t1 + max(a0 / j + t1, 0.0) > total + 1e-9:
        return  # it would have to hold the current acceleration past v_sp: keep the minimum-time plan
    t1 = _t1_saturated(a0, j, t1, amax)
    t3 = max(a0 / j + t1, 0.0)
    traj[b + TJ_T1] = t1
    traj[b + TJ_T2] = max(total - t1 - t3, 0.0)
    traj[b + TJ_T3] = t3


@njit(cache=True)
def auto_setpoint(traj, lim, target, pos, time_us, takeoff, out):
    """One AUTO tick toward ``target`` [m, NED] (see the module docstring): advances ``traj``
    in place and writes ``out`` (9,) = position [m], velocity [m/s], acceleration [m/s^2]
    setpoints (NED). ``pos`` is the vehicle's position (for the time stretch), ``time_us`` the
    tick's sim time, ``takeoff`` selects the take-off climb limits."""
    jerk = lim[L_JERK]
    last = traj[TJ_T_LAST]
    dt = (time_us - last) * 1e-6 if last >= 0.0 and time_us > last else 0.0
    traj[TJ_T_LAST] = float(time_us)
    # ---- 2. integrate the current plans (time stretch by the horizontal lag)
    ex = traj[TJ_X] - pos[0]
    ey = traj[TJ_AXIS + TJ_X] - pos[1]
    err = math.sqrt(ex * ex + ey * ey)
    stretch = 1.0 - min(err / lim[L_ERR_MAX], 1.0)
    if ex * traj[TJ_V] + ey * traj[TJ_AXIS + TJ_V] < 0.0:  # the vehicle is ahead
        stretch = 1.0
    for k in range(3):
        _integrate(traj, TJ_AXIS * k, jerk, dt * stretch)
    for k in range(3):
        b = TJ_AXIS * k
        out[k] = traj[b + TJ_X]
        out[3 + k] = traj[b + TJ_V]
        out[6 + k] = traj[b + TJ_A]
    # ---- 1. velocity target from the trajectory's position
    dx = target[0] - traj[TJ_X]
    dy = target[1] - traj[TJ_AXIS + TJ_X]
    dz = target[2] - traj[2 * TJ_AXIS + TJ_X]
    dxy = math.sqrt(dx * dx + dy * dy)
    dn = math.sqrt(dx * dx + dy * dy + dz * dz)
    vz_lim = lim[L_TKO_SPEED] if takeoff else lim[L_Z_UP]
    az_lim = lim[L_TKO_ACC] if takeoff else lim[L_ACC_UP]
    if dz > 0.0:  # NED: descending
        vz_lim = lim[L_Z_DN]
        az_lim = lim[L_ACC_DN]
    v_xy = min(lim[L_XY_CRUISE], max_speed_from_distance(jerk, lim[L_ACC_XY], dxy, 0.0))
    v_z = min(vz_lim, max_speed_from_distance(jerk, az_lim, abs(dz), 0.0))
    vsp = np.zeros(3)
    if dn > 0.0:
        sp = math.sqrt(v_xy * v_xy + v_z * v_z)
        vsp[0] = dx / dn * sp
        vsp[1] = dy / dn * sp
        vsp[2] = dz / dn * sp
        nxy = math.sqrt(vsp[0] * vsp[0] + vsp[1] * vsp[1])
        if nxy > v_xy:  # clampToXYNorm: scale the whole vector (direction kept)
            s = v_xy / nxy
            for k in range(3):
                vsp[k] *= s
        if abs(vsp[2]) > v_z:  # clampToZNorm
            s = v_z / abs(vsp[2])
            for k in range(3):
                vsp[k] *= s
    # ---- 3. new plans toward the velocity target, synchronised to the slowest axis
    longest = 0.0
    for k in range(3):
        b = TJ_AXIS * k
        amax = lim[L_ACC_XY] if k < 2 else az_lim
        vmax = lim[L_XY_VMAX] if k < 2 else vz_lim
        v = min(vmax, max(-vmax, vsp[k]))
        vsp[k] = v
        _plan_min_time(traj, b, v, jerk, amax)
        total = traj[b + TJ_T1] + traj[b + TJ_T2] + traj[b + TJ_T3]
        if total > longest:
            longest = total
    if longest > 0.0:
        for k in range(3):
            b = TJ_AXIS * k
            total = traj[b + TJ_T1] + traj[b + TJ_T2] + traj[b + TJ_T3]
            if total < longest and abs(vsp[k] - traj[b + TJ_V0]) > _EPS:
                _plan_given_time(traj, b, vsp[k], longest, jerk, lim[L_ACC_XY] if k < 2 else az_lim)


@njit(cache=True)
def trajectory_outputs(traj, out):
    """The trajectory's current position, velocity and acceleration into ``out`` (9,): what
    the last :func:`auto_setpoint` call wrote."""
    for k in range(3):
        b = TJ_AXIS * k
        out[k] = traj[b + TJ_X]
        out[3 + k] = traj[b + TJ_V]
        out[6 + k] = traj[b + TJ_A]
