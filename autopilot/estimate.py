"""The autopilot's state estimate, from what the simulator link carries.

Like PX4 with ``EKF2`` replaced by ground truth, the estimate *is* HIL_STATE_QUATERNION: attitude
quaternion and body rates (floats), position (lat/lon degE7, alt mm) and velocity (cm/s). The
position is converted to NED about the first received HIL_STATE_QUATERNION position (PX4 also
fixes its local origin once, at the first position it gets) with tiltsil's one geodesy,
:class:`tiltsil.vehicle_model.geodesy.LocalFrame` (equal to ``pymap3d.geodetic2ned`` to < 1e-8 m,
see tests/test_autopilot_gcs.py) -- pymap3d itself cost ~8 us per call, on every step.

Input from the simulator is checked: a HIL_STATE_QUATERNION with a non-finite or zero
quaternion, non-finite rates or a position that is not on Earth, and a HIL_SENSOR with
non-finite accelerations, are ignored and counted (``rejected``); the estimate keeps its last
good value. HIL_GPS feeds
GPS_RAW_INT and the GPS health bits only; HIL_SENSOR carries the time (and the IMU/baro health).

``on_ground`` is a land detector on the estimate (not the simulator's contact flag): within
``ground_tolerance_m`` of the lowest altitude seen while disarmed and slower than
``still_speed_m_s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tiltsil.frames import quat_normalize, quat_to_euler
from tiltsil.vehicle_model.geodesy import LocalFrame

NedFrame = LocalFrame  # the estimator's NED frame is the shared geodesy's

@dataclass
class GpsFix:
    time_us: int
    lat_e7: int
    lon_e7: int
    alt_mm: int
    eph_cm: int
    epv_cm: int
    vel_cm_s: int
    vn_cm_s: int
    ve_cm_s: int
    vd_cm_s: int
    cog_cdeg: int
    fix_type: int
    satellites: int


@dataclass
class StateEstimate:
    """What the controller and the telemetry read (``FullPoseController.update``'s ``estimate``)."""

    time_us: int = 0
    position_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    velocity_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    quat: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    omega_frd: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_frd: np.ndarray = field(default_factory=lambda: np.zeros(3))
    lat_e7: int = 0
    lon_e7: int = 0
    alt_mm: int = 0
    on_ground: bool = True

    @property
    def euler(self) -> np.ndarray:
        return quat_to_euler(self.quat)


class Estimator:
    def __init__(self, ground_tolerance_m: float = 0.05, still_speed_m_s: float = 0.2):
        self.state = StateEstimate()
        self.origin: tuple[float, float, float] | None = None  # lat deg, lon deg, alt m
        self.origin_e7: tuple[int, int, int] | None = None
        self._ned: LocalFrame | None = None
        self.rejected: dict[str, int] = {}
        self._ned_key: tuple | None = None  # the last (lat, lon, alt) converted and its NED
        self._ned_last: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.have_state = False
        self.gps: GpsFix | None = None
        self.sensor_time_us: int | None = None
        self.sensor_count = 0
        self.sensor_fields = 0
        self.ground_z: float | None = None
        self._tol = ground_tolerance_m
        self._still = still_speed_m_s

    @property
    def ready(self) -> bool:
        """Pre-arm: a ground-truth state, a sensor stream and a 3-D GPS fix."""
        return self.have_state and self.sensor_count > 0 and self.gps is not None and self.gps.fix_type >= 3

    def _reject(self, what: str) -> None:
        self.rejected[what] = self.rejected.get(what, 0) + 1

    def on_hil_sensor(self, msg) -> None:
        self.sensor_time_us = int(msg.time_usec)
        self.sensor_count += 1
        self.sensor_fields |= int(msg.fields_updated)
        acc = (msg.xacc, msg.yacc, msg.zacc)
        if all(math.isfinite(a) for a in acc):
            self.state.accel_frd = np.array(acc, dtype=float)
        else:
            self._reject("HIL_SENSOR")

    def on_hil_gps(self, msg) -> None:
        self.gps = GpsFix(
            time_us=int(msg.time_usec), lat_e7=int(msg.lat), lon_e7=int(msg.lon), alt_mm=int(msg.alt),
            eph_cm=int(msg.eph), epv_cm=int(msg.epv), vel_cm_s=int(msg.vel), vn_cm_s=int(msg.vn),
            ve_cm_s=int(msg.ve), vd_cm_s=int(msg.vd), cog_cdeg=int(msg.cog), fix_type=int(msg.fix_type),
            satellites=int(msg.satellites_visible),
        )

    def on_hil_state_quaternion(self, msg, armed: bool) -> None:
        q = msg.attitude_quaternion
        w = (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        if (not all(math.isfinite(x) for x in (*q, *w)) or not 0.5 < math.sqrt(sum(x * x for x in q)) < 2.0
                or abs(msg.lat) > 900_000_000 or abs(msg.lon) > 1_800_000_000
                or not -1_000_000 <= msg.alt <= 100_000_000):  # -1 km .. 100 km AMSL [mm]
            self._reject("HIL_STATE_QUATERNION")  # keep the last good estimate
            return
        lat, lon, alt = msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3
        if self.origin is None:
            self.origin = (lat, lon, alt)
            self.origin_e7 = (int(msg.lat), int(msg.lon), int(msg.alt))
            self._ned = LocalFrame(*self.origin)
            self._ned_key = None
        key = (msg.lat, msg.lon, msg.alt)  # integers (degE7, mm): NED is a pure function of them
        if key == self._ned_key:
            n, e, d = self._ned_last
        else:
            n, e, d = self._ned_last = self._ned.to_ned(lat, lon, alt)
            self._ned_key = key
        s = self.state
        s.time_us = int(msg.time_usec)
        s.position_ned = np.array((n, e, d))
        vx, vy, vz = msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01
        s.velocity_ned = np.array((vx, vy, vz))
        s.quat = quat_normalize(np.array(msg.attitude_quaternion, dtype=float))
        s.omega_frd = np.array((msg.rollspeed, msg.pitchspeed, msg.yawspeed), dtype=float)
        s.lat_e7, s.lon_e7, s.alt_mm = int(msg.lat), int(msg.lon), int(msg.alt)
        if not armed:
            self.ground_z = d if self.ground_z is None else max(self.ground_z, d)
        gz = self.ground_z if self.ground_z is not None else d
        s.on_ground = bool(d > gz - self._tol and math.sqrt(vx * vx + vy * vy + vz * vz) < self._still)
        self.have_state = True

    def height_above_ground(self) -> float:
        if self.ground_z is None:
            return 0.0
        return float(self.ground_z - self.state.position_ned[2])
