"""RTL (AUTO.RTL) as PX4 v1.15 flies it for a multicopter with ``RTL_TYPE`` 0
(``navigator/rtl.cpp``, ``rtl_direct.cpp``; ``../shared/reference/px4-flight-stack.md`` §5).
Pure logic on sim time: ``start(t, estimate, rally)`` then ``step(t, estimate)`` -> the full-pose
setpoint (position NED [m about home], velocity feed-forward or None, quaternion) or None once
landed.

* Destination (*findRtlDestination*): home, or the closest rally point when it is closer --
  a rally point counts only when it is more than 10 m from home, and it must be at least 2 m
  closer than the current best to replace it.
* Return altitude (*calculate_return_alt_from_cone_half_angle*): ``RTL_RETURN_ALT`` above the
  destination; within ``RTL_MIN_DIST`` of it the cone of half-angle ``RTL_CONE_ANG`` lowers it
  to d / tan(angle); within ``NAV_ACC_RAD`` it is 2 d; never below 2 ``NAV_ACC_RAD`` and never
  below the current altitude. ``RTL_CONE_ANG`` 0: always ``RTL_RETURN_ALT``.
* States (*RtlDirect::set_rtl_item*): CLIMB (skipped when high enough) -> MOVE (at the return
  altitude, ``MPC_XY_CRUISE``) -> DESCEND to min(``RTL_DESCEND_ALT``, return altitude) above the
  destination -> LOITER for ``RTL_LAND_DELAY`` s (-1: for ever, no landing) -> LAND at
  ``MPC_LAND_SPEED`` ("RTL: land at destination") -> IDLE (landed; the commander's auto-disarm
  follows). Entered while landed: straight to IDLE.

Vertical legs run at ``MPC_Z_VEL_MAX_UP`` / ``MPC_Z_VEL_MAX_DN``, every leg with the
``MPC_ACC_HOR`` trapezoid of AUTO.MISSION, the yaw held from entry.
"""

from __future__ import annotations

import math

import numpy as np

from tiltsil.clock import s_to_us, us_to_s
from tiltsil.frames import euler_to_quat, quat_to_euler

CLIMB, MOVE, DESCEND, LOITER, LAND, IDLE = "climb", "move", "descend", "loiter", "land", "idle"
RALLY_MIN_FROM_HOME_M = 10.0
RALLY_BETTER_BY_M = 2.0


def destination(position_ned, rally_ned) -> tuple[np.ndarray, str]:
    """(destination NED [m], "home" / "rally point n") for RTL_TYPE 0."""
    pos = np.asarray(position_ned, dtype=float)
    best, what = np.zeros(3), "home"
    best_d = math.hypot(float(pos[0]), float(pos[1]))
    for k, r in enumerate(rally_ned):
        r = np.asarray(r, dtype=float)
        if not np.all(np.isfinite(r)) or math.hypot(float(r[0]), float(r[1])) <= RALLY_MIN_FROM_HOME_M:
            continue
        d = math.hypot(float(r[0] - pos[0]), float(r[1] - pos[1]))
        if d < best_d - RALLY_BETTER_BY_M:
            best, best_d, what = r.copy(), d, f"rally point {k}"
    return best, what


def return_altitude(params, horizontal_m: float, current_alt_m: float) -> float:
    """Height above the destination [m] to fly back at (PX4's cone rule, multicopter)."""
    ret = float(params["RTL_RETURN_ALT"])
    acc = float(params["NAV_ACC_RAD"])
    cone = float(params["RTL_CONE_ANG"])
    d = float(horizontal_m)
    h = ret
    if cone > 0:
        if d < acc:
            h = 2.0 * d
        elif d < float(params["RTL_MIN_DIST"]):
            h = min(d / math.tan(math.radians(cone)), ret)
    return max(h, 2.0 * acc, current_alt_m)


class Rtl:
    """The flight logic of AUTO.RTL. ``params``: the autopilot's parameters (PX4 names)."""

    def __init__(self, params):
        self.p = params
        self.state = IDLE
        self.dest = np.zeros(3)
        self.dest_name = "home"
        self.events: list[str] = []
        self.landed = False
        self._sp = np.zeros(3)
        self._from = np.zeros(3)
        self._to = np.zeros(3)
        self._s = 0.0
        self._v = 0.0
        self._t_last = 0
        self._yaw = 0.0
        self._ret_z = 0.0
        self._loiter_until: int | None = None
        self._landed_since: int | None = None
        self._stuck_since: int | None = None

    def start(self, t: int, est, rally_ned=(), on_ground: bool = False) -> None:
        pos = np.array(est.position_ned, dtype=float)
        self.dest, self.dest_name = destination(pos, rally_ned)
        self._yaw = float(quat_to_euler(est.quat)[2])
        self._t_last = t
        self.landed = False
        self._sp = pos.copy()
        if on_ground:
            self.state = IDLE
            self.landed = True
            return
        d = math.hypot(float(pos[0] - self.dest[0]), float(pos[1] - self.dest[1]))
        h = return_altitude(self.p, d, float(self.dest[2] - pos[2]))
        self._ret_z = float(self.dest[2]) - h
        self.events.append(f"RTL: return to {self.dest_name} at {h:.0f} m")
        if pos[2] > self._ret_z + 0.1:
            self._leg(pos, np.array([pos[0], pos[1], self._ret_z]), CLIMB)
        else:
            self._leg(pos, np.array([self.dest[0], self.dest[1], pos[2]]), MOVE)

    def _leg(self, a, b, state: str) -> None:
        self._from, self._to = np.array(a, dtype=float), np.array(b, dtype=float)
        self._s = self._v = 0.0
        self.state = state

    def _fly(self, v_max: float, dt: float):
        """Advance the setpoint along the current leg; (velocity ff or None, leg done)."""
        d = self._to - self._from
        L = float(np.linalg.norm(d))
        a = float(self.p["MPC_ACC_HOR"])
        self._v = max(0.0, min(v_max, self._v + a * dt, math.sqrt(2.0 * a * max(0.0, L - self._s))))
        self._s = min(L, self._s + self._v * dt)
        u = d / L if L > 1e-9 else np.zeros(3)
        self._sp = self._from + self._s * u
        return (u * self._v if self._s < L else None), self._s >= L

    def step(self, t: int, est):
        """(position_ned, velocity_ff or None, quat) at sim time ``t``; None once landed."""
        dt = us_to_s(max(0, t - self._t_last))
        self._t_last = t
        pos = np.asarray(est.position_ned, dtype=float)
        q = euler_to_quat(0.0, 0.0, self._yaw)
        acc = float(self.p["NAV_ACC_RAD"])
        vff = None
        if self.state == CLIMB:
            vff, done = self._fly(float(self.p["MPC_Z_VEL_MAX_UP"]), dt)
            if done and abs(pos[2] - self._to[2]) < acc:
                self._leg(self._to, np.array([self.dest[0], self.dest[1], self._to[2]]), MOVE)
        elif self.state == MOVE:
            vff, done = self._fly(float(self.p["MPC_XY_CRUISE"]), dt)
            if done and float(np.linalg.norm(pos - self._to)) < max(acc, 1.0):
                z = float(self.dest[2]) - min(float(self.p["RTL_DESCEND_ALT"]), float(self.dest[2]) - self._ret_z)
                self._leg(self._to, np.array([self.dest[0], self.dest[1], max(z, self._to[2])]), DESCEND)
        elif self.state == DESCEND:
            vff, done = self._fly(float(self.p["MPC_Z_VEL_MAX_DN"]), dt)
            if done and abs(pos[2] - self._to[2]) < max(acc, 0.5):
                delay = float(self.p["RTL_LAND_DELAY"])
                self.state = LOITER
                self._loiter_until = None if delay < 0 else t + s_to_us(delay)
        elif self.state == LOITER:
            self._sp = self._to.copy()
            if self._loiter_until is not None and t >= self._loiter_until:
                self.state = LAND
                self.events.append("RTL: land at destination")
                self._sp = np.array([self.dest[0], self.dest[1], float(pos[2])])
                self._landed_since = self._stuck_since = None
        elif self.state == LAND:
            v = float(self.p["MPC_LAND_SPEED"])
            z = float(pos[2])
            self._sp = np.array([self.dest[0], self.dest[1], min(self._sp[2] + v * dt, z + 0.5)])
            vff = np.array([0.0, 0.0, v])
            self._landed_since = (self._landed_since or t) if est.on_ground else None
            stuck = self._sp[2] > z + 0.25 and abs(float(est.velocity_ned[2])) < 0.1
            self._stuck_since = (self._stuck_since or t) if stuck else None
            since = min(x for x in (self._landed_since, self._stuck_since, t + 1) if x is not None)
            if since <= t and t - since >= s_to_us(0.5):
                self.state = IDLE
                self.landed = True
        if self.state == IDLE:
            return None
        return self._sp.copy(), vff, q
