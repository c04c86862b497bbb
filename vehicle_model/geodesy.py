"""Geodesy about the config's home point: local NED <-> geodetic (pymap3d, WGS-84) and the
Earth's magnetic field (pygeomag, World Magnetic Model).

``home_alt_m`` is taken as the height of the NED origin; pymap3d's ellipsoidal heights are
reported as MSL altitudes, i.e. the geoid undulation is assumed constant over the flight area
(a sub-millimetre error over kilometres). No flat-earth formula is used.
"""

from __future__ import annotations

import datetime as _dt
import functools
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


def ned_to_geodetic(home: Home, ned) -> tuple[float, float, float]:
    """(lat [deg], lon [deg], alt [m MSL]) of a point ``ned`` [m] about ``home``."""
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
