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
from pymavlink.dialects.v20 import common as mavlink2

from .mavlink_io import Encoder, FramePacker

_U = mavlink2
ACCEL_BITS = _U.HIL_SENSOR_UPDATED_XACC | _U.HIL_SENSOR_UPDATED_YACC | _U.HIL_SENSOR_UPDATED_ZACC
GYRO_BITS = _U.HIL_SENSOR_UPDATED_XGYRO | _U.HIL_SENSOR_UPDATED_YGYRO | _U.HIL_SENSOR_UPDATED_ZGYRO
MAG_BITS = _U.HIL_SENSOR_UPDATED_XMAG | _U.HIL_SENSOR_UPDATED_YMAG | _U.HIL_SENSOR_UPDATED_ZMAG
BARO_BITS = _U.HIL_SENSOR_UPDATED_ABS_PRESSURE | _U.HIL_SENSOR_UPDATED_PRESSURE_ALT | _U.HIL_SENSOR_UPDATED_TEMPERATURE
G0 = 9.80665  # m/s^2 per g, for the mG fields
COG_UNKNOWN = 65535
_INT16 = 32767
_INT32 = 2**31 - 1


def _f3(v) -> tuple[float, float, float]:
    if type(v) is np.ndarray and v.shape == (3,):
        a, b, c = v.tolist()  # Python floats (float64 -> float, exact)
        return float(a), float(b), float(c)
    a = np.asarray(v, dtype=float).reshape(3)
    return float(a[0]), float(a[1]), float(a[2])


def _clamp_int(v: float, lo: int, hi: int) -> int:
    if not math.isfinite(v):
        return 0
    return int(max(lo, min(hi, round(v))))


_HIL_SENSOR = FramePacker(mavlink2.MAVLink_hil_sensor_message)
_HIL_GPS = FramePacker(mavlink2.MAVLink_hil_gps_message)
_HIL_STATE_QUATERNION = FramePacker(mavlink2.MAVLink_hil_state_quaternion_message)
_Z3 = [0.0, 0.0, 0.0]


def hil_sensor(enc: Encoder, time_us: int, sample) -> tuple[bytes, int]:
    """HIL_SENSOR (id 0) for one SensorSample; returns (frame, fields_updated)."""
    fields = 0
    acc = getattr(sample, "accel", None)
    if acc is not None:
        a = _floats(acc, 3)
        fields |= ACCEL_BITS
    else:
        a = _Z3
    gyr = getattr(sample, "gyro", None)
    if gyr is not None:
        g = _floats(gyr, 3)
        fields |= GYRO_BITS
    else:
        g = _Z3
    mag = getattr(sample, "mag", None)
    if mag is not None:
        mg = _floats(mag, 3)
        fields |= MAG_BITS
    else:
        mg = _Z3
    baro = getattr(sample, "baro", None)
    if baro is not None:
        b = (float(baro.abs_pressure_hpa), float(baro.pressure_alt_m), float(baro.temperature_c))
        fields |= BARO_BITS
    else:
        b = (0.0, 0.0, 0.0)
    # wire order: time_usec, accel, gyro, mag, abs_pressure, diff_pressure, pressure_alt, temperature, fields_updated, id
    return _HIL_SENSOR.frame(enc, int(time_us), *a, *g, *mg, b[0], 0.0, b[1], b[2], fields, 0), fields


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
    # wire order: time_usec, lat, lon, alt, eph, epv, vel, vn, ve, vd, cog, fix_type, satellites_visible, id, yaw
    return _HIL_GPS.frame(
        enc,
        int(gps.time_utc_us),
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
        int(gps.fix_type),
        int(gps.satellites),
        0,
        0,
    )


def _ci(v: float, lo: int, hi: int) -> int:
    """:func:`_clamp_int` for a Python float (the per-step fields): same result, fewer calls."""
    if v - v != 0.0:  # NaN or +-inf
        return 0
    r = round(v)
    return lo if r < lo else hi if r > hi else r


def _floats(v, n: int) -> list:
    """``v`` as n Python floats (float64 arrays: ``tolist`` is exact and already float)."""
    if type(v) is np.ndarray and v.dtype == np.float64 and v.shape == (n,):
        return v.tolist()
    return [float(x) for x in np.asarray(v, dtype=float).reshape(n)]


def hil_state_quaternion(enc: Encoder, state, lat_deg: float, lon_deg: float, alt_m: float) -> bytes:
    return _HIL_STATE_QUATERNION.frame_payload(enc, hil_state_quaternion_payload(state, lat_deg, lon_deg, alt_m))


def frame_hil_state_quaternion(enc: Encoder, payload: bytes) -> bytes:
    """A HIL_STATE_QUATERNION frame of a payload from :func:`hil_state_quaternion_payload`."""
    return _HIL_STATE_QUATERNION.frame_payload(enc, payload)


def hil_state_quaternion_payload(state, lat_deg: float, lon_deg: float, alt_m: float) -> bytes:
    """HIL_STATE_QUATERNION's payload (MAVLink 2-truncated) for the true ``state``."""
    q = state.quat
    q = q.tolist() if type(q) is np.ndarray and q.shape == (4,) else [float(x) for x in np.asarray(q, dtype=float).reshape(4)]
    p, r, y = _floats(state.omega_frd, 3)
    vx, vy, vz = _floats(state.velocity_ned, 3)
    vx, vy, vz = vx * 100.0, vy * 100.0, vz * 100.0
    ax, ay, az = _floats(state.specific_force_frd, 3)
    speed = _ci(math.sqrt(vx * vx + vy * vy + vz * vz), 0, 65535)
    # wire order: time_usec, q[4], rates, lat, lon, alt, vx, vy, vz, ind/true airspeed, x/y/zacc
    return _HIL_STATE_QUATERNION.payload(
        int(state.time_us), *q, p, r, y,
        _ci(float(lat_deg) * 1e7, -_INT32, _INT32), _ci(float(lon_deg) * 1e7, -_INT32, _INT32), _ci(float(alt_m) * 1000.0, -_INT32, _INT32),
        _ci(vx, -_INT16, _INT16), _ci(vy, -_INT16, _INT16), _ci(vz, -_INT16, _INT16), speed, speed,
        _ci(ax / G0 * 1000.0, -_INT16, _INT16), _ci(ay / G0 * 1000.0, -_INT16, _INT16), _ci(az / G0 * 1000.0, -_INT16, _INT16))
