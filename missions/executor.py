"""Mission steps -> full-pose setpoints, driven by telemetry on sim time.

This module knows nothing about how telemetry arrives or how setpoints reach the vehicle: the
in-process runner (:mod:`missions.runner`) feeds it the simulator's state and hands the
setpoint to the controller; a MAVSDK link can feed it telemetry from a real/SITL vehicle and
send the setpoint as an offboard command. Every wait is a predicate on telemetry with a
sim-time timeout (``time_us`` of the telemetry); nothing here sleeps on the wall clock.

Semantics:

* Position steps (``takeoff``, ``goto``, ``land``) and ``hold`` run one after another; a step
  completes when its predicate holds (within tolerance / on ground / time elapsed) or fails
  when its timeout expires (recorded as an event, the mission goes on with the next step).
* Attitude steps (``attitude_step``, ``attitude_ramp``) replace the attitude reference and
  complete at once: the attitude profile then runs alongside the following position steps
  (position and attitude are independent, the point of the vehicle).
* ``takeoff.altitude_m`` is above the start point (the first telemetry position).
* Attitude feed-forward: while an eq. (57) ramp runs (roll = pitch = beta s(t), s = (t - t0) /
  duration, yaw constant) the setpoint carries ``omega_frd``, the body rates of the reference
  from the analytic derivative (ZYX Euler-rate map with d(phi)/dt = d(theta)/dt = beta /
  duration, d(psi)/dt = 0: ``[phi', theta' cos(phi), -theta' sin(phi)]``, which equals
  ``2 vec(q_d^* (x) dq_d/dt)``); zero before and after the ramp and for constant references.
  It is **off by default** (``MissionExecutor(steps, rate_feedforward=True)`` turns it on):
  measured on the paper missions it lowers the error *during* the ramp (90 deg: ~3 deg instead
  of ~25 deg) but raises it after the ramp ends (90 deg: 8.7 deg vs 6.7 deg; 61 deg: 4.5 vs
  3.4 deg) -- Table II's rate Kd (0.2 N m s^2/rad, 8x J_xx) acts on the rate setpoint's
  derivative, so the feed-forward's step at the ramp's end becomes a torque kick that the slow
  (~1 rad/s) attitude loop takes seconds to absorb. Over MAVLink only the attitude is sent, so
  off is also what the autopilot process flies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np

from tiltsil.records import fast_instance
from tiltsil.setpoint import PoseSetpoint
from tiltsil.clock import s_to_us
from tiltsil.frames import euler_to_quat

from tiltsil.autopilot import setpoint_shaping as _shp

from .schema import AttitudeRamp, AttitudeStep, Goto, Hold, Land, Step, Takeoff

#: setpoint modes of a mission (``setpoints`` key; PX4's AUTO vs OFFBOARD)
SETPOINT_MODES = ("auto", "offboard")


class Telemetry(Protocol):
    """What the executor reads (a simulator ``VehicleState`` satisfies it)."""

    time_us: int
    position_ned: np.ndarray
    velocity_ned: np.ndarray
    quat: np.ndarray
    on_ground: bool


@dataclass
class MissionEvent:
    time_us: int
    step_index: int
    kind: str
    event: str  # "start", "done", "timeout", "ramp_start", "ramp_done", "mission_done"
    detail: str = ""

    def as_dict(self) -> dict:
        return {"time_us": self.time_us, "step_index": self.step_index, "kind": self.kind, "event": self.event, "detail": self.detail}


@dataclass
class SetpointInfo:
    """The setpoint of this tick plus what the metrics need."""

    setpoint: PoseSetpoint
    step_index: int  # current blocking step (len(steps) when finished)
    step_kind: str
    euler_ref_rad: np.ndarray  # (3,) roll, pitch, yaw of the attitude reference
    attitude_constant_since_us: int | None  # when the attitude reference last changed (None: moving)
    waypoint_reached_since_us: int | None  # position target reached and unchanged since (None: not)
    done: bool


class _AttitudeProfile:
    """Attitude reference as a function of telemetry (eq. (57) or a constant)."""

    def __init__(self, step: AttitudeStep | AttitudeRamp | None, now_us: int, index: int = -1):
        self.step = step
        self.index = index
        self.t0_us: int | None = None  # ramp start
        self.euler_rate = 0.0  # d(roll)/dt = d(pitch)/dt of the reference [rad/s] (ramps only)
        self.constant_since_us: int | None = now_us if not isinstance(step, AttitudeRamp) else None
        if isinstance(step, AttitudeStep):
            self._const = tuple(float(v) for v in np.radians([step.roll_deg, step.pitch_deg, step.yaw_deg]))
        elif step is None:
            self._const = (0.0, 0.0, 0.0)
        else:
            self._const = None
            self._yaw = math.radians(step.yaw_deg)
            self._beta = math.radians(step.beta_deg)
            self._dur_us = s_to_us(step.duration_s)

    def euler(self, tel: Telemetry, events: list) -> tuple[float, float, float]:
        """(roll, pitch, yaw) [rad] of the reference at ``tel.time_us``."""
        st = self.step
        if self._const is not None:
            return self._const
        t = tel.time_us
        yaw = self._yaw
        if self.t0_us is None:
            z = tel.position_ned[2]
            if z <= st.trigger_z_m:
                self.t0_us = t
                events.append(MissionEvent(t, self.index, st.kind, "ramp_start", f"z = {z:.2f} m"))
            else:
                self.euler_rate = 0.0
                return (0.0, 0.0, yaw)
        s = (t - self.t0_us) / self._dur_us
        self.euler_rate = self._beta / (self._dur_us * 1e-6) if s < 1.0 else 0.0
        if s >= 1.0:
            if self.constant_since_us is None:
                self.constant_since_us = self.t0_us + self._dur_us
                events.append(MissionEvent(t, self.index, st.kind, "ramp_done", f"beta = {st.beta_deg} deg"))
            s = 1.0
        b = self._beta * s
        return (b, b, yaw)


class MissionExecutor:
    """Turns a step list into setpoints; call :meth:`update` once per control tick."""

    def __init__(self, steps: Sequence[Step], rate_feedforward: bool = False, setpoints: str = "offboard", position_control=None):
        """``rate_feedforward``: attach the ramp's body rates as ``omega_frd`` (off by default,
        see the module docstring). ``setpoints``: ``"auto"`` shapes every take-off/goto target
        into PX4's jerk-limited AUTO trajectory (:mod:`autopilot.setpoint_shaping`, limits from
        ``position_control``, a ``tiltsil.config.PositionControl``; a goto's ``speed_m_s`` is
        then its cruise speed, as PX4's DO_CHANGE_SPEED); ``"offboard"`` hands the targets to
        the controller as they are (a step, or the ``speed_m_s`` ramp), as PX4 does offboard."""
        if setpoints not in SETPOINT_MODES:
            raise ValueError(f"setpoints = {setpoints!r}: expected one of {', '.join(SETPOINT_MODES)}")
        self.steps = tuple(steps)
        self.rate_feedforward = rate_feedforward
        self.setpoints = setpoints
        if setpoints == "auto":
            if position_control is None:
                from tiltsil.config import PositionControl

                position_control = PositionControl()
            self._pc = position_control
        self._shaping = False  # an AUTO trajectory drives the position setpoint
        self._traj = np.zeros(_shp.NTRAJ)
        self._lim = np.zeros(_shp.NLIM)
        self._auto_target = np.zeros(3)
        self._takeoff = False
        self._shape_out = np.zeros(9)
        self._vel_ff: np.ndarray | None = None
        self._acc_ff: np.ndarray | None = None
        self.events: list[MissionEvent] = []
        self.failures: list[str] = []
        self._index = -1
        self._start_pos: np.ndarray | None = None
        self._pos_sp: np.ndarray | None = None
        self._att: _AttitudeProfile | None = None
        self._step_t0 = 0
        self._reached_since: int | None = None
        self._goto_from: np.ndarray | None = None
        self._done = False
        self._q_key: tuple | None = None
        self._q = None
        self._tgt_index = -2  # step index whose (fixed) target is cached in _tgt
        self._tgt: np.ndarray | None = None
        self._tgt_timeout_us = 0

    @property
    def done(self) -> bool:
        return self._done

    @property
    def step_index(self) -> int:
        return self._index

    # ------------------------------------------------------------------ stepping
    def _begin(self, i: int, tel: Telemetry) -> None:
        self._index = i
        t = tel.time_us
        self._step_t0 = t
        if i >= len(self.steps):
            if not self._done:
                self._done = True
                self.events.append(MissionEvent(t, i, "", "mission_done"))
            return
        st = self.steps[i]
        self.events.append(MissionEvent(t, i, st.kind, "start"))
        self._takeoff = False
        if isinstance(st, (AttitudeStep, AttitudeRamp)):
            self._att = _AttitudeProfile(st, t, i)
            self.events.append(MissionEvent(t, i, st.kind, "done"))
            self._begin(i + 1, tel)
            return
        if self.setpoints == "auto" and isinstance(st, (Takeoff, Goto)):
            self._begin_auto(st, tel)
        elif isinstance(st, Takeoff):
            self._set_target(self._start_pos + np.array([0.0, 0.0, -st.altitude_m]))
        elif isinstance(st, Goto):
            self._goto_from = self._pos_sp.copy()
            target = np.array(st.position_ned_m, dtype=float)
            self._set_target(target if st.speed_m_s is None else self._goto_from.copy())
        elif isinstance(st, Land):
            self._reached_since = None
            self._shaping = False
            self._vel_ff = self._acc_ff = None
            self._goto_from = np.array(tel.position_ned, dtype=float)

    def _begin_auto(self, st, tel: Telemetry) -> None:
        """A take-off or goto in AUTO: the trajectory heads for its target (starting at the
        current setpoint at rest if no trajectory runs yet, as PX4 starts its AUTO task)."""
        if not self._shaping:
            _shp.traj_reset(self._traj, self._pos_sp, _ZERO3, _ZERO3)
            self._shaping = True
        if isinstance(st, Takeoff):
            self._auto_target = self._start_pos + np.array([0.0, 0.0, -st.altitude_m])
            self._takeoff = True
        else:
            self._goto_from = self._pos_sp.copy()
            self._auto_target = np.array(st.position_ned_m, dtype=float)
        self._lim = _shp.limits_vector(self._pc, getattr(st, "speed_m_s", None))
        self._reached_since = None

    def _set_target(self, p: np.ndarray) -> None:
        changed = self._pos_sp is None or not np.array_equal(p, self._pos_sp)
        self._pos_sp = np.array(p, dtype=float)
        if changed:
            self._reached_since = None

    def _finish(self, tel: Telemetry, event: str = "done", detail: str = "") -> None:
        st = self.steps[self._index]
        self.events.append(MissionEvent(tel.time_us, self._index, st.kind, event, detail))
        if event == "timeout":
            self.failures.append(f"steps[{self._index}] ({st.kind}): timed out after {detail}")
        self._begin(self._index + 1, tel)

    def update(self, tel: Telemetry) -> SetpointInfo:
        t = int(tel.time_us)
        pos = np.asarray(tel.position_ned, dtype=float)
        if self._index < 0:
            self._start_pos = pos.copy()
            self._pos_sp = pos.copy()
            self._att = _AttitudeProfile(None, t)
            self._begin(0, tel)
        # advance through as many steps as complete on this tick (bounded by the step count)
        for _ in range(len(self.steps) + 1):
            if self._done:
                break
            st = self.steps[self._index]
            elapsed = t - self._step_t0
            if isinstance(st, (Takeoff, Goto)):
                if self._tgt_index != self._index:  # the target of a step is fixed: once per step
                    self._tgt = self._start_pos + np.array([0.0, 0.0, -st.altitude_m]) if isinstance(st, Takeoff) else np.array(st.position_ned_m, float)
                    self._tgt_index = self._index
                    self._tgt_timeout_us = s_to_us(st.timeout_s)
                target = self._tgt
                if self._shaping:
                    pass  # the AUTO trajectory sets the position setpoint below
                elif isinstance(st, Goto) and st.speed_m_s is not None:
                    d = target - self._goto_from
                    dist = float(np.linalg.norm(d))
                    s = min(1.0, st.speed_m_s * elapsed * 1e-6 / dist) if dist > 0 else 1.0
                    self._set_target(self._goto_from + s * d)
                e = target - pos
                err = math.sqrt(e.dot(e))  # == np.linalg.norm (which is sqrt(x.dot(x)))
                if err <= st.tolerance_m and _norm(tel.velocity_ned) <= st.speed_tolerance_m_s and (
                        self._shaping or np.array_equal(self._pos_sp, target)):
                    self._reached_since = t
                    self._finish(tel, "done", f"error {err:.3f} m")
                    continue
                if elapsed >= self._tgt_timeout_us:
                    self._finish(tel, "timeout", f"{st.timeout_s:g} s (error {err:.2f} m)")
                    continue
            elif isinstance(st, Hold):
                if elapsed >= s_to_us(st.seconds):
                    self._finish(tel)
                    continue
            elif isinstance(st, Land):
                z = self._goto_from[2] + st.descent_speed_m_s * elapsed * 1e-6
                self._pos_sp = np.array([self._goto_from[0], self._goto_from[1], z])
                if bool(getattr(tel, "on_ground", False)) and elapsed > 0:
                    self._finish(tel, "done", "touchdown")
                    continue
                if elapsed >= s_to_us(st.timeout_s):
                    self._finish(tel, "timeout", f"{st.timeout_s:g} s")
                    continue
            break
        if self._shaping:  # PX4's FlightTaskAuto: the trajectory's position/velocity/acceleration
            o = self._shape_out
            _shp.auto_setpoint(self._traj, self._lim, self._auto_target, pos, t, self._takeoff, o)
            self._pos_sp = o[0:3].copy()
            self._vel_ff = o[3:6].copy()
            self._acc_ff = o[6:9].copy()
        key = self._att.euler(tel, self.events)
        if key != self._q_key:  # the quaternion of a constant reference is computed once
            self._q_key, self._q = key, euler_to_quat(*key)
        q = self._q
        rate = self._att.euler_rate if self.rate_feedforward else 0.0
        if rate != 0.0:  # body rates of the ramping reference (ZYX Euler-rate map, yaw rate 0)
            phi = key[0]
            omega_ff = np.array([rate, rate * math.cos(phi), -rate * math.sin(phi)])
        else:
            omega_ff = _ZERO3
        kind = self.steps[self._index].kind if not self._done else "done"
        # (PoseSetpoint(...) and SetpointInfo(...) through tiltsil.records.fast_instance: every tick)
        sp = fast_instance(PoseSetpoint, {"position_ned": self._pos_sp.copy(), "quat": q, "velocity_ned": self._vel_ff, "omega_frd": omega_ff,
                                          "accel_ned": self._acc_ff})
        info = fast_instance(
            SetpointInfo,
            {
                "setpoint": sp,
                "step_index": self._index,
                "step_kind": kind,
                "euler_ref_rad": np.array(key, dtype=float),
                "attitude_constant_since_us": self._att.constant_since_us,
                "waypoint_reached_since_us": self._reached_since,
                "done": self._done,
            }
        )
        return info


    # ------------------------------------------------------------------ compiled stretches
    def quiet_segment(self) -> tuple[np.ndarray, np.ndarray, str] | None:
        """The current step and attitude profile as numbers, for a compiled loop that computes
        this executor's setpoints itself on *quiet* ticks (``missions.fast_loop``): ticks on
        which no step can complete or time out and no ramp can start or end. ``(seg_f, seg_i,
        step_kind)`` in the layout of :mod:`missions.fast_loop` (``SF_*``/``SI_*``), or None
        when the executor is not in a state the loop models (before the first update, a step
        whose target is not set yet): the caller then calls :meth:`update`. The loop reports
        the setpoint state back with :meth:`apply_quiet`."""
        from .fast_loop import (AT_CONST, AT_RAMP, AT_WAIT, NSF, NSI, PM_FIXED, PM_GOTO, PM_LAND, PR_HOLD, PR_LAND, PR_NONE, PR_REACH,
                                SF_BETA, SF_D, SF_DESCENT, SF_DIST, SF_FROM, SF_KEY, SF_POS_SP, SF_QSP, SF_SPEED, SF_STOL, SF_TARGET,
                                SF_TOL, SF_TRIGGER_Z, SI_ATT, SI_ATT_DUR, SI_ATT_T0, SI_CONST_SINCE, SI_PM, SI_PRED, SI_RATE_FF,
                                SI_REACHED, SI_STEP, SI_STEP_T0, SI_TIMEOUT, PM_AUTO, SF_TRAJ, SF_LIM, SI_TKO)
        from tiltsil.autopilot.setpoint_shaping import NLIM, NTRAJ

        if self._index < 0 or self._att is None or self._pos_sp is None:
            return None
        f = np.zeros(NSF)
        i = np.zeros(NSI, dtype=np.int64)
        f[SF_POS_SP : SF_POS_SP + 3] = self._pos_sp
        i[SI_STEP] = self._index
        i[SI_STEP_T0] = self._step_t0
        i[SI_REACHED] = -1 if self._reached_since is None else self._reached_since
        i[SI_RATE_FF] = 1 if self.rate_feedforward else 0
        i[SI_PM], i[SI_PRED] = PM_FIXED, PR_NONE
        if self._shaping:
            i[SI_PM] = PM_AUTO
            i[SI_TKO] = 1 if self._takeoff else 0
            f[SF_TARGET : SF_TARGET + 3] = self._auto_target
            f[SF_TRAJ : SF_TRAJ + NTRAJ] = self._traj
            f[SF_LIM : SF_LIM + NLIM] = self._lim
        if not self._done:
            st = self.steps[self._index]
            if isinstance(st, (Takeoff, Goto)):
                if self._tgt_index != self._index:
                    return None
                i[SI_PRED] = PR_REACH
                f[SF_TARGET : SF_TARGET + 3] = self._tgt
                f[SF_TOL], f[SF_STOL] = st.tolerance_m, st.speed_tolerance_m_s
                i[SI_TIMEOUT] = self._tgt_timeout_us
                if self._shaping:
                    pass
                elif isinstance(st, Goto) and st.speed_m_s is not None:
                    d = self._tgt - self._goto_from
                    i[SI_PM] = PM_GOTO
                    f[SF_FROM : SF_FROM + 3] = self._goto_from
                    f[SF_D : SF_D + 3] = d
                    f[SF_DIST] = float(np.linalg.norm(d))
                    f[SF_SPEED] = st.speed_m_s
            elif isinstance(st, Hold):
                i[SI_PRED] = PR_HOLD
                i[SI_TIMEOUT] = s_to_us(st.seconds)
            elif isinstance(st, Land):
                i[SI_PM], i[SI_PRED] = PM_LAND, PR_LAND
                f[SF_FROM : SF_FROM + 3] = self._goto_from
                f[SF_DESCENT] = st.descent_speed_m_s
                i[SI_TIMEOUT] = s_to_us(st.timeout_s)
            else:
                return None
        att = self._att
        i[SI_CONST_SINCE] = -1 if att.constant_since_us is None else att.constant_since_us
        if att._const is not None:
            i[SI_ATT] = AT_CONST
            f[SF_KEY : SF_KEY + 3] = att._const
            f[SF_QSP : SF_QSP + 4] = euler_to_quat(*att._const)
        else:
            f[SF_KEY + 2] = att._yaw
            f[SF_BETA] = att._beta
            i[SI_ATT_DUR] = att._dur_us
            if att.t0_us is None:
                i[SI_ATT] = AT_WAIT
                f[SF_TRIGGER_Z] = att.step.trigger_z_m
            else:
                i[SI_ATT] = AT_RAMP
                i[SI_ATT_T0] = att.t0_us
        kind = self.steps[self._index].kind if not self._done else "done"
        return f, i, kind

    def apply_quiet(self, seg_f: np.ndarray, seg_i: np.ndarray) -> None:
        """Take back the setpoint state a compiled loop advanced (see :meth:`quiet_segment`)."""
        from .fast_loop import SF_POS_SP, SF_TRAJ, SI_PM, SI_REACHED, PM_AUTO
        from tiltsil.autopilot.setpoint_shaping import NTRAJ

        self._pos_sp = np.array(seg_f[SF_POS_SP : SF_POS_SP + 3])
        if seg_i[SI_PM] == PM_AUTO:  # the trajectory the loop advanced, and its last setpoint
            self._traj[:] = seg_f[SF_TRAJ : SF_TRAJ + NTRAJ]
            o = self._shape_out
            _shp.trajectory_outputs(self._traj, o)
            self._vel_ff = o[3:6].copy()
            self._acc_ff = o[6:9].copy()
        r = int(seg_i[SI_REACHED])
        self._reached_since = None if r < 0 else r


_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False


def _norm(v) -> float:
    """``float(np.linalg.norm(v))`` of a 3-vector, without its generic dispatch."""
    v = np.asarray(v, dtype=float)
    return math.sqrt(v.dot(v))
