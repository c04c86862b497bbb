"""Commander state machine and parameter store (pure logic, sim time), and the CLI's process
behaviour (--help, --json status at exit, SIGINT / SIGTERM)."""

from __future__ import annotations

import json
import math
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tiltsil.autopilot import commander as cm
from tiltsil.autopilot.estimate import StateEstimate
from tiltsil.autopilot.params import MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32, ParamStore, float_bits_of_int
from tiltsil.config import load_vehicle
from tiltsil.frames import euler_to_quat

ROOT = Path(__file__).resolve().parent.parent
CFG = load_vehicle(ROOT / "configs" / "paper_pil.toml")


def est(z=0.0, on_ground=True, v=(0, 0, 0), yaw=0.0):
    s = StateEstimate()
    s.position_ned = np.array([1.0, 2.0, z])
    s.velocity_ned = np.array(v, dtype=float)
    s.quat = euler_to_quat(0.0, 0.0, yaw)
    s.on_ground = on_ground
    return s


def test_params_px4_names_types_and_gains():
    p = ParamStore(CFG)
    for n in ("MIS_TAKEOFF_ALT", "SYS_HITL", "CAL_GYRO0_ID", "CAL_ACC0_ID", "CAL_MAG0_ID", "COM_OF_LOSS_T"):
        assert n in p
    assert p.get_param("SYS_HITL").type == MAV_PARAM_TYPE_INT32
    assert p.get_param("MIS_TAKEOFF_ALT").type == MAV_PARAM_TYPE_REAL32
    assert all(len(n) <= 16 for n in p.names())
    # Table II gains come from the config and go back into a config
    assert p["TS_RATE_KP_Z"] == CFG.controller.rate_kp[2]
    p.set("TS_POS_KP_Y", 1.7)
    assert p.controller_config(CFG).controller.position_kp == (CFG.controller.position_kp[0], 1.7, CFG.controller.position_kp[2])
    # bytewise int32 on the wire
    gp = p.get_param("CAL_GYRO0_ID")
    assert p.from_wire(gp, p.wire_value(gp), MAV_PARAM_TYPE_INT32) == gp.value
    assert p.from_wire(p.get_param("SYS_HITL"), float_bits_of_int(1), MAV_PARAM_TYPE_INT32) == 1
    assert p.set("NO_SUCH_PARAM", 1) is None
    assert p.set("MIS_TAKEOFF_ALT", math.nan) is None


def test_takeoff_climbs_at_tko_speed_then_holds():
    p = ParamStore(CFG)
    p.set("MIS_TAKEOFF_ALT", 5.0)
    c = cm.Commander(p)
    e = est()
    assert c.takeoff(0, e) == cm.DENIED  # disarmed
    assert c.arm(0, e, ready=True) == cm.ACCEPTED
    assert c.step(4000, e) is None  # armed on the ground in Hold: motors idle
    assert c.takeoff(4000, e) == cm.ACCEPTED and c.mode_name == "TAKEOFF"
    sp = c.step(1_004_000, est(z=-1.0, on_ground=False))
    assert sp.position_ned[2] == pytest.approx(-1.5)  # 1 s at MPC_TKO_SPEED 1.5 m/s
    assert sp.velocity_ned[2] == pytest.approx(-1.5)
    assert np.allclose(sp.position_ned[:2], [1, 2]) and np.allclose(sp.quat, [1, 0, 0, 0])
    assert c.landed_state(e) == cm.LANDED_TAKEOFF
    c.step(2_000_000, est(z=-4.9, on_ground=False))
    assert c.mode_name == "HOLD"
    sp = c.step(2_004_000, est(z=-4.8, on_ground=False))
    assert np.allclose(sp.position_ned, [1, 2, -5])
    assert c.disarm(2_004_000, est(z=-4.8, on_ground=False)) == cm.DENIED  # in the air
    assert c.landed_state(est(z=-4.8, on_ground=False)) == cm.LANDED_IN_AIR


def test_land_descends_detects_landing_and_disarms():
    p = ParamStore(CFG)
    c = cm.Commander(p)
    c.arm(0, est(), True)
    c.takeoff(0, est())
    c.step(4000, est(z=-3.0, on_ground=False))
    assert c.land(8000, est(z=-3.0, on_ground=False)) == cm.ACCEPTED
    sp = c.step(1_008_000, est(z=-2.5, on_ground=False))
    assert sp.position_ned[2] == pytest.approx(-3.0 + 0.7)  # MPC_LAND_SPEED 0.7 m/s
    t = 1_008_000
    while c.armed and t < 10_000_000:
        t += 4000
        c.step(t, est(z=0.0, on_ground=True))
    assert not c.armed
    landed = [tt for tt, ev in c.events if ev == "landed"][0]
    disarmed = [tt for tt, ev in c.events if ev.startswith("disarmed")][0]
    assert disarmed - landed == pytest.approx(2_000_000, abs=4000)  # COM_DISARM_LAND


def test_offboard_full_pose_sticky_and_timeout():
    p = ParamStore(CFG)
    c = cm.Commander(p)
    e = est(z=-3.0, on_ground=False, yaw=0.4)
    c.arm(0, est(), True)
    assert c.set_mode(0, e, cm.MAIN_OFFBOARD, 0) == cm.DENIED  # no setpoint yet
    c.offboard_position(10_000, pos=[5, 6, -7], yaw=0.2)
    assert c.set_mode(10_000, e, cm.MAIN_OFFBOARD, 0) == cm.ACCEPTED
    sp = c.step(14_000, e)
    assert np.allclose(sp.position_ned, [5, 6, -7]) and np.allclose(sp.quat, euler_to_quat(0, 0, 0.2))
    q30 = euler_to_quat(math.radians(30), 0, 0)
    c.offboard_attitude(20_000, q30)
    sp = c.step(24_000, e)
    assert np.allclose(sp.position_ned, [5, 6, -7]) and np.allclose(sp.quat, q30)  # both together
    c.offboard_position(30_000, pos=[1, 1, -2], yaw=1.0)  # new position: attitude keeps its value
    sp = c.step(34_000, e)
    assert np.allclose(sp.position_ned, [1, 1, -2]) and np.allclose(sp.quat, q30)
    c.offboard_attitude(40_000, [1, 0, 0, 0])  # new attitude: position keeps its value
    sp = c.step(44_000, e)
    assert np.allclose(sp.position_ned, [1, 1, -2]) and np.allclose(sp.quat, [1, 0, 0, 0])
    # velocity-only targets move the position setpoint
    c.offboard_position(50_000, vel=[1.0, 0.0, 0.0])
    sp = c.step(1_050_000, e)
    assert sp.position_ned[0] == pytest.approx(2.0, abs=0.01)
    # no setpoint for > COM_OF_LOSS_T (1 s): Hold at the current position, level, current yaw
    t = 1_050_000
    while c.mode_name == "OFFBOARD":
        t += 4000
        sp = c.step(t, e)
    assert 1_000_000 < t - 50_000 <= 1_004_000  # last setpoint at 50 ms; lost after COM_OF_LOSS_T
    assert c.mode_name == "HOLD" and c.offboard_losses == 1
    sp = c.step(t + 4000, e)
    assert np.allclose(sp.position_ned, e.position_ned) and np.allclose(sp.quat, euler_to_quat(0, 0, 0.4))


def test_unsupported_modes_denied():
    c = cm.Commander(ParamStore(CFG))
    for main, sub in ((cm.MAIN_MANUAL, 0), (cm.MAIN_ACRO, 0), (cm.MAIN_AUTO, cm.SUB_MISSION), (cm.MAIN_AUTO, cm.SUB_RTL)):
        assert c.set_mode(0, est(), main, sub) == cm.DENIED
    assert c.set_mode(0, est(), cm.MAIN_AUTO, cm.SUB_LOITER) == cm.ACCEPTED
    assert c.custom_mode == (4 << 16) | (3 << 24)


def test_cli_help_and_clean_signals(tmp_path):
    py = [sys.executable, "-m", "tiltsil", "autopilot"]
    out = subprocess.run(py + ["--help"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "--json" in out.stdout and "14540" in out.stdout
    for sig, code in ((signal.SIGTERM, 0), (signal.SIGINT, 130)):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        s.close()
        u = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        u.bind(("127.0.0.1", 0))
        lport = u.getsockname()[1]
        u.close()
        from _procs import Proc

        proc = Proc(["autopilot", "--sim-port", str(port), "--mavsdk-local-port", str(lport), "--qgc-port", "0", "--json"])
        # start-up (the controller compiled and warmed up) done: it now waits for a simulator,
        # serving the GCS face meanwhile
        proc.wait_line("Waiting for simulator", timeout=300)
        got, stdout = proc.stop(sig, timeout=30)
        assert got == code, proc.stderr
        status = json.loads(stdout)
        assert status["exit"] == sig.name and status["sim_connected"] is False and status["sensor_steps"] == 0


def test_every_parameter_has_a_declared_finite_range_and_refuses_outside_it():
    p = ParamStore(CFG)
    for name in p.names():
        prm = p.get_param(name)
        assert math.isfinite(prm.lo) and math.isfinite(prm.hi) and prm.lo <= prm.value <= prm.hi, name
        before = p[name]
        for bad in (math.nan, math.inf, -math.inf, prm.hi + max(1.0, abs(prm.hi)), prm.lo - max(1.0, abs(prm.lo))):
            assert p.set(name, bad) is None and p[name] == before, (name, bad)
    # the examples
    for name, bad in (("MIS_TAKEOFF_ALT", 1e30), ("MPC_TKO_SPEED", -5.0), ("COM_OF_LOSS_T", -1.0)):
        assert p.set(name, bad) is None
    assert p.set("SYS_HITL", 0.5) is None  # not an integer
