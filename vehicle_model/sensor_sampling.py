"""The sensor models as one compiled kernel on arrays (:class:`vehicle_model.sensors.SensorSuite`
owns the arrays; the in-process flight's compiled loop calls the same kernel every tick).

:func:`sample_into` takes the true state at ``t`` [us] and writes the readings of every sensor
due at ``t`` into ``out`` (``SO_*`` layout; ``out[SO_HAS_*]`` = 1 where a sensor has a new
sample). The noise is drawn from the injected ``numpy.random.Generator`` (numba shares its
bit generator: the same seed gives the same draws whether the kernel is called from Python or
from another kernel), in a fixed order: IMU bias kicks (6, if a bias is modelled), IMU noise
(6), magnetometer (3), barometer (1), GPS position (3) and velocity (3).

Models (see :mod:`vehicle_model.sensors` for units and sources):

* IMU: accel = specific force [m/s^2, FRD] over the interval since the previous IMU sample
  (R_mid^T (dv/dt - g e_D), as a delta-velocity IMU integrates it), gyro = the body rate over
  the interval (Log(q_prev^-1 q)/dt, as a delta-angle gyro integrates it), each + bias + white
  noise; biases are first-order Gauss-Markov (b <- phi b + kick n). (The first sample:
  the instantaneous specific force and rate.)
* Magnetometer [gauss, FRD]: R(q)^T m_NED + white noise.
* Barometer: ISA troposphere at the true altitude (geodetic height of the NED position,
  WGS-84, :func:`vehicle_model.geodesy.ecef_to_geodetic`), abs pressure [hPa] with white noise,
  pressure altitude [m] with the same noise (``alt - noise/(g rho)``), temperature [degC].
* GPS: the true position/velocity ``delay`` in the past (the newest state at or before
  ``t - delay`` in a ring of the states passed in), white noise per axis; written in NED [m,
  m/s] with the measurement's sim time and the reported accuracies eph/epv [m], sacc [m/s].
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from tiltsil.frames import dcm_elements

from .geodesy import ecef_to_geodetic

# ---- out: one sample set
SO_HAS_IMU, SO_HAS_MAG, SO_HAS_BARO, SO_HAS_GPS = 0, 1, 2, 3
SO_ACC = 4  # (3) m/s^2 FRD
SO_GYRO = 7  # (3) rad/s FRD
SO_MAG = 10  # (3) gauss FRD
SO_BARO_HPA, SO_BARO_ALT, SO_BARO_TEMP = 13, 14, 15  # hPa, m MSL, degC
SO_GPS_POS = 16  # (3) m NED about home
SO_GPS_VEL = 19  # (3) m/s NED
SO_GPS_TM = 22  # measurement time [us] (sim time of the state measured)
SO_GPS_EPH, SO_GPS_EPV, SO_GPS_SACC = 23, 24, 25  # reported 1-sigma accuracies [m, m, m/s]
NSO = 26

# ---- sp: float parameters
(SP_GYRO_SIG, SP_ACC_SIG, SP_MAG_SIG, SP_GPHI, SP_APHI, SP_GKICK, SP_AKICK, SP_BARO_PA, SP_GPS_H, SP_GPS_V, SP_GPS_VEL, SP_G,
 SP_BIAS_ON) = range(13)
SP_MAG_NED = 13  # (3) gauss
SP_ECEF0 = 16  # (3) home ECEF [m]
SP_R = 19  # (9) NED -> ECEF rotation, row-major
NSP = 28
# ---- si: int state
SI_PER = 0  # (4) periods [us] of imu, mag, baro, gps
SI_NEXT = 4  # (4) next due time [us]
SI_DELAY, SI_HEAD, SI_COUNT, SI_LAST = 8, 9, 10, 11
NSI = 12
# ---- sb: bias state (gyro 3, accel 3), then the velocity [m/s NED] and time [us] of the last IMU sample
SB_V_PREV, SB_T_PREV, SB_Q_PREV = 6, 9, 10  # (3), (1), (4)
NSB = 14
# ---- hist rows: t [us], pos (3), vel (3)
NH = 7

ISA_T0_K = 288.15
ISA_LAPSE_K_M = 0.0065
ISA_P0_PA = 101325.0
ISA_EXPONENT = 5.256
ISA_RHO0 = 1.225


@njit(cache=True)
def true_altitude_m(sp, pos):
    """Geodetic height [m] of the NED point ``pos`` about home (sp's ECEF origin and rotation)."""
    r = sp[SP_R:SP_R + 9]
    x = sp[SP_ECEF0] + r[0] * pos[0] + r[1] * pos[1] + r[2] * pos[2]
    y = sp[SP_ECEF0 + 1] + r[3] * pos[0] + r[4] * pos[1] + r[5] * pos[2]
    z = sp[SP_ECEF0 + 2] + r[6] * pos[0] + r[7] * pos[1] + r[8] * pos[2]
    return ecef_to_geodetic(x, y, z)[2]


@njit(cache=True)
def _due(si, k, t):
    if t < si[SI_NEXT + k]:
        return False
    p = si[SI_PER + k]
    si[SI_NEXT + k] = (t // p + 1) * p
    return True


@njit(cache=True)
def _mean_body_rate(t, q, omega, sb):
    """The body rate [rad/s FRD] over the IMU interval ending at ``t``: Log(q_prev^-1 q)/dt (what
    a delta-angle gyro integrates; the ground contact's instant levelling shows as the rotation
    it is); the instantaneous ``omega`` at the first sample. Reads the previous attitude before
    :func:`_mean_specific_force` stores this one. Returns the three components."""
    if sb[SB_T_PREV] < 0.0 or t <= sb[SB_T_PREV]:
        return omega[0], omega[1], omega[2]
    dt = (t - sb[SB_T_PREV]) * 1e-6
    a0, a1, a2, a3 = sb[SB_Q_PREV], -sb[SB_Q_PREV + 1], -sb[SB_Q_PREV + 2], -sb[SB_Q_PREV + 3]  # conj(q_prev)
    b0, b1, b2, b3 = q[0], q[1], q[2], q[3]
    r0 = a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3
    r1 = a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2
    r2 = a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1
    r3 = a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0
    if r0 < 0.0:
        r0, r1, r2, r3 = -r0, -r1, -r2, -r3
    sn = math.sqrt(r1 * r1 + r2 * r2 + r3 * r3)
    ang = 2.0 * math.atan2(sn, r0)
    c = ang / (sn * dt) if sn > 1e-15 else 2.0 / dt
    return c * r1, c * r2, c * r3


@njit(cache=True)
def _mean_specific_force(t, vel, q, sf, sp, sb):
    """The specific force [m/s^2 FRD] over the IMU interval ending at ``t``: R_mid^T (dv/dt - g e_D)
    from the velocity change since the previous sample, R_mid the mid-interval attitude (what a
    delta-velocity IMU integrates; a touchdown that stops the vehicle within one physics step
    shows as the impulse it is); the instantaneous ``sf`` at the first sample. Returns the
    three components (no temporaries: R_mid as scalars, :func:`tiltsil.frames.dcm_elements`)."""
    if sb[SB_T_PREV] < 0.0 or t <= sb[SB_T_PREV]:
        f0 = sf[0]
        f1 = sf[1]
        f2 = sf[2]
    else:
        dt = (t - sb[SB_T_PREV]) * 1e-6
        dot = 0.0
        for k in range(4):
            dot += q[k] * sb[SB_Q_PREV + k]
        sgn = 1.0 if dot >= 0.0 else -1.0
        m0 = q[0] + sgn * sb[SB_Q_PREV]
        m1 = q[1] + sgn * sb[SB_Q_PREV + 1]
        m2 = q[2] + sgn * sb[SB_Q_PREV + 2]
        m3 = q[3] + sgn * sb[SB_Q_PREV + 3]
        nq = 0.0
        nq += m0 * m0
        nq += m1 * m1
        nq += m2 * m2
        nq += m3 * m3
        nq = math.sqrt(nq)
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = dcm_elements(m0 / nq, m1 / nq, m2 / nq, m3 / nq)
        a0 = (vel[0] - sb[SB_V_PREV]) / dt
        a1 = (vel[1] - sb[SB_V_PREV + 1]) / dt
        a2 = (vel[2] - sb[SB_V_PREV + 2]) / dt - sp[SP_G]
        f0 = r00 * a0 + r10 * a1 + r20 * a2
        f1 = r01 * a0 + r11 * a1 + r21 * a2
        f2 = r02 * a0 + r12 * a1 + r22 * a2
    for k in range(3):
        sb[SB_V_PREV + k] = vel[k]
    for k in range(4):
        sb[SB_Q_PREV + k] = q[k]
    sb[SB_T_PREV] = t
    return f0, f1, f2


@njit(cache=True)
def sample_into(out, t, pos, vel, q, omega, sf, sp, si, sb, hist, rng):
    """Readings of the sensors due at ``t`` [us] from the true state (pos, vel [NED], q
    [body->NED], omega [rad/s FRD], specific force sf [m/s^2 FRD]); see the module docstring.
    Returns False (and samples nothing) if ``t`` is before the last call's time."""
    if si[SI_COUNT] > 0 and t < si[SI_LAST]:
        return False
    si[SI_LAST] = t
    # ---- the GPS delay line: append, drop entries older than the newest at/before t - delay
    cap = hist.shape[0]
    if si[SI_COUNT] == cap:  # full: drop the oldest
        si[SI_HEAD] = (si[SI_HEAD] + 1) % cap
        si[SI_COUNT] -= 1
    w = (si[SI_HEAD] + si[SI_COUNT]) % cap
    hist[w, 0] = t
    for k in range(3):
        hist[w, 1 + k] = pos[k]
        hist[w, 4 + k] = vel[k]
    si[SI_COUNT] += 1
    target = t - si[SI_DELAY]
    while si[SI_COUNT] > 1 and hist[(si[SI_HEAD] + 1) % cap, 0] <= target:
        si[SI_HEAD] = (si[SI_HEAD] + 1) % cap
        si[SI_COUNT] -= 1
    for k in range(4):
        out[k] = 0.0
    if _due(si, 0, t):
        if sp[SP_BIAS_ON] != 0.0:
            for k in range(3):
                sb[k] = sp[SP_GPHI] * sb[k] + sp[SP_GKICK] * rng.standard_normal()
            for k in range(3):
                sb[3 + k] = sp[SP_APHI] * sb[3 + k] + sp[SP_AKICK] * rng.standard_normal()
        w0, w1, w2 = _mean_body_rate(t, q, omega, sb)
        out[SO_GYRO] = w0 + sb[0] + sp[SP_GYRO_SIG] * rng.standard_normal()
        out[SO_GYRO + 1] = w1 + sb[1] + sp[SP_GYRO_SIG] * rng.standard_normal()
        out[SO_GYRO + 2] = w2 + sb[2] + sp[SP_GYRO_SIG] * rng.standard_normal()
        f0, f1, f2 = _mean_specific_force(t, vel, q, sf, sp, sb)
        out[SO_ACC] = f0 + sb[3] + sp[SP_ACC_SIG] * rng.standard_normal()
        out[SO_ACC + 1] = f1 + sb[4] + sp[SP_ACC_SIG] * rng.standard_normal()
        out[SO_ACC + 2] = f2 + sb[5] + sp[SP_ACC_SIG] * rng.standard_normal()
        out[SO_HAS_IMU] = 1.0
    if _due(si, 1, t):
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = dcm_elements(q[0], q[1], q[2], q[3])
        mn0 = sp[SP_MAG_NED]
        mn1 = sp[SP_MAG_NED + 1]
        mn2 = sp[SP_MAG_NED + 2]
        out[SO_MAG] = r00 * mn0 + r10 * mn1 + r20 * mn2 + sp[SP_MAG_SIG] * rng.standard_normal()
        out[SO_MAG + 1] = r01 * mn0 + r11 * mn1 + r21 * mn2 + sp[SP_MAG_SIG] * rng.standard_normal()
        out[SO_MAG + 2] = r02 * mn0 + r12 * mn1 + r22 * mn2 + sp[SP_MAG_SIG] * rng.standard_normal()
        out[SO_HAS_MAG] = 1.0
    if _due(si, 2, t):
        alt = true_altitude_m(sp, pos)
        temp_k = ISA_T0_K - ISA_LAPSE_K_M * alt
        noise = sp[SP_BARO_PA] * rng.standard_normal()
        p = ISA_P0_PA * (1.0 - ISA_LAPSE_K_M * alt / ISA_T0_K) ** ISA_EXPONENT + noise
        rho = ISA_RHO0 * (temp_k / ISA_T0_K) ** (ISA_EXPONENT - 1.0)
        out[SO_BARO_HPA] = p / 100.0
        out[SO_BARO_ALT] = alt - noise / (sp[SP_G] * rho)
        out[SO_BARO_TEMP] = temp_k - 273.15
        out[SO_HAS_BARO] = 1.0
    if _due(si, 3, t):
        h = si[SI_HEAD]
        for k in range(3):
            s = sp[SP_GPS_V] if k == 2 else sp[SP_GPS_H]
            out[SO_GPS_POS + k] = hist[h, 1 + k] + s * rng.standard_normal()
        for k in range(3):
            out[SO_GPS_VEL + k] = hist[h, 4 + k] + sp[SP_GPS_VEL] * rng.standard_normal()
        out[SO_GPS_TM] = hist[h, 0]
        out[SO_GPS_EPH] = sp[SP_GPS_H]
        out[SO_GPS_EPV] = sp[SP_GPS_V]
        out[SO_GPS_SACC] = sp[SP_GPS_VEL]
        out[SO_HAS_GPS] = 1.0
    return True


def history_rows(delay_us: int, fastest_period_us: int = 100) -> int:
    """Rows of the GPS delay line for states passed every >= ``fastest_period_us``."""
    return int(delay_us) // max(1, int(fastest_period_us)) + 4


def new_arrays(cfg, mag_ned_gauss, ecef0, r_ned_to_ecef, delay_us: int, periods_us) -> tuple:
    """(sp, si, sb, hist) of a vehicle config (biases zero: the caller draws the initial ones)."""
    s = cfg.sensors
    sp = np.zeros(NSP)
    sp[SP_GYRO_SIG] = s.gyro_noise_density * math.sqrt(s.imu_rate_hz)
    sp[SP_ACC_SIG] = s.accel_noise_density * math.sqrt(s.imu_rate_hz)
    sp[SP_MAG_SIG] = s.mag_noise_density * math.sqrt(s.mag_rate_hz)
    dt = 1.0 / s.imu_rate_hz
    sp[SP_GPHI] = math.exp(-dt / s.gyro_bias_corr_s)
    sp[SP_APHI] = math.exp(-dt / s.accel_bias_corr_s)
    sp[SP_GKICK] = s.gyro_bias_sigma * math.sqrt(1.0 - sp[SP_GPHI] ** 2)
    sp[SP_AKICK] = s.accel_bias_sigma * math.sqrt(1.0 - sp[SP_APHI] ** 2)
    sp[SP_BARO_PA] = s.baro_noise_pa
    sp[SP_GPS_H] = s.gps_horizontal_sigma_m
    sp[SP_GPS_V] = s.gps_vertical_sigma_m
    sp[SP_GPS_VEL] = s.gps_velocity_sigma_m_s
    sp[SP_G] = cfg.environment.gravity_m_s2
    sp[SP_BIAS_ON] = 1.0 if (s.gyro_bias_sigma > 0.0 or s.accel_bias_sigma > 0.0) else 0.0
    sp[SP_MAG_NED:SP_MAG_NED + 3] = mag_ned_gauss
    sp[SP_ECEF0:SP_ECEF0 + 3] = ecef0
    sp[SP_R:SP_R + 9] = np.asarray(r_ned_to_ecef, dtype=float).reshape(9)
    si = np.zeros(NSI, dtype=np.int64)
    si[SI_PER:SI_PER + 4] = periods_us
    si[SI_DELAY] = delay_us
    hist = np.zeros((history_rows(delay_us), NH))
    sb = np.zeros(NSB)
    sb[SB_T_PREV] = -1.0
    return sp, si, sb, hist
