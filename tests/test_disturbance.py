"""Disturbance bound (eqs. (53)-(56), Figs. 4 and 16): the exact bisection, the one-SOCP eq. (54)
cross-check, the wind readings of eq. (56), and angle_at_d."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tiltsil.allocator.disturbance import (
    WIND_READINGS, angle_at_d, d_bound_cvx, d_bound_fast, d_to_wind, disturbance_curves, wind_to_d,
)
from tiltsil.allocator.envelope import diagonal_limit_deg
from tiltsil.allocator.feasibility import required_chi
from tiltsil.allocator.min_thrust import r1_wrench_index
from tiltsil.allocator.wrench_set import attitude_wrenches
from tiltsil.config import load_vehicle
from tiltsil.errors import TiltsilError


def test_wind_readings(pil):
    assert float(wind_to_d(pil, 1.0, "axis")) == pytest.approx(0.0196, abs=1e-12)
    assert float(wind_to_d(pil, 1.0, "paper")) == pytest.approx(0.034, abs=5e-4)  # the paper's number
    assert float(wind_to_d(pil, 1.0, "printed")) == pytest.approx(0.0588, abs=1e-12)  # eq. (56) as printed
    # the printed eq. (56): v = sqrt(2 D / (3 rho A C_d))
    d = 0.3
    rho, a, cd = 1.225, 0.16, 0.2
    assert float(d_to_wind(pil, d, "printed")) == pytest.approx(math.sqrt(2 * d / (3 * rho * a * cd)))
    for r in WIND_READINGS:
        assert float(d_to_wind(pil, wind_to_d(pil, 2.5, r), r)) == pytest.approx(2.5)
    with pytest.raises(TiltsilError):
        wind_to_d(pil, 1.0, "nope")


def test_bound_is_the_exact_margin_root(pil):
    phi = np.radians([0.0, 20.0, 45.0, 60.0])
    d = d_bound_fast(pil, phi, phi)
    lim = pil.rotor.max_thrust_to_weight
    e, g = pil.envelope.force_margin_n, pil.envelope.moment_margin_nm
    for p, dd in zip(phi, d):
        u = attitude_wrenches(pil, p, p, e + dd, g + dd)[r1_wrench_index(pil)]
        from tiltsil.allocator.feasibility import max_thrust_over_wrenches, model_for

        chi = max_thrust_over_wrenches(model_for(pil), u[None])[0] / pil.weight_n
        assert chi == pytest.approx(lim, abs=1e-9)
    assert np.all(np.diff(d) < 0)  # shrinks as the attitude grows (Fig. 4)


@pytest.mark.parametrize("cfgname", ["paper_pil", "inhouse_hw"])
def test_fast_matches_single_socp(cfgname):
    cfg = load_vehicle(f"configs/{cfgname}.toml")
    for deg in (0.0, 15.0, 30.0, 33.0, 50.0):
        for s in (1.0, -1.0):
            p = math.radians(deg)
            fast = float(d_bound_fast(cfg, p, s * p))
            cvx = d_bound_cvx(cfg, p, s * p)
            if not math.isfinite(cvx):
                assert fast == 0.0 and not required_chi(cfg, p, s * p) <= cfg.rotor.max_thrust_to_weight
            else:
                assert fast == pytest.approx(cvx, abs=1e-7)


def test_curves_and_eq55(pil):
    c = disturbance_curves(pil, np.arange(-61.0, 62.0, 1.0))
    np.testing.assert_allclose(c.d[0], c.d[1], atol=1e-9)  # the two lines coincide (Lemma 1 symmetry)
    assert c.d_max == pytest.approx(c.d_min[61])  # largest at hover
    assert np.all(c.feasible)
    # a larger disturbance shrinks the diagonal limit (Fig. 4's conclusion)
    angles = [angle_at_d(pil, d) for d in (0.0, 0.02, 0.1, 0.3)]
    assert angles[0] == pytest.approx(diagonal_limit_deg(pil), abs=1e-9)
    assert all(a > b for a, b in zip(angles, angles[1:]))


def test_angle_at_d_consistent_with_bound(pil):
    d = 0.034
    a = angle_at_d(pil, d)
    p = math.radians(a)
    assert float(d_bound_fast(pil, p, p)) >= d - 1e-8
    p2 = math.radians(a + 1e-4)
    assert float(d_bound_fast(pil, p2, p2)) < d


def test_inhouse_angle_at_1ms_wind(hw):
    base = diagonal_limit_deg(hw)
    a = {r: angle_at_d(hw, float(wind_to_d(hw, 1.0, r))) for r in WIND_READINGS}
    assert base == pytest.approx(34.178, abs=1e-3)
    assert a["axis"] > a["paper"] > a["printed"]
    assert 0.3 < base - a["paper"] < 1.5  # the paper: 41 -> 40 deg for its D = 0.034
    with pytest.raises(TiltsilError):
        angle_at_d(hw, -1.0)
