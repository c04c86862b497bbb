"""Frames: the one quaternion convention, tested round-trip and against eq. (2)."""

import math

import numpy as np
import pytest

from tiltsil import frames


def paper_eq2(roll, pitch, yaw):
    """^I R_B of eq. (2), with its (1,3) entry corrected: the paper prints s_theta s_psi +
    c_phi c_psi s_theta, but R_z R_y R_x has s_phi s_psi + c_phi c_psi s_theta there (at phi = 0,
    psi = theta = 45 deg the printed entry gives a non-orthogonal matrix)."""
    cf, sf, ct, st, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [ct * cp, cp * st * sf - cf * sp, sf * sp + cf * cp * st],
            [ct * sp, cf * cp + st * sf * sp, cf * st * sp - cp * sf],
            [-st, ct * sf, ct * cf],
        ]
    )


def random_angles(n=200, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3, n), rng.uniform(-np.pi, np.pi, n)])


def test_euler_quat_dcm_match_eq2_and_round_trip():
    for r, p, y in random_angles():
        q = frames.euler_to_quat(r, p, y)
        R = frames.quat_to_dcm(q)
        np.testing.assert_allclose(R, paper_eq2(r, p, y), atol=1e-12)
        np.testing.assert_allclose(frames.quat_to_euler(q), [r, p, y], atol=1e-9)
        np.testing.assert_allclose(frames.dcm_to_quat(R), q, atol=1e-12)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_body_to_world_and_back():
    q = frames.euler_to_quat(0.3, -0.4, 1.2)
    v = np.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(frames.rotate_world_to_body(q, frames.rotate_body_to_world(q, v)), v, atol=1e-12)


def test_ned_frd_conventions():
    # pitch up 90 deg: body x (forward) points up, i.e. -z in NED
    q = frames.euler_to_quat(0.0, math.pi / 2, 0.0)
    np.testing.assert_allclose(frames.rotate_body_to_world(q, np.array([1.0, 0, 0])), [0, 0, -1], atol=1e-12)
    # yaw 90 deg: body x points east
    q = frames.euler_to_quat(0.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(frames.rotate_body_to_world(q, np.array([1.0, 0, 0])), [0, 1, 0], atol=1e-12)


def test_weight_in_body_is_eq12():
    r, p = 0.4, -0.7
    w = frames.weight_in_body(r, p, 2.0, 9.8)
    q = frames.euler_to_quat(r, p, 0.9)  # independent of yaw
    np.testing.assert_allclose(w, frames.rotate_world_to_body(q, np.array([0, 0, 2.0 * 9.8])), atol=1e-12)


def test_error_vector_and_angle():
    q = frames.euler_to_quat(0.1, 0.2, 0.3)
    dq = frames.euler_to_quat(0.05, 0.0, 0.0)
    qd = frames.quat_multiply(q, dq)  # a body-frame roll of 0.05 rad
    np.testing.assert_allclose(frames.quat_error_vector(q, qd), [0.05, 0, 0], atol=1e-4)
    assert frames.quat_angle(q, qd) == pytest.approx(0.05, abs=1e-12)
    # q and -q are the same attitude
    assert frames.quat_angle(q, -q) == pytest.approx(0.0, abs=1e-7)


def test_quaternion_derivative_integrates_a_constant_rate():
    q = np.array([1.0, 0, 0, 0])
    w = np.array([0.0, 0.0, 1.0])
    dt = 1e-4
    for _ in range(int(round(math.pi / 2 / dt))):
        q = frames.quat_normalize(q + dt * frames.quat_derivative(q, w))
    np.testing.assert_allclose(frames.quat_to_euler(q), [0, 0, math.pi / 2], atol=1e-3)


def test_eq2_as_printed_is_not_a_rotation():
    """Documents the typo: the printed (1,3) entry breaks orthogonality."""
    r, p, y = 0.0, math.pi / 4, math.pi / 4
    R = paper_eq2(r, p, y)
    R[0, 2] = math.sin(p) * math.sin(y) + math.cos(r) * math.cos(y) * math.sin(p)
    assert abs(np.linalg.det(R) - 1.0) > 0.1
