"""PX4's AUTO setpoint shaping (autopilot.setpoint_shaping): limits, arrival, analytic profiles,
and a held-attitude move that keeps its altitude on a vehicle and mission of these tests' own."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tiltsil.autopilot import setpoint_shaping as ss
from tiltsil.config import PositionControl

DT_US = 4000
PC = PositionControl()  # PX4 v1.15 defaults


def _run(target, seconds=30.0, pc=PC, start=(0.0, 0.0, 0.0), takeoff=False, follow=True):
    """The trajectory toward ``target`` with the vehicle on it (``follow``: no time stretch)."""
    lim = ss.limits_vector(pc)
    traj = np.zeros(ss.NTRAJ)
    ss.traj_reset(traj, np.array(start, float), np.zeros(3), np.zeros(3))
    out = np.zeros(9)
    tgt = np.array(target, float)
    rows = []
    for k in range(int(seconds * 1e6 / DT_US)):
        pos = out[0:3].copy() if (follow and k) else np.array(start, float)
        ss.auto_setpoint(traj, lim, tgt, pos, k * DT_US, takeoff, out)
        rows.append(out.copy())
    r = np.array(rows)
    return r[:, 0:3], r[:, 3:6], r[:, 6:9]


@pytest.mark.parametrize("target", [(10.0, 0.0, 0.0), (10.0, 10.0, -5.0), (-3.0, 8.0, 4.0), (0.0, 0.0, -5.0), (40.0, -7.0, 0.0)])
def test_limits_respected_and_target_reached(target):
    p, v, a = _run(target)
    jerk = np.diff(a, axis=0) / (DT_US * 1e-6)
    tol = 1e-9
    # re-planned every tick and time-synchronised to the slowest axis, an axis may arrive at its
    # speed with a little acceleration left (as PX4's VelocitySmoothing): within 0.5 %
    assert np.hypot(v[:, 0], v[:, 1]).max() <= PC.MPC_XY_CRUISE * 1.005
    assert v[:, 2].min() >= -PC.MPC_Z_V_AUTO_UP * 1.005 and v[:, 2].max() <= PC.MPC_Z_V_AUTO_DN * 1.005
    # PX4 limits each horizontal axis (PositionSmoothing::setMaxAccelerationXY per axis)
    assert np.abs(a[:, :2]).max() <= PC.MPC_ACC_HOR + tol
    assert a[:, 2].min() >= -PC.MPC_ACC_UP_MAX - tol and a[:, 2].max() <= PC.MPC_ACC_DOWN_MAX + tol
    assert np.abs(jerk).max() <= PC.MPC_JERK_AUTO * (1 + 1e-6)
    tgt = np.array(target)
    assert np.linalg.norm(p[-1] - tgt) < 1e-3 and np.linalg.norm(v[-1]) < 1e-3
    d = tgt / np.linalg.norm(tgt)
    assert ((p @ d) - np.linalg.norm(tgt)).max() < 1e-6  # no overshoot along the move
    cross = np.linalg.norm(p - np.outer(p @ d, d), axis=1)
    assert cross.max() < 0.15  # the axes are time-synchronised: close to the straight line


def test_single_axis_move_starts_on_the_analytic_jerk_phase_and_cruises():
    """Rest-to-rest along x, 40 m: the first phase is the analytic jerk phase x = j t^3 / 6,
    v = j t^2 / 2, a = j t up to t = a_max / j; then a constant a_max; then the cruise speed
    exactly; and no profile within the limits is faster than the analytic minimum time
    T* = 2 (v/a + a/j) + (D - v (v/a + a/j)) / v."""
    D = 40.0
    p, v, a = _run((D, 0.0, 0.0), seconds=40.0)
    j, am, vc = PC.MPC_JERK_AUTO, PC.MPC_ACC_HOR, PC.MPC_XY_CRUISE
    t = np.arange(len(p)) * DT_US * 1e-6
    ph1 = t <= am / j
    assert np.allclose(p[ph1, 0], j * t[ph1] ** 3 / 6, atol=1e-12, rtol=1e-9)
    assert np.allclose(v[ph1, 0], j * t[ph1] ** 2 / 2, atol=1e-12, rtol=1e-9)
    assert np.allclose(a[ph1, 0], j * t[ph1], atol=1e-12, rtol=1e-9)
    ph2 = (t > am / j + 1e-9) & (t < vc / am - 1e-9)  # constant acceleration until v = vc - a^2/(2j)
    assert np.allclose(a[ph2, 0], am, rtol=1e-9)
    t_acc = vc / am + am / j
    assert np.isclose(v[(t > t_acc + 0.01) & (t < t_acc + 1.0), 0], vc, rtol=1e-9).all()
    t_star = 2 * t_acc + (D - vc * t_acc) / vc
    t_reach = t[np.argmax(np.abs(p[:, 0] - D) < 0.3)]  # within a mission's default tolerance
    assert t_star - (0.3 / vc) <= t_reach < t_star + 4.0  # PX4's conservative braking curve costs seconds
    # ... and ends exponentially (v ~ j d / (2 a) near the target: time constant 2 a / j)


def test_max_speed_from_distance_is_a_safe_braking_speed():
    """v(d) never exceeds the speed from which a jerk- and acceleration-limited stop (a
    symmetric S-curve) ends within d, and it is 0 at d = 0 (the stop is at the target)."""
    j, am = 4.0, 3.0
    assert ss.max_speed_from_distance(j, am, 0.0, 0.0) == 0.0
    for d in np.linspace(0.01, 60.0, 50):
        v = ss.max_speed_from_distance(j, am, d, 0.0)
        # exact stopping distance from v at rest acceleration: v/2 (v/a + a/j) if v >= a^2/j,
        # else v sqrt(v/j)
        stop = v / 2 * (v / am + am / j) if v >= am * am / j else v * math.sqrt(v / j)
        assert stop <= d + 1e-9
    assert ss.max_speed_from_distance(j, am, 1.0, 2.0) == 2.0  # never below the arrival speed


def test_takeoff_uses_the_takeoff_climb_limits():
    p, v, a = _run((0.0, 0.0, -5.0), takeoff=True)
    assert v[:, 2].min() >= -PC.MPC_TKO_SPEED - 1e-9
    assert a[:, 2].min() >= -PC.MPC_TKO_SPEED / PC.MPC_TKO_RAMP_T - 1e-9
    assert abs(p[-1, 2] + 5.0) < 1e-3


def test_time_stretch_stops_the_trajectory_while_the_vehicle_lags():
    """A vehicle that stays at the start: the trajectory runs ahead until the lag reaches
    MPC_XY_ERR_MAX, then stops (time stretch 0)."""
    p, v, a = _run((30.0, 0.0, 0.0), seconds=20.0, follow=False)
    assert np.abs(p[:, 0]).max() <= PC.MPC_XY_ERR_MAX + 0.05
    assert np.abs(p[-1, 0] - p[-100, 0]) < 1e-9


VEHICLE = """name = "heavy_x"
description = "tests' own: heavier, longer arms, 0.62 m g rotors"
[airframe]
mass_kg = 3.4
inertia_kg_m2 = [0.06, 0.07, 0.11]
arm_length_m = 0.3
reference_area_m2 = 0.2
aero_drag_coefficient = 0.3
linear_drag_kg_s = 0.05
max_speed_m_s = 10.0
max_body_rate_rad_s = 2.0
[rotor]
km_over_kf_m = 0.02
max_speed_rad_s = 1100.0
max_thrust_to_weight = 0.62
inertia_kg_m2 = 2e-5
[tilt]
range_deg = 180.0
"""

MISSION = """name = "held_tilt_move"
vehicle = "{vehicle}"
seed = 3
duration_limit_s = 70
[[steps]]
kind = "attitude_step"
roll_deg = 35
pitch_deg = -40
yaw_deg = 20
[[steps]]
kind = "takeoff"
altitude_m = 4.0
[[steps]]
kind = "hold"
seconds = 12.0
[[steps]]
kind = "goto"
position_ned_m = [-6.0, 9.0, -4.0]
[[steps]]
kind = "hold"
seconds = 8.0
"""


def test_held_attitude_move_keeps_its_altitude_on_another_vehicle(tmp_path):
    """The paper's claim, independence, on a vehicle and mission of this test's own: a 10.8 m
    move at a held (35, -40, 20) deg attitude with the default controller (PX4 AUTO shaping,
    world-frame force limit): altitude within 0.3 m during the move, overshoot <= 10 %,
    verdict tracked. With eq. (14)'s per-body-axis box the same move swings the altitude."""
    import dataclasses

    from tiltsil.missions.runner import fly
    from tiltsil.missions.schema import load_mission

    (tmp_path / "heavy_x.toml").write_text(VEHICLE)
    (tmp_path / "m.toml").write_text(MISSION.format(vehicle=tmp_path / "heavy_x.toml"))
    m = load_mission(tmp_path / "m.toml")
    assert m.setpoints == "auto" and m.vehicle.controller.force_limit == "px4"

    def figures(mission):
        r = fly(mission, None, plots=False, record=False)
        d = r.data
        gi = 3
        mv = d["step"] == gi
        pos = d["pos"]
        start, tgt = pos[np.where(mv)[0][0]], np.array(mission.steps[gi].position_ned_m)
        u = (tgt - start) / np.linalg.norm(tgt - start)
        after = d["step"] >= gi
        over = ((pos[after] - start) @ u).max() - np.linalg.norm(tgt - start)
        return r, np.abs(pos[mv, 2] - tgt[2]).max(), over / np.linalg.norm(tgt - start)

    r, alt, over = figures(m)
    assert ("goto", "done") in [(e.kind, e.event) for e in r.events]
    assert alt <= 0.3, alt
    assert over <= 0.10, over
    assert r.summary.verdict == "tracked", r.summary.verdict_reasons
    box = dataclasses.replace(m, vehicle=dataclasses.replace(m.vehicle, controller=dataclasses.replace(m.vehicle.controller, force_limit="envelope_box")))
    _, alt_box, _ = figures(box)
    assert alt_box > 2 * alt


def test_autopilot_hook_shapes_auto_modes_and_passes_offboard_through():
    """tiltsil autopilot (autopilot.auto_shaping): a take-off in AUTO becomes PX4's take-off
    trajectory (climb <= MPC_TKO_SPEED, accel <= MPC_TKO_SPEED / MPC_TKO_RAMP_T, with
    velocity/acceleration feed-forwards); an offboard position step reaches the controller as
    sent (PX4 runs no flight task in OFFBOARD)."""
    from tiltsil.autopilot import commander as cm
    from tiltsil.autopilot.auto_shaping import AutoShaper
    from tiltsil.autopilot.estimate import StateEstimate
    from tiltsil.autopilot.params import ParamStore
    from tiltsil.config import load_vehicle

    cfg = load_vehicle("paper_pil")
    p = ParamStore(cfg)
    p.set("MIS_TAKEOFF_ALT", 5.0)
    c = cm.Commander(p)
    hook = AutoShaper(cfg, p)
    e = StateEstimate()
    e.position_ned, e.velocity_ned, e.quat, e.on_ground = np.array([1.0, 2.0, 0.0]), np.zeros(3), np.array([1.0, 0, 0, 0]), True
    assert c.arm(0, e, ready=True) == cm.ACCEPTED
    assert c.takeoff(4000, e) == cm.ACCEPTED
    vz, az = [], []
    for k in range(2, 3000):
        t = k * 4000
        sp = hook.apply(t, c, e, c.step(t, e))
        if sp is None:
            continue
        e.position_ned = sp.position_ned.copy()  # a vehicle on its setpoint
        e.on_ground = False
        vz.append(sp.velocity_ned[2])
        az.append(sp.accel_ned[2])
    assert min(vz) >= -p["MPC_TKO_SPEED"] * 1.005 and min(vz) < -0.9 * p["MPC_TKO_SPEED"]
    assert min(az) >= -p["MPC_TKO_SPEED"] / cfg.position_control.MPC_TKO_RAMP_T - 1e-9
    assert abs(e.position_ned[2] + 5.0) < 0.05 and np.allclose(e.position_ned[:2], [1.0, 2.0])
    # offboard: the step as sent, no feed-forwards added
    c.offboard_position(t + 4000, pos=[9.0, -3.0, -6.0], yaw=0.0)
    assert c.set_mode(t + 4000, e, cm.MAIN_OFFBOARD, 0) == cm.ACCEPTED
    raw = c.step(t + 8000, e)
    sp = hook.apply(t + 8000, c, e, raw)
    assert sp is raw and np.allclose(sp.position_ned, [9.0, -3.0, -6.0]) and getattr(sp, "accel_ned", None) is None
