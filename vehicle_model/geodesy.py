"""Geodesy about the config's home point: local NED <-> geodetic (WGS-84, pymap3d) and the
Earth's magnetic field (pygeomag, World Magnetic Model).

``home_alt_m`` is taken as the height of the NED origin; ellipsoidal heights are reported as
MSL altitudes, i.e. the geoid undulation is assumed constant over the flight area (a
sub-millimetre error over kilometres). No flat-earth formula is used.

Speed: ``pymap3d.ned2geodetic`` costs ~0.2 ms per scalar call (its array masking), too slow
for a 250 Hz HIL_STATE/GPS stream at 50x real time. :func:`ned_to_geodetic` therefore uses
pymap3d once per home (home ECEF position and the NED -> ECEF rotation) and then, per call,
that exact linear map plus Heikkinen's exact closed-form ECEF -> geodetic inversion; it is
tested equal to ``pymap3d.ned2geodetic`` (:func:`ned_to_geodetic_pymap3d`) to 1e-10 deg and
0.1 mm over tens of kilometres.
"""

from __future__ import annotations

import datetime as _dt
import functools
import math
from dataclasses import dataclass

import numpy as np
import pymap3d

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


@functools.lru_cache(maxsize=8)
def _local_frame(home: Home) -> tuple[tuple[float, float, float], tuple[tuple[float, ...], ...]]:
    """(home ECEF [m], rows of the 3x3 NED -> ECEF rotation), both from pymap3d."""
    x0 = tuple(float(v) for v in pymap3d.geodetic2ecef(home.lat_deg, home.lon_deg, home.alt_m))
    cols = []
    for e, n, u in ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0)):  # N, E, D unit vectors
        cols.append([float(v) for v in pymap3d.enu2uvw(e, n, u, home.lat_deg, home.lon_deg)])
    rows = tuple(tuple(cols[j][i] for j in range(3)) for i in range(3))
    return x0, rows


def _ecef_to_geodetic(x: float, y: float, z: float) -> tuple[float, float, float]:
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
    (x0, y0, z0), r = _local_frame(home)
    x = x0 + r[0][0] * n + r[0][1] * e + r[0][2] * d
    y = y0 + r[1][0] * n + r[1][1] * e + r[1][2] * d
    z = z0 + r[2][0] * n + r[2][1] * e + r[2][2] * d
    return _ecef_to_geodetic(x, y, z)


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
