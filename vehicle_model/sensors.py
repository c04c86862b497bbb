"""Sensor models in PX4's HIL units (HIL_SENSOR / HIL_GPS), each at its own rate.

    suite = SensorSuite(cfg, rng)              # rng: the injected numpy Generator, the only randomness
    s = suite.sample(sim.state)                # SensorSample; a field is None unless new at s.time_us

Models (defaults of ``cfg.sensors`` are Gazebo-classic's, PX4-SITL_gazebo-classic):
* IMU (``imu_rate_hz``): accel = specific force [m/s^2, FRD] + bias + white noise; gyro = body
  rates [rad/s] + bias + white noise. Discrete white-noise std = density * sqrt(rate)
  (Gazebo's ``1/sqrt(dt) * noise_density``). Bias: first-order Gauss-Markov with stationary std
  ``*_bias_sigma`` and correlation time ``*_bias_corr_s``, started from its stationary law.
* Magnetometer (``mag_rate_hz``) [gauss, FRD]: the WMM field at home (pygeomag, computed once
  and cached; the flight area is small) rotated into the body, + white noise
  (density * sqrt(rate)).
* Barometer (``baro_rate_hz``): ISA troposphere (T0 288.15 K, lapse 0.0065 K/m, p0 101325 Pa,
  exponent 5.256) at the true MSL altitude (the same geodetic height the GPS reports); abs_pressure [hPa] with ``baro_noise_pa`` white
  noise, pressure_alt [m] carrying the same noise (Gazebo: alt - noise/(g rho)), temperature [degC].
* GPS (``gps_rate_hz``): measurements of the state ``gps_delay_s`` in the past (a FIFO of the
  true states seen by :meth:`SensorSuite.sample`), white noise per axis with the configured
  sigmas, geodetic via pymap3d about home; lat/lon degE7, alt mm MSL, velocities cm/s, cog
  cdeg, eph/epv cm (= configured sigmas), fix 3, 10 satellites, time_utc_us = UTC epoch
  (constructor argument) + the measurement's sim time.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import numpy as np

from tiltsil.records import fast_instance
from tiltsil.clock import rate_to_period_us, s_to_us
from tiltsil.config import VehicleConfig
from tiltsil.frames import quat_to_dcm

from .geodesy import Home, decimal_year, home_from_config, magnetic_field_ned_gauss, ned_to_geodetic
from .state import VehicleState

# ISA troposphere (as Gazebo's barometer plugin)
ISA_T0_K = 288.15
ISA_LAPSE_K_M = 0.0065
ISA_P0_PA = 101325.0
ISA_EXPONENT = 5.256
ISA_RHO0 = 1.225
DEFAULT_UTC_EPOCH_US = 1_735_689_600_000_000  # 2025-01-01T00:00:00Z


def isa_pressure_pa(alt_msl_m: float) -> float:
    """ISA static pressure [Pa] at an MSL altitude [m] (troposphere)."""
    return ISA_P0_PA * (1.0 - ISA_LAPSE_K_M * alt_msl_m / ISA_T0_K) ** ISA_EXPONENT


def isa_temperature_k(alt_msl_m: float) -> float:
    return ISA_T0_K - ISA_LAPSE_K_M * alt_msl_m


def isa_altitude_m(pressure_pa: float) -> float:
    """Inverse of :func:`isa_pressure_pa`."""
    return ISA_T0_K / ISA_LAPSE_K_M * (1.0 - (pressure_pa / ISA_P0_PA) ** (1.0 / ISA_EXPONENT))


@dataclass(frozen=True)
class BaroSample:
    abs_pressure_hpa: float
    pressure_alt_m: float
    temperature_c: float


@dataclass(frozen=True)
class GpsSample:
    lat_deg_e7: int
    lon_deg_e7: int
    alt_mm: int  # MSL
    vel_ned_cm_s: tuple[int, int, int]  # vn, ve, vd
    vel_cm_s: int  # ground speed
    cog_cdeg: int  # course over ground, [0, 36000)
    eph_cm: int
    epv_cm: int
    fix_type: int
    satellites: int
    time_utc_us: int


@dataclass(frozen=True)
class SensorSample:
    """Sensor readings at ``time_us``; a field is None when that sensor has no new sample."""

    time_us: int
    accel: np.ndarray | None = None  # (3,) m/s^2, FRD specific force
    gyro: np.ndarray | None = None  # (3,) rad/s, FRD
    mag: np.ndarray | None = None  # (3,) gauss, FRD
    baro: BaroSample | None = None
    gps: GpsSample | None = None


class _Schedule:
    """Fires at t = 0, P, 2P, ... (at the first sample() at or after each)."""

    def __init__(self, rate_hz: float):
        self.period = rate_to_period_us(rate_hz)
        self.next = 0

    def due(self, t: int) -> bool:
        if t < self.next:
            return False
        self.next = (t // self.period + 1) * self.period
        return True


class SensorSuite:
    """All sensors of the vehicle, drawing noise from ``rng`` only (same seed and same
    sequence of states -> bit-identical samples)."""

    def __init__(self, cfg: VehicleConfig, rng: np.random.Generator, utc_epoch_us: int = DEFAULT_UTC_EPOCH_US, home: Home | None = None):
        s = cfg.sensors
        self.cfg = cfg
        self.rng = rng
        self.home = home or home_from_config(cfg)
        self.utc_epoch_us = int(utc_epoch_us)
        self.gravity = cfg.environment.gravity_m_s2
        self._imu = _Schedule(s.imu_rate_hz)
        self._mag = _Schedule(s.mag_rate_hz)
        self._baro = _Schedule(s.baro_rate_hz)
        self._gps = _Schedule(s.gps_rate_hz)
        self.gyro_sigma = s.gyro_noise_density * math.sqrt(s.imu_rate_hz)
        self.accel_sigma = s.accel_noise_density * math.sqrt(s.imu_rate_hz)
        self.mag_sigma = s.mag_noise_density * math.sqrt(s.mag_rate_hz)
        dt = 1.0 / s.imu_rate_hz
        self._gphi = math.exp(-dt / s.gyro_bias_corr_s)
        self._aphi = math.exp(-dt / s.accel_bias_corr_s)
        self._gkick = s.gyro_bias_sigma * math.sqrt(1.0 - self._gphi**2)
        self._akick = s.accel_bias_sigma * math.sqrt(1.0 - self._aphi**2)
        self._bias_on = s.gyro_bias_sigma > 0.0 or s.accel_bias_sigma > 0.0
        b = rng.standard_normal(6) if self._bias_on else np.zeros(6)
        self.gyro_bias = s.gyro_bias_sigma * b[:3]
        self.accel_bias = s.accel_bias_sigma * b[3:]
        h = self.home
        self.mag_field_ned_gauss = magnetic_field_ned_gauss(h.lat_deg, h.lon_deg, h.alt_m, decimal_year(self.utc_epoch_us))
        self._delay_us = s_to_us(s.gps_delay_s)
        self._history: collections.deque = collections.deque()

    # ------------------------------------------------------------ sensors
    def _imu_sample(self, st: VehicleState):
        rng = self.rng
        if self._bias_on:
            b = rng.standard_normal(6)
            self.gyro_bias = self._gphi * self.gyro_bias + self._gkick * b[:3]
            self.accel_bias = self._aphi * self.accel_bias + self._akick * b[3:]
        n = rng.standard_normal(6)
        gyro = st.omega_frd + self.gyro_bias + self.gyro_sigma * n[:3]
        accel = st.specific_force_frd + self.accel_bias + self.accel_sigma * n[3:]
        return accel, gyro

    def _mag_sample(self, st: VehicleState) -> np.ndarray:
        b = quat_to_dcm(st.quat).T @ self.mag_field_ned_gauss
        return b + self.mag_sigma * self.rng.standard_normal(3)

    def _baro_sample(self, st: VehicleState) -> BaroSample:
        alt = ned_to_geodetic(self.home, st.position_ned)[2]
        temp_k = isa_temperature_k(alt)
        noise = self.cfg.sensors.baro_noise_pa * float(self.rng.standard_normal())
        p = isa_pressure_pa(alt) + noise
        rho = ISA_RHO0 * (temp_k / ISA_T0_K) ** (ISA_EXPONENT - 1.0)
        return _make(BaroSample, {"abs_pressure_hpa": p / 100.0, "pressure_alt_m": alt - noise / (self.gravity * rho), "temperature_c": temp_k - 273.15})

    def _gps_sample(self, t: int) -> GpsSample:
        s, rng = self.cfg.sensors, self.rng
        target = t - self._delay_us
        hist = self._history
        tm, pos, vel = hist[0]
        for entry in hist:  # newest state at or before the measurement time
            if entry[0] > target:
                break
            tm, pos, vel = entry
        sig_p = np.array([s.gps_horizontal_sigma_m, s.gps_horizontal_sigma_m, s.gps_vertical_sigma_m])
        p = pos + sig_p * rng.standard_normal(3)
        v = vel + s.gps_velocity_sigma_m_s * rng.standard_normal(3)
        lat, lon, alt = ned_to_geodetic(self.home, p)
        vn, ve, vd = (int(round(c * 100.0)) for c in v)
        cog = int(round(math.degrees(math.atan2(v[1], v[0])) * 100.0)) % 36000
        return _make(
            GpsSample,
            {
                "lat_deg_e7": int(round(lat * 1e7)),
                "lon_deg_e7": int(round(lon * 1e7)),
                "alt_mm": int(round(alt * 1000.0)),
                "vel_ned_cm_s": (vn, ve, vd),
                "vel_cm_s": int(round(math.hypot(v[0], v[1]) * 100.0)),
                "cog_cdeg": cog,
                "eph_cm": max(1, min(65534, int(round(s.gps_horizontal_sigma_m * 100.0)))),
                "epv_cm": max(1, min(65534, int(round(s.gps_vertical_sigma_m * 100.0)))),
                "fix_type": 3,
                "satellites": 10,
                "time_utc_us": self.utc_epoch_us + int(tm),
            },
        )

    # ------------------------------------------------------------ public
    def sample(self, st: VehicleState) -> SensorSample:
        """Readings of the sensors due at ``st.time_us`` (others None). Call it with
        non-decreasing times; the GPS FIFO records every state passed here."""
        t = int(st.time_us)
        hist = self._history
        if hist and t < hist[-1][0]:
            raise ValueError(f"sample() time went backwards: {t} < {hist[-1][0]} us")
        hist.append((t, st.position_ned.copy(), st.velocity_ned.copy()))
        while len(hist) > 1 and hist[1][0] <= t - self._delay_us:
            hist.popleft()
        accel = gyro = mag = baro = gps = None
        if self._imu.due(t):
            accel, gyro = self._imu_sample(st)
        if self._mag.due(t):
            mag = self._mag_sample(st)
        if self._baro.due(t):
            baro = self._baro_sample(st)
        if self._gps.due(t):
            gps = self._gps_sample(t)
        return _make(SensorSample, {"time_us": t, "accel": accel, "gyro": gyro, "mag": mag, "baro": baro, "gps": gps})


_make = fast_instance  # samples are made at the sensor rates (tiltsil.records' contract)
