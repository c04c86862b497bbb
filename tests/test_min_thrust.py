"""Minimum thrust-to-weight chi_1 (eqs. (51)-(52), Fig. 3)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tiltsil.allocator.feasibility import required_chi
from tiltsil.allocator.min_thrust import min_thrust_curves
from tiltsil.config import load_vehicle


@pytest.fixture(scope="module")
def curves(pil):
    return min_thrust_curves(pil)


def test_chi1_matches_paper(curves):
    assert abs(curves.chi1_max - 0.57) < 0.01
    assert curves.chi1_at_deg == 90.0  # largest at |phi| = |theta| = 90 deg (weight along body x)
    assert curves.chi.shape == (2, 361)


def test_curves_are_symmetric(curves):
    np.testing.assert_allclose(curves.chi[0], curves.chi[0][::-1], atol=1e-12)
    np.testing.assert_allclose(curves.chi[0], curves.chi[1], atol=1e-12)


def test_max_over_phi_equals_grid_max(pil, curves):
    """Sweeping theta = +-phi over [-90, 90] visits r2..r4 of eq. (22), so eq. (52)'s max over phi
    equals the max of the full attitude test along the diagonals."""
    phi = np.radians(curves.phi_deg)
    full = required_chi(pil, phi, phi)
    np.testing.assert_allclose(np.maximum(curves.chi[0], curves.chi[0][::-1]).max(), full.max(), rtol=1e-12)
    assert curves.chi[0][np.argmin(np.abs(curves.phi_deg))] == pytest.approx(float(required_chi(pil, 0.0, 0.0)))


def test_fast_matches_cvxpy(pil, curves):
    phi = np.arange(-90.0, 91.0, 15.0)
    c = min_thrust_curves(pil, phi, method="cvxpy")
    f = min_thrust_curves(pil, phi)
    np.testing.assert_allclose(c.chi_j, f.chi_j, rtol=1e-6)


def test_min_thrust_config_feasible_everywhere():
    cfg = load_vehicle("configs/paper_min_thrust.toml")
    c = min_thrust_curves(cfg)
    assert c.to_dict()["all_feasible"] is True
    assert c.chi1_max <= cfg.rotor.max_thrust_to_weight


def test_inhouse_chi1_infinite_beyond_tilt_boundary():
    hw = load_vehicle("configs/inhouse_hw.toml")
    c = min_thrust_curves(hw)
    assert math.isinf(c.chi1_max)
    fin = np.isfinite(c.chi.max(axis=0))
    assert np.all(np.abs(c.phi_deg[fin]) <= 34.5) and np.all(np.abs(c.phi_deg[~fin]) >= 34.0)
