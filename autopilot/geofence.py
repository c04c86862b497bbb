"""The geofence as PX4 v1.15's navigator tests it (``navigator/geofence.cpp``): pure geometry on
NED positions about home [m], no I/O.

A point is inside the fence when all of these hold (*checkPointAgainstAllGeofences*):

* ``GF_MAX_HOR_DIST`` > 0: horizontal distance from home <= it (*isCloserThanMaxDistToHome*);
* ``GF_MAX_VER_DIST`` > 0: height above home <= it (*isBelowMaxAltitude*);
* the uploaded fence (MAV_MISSION_TYPE_FENCE): inside **every** inclusion polygon / circle and
  outside every exclusion one (*isInsidePolygonOrCircle*: two inclusion zones mean their
  intersection). Vertex altitudes are not used, as in PX4.

Polygons: consecutive ``NAV_FENCE_POLYGON_VERTEX_INCLUSION/EXCLUSION`` (5001/5002) items whose
param1 is the vertex count; circles: ``NAV_FENCE_CIRCLE_INCLUSION/EXCLUSION`` (5003/5004), the
radius in param1 [m]. Vertices and centres (lat/lon degE7) are projected into the NED frame of
home with tiltsil's one geodesy (:mod:`tiltsil.vehicle_model.geodesy`); the point-in-polygon test
is the even-odd ray cast.

The breach kinds and the STATUSTEXTs are PX4's (*commander/.../geofenceCheck.cpp*).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tiltsil.vehicle_model.geodesy import Home, geodetic_to_ned

POLY_INC, POLY_EXC, CIRC_INC, CIRC_EXC = 5001, 5002, 5003, 5004
CHECK_INTERVAL_US = 200_000  # GEOFENCE_CHECK_INTERVAL_US

MAX_DIST, MAX_ALT, FENCE = "max_distance", "max_altitude", "fence"
#: PX4's reports of each breach kind
BREACH_TEXT = {
    MAX_DIST: "Geofence violation: exceeding maximum distance to Home",
    MAX_ALT: "Geofence violation: exceeding maximum altitude above Home",
    FENCE: "Geofence violation: approaching or outside geofence",
}
# GF_ACTION
ACTION_NONE, ACTION_WARN, ACTION_HOLD, ACTION_RTL, ACTION_TERMINATE, ACTION_LAND = 0, 1, 2, 3, 4, 5


@dataclass(frozen=True)
class Zone:
    inclusion: bool
    polygon: tuple[tuple[float, float], ...] = ()  # (north, east) [m] about home
    center: tuple[float, float] | None = None  # circle centre (north, east) [m]
    radius_m: float = 0.0

    def contains(self, n: float, e: float) -> bool:
        if self.center is not None:
            return math.hypot(n - self.center[0], e - self.center[1]) <= self.radius_m
        inside = False
        pts = self.polygon
        j = len(pts) - 1
        for i in range(len(pts)):
            (ni, ei), (nj, ej) = pts[i], pts[j]
            if (ei > e) != (ej > e) and n < (nj - ni) * (e - ei) / (ej - ei) + ni:
                inside = not inside
            j = i
        return inside


def zones_from_items(items, home: Home) -> list[Zone]:
    """The fence list (``mission_protocol.Item``\\ s, lat/lon degE7) as zones about ``home``.
    An incomplete polygon (fewer items left than its vertex count) is dropped."""
    zones: list[Zone] = []
    k = 0
    items = list(items)
    while k < len(items):
        it = items[k]
        c = it.command
        if c in (POLY_INC, POLY_EXC):
            n = int(it.param1)
            group = items[k:k + n]
            if n >= 3 and len(group) == n and all(g.command == c for g in group):
                pts = []
                for g in group:
                    ned = geodetic_to_ned(home, g.x * 1e-7, g.y * 1e-7, home.alt_m)
                    pts.append((float(ned[0]), float(ned[1])))
                zones.append(Zone(c == POLY_INC, polygon=tuple(pts)))
            k += max(n, 1)
            continue
        if c in (CIRC_INC, CIRC_EXC):
            ned = geodetic_to_ned(home, it.x * 1e-7, it.y * 1e-7, home.alt_m)
            r = float(it.param1)
            if math.isfinite(r) and r > 0:
                zones.append(Zone(c == CIRC_INC, center=(float(ned[0]), float(ned[1])), radius_m=r))
        k += 1
    return zones


class Geofence:
    """The fence of one moment: the parameters' limits and the uploaded zones."""

    def __init__(self, max_hor_m: float, max_ver_m: float, zones: list[Zone] | None = None):
        self.max_hor_m = float(max_hor_m)
        self.max_ver_m = float(max_ver_m)
        self.zones = list(zones or [])

    @classmethod
    def from_params(cls, params, fence_items=(), home: Home | None = None) -> "Geofence":
        zones = zones_from_items(fence_items, home) if home is not None else []
        return cls(float(params["GF_MAX_HOR_DIST"]), float(params["GF_MAX_VER_DIST"]), zones)

    def breach(self, ned) -> str | None:
        """The first breach kind of NED point ``ned`` [m about home] (None: inside)."""
        n, e, d = (float(x) for x in ned)
        if not all(math.isfinite(x) for x in (n, e, d)):
            return FENCE
        if self.max_hor_m > 0 and not math.hypot(n, e) <= self.max_hor_m:
            return MAX_DIST
        if self.max_ver_m > 0 and not -d <= self.max_ver_m:
            return MAX_ALT
        for z in self.zones:
            if z.contains(n, e) != z.inclusion:
                return FENCE
        return None

    def contains_home(self) -> bool:
        return self.breach(np.zeros(3)) is None
