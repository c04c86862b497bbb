"""``tiltsil autopilot`` behind ``tiltsil bridge`` (both as subprocesses), flown with the real MAVSDK
library (native binding) as a user would: connect, arm, offboard position setpoints, a full-pose
setpoint (position and a 30 deg roll together, via missions.mavsdk_link), land.

Every wait is on sim-time telemetry (with a wall-clock guard against a dead link only).
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import mavsdk  # a hard dependency: a missing one fails here, never skips

from tiltsil.autopilot.controller import PoseSetpoint
from tiltsil.missions.mavsdk_link import MavsdkLink
from tiltsil.frames import euler_to_quat, quat_to_euler
from _procs import free_port  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
VEHICLE = ROOT / "configs" / "paper_pil.toml"
# Bridge pacing (x real time), and the same factor for the autopilot (as PX4_SIM_SPEED_FACTOR).
# MAVSDK streams offboard setpoints at 20 Hz of *wall* time, so the faster the simulation runs,
# the more sim time a wall-clock stall of the ground-station side is; see Stack for the bounds.
SPEED = 3.0




class Stack:
    """``tiltsil bridge`` + ``tiltsil autopilot`` on free loopback ports."""

    # Neither of these two wall-clock bounds is what these tests are about, and both used to make
    # them fail when the machine was busy (tests/test_mavsdk_flight.py::test_offboard_loss_to_hold
    # is the test of the offboard-loss rule, driven on sim time):
    #
    # * the bridge's lockstep bound: 10 s of wall time instead of the default 100 ms. A loaded
    #   2-core machine (bridge + autopilot + mavsdk_server + pytest + whatever else runs) was
    #   measured to stall one of the two processes for 40-220 ms now and then. Every timeout is
    #   still counted and fails the tests: one now means a real hang, not a slow machine.
    # * COM_OF_LOSS_T: 30 s of sim time instead of 1 s x speed factor. MAVSDK streams offboard
    #   setpoints at 20 Hz of *wall* time while the simulation runs on; a mavsdk_server or
    #   asyncio stall of a few hundred ms of wall time under load was several seconds of sim
    #   time, and the autopilot (rightly) fell back to Hold. ``offboard_losses == 0`` is still
    #   asserted: the stream must not stop for 30 s of sim time.
    LOCKSTEP_TIMEOUT_MS = 10_000
    OFFBOARD_LOSS_T_S = 30.0

    def __init__(self, speed_factor: float = 0.0, extra_ap_args=(), log_dir: Path | None = None,
                 offboard_loss_s: float | None = None):
        import tempfile

        self.log_dir = Path(log_dir or tempfile.mkdtemp(prefix="tiltsil_stack_"))
        self.ap_log = open(self.log_dir / "autopilot.stderr", "wb")
        self.br_log = open(self.log_dir / "bridge.stderr", "wb")
        self.sim_port = free_port(socket.SOCK_STREAM)
        self.api_port = free_port(socket.SOCK_DGRAM)
        loss = self.OFFBOARD_LOSS_T_S if offboard_loss_s is None else offboard_loss_s
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        py = [sys.executable, "-m", "tiltsil"]
        self.bridge = subprocess.Popen(
            py + ["bridge", "--config", str(VEHICLE), "--link", f"tcp://127.0.0.1:{self.sim_port}",
                  "--speed-factor", str(speed_factor), "--max-peers", "1", "--json",
                  "--lockstep-timeout-ms", str(self.LOCKSTEP_TIMEOUT_MS)],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=self.br_log)
        self.autopilot = subprocess.Popen(
            py + ["autopilot", "--config", str(VEHICLE), "--speed-factor", str(speed_factor or 1.0), "--sim-port", str(self.sim_port), "--instance", "7",
                  "--mavsdk-port", str(self.api_port), "--mavsdk-local-port", str(free_port(socket.SOCK_DGRAM)), "--qgc-port", "0",
                  "--param", f"COM_OF_LOSS_T={loss}", "--json", *extra_ap_args],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=self.ap_log)
        self.url = f"udpin://127.0.0.1:{self.api_port}"

    def stop(self) -> tuple[dict, dict]:
        """SIGTERM the autopilot (clean exit, status JSON), then the bridge ends with its peer."""
        ap_status, br_status = {}, {}
        if self.autopilot.poll() is None:
            self.autopilot.send_signal(signal.SIGTERM)
        try:
            out, err = self.autopilot.communicate(timeout=20)
            ap_status = json.loads(out) if out.strip() else {}
        except subprocess.TimeoutExpired:
            self.autopilot.kill()
            self.autopilot.communicate()
        try:
            out, err = self.bridge.communicate(timeout=20)
            br_status = json.loads(out) if out.strip() else {}
        except subprocess.TimeoutExpired:
            self.bridge.kill()
            self.bridge.communicate()
        return ap_status, br_status


@pytest.fixture
def stack():
    s = Stack(speed_factor=SPEED)
    yield s
    if s.autopilot.poll() is None or s.bridge.poll() is None:
        s.stop()


async def test_mavsdk_user_flight(stack):
    from mavsdk.asyncio.plugins.offboard import PositionNedYaw

    link = MavsdkLink(stack.url)
    await link.connect(timeout_s=30)
    try:
        assert await link.system.autopilot_type() == mavsdk.Autopilot.PX4
        assert await link.system.vehicle_type() == mavsdk.Vehicle.MULTICOPTER
        await link.wait_ready()
        # the mode reaches MAVSDK with the next HEARTBEAT: wait for it (sim time), then check it
        tel = await link.wait_until(lambda s: s.flight_mode not in ("", None), sim_timeout_s=5)
        assert not tel.armed and tel.flight_mode == "HOLD"

        await link.action.arm()
        tel = await link.wait_until(lambda s: s.armed, sim_timeout_s=2)

        # 1) plain MAVSDK offboard: position setpoints only
        await link.offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -3.0, 0.0))
        await link.offboard.start()
        tel = await link.wait_until(lambda s: s.flight_mode == "OFFBOARD", sim_timeout_s=2)
        tel = await link.wait_until(lambda s: abs(s.position_ned[2] + 3.0) < 0.1 and np.linalg.norm(s.velocity_ned) < 0.1,
                                    sim_timeout_s=20)
        await link.offboard.set_position_ned(PositionNedYaw(2.0, 1.0, -3.0, 0.0))
        tel = await link.wait_until(lambda s: np.linalg.norm(s.position_ned - [2, 1, -3]) < 0.1, sim_timeout_s=20)
        assert abs(math.degrees(quat_to_euler(tel.quat)[0])) < 3.0  # level while it moves (fully actuated)

        # 2) full pose: position and a 30 deg roll together
        q30 = euler_to_quat(math.radians(30.0), 0.0, 0.0)
        await link.send_pose(PoseSetpoint(position_ned=np.array([2.0, -1.0, -4.0]), quat=q30), tel.time_us)

        def at_pose(s):
            roll = math.degrees(quat_to_euler(s.quat)[0])
            return abs(roll - 30.0) < 2.0 and np.linalg.norm(s.position_ned - [2, -1, -4]) < 0.15

        # settled: at the pose for 1 s of sim time in a row (the Table II attitude loop is slow)
        since = None

        def settled(s):
            nonlocal since
            if not at_pose(s):
                since = None
                return False
            since = s.time_us if since is None else since
            return s.time_us - since >= 1_000_000

        tel = await link.wait_until(settled, sim_timeout_s=40)
        t_pose = tel.time_us
        # held: 3 s of sim time at the full pose
        worst_roll, worst_pos = 0.0, 0.0
        while tel.time_us < t_pose + 3_000_000:
            tel = await link.next_sample()
            worst_roll = max(worst_roll, abs(math.degrees(quat_to_euler(tel.quat)[0]) - 30.0))
            worst_pos = max(worst_pos, float(np.linalg.norm(tel.position_ned - [2, -1, -4])))
        assert worst_roll < 2.0 and worst_pos < 0.2
        # telemetry plugin agrees (attitude and position as MAVSDK users read them)
        euler = None
        async for e in link.telemetry.subscribe_attitude_euler():
            euler = e
            break
        assert abs(euler.roll_deg - 30.0) < 2.0
        async for pv in link.telemetry.subscribe_position_velocity_ned():
            assert abs(pv.position.down_m + 4.0) < 0.2 and abs(pv.position.east_m + 1.0) < 0.2
            break
        async for pos in link.telemetry.subscribe_position():
            assert abs(pos.relative_altitude_m - 4.0) < 0.2
            break

        # 3) level again, then land (PX4's Land mode) and auto-disarm
        await link.send_pose(PoseSetpoint(position_ned=np.array([2.0, -1.0, -4.0]), quat=np.array([1.0, 0, 0, 0])),
                             tel.time_us)
        await link.wait_until(lambda s: abs(math.degrees(quat_to_euler(s.quat)[0])) < 2.0, sim_timeout_s=10)
        await link.action.land()
        tel = await link.wait_until(lambda s: s.flight_mode == "LAND", sim_timeout_s=2)
        tel = await link.wait_until(lambda s: not s.armed, sim_timeout_s=30)
        assert tel.position_ned[2] > -0.3  # on the ground (the EKF's height: GPS/baro noise, origin at the first fix)
        assert link.on_ground
    finally:
        await link.close()
    ap, br = stack.stop()
    assert ap["exit"] == "SIGTERM"
    assert ap["unanswered_steps"] == 0 and ap["non_monotonic_sensor_times"] == 0
    assert br["timeouts"] == 0
    events = [e["event"] for e in ap["events"]]
    assert "armed" in events and "mode OFFBOARD" in events and "mode LAND" in events and "landed" in events
    assert ap["offboard_losses"] == 0


def test_offboard_loss_to_hold():
    """The offboard-loss rule through the real processes, on sim time only: one setpoint and the
    switch to Offboard in ONE datagram (so no wall-clock gap can fall between them), then
    silence. The autopilot must fall back to Hold exactly COM_OF_LOSS_T of sim time after that
    setpoint (within one 4 ms step), armed, however fast or slow the machine is."""
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import common as M

    loss_s = 0.5
    stack = Stack(speed_factor=SPEED, offboard_loss_s=loss_s)
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{stack.api_port}", source_system=255, source_component=190,
                                     dialect="common")
    try:
        def wait(typ, cond=lambda m: True, timeout=60.0):  # wall-clock guard against a dead link only
            import time

            end = time.monotonic() + timeout
            while time.monotonic() < end:
                m = gcs.recv_match(type=typ, blocking=True, timeout=0.5)
                if m is not None and cond(m):
                    return m
            raise TimeoutError(typ)

        hb = wait("HEARTBEAT")
        sysid = hb.get_srcSystem()
        wait("SYS_STATUS", lambda m: m.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK)
        gcs.mav.command_long_send(sysid, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert wait("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_COMPONENT_ARM_DISARM).result == M.MAV_RESULT_ACCEPTED
        sp = M.MAVLink_set_position_target_local_ned_message(0, sysid, 1, M.MAV_FRAME_LOCAL_NED, 0b0000_1111_1111_1000,
                                                             0.0, 0.0, -2.0, 0, 0, 0, 0, 0, 0, 0.0, 0.0)
        mode = M.MAVLink_command_long_message(sysid, 1, M.MAV_CMD_DO_SET_MODE, 0, 129, 6, 0, 0, 0, 0, 0)
        gcs.write(sp.pack(gcs.mav) + mode.pack(gcs.mav))
        assert wait("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_DO_SET_MODE).result == M.MAV_RESULT_ACCEPTED
        hold = wait("HEARTBEAT", lambda m: m.custom_mode == (4 << 16 | 3 << 24))
        assert hold.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    finally:
        ap, br = stack.stop()
        gcs.close()
    assert ap["offboard_losses"] == 1 and ap["armed"]
    assert ap["unanswered_steps"] == 0 and br["timeouts"] == 0
    (t_sp,) = [c["time_us"] for c in ap["offboard_position_setpoint_changes"]]
    t_off = [e["time_s"] for e in ap["events"] if e["event"] == "mode OFFBOARD"]
    t_lost = [e["time_s"] for e in ap["events"] if "offboard setpoints lost" in e["event"]]
    assert len(t_off) == 1 and len(t_lost) == 1, ap["events"]
    assert t_sp <= t_off[0] * 1e6 <= t_sp + 4000  # the setpoint and the mode switch: same step
    assert loss_s * 1e6 < t_lost[0] * 1e6 - t_sp <= loss_s * 1e6 + 4000 + 1  # exactly COM_OF_LOSS_T of sim time
