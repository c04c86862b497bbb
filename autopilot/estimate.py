"""The autopilot's state estimate, from what the simulator link carries.

``mode = "ekf"`` (the default, as PX4 with EKF2): the estimate is tiltsil's error-state EKF
(:mod:`autopilot.ekf`) on HIL_SENSOR (accelerometer, gyro, magnetometer, barometer pressure
altitude, each when its ``fields_updated`` group is set) and HIL_GPS (lat/lon/alt converted to
NED about the first 3-D fix -- PX4 also fixes its local origin once, at its first GPS position --
velocity, eph/epv as the position noise). The filter is created at the first 3-D fix (the
reference magnetic field is the World Magnetic Model at that point, :mod:`pygeomag`, as PX4's
declination lookup); a GPS fix is fused at the next HIL_SENSOR's time. ``ready`` (the pre-arm
check) waits for the filter's ready signal; :attr:`not_ready_reason` says why not (the
commander's STATUSTEXT). HIL_STATE_QUATERNION is kept as the simulator's truth
(:attr:`truth`) and not used.

``mode = "truth"``: the estimate *is* HIL_STATE_QUATERNION (attitude quaternion and body rates,
position lat/lon degE7 / alt mm, velocity cm/s), as before the EKF.

Both use tiltsil's one geodesy, :class:`tiltsil.vehicle_model.geodesy.LocalFrame` (equal to
``pymap3d.geodetic2ned`` to < 1e-8 m, see tests/test_autopilot_gcs.py).

Input from the simulator is checked: a HIL_STATE_QUATERNION with a non-finite or zero
quaternion, non-finite rates or a position that is not on Earth, a HIL_SENSOR with non-finite
values and a HIL_GPS with a position not on Earth or non-finite numbers are ignored and counted
(``rejected``); the estimate keeps its last good value.

``on_ground`` is a land detector on the estimate (not the simulator's contact flag): within
``ground_tolerance_m`` (EKF: at least 0.3 m and 3 sigma of the height) of the lowest altitude
seen while disarmed and slower than ``still_speed_m_s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tiltsil.frames import quat_normalize, quat_to_euler

from .ekf import E_P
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
    not_ready_reason: str = ""  # why the pre-arm check fails (the commander's STATUSTEXT), "" when ready

    @property
    def euler(self) -> np.ndarray:
        return quat_to_euler(self.quat)


ESTIMATOR_MODES = ("ekf", "truth")
#: the land detector's height band on the EKF's estimate [m] (its height is not exact; PX4's own
#: land detector uses no absolute height at all)
EKF_GROUND_TOLERANCE_M = 0.3


class Estimator:
    def __init__(self, ground_tolerance_m: float = 0.05, still_speed_m_s: float = 0.2, *, mode: str = "ekf", cfg=None):
        if mode not in ESTIMATOR_MODES:
            raise ValueError(f"estimator mode {mode!r}: expected one of {ESTIMATOR_MODES}")
        self.mode = mode
        self.cfg = cfg
        self.ekf = None  # autopilot.ekf_setup.Ekf, made at the first 3-D fix
        self._truth: StateEstimate | None = None  # HIL_STATE_QUATERNION in "ekf" mode (see :attr:`truth`)
        self._truth_raw: tuple | None = None  # its last valid fields, converted when read
        self._gps_pending: tuple | None = None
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
        self.ekf_last_us: int | None = None

    @property
    def ready(self) -> bool:
        """Pre-arm: a state, a sensor stream, a 3-D GPS fix and (``ekf``) the filter's ready signal."""
        ok = self.have_state and self.sensor_count > 0 and self.gps is not None and self.gps.fix_type >= 3
        if self.mode == "ekf":
            ok = ok and self.ekf is not None and self.ekf.ready
        self.state.not_ready_reason = "" if ok else self._why_not()
        return ok

    def _why_not(self) -> str:
        if self.sensor_count == 0:
            return "ekf2 not ready: no sensor data"
        if self.gps is None or self.gps.fix_type < 3:
            return "ekf2 not ready: no 3D GPS fix"
        if self.mode == "ekf" and self.ekf is not None:
            return self.ekf.not_ready_reason()
        return "ekf2 not ready: no estimate yet"

    def _reject(self, what: str) -> None:
        self.rejected[what] = self.rejected.get(what, 0) + 1

    def on_hil_sensor(self, msg, armed: bool = False) -> None:
        t = int(msg.time_usec)
        self.sensor_time_us = t
        self.sensor_count += 1
        fields = int(msg.fields_updated)
        self.sensor_fields |= fields
        acc = (msg.xacc, msg.yacc, msg.zacc)
        gyr = (msg.xgyro, msg.ygyro, msg.zgyro)
        mag = (msg.xmag, msg.ymag, msg.zmag)
        if not all(math.isfinite(a) for a in (*acc, *gyr, *mag, msg.pressure_alt)):
            self._reject("HIL_SENSOR")
            return
        self.state.accel_frd = np.array(acc, dtype=float)
        if self.mode != "ekf" or self.ekf is None:
            return
        f = self.ekf
        has_imu = (fields & 0b111111) == 0b111111
        gps = self._gps_pending
        self._gps_pending = None
        if gps is not None and self.ekf_last_us is not None and t <= self.ekf_last_us:
            gps = None
        if self.ekf_last_us is not None and t <= self.ekf_last_us:  # the filter's time only goes forward
            return
        self.ekf_last_us = t
        f.feed(t, accel=acc if has_imu else None, gyro=gyr if has_imu else None,
               mag=mag if (fields & 0b111000000) == 0b111000000 else None,
               baro_alt=float(msg.pressure_alt) if fields & 0b100000000000 else None,
               gps_pos=None if gps is None else gps[0], gps_vel=None if gps is None else gps[1],
               eph=0.0 if gps is None else gps[2], epv=0.0 if gps is None else gps[3], sacc=0.0 if gps is None else gps[4])
        self._publish_ekf(t, armed)

    def _publish_ekf(self, t: int, armed: bool) -> None:
        f = self.ekf
        if not f.aligned:
            return
        s = self.state
        s.time_us = t
        s.quat = f.quat
        s.velocity_ned = f.velocity_ned
        s.position_ned = f.position_ned
        s.omega_frd = f.omega_frd
        n, e, d = (float(v) for v in s.position_ned)
        lat, lon, alt = self._ned.to_geodetic(n, e, d)
        s.lat_e7, s.lon_e7, s.alt_mm = int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1e3))
        self._land_detector(d, s.velocity_ned, armed)
        self.have_state = True

    def _land_detector(self, d: float, vel, armed: bool) -> None:
        s = self.state
        if not armed:
            self.ground_z = d if self.ground_z is None else max(self.ground_z, d)
        gz = self.ground_z if self.ground_z is not None else d
        vx, vy, vz = (float(v) for v in vel)
        tol = self._tol
        if self.mode == "ekf" and self.ekf is not None:  # an estimated height drifts by decimetres in a flight
            tol = max(tol, EKF_GROUND_TOLERANCE_M, 3.0 * math.sqrt(max(float(self.ekf.P[E_P + 2, E_P + 2]), 0.0)))
        s.on_ground = bool(d > gz - tol and math.sqrt(vx * vx + vy * vy + vz * vz) < self._still)

    def on_hil_gps(self, msg) -> None:
        fix = GpsFix(
            time_us=int(msg.time_usec), lat_e7=int(msg.lat), lon_e7=int(msg.lon), alt_mm=int(msg.alt),
            eph_cm=int(msg.eph), epv_cm=int(msg.epv), vel_cm_s=int(msg.vel), vn_cm_s=int(msg.vn),
            ve_cm_s=int(msg.ve), vd_cm_s=int(msg.vd), cog_cdeg=int(msg.cog), fix_type=int(msg.fix_type),
            satellites=int(msg.satellites_visible),
        )
        if abs(fix.lat_e7) > 900_000_000 or abs(fix.lon_e7) > 1_800_000_000 or not -1_000_000 <= fix.alt_mm <= 100_000_000:
            self._reject("HIL_GPS")
            return
        self.gps = fix
        if self.mode != "ekf" or fix.fix_type < 3:
            return
        lat, lon, alt = fix.lat_e7 * 1e-7, fix.lon_e7 * 1e-7, fix.alt_mm * 1e-3
        if self.ekf is None:
            self._make_ekf(lat, lon, alt, fix)
        n, e, d = self._ned.to_ned(lat, lon, alt)
        # HIL_GPS has no speed accuracy: the receiver's configured sigma (PX4's SITL uses a fixed one too)
        sacc = self.cfg.sensors.gps_velocity_sigma_m_s if self.cfg is not None else 0.3
        self._gps_pending = ((n, e, d), (fix.vn_cm_s * 0.01, fix.ve_cm_s * 0.01, fix.vd_cm_s * 0.01), fix.eph_cm * 0.01, fix.epv_cm * 0.01, sacc)

    def _make_ekf(self, lat: float, lon: float, alt: float, fix: GpsFix) -> None:
        from tiltsil.vehicle_model.geodesy import decimal_year, magnetic_field_ned_gauss
        from tiltsil.vehicle_model.sensors import DEFAULT_UTC_EPOCH_US

        from .ekf_setup import Ekf, EkfParams

        self.origin = (lat, lon, alt)
        self.origin_e7 = (fix.lat_e7, fix.lon_e7, fix.alt_mm)
        self._ned = LocalFrame(lat, lon, alt)
        utc = fix.time_us if fix.time_us > 10**15 else DEFAULT_UTC_EPOCH_US  # HIL_GPS time_usec is UTC
        m = magnetic_field_ned_gauss(lat, lon, alt, decimal_year(utc))
        self.ekf = Ekf.for_vehicle(self.cfg, m) if self.cfg is not None else Ekf(EkfParams(), m)
        self.ekf_last_us = None

    def on_hil_state_quaternion(self, msg, armed: bool) -> None:
        if self.mode == "ekf":
            self._truth_from(msg)
            return
        self._state_from(msg, armed)

    def _truth_from(self, msg) -> None:
        """HIL_STATE_QUATERNION as the simulator's truth (``truth``; NED about the EKF's origin).

        Checked at once (a bad message is counted as rejected), converted only when
        :attr:`truth` is read: the flight loop never reads it, ``estimate check`` does.
        """
        q = msg.attitude_quaternion
        if (not all(math.isfinite(x) for x in q) or not 0.5 < math.sqrt(sum(x * x for x in q)) < 2.0
                or abs(msg.lat) > 900_000_000 or abs(msg.lon) > 1_800_000_000):
            self._reject("HIL_STATE_QUATERNION")  # counted as on the truth path (``rejected_sim_messages``)
            return
        if self._ned is None:  # no origin yet: nothing to express the truth in
            return
        self._truth_raw = (int(msg.time_usec), msg.lat, msg.lon, msg.alt, msg.vx, msg.vy, msg.vz, tuple(q))

    @property
    def truth(self) -> StateEstimate | None:
        """The simulator's truth in ``ekf`` mode (NED about the EKF's origin [m], m/s, quaternion), or None."""
        raw, self._truth_raw = self._truth_raw, None
        if raw is not None:
            t_us, lat, lon, alt, vx, vy, vz, q = raw
            n, e, d = self._ned.to_ned(lat * 1e-7, lon * 1e-7, alt * 1e-3)
            tr = self._truth or StateEstimate()
            tr.time_us = t_us
            tr.position_ned = np.array((n, e, d))
            tr.velocity_ned = np.array((vx * 0.01, vy * 0.01, vz * 0.01))
            tr.quat = quat_normalize(np.array(q, dtype=float))
            self._truth = tr
        return self._truth

    def _state_from(self, msg, armed: bool) -> None:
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
        self._land_detector(d, (vx, vy, vz), armed)
        self.have_state = True

    def height_above_ground(self) -> float:
        if self.ground_z is None:
            return 0.0
        return float(self.ground_z - self.state.position_ned[2])
