"""What a stored mission item means in space: its point in the NED frame of home [m], and which
commands carry a position (PX4's ``MissionBlock::item_contains_position``). Shared by the flight
logic (:mod:`autopilot.auto_mission`), the feasibility check (:mod:`autopilot.mission_feasibility`)
and RTL's rally points (:mod:`autopilot.rtl`)."""

from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import common as M

from tiltsil.vehicle_model.geodesy import Home, geodetic_to_ned

#: the commands AUTO.MISSION flies to a point (see auto_mission's module doc)
NAV_POSITION = (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_LAND,
                M.MAV_CMD_NAV_TAKEOFF)
#: every command the flight logic runs (NAV_* as positions, DO_/CONDITION_ items done at once)
FLOWN = frozenset(NAV_POSITION + (M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_CMD_NAV_DELAY))


def item_ned(it, origin, position_ned) -> np.ndarray:
    """NED [m] about home of an item's point. ``origin``: home as (lat deg, lon deg, alt m AMSL)
    or None (then: the current position). lat = lon = 0 (PX4: "current position") -> the current
    horizontal position. ``MAV_FRAME_LOCAL_NED`` items are metres (x, y * 1e-4)."""
    cur = np.asarray(position_ned, dtype=float)
    if it.frame == M.MAV_FRAME_LOCAL_NED:
        return np.array([it.x * 1e-4, it.y * 1e-4, float(it.z)])
    if origin is None:
        return cur.copy()
    home = Home(*origin)
    alt = float(it.z)
    alt_amsl = home.alt_m + alt if it.relative_alt else alt
    if it.x == 0 and it.y == 0:
        ned = np.asarray(geodetic_to_ned(home, home.lat_deg, home.lon_deg, alt_amsl), dtype=float)
        ned[:2] = cur[:2]
        return ned
    return np.asarray(geodetic_to_ned(home, it.x * 1e-7, it.y * 1e-7, alt_amsl), dtype=float)
