"""Frames and the one quaternion convention of tiltsil.

* World frame: NED (x north, y east, z down), metres.
* Body frame: FRD (x forward, y right, z down), attached at the centre of gravity.
* Quaternion ``q = [w, x, y, z]`` (Hamilton, scalar first, unit norm) rotates body vectors
  into the world: ``v_ned = R(q) @ v_frd``; this is the PX4/MAVLink convention
  (``HIL_STATE_QUATERNION.attitude_quaternion``, ``ATTITUDE_QUATERNION``).
* Euler angles are the ZYX sequence of the paper's eq. (2): yaw psi, then pitch theta, then
  roll phi; ``R(q) == R_z(psi) R_y(theta) R_x(phi)``. (Eq. (2) as printed has a typo in its
  (1,3) entry: ``s_theta s_psi`` must read ``s_phi s_psi``; tests/test_frames.py shows it.)

Every conversion lives here and is tested round-trip (tests/test_frames.py). Functions are
``numba``-compiled so the simulator's compiled kernels can call the very same code.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def quat_normalize(q):
    """Unit quaternion with non-negative w (q and -q are the same rotation)."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    s = 1.0 / n if q[0] >= 0.0 else -1.0 / n
    return np.array([q[0] * s, q[1] * s, q[2] * s, q[3] * s])


@njit(cache=True)
def quat_multiply(p, q):
    """Hamilton product p (x) q: rotation q first, then p."""
    return np.array(
        [
            p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3],
            p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2],
            p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1],
            p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0],
        ]
    )


@njit(cache=True)
def quat_conjugate(q):
    """Inverse of a unit quaternion."""
    return np.array([q[0], -q[1], -q[2], -q[3]])


@njit(cache=True, inline="always")
def dcm_elements(w, x, y, z):
    """The nine entries (r00, r01, r02, r10, ..., r22) of R(q), row by row, as scalars: the one
    formula behind :func:`quat_to_dcm`, for compiled kernels that must not allocate."""
    return (
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - w * z),
        2.0 * (x * z + w * y),
        2.0 * (x * y + w * z),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - w * x),
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        1.0 - 2.0 * (x * x + y * y),
    )


@njit(cache=True)
def quat_to_dcm(q):
    """Rotation matrix R (body FRD -> world NED) of a unit quaternion, the paper's ^I R_B."""
    e = dcm_elements(q[0], q[1], q[2], q[3])
    r = np.empty((3, 3))
    r[0, 0], r[0, 1], r[0, 2] = e[0], e[1], e[2]
    r[1, 0], r[1, 1], r[1, 2] = e[3], e[4], e[5]
    r[2, 0], r[2, 1], r[2, 2] = e[6], e[7], e[8]
    return r


@njit(cache=True)
def dcm_to_quat(r):
    """Unit quaternion (w >= 0) of a rotation matrix (Shepperd's method, robust everywhere)."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    q = np.empty(4)
    if tr > max(r[0, 0], r[1, 1], r[2, 2]):
        s = 2.0 * math.sqrt(1.0 + tr)
        q[0] = 0.25 * s
        q[1] = (r[2, 1] - r[1, 2]) / s
        q[2] = (r[0, 2] - r[2, 0]) / s
        q[3] = (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] >= r[1, 1] and r[0, 0] >= r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q[0] = (r[2, 1] - r[1, 2]) / s
        q[1] = 0.25 * s
        q[2] = (r[0, 1] + r[1, 0]) / s
        q[3] = (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] >= r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q[0] = (r[0, 2] - r[2, 0]) / s
        q[1] = (r[0, 1] + r[1, 0]) / s
        q[2] = 0.25 * s
        q[3] = (r[1, 2] + r[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q[0] = (r[1, 0] - r[0, 1]) / s
        q[1] = (r[0, 2] + r[2, 0]) / s
        q[2] = (r[1, 2] + r[2, 1]) / s
        q[3] = 0.25 * s
    return quat_normalize(q)


@njit(cache=True)
def euler_to_quat(roll, pitch, yaw):
    """Quaternion of ZYX Euler angles [rad] (eq. (2)): R = R_z(yaw) R_y(pitch) R_x(roll)."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    q = np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )
    return quat_normalize(q)


@njit(cache=True)
def quat_to_euler(q):
    """ZYX Euler angles (roll, pitch, yaw) [rad] of a unit quaternion; pitch in [-pi/2, pi/2]."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    sp = 2.0 * (w * y - z * x)
    sp = min(1.0, max(-1.0, sp))
    pitch = math.asin(sp)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


@njit(cache=True)
def rotate_body_to_world(q, v):
    """v_ned = R(q) v_frd."""
    return quat_to_dcm(q) @ v


@njit(cache=True)
def rotate_world_to_body(q, v):
    """v_frd = R(q)^T v_ned."""
    return quat_to_dcm(q).T @ v


@njit(cache=True, inline="always")
def quat_derivative_elements(q0, q1, q2, q3, w0, w1, w2):
    """dq/dt = 0.5 q (x) [0, omega] as four scalars (omega: body rates [rad/s], FRD); the one
    formula behind :func:`quat_derivative`, for kernels that must not allocate."""
    return (
        0.5 * (-q1 * w0 - q2 * w1 - q3 * w2),
        0.5 * (q0 * w0 + q2 * w2 - q3 * w1),
        0.5 * (q0 * w1 - q1 * w2 + q3 * w0),
        0.5 * (q0 * w2 + q1 * w1 - q2 * w0),
    )


@njit(cache=True)
def quat_derivative(q, omega_body):
    """dq/dt for body rates omega [rad/s] in FRD: 0.5 q (x) [0, omega]."""
    d = quat_derivative_elements(q[0], q[1], q[2], q[3], omega_body[0], omega_body[1], omega_body[2])
    return np.array([d[0], d[1], d[2], d[3]])


@njit(cache=True)
def quat_error_vector(q, q_des):
    """Attitude error as a rotation vector [rad] in the body frame: the rotation that takes q to
    q_des, i.e. q_err = q^* (x) q_des, returned as 2 * sign(w) * vec(q_err) (shortest way)."""
    qe = quat_multiply(quat_conjugate(q), q_des)
    s = 2.0 if qe[0] >= 0.0 else -2.0
    return np.array([s * qe[1], s * qe[2], s * qe[3]])


@njit(cache=True)
def quat_angle(q1, q2):
    """Angle [rad] of the rotation between two attitudes, in [0, pi]."""
    d = abs(q1[0] * q2[0] + q1[1] * q2[1] + q1[2] * q2[2] + q1[3] * q2[3])
    return 2.0 * math.acos(min(1.0, d))


def weight_in_body(roll: float, pitch: float, mass: float, g: float) -> np.ndarray:
    """W_B of eq. (12) [N]: the weight m g e_z(NED) resolved in FRD; independent of yaw."""
    return mass * g * np.array([-math.sin(pitch), math.cos(pitch) * math.sin(roll), math.cos(pitch) * math.cos(roll)])


#: the NED world frame as seen from an ENU frame at the same origin (Foxglove's z-up ``map``):
#: x_ned = y_enu (north), y_ned = x_enu (east), z_ned = -z_enu; a half turn about (1, 1, 0)/sqrt(2).
#: ``v_enu = R(NED_IN_ENU_QUAT_WXYZ) @ v_ned``.
NED_IN_ENU_QUAT_WXYZ = (0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0)
