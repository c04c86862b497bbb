"""The ``desaturate`` allocation policy (PX4's sequential desaturation, CA_METHOD 1 / airmode 0)
against independent truth: numpy's pseudo-inverse, the collective limit 4 F_max, and a
root-finder (scipy) for the largest thrust that keeps the moment."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from tiltsil.allocator.runtime import DesaturateAllocator, allocator_for
from tiltsil.config import load_vehicle
from tiltsil.frames import euler_to_quat, quat_to_dcm


@pytest.fixture(scope="module")
def pil():
    return load_vehicle("paper_pil")


@pytest.fixture(scope="module")
def alloc(pil):
    a = allocator_for(__import__("dataclasses").replace(pil, controller=__import__("dataclasses").replace(pil.controller, allocation="desaturate")))
    assert isinstance(a, DesaturateAllocator)
    return a


def _pinv(a):
    return np.linalg.pinv(a.model.M)


def test_unsaturated_demand_is_the_pseudo_inverse_exactly(pil, alloc):
    R = quat_to_dcm(euler_to_quat(math.radians(30), math.radians(-20), 0.3))
    w = np.r_[R.T @ np.array([0.8, -0.5, -pil.weight_n]), 0.2, -0.1, 0.05]
    a = alloc.allocate(w)
    assert a.mode == "min_norm" and not a.saturated
    np.testing.assert_allclose(a.f, _pinv(alloc) @ w, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(a.achieved_wrench, w, rtol=1e-12, atol=1e-10)


def test_pure_thrust_overload_is_cut_to_the_collective_limit(pil, alloc):
    fmax = pil.max_thrust_n
    a = alloc.allocate(np.array([0.0, 0.0, -6.0 * fmax, 0.0, 0.0, 0.0]))
    assert a.mode == "desaturated" and a.saturated
    assert a.achieved_wrench[2] == pytest.approx(-4.0 * fmax, rel=1e-9)  # every rotor at F_max
    np.testing.assert_allclose(a.thrust_ratio, 1.0, rtol=1e-9)


@pytest.mark.parametrize("mx, my", [(0.6, 0.0), (0.0, -0.9), (0.5, 0.4)])
def test_roll_pitch_kept_thrust_cut_as_far_as_needed(pil, alloc, mx, my):
    """Airmode 0: thrust is cut first and never raised; the roll/pitch moment is kept. At level
    attitude the rotors' forces lie along the thrust direction, so PX4's gain is exact: the
    thrust left equals the largest s T with max_i |M^+ [0, 0, -s T, M_x, M_y, 0]|_i = F_max
    (brentq)."""
    fmax = pil.max_thrust_n
    T = 4.5 * fmax
    P = _pinv(alloc)

    def peak(s):
        f = P @ np.array([0.0, 0.0, -s * T, mx, my, 0.0])
        return max(math.hypot(f[2 * i], f[2 * i + 1]) for i in range(4)) - fmax

    s_star = brentq(peak, 0.0, 1.0, xtol=1e-14)
    a = alloc.allocate(np.array([0.0, 0.0, -T, mx, my, 0.0]))
    assert a.mode == "desaturated"
    assert a.achieved_wrench[3] == pytest.approx(mx, abs=1e-9) and a.achieved_wrench[4] == pytest.approx(my, abs=1e-9)
    assert a.achieved_wrench[2] == pytest.approx(-s_star * T, rel=1e-9)
    assert a.thrust_ratio.max() == pytest.approx(1.0, rel=1e-9)


def test_yaw_is_given_up_before_roll_and_pitch(pil, alloc):
    """Thrust near the limit, a roll moment and a large yaw moment: roll kept exactly, yaw
    reduced (PX4 desaturates along yaw with 15 % headroom, then cuts thrust again)."""
    fmax = pil.max_thrust_n
    w = np.array([0.0, 0.0, -3.6 * fmax, 0.3, 0.0, 1.5])
    a = alloc.allocate(w)
    assert a.mode == "desaturated"
    # yaw acts through the tilts here, so the rotor forces are not parallel to the yaw direction
    # and the linearised gains leave a residual for the final clip: roll kept to ~1e-6 N m
    assert a.achieved_wrench[3] == pytest.approx(0.3, abs=1e-5)
    assert 0.0 <= a.achieved_wrench[5] < 1.5
    assert a.thrust_ratio.max() <= 1.0 + 1e-9


def test_body_xy_force_is_not_desaturated(pil, alloc):
    """At roll = pitch = 61 deg, a hover demand plus a lateral body force beyond the rotors:
    the thrust (body z) is cut, the roll/pitch moment kept; the body x/y force columns are not
    desaturation directions in PX4's method, so what the rotors cannot give of them is lost
    only in the final clip (never by a deliberate scaling)."""
    R = quat_to_dcm(euler_to_quat(math.radians(61), math.radians(61), 0.0))
    w = np.r_[R.T @ np.array([4.0, 4.0, -pil.weight_n]), 0.1, 0.1, 0.0]
    a = alloc.allocate(w)
    assert a.saturated and a.demand_ratio > 1.0
    assert a.thrust_ratio.max() <= 1.0 + 1e-9
    assert a.achieved_wrench[2] > w[2]  # less upward body-z force than asked (cut, not raised)
    np.testing.assert_allclose(a.achieved_wrench[0:2], w[0:2], rtol=1e-9)  # body x/y: as asked
