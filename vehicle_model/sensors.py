"""Sensor models in PX4's HIL units (HIL_SENSOR / HIL_GPS), each at its own rate.

    suite = SensorSuite(cfg, rng)              # rng: the injected numpy Generator, the only randomness
    s = suite.sample(sim.state)                # SensorSample; a field is None unless new at s.time_us

Models (defaults of ``cfg.sensors`` are Gazebo-classic's, PX4-SITL_gazebo-classic):
* IMU (``imu_rate_hz``): accel = specific force [m/s^2, FRD] over the interval since the previous
  sample (vehicle_model.sensor_sampling) + bias + white noise; gyro = body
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

import math
from dataclasses import dataclass

import numpy as np

from tiltsil.records import fast_instance
from tiltsil.clock import rate_to_period_us, s_to_us
from tiltsil.config import VehicleConfig
from . import sensor_sampling as ss
from .geodesy import Home, decimal_year, home_from_config, local_frame, magnetic_field_ned_gauss, ned_to_geodetic
from .state import VehicleState

# ISA troposphere (as Gazebo's barometer plugin)
from .sensor_sampling import ISA_EXPONENT, ISA_LAPSE_K_M, ISA_P0_PA, ISA_RHO0, ISA_T0_K  # noqa: E402,F401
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


class SensorSuite:
    """All sensors of the vehicle, drawing noise from ``rng`` only (same seed and same
    sequence of states -> bit-identical samples). The models run in one compiled kernel,
    :func:`vehicle_model.sensor_sampling.sample_into`, on the arrays this object owns
    (:meth:`kernel_args`); the in-process flight's compiled loop calls the same kernel."""

    def __init__(self, cfg: VehicleConfig, rng: np.random.Generator, utc_epoch_us: int = DEFAULT_UTC_EPOCH_US, home: Home | None = None):
        s = cfg.sensors
        self.cfg = cfg
        self.rng = rng
        self.home = home or home_from_config(cfg)
        self.utc_epoch_us = int(utc_epoch_us)
        self.gravity = cfg.environment.gravity_m_s2
        h = self.home
        self.mag_field_ned_gauss = magnetic_field_ned_gauss(h.lat_deg, h.lon_deg, h.alt_m, decimal_year(self.utc_epoch_us))
        self._delay_us = s_to_us(s.gps_delay_s)
        frame = local_frame(h)
        periods = [rate_to_period_us(r) for r in (s.imu_rate_hz, s.mag_rate_hz, s.baro_rate_hz, s.gps_rate_hz)]
        self.sp, self.si, self.sb, self.hist = ss.new_arrays(cfg, self.mag_field_ned_gauss, (frame.x0, frame.y0, frame.z0), frame.r,
                                                             self._delay_us, periods)
        if self.sp[ss.SP_BIAS_ON] != 0.0:  # initial biases from the stationary law
            b = rng.standard_normal(6)
            self.sb[:3] = s.gyro_bias_sigma * b[:3]
            self.sb[3:6] = s.accel_bias_sigma * b[3:]
        self.out = np.zeros(ss.NSO)

    @property
    def gyro_bias(self) -> np.ndarray:
        """The gyro's current bias [rad/s, FRD] (truth, for tests and logs)."""
        return self.sb[:3].copy()

    @property
    def accel_bias(self) -> np.ndarray:
        """The accelerometer's current bias [m/s^2, FRD]."""
        return self.sb[3:6].copy()

    def kernel_args(self) -> tuple:
        """``(sp, si, sb, hist, rng)``: the live arrays of :func:`sensor_sampling.sample_into`."""
        return self.sp, self.si, self.sb, self.hist, self.rng

    # ------------------------------------------------------------ public
    def sample(self, st: VehicleState) -> SensorSample:
        """Readings of the sensors due at ``st.time_us`` (others None). Call it with
        non-decreasing times; the GPS delay line records every state passed here."""
        t = int(st.time_us)
        if not ss.sample_into(self.out, t, st.position_ned, st.velocity_ned, st.quat, st.omega_frd, st.specific_force_frd,
                              self.sp, self.si, self.sb, self.hist, self.rng):
            raise ValueError(f"sample() time went backwards: {t} < {int(self.si[ss.SI_LAST])} us")
        return self.to_sample(t, self.out)

    def to_sample(self, t: int, o: np.ndarray) -> SensorSample:
        """The :class:`SensorSample` of one kernel output row ``o`` (``SO_*`` layout) at ``t``."""
        accel = gyro = mag = baro = gps = None
        if o[ss.SO_HAS_IMU]:
            accel = o[ss.SO_ACC:ss.SO_ACC + 3].copy()
            gyro = o[ss.SO_GYRO:ss.SO_GYRO + 3].copy()
        if o[ss.SO_HAS_MAG]:
            mag = o[ss.SO_MAG:ss.SO_MAG + 3].copy()
        if o[ss.SO_HAS_BARO]:
            baro = _make(BaroSample, {"abs_pressure_hpa": float(o[ss.SO_BARO_HPA]), "pressure_alt_m": float(o[ss.SO_BARO_ALT]),
                                      "temperature_c": float(o[ss.SO_BARO_TEMP])})
        if o[ss.SO_HAS_GPS]:
            gps = self._gps_sample(o)
        return _make(SensorSample, {"time_us": t, "accel": accel, "gyro": gyro, "mag": mag, "baro": baro, "gps": gps})

    def _gps_sample(self, o: np.ndarray) -> GpsSample:
        s = self.cfg.sensors
        p = o[ss.SO_GPS_POS:ss.SO_GPS_POS + 3]
        v = o[ss.SO_GPS_VEL:ss.SO_GPS_VEL + 3]
        lat, lon, alt = ned_to_geodetic(self.home, p)
        vn, ve, vd = (int(round(float(c) * 100.0)) for c in v)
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
                "time_utc_us": self.utc_epoch_us + int(o[ss.SO_GPS_TM]),
            },
        )


_make = fast_instance  # samples are made at the sensor rates (tiltsil.records' contract)
