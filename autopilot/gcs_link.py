"""The autopilot's MAVLink face toward ground stations and MAVSDK, in PX4's dialect.

Two UDP endpoints, as PX4 SITL's ``rcS`` sets them up (bound to 127.0.0.1 by default):

* API/offboard link: local ``14580 + i`` -> remote ``14540 + i`` (MAVSDK's default ``udpin``).
* GCS link: local ``18570 + i`` -> remote ``14550`` (QGroundControl).

Like PX4, a link answers whoever last sent it a datagram (and the configured remote until then).
System id ``instance + 1``, component 1 (MAV_COMP_ID_AUTOPILOT1), MAVLink 2.

Everything that is timed is timed in **sim time** (the last HIL_SENSOR time): stream rates,
``time_boot_ms`` / ``time_usec`` fields, setpoint ages. The one exception is a keep-alive: when
sim time stalls (no simulator yet, or a simulator slower than real time) a HEARTBEAT still goes
out at least once per wall-clock second, because MAVSDK and QGroundControl drop a vehicle after
3 s of wall time without one.

See ``docs/autopilot.md`` for the message set and why pymavlink carries this face rather than
MAVSDK's server plugins.
"""

from __future__ import annotations

import math
import socket
import time
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from tiltsil.frames import quat_to_euler

from . import commander as cm
from . import gcs_streams
from .mission_protocol import MissionLink, MissionStore

M = mavlink2

# MAV_CMD ids used here
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_SET_MODE = 176
CMD_DO_SET_HOME = 179
CMD_ARM_DISARM = 400
CMD_GET_HOME_POSITION = 410
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
CMD_NAV_LOITER_UNLIM = 17
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_PREFLIGHT_REBOOT_SHUTDOWN = 246

# default stream rates [Hz of sim time] (PX4 "onboard"-like, trimmed)
DEFAULT_RATES_HZ = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 2.0,
    "ATTITUDE": 20.0,
    "ATTITUDE_QUATERNION": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "GLOBAL_POSITION_INT": 30.0,
    "GPS_RAW_INT": 5.0,
    "BATTERY_STATUS": 1.0,
    "HOME_POSITION": 0.5,
    "ACTUATOR_OUTPUT_STATUS": 10.0,
    "SYSTEM_TIME": 1.0,
    **gcs_streams.DEFAULT_RATES_HZ,  # what PX4 streams to a GCS besides (SERVO_OUTPUT_RAW, ...)
}
MSG_IDS = {
    "HEARTBEAT": 0, "SYS_STATUS": 1, "SYSTEM_TIME": 2, "GPS_RAW_INT": 24, "ATTITUDE": 30,
    "ATTITUDE_QUATERNION": 31, "LOCAL_POSITION_NED": 32, "GLOBAL_POSITION_INT": 33,
    "AUTOPILOT_VERSION": 148, "BATTERY_STATUS": 147, "HOME_POSITION": 242, "EXTENDED_SYS_STATE": 245,
    "ACTUATOR_OUTPUT_STATUS": 375,
}
NAME_OF_ID = {v: k for k, v in MSG_IDS.items()}

# SYS_STATUS sensor bits reported present/enabled/healthy
_SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
            | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
            | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_SENSOR_BATTERY)

MSG_IDS.update(gcs_streams.MSG_IDS)  # what PX4 streams to a GCS besides (SERVO_OUTPUT_RAW, ...)
NAME_OF_ID.update({v: k for k, v in gcs_streams.MSG_IDS.items()})

CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT  # mission_protocol
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE | M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
                | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # reported as PX4 v1.15.0 (release)
UID = 0x7417_5117_0000_0001

# SET_POSITION_TARGET_LOCAL_NED type_mask bits
_PT_POS, _PT_VEL, _PT_YAW = 0x7, 0x38, 0x400
_AT_ATT_IGNORE = 0x80


@dataclass
class Endpoint:
    name: str
    sock: socket.socket
    target: tuple[str, int] | None
    peer: tuple[str, int] | None = None
    rx: int = 0
    tx: int = 0

    def dest(self):
        return self.peer or self.target


@dataclass
class Outputs:
    """What the last control step produced (for ACTUATOR_OUTPUT_STATUS)."""

    thrust_n: np.ndarray = field(default_factory=lambda: np.zeros(4))
    tilt_rad: np.ndarray = field(default_factory=lambda: np.zeros(4))
    controls: np.ndarray = field(default_factory=lambda: np.zeros(16))


class GcsLink:
    def __init__(self, commander: cm.Commander, estimator, params, sysid: int = 1,
                 endpoints: list[tuple[str, str, int, str, int]] | None = None,
                 keepalive_wall_s: float = 1.0):
        """``endpoints``: (name, bind_host, bind_port, target_host, target_port) each."""
        self.cmd = commander
        self.est = estimator
        self.params = params
        self.sysid = sysid
        self.mav = M.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.mav.robust_parsing = True
        self._parsers: dict[str, M.MAVLink] = {}
        self.endpoints: list[Endpoint] = []
        for name, bh, bp, th, tp in endpoints or []:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((bh, bp))
            s.setblocking(False)
            self.endpoints.append(Endpoint(name, s, (th, tp) if tp else None))
            p = M.MAVLink(None, srcSystem=sysid, srcComponent=1)
            p.robust_parsing = True
            self._parsers[name] = p
        self.intervals_us = {k: int(round(1e6 / v)) for k, v in DEFAULT_RATES_HZ.items()}
        self._next_due: dict[str, int] = {}
        self._earliest_due = 0  # sim time before which tick() has nothing to send
        self._last_hb_wall = 0.0
        self._last_hb_sim: int | None = None
        self.keepalive_wall_s = keepalive_wall_s
        self.outputs = Outputs()
        self.commands_rx: dict[int, int] = {}
        self.acks: list[tuple[int, int]] = []  # (command, result), most recent last (bounded)
        self._param_stream: list[tuple[Endpoint | None, int]] = []
        # mission protocol: one store, one transfer state machine per link (as PX4)
        self.missions = MissionStore()
        self._mission_links = {e.name: MissionLink(self.missions, sysid) for e in self.endpoints}
        self._mission_links[None] = MissionLink(self.missions, sysid)
        self.streams = gcs_streams.Streams(self)

    # ------------------------------------------------------------------ plumbing
    @property
    def now_us(self) -> int:
        return int(self.est.sensor_time_us or 0)

    def fileno_list(self) -> list[int]:
        return [e.sock.fileno() for e in self.endpoints]

    def close(self) -> None:
        for e in self.endpoints:
            e.sock.close()
        self.endpoints = []

    def _pack(self, msg) -> bytes:
        buf = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def send(self, msg, only: Endpoint | None = None) -> None:
        buf = self._pack(msg)
        for e in ([only] if only else self.endpoints):
            d = e.dest()
            if d is None:
                continue
            try:
                e.sock.sendto(buf, d)
                e.tx += 1
            except OSError:  # nobody listening (ECONNREFUSED on loopback) or buffer full
                pass

    def poll(self) -> int:
        """Read and handle every datagram waiting on every endpoint; returns how many."""
        n = 0
        for e in self.endpoints:
            while True:
                try:
                    data, addr = e.sock.recvfrom(65536)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:  # ICMP port unreachable surfaced on a UDP socket
                    continue
                n += 1
                e.rx += 1
                e.peer = addr
                msgs = self._parsers[e.name].parse_buffer(data) or []
                for m in msgs:
                    if m.get_type() != "BAD_DATA":
                        self.handle(m, e)
        self._drain_param_stream()
        return n

    # ------------------------------------------------------------------ incoming
    def _for_us(self, ts: int, tc: int) -> bool:
        return ts in (0, self.sysid) and tc in (0, 1)

    def handle(self, m, ep: Endpoint | None = None) -> None:
        t = m.get_type()
        if t in ("COMMAND_LONG", "COMMAND_INT"):
            if not self._for_us(m.target_system, m.target_component):
                return
            self._handle_command(m, ep, is_int=(t == "COMMAND_INT"))
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_us(m.target_system, m.target_component):
                self._handle_position_target(m)
        elif t == "SET_ATTITUDE_TARGET":
            if self._for_us(m.target_system, m.target_component):
                if not (m.type_mask & _AT_ATT_IGNORE):
                    self.cmd.offboard_attitude(self.now_us, list(m.q))
                else:
                    self.cmd.offboard_attitude(self.now_us, [math.nan] * 4)
        elif t.startswith("MISSION_"):
            for out in self._mission_links[ep.name if ep else None].handle(m, self.now_us):
                self.send(out, ep)
            self.streams.after_mission_input()
        elif t == "PARAM_REQUEST_LIST":
            if self._for_us(m.target_system, m.target_component):
                self._param_stream = [(ep, i) for i in range(len(self.params))]
        elif t == "PARAM_REQUEST_READ":
            if self._for_us(m.target_system, m.target_component):
                name = _param_name(m.param_id)
                p = self.params.by_index(m.param_index) if m.param_index >= 0 else self.params.get_param(name)
                if p is not None:
                    self._send_param(p, ep)
        elif t == "PARAM_SET":
            if self._for_us(m.target_system, m.target_component):
                p = self.params.get_param(_param_name(m.param_id))
                if p is not None:
                    self.params.set(p.name, self.params.from_wire(p, m.param_value, m.param_type))
                    self._send_param(p, None)  # PX4 broadcasts the new value on all links
        elif t == "PING":
            if m.target_system == 0 and m.target_component == 0:
                self.send(self.mav.ping_encode(m.time_usec, m.seq, m.get_srcSystem(), m.get_srcComponent()), ep)
        elif t == "TIMESYNC":
            if m.tc1 == 0:
                self.send(self.mav.timesync_encode(self.now_us * 1000, m.ts1), ep)
        # HEARTBEATs of GCSs and everything else are accepted silently

    def _ack(self, m, result: int, ep: Endpoint | None) -> None:
        self.acks.append((int(m.command), int(result)))
        del self.acks[:-200]
        self.send(self.mav.command_ack_encode(m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()), ep)

    def _handle_command(self, m, ep, is_int: bool) -> None:
        c = int(m.command)
        self.commands_rx[c] = self.commands_rx.get(c, 0) + 1
        t, est = self.now_us, self.est.state
        p1, p2, p3 = m.param1, m.param2, m.param3
        p7 = m.z if is_int else m.param7
        follow_up = None
        if c == CMD_ARM_DISARM:
            if p1 >= 0.5:
                r = self.cmd.arm(t, est, self.est.ready)
            else:
                r = self.cmd.disarm(t, est, force=int(round(p2)) == cm.FORCE_MAGIC)
        elif c == CMD_NAV_TAKEOFF:
            home_alt = self.est.origin[2] if self.est.origin else None
            r = self.cmd.takeoff(t, est, alt_amsl_m=p7, home_alt_m=home_alt)
        elif c == CMD_NAV_LAND:
            r = self.cmd.land(t, est)
        elif c == CMD_DO_SET_MODE:
            if not (int(p1) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
                r = cm.UNSUPPORTED
            else:
                r = self.cmd.set_mode(t, est, int(p2), int(p3))
        elif c == CMD_NAV_LOITER_UNLIM:
            r = self.cmd.set_mode(t, est, cm.MAIN_AUTO, cm.SUB_LOITER)
        elif c == CMD_SET_MESSAGE_INTERVAL:
            r = self._set_interval(int(p1), p2)
        elif c == CMD_REQUEST_MESSAGE:
            name = NAME_OF_ID.get(int(p1))
            if name is None:
                r = cm.UNSUPPORTED
            elif name == "HOME_POSITION" and self.est.origin is None:
                r = cm.TEMPORARILY_REJECTED
            else:
                r, follow_up = cm.ACCEPTED, name
        elif c == CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            r, follow_up = cm.ACCEPTED, "AUTOPILOT_VERSION"
        elif c == CMD_GET_HOME_POSITION:
            if self.est.origin is None:
                r = cm.TEMPORARILY_REJECTED
            else:
                r, follow_up = cm.ACCEPTED, "HOME_POSITION"
        elif c == M.MAV_CMD_MISSION_START:
            r = self._mission_start(p1)
        elif c in (CMD_PREFLIGHT_REBOOT_SHUTDOWN, CMD_NAV_RETURN_TO_LAUNCH, CMD_DO_SET_HOME):
            r = cm.DENIED
        else:
            r = cm.UNSUPPORTED
        self._ack(m, r, ep)
        if follow_up:
            self.send_message(follow_up, ep)
        if c in (CMD_ARM_DISARM, CMD_DO_SET_MODE, CMD_NAV_TAKEOFF, CMD_NAV_LAND) and r == cm.ACCEPTED:
            self.send_message("HEARTBEAT")  # state change visible at once, as PX4 does
            self.send_message("EXTENDED_SYS_STATE")

    def _mission_start(self, first: float) -> int:
        """MAV_CMD_MISSION_START: AUTO.MISSION, from item ``first`` (param1) when it is one."""
        if math.isfinite(first) and 0 < int(first) < self.missions.count(0):
            self.missions.current_seq = int(first)
        return self.cmd.set_mode(self.now_us, self.est.state, cm.MAIN_AUTO, cm.SUB_MISSION)

    def _set_interval(self, msg_id: int, interval: float) -> int:
        name = NAME_OF_ID.get(msg_id)
        if name is None or name == "AUTOPILOT_VERSION":
            return cm.UNSUPPORTED
        iv = int(interval)
        if iv == 0:
            self.intervals_us[name] = int(round(1e6 / DEFAULT_RATES_HZ[name]))
        elif iv < 0:
            self.intervals_us[name] = -1
        else:
            self.intervals_us[name] = max(iv, 1000)  # PX4 caps streams well below the 250 Hz step
        self._next_due.pop(name, None)
        self._earliest_due = 0
        return cm.ACCEPTED

    def _handle_position_target(self, m) -> None:
        mask = int(m.type_mask)
        frame = int(m.coordinate_frame)
        pos = None if mask & _PT_POS else [m.x, m.y, m.z]
        vel = None if mask & _PT_VEL else [m.vx, m.vy, m.vz]
        yaw = None if mask & _PT_YAW else float(m.yaw)
        if frame == M.MAV_FRAME_LOCAL_NED:
            pass
        elif frame in (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_FRD, M.MAV_FRAME_BODY_OFFSET_NED):
            # velocities relative to the heading (what MAVSDK's set_velocity_body sends)
            psi = float(quat_to_euler(self.est.state.quat)[2])
            if vel is not None:
                c, s = math.cos(psi), math.sin(psi)
                vel = [c * vel[0] - s * vel[1], s * vel[0] + c * vel[1], vel[2]]
            pos = None
            if yaw is not None:
                yaw = psi + yaw
        else:
            return
        self.cmd.offboard_position(self.now_us, pos=pos, vel=vel, yaw=yaw)

    # ------------------------------------------------------------------ params
    def _send_param(self, p, ep) -> None:
        idx = self.params.index(p.name)
        self.send(self.mav.param_value_encode(p.name.encode(), self.params.wire_value(p), p.type, len(self.params), idx), ep)

    def _drain_param_stream(self, budget: int = 64) -> None:
        while self._param_stream and budget > 0:
            ep, i = self._param_stream.pop(0)
            self._send_param(self.params.by_index(i), ep)
            budget -= 1

    # ------------------------------------------------------------------ telemetry
    def tick(self, t_us: int) -> None:
        """Send every stream that is due at sim time ``t_us``; call once per step.

        At the default rates about 0.6 messages are due per 4 ms step, so most steps send
        nothing: ``_earliest_due`` (the smallest next-due time, 0 while some stream has not
        gone out yet) lets those steps return at once instead of walking every stream."""
        self.streams.tick(t_us)  # mission protocol retries, MISSION_ITEM_REACHED, STATUSTEXT
        if t_us < self._earliest_due and not self._param_stream:
            return
        earliest = None
        for name, iv in self.intervals_us.items():
            if iv <= 0:
                continue
            due = self._next_due.get(name)
            if due is None or t_us >= due:
                if self.send_message(name):
                    due = self._next_due[name] = (t_us if due is None or t_us - due > iv else due) + iv
                else:
                    due = None  # nothing to send yet: try again next step
            if due is None:
                earliest = 0
            elif earliest is None or due < earliest:
                earliest = due
        self._earliest_due = earliest if earliest is not None else 1 << 62
        self._drain_param_stream()

    def keepalive(self) -> None:
        """Wall-clock guard: a HEARTBEAT if none went out for ``keepalive_wall_s`` (see module doc)."""
        if time.monotonic() - self._last_hb_wall >= self.keepalive_wall_s:
            self.send_message("HEARTBEAT")

    def send_message(self, name: str, ep: Endpoint | None = None) -> bool:
        """Encode and send one message now; False when there is nothing to send yet."""
        msg = self._build(name)
        if msg is None:
            return False
        if name == "HEARTBEAT":
            self._last_hb_wall = time.monotonic()
        self.send(msg, ep)
        return True

    def _build(self, name: str):
        mav, est, cmd = self.mav, self.est, self.cmd
        s = est.state
        t = self.now_us
        boot_ms = (t // 1000) & 0xFFFFFFFF
        if name == "HEARTBEAT":
            base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            if cmd.armed:
                base |= M.MAV_MODE_FLAG_SAFETY_ARMED
            if cmd.main in (cm.MAIN_AUTO, cm.MAIN_OFFBOARD, cm.MAIN_POSCTL):
                base |= M.MAV_MODE_FLAG_STABILIZE_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED
            if cmd.main == cm.MAIN_AUTO:
                base |= M.MAV_MODE_FLAG_AUTO_ENABLED
            state = M.MAV_STATE_ACTIVE if cmd.armed else (M.MAV_STATE_STANDBY if est.ready else M.MAV_STATE_BOOT)
            return mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base, cmd.custom_mode, state)
        if name == "AUTOPILOT_VERSION":
            return mav.autopilot_version_encode(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                0, 0, UID)
        if name == "SYS_STATUS":
            health = _SENSORS if est.sensor_count else 0
            if not (est.gps and est.gps.fix_type >= 3):
                health &= ~M.MAV_SYS_STATUS_SENSOR_GPS
            present = _SENSORS | M.MAV_SYS_STATUS_PREARM_CHECK
            if est.ready:
                health |= M.MAV_SYS_STATUS_PREARM_CHECK
            return mav.sys_status_encode(present, present, health, 0, 16200, -1, 100, 0, 0, 0, 0, 0, 0)
        if name == "SYSTEM_TIME":
            return mav.system_time_encode(0, boot_ms)
        if name == "EXTENDED_SYS_STATE":
            return mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, cmd.landed_state(s))
        if name == "BATTERY_STATUS":
            volts = [4050] * 4 + [65535] * 6
            return mav.battery_status_encode(0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 2500, volts,
                                             -1, -1, -1, 100)
        if not est.have_state:
            return None
        if name == "ATTITUDE":
            r, p, y = quat_to_euler(s.quat)
            return mav.attitude_encode(boot_ms, r, p, y, *map(float, s.omega_frd))
        if name == "ATTITUDE_QUATERNION":
            q = [float(x) for x in s.quat]
            return mav.attitude_quaternion_encode(boot_ms, *q, *map(float, s.omega_frd), [0.0] * 4)
        if name == "LOCAL_POSITION_NED":
            return mav.local_position_ned_encode(boot_ms, *map(float, s.position_ned), *map(float, s.velocity_ned))
        if name == "GLOBAL_POSITION_INT":
            rel_mm = int(round(-s.position_ned[2] * 1000.0))
            v = np.clip(np.round(s.velocity_ned * 100.0), -32768, 32767).astype(int)
            hdg = int(round(math.degrees(quat_to_euler(s.quat)[2]) * 100.0)) % 36000
            return mav.global_position_int_encode(boot_ms, s.lat_e7, s.lon_e7, s.alt_mm, rel_mm, int(v[0]), int(v[1]),
                                                  int(v[2]), hdg)
        if name == "GPS_RAW_INT":
            g = est.gps
            if g is None:
                return None
            return mav.gps_raw_int_encode(g.time_us, g.fix_type, g.lat_e7, g.lon_e7, g.alt_mm, g.eph_cm, g.epv_cm,
                                          g.vel_cm_s, g.cog_cdeg, g.satellites)
        if name == "HOME_POSITION":
            if est.origin_e7 is None:
                return None
            lat, lon, alt = est.origin_e7
            return mav.home_position_encode(lat, lon, alt, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, t)
        if name in gcs_streams.MSG_IDS:
            return self.streams.build(name)
        if name == "ACTUATOR_OUTPUT_STATUS":
            o = self.outputs
            act = [float(x) for x in o.thrust_n] + [float(x) for x in o.tilt_rad] + [float(x) for x in o.controls[:8]]
            act = (act + [0.0] * 32)[:32]
            return mav.actuator_output_status_encode(t, 0xFFFF, act)
        return None


def _param_name(pid) -> str:
    if isinstance(pid, bytes):
        pid = pid.decode("ascii", "ignore")
    return pid.split("\x00", 1)[0]
