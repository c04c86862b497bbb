"""Simulator -> PX4 messages in PX4's units (HIL_SENSOR, HIL_GPS, HIL_STATE_QUATERNION).

Units (MAVLink common.xml and PX4's ``SimulatorMavlink``):

* HIL_SENSOR: accel m/s^2 FRD specific force, gyro rad/s, mag gauss, abs_pressure hPa,
  pressure_alt m, temperature degC; ``fields_updated`` carries EVERY bit of each group that is
  new in this sample (PX4 checks ``(fields & group) == group``): ACCEL 0b111, GYRO 0b111000,
  MAG 0b111000000, BARO 0b1101000000000 (abs_pressure | pressure_alt | temperature).
* HIL_GPS: time_usec = UTC us, lat/lon degE7, alt mm MSL, eph/epv cm (PX4 reads them as cm),
  vel/vn/ve/vd cm/s, cog cdeg (65535 = unknown, sent below 0.1 m/s ground speed).
* HIL_STATE_QUATERNION: q = [w, x, y, z] FRD -> NED, body rates rad/s, lat/lon degE7, alt mm,
  vx/vy/vz cm/s, airspeeds cm/s, x/y/zacc mG (specific force / g0).
"""

from __future__ import annotations

import math

import numpy as np

from .mavlink_io import Encoder

ACCEL_BITS = 0b111
GYRO_BITS = 0b111000
MAG_BITS = 0b111000000
BARO_BITS = 0b1101000000000  # abs_pressure (9) | pressure_alt (11) | temperature (12)
G0 = 9.80665  # m/s^2 per g, for the mG fields
COG_UNKNOWN = 65535
_INT16 = 32767
_INT32 = 2**31 - 1


def _f3(v) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=float).reshape(3)
    return float(a[0]), float(a[1]), float(a[2])


def _clamp_int(v: float, lo: int, hi: int) -> int:
    if not math.isfinite(v):
        return 0
    return int(max(lo, min(hi, round(v))))


def hil_sensor(enc: Encoder, time_us: int, sample) -> tuple[bytes, int]:
    """HIL_SENSOR (id 0) for one SensorSample; returns (frame, fields_updated)."""
    fields = 0
    acc = gyr = mag = (0.0, 0.0, 0.0)
    abs_p = alt = temp = 0.0
    if getattr(sample, "accel", None) is not None:
        acc = _f3(sample.accel)
        fields |= ACCEL_BITS
    if getattr(sample, "gyro", None) is not None:
        gyr = _f3(sample.gyro)
        fields |= GYRO_BITS
    if getattr(sample, "mag", None) is not None:
        mag = _f3(sample.mag)
        fields |= MAG_BITS
    baro = getattr(sample, "baro", None)
    if baro is not None:
        abs_p = float(baro.abs_pressure_hpa)
        alt = float(baro.pressure_alt_m)
        temp = float(baro.temperature_c)
        fields |= BARO_BITS
    msg = enc.mav.hil_sensor_encode(
        int(time_us), *acc, *gyr, *mag, abs_p, 0.0, alt, temp, fields, 0
    )
    return enc.pack(msg), fields


def hil_gps(enc: Encoder, gps) -> bytes:
    vn, ve, vd = _f3(gps.vel_ned_cm_s)
    ground = getattr(gps, "vel_cm_s", None)
    ground = math.hypot(vn, ve) if ground is None else float(ground)
    cog = getattr(gps, "cog_cdeg", None)
    if ground < 10.0:  # cm/s: course undefined when (nearly) at rest
        cog = COG_UNKNOWN
    elif cog is None:
        cog = _clamp_int((math.degrees(math.atan2(ve, vn)) % 360.0) * 100.0, 0, 35999)
    else:
        cog = _clamp_int(cog, 0, 35999)
    msg = enc.mav.hil_gps_encode(
        int(gps.time_utc_us),
        int(gps.fix_type),
        _clamp_int(gps.lat_deg_e7, -_INT32, _INT32),
        _clamp_int(gps.lon_deg_e7, -_INT32, _INT32),
        _clamp_int(gps.alt_mm, -_INT32, _INT32),
        _clamp_int(gps.eph_cm, 0, 65534),
        _clamp_int(gps.epv_cm, 0, 65534),
        _clamp_int(ground, 0, 65534),
        _clamp_int(vn, -_INT16, _INT16),
        _clamp_int(ve, -_INT16, _INT16),
        _clamp_int(vd, -_INT16, _INT16),
        cog,
        int(gps.satellites),
        0,
        0,
    )
    return enc.pack(msg)


def hil_state_quaternion(enc: Encoder, state, lat_deg: float, lon_deg: float, alt_m: float) -> bytes:
    q = [float(x) for x in np.asarray(state.quat, dtype=float).reshape(4)]
    p, qr, r = _f3(state.omega_frd)
    vx, vy, vz = (v * 100.0 for v in _f3(state.velocity_ned))
    ax, ay, az = (a / G0 * 1000.0 for a in _f3(state.specific_force_frd))
    speed = math.sqrt(vx * vx + vy * vy + vz * vz)
    msg = enc.mav.hil_state_quaternion_encode(
        int(state.time_us),
        q,
        p,
        qr,
        r,
        _clamp_int(lat_deg * 1e7, -_INT32, _INT32),
        _clamp_int(lon_deg * 1e7, -_INT32, _INT32),
        _clamp_int(alt_m * 1000.0, -_INT32, _INT32),
        _clamp_int(vx, -_INT16, _INT16),
        _clamp_int(vy, -_INT16, _INT16),
        _clamp_int(vz, -_INT16, _INT16),
        _clamp_int(speed, 0, 65535),
        _clamp_int(speed, 0, 65535),
        _clamp_int(ax, -_INT16, _INT16),
        _clamp_int(ay, -_INT16, _INT16),
        _clamp_int(az, -_INT16, _INT16),
    )
    return enc.pack(msg)
