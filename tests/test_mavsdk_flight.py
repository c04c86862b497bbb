"""``tiltsil autopilot`` behind ``tiltsil bridge`` (both as subprocesses), flown with the real MAVSDK
library (native binding) as a user would: connect, arm, offboard position setpoints, a full-pose
setpoint (position and a 30 deg roll together, via missions.mavsdk_link), land.

Every wait is on sim-time telemetry (with a wall-clock guard against a dead link only).
"""

from __future__ import annotations

import asyncio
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

mavsdk = pytest.importorskip("mavsdk")

from autopilot.controller import PoseSetpoint  # noqa: E402
from missions.mavsdk_link import MavsdkLink  # noqa: E402
from tiltsil.frames import euler_to_quat, quat_to_euler  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
VEHICLE = ROOT / "configs" / "paper_pil.toml"
# Bridge pacing (x real time) and the same factor for the autopilot, which scales COM_OF_LOSS_T by
# it as PX4 does for PX4_SIM_SPEED_FACTOR: MAVSDK streams offboard setpoints at 20 Hz of *wall*
# time, so an unpaced simulation (5x real time here) leaves only ~0.2 s of wall time of slack.
SPEED = 3.0


def free_port(kind=socket.SOCK_DGRAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


class Stack:
    """``tiltsil bridge`` + ``tiltsil autopilot`` on free loopback ports."""

    # Lockstep bound of the bridge: 500 ms of wall time instead of the default 100 ms. On a 2-core
    # machine running bridge + autopilot + MAVSDK + pytest, the default was exceeded about once
    # per 20000 steps (a 40-60 ms controller/allocator step plus a scheduling delay); see
    # docs/autopilot.md. Any timeout is still counted and fails the tests.
    LOCKSTEP_TIMEOUT_MS = 500

    def __init__(self, speed_factor: float = 0.0, extra_ap_args=(), log_dir: Path | None = None):
        import tempfile

        self.log_dir = Path(log_dir or tempfile.mkdtemp(prefix="tiltsil_stack_"))
        self.ap_log = open(self.log_dir / "autopilot.stderr", "wb")
        self.br_log = open(self.log_dir / "bridge.stderr", "wb")
        self.sim_port = free_port(socket.SOCK_STREAM)
        self.api_port = free_port()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        py = [sys.executable, "-m", "tiltsil.cli"]
        self.bridge = subprocess.Popen(
            py + ["bridge", "--config", str(VEHICLE), "--link", f"tcp://127.0.0.1:{self.sim_port}",
                  "--speed-factor", str(speed_factor), "--max-peers", "1", "--json",
                  "--lockstep-timeout-ms", str(self.LOCKSTEP_TIMEOUT_MS)],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=self.br_log)
        self.autopilot = subprocess.Popen(
            py + ["autopilot", "--config", str(VEHICLE), "--speed-factor", str(speed_factor or 1.0), "--sim-port", str(self.sim_port), "--instance", "7",
                  "--mavsdk-port", str(self.api_port), "--mavsdk-local-port", str(free_port()), "--qgc-port", "0",
                  "--json", *extra_ap_args],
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
        tel = await link.next_sample()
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
        assert tel.position_ned[2] > -0.1  # on the ground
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
