"""Contract tests of the autopilot's GCS/MAVSDK face, with pymavlink as the ground station.

The simulator side is a tiny stand-in (below) that streams HIL_SENSOR / HIL_GPS /
HIL_STATE_QUATERNION of a vehicle at rest in lockstep; the controller is a stand-in too (these
tests are about the MAVLink contract, not about flying). Everything is loopback, ports are free
ones picked by the OS, and every wait is on sim-time telemetry with a wall-clock safety timeout.
"""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M

from tiltsil.autopilot.params import float_bits_of_int, int_of_float_bits
from tiltsil.autopilot.runner import Autopilot, Ports
from tiltsil.config import load_vehicle

CFG = load_vehicle(Path(__file__).resolve().parent.parent / "configs" / "paper_pil.toml")
HOME = (47.397742, 8.545594, 488.0)




class FakeSim(threading.Thread):
    """Stand-in simulator: TCP server, vehicle at rest at HOME, lockstep at 4 ms steps."""

    def __init__(self, port: int, max_steps: int = 10**9):
        super().__init__(daemon=True)
        self.port = port
        self.max_steps = max_steps
        self.srv = socket.socket()
        self.srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.srv.bind(("127.0.0.1", port))
        self.srv.listen(1)
        self.stop_flag = threading.Event()
        self.answers = []  # (time_usec, mode, flags)
        self.got_hello = []
        self.state_requested = False
        self.steps = 0

    def run(self):
        self.srv.settimeout(10)
        conn, _ = self.srv.accept()
        conn.settimeout(2.0)
        mav = M.MAVLink(None, srcSystem=1, srcComponent=200)
        t = 4000
        try:
            while not self.stop_flag.is_set() and self.steps < self.max_steps:
                frames = [M.MAVLink_hil_sensor_message(t, 0, 0, -9.8, 0, 0, 0, 0.21, 0, 0.42, 955.98, 0, 0, 25, 0x1FFF, 0).pack(mav)]
                if self.steps % 25 == 0:
                    frames.append(M.MAVLink_hil_gps_message(t, 3, int(HOME[0] * 1e7), int(HOME[1] * 1e7), int(HOME[2] * 1000),
                                                            30, 40, 0, 0, 0, 0, 65535, 12).pack(mav))
                if self.state_requested:
                    frames.append(M.MAVLink_hil_state_quaternion_message(
                        t, [1, 0, 0, 0], 0, 0, 0, int(HOME[0] * 1e7), int(HOME[1] * 1e7), int(HOME[2] * 1000),
                        0, 0, 0, 0, 0, 0, 0, 0).pack(mav))
                conn.sendall(b"".join(bytes(f) for f in frames))
                answered = False
                while not answered:
                    data = conn.recv(65536)
                    if not data:
                        return
                    for m in mav.parse_buffer(data) or []:
                        typ = m.get_type()
                        if typ == "HIL_ACTUATOR_CONTROLS":
                            self.answers.append((m.time_usec, m.mode, m.flags, list(m.controls)))
                            answered = True
                        elif typ == "COMMAND_LONG" and m.command == 511 and int(m.param1) == 115:
                            self.state_requested = True
                            self.got_hello.append(("interval", m.param2))
                        elif typ == "HEARTBEAT":
                            self.got_hello.append(("heartbeat", m.autopilot))
                self.steps += 1
                t += 4000
        except (socket.timeout, OSError):
            return
        finally:
            conn.close()
            self.srv.close()


class StandInController:
    """Constant hover-ish output; the GCS contract does not depend on the control law."""

    def __init__(self, cfg):
        self.cfg = cfg

    def reset(self):
        pass

    def update(self, t, est, sp):
        class Out:
            pass

        o = Out()
        o.motor_speed_rad_s = np.full(4, 0.7 * self.cfg.rotor.max_speed_rad_s)
        o.tilt_rad = np.array([0.1, -0.1, 0.2, -0.2])
        o.allocation = type("A", (), {"thrust_n": np.full(4, 5.0)})()
        return o


class Rig:
    def __init__(self, controller_factory=StandInController, **params):
        self.sim_port = free_port(socket.SOCK_STREAM)
        self.gcs_port = free_port(socket.SOCK_DGRAM)
        self.sim = FakeSim(self.sim_port)
        self.sim.start()
        ports = Ports(instance=3, sim_port=self.sim_port, mavsdk_port=self.gcs_port, mavsdk_local_port=free_port(socket.SOCK_DGRAM), qgc_port=0)
        self.ap = Autopilot(CFG, ports, controller_factory=controller_factory)
        for k, v in params.items():
            self.ap.params.set(k, v)
        self.thread = self.ap.start_thread()
        self.gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.gcs_port}", source_system=255, source_component=190,
                                              dialect="common")
        # talk first so the autopilot learns our address, like MAVSDK's heartbeats do
        self.gcs.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        self.hb = self.wait("HEARTBEAT")

    def close(self):
        self.ap.stop()
        self.sim.stop_flag.set()
        self.thread.join(5)
        self.gcs.close()

    def wait(self, typ, cond=lambda m: True, timeout=10.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.gcs.recv_match(type=typ, blocking=True, timeout=0.2)
            if m is not None and m.get_srcSystem() == self.ap.sysid and cond(m):
                return m
        raise AssertionError(f"no {typ} matching within {timeout} s")

    def command(self, cmd, *params, cond_result=None):
        p = list(params) + [0.0] * (7 - len(params))
        self.gcs.mav.command_long_send(self.ap.sysid, 1, cmd, 0, *p)
        return self.wait("COMMAND_ACK", lambda m: m.command == cmd)

    def sim_time_us(self):
        m = self.wait("ATTITUDE_QUATERNION")
        return m.time_boot_ms * 1000

    def wait_sim(self, seconds):
        """Wait until sim time advanced by ``seconds`` (on telemetry)."""
        t0 = self.sim_time_us()
        self.wait("ATTITUDE_QUATERNION", lambda m: m.time_boot_ms * 1000 >= t0 + seconds * 1e6, timeout=30)

    def wait_ready(self):
        self.wait("SYS_STATUS", lambda m: m.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK)


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def test_heartbeat_contents(rig):
    hb = rig.hb
    assert hb.get_srcComponent() == 1
    assert hb.get_srcSystem() == 4  # instance 3 -> sysid 4
    assert hb.autopilot == M.MAV_AUTOPILOT_PX4
    assert hb.type == M.MAV_TYPE_QUADROTOR
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == (4 << 16) | (3 << 24)  # AUTO.LOITER (Hold), PX4's boot mode
    assert hb.mavlink_version == 3


def test_sim_link_hello_and_lockstep_answers(rig):
    rig.wait_sim(0.5)
    sim = rig.sim
    assert ("heartbeat", M.MAV_AUTOPILOT_PX4) in sim.got_hello
    assert ("interval", 4000.0) in sim.got_hello
    ans = list(sim.answers)
    assert len(ans) >= 100
    times = [a[0] for a in ans]
    assert times == list(range(4000, 4000 * (len(ans) + 1), 4000))  # exactly one answer per step
    assert all(a[1] == 1 and a[2] == 1 for a in ans)  # disarmed: mode 1, lockstep flag
    assert all(max(abs(x) for x in a[3]) == 0.0 for a in ans)  # all controls 0 while disarmed


def test_every_command_is_acked_including_unknown_ones(rig):
    ack = rig.command(31999)  # not a MAV_CMD anyone implements
    assert ack.result == M.MAV_RESULT_UNSUPPORTED
    assert ack.target_system == 255 and ack.target_component == 190
    ack = rig.command(M.MAV_CMD_REQUEST_MESSAGE, 148)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    av = rig.wait("AUTOPILOT_VERSION")
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert rig.command(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1).result == M.MAV_RESULT_ACCEPTED
    rig.wait("AUTOPILOT_VERSION")
    assert rig.command(M.MAV_CMD_REQUEST_MESSAGE, 9999).result == M.MAV_RESULT_UNSUPPORTED
    rig.wait_ready()
    assert rig.command(M.MAV_CMD_REQUEST_MESSAGE, 242).result == M.MAV_RESULT_ACCEPTED
    home = rig.wait("HOME_POSITION")
    assert home.latitude == int(HOME[0] * 1e7) and home.altitude == int(HOME[2] * 1000)
    assert rig.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 245, 200000).result == M.MAV_RESULT_ACCEPTED
    assert rig.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 4242, 200000).result == M.MAV_RESULT_UNSUPPORTED
    assert rig.command(M.MAV_CMD_NAV_TAKEOFF).result == M.MAV_RESULT_DENIED  # disarmed
    assert rig.command(M.MAV_CMD_DO_SET_MODE, 1, 1).result == M.MAV_RESULT_DENIED  # MANUAL: not supported
    # COMMAND_INT is answered too
    rig.gcs.mav.command_int_send(rig.ap.sysid, 1, 0, 31998, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    assert rig.wait("COMMAND_ACK", lambda m: m.command == 31998).result == M.MAV_RESULT_UNSUPPORTED


def test_message_interval_in_sim_time(rig):
    rig.wait_ready()
    assert rig.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 245, 100000).result == M.MAV_RESULT_ACCEPTED
    t0 = rig.sim_time_us()
    seen = []
    end = time.monotonic() + 20
    while time.monotonic() < end:
        m = rig.gcs.recv_match(type=["EXTENDED_SYS_STATE", "ATTITUDE_QUATERNION"], blocking=True, timeout=0.2)
        if m is None:
            continue
        if m.get_type() == "ATTITUDE_QUATERNION":
            if m.time_boot_ms * 1000 >= t0 + 2_000_000:
                break
        else:
            seen.append(1)
    # 10 Hz of sim time over ~2 s of sim time: about 20 (UDP loopback: no loss expected)
    assert 15 <= len(seen) <= 25


def test_params_read_list_and_set(rig):
    mav = rig.gcs.mav
    mav.param_request_read_send(rig.ap.sysid, 1, b"MIS_TAKEOFF_ALT", -1)
    pv = rig.wait("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT")
    assert pv.param_type == M.MAV_PARAM_TYPE_REAL32 and abs(pv.param_value - 2.5) < 1e-6
    mav.param_request_read_send(rig.ap.sysid, 1, b"CAL_GYRO0_ID", -1)
    pv = rig.wait("PARAM_VALUE", lambda m: m.param_id == "CAL_GYRO0_ID")
    assert pv.param_type == M.MAV_PARAM_TYPE_INT32 and int_of_float_bits(pv.param_value) != 0  # bytewise int32
    mav.param_set_send(rig.ap.sysid, 1, b"MIS_TAKEOFF_ALT", 5.0, M.MAV_PARAM_TYPE_REAL32)
    pv = rig.wait("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT")
    assert abs(pv.param_value - 5.0) < 1e-6 and rig.ap.params["MIS_TAKEOFF_ALT"] == 5.0
    mav.param_set_send(rig.ap.sysid, 1, b"SYS_HITL", float_bits_of_int(1), M.MAV_PARAM_TYPE_INT32)
    pv = rig.wait("PARAM_VALUE", lambda m: m.param_id == "SYS_HITL")
    assert int_of_float_bits(pv.param_value) == 1
    mav.param_set_send(rig.ap.sysid, 1, b"TS_RATE_KP_X", 0.3, M.MAV_PARAM_TYPE_REAL32)
    rig.wait("PARAM_VALUE", lambda m: m.param_id == "TS_RATE_KP_X")
    assert rig.ap.params.controller_config(CFG).controller.rate_kp[0] == pytest.approx(0.3)
    mav.param_request_list_send(rig.ap.sysid, 1)
    names = set()
    count = None
    end = time.monotonic() + 10
    while time.monotonic() < end and (count is None or len(names) < count):
        m = rig.gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
        if m:
            names.add(m.param_id)
            count = m.param_count
    assert count == len(rig.ap.params) and len(names) == count
    for n in ("COM_OF_LOSS_T", "SYS_HITL", "CAL_ACC0_ID", "CAL_MAG0_ID", "TS_ATT_KP_X", "TS_VEL_KI_Z", "TS_OBS_TAU"):
        assert n in names


def _mode(hb):
    return hb.custom_mode


def test_arm_mode_changes_and_disarm(rig):
    rig.wait_ready()
    sys_status = rig.wait("SYS_STATUS")
    assert sys_status.onboard_control_sensors_health & M.MAV_SYS_STATUS_SENSOR_GPS
    assert rig.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    rig.wait("HEARTBEAT", lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
    rig.wait_sim(0.1)
    assert rig.sim.answers[-1][1] == 129  # armed on the simulator link
    # offboard without setpoints: denied (PX4 needs a setpoint stream first)
    assert rig.command(M.MAV_CMD_DO_SET_MODE, 129, 6).result == M.MAV_RESULT_DENIED
    rig.gcs.mav.set_position_target_local_ned_send(0, rig.ap.sysid, 1, 1, 2552, 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0)
    assert rig.command(M.MAV_CMD_DO_SET_MODE, 129, 6).result == M.MAV_RESULT_ACCEPTED
    rig.wait("HEARTBEAT", lambda m: m.custom_mode == 6 << 16)
    assert rig.command(M.MAV_CMD_DO_SET_MODE, 129, 4, 3).result == M.MAV_RESULT_ACCEPTED  # Hold
    rig.wait("HEARTBEAT", lambda m: m.custom_mode == (4 << 16 | 3 << 24))
    assert rig.command(M.MAV_CMD_NAV_LAND).result == M.MAV_RESULT_ACCEPTED
    rig.wait("HEARTBEAT", lambda m: m.custom_mode == (4 << 16 | 6 << 24))
    assert rig.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == M.MAV_RESULT_ACCEPTED
    rig.wait("HEARTBEAT", lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)


def test_arm_denied_before_prearm_checks():
    sim_port = free_port(socket.SOCK_STREAM)
    gcs_port = free_port(socket.SOCK_DGRAM)
    # no simulator at all: the autopilot waits for it, but the GCS face answers meanwhile
    ap = Autopilot(CFG, Ports(instance=5, sim_port=sim_port, mavsdk_port=gcs_port, mavsdk_local_port=free_port(socket.SOCK_DGRAM), qgc_port=0),
                   controller_factory=StandInController)
    th = ap.start_thread()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255, source_component=190)
    try:
        gcs.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
        assert hb is not None and hb.autopilot == M.MAV_AUTOPILOT_PX4  # keep-alive while sim time stands
        gcs.mav.command_long_send(ap.sysid, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
        assert ack is not None and ack.result == M.MAV_RESULT_DENIED
    finally:
        ap.stop()
        th.join(5)
        gcs.close()
    assert not th.is_alive()


def test_offboard_timeout_falls_back_to_hold():
    r = Rig(COM_OF_LOSS_T=0.5)
    try:
        r.wait_ready()
        assert r.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
        q = [float(x) for x in np.array([np.cos(np.pi / 12), np.sin(np.pi / 12), 0, 0])]  # 30 deg roll
        r.gcs.mav.set_position_target_local_ned_send(0, r.ap.sysid, 1, 1, 2552, 1.0, 2.0, -3.0, 0, 0, 0, 0, 0, 0, 0, 0)
        r.gcs.mav.set_attitude_target_send(0, r.ap.sysid, 1, 0b00000111, q, 0, 0, 0, 0.5)
        assert r.command(M.MAV_CMD_DO_SET_MODE, 129, 6).result == M.MAV_RESULT_ACCEPTED
        r.wait("HEARTBEAT", lambda m: m.custom_mode == 6 << 16)
        r.wait_sim(0.02)
        sp = r.ap.commander.last_setpoint  # full pose: position of one message, attitude of the other
        assert np.allclose(sp.position_ned, [1, 2, -3]) and np.allclose(sp.quat, q, atol=1e-6)
        # stop sending: after COM_OF_LOSS_T of sim time -> Hold
        hb = r.wait("HEARTBEAT", lambda m: m.custom_mode == (4 << 16 | 3 << 24), timeout=20)
        assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        ev = [e for t, e in r.ap.commander.events if "offboard setpoints lost" in e]
        assert ev and r.ap.commander.offboard_losses == 1
        t_lost = [t for t, e in r.ap.commander.events if "offboard setpoints lost" in e][0]
        t_last = r.ap.commander._ob_att_t
        assert 0.5e6 < t_lost - t_last <= 0.5e6 + 4000  # exactly COM_OF_LOSS_T of sim time (one step)
        r.wait_sim(0.02)
        hold = r.ap.commander.last_setpoint
        assert np.allclose(hold.quat, [1, 0, 0, 0])  # level
        assert np.allclose(hold.position_ned, r.ap.estimator.state.position_ned)  # at the current position
    finally:
        r.close()


def test_ned_frame_equals_pymap3d():
    """The estimator's NED conversion (origin ECEF + rotation precomputed, scalar math) is
    pymap3d.geodetic2ned to float rounding, over +-1 km and -50..+500 m about the origin."""
    import pymap3d

    from tiltsil.autopilot.estimate import NedFrame

    rng = np.random.default_rng(7)
    frame = NedFrame(*HOME)
    for _ in range(2000):
        lat = HOME[0] + rng.uniform(-0.01, 0.01)
        lon = HOME[1] + rng.uniform(-0.01, 0.01)
        alt = HOME[2] + rng.uniform(-50.0, 500.0)
        assert np.allclose(frame.to_ned(lat, lon, alt), pymap3d.geodetic2ned(lat, lon, alt, *HOME), rtol=0, atol=1e-8)


import math  # noqa: E402

from tiltsil.autopilot import commander as cm  # noqa: E402
from _procs import free_port  # noqa: E402


class FailingController(StandInController):
    """Raises what the paper's controller raises on a non-finite wrench, once told to."""

    failing = False

    def update(self, t, est, sp):
        if FailingController.failing:
            raise ValueError("wrench must be 6 finite numbers")
        return super().update(t, est, sp)


def test_controller_failure_in_flight_is_a_failsafe_hold_then_land():
    FailingController.failing = False
    r = Rig(controller_factory=FailingController)
    try:
        r.wait_ready()
        assert r.command(400, 1).result == M.MAV_RESULT_ACCEPTED
        assert r.command(22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan).result == M.MAV_RESULT_ACCEPTED
        r.wait("HEARTBEAT", lambda m: _mode(m) == cm.custom_mode(4, 2))
        FailingController.failing = True
        r.wait("HEARTBEAT", lambda m: _mode(m) == cm.custom_mode(4, 6), timeout=30)  # Hold at once, Land on the repeat
        events = [e for _, e in r.ap.commander.events]
        assert any("failsafe" in e and "HOLD" in e for e in events) and any("failsafe: land" in e for e in events)
        assert r.thread.is_alive() and r.ap.stats.controller_failures > 1
        r.ap.stop()
        r.thread.join(10)  # the counts of a stopped loop (not of a step half done)
        st = r.ap.status()
        assert st["unanswered_steps"] == 0 and st["stage_failures"].get("controller", 0) > 1
    finally:
        FailingController.failing = False
        r.close()
