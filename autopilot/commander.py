"""Commander: arming, PX4 flight modes, take-off / land / hold, offboard setpoints and their
timeout. Pure logic on sim time (integer µs); no I/O. ``gcs_link`` turns MAVLink into calls
here, ``runner`` calls :meth:`Commander.step` once per control step and hands the returned
:class:`~autopilot.controller.PoseSetpoint` to the controller (``None``: motors idle / off).

Modes are PX4's custom modes (``px4_custom_mode.h``): ``custom_mode = main << 16 | sub << 24``.
Supported: AUTO.LOITER (Hold, the boot mode as in PX4), AUTO.TAKEOFF, AUTO.LAND, AUTO.MISSION
(:mod:`autopilot.auto_mission`, gated by PX4's feasibility check :mod:`autopilot.mission_feasibility`),
AUTO.RTL (:mod:`autopilot.rtl`), OFFBOARD. Others are DENIED (PX4 denies a mode it cannot run the
same way). The geofence (:mod:`autopilot.geofence`) is checked every 200 ms of sim time while
armed; a breach triggers ``GF_ACTION`` and blocks arming.

Behaviour, PX4's where PX4 defines it:

* Arm (400): DENIED until the estimate is ready (pre-arm check), or in a mode other than
  Hold/Offboard/Takeoff. Disarm: DENIED while flying unless forced (param2 = 21196).
* Take-off (22): armed only. Target altitude = param7 (AMSL) if finite, else home + ``MIS_TAKEOFF_ALT``.
  The position setpoint climbs from the current altitude at ``MPC_TKO_SPEED`` (with that velocity
  as feed-forward) above the take-off point; within ``NAV_ACC_RAD`` of the target the mode becomes
  Hold at the target (PX4 also ends a take-off in Hold).
* Land (21): the setpoint descends at ``MPC_LAND_SPEED`` above the land point; landed when the
  estimate's land detector says on ground (or the vehicle stops 0.25 m above a setpoint that keeps
  sinking) for 0.5 s; motors then idle and the vehicle disarms after ``COM_DISARM_LAND``.
* After having been airborne, on the ground (land detector) for ``COM_DISARM_LAND`` in any mode ->
  disarm (PX4's auto-disarm). No pre-flight auto-disarm (PX4's ``COM_DISARM_PRFLT``) here.
* Hold: position captured on entry, attitude level at the current yaw.
* Geofence (``GF_MAX_HOR_DIST`` from home, ``GF_MAX_VER_DIST`` above it, ``FENCE_BELOW_HOME_M``
  below it): an offboard position target outside it is refused (not a setpoint: the last one
  holds; :meth:`Commander.offboard_position` returns the reason for a STATUSTEXT), and a
  position moved by velocity targets stops at the fence. Velocity targets are clamped to
  ``MPC_XY_VEL_MAX`` / ``MPC_Z_VEL_MAX_UP`` / ``MPC_Z_VEL_MAX_DN`` as PX4 clamps them.
* Controller failsafe (:meth:`Commander.controller_failure`): the controller could not produce
  a finite output -> Hold at the current position; a second failure within 2 s of sim time ->
  Land.
* Offboard (DO_SET_MODE 6): needs a setpoint received within ``COM_OF_LOSS_T``. Position comes from
  the last SET_POSITION_TARGET_LOCAL_NED (velocity-only targets move the position setpoint),
  attitude from the last SET_ATTITUDE_TARGET; each keeps its last value (the attitude falls back to
  level at the position target's yaw while no attitude target has been received in this offboard
  session). No setpoint of either kind for more than ``COM_OF_LOSS_T`` of sim time -> Hold at the
  current position, level.
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as M

from tiltsil.clock import s_to_us, us_to_s
from tiltsil.frames import euler_to_quat, quat_normalize, quat_to_euler
from tiltsil.setpoint import PoseSetpoint
from tiltsil.vehicle_model.geodesy import Home

from . import geofence as gf
from .mission_feasibility import NO_MISSION, START_DENIED, Feasibility, check_mission
from .rtl import Rtl

# PX4 custom main modes / AUTO sub modes
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
SUB_READY, SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND = 1, 2, 3, 4, 5, 6

# MAV_RESULT
ACCEPTED = M.MAV_RESULT_ACCEPTED
TEMPORARILY_REJECTED = M.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = M.MAV_RESULT_DENIED
UNSUPPORTED = M.MAV_RESULT_UNSUPPORTED
FAILED = M.MAV_RESULT_FAILED
# MAV_LANDED_STATE
LANDED_ON_GROUND = M.MAV_LANDED_STATE_ON_GROUND
LANDED_IN_AIR = M.MAV_LANDED_STATE_IN_AIR
LANDED_TAKEOFF = M.MAV_LANDED_STATE_TAKEOFF
LANDED_LANDING = M.MAV_LANDED_STATE_LANDING

#: Offboard position targets more than this below home are refused (the simulator's ground is
#: flat at the home altitude: such a target only drives the vehicle into the ground) [m].
FENCE_BELOW_HOME_M = 1.0
#: Offboard velocity targets faster than this are refused, not clamped (a unit slip or junk) [m/s].
VELOCITY_ABSURD_M_S = 100.0
#: A second controller failure within this time of the first one's Hold turns it into Land [us].
FAILSAFE_ESCALATE_US = 2_000_000
#: events kept for the status (the oldest are dropped; ``events_total`` counts them all)
EVENTS_KEPT = 1000

FORCE_MAGIC = 21196


def custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def mode_name(main: int, sub: int) -> str:
    if main == MAIN_AUTO:
        return {SUB_TAKEOFF: "TAKEOFF", SUB_LOITER: "HOLD", SUB_LAND: "LAND", SUB_MISSION: "MISSION",
                SUB_RTL: "RTL", SUB_READY: "READY"}.get(sub, f"AUTO.{sub}")
    return {MAIN_OFFBOARD: "OFFBOARD", MAIN_POSCTL: "POSCTL", MAIN_MANUAL: "MANUAL", MAIN_ALTCTL: "ALTCTL",
            MAIN_ACRO: "ACRO", MAIN_STABILIZED: "STABILIZED"}.get(main, f"MODE.{main}")


#: what the commander asks of the controller: the one full-pose setpoint type
Setpoint = PoseSetpoint


def level_quat(yaw: float) -> np.ndarray:
    return euler_to_quat(0.0, 0.0, yaw)


class Commander:
    def __init__(self, params):
        self.p = params
        self.armed = False
        self.main, self.sub = MAIN_AUTO, SUB_LOITER
        self.flying = False  # controller engaged (take-off started / offboard while armed)
        self.auto = None  # autopilot.auto_mission.AutoMission: AUTO.MISSION (None: mode refused)
        self.events: list[tuple[int, str]] = []
        self.events_total = 0
        self.stage = "commander"  # the part of step() running (the runner names a failure by it)
        self.time_us = 0
        self.origin_fn = lambda: None  # -> home (lat deg, lon deg, alt m AMSL) or None, set by the runner
        self.rtl = Rtl(params)
        self.fence_breach: str | None = None  # the breach kind of the last fence check
        self.fence_breaches = 0
        self._fence_key = None
        self._fence: gf.Geofence | None = None
        self._fence_next_us = 0
        self._checked_key = None  # (mission version, fence version, home) last checked for feasibility
        # hold
        self._hold_pos: np.ndarray | None = None
        self._hold_yaw = 0.0
        # take-off / land
        self._tko_xy = np.zeros(2)
        self._tko_target_z = 0.0
        self._ramp_z = 0.0
        self._land_xy = np.zeros(2)
        self._landed_since: int | None = None
        self._stuck_since: int | None = None
        self._landed_at: int | None = None
        # offboard
        self._ob_pos: np.ndarray | None = None
        self._ob_vel: np.ndarray | None = None
        self._ob_yaw: float | None = None
        self._ob_q: np.ndarray | None = None
        self._ob_pos_t: int | None = None
        self._ob_att_t: int | None = None
        self._ob_last_step: int | None = None
        self.offboard_losses = 0
        self.home_set = False
        self.last_setpoint: Setpoint | None = None
        self._airborne = False  # has left the ground since arming (for the auto-disarm)
        self._ground_since: int | None = None
        self.offboard_setpoint_log: list[tuple[int, tuple[float, float, float]]] = []  # position changes
        self.refused_setpoints = 0
        self.controller_failures = 0
        self._failsafe_since: int | None = None

    # ------------------------------------------------------------------ helpers
    def _event(self, text: str) -> None:
        self.events.append((self.time_us, text))
        self.events_total += 1
        if len(self.events) > 2 * EVENTS_KEPT:
            del self.events[:-EVENTS_KEPT]

    # ------------------------------------------------------------------ fence, mission validity
    @property
    def store(self):
        return self.auto.store if self.auto is not None else None

    def geofence(self) -> gf.Geofence:
        """The geofence now: GF_MAX_* and the uploaded fence about home (cached)."""
        origin = self.origin_fn()
        st = self.store
        key = (float(self.p["GF_MAX_HOR_DIST"]), float(self.p["GF_MAX_VER_DIST"]), origin,
               st.fence_version if st is not None else 0)
        if key != self._fence_key:
            items = st.lists.get(1, []) if st is not None else []
            fence = gf.Geofence.from_params(self.p, items, Home(*origin) if origin else None)
            kept = [z for z in fence.zones if z.contains(0.0, 0.0) == z.inclusion]
            if len(kept) != len(fence.zones):  # PX4's _updateFence: the upload stays ACCEPTED
                self._event("Geofence invalid, doesn't contain Home position")
                fence.zones = kept
            self._fence = fence
            self._fence_key = key
        return self._fence

    def mission_feasibility(self, est) -> Feasibility:
        """PX4's feasibility check of the stored mission now (autopilot.mission_feasibility)."""
        if self.auto is None:
            return Feasibility(False, NO_MISSION)
        landed = not self.armed or not self.flying or bool(est.on_ground)
        return check_mission(self.store.mission, self.origin_fn(), est.position_ned, landed, self.p, self.geofence())

    def _feasibility_key(self):
        st = self.store
        return (st.version, st.fence_version, self.origin_fn() is not None) if st is not None else None

    def rally_ned(self) -> list:
        """The rally points, NED [m] about home (RTL destinations)."""
        from .mission_items import item_ned

        origin, st = self.origin_fn(), self.store
        if origin is None or st is None:
            return []
        return [item_ned(it, origin, np.zeros(3)) for it in st.lists.get(2, [])]

    def _fence_check(self, t: int, est) -> None:
        """Every 200 ms of sim time (GEOFENCE_CHECK_INTERVAL_US), when GF_ACTION != 0 and home is
        known: a new breach triggers GF_ACTION once (PX4's failsafe: not deferrable; Hold / RTL
        are left by a mode switch, Terminate never)."""
        if t < self._fence_next_us:
            return
        self._fence_next_us = t + gf.CHECK_INTERVAL_US
        action = int(self.p["GF_ACTION"])
        if action == gf.ACTION_NONE or self.origin_fn() is None:
            self.fence_breach = None
            return
        kind = self.geofence().breach(est.position_ned)
        new = kind is not None and kind != self.fence_breach
        self.fence_breach = kind
        if not new:
            return
        self.fence_breaches += 1
        self._event(gf.BREACH_TEXT[kind])
        if not (self.armed and self.flying):
            return
        if action == gf.ACTION_HOLD:
            self._enter_hold(est, "geofence")
        elif action == gf.ACTION_RTL:
            self.return_to_launch(t, est, reason="geofence")
        elif action == gf.ACTION_LAND:
            self.land(t, est)
            self._event("failsafe: land (geofence)")
        elif action == gf.ACTION_TERMINATE:
            self._event("Flight termination active (geofence)")
            self._disarm("flight termination (geofence)")

    @property
    def custom_mode(self) -> int:
        return custom_mode(self.main, self.sub)

    @property
    def mode_name(self) -> str:
        return mode_name(self.main, self.sub)

    def _set_mode(self, main: int, sub: int, reason: str = "") -> None:
        if (main, sub) != (self.main, self.sub):
            if self.main == MAIN_OFFBOARD:
                self._ob_q = None  # attitude stickiness is per offboard session
            if self.auto is not None and (self.main, self.sub) == (MAIN_AUTO, SUB_MISSION):
                self.auto.stop()
            self.main, self.sub = main, sub
            self._event(f"mode {mode_name(main, sub)}" + (f" ({reason})" if reason else ""))

    def _enter_hold(self, est, reason: str = "", position: np.ndarray | None = None) -> None:
        self._hold_pos = np.array(est.position_ned if position is None else position, dtype=float)
        self._hold_yaw = float(quat_to_euler(est.quat)[2])
        self._set_mode(MAIN_AUTO, SUB_LOITER, reason)

    def _offboard_fresh(self, t: int) -> bool:
        last = max(x for x in (self._ob_pos_t, self._ob_att_t, -1) if x is not None)
        return last >= 0 and t - last <= s_to_us(float(self.p["COM_OF_LOSS_T"]))

    def landed_state(self, est) -> int:
        if not self.armed:
            return LANDED_ON_GROUND
        if self.main == MAIN_AUTO and self.sub == SUB_TAKEOFF:
            return LANDED_TAKEOFF
        if self.main == MAIN_AUTO and self.sub == SUB_LAND and self._landed_at is None:
            return LANDED_LANDING
        if self.flying and not est.on_ground:
            return LANDED_IN_AIR
        return LANDED_ON_GROUND

    # ------------------------------------------------------------------ commands
    def arm(self, t: int, est, ready: bool) -> int:
        self.time_us = t
        if self.armed:
            return ACCEPTED
        if not ready:
            self._event("arm denied: pre-arm checks (no estimate / GPS yet)")
            return DENIED
        if not (self.main == MAIN_OFFBOARD or (self.main == MAIN_AUTO and self.sub in (SUB_LOITER, SUB_TAKEOFF, SUB_READY, SUB_MISSION))):
            self._event(f"arm denied in mode {self.mode_name}")
            return DENIED
        if int(self.p["GF_ACTION"]) != gf.ACTION_NONE and self.origin_fn() is not None:
            kind = self.geofence().breach(est.position_ned)
            if kind is not None:  # PX4: a breach is an arming failure in every mode
                self._event(gf.BREACH_TEXT[kind])
                self._event("arm denied: geofence breached")
                return DENIED
        if self.main == MAIN_AUTO and self.sub == SUB_MISSION and not self.mission_feasibility(est).valid:
            self._event(f"arm denied: {NO_MISSION}")
            return DENIED
        self.armed = True
        self.flying = self.main == MAIN_OFFBOARD
        self._landed_at = None
        self._hold_pos = np.array(est.position_ned, dtype=float)
        self._hold_yaw = float(quat_to_euler(est.quat)[2])
        self._event("armed")
        if self.main == MAIN_AUTO and self.sub == SUB_MISSION:  # arming in Mission mode starts it
            self.flying = self.auto.start(t, est)
        return ACCEPTED

    def disarm(self, t: int, est, force: bool = False) -> int:
        self.time_us = t
        if not self.armed:
            return ACCEPTED
        if self.flying and not est.on_ground and not force:
            self._event("disarm denied: not landed")
            return DENIED
        self._disarm("commanded" + (" (forced)" if force else ""))
        return ACCEPTED

    def _disarm(self, why: str) -> None:
        self._airborne = False
        self._ground_since = None
        self.armed = False
        self.flying = False
        self._landed_at = None
        self._event(f"disarmed, {why}")

    def set_mode(self, t: int, est, main: int, sub: int, mission_start: bool = False) -> int:
        self.time_us = t
        if main == MAIN_OFFBOARD:
            if not self._offboard_fresh(t):
                self._event("offboard denied: no setpoint stream")
                return DENIED
            if self.main != MAIN_OFFBOARD:
                self._ob_last_step = t
                if self._ob_pos is None:
                    self._ob_pos = np.array(est.position_ned, dtype=float)
                if self._ob_yaw is None:
                    self._ob_yaw = float(quat_to_euler(est.quat)[2])
            self._set_mode(MAIN_OFFBOARD, 0)
            if self.armed:
                self.flying = True
                self._landed_at = None
            return ACCEPTED
        if main == MAIN_AUTO and sub == SUB_LOITER:
            if not (self.main == MAIN_AUTO and self.sub == SUB_LOITER):
                self._enter_hold(est)
            return ACCEPTED
        if main == MAIN_AUTO and sub == SUB_MISSION:  # autopilot.auto_mission
            if self.auto is None or not self.auto.store.mission:
                self._event(f"mission denied: {NO_MISSION}" if not mission_start else START_DENIED)
                return DENIED
            feas = self.mission_feasibility(est)
            if not feas.valid:  # PX4: the mission is stored, the mode is not available
                key = self._feasibility_key()
                if key != self._checked_key:  # the reason was not said yet (PX4 says it once)
                    self._checked_key = key
                    self._event(feas.reason[:50])
                self._event(START_DENIED if mission_start else f"mission denied: {NO_MISSION}")
                return DENIED
            if self.armed and not (self.main == MAIN_AUTO and self.sub == SUB_MISSION):
                self.auto.start(t, est)
                self.flying = True
                self._landed_at = None
            self._set_mode(MAIN_AUTO, SUB_MISSION)
            return ACCEPTED
        if main == MAIN_AUTO and sub == SUB_RTL:
            return self.return_to_launch(t, est)
        if main == MAIN_AUTO and sub == SUB_TAKEOFF:
            return self.takeoff(t, est)
        if main == MAIN_AUTO and sub == SUB_LAND:
            return self.land(t, est)
        if main == MAIN_POSCTL:  # no sticks: position mode == hold here
            self._enter_hold(est)
            return ACCEPTED
        self._event(f"mode {mode_name(main, sub)} denied: not supported")
        return DENIED

    def takeoff(self, t: int, est, alt_amsl_m: float | None = None, home_alt_m: float | None = None) -> int:
        self.time_us = t
        if not self.armed:
            self._event("takeoff denied: disarmed")
            return DENIED
        z = float(est.position_ned[2])
        if alt_amsl_m is not None and math.isfinite(alt_amsl_m) and home_alt_m is not None:
            target = -(alt_amsl_m - home_alt_m)
        else:
            target = -float(self.p["MIS_TAKEOFF_ALT"])
        self._tko_xy = np.array(est.position_ned[:2], dtype=float)
        self._tko_target_z = min(target, z - 0.1)  # always at least a little upwards
        self._ramp_z = z
        self._hold_yaw = float(quat_to_euler(est.quat)[2])
        self.flying = True
        self._landed_at = None
        self._set_mode(MAIN_AUTO, SUB_TAKEOFF, f"to {-self._tko_target_z:.2f} m")
        return ACCEPTED

    def return_to_launch(self, t: int, est, reason: str = "") -> int:
        """AUTO.RTL (autopilot.rtl): to the closest of home and the rally points, land there.
        DENIED without home (PX4: "Return mode not available, no home position")."""
        self.time_us = t
        if self.origin_fn() is None:
            self._event("RTL denied: no home position")
            return DENIED
        self.rtl.start(t, est, self.rally_ned(), on_ground=not (self.armed and self.flying) or bool(est.on_ground))
        self._set_mode(MAIN_AUTO, SUB_RTL, reason)
        return ACCEPTED

    def land(self, t: int, est) -> int:
        self.time_us = t
        self._land_xy = np.array(est.position_ned[:2], dtype=float)
        self._ramp_z = float(est.position_ned[2])
        self._landed_since = None
        self._stuck_since = None
        self._landed_at = None if self.flying else t
        self._hold_yaw = float(quat_to_euler(est.quat)[2])
        self._set_mode(MAIN_AUTO, SUB_LAND)
        return ACCEPTED

    def offboard_target(self) -> np.ndarray | None:
        """The current offboard position target (NED, m), None before the first one."""
        return self._ob_pos

    def fence_refusal(self, pos) -> str | None:
        """Why position target ``pos`` (NED about home, m) is outside the geofence, or None."""
        n, e, d = (float(x) for x in pos)
        hor = math.hypot(n, e)
        if not hor <= float(self.p["GF_MAX_HOR_DIST"]):
            return f"target {hor:.0f} m from home, beyond GF_MAX_HOR_DIST {float(self.p['GF_MAX_HOR_DIST']):g} m"
        if not -d <= float(self.p["GF_MAX_VER_DIST"]):
            return f"target {-d:.0f} m above home, beyond GF_MAX_VER_DIST {float(self.p['GF_MAX_VER_DIST']):g} m"
        if not d <= FENCE_BELOW_HOME_M:
            return f"target {d:.1f} m below home (ground)"
        return None

    def _clamp_to_fence(self, pos: np.ndarray) -> np.ndarray:
        r = float(self.p["GF_MAX_HOR_DIST"])
        hor = math.hypot(float(pos[0]), float(pos[1]))
        out = np.array(pos, dtype=float)
        if hor > r:
            out[:2] *= r / hor
        out[2] = min(max(out[2], -float(self.p["GF_MAX_VER_DIST"])), FENCE_BELOW_HOME_M)
        return out

    def _clamp_velocity(self, vel) -> np.ndarray:
        v = np.array(vel, dtype=float)
        vmax = float(self.p["MPC_XY_VEL_MAX"])
        h = math.hypot(float(v[0]), float(v[1]))
        if h > vmax:
            v[:2] *= vmax / h
        v[2] = min(max(v[2], -float(self.p["MPC_Z_VEL_MAX_UP"])), float(self.p["MPC_Z_VEL_MAX_DN"]))
        return v

    def offboard_position(self, t: int, pos=None, vel=None, yaw: float | None = None) -> str | None:
        """A position / velocity / yaw target (finite numbers; ``None`` = not given). Returns
        None when taken, or why it was refused (outside the geofence); a refused target is not
        a setpoint (the offboard loss timer keeps running)."""
        self.time_us = max(self.time_us, t)
        if pos is not None:
            why = self.fence_refusal(pos)
            if why is not None:
                self.refused_setpoints += 1
                return why
        if vel is not None:
            if not max(abs(float(v)) for v in vel) <= VELOCITY_ABSURD_M_S:
                self.refused_setpoints += 1
                return f"velocity beyond {VELOCITY_ABSURD_M_S:g} m/s"
            vel = self._clamp_velocity(vel)
        if yaw is not None and math.isfinite(yaw):
            yaw = math.remainder(float(yaw), 2.0 * math.pi)
        if pos is not None:
            if self._ob_pos is None or not np.array_equal(self._ob_pos, pos):
                self.offboard_setpoint_log.append((t, tuple(float(x) for x in pos)))
                del self.offboard_setpoint_log[:-100000]
            self._ob_pos = np.array(pos, dtype=float)
            self._ob_vel = None if vel is None else np.array(vel, dtype=float)
        elif vel is not None:
            self._ob_vel = np.array(vel, dtype=float)
        if yaw is not None and math.isfinite(yaw):
            self._ob_yaw = float(yaw)
        self._ob_pos_t = t
        return None

    def controller_failure(self, t: int, est, why: str) -> None:
        """A stage of the tick (the controller, or any other: :meth:`Autopilot._stage_failure`)
        failed at ``t``: failsafe Hold at the current position, or Land if it failed again within
        ``FAILSAFE_ESCALATE_US`` of the Hold (PX4's Hold-then-Land failsafe)."""
        self.time_us = max(self.time_us, t)
        self.controller_failures += 1
        if not self.armed:
            return
        recent = self._failsafe_since is not None and t - self._failsafe_since <= FAILSAFE_ESCALATE_US
        if recent and not (self.main == MAIN_AUTO and self.sub == SUB_LAND):
            self.land(t, est)
            self._event(f"failsafe: land ({why})")
        elif not recent:
            self._failsafe_since = t
            self._enter_hold(est, f"failsafe: {why}")
            self.flying = True

    def offboard_attitude(self, t: int, q) -> None:
        self.time_us = max(self.time_us, t)
        qa = np.asarray(q, dtype=float)
        # a unit quaternion (to 10 %): anything else is junk, not an attitude to normalise
        if qa.shape == (4,) and np.all(np.isfinite(qa)) and abs(np.linalg.norm(qa) - 1.0) < 0.1:
            self._ob_q = quat_normalize(qa)
        self._ob_att_t = t

    # ------------------------------------------------------------------ the step
    def step(self, t: int, est) -> Setpoint | None:
        sp = self._step(t, est)
        self.last_setpoint = sp
        return sp

    def _step(self, t: int, est) -> Setpoint | None:
        """Advance the state machine to sim time ``t``; the setpoint for the controller, or None
        (disarmed, or armed on the ground: motors idle)."""
        dt = us_to_s(max(0, t - self.time_us)) if self.time_us else 0.0
        self.time_us = t
        self.stage = "commander"
        if self._hold_pos is None:
            self._hold_pos = np.array(est.position_ned, dtype=float)
            self._hold_yaw = float(quat_to_euler(est.quat)[2])
        st = self.store
        if st is not None and st.mission:
            key = self._feasibility_key()
            if key != self._checked_key and not (self.main == MAIN_AUTO and self.sub == SUB_MISSION):
                self._checked_key = key  # PX4 re-checks on a new mission, fence or home, and says why
                feas = self.mission_feasibility(est)
                if not feas.valid:
                    self._event(feas.reason[:50])
        # offboard loss failsafe
        if self.main == MAIN_OFFBOARD and not self._offboard_fresh(t):
            if self.armed:  # counted as a failsafe only when armed (a GCS that closes after the
                self.offboard_losses += 1  # auto-disarm also stops the stream; PX4 leaves offboard then too)
            self._enter_hold(est, "offboard setpoints lost")
        if not self.armed:
            return None
        if self.flying and not est.on_ground:
            self._airborne = True
        if self._airborne and est.on_ground and not (self.main == MAIN_AUTO and self.sub == SUB_LAND):
            self._ground_since = self._ground_since if self._ground_since is not None else t
            delay = float(self.p["COM_DISARM_LAND"])
            if delay >= 0 and t - self._ground_since >= s_to_us(delay):
                self._disarm("auto-disarm: landed")
                return None
        else:
            self._ground_since = None
        self._fence_check(t, est)
        if not self.armed:
            return None
        if self.main == MAIN_AUTO and self.sub == SUB_MISSION and self.auto.stale:
            self._mission_changed(t, est)
        sp: Setpoint | None = None
        if self.main == MAIN_AUTO and self.sub == SUB_TAKEOFF:
            v = float(self.p["MPC_TKO_SPEED"])
            self._ramp_z = max(self._tko_target_z, self._ramp_z - v * dt)
            vff = np.array([0.0, 0.0, -v if self._ramp_z > self._tko_target_z else 0.0])
            pos = np.array([self._tko_xy[0], self._tko_xy[1], self._ramp_z])
            sp = Setpoint(pos, level_quat(self._hold_yaw), vff)
            if abs(float(est.position_ned[2]) - self._tko_target_z) < float(self.p["NAV_ACC_RAD"]):
                self._enter_hold(est, "take-off complete",
                                 position=np.array([self._tko_xy[0], self._tko_xy[1], self._tko_target_z]))
                self._hold_yaw = float(quat_to_euler(sp.quat)[2])
        elif self.main == MAIN_AUTO and self.sub == SUB_LAND:
            if self._landed_at is None:
                v = float(self.p["MPC_LAND_SPEED"])
                z = float(est.position_ned[2])
                self._ramp_z = min(self._ramp_z + v * dt, z + 0.5)
                sp = Setpoint(np.array([self._land_xy[0], self._land_xy[1], self._ramp_z]),
                              level_quat(self._hold_yaw), np.array([0.0, 0.0, v]))
                self._landed_since = (self._landed_since or t) if est.on_ground else None
                stuck = self._ramp_z > z + 0.25 and abs(float(est.velocity_ned[2])) < 0.1
                self._stuck_since = (self._stuck_since or t) if stuck else None
                since = min(x for x in (self._landed_since, self._stuck_since, t + 1) if x is not None)
                if since <= t and t - since >= s_to_us(0.5):
                    self._landed_at = t
                    self.flying = False
                    self._event("landed")
            else:
                delay = float(self.p["COM_DISARM_LAND"])
                if delay >= 0 and t - self._landed_at >= s_to_us(delay):
                    self._disarm("auto-disarm after landing")
                return None
        elif self.main == MAIN_AUTO and self.sub == SUB_MISSION:
            self.stage = "auto_mission"
            r = self.auto.step(t, est) if self.auto.active else None
            self.stage = "commander"
            if r is None:  # landed by the mission (the auto-disarm follows) or not started
                if self.auto.landed:
                    self.flying = False
                return None
            sp = Setpoint(r[0], r[2], r[1])
            if self.auto.finished:  # PX4: "Mission finished, loitering" -> Hold at the last setpoint
                self._event("Mission finished, loitering")
                self._enter_hold(est, "mission finished", position=sp.position_ned)
                self._hold_yaw = float(quat_to_euler(sp.quat)[2])
        elif self.main == MAIN_AUTO and self.sub == SUB_RTL:
            self.stage = "rtl"
            r = self.rtl.step(t, est)
            self.stage = "commander"
            while self.rtl.events:
                self._event(self.rtl.events.pop(0))
            if r is None:  # landed (or entered on the ground): motors idle, the auto-disarm follows
                self.flying = False
                return None
            sp = Setpoint(r[0], r[2], r[1])
        elif self.main == MAIN_OFFBOARD:
            self.stage = "offboard"
            sp = self._offboard_setpoint(t, est)
            self.stage = "commander"
        else:  # Hold (and POSCTL mapped to Hold)
            if not self.flying:
                return None
            sp = Setpoint(np.array(self._hold_pos), level_quat(self._hold_yaw), None)
        if not self.flying:
            return None
        return sp

    def _mission_changed(self, t: int, est) -> None:
        """The mission was cleared or replaced during AUTO.MISSION (PX4 v1.15, §4 of the
        reference, and what the real PX4 SITL does: tests/gcs_probe_missions.py): a list that is
        empty or not feasible -> "No valid mission available, loitering" and Hold where the
        vehicle is; else continue from the flagged or the clamped index."""
        feas = self.mission_feasibility(est) if self.store.mission else Feasibility(False, NO_MISSION)
        if feas.valid and self.auto.resync(t, est):
            self._event(f"mission changed: continuing at item {self.auto.index}")
            return
        self.auto.resync(t, est)
        self.auto.stop()
        if feas.reason and feas.reason != NO_MISSION:
            self._event(feas.reason[:50])
        self._event(f"{NO_MISSION}, loitering")
        self._enter_hold(est, "no valid mission")  # real PX4 v1.15 SITL: Hold (docs/autopilot.md)

    def _offboard_setpoint(self, t: int, est) -> Setpoint:
        """OFFBOARD: the setpoint from the last targets (see the module doc)."""
        last = self._ob_last_step if self._ob_last_step is not None else t
        step_dt = us_to_s(max(0, t - last))
        self._ob_last_step = t
        if self._ob_vel is not None and self._ob_pos is not None:
            self._ob_pos = self._clamp_to_fence(self._ob_pos + self._ob_vel * step_dt)
        pos = self._ob_pos if self._ob_pos is not None else np.array(est.position_ned, dtype=float)
        yaw = self._ob_yaw if self._ob_yaw is not None else float(quat_to_euler(est.quat)[2])
        q = self._ob_q if self._ob_q is not None else level_quat(yaw)
        return Setpoint(np.array(pos, dtype=float), np.array(q, dtype=float),
                        None if self._ob_vel is None else np.array(self._ob_vel))

    def status(self) -> dict:
        return {
            "armed": self.armed,
            "mode": self.mode_name,
            "custom_mode": self.custom_mode,
            "flying": self.flying,
            "offboard_losses": self.offboard_losses,
            "refused_setpoints": self.refused_setpoints,
            "controller_failures": self.controller_failures,
            "events": [{"time_s": us_to_s(t), "event": e} for t, e in self.events],
        }
