"""The error-state EKF (compiled kernels on arrays; :mod:`autopilot.ekf_setup` makes the arrays).

Nominal state ``xn`` (17): attitude quaternion q [w,x,y,z] body FRD -> NED (tiltsil.frames),
velocity v and position p [m/s, m, NED], gyro bias b_g [rad/s, FRD], accelerometer bias b_a
[m/s^2, FRD], baro offset b [m]. Error state (16): dtheta (body-frame rotation error, q_true = q (x) Exp(dtheta)),
dv, dp, db_g, db_a, db; ``P`` (16, 16) its covariance. No Euler angle is used anywhere: the
filter is the same at 90 deg pitch, inverted or at any yaw.

Propagation from each IMU sample (gyro omega_m, specific force f_m, interval dt)::

    omega = omega_m - b_g,  q1 = q (x) Exp(omega dt),  a = f_m - b_a    (omega_m, f_m: the mean
    a_N = R_mid a + g e_D        body rate and specific force over the interval; R_mid mid-interval)
    p += v dt + a_N dt^2 / 2,  v += a_N dt,  q = q1,  R = R_mid
    Phi = I + F dt with  dtheta' = -[omega]x dtheta - db_g,  dv' = -R [a]x dtheta - R db_a,
                         dp' = dv,  biases: random walks
    P = Phi P Phi^T + Q,  Q = diag(N_g dt, N_a dt, 0, N_bg dt, N_ba dt)

Updates are sequential scalar fusions (as PX4's EKF2): innovation nu, variance S = H P H^T + r,
test ratio ``nu^2 / (gate^2 S)`` (EKF2's ``*_test_ratio``; ``gate`` in standard deviations,
``EKF2_*_GATE``); a ratio > 1 rejects the measurement and counts it. Accepted: K = P H^T / S,
the error is injected into the nominal state (q (x) Exp(dtheta), additive elsewhere) and
P -= K (H P) (symmetrised).

* GPS position (N, E together, then D) and velocity (N, E, D), noise = the receiver's reported
  accuracy (eph, epv, sacc) floored by ``EKF2_GPS_P_NOISE``/``EKF2_GPS_V_NOISE``, compared
  with the estimate ``EKF2_GPS_DELAY`` in the past (a ring of past p, v shifted by every
  later correction). A position rejected for longer than ``gps_reset_s`` (7 s, EKF2's reset
  timeout) resets the position to GPS, a velocity rejected for ``gps_vel_reset_s`` (1 s) the
  velocity (each counted as a reset).
* Barometer: pressure altitude = b - p_D, with the baro offset b a 16th (random-walk) state
  (EKF2 estimates a baro bias too), started at the first sample with p_D's error.
* Magnetometer heading (EKF2's heading fusion, ``EKF2_MAG_TYPE`` 1, without Euler angles): the
  measured field rotated into NED by the estimate; its horizontal angle to the reference field
  (WMM, declination included) is the innovation. With phi = R dtheta the world-frame error,
  nu = phi_D - m_D (m_N phi_N + m_E phi_E) / |m_h|^2 (the field's inclination couples tilt
  errors into the measured heading; the exact Jacobian keeps that consistent).

Alignment: while ``MODE_ALIGN``, accelerometer and magnetometer samples are averaged and the
attitude is the TRIAD of the mean specific force (down) and mean field; it ends after
``align_us``, or earlier when the vehicle starts moving (|f| not within ``EP_STILL_ACC`` of g or
|omega| > ``EP_STILL_GYRO``: 0.5 m/s^2 and 0.2 rad/s plus 6 sigma of the sensor noise) with the
still samples it has (a flight that takes off at once aligns on its first samples). Then the
filter runs (``MODE_RUN``): the first GPS fix then sets position and velocity, the first baro
sample the baro offset. ``ES_READY`` becomes 1 once aligned, position set, and the attitude
and horizontal position standard deviations are below ``EP_READY_ATT``/``EP_READY_POS``
(PX4's pre-arm "EKF not ready").
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from tiltsil.frames import dcm_elements, dcm_to_quat, quat_normalize, quat_to_dcm
from tiltsil.vehicle_model.sensor_sampling import (SO_ACC, SO_BARO_ALT, SO_GPS_EPH, SO_GPS_EPV, SO_GPS_POS, SO_GPS_SACC, SO_GPS_VEL,
                                                   SO_GYRO, SO_HAS_BARO, SO_HAS_GPS, SO_HAS_IMU, SO_HAS_MAG, SO_MAG)

# ---- nominal state
X_Q, X_V, X_P, X_BG, X_BA, X_BB = 0, 4, 7, 10, 13, 16
NXN = 17
# ---- error state
E_TH, E_V, E_P, E_BG, E_BA, E_BB = 0, 3, 6, 9, 12, 15
NE = 16
# ---- parameters ep
(EP_GYRO_PSD, EP_ACC_PSD, EP_GBIAS_PSD, EP_ABIAS_PSD, EP_G, EP_MAG_HDG_SIG, EP_BARO_SIG, EP_GPS_P_MIN, EP_GPS_V_MIN, EP_GATE_GPS_P,
 EP_GATE_GPS_V, EP_GATE_BARO, EP_GATE_MAG, EP_GPS_DELAY_US, EP_ALIGN_US, EP_INIT_TILT, EP_INIT_YAW, EP_INIT_V, EP_INIT_BG, EP_INIT_BA,
 EP_READY_ATT, EP_READY_POS, EP_GPS_RESET_US, EP_BBIAS_PSD, EP_STILL_ACC, EP_STILL_GYRO, EP_GPS_VEL_RESET_US) = range(27)
EP_MAG_NED = 27  # (3) reference field [gauss, NED]
NEP = 30
# ---- status es
MODE_ALIGN, MODE_RUN = 0.0, 1.0
(ES_MODE, ES_POS_INIT, ES_BARO_INIT, ES_READY, ES_T_IMU, ES_T_ALIGN0, ES_N_ACC, ES_N_MAG, ES_BARO_OFS, ES_HEAD, ES_COUNT,
 ES_T_GPS_OK) = range(12)
ES_ACC_SUM = 12  # (3)
ES_MAG_SUM = 15  # (3)
ES_OMEGA = 18  # (3) the latest bias-corrected body rate [rad/s, FRD]
ES_INN_GPS_P = 21  # (3) innovations [m]
ES_INN_GPS_V = 24  # (3) [m/s]
ES_INN_BARO = 27  # [m]
ES_INN_MAG = 28  # heading [rad]
ES_TR_GPS_P = 29  # (3) test ratios
ES_TR_GPS_V = 32  # (3)
ES_TR_BARO = 35
ES_TR_MAG = 36
# counters
(ES_N_GPS, ES_N_BARO, ES_N_MAG_FUSED, ES_REJ_GPS_P, ES_REJ_GPS_V, ES_REJ_BARO, ES_REJ_MAG, ES_N_GPS_RESET) = range(37, 45)
ES_PREV_GYRO = 45  # (3) the previous IMU sample (trapezoidal propagation)
ES_PREV_ACC = 48  # (3)
ES_T_GPS_V_OK = 51  # last time GPS velocity passed its gate [us]
NES = 52
# ---- history rows: t [us], p (3), v (3)
NEH = 7


@njit(cache=True)
def _exp_quat(r0, r1, r2):
    """Quaternion of the rotation vector (r0, r1, r2) [rad]."""
    a = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    q = np.empty(4)
    if a < 1e-12:
        q[0] = 1.0
        q[1] = 0.5 * r0
        q[2] = 0.5 * r1
        q[3] = 0.5 * r2
        return q
    s = math.sin(0.5 * a) / a
    q[0] = math.cos(0.5 * a)
    q[1] = r0 * s
    q[2] = r1 * s
    q[3] = r2 * s
    return q


@njit(cache=True)
def triad(f_body, m_body, m_ned):
    """Attitude quaternion (body->NED) from a specific force at rest (points up: down = -f)
    and a magnetic field, both measured in the body frame, and the field in NED."""
    t1 = -f_body / math.sqrt(f_body @ f_body)
    t2 = np.cross(t1, m_body)
    t2 = t2 / math.sqrt(t2 @ t2)
    t3 = np.cross(t1, t2)
    s1 = np.array([0.0, 0.0, 1.0])
    s2 = np.cross(s1, m_ned)
    s2 = s2 / math.sqrt(s2 @ s2)
    s3 = np.cross(s1, s2)
    R = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            R[i, j] = s1[i] * t1[j] + s2[i] * t2[j] + s3[i] * t3[j]
    return dcm_to_quat(R)


@njit(cache=True)
def _rotate_quat(p0, p1, p2, p3, r0, r1, r2):
    """normalize(p (x) Exp(r)) as scalars: the quaternion p (w, x, y, z) turned by the rotation
    vector r [rad] (``_exp_quat``, ``quat_multiply``, ``quat_normalize`` term by term, w >= 0)."""
    ang = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    if ang < 1e-12:
        e0 = 1.0
        e1 = 0.5 * r0
        e2 = 0.5 * r1
        e3 = 0.5 * r2
    else:
        sa = math.sin(0.5 * ang) / ang
        e0 = math.cos(0.5 * ang)
        e1 = r0 * sa
        e2 = r1 * sa
        e3 = r2 * sa
    m0 = p0 * e0 - p1 * e1 - p2 * e2 - p3 * e3
    m1 = p0 * e1 + p1 * e0 + p2 * e3 - p3 * e2
    m2 = p0 * e2 - p1 * e3 + p2 * e0 + p3 * e1
    m3 = p0 * e3 + p1 * e2 - p2 * e1 + p3 * e0
    nq = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2 + m3 * m3)
    sq = 1.0 / nq if m0 >= 0.0 else -1.0 / nq
    return m0 * sq, m1 * sq, m2 * sq, m3 * sq


@njit(cache=True)
def _inject(xn, eh, es, dx):
    """Add the error ``dx`` (NE) to the nominal state (and the p, v history): q (x) Exp(dtheta),
    renormalised (:func:`_exp_quat`, ``quat_multiply``, ``quat_normalize`` term by term), the
    rest additively."""
    xn[X_Q], xn[X_Q + 1], xn[X_Q + 2], xn[X_Q + 3] = _rotate_quat(xn[X_Q], xn[X_Q + 1], xn[X_Q + 2], xn[X_Q + 3], dx[0], dx[1], dx[2])
    for k in range(3):
        xn[X_V + k] += dx[E_V + k]
        xn[X_P + k] += dx[E_P + k]
        xn[X_BG + k] += dx[E_BG + k]
        xn[X_BA + k] += dx[E_BA + k]
    xn[X_BB] += dx[E_BB]
    cap = eh.shape[0]
    h = int(es[ES_HEAD])
    for i in range(int(es[ES_COUNT])):
        r = (h + i) % cap
        for k in range(3):
            eh[r, 1 + k] += dx[E_P + k]
            eh[r, 4 + k] += dx[E_V + k]


@njit(cache=True)
def innovation_variance(P, H, r):
    """H P H^T + r for a row ``H`` (NE)."""
    s = r
    for i in range(NE):
        if H[i] != 0.0:
            for j in range(NE):
                s += H[i] * P[i, j] * H[j]
    return s


@njit(cache=True)
def fuse_scalar(xn, P, eh, es, H, innov, r):
    """Kalman update with one scalar measurement (row ``H``, innovation, noise variance ``r``)."""
    w = np.empty((3, NE))  # P H^T, the gain K and the correction K innov: one allocation
    PHt = w[0]
    K = w[1]
    dx = w[2]
    for i in range(NE):
        acc = 0.0
        for j in range(NE):
            if H[j] != 0.0:
                acc += P[i, j] * H[j]
        PHt[i] = acc
    S = r
    for j in range(NE):
        S += H[j] * PHt[j]
    for i in range(NE):
        K[i] = PHt[i] / S
        dx[i] = K[i] * innov
    for i in range(NE):
        for j in range(NE):
            P[i, j] -= K[i] * PHt[j]
    for i in range(NE):
        for j in range(i + 1, NE):
            m = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = m
            P[j, i] = m
        if P[i, i] < 1e-15:
            P[i, i] = 1e-15
    _inject(xn, eh, es, dx)


@njit(cache=True)
def _mid(q0, q1):
    m = np.empty(4)
    for k in range(4):
        m[k] = q0[k] + q1[k]
    return quat_normalize(m)


@njit(cache=True)
def predict(xn, P, es, ep, gyro, acc, dt):
    """Propagate the nominal state and the covariance over ``dt`` [s] to this IMU sample, whose
    gyro and accelerometer values are the body rate and specific force over the interval (as
    the sensor model gives them: delta-angle/delta-velocity semantics): q (x) Exp(omega dt), the
    specific force rotated by the mid-interval attitude.

    The arithmetic is that of the dense form ``A = Phi P`` then ``P = A Phi^T`` (upper
    triangle, mirrored) with the zero entries of Phi skipped, written out on Phi's block
    structure: the same non-zero terms summed in the same order from 0.0, so the same numbers
    (a structural entry of Phi that happens to be 0.0 adds a 0.0 term, which changes no finite
    sum), without the two 16x16 temporaries and their 2 x 16^3 loop. Rows of Phi below the
    position block are identity rows: their rows of ``A`` are P's own, and the bias block of P
    is only ``0.0 +``-copied."""
    w0 = gyro[0] - xn[X_BG]
    w1 = gyro[1] - xn[X_BG + 1]
    w2 = gyro[2] - xn[X_BG + 2]
    a = np.empty(3)
    for k in range(3):
        a[k] = acc[k] - xn[X_BA + k]
    # q1 = normalize(q0 (x) Exp(w dt))  (tiltsil.frames.quat_multiply / quat_normalize, _exp_quat)
    p0 = xn[X_Q]
    p1 = xn[X_Q + 1]
    p2 = xn[X_Q + 2]
    p3 = xn[X_Q + 3]
    q0, q1, q2, q3 = _rotate_quat(p0, p1, p2, p3, w0 * dt, w1 * dt, w2 * dt)
    # mid-interval attitude (_mid)
    m0 = p0 + q0
    m1 = p1 + q1
    m2 = p2 + q2
    m3 = p3 + q3
    nq = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2 + m3 * m3)
    sq = 1.0 / nq if m0 >= 0.0 else -1.0 / nq
    R = np.empty((3, 3))
    e = dcm_elements(m0 * sq, m1 * sq, m2 * sq, m3 * sq)
    R[0, 0], R[0, 1], R[0, 2] = e[0], e[1], e[2]
    R[1, 0], R[1, 1], R[1, 2] = e[3], e[4], e[5]
    R[2, 0], R[2, 1], R[2, 2] = e[6], e[7], e[8]
    an = R @ a
    an[2] += ep[EP_G]
    for k in range(3):
        xn[X_P + k] += xn[X_V + k] * dt + 0.5 * an[k] * dt * dt
        xn[X_V + k] += an[k] * dt
    xn[X_Q] = q0
    xn[X_Q + 1] = q1
    xn[X_Q + 2] = q2
    xn[X_Q + 3] = q3
    # ---- Phi = I + F dt (dtheta: -[w]x dtheta dt - db_g dt; dv: -R [a]x dtheta dt - R db_a dt; dp: dv dt)
    f01 = w2 * dt
    f02 = -w1 * dt
    f10 = -w2 * dt
    f12 = w0 * dt
    f20 = w1 * dt
    f21 = -w0 * dt
    ndt = -dt
    # (R [a]x)[i, :] and -R dt, row by row: V[i, 0:3] the dtheta columns, V[i, 3:6] the db_a ones
    V = np.empty((3, 6))
    for i in range(3):
        c0 = R[i, 1] * a[2] - R[i, 2] * a[1]
        c1 = R[i, 2] * a[0] - R[i, 0] * a[2]
        c2 = R[i, 0] * a[1] - R[i, 1] * a[0]
        V[i, 0] = -c0 * dt
        V[i, 1] = -c1 * dt
        V[i, 2] = -c2 * dt
        for j in range(3):
            V[i, 3 + j] = -R[i, j] * dt
    # ---- A = Phi P, rows 0..8 (rows 9..15 of Phi are identity rows: A's are P's)
    A = np.empty((9, NE))
    for j in range(NE):
        A[0, j] = 0.0 + P[0, j] + f01 * P[1, j] + f02 * P[2, j] + ndt * P[9, j]
        A[1, j] = 0.0 + f10 * P[0, j] + P[1, j] + f12 * P[2, j] + ndt * P[10, j]
        A[2, j] = 0.0 + f20 * P[0, j] + f21 * P[1, j] + P[2, j] + ndt * P[11, j]
        for i in range(3):
            A[3 + i, j] = (0.0 + V[i, 0] * P[0, j] + V[i, 1] * P[1, j] + V[i, 2] * P[2, j] + P[3 + i, j] + V[i, 3] * P[12, j]
                           + V[i, 4] * P[13, j] + V[i, 5] * P[14, j])
            A[6 + i, j] = 0.0 + dt * P[3 + i, j] + P[6 + i, j]
    # ---- P = A Phi^T, upper triangle mirrored; row i of A for i >= 9 is row i of P
    for i in range(9):
        for j in range(i, NE):
            if j == 0:
                v = 0.0 + A[i, 0] + A[i, 1] * f01 + A[i, 2] * f02 + A[i, 9] * ndt
            elif j == 1:
                v = 0.0 + A[i, 0] * f10 + A[i, 1] + A[i, 2] * f12 + A[i, 10] * ndt
            elif j == 2:
                v = 0.0 + A[i, 0] * f20 + A[i, 1] * f21 + A[i, 2] + A[i, 11] * ndt
            elif j < 6:
                r = j - 3
                v = (0.0 + A[i, 0] * V[r, 0] + A[i, 1] * V[r, 1] + A[i, 2] * V[r, 2] + A[i, j] + A[i, 12] * V[r, 3] + A[i, 13] * V[r, 4]
                     + A[i, 14] * V[r, 5])
            elif j < 9:
                v = 0.0 + A[i, j - 3] * dt + A[i, j]
            else:
                v = 0.0 + A[i, j]
            P[i, j] = v
            P[j, i] = v
    for i in range(9, NE):
        for j in range(i, NE):
            v = 0.0 + P[i, j]
            P[i, j] = v
            P[j, i] = v
    for k in range(3):
        P[E_TH + k, E_TH + k] += ep[EP_GYRO_PSD] * dt
        P[E_V + k, E_V + k] += ep[EP_ACC_PSD] * dt
        P[E_BG + k, E_BG + k] += ep[EP_GBIAS_PSD] * dt
        P[E_BA + k, E_BA + k] += ep[EP_ABIAS_PSD] * dt
    P[E_BB, E_BB] += ep[EP_BBIAS_PSD] * dt


@njit(cache=True)
def _push_history(eh, es, t, xn):
    cap = eh.shape[0]
    if es[ES_COUNT] == cap:
        es[ES_HEAD] = (es[ES_HEAD] + 1) % cap
        es[ES_COUNT] -= 1
    r = int((es[ES_HEAD] + es[ES_COUNT]) % cap)
    eh[r, 0] = t
    for k in range(3):
        eh[r, 1 + k] = xn[X_P + k]
        eh[r, 4 + k] = xn[X_V + k]
    es[ES_COUNT] += 1


@njit(cache=True)
def _delayed_row(eh, es, tm):
    """History row of the newest estimate at or before ``tm`` (the oldest if none)."""
    cap = eh.shape[0]
    h = int(es[ES_HEAD])
    best = h
    for i in range(int(es[ES_COUNT])):
        r = (h + i) % cap
        if eh[r, 0] <= tm:
            best = r
        else:
            break
    return best


@njit(cache=True)
def _init_cov(P, ep):
    for i in range(NE):
        for j in range(NE):
            P[i, j] = 0.0
    for k in range(2):
        P[k, k] = ep[EP_INIT_TILT] ** 2
    P[2, 2] = ep[EP_INIT_YAW] ** 2
    for k in range(3):
        P[E_V + k, E_V + k] = ep[EP_INIT_V] ** 2
        P[E_P + k, E_P + k] = 100.0  # until the first GPS fix sets it
        P[E_BG + k, E_BG + k] = ep[EP_INIT_BG] ** 2
        P[E_BA + k, E_BA + k] = ep[EP_INIT_BA] ** 2


@njit(cache=True)
def _align_sample(xn, es, ep, so_acc, so_gyro, so_mag, has_imu, has_mag, t):
    """Average a still vehicle's specific force and field; True when the vehicle starts moving
    after some still samples (the alignment then ends with what it has)."""
    g = ep[EP_G]
    if has_imu:
        fa = math.sqrt(so_acc @ so_acc)
        wa = math.sqrt(so_gyro @ so_gyro)
        if abs(fa - g) > ep[EP_STILL_ACC] or wa > ep[EP_STILL_GYRO]:  # moving
            if es[ES_N_ACC] > 0.0 and es[ES_N_MAG] > 0.0:
                return True
        if es[ES_N_ACC] == 0.0:
            es[ES_T_ALIGN0] = t
        es[ES_N_ACC] += 1.0
        for k in range(3):
            es[ES_ACC_SUM + k] += so_acc[k]
            es[ES_OMEGA + k] = so_gyro[k]
    if has_mag and es[ES_N_ACC] > 0.0:
        es[ES_N_MAG] += 1.0
        for k in range(3):
            es[ES_MAG_SUM + k] += so_mag[k]
    if es[ES_N_ACC] > 0.0 and es[ES_N_MAG] > 0.0:
        q = triad(es[ES_ACC_SUM:ES_ACC_SUM + 3] / es[ES_N_ACC], es[ES_MAG_SUM:ES_MAG_SUM + 3] / es[ES_N_MAG], ep[EP_MAG_NED:EP_MAG_NED + 3])
        for k in range(4):
            xn[X_Q + k] = q[k]
    return False


@njit(cache=True)
def _fuse_gps(xn, P, eh, es, ep, pos, vel, eph, epv, sacc, t):
    tm = t - ep[EP_GPS_DELAY_US]
    H = np.zeros(NE)
    if es[ES_POS_INIT] == 0.0:  # first fix: position and velocity from GPS
        for k in range(3):
            xn[X_V + k] = vel[k]
            xn[X_P + k] = pos[k] + vel[k] * ep[EP_GPS_DELAY_US] * 1e-6
            for j in range(NE):
                P[E_P + k, j] = 0.0
                P[j, E_P + k] = 0.0
                P[E_V + k, j] = 0.0
                P[j, E_V + k] = 0.0
        sh = max(eph, ep[EP_GPS_P_MIN])
        sv = max(epv, ep[EP_GPS_P_MIN])
        ss = max(sacc, ep[EP_GPS_V_MIN])
        P[E_P, E_P] = sh * sh
        P[E_P + 1, E_P + 1] = sh * sh
        P[E_P + 2, E_P + 2] = sv * sv
        for k in range(3):
            P[E_V + k, E_V + k] = max(ss * ss, ep[EP_INIT_V] ** 2)
        es[ES_HEAD] = 0.0
        es[ES_COUNT] = 0.0
        _push_history(eh, es, t, xn)
        es[ES_POS_INIT] = 1.0
        es[ES_T_GPS_OK] = t
        es[ES_T_GPS_V_OK] = t
        return
    row = _delayed_row(eh, es, tm)
    # ---- velocity N, E, D (checked together, then fused one by one)
    sv2 = max(sacc, ep[EP_GPS_V_MIN]) ** 2
    gate = ep[EP_GATE_GPS_V]
    ok = True
    for k in range(3):
        H[:] = 0.0
        H[E_V + k] = 1.0
        nu = vel[k] - eh[row, 4 + k]
        tr = nu * nu / (gate * gate * innovation_variance(P, H, sv2))
        es[ES_INN_GPS_V + k] = nu
        es[ES_TR_GPS_V + k] = tr
        if tr > 1.0:
            ok = False
    if ok:
        for k in range(3):
            H[:] = 0.0
            H[E_V + k] = 1.0
            fuse_scalar(xn, P, eh, es, H, vel[k] - eh[row, 4 + k], sv2)
        es[ES_T_GPS_V_OK] = t
    else:
        es[ES_REJ_GPS_V] += 1.0
        if t - es[ES_T_GPS_V_OK] > ep[EP_GPS_VEL_RESET_US]:  # rejected for too long: velocity from GPS
            for k in range(3):
                dv = vel[k] - eh[row, 4 + k]
                xn[X_V + k] += dv
                for r in range(int(es[ES_COUNT])):
                    eh[(int(es[ES_HEAD]) + r) % eh.shape[0], 4 + k] += dv
                for j in range(NE):
                    P[E_V + k, j] = 0.0
                    P[j, E_V + k] = 0.0
                P[E_V + k, E_V + k] = sv2
            es[ES_T_GPS_V_OK] = t
            es[ES_N_GPS_RESET] += 1.0
    # ---- position: N and E together, D on its own
    gate = ep[EP_GATE_GPS_P]
    hor_ok = True
    for k in range(3):
        r = max(epv if k == 2 else eph, ep[EP_GPS_P_MIN]) ** 2
        H[:] = 0.0
        H[E_P + k] = 1.0
        nu = pos[k] - eh[row, 1 + k]
        tr = nu * nu / (gate * gate * innovation_variance(P, H, r))
        es[ES_INN_GPS_P + k] = nu
        es[ES_TR_GPS_P + k] = tr
        if k < 2 and tr > 1.0:
            hor_ok = False
    ver_ok = es[ES_TR_GPS_P + 2] <= 1.0
    for k in range(3):
        if (hor_ok if k < 2 else ver_ok):
            r = max(epv if k == 2 else eph, ep[EP_GPS_P_MIN]) ** 2
            H[:] = 0.0
            H[E_P + k] = 1.0
            fuse_scalar(xn, P, eh, es, H, pos[k] - eh[row, 1 + k], r)
    if hor_ok and ver_ok:
        es[ES_T_GPS_OK] = t
    else:
        es[ES_REJ_GPS_P] += 1.0
        if t - es[ES_T_GPS_OK] > ep[EP_GPS_RESET_US]:  # rejected for too long: reset to GPS
            es[ES_POS_INIT] = 0.0
            es[ES_N_GPS_RESET] += 1.0
            _fuse_gps(xn, P, eh, es, ep, pos, vel, eph, epv, sacc, t)
            return
    es[ES_N_GPS] += 1.0


@njit(cache=True)
def _fuse_mag_heading(xn, P, eh, es, ep, mag):
    q = xn[X_Q:X_Q + 4]
    R = quat_to_dcm(q)
    mn = R @ mag
    rx = ep[EP_MAG_NED]
    ry = ep[EP_MAG_NED + 1]
    href = math.sqrt(rx * rx + ry * ry)
    hmeas = math.sqrt(mn[0] * mn[0] + mn[1] * mn[1])
    if href < 1e-6 or hmeas < 0.2 * href:  # no usable horizontal field
        return
    nu = math.atan2(mn[0] * ry - mn[1] * rx, mn[0] * rx + mn[1] * ry)
    # nu = phi_D - m_D (m_N phi_N + m_E phi_E) / |m_h|^2 with phi = R dtheta (world-frame error)
    h2 = href * href
    hw0 = -ep[EP_MAG_NED + 2] * rx / h2
    hw1 = -ep[EP_MAG_NED + 2] * ry / h2
    H = np.zeros(NE)
    for k in range(3):
        H[E_TH + k] = hw0 * R[0, k] + hw1 * R[1, k] + R[2, k]
    r = ep[EP_MAG_HDG_SIG] ** 2
    gate = ep[EP_GATE_MAG]
    tr = nu * nu / (gate * gate * innovation_variance(P, H, r))
    es[ES_INN_MAG] = nu
    es[ES_TR_MAG] = tr
    if tr > 1.0:
        es[ES_REJ_MAG] += 1.0
        return
    fuse_scalar(xn, P, eh, es, H, nu, r)
    es[ES_N_MAG_FUSED] += 1.0


@njit(cache=True)
def _update_ready(P, es, ep):
    if es[ES_MODE] != MODE_RUN or es[ES_POS_INIT] == 0.0 or es[ES_BARO_INIT] == 0.0:
        es[ES_READY] = 0.0
        return
    att = max(P[0, 0], P[1, 1], P[2, 2])
    pos = max(P[E_P, E_P], P[E_P + 1, E_P + 1])
    es[ES_READY] = 1.0 if att <= ep[EP_READY_ATT] ** 2 and pos <= ep[EP_READY_POS] ** 2 else 0.0


@njit(cache=True)
def ekf_step(xn, P, es, ep, eh, t, has_imu, acc, gyro, has_mag, mag, has_baro, baro_alt, has_gps, gps_pos, gps_vel, eph, epv, sacc):
    """Feed the samples of one instant ``t`` [us] (IMU first, then mag, baro, GPS): alignment
    while ``MODE_ALIGN``, else propagation and updates (see the module docstring)."""
    if es[ES_MODE] == MODE_ALIGN:
        moved = _align_sample(xn, es, ep, acc, gyro, mag, has_imu, has_mag, t)
        if es[ES_N_MAG] > 0.0 and (moved or t - es[ES_T_ALIGN0] >= ep[EP_ALIGN_US]):
            es[ES_MODE] = MODE_RUN
            es[ES_T_IMU] = t
            for k in range(3):
                es[ES_PREV_GYRO + k] = gyro[k]
                es[ES_PREV_ACC + k] = acc[k]
            for k in range(3):
                xn[X_V + k] = 0.0
            _init_cov(P, ep)
            es[ES_HEAD] = 0.0
            es[ES_COUNT] = 0.0
            _push_history(eh, es, t, xn)
        else:
            return
    elif has_imu:
        dt = (t - es[ES_T_IMU]) * 1e-6
        if dt > 0.0:
            predict(xn, P, es, ep, gyro, acc, dt)
            for k in range(3):
                es[ES_OMEGA + k] = gyro[k] - xn[X_BG + k]
                es[ES_PREV_GYRO + k] = gyro[k]
                es[ES_PREV_ACC + k] = acc[k]
            es[ES_T_IMU] = t
            _push_history(eh, es, t, xn)
    if has_mag:
        _fuse_mag_heading(xn, P, eh, es, ep, mag)
    if has_baro and es[ES_POS_INIT] != 0.0:
        if es[ES_BARO_INIT] == 0.0:  # offset b = alt + p_D: its error is p_D's (copy its row)
            xn[X_BB] = baro_alt + xn[X_P + 2]
            for j in range(NE):
                P[E_BB, j] = P[E_P + 2, j]
                P[j, E_BB] = P[j, E_P + 2]
            P[E_BB, E_BB] = P[E_P + 2, E_P + 2] + ep[EP_BARO_SIG] ** 2
            es[ES_BARO_INIT] = 1.0
        else:  # baro_alt = b - p_D + noise
            H = np.zeros(NE)
            H[E_P + 2] = -1.0
            H[E_BB] = 1.0
            r = ep[EP_BARO_SIG] ** 2
            nu = baro_alt - (xn[X_BB] - xn[X_P + 2])
            tr = nu * nu / (ep[EP_GATE_BARO] ** 2 * innovation_variance(P, H, r))
            es[ES_INN_BARO] = nu
            es[ES_TR_BARO] = tr
            if tr > 1.0:
                es[ES_REJ_BARO] += 1.0
            else:
                fuse_scalar(xn, P, eh, es, H, nu, r)
                es[ES_N_BARO] += 1.0
    if has_gps:
        _fuse_gps(xn, P, eh, es, ep, gps_pos, gps_vel, eph, epv, sacc, t)
    _update_ready(P, es, ep)


@njit(cache=True)
def ekf_step_so(xn, P, es, ep, eh, t, so):
    """:func:`ekf_step` on one sensor kernel output row (``vehicle_model.sensor_sampling.SO_*``)."""
    ekf_step(xn, P, es, ep, eh, t, so[SO_HAS_IMU] != 0.0, so[SO_ACC:SO_ACC + 3], so[SO_GYRO:SO_GYRO + 3], so[SO_HAS_MAG] != 0.0,
             so[SO_MAG:SO_MAG + 3], so[SO_HAS_BARO] != 0.0, so[SO_BARO_ALT], so[SO_HAS_GPS] != 0.0, so[SO_GPS_POS:SO_GPS_POS + 3],
             so[SO_GPS_VEL:SO_GPS_VEL + 3], so[SO_GPS_EPH], so[SO_GPS_EPV], so[SO_GPS_SACC])
