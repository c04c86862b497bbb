"""Physics of vehicle_model against independent truth (closed forms, hand-derived signs)."""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from tiltsil.config import load_vehicle
from tiltsil.frames import euler_to_quat, quat_to_dcm
from tiltsil.vehicle_model import dynamics as dyn
from tiltsil.vehicle_model.rotor_geometry import body_wrench, geometry_from_config, rotor_wrenches, thrust_directions
from tiltsil.vehicle_model.simulator import Simulator
from tiltsil.vehicle_model.state import OMEGA, QUAT, VEL, make_state_vector

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.fixture(scope="module")
def cfg():
    return load_vehicle(CONFIGS / "paper_pil.toml")


@pytest.fixture(scope="module")
def cfg_limited():
    return load_vehicle(CONFIGS / "inhouse_hw.toml")


def replace(cfg, **sections):
    """cfg with fields of sections replaced, e.g. replace(cfg, airframe=dict(linear_drag_kg_s=0))."""
    parts = {name: dataclasses.replace(getattr(cfg, name), **kw) for name, kw in sections.items()}
    return dataclasses.replace(cfg, **parts)


def vacuum(cfg, **airframe):
    """No air: no linear drag, no quadratic drag."""
    return replace(cfg, airframe=dict(linear_drag_kg_s=0.0, **airframe), environment=dict(air_density_kg_m3=0.0))


def hover_speed(cfg):
    return math.sqrt(cfg.weight_n / (4.0 * cfg.kf))


# ------------------------------------------------------------------ rotor model
def test_compiled_rotor_wrench_equals_rotor_geometry(cfg):
    # the physics kernel's force/moment must be rotor_geometry's, to 1e-12
    geom = geometry_from_config(cfg)
    p = dyn.pack_params(cfg, geom)
    rng = np.random.default_rng(3)
    u = np.zeros(dyn.NU)
    for k in range(200):
        omega = rng.uniform(0.0, cfg.rotor.max_speed_rad_s, 4)
        alpha = rng.uniform(-math.pi, math.pi, 4)
        q = rng.normal(size=4)
        x = make_state_vector(quat=q, rotor_speed_rad_s=omega, tilt_rad=alpha)
        ref = body_wrench(geom, cfg.kf * omega**2, alpha)
        # zero body rate (no gyro), zero velocity and wind (no drag), no disturbance
        fn, mb, r = dyn.loads(x, u, p)
        np.testing.assert_allclose(r.T @ fn, ref[:3], rtol=0, atol=1e-12)
        np.testing.assert_allclose(mb, ref[3:], rtol=0, atol=1e-12)
        np.testing.assert_allclose(r, quat_to_dcm(x[QUAT]), rtol=0, atol=0)
        if k == 0:  # the per-rotor model too (sum over rotors of rotor_wrenches)
            f_ref, m_ref = rotor_wrenches(geom, cfg.kf * omega**2, alpha)
            np.testing.assert_allclose(mb, m_ref.sum(0), atol=1e-12)


def test_gyro_momentum_uses_rotor_geometry_axes(cfg):
    # H = sum I_r omega_i spin_i a_i with a_i from rotor_geometry.thrust_directions
    geom = geometry_from_config(cfg)
    p = dyn.pack_params(cfg, geom)
    rng = np.random.default_rng(4)
    u = np.zeros(dyn.NU)
    for _ in range(50):
        omega = rng.uniform(0.0, cfg.rotor.max_speed_rad_s, 4)
        alpha = rng.uniform(-math.pi, math.pi, 4)
        wb = rng.normal(size=3)
        h = ((cfg.rotor.inertia_kg_m2 * omega * geom.spin)[:, None] * thrust_directions(geom, alpha)).sum(0)
        x0 = make_state_vector(rotor_speed_rad_s=omega, tilt_rad=alpha)
        x1 = make_state_vector(omega_frd=wb, rotor_speed_rad_s=omega, tilt_rad=alpha)
        m0 = dyn.loads(x0, u, p)[1]
        m1 = dyn.loads(x1, u, p)[1]
        np.testing.assert_allclose(m1 - m0, -np.cross(wb, h), atol=1e-13)


def test_hover_speed_is_half_max_for_paper_vehicle(cfg):
    # paper_pil: F_max = m g / 2 at 1200 rad/s, so hover (m g / 4 each) is at 1200 / sqrt(2)
    assert hover_speed(cfg) == pytest.approx(1200.0 / math.sqrt(2.0), rel=1e-12)


def test_hover_equilibrium(cfg):
    sim = Simulator(cfg)
    w = hover_speed(cfg)
    sim.reset(position_ned=(0, 0, -10), rotor_speed_rad_s=[w] * 4)
    np.testing.assert_allclose(sim.rotor_thrust_n, cfg.weight_n / 4, rtol=1e-12)
    d = sim.derivative()
    np.testing.assert_allclose(d[VEL], 0.0, atol=1e-12)
    np.testing.assert_allclose(d[OMEGA], 0.0, atol=1e-12)
    sim.advance(2_000_000)
    s = sim.state
    np.testing.assert_allclose(s.position_ned, [0, 0, -10], atol=1e-9)
    np.testing.assert_allclose(s.velocity_ned, 0.0, atol=1e-10)
    np.testing.assert_allclose(s.specific_force_frd, [0, 0, -cfg.environment.gravity_m_s2], atol=1e-10)
    assert not s.on_ground


# ------------------------------------------------------------------ translation
def test_free_fall_is_exact_parabola(cfg):
    # RK4 is exact for a constant acceleration: only round-off remains (~1e-13 m after 1000 steps)
    c = vacuum(cfg)
    sim = Simulator(c)
    sim.reset(position_ned=(0, 0, -100.0))
    sim.advance(1_000_000)
    g = c.environment.gravity_m_s2
    s = sim.state
    assert (s.position_ned[2] + 100.0) == pytest.approx(0.5 * g, rel=1e-12)
    assert s.velocity_ned[2] == pytest.approx(g, rel=1e-12)
    np.testing.assert_allclose(s.specific_force_frd, 0.0, atol=1e-15)


def test_fall_with_linear_drag_matches_closed_form(cfg):
    # eq. (4) only: m v' = m g - D v  ->  v = (m g / D)(1 - e^{-D t / m})
    c = replace(cfg, environment=dict(air_density_kg_m3=0.0), airframe=dict(linear_drag_kg_s=0.5))
    sim = Simulator(c)
    sim.reset(position_ned=(0, 0, -500.0))
    sim.advance(3_000_000)
    m, g, D, t = c.airframe.mass_kg, c.environment.gravity_m_s2, 0.5, 3.0
    vinf = m * g / D
    v = vinf * (1 - math.exp(-D * t / m))
    z = -500.0 + vinf * (t - m / D * (1 - math.exp(-D * t / m)))
    # RK4 global error ~ (D dt / m)^4 * t: far below 1e-9
    assert sim.state.velocity_ned[2] == pytest.approx(v, rel=1e-10)
    assert sim.state.position_ned[2] == pytest.approx(z, rel=1e-10)


def test_tilted_rotor_lateral_force_follows_eq7(cfg):
    # eq. (7): F_b1 = -F1 s1 - F2 s2, F_b2 = F3 s3 + F4 s4, F_b3 = -sum F_i c_i
    c = vacuum(cfg)
    sim = Simulator(c)
    w = np.array([700.0, 0.0, 600.0, 0.0])
    a = np.radians([30.0, 0.0, -50.0, 0.0])
    sim.reset(position_ned=(0, 0, -10), rotor_speed_rad_s=w, tilt_rad=a)
    F = c.kf * w**2
    fb = np.array([-F[0] * math.sin(a[0]), F[2] * math.sin(a[2]), -F[0] * math.cos(a[0]) - F[2] * math.cos(a[2])])
    acc = sim.derivative()[VEL]
    np.testing.assert_allclose(acc, fb / c.airframe.mass_kg + [0, 0, c.environment.gravity_m_s2], atol=1e-12)
    assert acc[0] < 0 and acc[1] < 0  # rotor 1 tilted +30 pushes -x; rotor 3 tilted -50 pushes -y


def test_body_force_is_rotated_into_ned(cfg):
    c = vacuum(cfg)
    sim = Simulator(c)
    q = euler_to_quat(0.3, -0.2, 1.1)
    sim.reset(position_ned=(0, 0, -10), quat=q)
    fd = np.array([1.0, -2.0, 0.5])
    sim.set_disturbance(fd, (0, 0, 0))
    acc = sim.derivative()[VEL]
    expect = quat_to_dcm(q) @ fd / c.airframe.mass_kg + [0, 0, c.environment.gravity_m_s2]
    np.testing.assert_allclose(acc, expect, atol=1e-13)


# ------------------------------------------------------------------ rotation
def test_pure_body_torque(cfg):
    c = vacuum(cfg)
    sim = Simulator(c)
    sim.reset(position_ned=(0, 0, -10))
    M = np.array([0.1, -0.05, 0.02])
    sim.set_disturbance((0, 0, 0), M)
    J = np.array(c.airframe.inertia_kg_m2)
    np.testing.assert_allclose(sim.derivative()[OMEGA], M / J, rtol=1e-14)
    # with a body rate, J W' = (J W) x W + M
    wb = np.array([0.5, -1.0, 2.0])
    sim.reset(position_ned=(0, 0, -10), omega_frd=wb)
    sim.set_disturbance((0, 0, 0), M)
    np.testing.assert_allclose(sim.derivative()[OMEGA], (np.cross(J * wb, wb) + M) / J, rtol=1e-13)


def test_torque_free_rotation_conserves_momentum_and_energy(cfg):
    # asymmetric body about a non-principal axis: Omega precesses, L (world) and T are invariant
    c = vacuum(cfg, inertia_kg_m2=(0.02, 0.03, 0.05))
    sim = Simulator(c, ground=False)
    w0 = np.array([1.0, 0.8, 2.0])
    sim.reset(position_ned=(0, 0, -10), quat=euler_to_quat(0.2, 0.1, -0.4), omega_frd=w0)
    J = np.array(c.airframe.inertia_kg_m2)

    def invariants(s):
        return quat_to_dcm(s.quat) @ (J * s.omega_frd), 0.5 * np.dot(s.omega_frd, J * s.omega_frd)

    L0, T0 = invariants(sim.state)
    w_seen = []
    for _ in range(100):
        sim.advance(100_000)
        w_seen.append(sim.state.omega_frd)
    L, T = invariants(sim.state)
    assert np.ptp(np.array(w_seen)[:, 0]) > 0.1  # the body rate really moves
    # RK4 local error ~ (|W| dt)^5 / 120 ~ 1e-15 per step, 1e4 steps, plus round-off
    # (measured ~2e-13): 1e-10 leaves margin for other platforms' libm
    assert np.linalg.norm(L - L0) / np.linalg.norm(L0) < 1e-10
    assert abs(T - T0) / T0 < 1e-10
    assert abs(np.linalg.norm(sim.state.quat) - 1.0) < 1e-14


def test_gyroscopic_torque_sign(cfg):
    # rotor 1 (spin +1, a = -e_z at alpha = 0): H = -I_r w e_z; body roll rate p:
    # M = -Omega x H = -(p e_x) x (-I_r w e_z) = -I_r w p e_y
    Ir = cfg.rotor.inertia_kg_m2
    J = np.array(cfg.airframe.inertia_kg_m2)
    w, prate = 900.0, 1.5
    d = {}
    for name, ir in (("with", Ir), ("without", 0.0)):
        sim = Simulator(vacuum(replace(cfg, rotor=dict(inertia_kg_m2=ir))))
        sim.reset(position_ned=(0, 0, -10), omega_frd=(prate, 0, 0), rotor_speed_rad_s=(w, 0, 0, 0))
        d[name] = sim.derivative()[OMEGA]
    np.testing.assert_allclose((d["with"] - d["without"]) * J, [0.0, -Ir * w * prate, 0.0], atol=1e-15)


def test_gyroscopic_torque_cancels_for_counter_rotating_pair(cfg):
    # rotors 1 (CCW) and 3 (CW) at the same speed: sum H = 0 (eq. (5) without spin signs would not cancel)
    res = []
    for ir in (cfg.rotor.inertia_kg_m2, 0.0):
        sim = Simulator(vacuum(replace(cfg, rotor=dict(inertia_kg_m2=ir))))
        sim.reset(position_ned=(0, 0, -10), omega_frd=(0.7, -1.1, 0.4), rotor_speed_rad_s=(800, 0, 800, 0))
        res.append(sim.derivative()[OMEGA])
    np.testing.assert_allclose(res[0], res[1], atol=1e-15)


# ------------------------------------------------------------------ actuators
def test_motor_first_order_lag(cfg):
    sim = Simulator(cfg)
    tau = cfg.rotor.time_constant_s
    sim.command([1000.0, 500.0, 0.0, 100.0], [0] * 4)
    for k in range(1, 6):
        sim.advance(10_000)
        t = 0.01 * k
        np.testing.assert_allclose(sim.state.rotor_speed_rad_s, np.array([1000, 500, 0, 100]) * (1 - math.exp(-t / tau)), rtol=1e-7)


def test_motor_command_clipped(cfg):
    sim = Simulator(cfg)
    sim.command([1e6, -50.0, 100.0, 100.0], [0] * 4)
    m, _ = sim.command_setpoints
    np.testing.assert_array_equal(m, [cfg.rotor.max_speed_rad_s, 0.0, 100.0, 100.0])
    sim.advance(1_000_000)
    w = sim.state.rotor_speed_rad_s
    assert np.all(w <= cfg.rotor.max_speed_rad_s) and np.all(w >= 0)


def test_servo_slew_limit_then_lag(cfg_limited):
    c = cfg_limited  # +-90 deg, 600 deg/s, tau 30 ms
    sim = Simulator(c)
    rate = math.radians(c.tilt.rate_limit_deg_s)
    sim.command([0] * 4, [math.pi, -math.pi / 2, 0.1, 0.0])  # pi is clipped to +90 deg
    _, t = sim.command_setpoints
    assert t[0] == pytest.approx(math.pi / 2)
    sim.advance(20_000)
    # error/tau = 52 rad/s > 10.5 rad/s limit: pure slew for the first 20 ms
    a = sim.state.tilt_rad
    assert a[0] == pytest.approx(rate * 0.02, rel=1e-12)
    assert a[1] == pytest.approx(-rate * 0.02, rel=1e-12)
    # small step: error/tau = 3.3 rad/s < limit -> first-order lag
    assert a[2] == pytest.approx(0.1 * (1 - math.exp(-0.02 / c.tilt.time_constant_s)), rel=1e-7)
    sim.advance(1_000_000)
    np.testing.assert_allclose(sim.state.tilt_rad, [math.pi / 2, -math.pi / 2, 0.1, 0.0], atol=1e-9)


def test_unlimited_tilt_wraps_the_short_way(cfg):
    sim = Simulator(cfg)
    a0 = math.radians(170.0)
    sim.reset(tilt_rad=[a0, 0, 0, 0])
    sim.command([0] * 4, [math.radians(-170.0), 0, 0, 0])  # 20 deg away through +-180
    seen = []
    for _ in range(1000):
        sim.advance(1000)
        seen.append(sim.state.tilt_rad[0])
    seen = np.array(seen)
    assert np.all(seen > -math.pi) and np.all(seen <= math.pi)
    assert np.all(np.abs(seen) >= math.radians(169.9))  # never swept through 0
    assert seen[-1] == pytest.approx(math.radians(-170.0), abs=1e-6)


def test_nonfinite_command_never_poisons_the_state(cfg):
    sim = Simulator(cfg)
    sim.command([600.0] * 4, [0.1] * 4)
    n = sim.command([np.nan, 700.0, np.inf, 700.0], [0.2, np.nan, 0.2, -np.inf])
    assert n == 4 and sim.nonfinite_commands == 4
    m, t = sim.command_setpoints
    np.testing.assert_array_equal(m, [600.0, 700.0, 600.0, 700.0])
    np.testing.assert_array_equal(t, [0.2, 0.1, 0.2, 0.1])
    sim.advance(100_000)
    s = sim.state
    assert all(np.all(np.isfinite(v)) for v in (s.position_ned, s.velocity_ned, s.quat, s.omega_frd, s.rotor_speed_rad_s, s.tilt_rad))


def test_bad_command_shape_and_period(cfg):
    sim = Simulator(cfg)
    with pytest.raises(ValueError):
        sim.command([1, 2, 3], [0] * 4)
    with pytest.raises(ValueError):
        sim.advance(1500)
    with pytest.raises(ValueError):
        Simulator(cfg, physics_rate_hz=3000.0)  # 333.3 us is not whole


# ------------------------------------------------------------------ ground
def test_resting_on_ground_with_idle_motors(cfg):
    sim = Simulator(cfg)
    idle = 0.15 * cfg.rotor.max_speed_rad_s
    sim.command([idle] * 4, [0.3, -0.3, 0.5, 0.2])  # idle thrust, tilted: lateral force, no lift
    for _ in range(100):
        sim.advance(100_000)
        s = sim.state
        assert s.on_ground
        assert np.all(s.position_ned == 0.0) and np.all(s.velocity_ned == 0.0) and np.all(s.omega_frd == 0.0)
    assert sim.time_us == 10_000_000
    np.testing.assert_array_equal(s.quat, [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(s.specific_force_frd, [0, 0, -cfg.environment.gravity_m_s2], atol=1e-15)


def test_takeoff_only_when_thrust_exceeds_weight(cfg):
    w = hover_speed(cfg)
    sim = Simulator(cfg)
    sim.command([0.98 * w] * 4, [0] * 4)
    sim.advance(2_000_000)
    assert sim.state.on_ground and sim.state.position_ned[2] == 0.0
    sim.command([1.1 * w] * 4, [0] * 4)
    sim.advance(1_000_000)
    s = sim.state
    assert not s.on_ground and s.position_ned[2] < -0.1 and s.velocity_ned[2] < 0


def test_soft_landing_without_bounce(cfg):
    w = hover_speed(cfg)
    sim = Simulator(cfg)
    sim.reset(position_ned=(0, 0, -1.0), quat=euler_to_quat(0.05, -0.03, 0.7), rotor_speed_rad_s=[0.97 * w] * 4)
    for _ in range(400):
        sim.advance(10_000)
        if sim.state.on_ground:
            break
    assert sim.state.on_ground
    assert 0.0 < sim.last_touchdown_speed_m_s < 3.0
    for _ in range(200):  # thrust still below weight: stays down, no bounce
        sim.advance(10_000)
        s = sim.state
        assert s.on_ground and s.position_ned[2] == 0.0 and np.all(s.velocity_ned == 0.0)
    roll, pitch = s.quat[1], s.quat[2]
    assert abs(roll) < 1e-12 and abs(pitch) < 1e-12  # settled level, yaw kept
    assert 2 * math.atan2(s.quat[3], s.quat[0]) == pytest.approx(0.7, abs=1e-9)


def test_no_ground_option(cfg):
    sim = Simulator(cfg, ground=False)
    sim.advance(500_000)
    assert not sim.state.on_ground and sim.state.position_ned[2] > 1.0


# ------------------------------------------------------------------ misc
def test_state_is_a_copy(cfg):
    sim = Simulator(cfg)
    s = sim.state
    s.position_ned[2] = 5.0
    s.quat[0] = 0.0
    assert sim.state.position_ned[2] == 0.0 and sim.state.quat[0] == 1.0


def test_same_seed_same_trajectory(cfg):
    from tiltsil.vehicle_model.wind import TurbulentWind

    def run(seed):
        rng = np.random.default_rng(seed)
        sim = Simulator(cfg, rng=rng, wind=TurbulentWind(rng, mean_ned=(-2, 1, 0)))
        w = hover_speed(cfg)
        out = []
        for k in range(300):
            sim.command(w * (1.05 + 0.02 * np.sin([k * 0.1, k * 0.2, k * 0.3, k * 0.4])), 0.1 * np.cos([k * 0.05] * 4))
            sim.advance(4000)
            out.append(np.concatenate([sim.state.to_vector(), sim.state.specific_force_frd]))
        return np.array(out)

    a, b, c = run(7), run(7), run(8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_simulate_into_equals_simulate_bit_for_bit(cfg):
    """The buffer form a compiled loop may call every tick gives simulate's numbers, on the
    ground (lift-off), in the air and through a touchdown."""
    sim = Simulator(cfg)
    x0, u, prm, dt, *_ = sim.loop_handle()
    w = math.sqrt(cfg.weight_n / (4 * cfg.kf))
    for speed, steps, grounded in ((1.05 * w, 300, True), (0.98 * w, 40, False), (0.2 * w, 2000, False)):
        u[0:4] = speed
        u[4:8] = [0.1, -0.1, 0.05, 0.0]
        xa = x0.copy()
        if not grounded:
            xa[2] = -0.5  # 0.5 m up, falling or hovering
        xb = xa.copy()
        oa = dyn.simulate(xa, u, prm, dt, steps, True, grounded)
        out, work = np.full(5, np.nan), np.full((7, len(xa)), np.nan)
        ob = dyn.simulate_into(xb, u, prm, dt, steps, True, grounded, out, work)
        assert ob is out or np.shares_memory(ob, out)
        assert xa.tobytes() == xb.tobytes() and oa.tobytes() == ob.tobytes()
