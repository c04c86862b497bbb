"""Compiled stretches of the in-process flight: many control ticks per Python call.

:func:`missions.runner.fly` runs a tick in Python (mission executor, controller, simulator,
one by one) only where the mission can change: the first tick, and every tick on which a step
may complete or time out or an attitude ramp may start or end. Between those, :func:`run_ticks`
does, per 250 Hz control tick and inside one numba call:

0. the state the executor and controller see: the EKF's estimate (or the truth), advanced
   after each tick's physics by :func:`missions.sense_estimate.sense_and_estimate` (the sensors
   sampled at their rates and fed to the filter, the same kernel the per-tick path calls);
1. the executor's setpoint for the current step (fixed target, a ``goto`` at ``speed_m_s``,
   a ``land`` descent) and attitude profile (constant, waiting for the ramp's trigger, the
   eq. (57) ramp), as :meth:`missions.executor.MissionExecutor.update` computes them;
2. the controller and allocator (:func:`autopilot.controller._control_step`, the very
   function the controller's own fused path calls; the allocation policy is chosen there);
3. the row of :class:`logs.flight_data.FlightData` (:func:`fill_row`) and the few extra
   numbers a recorded tick needs (``AUX_*``);
4. the actuator command (:func:`vehicle_model.actuators.sanitize_into`) and the RK4 physics
   (:func:`vehicle_model.dynamics.simulate`), with the wind sampled beforehand at the times
   :meth:`vehicle_model.simulator.Simulator.advance` would sample it.

It returns after ``n`` ticks (the runner picks ``n`` so that it stops at the end of its
buffers, the end of the flight or the mission's tail), *before* a tick on which an event is
possible (that tick then runs in Python: exactly the per-tick path), or after a tick whose
physics left the state non-finite (verdict ``diverged``).

Exactness: every number is computed by the same operations in the same order as the
per-tick path, so flights are bit-identical (tests/test_fast_loop.py compares whole flights).
The only different arithmetic is the event *test* (the executor's ``sqrt(e.dot(e))`` is a BLAS
dot; here a plain sum): so that it can never hide an event, a tick is handed to Python when the
distance or speed is within a relative 1e-9 of its tolerance -- Python then decides exactly.

Segment layout (``seg_f`` float64, ``seg_i`` int64), filled by
:meth:`MissionExecutor.quiet_segment`:
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from tiltsil.autopilot.controller import O_DF, O_DM, O_WRENCH, _control_step
from tiltsil.autopilot.setpoint_shaping import NLIM, NTRAJ, auto_setpoint
from tiltsil.allocator.minmax import OUT_ACHIEVED, OUT_SPEED, OUT_THRUST, OUT_TILT
from tiltsil.frames import euler_to_quat, quat_angle, quat_to_euler
from tiltsil.vehicle_model.actuators import sanitize_into
from tiltsil.vehicle_model.dynamics import U_CMD_T, U_CMD_W, U_WIND, simulate
from tiltsil.vehicle_model.state import I_OMEGA, I_POS, I_QUAT, I_ROTOR, I_TILT, I_VEL, NX

from tiltsil.logs.flight_data import SLICES

from .sense_estimate import sense_and_estimate

# ---- seg_f: float64 segment numbers
SF_POS_SP = 0  # (3) current position setpoint [m, NED] (advanced by the loop)
SF_TARGET = 3  # (3) the step's target [m, NED] (takeoff/goto)
SF_FROM = 6  # (3) goto start / land start [m, NED]
SF_D = 9  # (3) target - from (goto at speed)
SF_DIST = 12  # |d| [m]
SF_SPEED = 13  # goto speed [m/s]
SF_TOL = 14  # position tolerance [m]
SF_STOL = 15  # speed tolerance [m/s]
SF_DESCENT = 16  # land descent speed [m/s]
SF_KEY = 17  # (3) constant attitude reference (roll, pitch, yaw) [rad]; yaw of a ramp at +2
SF_BETA = 20  # ramp beta [rad]
SF_TRIGGER_Z = 21  # ramp trigger altitude z [m, NED]
SF_QSP = 22  # (4) quaternion of the constant reference
SF_TRAJ = 26  # (NTRAJ) the AUTO trajectory's state (autopilot.setpoint_shaping; advanced by the loop)
SF_LIM = SF_TRAJ + NTRAJ  # (NLIM) its limits
NSF = SF_LIM + NLIM
# ---- seg_i: int64 segment numbers
SI_PM = 0  # position mode PM_*
SI_PRED = 1  # completion predicate PR_*
SI_STEP_T0 = 2  # step start [us]
SI_TIMEOUT = 3  # step timeout / hold time [us]
SI_ATT = 4  # attitude mode AT_*
SI_ATT_T0 = 5  # ramp start [us]
SI_ATT_DUR = 6  # ramp duration [us]
SI_CONST_SINCE = 7  # attitude reference constant since [us] (-1: moving / not yet)
SI_REACHED = 8  # waypoint reached since [us] (-1: not); advanced by the loop
SI_STEP = 9  # step index
SI_RATE_FF = 10  # 1: the ramp's body rates as feed-forward
SI_TKO = 11  # 1: the AUTO trajectory uses the take-off climb limits
NSI = 12
PM_FIXED, PM_GOTO, PM_LAND, PM_AUTO = 0, 1, 2, 3
PR_NONE, PR_REACH, PR_HOLD, PR_LAND = 0, 1, 2, 3
AT_CONST, AT_WAIT, AT_RAMP = 0, 1, 2

# ---- run parameters rp (int64)
RP_CTRL_US, RP_STEPS_PER_TICK, RP_WIND_STEPS, RP_WIND_PER_TICK, RP_WIND_CONST, RP_GROUND, RP_PHASE, RP_SETTLE_US, RP_WRAP = range(9)
NRP = 9
PHASE_PRE, PHASE_AIR, PHASE_LANDING = 0, 1, 2
# ---- result (int64): [ticks done, reason, grounded, non-finite commands, crashed, touchdown seen]
R_TICKS, R_REASON, R_GROUNDED, R_BAD, R_CRASHED, R_TOUCHDOWN = range(6)
REASON_N, REASON_EVENT, REASON_DIVERGED = 0, 1, 2
# ---- aux row per tick: what a recorded tick needs beyond the FlightData row
AUX_QUAT, AUX_QSP, AUX_TILT, AUX_SPEED_CMD, AUX_TILT_CMD = 0, 4, 8, 12, 16
NAUX = 20

#: start column of each FlightData field, in fill_row's order
ROW_OFFSETS = np.array([SLICES[f].start for f in ("t", "pos", "pos_sp", "vel", "euler", "euler_ref", "att_err", "pos_err", "thrust_ratio",
                                                    "cmd_ratio", "tilt", "tilt_cmd", "speed", "wrench", "achieved", "d_force", "d_moment",
                                                    "demand", "saturated", "att_window", "pos_window", "airborne", "step")])
(C_T, C_POS, C_POS_SP, C_VEL, C_EUL, C_EUL_REF, C_ATT_ERR, C_POS_ERR, C_THR, C_CMD, C_TILT, C_TILT_CMD, C_SPEED, C_WRENCH, C_ACH, C_DF, C_DM,
 C_DEMAND, C_SAT, C_ATT_WIN, C_POS_WIN, C_AIRBORNE, C_STEP) = range(23)
_REL = 1e-9  # relative guard band of the event tests (see the module docstring)


@njit(cache=True)
def fill_row(r, o, t_s, pos, pos_sp, vel, q, q_sp, eul_ref, speed, kf, thrust_cmd, fmax, tilt, tilt_cmd, wrench, achieved, d_f, d_m,
             sat_level, demand, alloc_saturated, att_window, pos_window, airborne, step):
    """Write one control-rate row (the columns of logs.flight_data.FIELDS; ``o`` =
    :data:`ROW_OFFSETS`): thrust ratio k_f omega_i^2 / F_max from the actual rotor speeds,
    commanded ratio F_i / F_max; "saturated" is the allocator's flag or any commanded ratio at
    ``sat_level``."""
    r[o[C_T]] = t_s
    eul = quat_to_euler(q)
    pe = 0.0
    for i in range(3):
        r[o[C_POS] + i] = pos[i]
        r[o[C_POS_SP] + i] = pos_sp[i]
        r[o[C_VEL] + i] = vel[i]
        r[o[C_EUL] + i] = eul[i]
        r[o[C_EUL_REF] + i] = eul_ref[i]
        r[o[C_DF] + i] = d_f[i]
        r[o[C_DM] + i] = d_m[i]
        pe += (pos_sp[i] - pos[i]) ** 2
    r[o[C_ATT_ERR]] = math.degrees(quat_angle(q, q_sp))
    r[o[C_POS_ERR]] = math.sqrt(pe)
    sat = alloc_saturated
    for i in range(4):
        w = speed[i]
        cmd = thrust_cmd[i] / fmax
        r[o[C_THR] + i] = kf * w * w / fmax  # == Simulator.rotor_thrust_n / F_max
        r[o[C_CMD] + i] = cmd
        r[o[C_TILT] + i] = math.degrees(tilt[i])
        r[o[C_TILT_CMD] + i] = math.degrees(tilt_cmd[i])
        r[o[C_SPEED] + i] = w
        if cmd >= sat_level:
            sat = True
    for i in range(6):
        r[o[C_WRENCH] + i] = wrench[i]
        r[o[C_ACH] + i] = achieved[i]
    r[o[C_DEMAND]] = demand
    r[o[C_SAT]] = 1.0 if sat else 0.0
    r[o[C_ATT_WIN]] = 1.0 if att_window else 0.0
    r[o[C_POS_WIN]] = 1.0 if pos_window else 0.0
    r[o[C_AIRBORNE]] = 1.0 if airborne else 0.0
    r[o[C_STEP]] = step


@njit(cache=True)
def _event_possible(t, x, grounded, sf, si):
    """True if the executor could emit an event on the tick at ``t`` (conservatively)."""
    elapsed = t - si[SI_STEP_T0]
    pred = si[SI_PRED]
    if pred == PR_REACH:
        if elapsed >= si[SI_TIMEOUT]:
            return True
        e2 = 0.0
        v2 = 0.0
        same = True
        for k in range(3):
            e = sf[SF_TARGET + k] - x[I_POS + k]
            e2 += e * e
            v2 += x[I_VEL + k] * x[I_VEL + k]
        if si[SI_PM] == PM_AUTO:  # AUTO: reached on the vehicle's state alone
            pass
        elif si[SI_PM] == PM_GOTO:  # the setpoint this tick would move to
            dist = sf[SF_DIST]
            s = min(1.0, sf[SF_SPEED] * elapsed * 1e-6 / dist) if dist > 0 else 1.0
            for k in range(3):
                if sf[SF_FROM + k] + s * sf[SF_D + k] != sf[SF_TARGET + k]:
                    same = False
        else:
            for k in range(3):
                if sf[SF_POS_SP + k] != sf[SF_TARGET + k]:
                    same = False
        if same and math.sqrt(e2) <= sf[SF_TOL] * (1.0 + _REL) and math.sqrt(v2) <= sf[SF_STOL] * (1.0 + _REL):
            return True
    elif pred == PR_HOLD:
        if elapsed >= si[SI_TIMEOUT]:
            return True
    elif pred == PR_LAND:
        if (grounded and elapsed > 0) or elapsed >= si[SI_TIMEOUT]:
            return True
    att = si[SI_ATT]
    if att == AT_WAIT:
        if x[I_POS + 2] <= sf[SF_TRIGGER_Z]:
            return True
    elif att == AT_RAMP:
        if si[SI_CONST_SINCE] < 0 and t - si[SI_ATT_T0] >= si[SI_ATT_DUR] - 1:
            return True
    return False


@njit(cache=True, nogil=True)  # the envelope-margin and recording workers run meanwhile
def run_ticks(n, t0, x, u, prm, dt_phys, grounded, sf_out, wind_tab, rp, cp, cs, last_us, policy, m_pinv, n_a, n_b, A, B, C, cone, afmax, M, weights,
              lipschitz, kf, wmax, amax, sf, si, rows, row0, off, fmax, sat_level, aux, res, sens_p, sens_i, sens_b, sens_h, rng, so, use_ekf,
              xn, P, es, ep, eh, xe, er, eacc, srows, erows):
    """Run up to ``n`` control ticks from sim time ``t0`` [us] (see the module docstring).

    ``x``, ``u``: the simulator's state and input vectors (advanced in place); ``sf_out`` (3,)
    gets the specific force after the last physics step and ``res[R_TOUCHDOWN]``/the return
    value the largest touchdown speed. ``cp``, ``cs``: the controller's parameter and state
    vectors; ``sf``, ``si``: the executor's segment; ``rows[row0 + j]`` and ``aux[j]`` receive
    tick j's FlightData row and aux numbers. ``res`` (int64) gets the ``R_*`` results.
    Sensing and estimation (``sens_*``, ``rng``: the sensor suite's arrays; ``xn``..``eh``: the
    EKF's; see :func:`missions.sense_estimate.sense_and_estimate`): ``xe`` holds the state the
    executor and controller see at ``t0`` and is advanced after each tick's physics;
    ``srows[j]``/``erows[j]`` receive tick j's sensor output and estimate record.
    Returns (last touchdown speed [m/s] or -1, time of the last tick run [us])."""
    ctrl_us = rp[RP_CTRL_US]
    spt = rp[RP_STEPS_PER_TICK]
    wsteps = rp[RP_WIND_STEPS]
    wpt = rp[RP_WIND_PER_TICK]
    wconst = rp[RP_WIND_CONST] != 0
    ground = rp[RP_GROUND] != 0
    phase = rp[RP_PHASE]
    settle = rp[RP_SETTLE_US]
    wrap = rp[RP_WRAP] != 0
    out = np.empty(51)
    zero3 = np.zeros(3)
    omega_ff = np.zeros(3)
    vel_ff = np.zeros(3)
    acc_ff = np.zeros(3)
    shaped = np.zeros(9)
    pos_sp = np.empty(3)
    eul_ref = np.empty(3)
    q_sp = np.empty(4)
    pos = np.empty(3)
    vel = np.empty(3)
    q = np.empty(4)
    om = np.empty(3)
    epos = np.empty(3)
    evel = np.empty(3)
    eq = np.empty(4)
    eom = np.empty(3)
    speed = np.empty(4)
    tilt = np.empty(4)
    td_last = -1.0
    bad = 0
    crashed = 0
    res[R_REASON] = REASON_N
    res[R_TOUCHDOWN] = 0
    t = t0
    last = last_us
    j = 0
    while j < n:
        t = t0 + j * ctrl_us
        if _event_possible(t, xe, grounded, sf, si):
            res[R_REASON] = REASON_EVENT
            break
        for k in range(3):  # the tick's state (a VehicleState copy in the per-tick path)
            pos[k] = x[I_POS + k]
            vel[k] = x[I_VEL + k]
            om[k] = x[I_OMEGA + k]
        for k in range(4):
            q[k] = x[I_QUAT + k]
            speed[k] = x[I_ROTOR + k]
            tilt[k] = x[I_TILT + k]
            eq[k] = xe[I_QUAT + k]
        for k in range(3):  # what the executor and controller see (the estimate)
            epos[k] = xe[I_POS + k]
            evel[k] = xe[I_VEL + k]
            eom[k] = xe[I_OMEGA + k]
        # ---- executor: the setpoint of this tick
        elapsed = t - si[SI_STEP_T0]
        pm = si[SI_PM]
        if pm == PM_GOTO:
            dist = sf[SF_DIST]
            s = min(1.0, sf[SF_SPEED] * elapsed * 1e-6 / dist) if dist > 0 else 1.0
            changed = False
            for k in range(3):
                v = sf[SF_FROM + k] + s * sf[SF_D + k]
                if v != sf[SF_POS_SP + k]:
                    changed = True
                sf[SF_POS_SP + k] = v
            if changed:
                si[SI_REACHED] = -1
        elif pm == PM_AUTO:
            auto_setpoint(sf[SF_TRAJ:SF_TRAJ + NTRAJ], sf[SF_LIM:SF_LIM + NLIM], sf[SF_TARGET:SF_TARGET + 3], epos, t, si[SI_TKO] != 0, shaped)
            for k in range(3):
                sf[SF_POS_SP + k] = shaped[k]
                vel_ff[k] = shaped[3 + k]
                acc_ff[k] = shaped[6 + k]
        elif pm == PM_LAND:
            sf[SF_POS_SP] = sf[SF_FROM]
            sf[SF_POS_SP + 1] = sf[SF_FROM + 1]
            sf[SF_POS_SP + 2] = sf[SF_FROM + 2] + sf[SF_DESCENT] * elapsed * 1e-6
        for k in range(3):
            pos_sp[k] = sf[SF_POS_SP + k]
            omega_ff[k] = 0.0
        att = si[SI_ATT]
        if att == AT_CONST:
            for k in range(3):
                eul_ref[k] = sf[SF_KEY + k]
            for k in range(4):
                q_sp[k] = sf[SF_QSP + k]
        else:
            yaw = sf[SF_KEY + 2]
            if att == AT_WAIT:
                b = 0.0
            else:
                dur = si[SI_ATT_DUR]
                s = (t - si[SI_ATT_T0]) / dur
                rate = sf[SF_BETA] / (dur * 1e-6) if s < 1.0 else 0.0
                if s >= 1.0:
                    s = 1.0
                b = sf[SF_BETA] * s
                if si[SI_RATE_FF] != 0 and rate != 0.0:
                    omega_ff[0] = rate
                    omega_ff[1] = rate * math.cos(b)
                    omega_ff[2] = -rate * math.sin(b)
            eul_ref[0] = b
            eul_ref[1] = b
            eul_ref[2] = yaw
            qq = euler_to_quat(b, b, yaw)
            for k in range(4):
                q_sp[k] = qq[k]
        # ---- controller + allocator (the controller's own compiled step)
        dt = (t - last) * 1e-6 if t > last else 1e-6 * ctrl_us
        hold = grounded and pos_sp[2] > epos[2] - 0.05
        if pm == PM_AUTO:
            mode, demand, _, _ = _control_step(out, cp, cs, dt, epos, evel, eq, eom, pos_sp, q_sp, vel_ff, omega_ff, False, hold, acc_ff, policy,
                                               m_pinv, n_a, n_b, A, B, C, cone, afmax, M, weights, lipschitz, kf)
        else:
            mode, demand, _, _ = _control_step(out, cp, cs, dt, epos, evel, eq, eom, pos_sp, q_sp, zero3, omega_ff, False, hold, zero3, policy,
                                               m_pinv, n_a, n_b, A, B, C, cone, afmax, M, weights, lipschitz, kf)
        if mode < 0:  # a non-finite wrench: only from a non-finite state (caught below)
            res[R_REASON] = REASON_DIVERGED
            break
        last = t
        # ---- bookkeeping and the row
        if phase == PHASE_AIR and grounded:
            crashed = 1
        airborne = phase != PHASE_PRE and not grounded
        since = si[SI_CONST_SINCE]
        fill_row(rows[row0 + j], off, t * 1e-6, pos, pos_sp, vel, q, q_sp, eul_ref, speed, kf, out[OUT_THRUST:OUT_THRUST + 4], fmax, tilt,
                 out[OUT_TILT:OUT_TILT + 4], out[O_WRENCH:O_WRENCH + 6], out[OUT_ACHIEVED:OUT_ACHIEVED + 6], out[O_DF:O_DF + 3],
                 out[O_DM:O_DM + 3], sat_level, demand, mode >= 2, airborne and since >= 0 and t >= since + settle,
                 airborne and si[SI_REACHED] >= 0, airborne, si[SI_STEP])
        a = aux[j]
        for k in range(4):
            a[AUX_QUAT + k] = q[k]
            a[AUX_QSP + k] = q_sp[k]
            a[AUX_TILT + k] = tilt[k]
            a[AUX_SPEED_CMD + k] = out[OUT_SPEED + k]
            a[AUX_TILT_CMD + k] = out[OUT_TILT + k]
        srows[j, :] = so
        erows[j, :] = er
        # ---- actuators and physics (Simulator.command + Simulator.advance)
        bad += sanitize_into(u[U_CMD_W:U_CMD_W + 4], u[U_CMD_T:U_CMD_T + 4], out[OUT_SPEED:OUT_SPEED + 4], out[OUT_TILT:OUT_TILT + 4], wmax,
                             amax, wrap)
        steps = spt
        w = 0
        while steps > 0:
            if wconst:
                m = steps
            else:
                m = min(steps, wsteps)
                for k in range(3):
                    u[U_WIND + k] = wind_tab[j * wpt + w, k]
                w += 1
            o = simulate(x, u, prm, dt_phys, m, ground, grounded)
            grounded = o[0] > 0.5
            sf_out[0] = o[1]
            sf_out[1] = o[2]
            sf_out[2] = o[3]
            if o[4] >= 0.0:
                td_last = o[4]
                res[R_TOUCHDOWN] = 1
            steps -= m
        j += 1
        finite = True
        for k in range(NX):
            if not math.isfinite(x[k]):
                finite = False
        if not finite:
            res[R_REASON] = REASON_DIVERGED
            break
        sense_and_estimate(t + ctrl_us, x, sf_out, sens_p, sens_i, sens_b, sens_h, rng, so, use_ekf, xn, P, es, ep, eh, xe, er, eacc)
    res[R_TICKS] = j
    res[R_GROUNDED] = 1 if grounded else 0
    res[R_BAD] = bad
    res[R_CRASHED] = crashed
    return td_last, last
