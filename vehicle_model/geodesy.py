"""Geodesy about the config's home point: local NED <-> geodetic (WGS-84, pymap3d) and the
Earth's magnetic field (pygeomag, World Magnetic Model).

``home_alt_m`` is taken as the height of the NED origin; ellipsoidal heights are reported as
MSL altitudes, i.e. the geoid undulation is assumed constant over the flight area (a
sub-millimetre error over kilometres). No flat-earth formula is used.

This is tiltsil's one geodesy: the simulator's sensors, the bridge's HIL_STATE_QUATERNION /
HIL_GPS and the autopilot's estimate all go through :class:`LocalFrame`.

Speed: ``pymap3d.ned2geodetic`` costs ~0.2 ms per scalar call (its array masking), too slow
for a 250 Hz HIL_STATE/GPS stream at 50x real time. :class:`LocalFrame` therefore uses pymap3d
once per origin (its ECEF position and the NED -> ECEF rotation) and then, per call, that exact
linear map plus Heikkinen's exact closed-form ECEF -> geodetic inversion (and, the other way,
the closed-form geodetic -> ECEF with the rotation's transpose); both are tested equal to
pymap3d (:func:`ned_to_geodetic_pymap3d`, ``pymap3d.geodetic2ned``) to 1e-10 deg / 1e-8 m over
kilometres.
"""

from __future__ import annotations

import datetime as _dt
import functools
import math
from dataclasses import dataclass

import numpy as np
import pymap3d
from numba import njit

from tiltsil.config import VehicleConfig

NT_PER_GAUSS = 1e5


@dataclass(frozen=True)
class Home:
    lat_deg: float
    lon_deg: float
    alt_m: float  # above MSL


def home_from_config(cfg: VehicleConfig) -> Home:
    e = cfg.environment
    return Home(e.home_lat_deg, e.home_lon_deg, e.home_alt_m)


# WGS-84 (pymap3d's default ellipsoid)
_ELL = pymap3d.Ellipsoid.from_name("wgs84")
_A = float(_ELL.semimajor_axis)
_B = float(_ELL.semiminor_axis)
_E2 = 1.0 - (_B / _A) ** 2
_EP2 = (_A / _B) ** 2 - 1.0


def geodetic_to_ecef(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
    """ECEF [m] of a geodetic point (WGS-84, the closed form pymap3d.geodetic2ecef evaluates)."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    slat, clat = math.sin(lat), math.cos(lat)
    n = _A * _A / math.sqrt(_A * _A * clat * clat + _B * _B * slat * slat)
    return ((n + alt_m) * clat * math.cos(lon), (n + alt_m) * clat * math.sin(lon),
            (n * (_B / _A) ** 2 + alt_m) * slat)


class LocalFrame:
    """Local NED [m] about a fixed geodetic origin (WGS-84). The origin's ECEF position and the
    NED -> ECEF rotation come from pymap3d once; each conversion is then scalar arithmetic."""

    __slots__ = ("origin", "x0", "y0", "z0", "r")

    def __init__(self, lat0_deg: float, lon0_deg: float, alt0_m: float):
        vals = (float(lat0_deg), float(lon0_deg), float(alt0_m))
        if not all(math.isfinite(v) for v in vals) or abs(vals[0]) > 90.0:
            raise ValueError(f"geodetic origin {vals} is not a point on Earth")
        self.origin = vals
        self.x0, self.y0, self.z0 = (float(v) for v in pymap3d.geodetic2ecef(*vals))
        cols = []
        for e, n, u in ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0)):  # N, E, D unit vectors
            cols.append([float(v) for v in pymap3d.enu2uvw(e, n, u, vals[0], vals[1])])
        self.r = tuple(tuple(cols[j][i] for j in range(3)) for i in range(3))  # rows of NED -> ECEF

    def to_geodetic(self, n: float, e: float, d: float) -> tuple[float, float, float]:
        """(lat [deg], lon [deg], alt [m]) of the NED point (n, e, d) [m]."""
        r = self.r
        x = self.x0 + r[0][0] * n + r[0][1] * e + r[0][2] * d
        y = self.y0 + r[1][0] * n + r[1][1] * e + r[1][2] * d
        z = self.z0 + r[2][0] * n + r[2][1] * e + r[2][2] * d
        return ecef_to_geodetic(x, y, z)

    def to_ned(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        """NED (n, e, d) [m] of a geodetic point (``pymap3d.geodetic2ned`` to float rounding)."""
        x, y, z = geodetic_to_ecef(lat_deg, lon_deg, alt_m)
        u, v, w = x - self.x0, y - self.y0, z - self.z0
        r = self.r  # ECEF -> NED is the transpose
        return (r[0][0] * u + r[1][0] * v + r[2][0] * w, r[0][1] * u + r[1][1] * v + r[2][1] * w,
                r[0][2] * u + r[1][2] * v + r[2][2] * w)


@functools.lru_cache(maxsize=8)
def local_frame(home: Home) -> LocalFrame:
    """The (cached) :class:`LocalFrame` of a home point."""
    return LocalFrame(home.lat_deg, home.lon_deg, home.alt_m)


@njit(cache=True)
def ecef_to_geodetic(x: float, y: float, z: float) -> tuple[float, float, float]:
    """Heikkinen's exact closed form (lat, lon [deg], h [m]) of an ECEF point, WGS-84."""
    a, b, e2 = _A, _B, _E2
    p2 = x * x + y * y
    p = math.sqrt(p2)
    z2 = z * z
    f = 54.0 * b * b * z2
    g = p2 + (1.0 - e2) * z2 - e2 * (a * a - b * b)
    c = e2 * e2 * f * p2 / (g * g * g)
    s = (1.0 + c + math.sqrt(c * c + 2.0 * c)) ** (1.0 / 3.0)
    k = s + 1.0 + 1.0 / s
    pp = f / (3.0 * k * k * g * g)
    q = math.sqrt(1.0 + 2.0 * e2 * e2 * pp)
    r0 = -pp * e2 * p / (1.0 + q) + math.sqrt(
        max(0.0, 0.5 * a * a * (1.0 + 1.0 / q) - pp * (1.0 - e2) * z2 / (q * (1.0 + q)) - 0.5 * pp * p2)
    )
    t = p - e2 * r0
    u = math.sqrt(t * t + z2)
    v = math.sqrt(t * t + (1.0 - e2) * z2)
    z0 = b * b * z / (a * v)
    h = u * (1.0 - b * b / (a * v))
    lat = math.atan2(z + _EP2 * z0, p)
    lon = math.atan2(y, x)
    return math.degrees(lat), math.degrees(lon), h


def ned_to_geodetic(home: Home, ned) -> tuple[float, float, float]:
    """(lat [deg], lon [deg], alt [m MSL]) of a point ``ned`` [m] about ``home`` (WGS-84;
    equal to :func:`ned_to_geodetic_pymap3d`, ~100x faster)."""
    n, e, d = ned.tolist() if type(ned) is np.ndarray and ned.dtype == np.float64 else (float(v) for v in ned)
    return local_frame(home).to_geodetic(n, e, d)


def ned_to_geodetic_pymap3d(home: Home, ned) -> tuple[float, float, float]:
    """Reference: the same conversion by ``pymap3d.ned2geodetic`` (slow, ~0.2 ms)."""
    n, e, d = (float(v) for v in ned)
    lat, lon, alt = pymap3d.ned2geodetic(n, e, d, home.lat_deg, home.lon_deg, home.alt_m)
    return float(lat), float(lon), float(alt)


def geodetic_to_ned(home: Home, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
    """NED [m] about ``home`` of a geodetic point."""
    return np.array(pymap3d.geodetic2ned(lat_deg, lon_deg, alt_m, home.lat_deg, home.lon_deg, home.alt_m), dtype=float)


def decimal_year(utc_us: int) -> float:
    """Decimal year (as the WMM wants it) of a UTC time in microseconds since 1970."""
    t = _dt.datetime.fromtimestamp(utc_us / 1e6, tz=_dt.timezone.utc)
    y0 = _dt.datetime(t.year, 1, 1, tzinfo=_dt.timezone.utc)
    y1 = _dt.datetime(t.year + 1, 1, 1, tzinfo=_dt.timezone.utc)
    return t.year + (t - y0).total_seconds() / (y1 - y0).total_seconds()


@functools.lru_cache(maxsize=16)
def magnetic_field_ned_gauss(lat_deg: float, lon_deg: float, alt_m: float, year: float) -> np.ndarray:
    """Earth's main field (WMM via pygeomag) [gauss] in NED at a geodetic point and decimal
    year; dates outside the model's life span are extrapolated (allowed, not an error)."""
    from pygeomag import GeoMag

    r = GeoMag().calculate(glat=lat_deg, glon=lon_deg, alt=alt_m / 1000.0, time=year, allow_date_outside_lifespan=True)
    b = np.array([r.x, r.y, r.z], dtype=float) / NT_PER_GAUSS
    b.setflags(write=False)
    return b
