"""Run-time allocation: exactness when feasible, limits always, the saturation priority."""

from pathlib import Path

import numpy as np
import pytest

from tiltsil.allocator.feasibility_cvx import min_max_thrust_cvx
from tiltsil.allocator.runtime import Allocator
from tiltsil.config import load_vehicle
from tiltsil.frames import weight_in_body
from tiltsil.vehicle_model.rotor_geometry import body_wrench

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module", params=["paper_pil", "inhouse_hw"])
def cfg(request):
    return load_vehicle(ROOT / "configs" / f"{request.param}.toml")


def hover_wrench(cfg, roll_deg, pitch_deg, moment=(0.0, 0.0, 0.0)):
    w = weight_in_body(np.radians(roll_deg), np.radians(pitch_deg), cfg.airframe.mass_kg, cfg.environment.gravity_m_s2)
    return np.concatenate([-w, moment])


def test_unsaturated_is_exact_and_consistent_with_the_physics_model(cfg):
    al = Allocator(cfg)
    w = hover_wrench(cfg, 20.0, -15.0, (0.1, -0.2, 0.05))
    a = al.allocate(w)
    assert a.mode == "min_norm"
    np.testing.assert_allclose(a.achieved_wrench, w, atol=1e-9)
    # the simulator's model applied to (F_i, alpha_i) gives the same wrench
    np.testing.assert_allclose(body_wrench(al.model.geom, a.thrust_n, a.tilt_rad), w, atol=1e-9)
    np.testing.assert_allclose(cfg.kf * a.rotor_speed_rad_s**2, a.thrust_n, rtol=1e-12)
    assert np.all(a.thrust_n <= cfg.max_thrust_n)


def test_limits_hold_for_random_wrenches(cfg):
    rng = np.random.default_rng(1)
    al = Allocator(cfg)
    for _ in range(200):
        w = hover_wrench(cfg, rng.uniform(-70, 70), rng.uniform(-70, 70), rng.normal(0, 0.7, 3))
        w[:3] += rng.normal(0, 3.0, 3)
        a = al.allocate(w)
        assert np.all(a.thrust_n <= cfg.max_thrust_n * (1 + 1e-7))
        if cfg.upward_only:
            assert np.all(a.f[1::2] >= -1e-7 * cfg.max_thrust_n)
        if a.mode in ("min_norm", "redistributed"):
            np.testing.assert_allclose(a.achieved_wrench, w, atol=1e-7)


def test_redistribution_uses_the_null_space():
    cfg = load_vehicle(ROOT / "configs" / "paper_pil.toml")
    al = Allocator(cfg)
    w = hover_wrench(cfg, 62.0, 62.0, (0.5, -0.9, 0.5))
    f0 = al.model.M_pinv @ w
    assert np.hypot(f0[0::2], f0[1::2]).max() > cfg.max_thrust_n  # min-norm would exceed
    a = al.allocate(w)
    assert a.mode == "redistributed"
    np.testing.assert_allclose(a.achieved_wrench, w, atol=1e-9)
    assert a.thrust_n.max() <= cfg.max_thrust_n * (1 + 1e-9)


def test_demand_ratio_matches_the_cvxpy_reference(cfg):
    al = Allocator(cfg)
    w = hover_wrench(cfg, 50.0, 55.0, (1.0, -1.0, 1.0)) * 1.1
    a = al.allocate(w)
    t_ref = float(min_max_thrust_cvx(cfg, w[None])[0])
    assert a.demand_ratio == pytest.approx(t_ref / cfg.max_thrust_n, rel=1e-6)


def test_saturation_keeps_the_requested_part_and_reports_it():
    cfg = load_vehicle(ROOT / "configs" / "paper_pil.toml")
    al = Allocator(cfg)
    keep = hover_wrench(cfg, 30.0, 30.0, (0.3, 0.3, -0.2))
    w = keep.copy()
    w[:3] += np.array([15.0, -10.0, 0.0])  # a lateral push far beyond the rotors
    a = al.allocate(w, keep=keep)
    assert a.saturated and a.demand_ratio > 1.0 and 0.0 < a.scale < 1.0
    np.testing.assert_allclose(a.achieved_wrench, keep + a.scale * (w - keep), atol=1e-7)
    assert a.thrust_n.max() == pytest.approx(cfg.max_thrust_n, rel=1e-6)  # on the limit


def test_upward_only_unholdable_attitude_falls_back_to_least_squares():
    cfg = load_vehicle(ROOT / "configs" / "inhouse_hw.toml")
    al = Allocator(cfg)
    w = hover_wrench(cfg, 62.0, 62.0, (0.5, -0.9, 0.5))
    a = al.allocate(w)
    assert a.mode == "least_squares" and a.saturated
    assert np.all(a.f[1::2] >= -1e-9) and a.thrust_n.max() <= cfg.max_thrust_n * (1 + 1e-9)
    # better than doing nothing
    assert np.linalg.norm(a.achieved_wrench - w) < 0.5 * np.linalg.norm(w)


def test_bad_wrench_is_refused():
    cfg = load_vehicle(ROOT / "configs" / "paper_pil.toml")
    with pytest.raises(ValueError):
        Allocator(cfg).allocate(np.array([0, 0, np.nan, 0, 0, 0.0]))


@pytest.mark.parametrize("name", ["paper_pil", "inhouse_hw", "paper_min_thrust"])
def test_early_exit_decision_equals_the_full_solve(name):
    """minmax.solve_le (the saturation search's feasibility test) answers exactly as comparing
    solve_one's T* with F_max, also for limits at T* itself and a hair either side."""
    from tiltsil.allocator.feasibility import model_for
    from tiltsil.allocator.minmax import _pq, solve_le, solve_one

    cfg = load_vehicle(ROOT / "configs" / f"{name}.toml")
    m = model_for(cfg)
    rng = np.random.default_rng(7)
    mg = cfg.airframe.mass_kg * cfg.environment.gravity_m_s2
    n = 0
    for _ in range(300):
        w = np.concatenate([rng.normal(0, 0.8 * mg, 3), rng.normal(0, 0.3, 3)])
        _, P, Q = _pq(w, m.M_pinv)
        t = solve_one(P, Q, m.coeff_A, m.coeff_B, m.coeff_C, m.tilt_cone)[0]
        limits = [m.max_thrust_n] + ([t, t * (1 + 1e-12), t * (1 - 1e-12), t * 1.01, t * 0.99] if np.isfinite(t) else [])
        for lim in limits:
            assert solve_le(P, Q, m.coeff_A, m.coeff_B, m.coeff_C, m.tilt_cone, lim) == (t <= lim)
            n += 1
    assert n > 300
