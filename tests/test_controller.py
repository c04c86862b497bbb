"""The paper's two-loop controller on the real simulator and allocator."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tiltsil.autopilot.controller import ControllerLimits, FullPoseController, PoseSetpoint
from tiltsil.config import load_vehicle
from tiltsil.frames import euler_to_quat, quat_angle
from tiltsil.vehicle_model.simulator import Simulator

ROOT = Path(__file__).resolve().parents[1]
PIL = ROOT / "configs" / "paper_pil.toml"
CTRL_US = 4000


@pytest.fixture(scope="module")
def cfg():
    return load_vehicle(PIL)


def _fly(cfg, seconds, setpoint_fn, start=(0.0, 0.0, -5.0), limits=None, quat=(1.0, 0.0, 0.0, 0.0)):
    """Hovering start in the air (rotors at hover speed), closed loop for ``seconds``."""
    sim = Simulator(cfg, rng=np.random.default_rng(0), physics_rate_hz=1000.0)
    w_hover = math.sqrt(cfg.weight_n / 4.0 / cfg.kf)
    sim.reset(position_ned=start, quat=quat, rotor_speed_rad_s=(w_hover,) * 4)
    ctrl = FullPoseController(cfg, limits=limits)
    log = []
    for k in range(int(seconds * 1e6 / CTRL_US)):
        st = sim.state
        sp = setpoint_fn(st.time_us * 1e-6)
        out = ctrl.update(st.time_us, st, sp)
        sim.command(out.motor_speed_rad_s, out.tilt_rad)
        sim.advance(CTRL_US)
        log.append((st.time_us * 1e-6, st.position_ned.copy(), quat_angle(st.quat, sp.quat), out))
    return sim, log


def test_hover_holds(cfg):
    sp = PoseSetpoint(np.array([0.0, 0.0, -5.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    sim, log = _fly(cfg, 5.0, lambda t: sp)
    st = sim.state
    assert np.linalg.norm(st.position_ned - sp.position_ned) < 0.02
    assert max(e for _, _, e, _ in log) < math.radians(0.5)
    thrust = log[-1][3].allocation.thrust_n
    assert np.allclose(thrust, cfg.weight_n / 4.0, rtol=0.02)  # each rotor carries m g / 4


def test_attitude_step_settles_while_position_holds(cfg):
    """A 30 deg roll + 20 deg pitch step at a fixed position: the attitude settles (Table II
    gives a ~1 rad/s attitude loop) and the position barely moves -- independence."""
    q_d = euler_to_quat(math.radians(30.0), math.radians(20.0), 0.0)
    p_d = np.array([0.0, 0.0, -5.0])
    sim, log = _fly(cfg, 12.0, lambda t: PoseSetpoint(p_d, q_d))
    errs = np.array([e for _, _, e, _ in log])
    t = np.array([x[0] for x in log])
    assert math.degrees(errs[t > 10.0].max()) < 0.5
    pos_dev = max(np.linalg.norm(p - p_d) for _, p, _, _ in log)
    assert pos_dev < 0.2


def test_position_step_with_tilted_attitude(cfg):
    """A 3 m move while holding roll = pitch = 30 deg: the attitude stays within a few degrees
    and the vehicle arrives -- position and attitude are controlled independently."""
    q_d = euler_to_quat(math.radians(30.0), math.radians(30.0), 0.0)
    p0 = np.array([0.0, 0.0, -5.0])
    p1 = np.array([3.0, 0.0, -5.0])
    sim, log = _fly(cfg, 22.0, lambda t: PoseSetpoint(p0 if t < 6.0 else p1, q_d), quat=q_d)
    t = np.array([x[0] for x in log])
    errs = np.degrees([e for _, _, e, _ in log])
    assert errs[t > 1.0].max() < 8.0  # the deviation peaks when the position changes (Fig. 7)
    assert errs[t > 18.0].max() < 1.0
    assert np.linalg.norm(sim.state.position_ned - p1) < 0.1


@pytest.mark.parametrize("push_n, box", [(0.8, "envelope_box"), (2.0, "px4"), (2.0, "none")])
def test_disturbance_observer_rejects_a_constant_force(cfg, push_n, box):
    """A body-frame push: the observer + integrator bring the position back. With the
    envelope box the push must be within eps = 1 N (the controller's authority is the
    envelope's margin, eq. (14)); a 2 N push is rejected with PX4's limiter (the default) or none."""
    sp = PoseSetpoint(np.array([0.0, 0.0, -5.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    sim = Simulator(cfg, rng=np.random.default_rng(0))
    w_hover = math.sqrt(cfg.weight_n / 4.0 / cfg.kf)
    sim.reset(position_ned=(0.0, 0.0, -5.0), rotor_speed_rad_s=(w_hover,) * 4)
    sim.set_disturbance(force_frd_n=(push_n, 0.0, 0.0), moment_frd_nm=(0.0, 0.05, 0.0))
    ctrl = FullPoseController(cfg, limits=ControllerLimits(force_limit=box))
    for _ in range(int(25e6 / CTRL_US)):
        st = sim.state
        out = ctrl.update(st.time_us, st, sp)
        sim.command(out.motor_speed_rad_s, out.tilt_rad)
        sim.advance(CTRL_US)
    assert np.linalg.norm(sim.state.position_ned - sp.position_ned) < 0.05
    assert abs(out.force_disturbance_ned[0] - push_n) < 0.3  # the observer found the push


def test_update_is_deterministic(cfg):
    sp = PoseSetpoint(np.array([1.0, 0.0, -5.0]), euler_to_quat(0.3, 0.0, 0.0))

    def run():
        _, log = _fly(cfg, 1.0, lambda t: sp)
        return np.concatenate([np.r_[o.wrench_frd, o.motor_speed_rad_s, o.tilt_rad] for *_, o in log])

    assert np.array_equal(run(), run())


def test_model_and_measured_derivative_agree_on_the_simulator(cfg):
    """The default model-based D term and a differentiated-gyro D term give the same flight
    on the simulator (with its actuator lags); see the controller docstring."""
    q_d = euler_to_quat(0.5, 0.35, 0.2)
    sp = PoseSetpoint(np.array([0.0, 0.0, -5.0]), q_d)
    _, a = _fly(cfg, 6.0, lambda t: sp)
    _, b = _fly(cfg, 6.0, lambda t: sp, limits=ControllerLimits(derivative="measured"))
    ea = np.degrees([x[2] for x in a])
    eb = np.degrees([x[2] for x in b])
    assert np.abs(ea - eb).max() < 1.0
    assert ea[-1] < 3.0 and eb[-1] < 3.0


def test_bad_derivative_mode(cfg):
    with pytest.raises(ValueError):
        FullPoseController(cfg, limits=ControllerLimits(derivative="nope"))


def test_envelope_box_never_saturates_a_14m_move(cfg):
    """force_limit = "envelope_box" (eq. (14)): at roll = pitch = 45 deg, inside the PIL
    vehicle's envelope, a 14 m diagonal position step is flown with the manoeuvring force
    clipped to +-eps and the moment to +-gamma per body axis, so the allocator never saturates;
    without the box the same step saturates it."""
    from tiltsil.allocator.feasibility import required_chi

    phi = math.radians(45.0)
    assert float(required_chi(cfg, phi, phi)) <= cfg.max_thrust_n / cfg.weight_n  # inside the envelope
    q_d = euler_to_quat(phi, phi, 0.0)
    p0 = np.array([0.0, 0.0, -5.0])
    p1 = np.array([10.0, 10.0, -5.0])  # |p1 - p0| = 14.1 m

    def sp(t):
        return PoseSetpoint(p0 if t < 2.0 else p1, q_d)

    sim, log = _fly(cfg, 30.0, sp, quat=q_d, limits=ControllerLimits(force_limit="envelope_box"))
    gam = cfg.envelope.moment_margin_nm
    assert not any(o.allocation.saturated for *_, o in log)
    assert max(o.allocation.demand_ratio for *_, o in log) <= 1.0
    for _, _, _, o in log:  # the demanded wrench is inside the box of eq. (14)
        assert np.all(np.abs(o.wrench_frd[3:]) <= gam + 1e-12)
    assert np.linalg.norm(sim.state.position_ned - p1) < 3.0  # on its way / arrived
    _, log_off = _fly(cfg, 6.0, sp, quat=q_d, limits=ControllerLimits(force_limit="none"))
    assert any(o.allocation.saturated for *_, o in log_off)


def test_attitude_settling_time_from_the_closed_loop_poles(cfg):
    """Table II's roll loop: (J+Kd) s^3 + (Kp+Kd Kp2) s^2 + (Kp Kp2+Ki) s + Ki Kp2 with J = 0.025,
    Kp = Ki = Kd = 0.2, Kp2 = 1 -> poles -0.90 and -0.44 +- 0.89j; 2 % settling 4/0.44 s."""
    from tiltsil.autopilot.controller import attitude_settling_time_s

    r = np.roots([0.225, 0.4, 0.4, 0.2])
    assert sorted(np.round(r.real, 2)) == [-0.9, -0.44, -0.44]
    assert attitude_settling_time_s(cfg) == pytest.approx(4.0 / np.min(np.abs(r.real)), rel=1e-9)


def test_default_force_limit_is_px4_and_a_bad_one_is_refused(cfg):
    assert cfg.controller.force_limit == "px4"
    assert FullPoseController(cfg).force_limit == "px4"
    with pytest.raises(ValueError, match="force_limit = 'nope'"):
        FullPoseController(cfg, limits=ControllerLimits(force_limit="nope"))


def test_box_bends_a_held_attitude_move_and_px4_does_not(cfg):
    """The mechanism of the issue-14 altitude swing, on a raw 8 m offboard step at roll = pitch
    = 45 deg: the per-body-axis clip of eq. (14)'s box turns a horizontal demand into a vertical
    force (the altitude moves by metres); PX4's world-frame limiter keeps the force's direction
    and the altitude holds within 0.3 m."""
    phi = math.radians(45.0)
    q_d = euler_to_quat(phi, phi, 0.0)
    p0, p1 = np.array([0.0, 0.0, -5.0]), np.array([8.0, 0.0, -5.0])

    def sp(t):
        return PoseSetpoint(p0 if t < 1.0 else p1, q_d)

    dev = {}
    for fl in ("envelope_box", "px4"):
        _, log = _fly(cfg, 14.0, sp, quat=q_d, limits=ControllerLimits(force_limit=fl))
        dev[fl] = max(abs(p[2] + 5.0) for _, p, _, _ in log)
    assert dev["px4"] < 0.3
    assert dev["envelope_box"] > 3 * dev["px4"]
