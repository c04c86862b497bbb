"""A mission file's take-off, goto, hold and land steps as a MAVLink mission (MAVSDK Mission
plugin items: NAV_TAKEOFF, waypoints with loiter time and acceptance radius, NAV_LAND).
"""

from __future__ import annotations

import math

import numpy as np


from .capabilities import MissionRefused
from .schema import AttitudeRamp, AttitudeStep, Goto, Hold, Land, Takeoff


def mission_items(mission, home_lat_deg: float, home_lon_deg: float, start_ned):
    """The position steps as MAVSDK MissionItems. Goto targets are local NED (as offboard flies
    them); the vehicle is at home at ``start_ned``, so an item is ``target - start_ned`` about the
    home position (geodetic) with its altitude above home. A ``hold`` adds loiter time to the
    item before it. Returns (items, per item (step index, kind, local NED target))."""
    import pymap3d
    from mavsdk.plugins.mission import MissionItem

    items: list = []
    meta: list[tuple[int, str, np.ndarray]] = []  # per item: (step index, kind, target NED)
    start = np.asarray(start_ned, float)
    last = start.copy()
    for i, st in enumerate(mission.steps):
        if isinstance(st, (AttitudeStep, AttitudeRamp)):
            continue
        if isinstance(st, Hold):
            if not items:
                raise MissionRefused(f"steps[{i}] (hold): a MAVLink mission cannot start with a hold")
            items[-1].loiter_time_s = (0.0 if math.isnan(items[-1].loiter_time_s) else items[-1].loiter_time_s) + st.seconds
            continue
        if isinstance(st, Takeoff):
            last = start + np.array([0.0, 0.0, -st.altitude_m])
            action, acc = MissionItem.VehicleAction.TAKEOFF, st.tolerance_m
        elif isinstance(st, Goto):
            last = np.array(st.position_ned_m, float)
            action, acc = MissionItem.VehicleAction.NONE, st.tolerance_m
        elif isinstance(st, Land):
            action, acc = MissionItem.VehicleAction.LAND, 0.5
        else:
            continue
        d = last - start  # the vehicle starts at home: home's local position is the start's
        lat, lon, _ = pymap3d.ned2geodetic(float(d[0]), float(d[1]), 0.0, home_lat_deg, home_lon_deg, 0.0)
        rel_alt = 0.0 if action == MissionItem.VehicleAction.LAND else float(-d[2])
        speed = getattr(st, "speed_m_s", None)
        meta.append((i, st.kind, np.array([last[0], last[1], start[2] if action == MissionItem.VehicleAction.LAND else last[2]])))
        items.append(MissionItem(latitude_deg=float(lat), longitude_deg=float(lon), relative_altitude_m=rel_alt,
                                 speed_m_s=float(speed) if speed else float("nan"), is_fly_through=False,
                                 acceptance_radius_m=float(acc), yaw_deg=float("nan"), vehicle_action=action))
    return items, meta
