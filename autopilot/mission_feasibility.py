"""PX4's second stage of mission checking: *feasibility*, after the upload was ACCEPTED
(``navigator/MissionFeasibility/FeasibilityChecker.cpp`` and ``mission_feasibility_checker.cpp``,
PX4 v1.15; ``../shared/reference/px4-flight-stack.md`` §4). A pure function of the stored
mission, home, the vehicle's position and landed state, the parameters and the geofence.

An infeasible mission stays stored (a download returns it), but AUTO.MISSION and
MAV_CMD_MISSION_START are denied ("Mission start denied! No valid mission"), as PX4's
``auto_mission_missing`` arming/mode check does. The checks, with the STATUSTEXT of each failure:

* no items -> invalid ("No valid mission available");
* no home (no position lock yet) -> "Not yet ready for mission, no position lock";
* a NAV command the flight logic cannot fly -> "Mission rejected: unsupported cmd: <id>";
* the first item a LAND while landed -> "Mission rejected: starts with landing";
* a TAKEOFF below home -> "Takeoff altitude below home altitude!"; a TAKEOFF after an item with a
  position -> "Mission rejected: takeoff not first waypoint item";
* the first positioned item farther than ``MIS_DIST_1WP`` (0 disables) from the vehicle ->
  "First waypoint too far away: <d>m, <max> max";
* ``MIS_TKO_LAND_REQ`` (0 none, 1 takeoff, 2 land, 3 both, 4 both or neither, 5 as 4 when
  landed, land when in air) -> "Mission rejected: Takeoff waypoint required." /
  "Mission rejected: Landing waypoint/pattern required." / "Mission rejected: Takeoff or
  Landing item missing.";
* any positioned item outside the geofence (:class:`autopilot.geofence.Geofence`: max distance,
  max height, polygons, circles) -> "Geofence violation for waypoint <n>" (1-based, as PX4);
  checked before the others (the real PX4 SITL reports a waypoint 2 km out, beyond
  GF_MAX_HOR_DIST 1000 m, as a geofence violation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as M

from .mission_items import FLOWN, item_ned

_TAKEOFF, _LAND = M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LAND
_POSITIONED = (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_LOITER_TIME, _LAND, _TAKEOFF,
               M.MAV_CMD_NAV_LOITER_TO_ALT, M.MAV_CMD_NAV_VTOL_TAKEOFF, M.MAV_CMD_NAV_VTOL_LAND)
NO_MISSION = "No valid mission available"
START_DENIED = "Mission start denied! No valid mission"


@dataclass(frozen=True)
class Feasibility:
    valid: bool
    reason: str = ""  # the STATUSTEXT of the first failed check ("" when valid)


def check_mission(items, origin, position_ned, landed: bool, params, fence) -> Feasibility:
    """PX4's ``checkMissionFeasible`` on ``items`` (``mission_protocol.Item``). ``origin``: home
    (lat deg, lon deg, alt m AMSL) or None; ``position_ned``: the vehicle [m about home];
    ``fence``: an :class:`autopilot.geofence.Geofence`."""
    items = list(items)
    if not items:
        return Feasibility(False, NO_MISSION)
    if origin is None:
        return Feasibility(False, "Not yet ready for mission, no position lock")
    pos = np.asarray(position_ned, dtype=float)
    for i, it in enumerate(items):  # the geofence first (real PX4 says it first for a far waypoint)
        if it.command in _POSITIONED and fence.breach(item_ned(it, origin, pos)) is not None:
            return Feasibility(False, f"Geofence violation for waypoint {i + 1}")
    first_pos_seen = False
    has_takeoff = has_land = False
    for i, it in enumerate(items):
        c = it.command
        if c in _POSITIONED and c not in FLOWN:
            return Feasibility(False, f"Mission rejected: unsupported cmd: {c}")
        if c == _LAND:
            has_land = True
            if i == 0 and landed:
                return Feasibility(False, "Mission rejected: starts with landing")
        if c == _TAKEOFF:
            has_takeoff = True
            if first_pos_seen:
                return Feasibility(False, "Mission rejected: takeoff not first waypoint item")
            ned = item_ned(it, origin, pos)
            if it.frame != M.MAV_FRAME_LOCAL_NED and not float(ned[2]) < 0.0:
                return Feasibility(False, "Takeoff altitude below home altitude!")
        if c in _POSITIONED:
            ned = item_ned(it, origin, pos)
            if not first_pos_seen:
                lim = float(params["MIS_DIST_1WP"])
                d = math.hypot(float(ned[0] - pos[0]), float(ned[1] - pos[1]))
                if lim > 0 and not d <= lim:
                    return Feasibility(False, f"First waypoint too far away: {d:.0f}m, {lim:.0f} max")
            first_pos_seen = True
    req = int(params["MIS_TKO_LAND_REQ"])
    tko_txt, land_txt = "Mission rejected: Takeoff waypoint required.", "Mission rejected: Landing waypoint/pattern required."
    either = "Mission rejected: Takeoff or Landing item missing."
    if req in (1, 3) and not has_takeoff:
        return Feasibility(False, tko_txt)
    if req in (2, 3) and not has_land:
        return Feasibility(False, land_txt)
    if (req == 4 or (req == 5 and landed)) and has_takeoff != has_land:
        return Feasibility(False, either)
    if req == 5 and not landed and not has_land:
        return Feasibility(False, land_txt)
    return Feasibility(True)
