"""Flight plots: the attitude curves beside the Euler angles stay continuous through 90° pitch."""

import numpy as np

from tiltsil.frames import euler_to_quat, quat_multiply, quat_to_dcm, quat_to_euler
from tiltsil.logs.plots import _quat_from_euler_rows, tilt_angle_deg


def _through_90_pitch():
    """Euler rows (as the log records them) of a rotation about body y sweeping pitch 80 -> 100 deg
    at roll = 30, yaw = 0: ZYX angles fold at 90 deg (roll and yaw jump by 180)."""
    rows = []
    q_roll = euler_to_quat(np.radians(30.0), 0.0, 0.0)
    for th in np.radians(np.linspace(80.0, 100.0, 200)):  # not exactly 90: Euler rows lose roll there
        q_y = np.array([np.cos(th / 2), 0.0, np.sin(th / 2), 0.0])  # about body y, after the roll
        rows.append(quat_to_euler(quat_multiply(q_y, q_roll)))
    return np.array(rows)


def test_euler_rows_fold_but_tilt_and_quaternion_do_not():
    e = _through_90_pitch()
    assert np.max(np.abs(np.diff(np.degrees(e[:, 0])))) > 90.0  # the fold the plot must not show alone
    tilt = tilt_angle_deg(e)
    assert np.max(np.abs(np.diff(tilt))) < 1.0
    q = _quat_from_euler_rows(e)
    assert np.max(np.linalg.norm(np.diff(q, axis=0), axis=1)) < 0.05


def test_tilt_angle_is_the_body_z_axis_from_vertical():
    rng = np.random.default_rng(0)
    for _ in range(50):
        r, p, y = rng.uniform(-np.pi, np.pi), rng.uniform(-np.pi / 2, np.pi / 2), rng.uniform(-np.pi, np.pi)
        z_body_in_ned = quat_to_dcm(euler_to_quat(r, p, y)) @ np.array([0.0, 0.0, 1.0])
        want = np.degrees(np.arccos(np.clip(z_body_in_ned[2], -1, 1)))
        assert abs(tilt_angle_deg(np.array([r, p, y])) - want) < 1e-9
