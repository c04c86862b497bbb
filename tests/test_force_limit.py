"""PX4's world-frame thrust saturation and velocity constraint (autopilot.controller), against
hand-computed cases of PositionControl::_velocityControl / ControlMath::constrainXY."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tiltsil.autopilot.controller import K_VDN, K_VMAX, K_VUP, N_PARAM, P_POS_KP, _px4_thrust_limit, _velocity_setpoint

TMAX, TMIN, MARG = 40.0, 4.8, 12.0  # N: PX4's 1.0 / 0.12 / 0.3 of a 40 N collective thrust


def _lim(f):
    f = np.array(f, dtype=float)
    hit = _px4_thrust_limit(f, TMAX, TMIN, MARG)
    return f, hit


def test_inside_the_limits_nothing_changes():
    f, hit = _lim([3.0, -4.0, -20.0])
    assert not hit and np.array_equal(f, [3.0, -4.0, -20.0])


def test_horizontal_excess_is_scaled_along_its_own_direction():
    f0 = np.array([30.0, 40.0, -20.0])  # |f_xy| = 50 > sqrt(40^2 - 20^2) = 34.64
    f, hit = _lim(f0)
    assert hit
    assert f[2] == -20.0  # vertical kept (priority)
    assert math.hypot(f[0], f[1]) == pytest.approx(math.sqrt(TMAX**2 - 20.0**2), rel=1e-12)
    assert f[0] / f[1] == pytest.approx(30.0 / 40.0, rel=1e-12)  # the horizontal direction is kept
    assert np.linalg.norm(f) == pytest.approx(TMAX, rel=1e-12)


def test_vertical_first_but_a_horizontal_margin_is_kept():
    # a climb demand beyond T_max with a horizontal demand larger than the margin: the vertical
    # part gets sqrt(T_max^2 - M^2), the horizontal the rest (= M), scaled along its direction
    f, hit = _lim([0.0, -25.0, -60.0])
    assert hit
    assert f[2] == pytest.approx(-math.sqrt(TMAX**2 - MARG**2), rel=1e-12)
    assert f[0] == 0.0 and f[1] == pytest.approx(-MARG, rel=1e-9)
    # a horizontal demand below the margin is kept whole
    f, _ = _lim([5.0, 0.0, -60.0])
    assert f[0] == pytest.approx(5.0, rel=1e-12) and f[2] == pytest.approx(-math.sqrt(TMAX**2 - 25.0), rel=1e-12)


def test_upward_thrust_floor():
    f, hit = _lim([1.0, 0.0, 10.0])  # a downward force demand: PX4 keeps at least T_min up
    assert hit and f[2] == -TMIN and f[0] == 1.0


def _p(vmax=12.0, up=3.0, dn=1.5, kp=1.0):
    p = np.zeros(N_PARAM)
    p[P_POS_KP : P_POS_KP + 3] = kp
    p[K_VMAX], p[K_VUP], p[K_VDN] = vmax, up, dn
    return p


def test_velocity_setpoint_constrain_xy_keeps_the_p_part_first():
    pos = np.zeros(3)
    # P part 8 m/s along x, feed-forward 10 m/s along y: |v| = 12 exactly with s = sqrt(80)/10
    v = _velocity_setpoint(_p(), pos, np.array([8.0, 0.0, 0.0]), np.array([0.0, 10.0, 0.0]))
    assert v[0] == 8.0 and v[1] == pytest.approx(math.sqrt(12.0**2 - 64.0), rel=1e-12)
    # P part alone above the limit: it, scaled to the limit; the feed-forward dropped
    v = _velocity_setpoint(_p(), pos, np.array([30.0, 40.0, 0.0]), np.array([5.0, 0.0, 0.0]))
    assert v[0] == pytest.approx(12.0 * 0.6, rel=1e-12) and v[1] == pytest.approx(12.0 * 0.8, rel=1e-12)
    # vertical: clamped to [-up, dn] (NED), independently of the horizontal limit
    v = _velocity_setpoint(_p(), pos, np.array([0.0, 0.0, -10.0]), np.zeros(3))
    assert v[2] == -3.0
    v = _velocity_setpoint(_p(), pos, np.array([0.0, 0.0, 10.0]), np.zeros(3))
    assert v[2] == 1.5
