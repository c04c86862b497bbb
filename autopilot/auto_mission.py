"""AUTO.MISSION: flying the uploaded mission list (``mission_protocol.MissionStore``), item by
item, on sim time. Pure logic: ``step(t_us, estimate)`` -> the full-pose setpoint (level, at the
item's yaw) and the progress events (current item changed, item reached).

Items (PX4's meaning, multicopter):

* ``NAV_TAKEOFF`` (22): climb at ``MPC_TKO_SPEED`` above the current point to the item's altitude;
  reached within ``NAV_ACC_RAD`` vertically.
* ``NAV_WAYPOINT`` (16): straight line from where the item started to the item's point at
  ``MPC_XY_CRUISE`` (or the last ``DO_CHANGE_SPEED``), with that velocity as feed-forward;
  speed up and down at ``MPC_ACC_HOR`` (a trapezoid; take-off climbs likewise);
  reached within the acceptance radius (param2, or ``NAV_ACC_RAD`` when 0), then held param1 s.
* ``NAV_LOITER_TIME`` (19): as a waypoint, then held param1 s. ``NAV_LOITER_UNLIM`` (17): held
  for ever.
* ``NAV_LAND`` (21): to the item's horizontal point at the current altitude, then down at
  ``MPC_LAND_SPEED`` until the land detector (on the ground, or stopped 0.25 m above a setpoint
  that keeps sinking, for 0.5 s) -- the commander's auto-disarm then disarms.
* ``NAV_RETURN_TO_LAUNCH`` (20): to home (the estimator's origin) at the current altitude, then
  land as ``NAV_LAND``.
* ``NAV_DELAY`` (93, what MAVSDK sends for a loiter time): held param1 s where the vehicle is.
* ``DO_CHANGE_SPEED`` (178, param2 > 0 m/s) and every other ``DO_*``/``CONDITION_*``: done at once.

On the ground, a first position item that is not a take-off gets an implicit one (to the item's
altitude, at least ``MIS_TAKEOFF_ALT``), as PX4 does. After the last item the vehicle holds the
last setpoint (``finished``). Positions: lat/lon (degE7) with a relative (``*_RELATIVE_ALT*``) or
AMSL altitude are converted with :func:`tiltsil.vehicle_model.geodesy.geodetic_to_ned` about the
estimator's origin (home); ``MAV_FRAME_LOCAL_NED`` items are metres (x, y * 1e-4).
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as M

from tiltsil.clock import s_to_us, us_to_s
from tiltsil.frames import euler_to_quat, quat_to_euler

from .mission_items import NAV_POSITION as _NAV_POSITION
from .mission_items import item_ned
from .mission_protocol import Item, MissionStore


def _hold_us(seconds: float) -> int:
    """A hold time [s] from an item's param1 in sim us (NaN/negative: 0; at most a day)."""
    v = float(seconds)
    return s_to_us(min(86400.0, v)) if math.isfinite(v) and v > 0 else 0


class AutoMission:
    """The flight logic of AUTO.MISSION. ``params``: the autopilot's parameters (by PX4 name)."""

    def __init__(self, params, store: MissionStore):
        self.p = params
        self.store = store
        self.active = False
        self.finished = False
        self.reached: list[int] = []  # MISSION_ITEM_REACHED to send (seq), drained by the link
        self.index = 0
        self._version = -1
        self._phase = ""
        self._t_last = 0
        self._start = np.zeros(3)
        self._target = np.zeros(3)
        self._s = 0.0
        self._hold_until: int | None = None
        self._ramp_z = 0.0
        self._landed_since: int | None = None
        self._stuck_since: int | None = None
        self.landed = False
        self._yaw = 0.0
        self._speed: float | None = None
        self._v = 0.0
        self._leg_from: np.ndarray | None = None
        self._sp_pos = np.zeros(3)
        self.origin_fn = lambda: None  # -> (lat deg, lon deg, alt m AMSL) of home, set by the runner
        self._origin = None

    # ------------------------------------------------------------------ geometry
    def item_ned(self, it: Item, est_origin, position_ned) -> np.ndarray:
        """NED [m] about home of an item's point (:func:`autopilot.mission_items.item_ned`)."""
        return item_ned(it, est_origin, position_ned)

    # ------------------------------------------------------------------ control
    def start(self, t: int, est) -> bool:
        """Begin (or resume) at the store's current item; False if there is no mission."""
        if not self.store.mission:
            return False
        if self._version != self.store.version or self.finished:
            n = len(self.store.mission)
            self.index = min(max(0, self.store.current_seq), n - 1) if not self.finished else 0
            self._version = self.store.version
            self.finished = False
        self.active = True
        self.landed = False
        self._origin = self.origin_fn()
        self._yaw = float(quat_to_euler(est.quat)[2])
        self._begin(t, est)
        return True

    def stop(self) -> None:
        self.active = False

    @property
    def stale(self) -> bool:
        """The stored mission changed (cleared, replaced) since this flight logic set it up."""
        return self._version != self.store.version

    def resync(self, t: int, est) -> bool:
        """The mission was replaced while flying (PX4's *onMissionUpdate*): continue from the
        item the upload flagged ``current``, else from the old index clamped to the new count.
        False when the new list is empty (the caller falls back, as PX4 does)."""
        n = len(self.store.mission)
        self._version = self.store.version
        if n == 0:
            self.active = False
            return False
        cur = self.store.current_seq
        self.index = cur if 0 <= cur < n else min(self.index, n - 1)
        self.finished = False
        self._leg_from = None
        self._begin(t, est)
        return True

    def _begin(self, t: int, est) -> None:
        """Set up the current item (or an implicit take-off)."""
        self.store.current_seq = self.index
        pos = np.array(est.position_ned, dtype=float)
        lf = getattr(self, "_leg_from", None)
        self._start = lf if lf is not None and float(np.linalg.norm(lf - pos)) < 1.0 else pos.copy()
        self._leg_from = None
        self._sp_pos = self._start.copy()
        if lf is not None and self.index < len(self.store.mission) and \
                self.store.mission[self.index].command == M.MAV_CMD_NAV_DELAY:
            self._leg_from = lf  # a delay keeps the leg's start for the item after it
        self._s = 0.0
        self._v = 0.0
        self._hold_until = None
        self._landed_since = self._stuck_since = None
        self._t_last = t
        if self.index >= len(self.store.mission):
            self.finished = True
            self._phase = "done"
            self._target = pos
            return
        it = self.store.mission[self.index]
        cmd = it.command
        if cmd in _NAV_POSITION or cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            if cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                tgt = np.array([0.0, 0.0, pos[2]])
            else:
                tgt = self.item_ned(it, self._origin, pos)
            tgt = np.where(np.isfinite(tgt), tgt, pos)  # NaN (or absurd) coordinates: where it is, as PX4
            if cmd in (M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_RETURN_TO_LAUNCH):
                tgt[2] = pos[2]  # first across at the current altitude, then down
            self._target = tgt
            if cmd == M.MAV_CMD_NAV_TAKEOFF:
                self._target = np.array([pos[0], pos[1], min(tgt[2], pos[2] - 0.1)])
                self._phase, self._ramp_z = "takeoff", pos[2]
            elif est.on_ground and cmd != M.MAV_CMD_NAV_LAND:  # implicit take-off first
                z = min(tgt[2], -float(self.p["MIS_TAKEOFF_ALT"]))
                self._target = np.array([pos[0], pos[1], z])
                self._phase, self._ramp_z = "implicit_takeoff", pos[2]
            else:
                self._phase = "move"
            if cmd in (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_TAKEOFF) and math.isfinite(it.param4):
                self._yaw = math.radians(it.param4)
        elif cmd == M.MAV_CMD_NAV_DELAY:  # wait param1 s where the last item left the vehicle
            self._phase = "hold"
            self._target = self._start.copy()
            self._hold_until = t + _hold_us(it.param1)
        else:
            self._phase = "do"

    def _profile(self, v_max: float, remaining_m: float, dt: float) -> float:
        """Speed [m/s] along the current leg: up at ``MPC_ACC_HOR`` to ``v_max``, and down so as
        to stop at the end (a trapezoid), so the setpoint never stops abruptly."""
        a = float(self.p["MPC_ACC_HOR"])
        v = min(v_max, self._v + a * dt, math.sqrt(2.0 * a * max(0.0, remaining_m)))
        self._v = max(0.0, v)
        return self._v

    def _radius(self, it: Item) -> float:
        if it.command == M.MAV_CMD_NAV_WAYPOINT and it.param2 > 0:
            return float(it.param2)
        return float(self.p["NAV_ACC_RAD"])

    def _advance(self, t: int, est) -> None:
        if self._phase in ("hold", "takeoff") and self._leg_from is None:  # the next leg starts here
            self._leg_from = self._target.copy()
        self.reached.append(self.index)
        self.index += 1
        self._begin(t, est)

    def jump(self, t: int, est, seq: int) -> None:
        """MISSION_SET_CURRENT while flying (``seq`` checked against the list by the protocol;
        clamped here all the same)."""
        self.index = min(max(0, int(seq)), max(0, len(self.store.mission) - 1))
        self.finished = False
        self._begin(t, est)

    def step(self, t: int, est):
        """(position_ned, velocity_ff or None, quat) of sim time ``t``; None when there is no
        setpoint (landed)."""
        dt = us_to_s(max(0, t - self._t_last))
        self._t_last = t
        pos = np.asarray(est.position_ned, dtype=float)
        if self.index >= len(self.store.mission) and self._phase not in ("done", "landed"):
            self._begin(t, est)  # the list shrank under us (the commander resyncs first): done
        for _ in range(len(self.store.mission) + 1):  # DO items finish in the same step
            if self._phase != "do":
                break
            it = self.store.mission[self.index]
            if it.command == M.MAV_CMD_DO_CHANGE_SPEED and it.param2 > 0:
                self._speed = float(it.param2)
            self._advance(t, est)
        q = euler_to_quat(0.0, 0.0, self._yaw)
        vff = None
        if self._phase in ("takeoff", "implicit_takeoff"):
            v = self._profile(float(self.p["MPC_TKO_SPEED"]), self._ramp_z - self._target[2], dt)
            self._ramp_z = max(self._target[2], self._ramp_z - v * dt)
            self._sp_pos = np.array([self._target[0], self._target[1], self._ramp_z])
            vff = np.array([0.0, 0.0, -v if self._ramp_z > self._target[2] else 0.0])
            if abs(pos[2] - self._target[2]) < float(self.p["NAV_ACC_RAD"]):
                if self._phase == "takeoff":
                    self._advance(t, est)
                else:
                    self._begin_move_after_takeoff(t, est)
        elif self._phase == "move":
            it = self.store.mission[self.index]
            d = self._target - self._start
            L = float(np.linalg.norm(d))
            v = self._profile(self._speed or float(self.p["MPC_XY_CRUISE"]), L - self._s, dt)
            self._s = min(L, self._s + v * dt)
            u = d / L if L > 1e-9 else np.zeros(3)
            self._sp_pos = self._start + self._s * u
            vff = u * v if self._s < L else None
            if self._s >= L and float(np.linalg.norm(pos - self._target)) < self._radius(it):
                if it.command in (M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_RETURN_TO_LAUNCH):
                    self._phase, self._ramp_z = "land", float(self._target[2])
                elif it.command == M.MAV_CMD_NAV_LOITER_UNLIM:
                    self._phase = "loiter"
                else:
                    self._phase = "hold"
                    self._hold_until = t + _hold_us(it.param1)
        elif self._phase == "hold":
            if t >= self._hold_until:
                self._advance(t, est)
        elif self._phase == "land":
            v = float(self.p["MPC_LAND_SPEED"])
            z = float(pos[2])
            self._ramp_z = min(self._ramp_z + v * dt, z + 0.5)
            self._sp_pos = np.array([self._target[0], self._target[1], self._ramp_z])
            vff = np.array([0.0, 0.0, v])
            self._landed_since = (self._landed_since or t) if est.on_ground else None
            stuck = self._ramp_z > z + 0.25 and abs(float(est.velocity_ned[2])) < 0.1
            self._stuck_since = (self._stuck_since or t) if stuck else None
            since = min(x for x in (self._landed_since, self._stuck_since, t + 1) if x is not None)
            if since <= t and t - since >= s_to_us(0.5):
                self.landed = True
                self._advance(t, est)
                if self.finished:
                    self._phase = "landed"
        if self._phase == "landed":
            return None
        return self._sp_pos.copy(), vff, q

    def _begin_move_after_takeoff(self, t: int, est) -> None:
        """After an implicit take-off: the item itself, from here."""
        self._start = np.array(est.position_ned, dtype=float)
        it = self.store.mission[self.index]
        tgt = self.item_ned(it, self._origin, self._start)
        tgt = np.where(np.isfinite(tgt), tgt, self._start)
        if it.command in (M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_RETURN_TO_LAUNCH):
            tgt[2] = self._start[2]
        if it.command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            tgt[:2] = 0.0
        self._target = tgt
        self._s = 0.0
        self._v = 0.0
        self._phase = "move"

    def mission_state(self) -> int:
        """MISSION_CURRENT.mission_state (MISSION_STATE enum)."""
        if not self.store.mission:
            return M.MISSION_STATE_NO_MISSION if hasattr(M, "MISSION_STATE_NO_MISSION") else 1
        if self.finished:
            return M.MISSION_STATE_COMPLETE
        if self.active:
            return M.MISSION_STATE_ACTIVE
        if self._version == self.store.version and self.index > 0:
            return M.MISSION_STATE_PAUSED
        return M.MISSION_STATE_NOT_STARTED
