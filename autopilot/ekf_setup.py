"""The EKF's tuning (from the vehicle config's sensor models, PX4 EKF2 parameter names) and a
small object holding the filter's arrays (:mod:`autopilot.ekf` has the compiled kernels).

    f = Ekf.for_vehicle(cfg, mag_ned_gauss)      # or Ekf(EkfParams(...), mag_ned_gauss)
    f.feed(t_us, accel=..., gyro=..., mag=..., baro_alt=..., gps_pos=..., gps_vel=..., eph=..., epv=..., sacc=...)
    f.ready, f.quat, f.position_ned, f.velocity_ned, f.omega_frd, f.counts()

The filter is tuned to the sensors it is given: noise densities and bias instabilities from
``cfg.sensors`` (with floors, so a noise-free config still gives a well-conditioned filter);
gates are EKF2's defaults (in standard deviations: ``EKF2_GPS_P_GATE`` 5, ``EKF2_GPS_V_GATE``
5, ``EKF2_BARO_GATE`` 5, ``EKF2_HDG_GATE`` 2.6); ``EKF2_GPS_DELAY`` is the receiver's delay.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from . import ekf as K
from .ekf_record import COUNTER_NAMES


@dataclass(frozen=True)
class EkfParams:
    """Filter tuning; noise as 1-sigma values, densities per sqrt(Hz)."""

    gyro_noise: float = 1e-3  # rad/s/sqrt(Hz) (EKF2_GYR_NOISE is per sample)
    accel_noise: float = 1e-2  # m/s^2/sqrt(Hz) (EKF2_ACC_NOISE)
    gyro_bias_noise: float = 1e-4  # rad/s^2/sqrt(Hz) (EKF2_GYR_B_NOISE)
    accel_bias_noise: float = 1e-3  # m/s^3/sqrt(Hz) (EKF2_ACC_B_NOISE)
    heading_noise_rad: float = 0.02  # magnetometer heading 1-sigma (EKF2_HEAD_NOISE)
    baro_noise_m: float = 0.1  # EKF2_BARO_NOISE
    baro_bias_noise: float = 1e-3  # m/s/sqrt(Hz), random walk of the baro offset (EKF2_BARO_B_NOISE)
    gps_pos_noise_min_m: float = 0.01  # floor of the reported eph/epv (EKF2_GPS_P_NOISE)
    gps_vel_noise_min_m_s: float = 0.01  # floor of the reported sacc (EKF2_GPS_V_NOISE)
    gps_pos_gate: float = 5.0  # EKF2_GPS_P_GATE [SD]
    gps_vel_gate: float = 5.0  # EKF2_GPS_V_GATE [SD]
    baro_gate: float = 5.0  # EKF2_BARO_GATE [SD]
    heading_gate: float = 2.6  # EKF2_HDG_GATE [SD]
    gps_delay_s: float = 0.1  # EKF2_GPS_DELAY
    gps_reset_s: float = 7.0  # position rejected this long -> reset to GPS (EKF2 reset_timeout_max)
    gps_vel_reset_s: float = 1.0  # velocity rejected this long -> velocity reset to GPS
    align_s: float = 0.2  # static accel/mag averaging before the filter starts
    init_tilt_rad: float = math.radians(1.0)
    init_yaw_rad: float = math.radians(3.0)
    init_vel_m_s: float = 0.5
    init_gyro_bias_rad_s: float = 0.005
    init_accel_bias_m_s2: float = 0.05
    ready_att_rad: float = math.radians(3.0)  # pre-arm: attitude 1-sigma at most this
    ready_pos_m: float = 1.0  # pre-arm: horizontal position 1-sigma at most this
    gravity_m_s2: float = 9.81
    still_accel_m_s2: float = 0.5  # alignment: |f| within this of g ...
    still_gyro_rad_s: float = 0.2  # ... and |omega| below this, else it restarts

    @classmethod
    def from_config(cls, cfg, **overrides) -> "EkfParams":
        """Tuned to ``cfg.sensors`` (a :class:`tiltsil.config.VehicleConfig`)."""
        s = cfg.sensors
        mag_sig = s.mag_noise_density * math.sqrt(s.mag_rate_hz)
        t_home = 288.15 - 0.0065 * cfg.environment.home_alt_m  # ISA density at home (baro noise in metres)
        rho_g = 1.225 * (t_home / 288.15) ** 4.256 * cfg.environment.gravity_m_s2
        vals = dict(
            gyro_noise=max(s.gyro_noise_density, 1e-4) * 1.2,
            accel_noise=max(s.accel_noise_density, 1e-3) * 1.5,
            gyro_bias_noise=max(s.gyro_bias_sigma * math.sqrt(2.0 / s.gyro_bias_corr_s), 2e-5),
            accel_bias_noise=max(s.accel_bias_sigma * math.sqrt(2.0 / s.accel_bias_corr_s), 2e-4),
            heading_noise_rad=max(mag_sig / 0.2, 0.005),  # refined by Ekf.for_vehicle with the field
            baro_noise_m=max(1.2 * s.baro_noise_pa / rho_g, 0.02),
            gps_delay_s=s.gps_delay_s,
            init_gyro_bias_rad_s=max(1.5 * s.gyro_bias_sigma, 0.005),
            init_accel_bias_m_s2=max(1.5 * s.accel_bias_sigma, 0.05),
            gravity_m_s2=cfg.environment.gravity_m_s2,
            still_accel_m_s2=0.5 + 6.0 * (s.accel_noise_density * math.sqrt(s.imu_rate_hz) + s.accel_bias_sigma),
            still_gyro_rad_s=0.2 + 6.0 * (s.gyro_noise_density * math.sqrt(s.imu_rate_hz) + s.gyro_bias_sigma),
        )
        vals.update(overrides)
        return cls(**vals)

    def to_array(self, mag_ned_gauss) -> np.ndarray:
        ep = np.zeros(K.NEP)
        ep[K.EP_GYRO_PSD] = self.gyro_noise**2
        ep[K.EP_ACC_PSD] = self.accel_noise**2
        ep[K.EP_GBIAS_PSD] = self.gyro_bias_noise**2
        ep[K.EP_ABIAS_PSD] = self.accel_bias_noise**2
        ep[K.EP_G] = self.gravity_m_s2
        ep[K.EP_MAG_HDG_SIG] = self.heading_noise_rad
        ep[K.EP_BARO_SIG] = self.baro_noise_m
        ep[K.EP_GPS_P_MIN] = self.gps_pos_noise_min_m
        ep[K.EP_GPS_V_MIN] = self.gps_vel_noise_min_m_s
        ep[K.EP_GATE_GPS_P] = self.gps_pos_gate
        ep[K.EP_GATE_GPS_V] = self.gps_vel_gate
        ep[K.EP_GATE_BARO] = self.baro_gate
        ep[K.EP_GATE_MAG] = self.heading_gate
        ep[K.EP_GPS_DELAY_US] = round(self.gps_delay_s * 1e6)
        ep[K.EP_ALIGN_US] = round(self.align_s * 1e6)
        ep[K.EP_INIT_TILT] = self.init_tilt_rad
        ep[K.EP_INIT_YAW] = self.init_yaw_rad
        ep[K.EP_INIT_V] = self.init_vel_m_s
        ep[K.EP_INIT_BG] = self.init_gyro_bias_rad_s
        ep[K.EP_INIT_BA] = self.init_accel_bias_m_s2
        ep[K.EP_READY_ATT] = self.ready_att_rad
        ep[K.EP_READY_POS] = self.ready_pos_m
        ep[K.EP_GPS_RESET_US] = round(self.gps_reset_s * 1e6)
        ep[K.EP_BBIAS_PSD] = self.baro_bias_noise**2
        ep[K.EP_STILL_ACC] = self.still_accel_m_s2
        ep[K.EP_STILL_GYRO] = self.still_gyro_rad_s
        ep[K.EP_GPS_VEL_RESET_US] = round(self.gps_vel_reset_s * 1e6)
        ep[K.EP_MAG_NED:K.EP_MAG_NED + 3] = mag_ned_gauss
        return ep


PARAM_NAMES = tuple(f.name for f in fields(EkfParams))

#: names of the counters in the status array (logged, reported)
COUNTERS = {name: K.ES_N_GPS + i for i, name in enumerate(COUNTER_NAMES)}


class Ekf:
    """The filter's arrays (``xn``, ``P``, ``es``, ``ep``, ``eh``) and Python accessors."""

    def __init__(self, params: EkfParams, mag_ned_gauss, imu_rate_hz: float = 250.0):
        self.params = params
        self.mag_ned_gauss = np.asarray(mag_ned_gauss, dtype=float).reshape(3)
        self.ep = params.to_array(self.mag_ned_gauss)
        self.xn = np.zeros(K.NXN)
        self.xn[K.X_Q] = 1.0
        self.P = np.zeros((K.NE, K.NE))
        self.es = np.zeros(K.NES)
        self.eh = np.zeros((int(params.gps_delay_s * max(imu_rate_hz, 1.0)) + 8, K.NEH))

    @classmethod
    def for_vehicle(cls, cfg, mag_ned_gauss, **overrides) -> "Ekf":
        m = np.asarray(mag_ned_gauss, dtype=float)
        p = EkfParams.from_config(cfg, **overrides)
        if "heading_noise_rad" not in overrides:
            s = cfg.sensors
            h = max(math.hypot(m[0], m[1]), 1e-3)
            p = replace(p, heading_noise_rad=max(s.mag_noise_density * math.sqrt(s.mag_rate_hz) / h * 1.5, 0.005))
        return cls(p, m, cfg.sensors.imu_rate_hz)

    def kernel_args(self) -> tuple:
        """``(xn, P, es, ep, eh)``: the live arrays of :func:`autopilot.ekf.ekf_step`."""
        return self.xn, self.P, self.es, self.ep, self.eh

    def feed(self, t_us: int, accel=None, gyro=None, mag=None, baro_alt=None, gps_pos=None, gps_vel=None, eph=0.0, epv=0.0, sacc=0.0) -> None:
        """The samples of one instant (None: no new sample of that sensor)."""
        z3 = _Z3
        K.ekf_step(self.xn, self.P, self.es, self.ep, self.eh, int(t_us), accel is not None,
                   z3 if accel is None else np.asarray(accel, dtype=float), z3 if gyro is None else np.asarray(gyro, dtype=float),
                   mag is not None, z3 if mag is None else np.asarray(mag, dtype=float), baro_alt is not None,
                   0.0 if baro_alt is None else float(baro_alt), gps_pos is not None,
                   z3 if gps_pos is None else np.asarray(gps_pos, dtype=float), z3 if gps_vel is None else np.asarray(gps_vel, dtype=float),
                   float(eph), float(epv), float(sacc))

    # ------------------------------------------------------------ reading
    @property
    def ready(self) -> bool:
        return bool(self.es[K.ES_READY])

    @property
    def aligned(self) -> bool:
        return self.es[K.ES_MODE] == K.MODE_RUN

    @property
    def quat(self) -> np.ndarray:
        return self.xn[K.X_Q:K.X_Q + 4].copy()

    @property
    def velocity_ned(self) -> np.ndarray:
        return self.xn[K.X_V:K.X_V + 3].copy()

    @property
    def position_ned(self) -> np.ndarray:
        return self.xn[K.X_P:K.X_P + 3].copy()

    @property
    def gyro_bias(self) -> np.ndarray:
        return self.xn[K.X_BG:K.X_BG + 3].copy()

    @property
    def accel_bias(self) -> np.ndarray:
        return self.xn[K.X_BA:K.X_BA + 3].copy()

    @property
    def omega_frd(self) -> np.ndarray:
        return self.es[K.ES_OMEGA:K.ES_OMEGA + 3].copy()

    def counts(self) -> dict[str, int]:
        return {k: int(self.es[i]) for k, i in COUNTERS.items()}

    def not_ready_reason(self) -> str:
        """Why the filter is not ready (a pre-arm text of <= 38 characters: STATUSTEXT holds 50),
        or "" when it is."""
        es = self.es
        if es[K.ES_READY]:
            return ""
        if es[K.ES_MODE] != K.MODE_RUN:
            return "ekf2 not ready: aligning, keep still" if es[K.ES_N_ACC] > 0 else "ekf2 not ready: no IMU/mag data"
        if not es[K.ES_POS_INIT]:
            return "ekf2 not ready: no GPS position"
        if not es[K.ES_BARO_INIT]:
            return "ekf2 not ready: no baro"
        return "ekf2 not ready: not converged"


_Z3 = np.zeros(3)
