"""SCA of eqs. (25)-(30): linearisation, Lemma 2, Theorem 1's monotone convergence, and agreement
with the bisection on the exact margin."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tiltsil.allocator.envelope import diagonal_limit_deg
from tiltsil.allocator.sca import run_one, run_sca, wrench_and_slope
from tiltsil.allocator.wrench_set import attitude_wrenches
from tiltsil.config import load_vehicle


@pytest.fixture(scope="module")
def pil_sca(pil):
    return run_sca(pil)


def test_wrench_matches_eq20_and_slope_is_exact(pil):
    for q in range(4):
        for j in (0, 5):
            for th in (0.3, 0.9, 1.4):
                u, du = wrench_and_slope(pil, th, q, j)
                ref = attitude_wrenches(pil, th, th)[q * 8 + j]  # r_q of eq. (22) at phi = theta
                np.testing.assert_allclose(u, ref, atol=1e-12)
                h = 1e-6
                fd = (wrench_and_slope(pil, th + h, q, j)[0] - wrench_and_slope(pil, th - h, q, j)[0]) / (2 * h)
                np.testing.assert_allclose(du, fd, atol=1e-6)


def test_one_sided_sign_at_zero(pil):
    """At theta = 0 the paper's sign(0) = +1 would pick the wrong side of |W_b1|'s kink for q = 1:
    tiltsil uses the limit theta -> 0+ (sign(W_b1) = -s_theta)."""
    u0, _ = wrench_and_slope(pil, 0.0, 0, 0)
    u_small, _ = wrench_and_slope(pil, 1e-9, 0, 0)
    np.testing.assert_allclose(u0, u_small, atol=1e-6)
    eps = pil.envelope.force_margin_n
    assert u0[0] == pytest.approx(+eps)  # -W_b1 - eps * sign(W_b1), sign(W_b1) = -1 for theta -> 0+
    assert attitude_wrenches(pil, 0.0, 0.0)[0][0] == pytest.approx(-eps)  # printed convention differs


def test_lemma2_linearisation_dominates_where_its_convexity_claims_hold(pil):
    """Lemma 2: |u_hat| >= |u| componentwise. It holds for u_1 (-sin, convex on [0, pi/2]) and u_2
    (cos sin, concave on [0, pi/2]) everywhere, but u_3 = -(m g cos^2 + eps) only where cos^2 is
    concave, i.e. |theta| <= 45 deg -- the paper's "cos^2 is concave on [-pi/2, pi/2]" is false
    beyond 45 deg (d^2/dtheta^2 cos^2 = -2 cos 2 theta)."""
    rng = np.random.default_rng(2)
    violated_beyond_45 = 0
    for _ in range(400):
        th, thk = rng.uniform(0, math.pi / 2, 2)
        j = int(rng.integers(8))
        uk, duk = wrench_and_slope(pil, thk, 0, j)
        uhat = uk + duk * (th - thk)
        u, _ = wrench_and_slope(pil, th, 0, j)
        assert np.all(np.abs(uhat[:2]) >= np.abs(u[:2]) - 1e-9)
        assert np.all(np.abs(uhat[3:]) == np.abs(u[3:]))
        if th <= math.pi / 4 and thk <= math.pi / 4:
            assert abs(uhat[2]) >= abs(u[2]) - 1e-9
        elif abs(uhat[2]) < abs(u[2]) - 1e-9:
            violated_beyond_45 += 1
    assert violated_beyond_45 > 0


def test_paper_pil_sca_converges_to_bisection(pil, pil_sca):
    r = pil_sca
    assert len(r.runs) == 32
    assert r.all_converged and r.all_monotone
    # the paper's ||Δ[f, θ]|| <= 1e-6 fires on (nearly) every run; where f is not unique its part of
    # the norm stalls at ~1e-6..1e-5 N and |Δθ| <= 1e-10 rad stops the run instead
    assert sum(run.stop == "paper" for run in r.runs) >= 28
    bis = min(diagonal_limit_deg(pil, s) for s in (1, -1))
    assert abs(r.theta_max_deg - bis) < 1e-4
    assert abs(r.theta_max_deg - 61.1321) < 0.1
    assert r.binding.iterations < 15


def test_history_recorded_per_run(pil_sca):
    for run in pil_sca.runs:
        assert run.theta_deg[0] == 0.0
        assert len(run.theta_deg) == len(run.step_norm) + 1 == len(run.dtheta_rad) + 1
        assert run.step_norm[-1] <= 1e-6 or run.dtheta_rad[-1] <= 1e-10


def test_min_thrust_config_reaches_the_bound():
    cfg = load_vehicle("configs/paper_min_thrust.toml")
    run = run_one(cfg, 1, 1)
    assert run.converged and run.theta_max_deg == pytest.approx(90.0, abs=1e-6)


def test_inhouse_sca_matches_bisection():
    """With f_v >= 0 Lemma 2's larger wrench is no longer conservative (more vertical thrust relaxes
    f_v >= 0), so monotonicity is not guaranteed -- but the fixed point is still the boundary."""
    hw = load_vehicle("configs/inhouse_hw.toml")
    r = run_sca(hw)
    assert len(r.runs) == 64 and r.all_converged
    bis = min(diagonal_limit_deg(hw, s) for s in (1, -1))
    assert abs(r.theta_max_deg - bis) < 1e-4
    assert r.binding.family == -1  # eq. (59)'s family binds
