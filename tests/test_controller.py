"""The paper's two-loop controller on the real simulator and allocator."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from autopilot.controller import ControllerLimits, FullPoseController, PoseSetpoint
from tiltsil.config import load_vehicle
from tiltsil.frames import euler_to_quat, quat_angle
from vehicle_model.simulator import Simulator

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


def test_disturbance_observer_rejects_a_constant_force(cfg):
    """A 2 N body-frame push: the observer + integrator bring the position back."""
    sp = PoseSetpoint(np.array([0.0, 0.0, -5.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    sim = Simulator(cfg, rng=np.random.default_rng(0))
    w_hover = math.sqrt(cfg.weight_n / 4.0 / cfg.kf)
    sim.reset(position_ned=(0.0, 0.0, -5.0), rotor_speed_rad_s=(w_hover,) * 4)
    sim.set_disturbance(force_frd_n=(2.0, 0.0, 0.0), moment_frd_nm=(0.0, 0.05, 0.0))
    ctrl = FullPoseController(cfg)
    for _ in range(int(25e6 / CTRL_US)):
        st = sim.state
        out = ctrl.update(st.time_us, st, sp)
        sim.command(out.motor_speed_rad_s, out.tilt_rad)
        sim.advance(CTRL_US)
    assert np.linalg.norm(sim.state.position_ned - sp.position_ned) < 0.05
    assert abs(out.force_disturbance_ned[0] - 2.0) < 0.3  # the observer found the push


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
