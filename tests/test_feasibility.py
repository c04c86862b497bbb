"""The allocation model and the feasibility test: eq. (10)'s matrix, the fast exact solver against the
cvxpy/Clarabel reference, and cases with a closed form.

Fast vs cvxpy over the WHOLE 1-degree grid of paper_pil. With the paper's vertex set chi(phi, theta)
is built from the *same set* of 32 wrenches at (+-phi, +-theta) (eq. (22)), so the 181 x 181 grid
is exactly determined by its [0, 90]^2 quadrant (91 x 91 = 8281 attitudes) --
``test_paper_vertex_set_is_sign_symmetric`` checks that identity directly. cvxpy costs ~8 ms per
attitude here (~80 ms on a loaded CI box), i.e. 1-11 minutes for the quadrant, too slow for every
CI run. The default run therefore checks a deterministic sample that covers the grid uniformly
(every 5th degree in phi and theta) plus *every* quadrant grid point within 1 degree of the
feasibility boundary (where an error would flip a verdict); ``TILTSIL_FULL_GRID=1`` runs all 8281.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from tiltsil.allocator.feasibility import check_attitude, min_max_thrust, model_for, required_chi
from tiltsil.allocator.wrench_set import attitude_wrenches
from tiltsil.vehicle_model.rotor_geometry import body_wrench, geometry_from_config, thrust_and_tilt

REL_TOL = 1e-6


def test_matrix_rank_and_determinant(pil):
    M = model_for(pil).M
    l, k = pil.airframe.arm_length_m, pil.rotor.km_over_kf_m
    assert M.shape == (6, 8)
    assert np.linalg.matrix_rank(M) == 6
    assert np.linalg.det(M @ M.T) == pytest.approx(256 * l**4 * (k**2 + l**2), rel=1e-12)


def test_matrix_matches_eq10_entries(pil):
    M = model_for(pil).M
    l, k = pil.airframe.arm_length_m, pil.rotor.km_over_kf_m
    eq10 = np.array([
        [-1, 0, -1, 0, 0, 0, 0, 0],
        [0, 0, 0, 0, 1, 0, 1, 0],
        [0, -1, 0, -1, 0, -1, 0, -1],
        [k, -l, k, l, 0, 0, 0, 0],
        [0, 0, 0, 0, k, l, k, -l],
        [l, k, -l, k, l, -k, -l, -k],
    ])
    np.testing.assert_allclose(M, eq10, atol=1e-15)


def test_M_f_equals_rotor_by_rotor_wrench(pil):
    rng = np.random.default_rng(7)
    geom = geometry_from_config(pil)
    M = model_for(pil).M
    for _ in range(50):
        f = rng.normal(scale=8.0, size=8)
        F, alpha = thrust_and_tilt(f)
        np.testing.assert_allclose(M @ f, body_wrench(geom, F, alpha), atol=1e-12)


def test_hover_without_margins_needs_a_quarter_of_the_weight(pil):
    chi = required_chi(pil, 0.0, 0.0, eps=0.0, gamma=0.0)
    assert float(chi) == pytest.approx(0.25, abs=1e-12)
    chi_cvx = required_chi(pil, 0.0, 0.0, eps=0.0, gamma=0.0, method="cvxpy")
    assert float(chi_cvx) == pytest.approx(0.25, rel=1e-7)


def test_pure_vertical_force_closed_form(pil):
    # wrench (0, 0, -T, 0, 0, 0): four equal vertical thrusts T/4 is optimal (sum f_v = T)
    T = 13.0
    t, f, _ = min_max_thrust(model_for(pil), np.array([[0, 0, -T, 0, 0, 0.0]]))
    assert t[0] == pytest.approx(T / 4, rel=1e-10)


def test_paper_vertex_set_is_sign_symmetric(pil, hw):
    rng = np.random.default_rng(1)
    for cfg in (pil, hw):
        ph, th = np.radians(rng.uniform(0, 90, (2, 40)))
        base = required_chi(cfg, ph, th)
        for sp, st in ((-1, 1), (1, -1), (-1, -1)):
            np.testing.assert_array_equal(required_chi(cfg, sp * ph, st * th), base)


def _sample_quadrant(cfg, full: bool):
    a = np.arange(0.0, 91.0)
    P, T = np.meshgrid(a, a, indexing="ij")
    if full:
        return P.ravel(), T.ravel()
    chi = required_chi(cfg, np.radians(P), np.radians(T))
    m = np.abs(chi - cfg.rotor.max_thrust_to_weight)
    near = np.zeros_like(m, bool)
    feas = chi <= cfg.rotor.max_thrust_to_weight
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            sh = np.roll(np.roll(feas, di, 0), dj, 1)
            near |= sh != feas
    pick = near | ((P % 5 == 0) & (T % 5 == 0))
    return P[pick], T[pick]


def _compare(cfg, phi_deg, theta_deg):
    ph, th = np.radians(phi_deg), np.radians(theta_deg)
    fast = required_chi(cfg, ph, th)
    cvx = np.array([float(required_chi(cfg, p, t, method="cvxpy")) for p, t in zip(ph, th)])
    fin = np.isfinite(fast)
    np.testing.assert_array_equal(fin, np.isfinite(cvx))  # same tilt-infeasible attitudes
    rel = np.abs(cvx[fin] - fast[fin]) / fast[fin]
    assert rel.max() < REL_TOL, (rel.max(), phi_deg[fin][rel.argmax()], theta_deg[fin][rel.argmax()])
    # same verdicts
    lim = cfg.rotor.max_thrust_to_weight
    assert np.array_equal(fast <= lim, cvx <= lim) or np.all(np.abs(fast - lim)[(fast <= lim) != (cvx <= lim)] < 1e-6)
    return len(ph)


def test_fast_matches_cvxpy_on_the_grid(pil):
    full = os.environ.get("TILTSIL_FULL_GRID") == "1"
    p, t = _sample_quadrant(pil, full)
    n = _compare(pil, p, t)
    assert n >= (8281 if full else 500)


def test_fast_matches_cvxpy_upward_only(hw):
    """§V variant (f_v >= 0, eqs. (58)-(59)): 64 wrenches; tilt-infeasible attitudes must agree too."""
    full = os.environ.get("TILTSIL_FULL_GRID") == "1"
    p, t = _sample_quadrant(hw, full)
    # an attitude the tilt limits rule out costs 64 single cvxpy solves (the batch is infeasible):
    # thin those (all of them near the boundary are in the sample), and the finite ones by default
    fin = np.isfinite(required_chi(hw, np.radians(p), np.radians(t)))
    keep = np.concatenate([np.flatnonzero(fin)[:: 1 if full else 4], np.flatnonzero(~fin)[:: 5 if full else 25]])
    p, t = p[keep], t[keep]
    _compare(hw, p, t)


def _tilt_boundary_closed_form(cfg, family):
    """With f_v >= 0 only, M f = u is solvable iff S >= |dx| + |dy| where S = -F_z,
    dx = (M_x + k F_x)/l, dy = (M_y - k F_y)/l (rows 1-5 of eq. (10); yaw is always reachable through
    f_h,1 - f_h,2 and f_h,3 - f_h,4). On the diagonal, the worst vertex of the paper set gives
    m g c^2 - family*eps = (2 gamma + k (m g s + eps) + k (m g c s + eps)) / l."""
    from scipy.optimize import brentq

    mg, e, g = cfg.weight_n, cfg.envelope.force_margin_n, cfg.envelope.moment_margin_nm
    k, l = cfg.rotor.km_over_kf_m, cfg.airframe.arm_length_m

    def h(x):
        c, s = math.cos(x), math.sin(x)
        return mg * c * c + family * e - (2 * g + k * (mg * s + e) + k * (mg * c * s + e)) / l

    return math.degrees(brentq(h, 0.0, math.pi / 2, xtol=1e-15))


def test_upward_only_tilt_boundary_closed_form(hw):
    from tiltsil.allocator.envelope import diagonal_limit_deg

    x2 = _tilt_boundary_closed_form(hw, -1)  # eq. (59)'s family binds first
    x1 = _tilt_boundary_closed_form(hw, +1)
    assert x2 < x1
    assert x1 == pytest.approx(39.05, abs=0.01)
    # the fast solver reports chi = inf exactly beyond the closed-form boundary
    assert np.isfinite(required_chi(hw, math.radians(x2 - 1e-6), math.radians(x2 - 1e-6)))
    assert np.isinf(required_chi(hw, math.radians(x2 + 1e-6), math.radians(x2 + 1e-6)))
    # and it is what limits the in-house vehicle (thrust is not binding there)
    assert diagonal_limit_deg(hw) == pytest.approx(x2, abs=1e-6)
    assert float(required_chi(hw, math.radians(x2 - 1e-6), math.radians(x2 - 1e-6))) < hw.rotor.max_thrust_to_weight


def test_check_attitude_reports_binding(pil):
    c = check_attitude(pil, 61.0, 61.0)
    assert c.feasible and 0 < c.margin < 1e-3
    assert c.binding_wrench.startswith("u1:r") and 1 <= c.binding_rotor <= 4
    assert max(c.rotor_thrust_ratio) == pytest.approx(c.chi, rel=1e-9)
    assert not check_attitude(pil, 62.0, 62.0).feasible


def test_tight_vertices_never_need_more_than_paper(pil):
    rng = np.random.default_rng(3)
    ph, th = np.radians(rng.uniform(-90, 90, (2, 200)))
    assert np.all(required_chi(pil, ph, th, vertices="tight") <= required_chi(pil, ph, th) + 1e-12)


def test_wrench_set_sizes(pil, hw):
    assert attitude_wrenches(pil, 0.1, 0.2).shape == (32, 6)
    assert attitude_wrenches(hw, 0.1, 0.2).shape == (64, 6)
    assert attitude_wrenches(pil, 0.1, 0.2, vertices="tight").shape == (64, 6)


@pytest.mark.parametrize("which", ["pil", "hw"])
def test_seeded_sequence_solver_gives_the_same_numbers(which, request):
    """The flight's margin solver (each attitude seeded with the previous one's hardest wrench,
    ``solve_max_seq_serial``) against the unseeded one and against the plain maximum of every
    wrench solved exactly (``solve_batch``): the same floats, on a ramp, a random walk (the
    flight's kind of sequence), a random scatter and attitudes beyond the envelope."""
    from tiltsil.allocator.minmax import solve_batch, solve_max_batch_serial, solve_max_seq_serial

    cfg = request.getfixturevalue(which)
    rng = np.random.default_rng(7)
    phi = np.concatenate([np.radians(np.linspace(0, 80, 120)), 0.7 + np.cumsum(rng.normal(0, 0.01, 120)), rng.uniform(-math.pi, math.pi, 80)])
    theta = np.concatenate([np.radians(np.linspace(0, 80, 120)), 0.8 + np.cumsum(rng.normal(0, 0.01, 120)), rng.uniform(-1.5, 1.5, 80)])
    mod = model_for(cfg)
    f0 = attitude_wrenches(cfg, phi, theta) @ mod.M_pinv.T
    P, Q = np.ascontiguousarray(f0[..., 0::2]), np.ascontiguousarray(f0[..., 1::2])
    coeffs = (mod.coeff_A, mod.coeff_B, mod.coeff_C, mod.tilt_cone)
    seq = solve_max_seq_serial(P, Q, *coeffs)[0]
    assert np.array_equal(seq, solve_max_batch_serial(P, Q, *coeffs)[0])
    every = np.array([solve_batch(P[s], Q[s], *coeffs)[0].max() for s in range(len(P))])
    assert np.array_equal(seq, every)
    assert np.isinf(seq).any() == (which == "hw")  # the upward-only vehicle has infeasible attitudes here
