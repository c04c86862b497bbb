"""An in-process rig for the autopilot's tick (``Autopilot._handle_sim_messages``) with no
sockets in the loop: the GCS messages go straight to ``GcsLink.handle`` and what the autopilot
sends is collected. The vehicle is a kinematic stand-in that follows the commander's setpoint
at a bounded speed (these tests are about mission, fence, RTL and fault semantics, not about
flying), and the estimate is that truth -- so the rig does not depend on the estimator's
internals. Time is sim time, stepped 4 ms at a time: no wall clock anywhere."""

from __future__ import annotations

import math
import socket
from pathlib import Path

import numpy as np
from _procs import free_port
from pymavlink.dialects.v20 import common as M

from tiltsil.autopilot.estimate import GpsFix, StateEstimate
from tiltsil.autopilot.runner import Autopilot, Ports
from tiltsil.config import load_vehicle
from tiltsil.vehicle_model.geodesy import LocalFrame

CFG = load_vehicle(Path(__file__).resolve().parent.parent / "configs" / "paper_pil.toml")
HOME = (47.397742, 8.545594, 488.0)
FRAME = LocalFrame(*HOME)
SYS = 1
STEP_US = 4000


def lat_lon_e7(n: float, e: float) -> tuple[int, int]:
    lat, lon, _ = FRAME.to_geodetic(n, e, 0.0)
    return int(round(lat * 1e7)), int(round(lon * 1e7))


class StandInController:
    def __init__(self, cfg):
        self.cfg = cfg
        self.last_sp = None  # what the kinematic vehicle follows

    def reset(self):
        pass

    def update(self, t, est, sp):
        self.last_sp = sp

        class Out:
            pass

        o = Out()
        o.motor_speed_rad_s = np.full(4, 0.6 * self.cfg.rotor.max_speed_rad_s)
        o.tilt_rad = np.zeros(4)
        o.allocation = type("A", (), {"thrust_n": np.full(4, 5.0)})()
        return o


class TruthEstimator:
    """The estimate is the kinematic truth (the Estimator interface the runner uses)."""

    def __init__(self):
        self.state = StateEstimate()
        self.origin = HOME
        self.origin_e7 = (int(HOME[0] * 1e7), int(HOME[1] * 1e7), int(HOME[2] * 1000))
        self.have_state = True
        self.gps = GpsFix(0, *self.origin_e7, 30, 40, 0, 0, 0, 0, 65535, 3, 12)
        self.sensor_time_us = 0
        self.sensor_count = 0
        self.rejected: dict[str, int] = {}
        self.ready = True

    def on_hil_sensor(self, msg, armed: bool = False):
        self.sensor_time_us = int(msg.time_usec)
        self.sensor_count += 1

    def on_hil_gps(self, msg):
        pass

    def on_hil_state_quaternion(self, msg, armed):
        pass

    def height_above_ground(self):
        return float(-self.state.position_ned[2])


#: brisker than the defaults (the kinematic stand-in follows any setpoint): shorter sim time per case
FAST = {"MPC_XY_CRUISE": 10.0, "MPC_ACC_HOR": 5.0, "MPC_TKO_SPEED": 4.0, "MPC_LAND_SPEED": 3.0,
        "MPC_Z_VEL_MAX_UP": 6.0, "MPC_Z_VEL_MAX_DN": 4.0, "COM_DISARM_LAND": 0.5}


class Harness:
    def __init__(self, speed_m_s: float = 15.0, **params):
        params = {**FAST, **params}
        ports = Ports(instance=0, sim_port=free_port(), mavsdk_port=free_port(socket.SOCK_DGRAM),
                      mavsdk_local_port=free_port(socket.SOCK_DGRAM), qgc_port=0)
        self.ap = Autopilot(CFG, ports, controller_factory=StandInController)
        for k, v in params.items():
            assert self.ap.params.set(k, v) is not None, (k, v)
        self.est = TruthEstimator()
        self.ap.estimator = self.est
        self.ap.gcs.est = self.est
        self.sent: list = []
        # what the GCS face sends, as a ground station reads it: every datagram's bytes (the
        # packed frames) parsed back by pymavlink
        self.ap.gcs._send_bytes = lambda buf, only=None, n=1: self.sent.extend(M.MAVLink(None).parse_buffer(bytes(buf)) or [])
        self.answers: list[tuple[int, bool]] = []
        self.ap.sim.send_actuators = lambda t, c, armed: self.answers.append((int(t), bool(armed)))
        self.mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
        self.t = 0
        self.speed = speed_m_s
        self.pos = np.zeros(3)
        self.max_alt = 0.0
        self.sensors = 0

    # ------------------------------------------------------------------ sim side
    def step(self, n: int = 1) -> None:
        cmd = self.ap.commander
        for _ in range(n):
            self.t += STEP_US
            dt = STEP_US * 1e-6
            ctl = self.ap.controller
            sp = ctl.last_sp if ctl is not None else None
            old = self.pos.copy()
            if cmd.armed and sp is not None and self.answers and self.answers[-1][1]:
                d = np.asarray(sp.position_ned, dtype=float) - self.pos
                L = float(np.linalg.norm(d))
                if L > 0 and np.all(np.isfinite(d)):
                    self.pos = self.pos + d * min(1.0, self.speed * dt / L)
            self.pos[2] = min(self.pos[2], 0.0)  # the ground at home altitude
            s = self.est.state
            s.time_us = self.t
            s.velocity_ned = (self.pos - old) / dt
            s.position_ned = self.pos.copy()
            s.on_ground = bool(self.pos[2] > -0.05 and float(np.linalg.norm(s.velocity_ned)) < 0.2)
            self.max_alt = max(self.max_alt, float(-self.pos[2]))
            msg = M.MAVLink_hil_sensor_message(self.t, 0, 0, -9.8, 0, 0, 0, 0.2, 0, 0.4, 955.0, 0, 488.0, 20, 0x1FFF, 0)
            self.sensors += 1
            self.ap._handle_sim_messages([msg])

    def run_until(self, pred, max_s: float, what: str = "") -> None:
        for _ in range(int(max_s * 1e6 / STEP_US)):
            if pred():
                return
            self.step()
        raise AssertionError(f"not {what or 'reached'} within {max_s} s of sim time (mode {self.ap.commander.mode_name}, "
                             f"pos {self.pos.round(2).tolist()})")

    def teleport(self, ned) -> None:
        self.pos = np.array(ned, dtype=float)
        self.est.state.position_ned = self.pos.copy()

    # ------------------------------------------------------------------ GCS side
    def send(self, msg) -> list:
        """One GCS message, through a real pack/decode; returns what the autopilot sent for it."""
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        m = M.MAVLink(None).decode(bytearray(buf))
        n = len(self.sent)
        self.ap.gcs.handle(m, None)
        return self.sent[n:]

    def command(self, c: int, *p) -> int:
        out = self.send(M.MAVLink_command_long_message(SYS, 1, c, 0, *(list(p) + [0.0] * 7)[:7]))
        return [m.result for m in out if m.get_type() == "COMMAND_ACK"][-1]

    def texts(self) -> list[str]:
        return [m.text if isinstance(m.text, str) else m.text.decode() for m in self.sent if m.get_type() == "STATUSTEXT"]

    def said(self, text: str) -> bool:
        """A STATUSTEXT ``text`` went out (cut to the 50 characters it carries)."""
        return text[:50] in self.texts()

    def upload(self, items: list, mtype: int = 0) -> int:
        """Upload MISSION_ITEM_INT ``items`` (message objects) with the protocol; the final
        MISSION_ACK type."""
        out = self.send(M.MAVLink_mission_count_message(SYS, 1, len(items), mtype))
        for it in items:
            reqs = [m for m in out if m.get_type() in ("MISSION_REQUEST", "MISSION_REQUEST_INT")]
            acks = [m for m in out if m.get_type() == "MISSION_ACK"]
            if acks:
                return acks[-1].type
            assert reqs and reqs[-1].seq == it.seq, out
            out = self.send(it)
        acks = [m for m in out if m.get_type() == "MISSION_ACK"]
        assert acks, out
        return acks[-1].type

    # ------------------------------------------------------------------ state
    @property
    def mode(self) -> str:
        return self.ap.commander.mode_name

    def unanswered(self) -> int:
        return self.sensors - len(self.answers)


def wp(seq: int, n: float, e: float, alt: float, cmd: int = M.MAV_CMD_NAV_WAYPOINT, current: int = 0, mtype: int = 0,
       frame: int = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, p1: float = 0.0):
    """A MISSION_ITEM_INT at NED (n, e) [m about home], ``alt`` m above home."""
    lat, lon = lat_lon_e7(n, e)
    return M.MAVLink_mission_item_int_message(SYS, 1, seq, frame, cmd, current, 1, p1, 0.0, 0.0, math.nan, lat, lon,
                                              float(alt), mtype)
