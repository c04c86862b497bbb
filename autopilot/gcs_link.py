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

from tiltsil.bridge.mavlink_io import FramePacker
from tiltsil.frames import quat_to_euler

from . import commander as cm
from . import gcs_streams
from .mission_protocol import MissionLink, MissionStore

M = mavlink2

# MAV_CMD ids used here (pymavlink's constants)
CMD_NAV_LAND = M.MAV_CMD_NAV_LAND
CMD_NAV_TAKEOFF = M.MAV_CMD_NAV_TAKEOFF
CMD_DO_SET_MODE = M.MAV_CMD_DO_SET_MODE
CMD_DO_SET_HOME = M.MAV_CMD_DO_SET_HOME
CMD_ARM_DISARM = M.MAV_CMD_COMPONENT_ARM_DISARM
CMD_GET_HOME_POSITION = M.MAV_CMD_GET_HOME_POSITION
CMD_SET_MESSAGE_INTERVAL = M.MAV_CMD_SET_MESSAGE_INTERVAL
CMD_REQUEST_MESSAGE = M.MAV_CMD_REQUEST_MESSAGE
CMD_REQUEST_AUTOPILOT_CAPABILITIES = M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
CMD_NAV_LOITER_UNLIM = M.MAV_CMD_NAV_LOITER_UNLIM
CMD_NAV_RETURN_TO_LAUNCH = M.MAV_CMD_NAV_RETURN_TO_LAUNCH
CMD_PREFLIGHT_REBOOT_SHUTDOWN = M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN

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
MSG_IDS = {name: getattr(M, f"MAVLINK_MSG_ID_{name}") for name in (
    "HEARTBEAT", "SYS_STATUS", "SYSTEM_TIME", "GPS_RAW_INT", "ATTITUDE", "ATTITUDE_QUATERNION",
    "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "AUTOPILOT_VERSION", "BATTERY_STATUS", "HOME_POSITION",
    "EXTENDED_SYS_STATE", "ACTUATOR_OUTPUT_STATUS")}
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
_PT_POS = (M.POSITION_TARGET_TYPEMASK_X_IGNORE | M.POSITION_TARGET_TYPEMASK_Y_IGNORE
           | M.POSITION_TARGET_TYPEMASK_Z_IGNORE)
_PT_VEL = (M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE
           | M.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
_PT_YAW = M.POSITION_TARGET_TYPEMASK_YAW_IGNORE
_AT_ATT_IGNORE = M.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
STATUSTEXT_EVERY_S = 1.0  # at most one STATUSTEXT of each kind per wall-clock second
POLL_BUDGET = 50  # messages handled per poll() when the caller gives no budget
#: PARAM_VALUEs sent per step / poll while a PARAM_REQUEST_LIST is answered (PX4 streams the
#: list at a bounded rate too; a new request restarts it, as in PX4): 2 000/s at 250 Hz
PARAM_STREAM_PER_CALL = 8
MAX_MSGS_PER_DATAGRAM = 64  # a datagram is parsed up to this many messages (PX4 bundles < MTU)
DRAIN_MAX = 4096  # datagrams read and dropped per poll() once the budget is spent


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
                 keepalive_wall_s: float = 1.0, log=None):
        """``endpoints``: (name, bind_host, bind_port, target_host, target_port) each."""
        self.cmd = commander
        self.est = estimator
        self.params = params
        self.sysid = sysid
        self.mav = M.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.mav.robust_parsing = True
        self.rx_errors = 0  # datagrams / messages that could not be handled (counted, logged once)
        self.handled = 0  # messages handled
        self.dropped = 0  # datagrams read and dropped (over the input budget) and messages cut off
        self._statustext_wall: dict[str, float] = {}
        self.log = log or (lambda line: None)
        self.endpoints: list[Endpoint] = []
        for name, bh, bp, th, tp in endpoints or []:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((bh, bp))
            s.setblocking(False)
            self.endpoints.append(Endpoint(name, s, (th, tp) if tp else None))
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
        """One MAVLink 2 frame of ``msg``: the bytes pymavlink's ``msg.pack`` writes, packed by a
        precompiled ``FramePacker`` for every message without text fields (tests/test_gcs_pack.py)."""
        spec = _PACKERS.get(type(msg), False)
        if spec is False:
            spec = _PACKERS[type(msg)] = _packer_spec(type(msg))
        if spec is None:  # text fields (STATUSTEXT, PARAM_VALUE, ...): pymavlink's own pack
            buf = bytes(msg.pack(self.mav))
            self.mav.seq = (self.mav.seq + 1) % 256
            return buf
        fp, fields = spec
        vals = []
        for f, n in fields:
            if n:
                vals += getattr(msg, f)[:n]
            else:
                vals.append(getattr(msg, f))
        return fp.frame(self, *vals)

    def send(self, msg, only: Endpoint | None = None) -> None:
        self._send_bytes(self._pack(msg), only)

    def _send_bytes(self, buf: bytes, only: Endpoint | None = None, n: int = 1) -> None:
        """One datagram per message, as before: the streams of a step sent as one datagram were
        tried and broke MAVSDK's Mission-plugin flight (tests/test_mission_run.py), so not that."""
        for e in ([only] if only else self.endpoints):
            d = e.dest()
            if d is None:
                continue
            try:
                e.sock.sendto(buf, d)
                e.tx += n
            except OSError:  # nobody listening (ECONNREFUSED on loopback) or buffer full
                pass

    def poll(self, budget: int = POLL_BUDGET, drain_params: bool = True) -> int:
        """Handle at most ``budget`` messages from the datagrams waiting on the endpoints (in
        turn, so one flooded endpoint cannot starve the other); once the budget is spent, read
        and drop what is still waiting (at most ``DRAIN_MAX`` datagrams, counted in
        ``dropped``). Returns the number of messages handled."""
        n = 0
        live = list(self.endpoints)
        while live and n < budget:
            for e in list(live):
                try:
                    data, addr = e.sock.recvfrom(65536)
                except (BlockingIOError, InterruptedError):
                    live.remove(e)
                    continue
                except OSError:  # ICMP port unreachable surfaced on a UDP socket
                    continue
                e.rx += 1
                msgs = parse_datagram(data, MAX_MSGS_PER_DATAGRAM)
                if len(msgs) > budget - n:
                    self.dropped += len(msgs) - (budget - n)
                    msgs = msgs[:budget - n]
                for m in msgs:
                    e.peer = addr  # answer whoever last sent a valid message (PX4 does too)
                    n += 1
                    try:
                        self.handle(m, e)
                    except Exception as exc:  # noqa: BLE001 - no datagram may end the autopilot
                        self._rx_error(m, exc)
                if n >= budget:
                    break
        self.handled += n
        if n >= budget:
            self.drop_waiting()
        if drain_params:
            self._drain_param_stream()
        return n

    def drop_waiting(self, limit: int = DRAIN_MAX) -> int:
        """Read and drop up to ``limit`` waiting datagrams (the input budget is spent)."""
        k = 0
        for e in self.endpoints:
            while k < limit:
                try:
                    e.sock.recv(1)  # a datagram is consumed whole whatever the size asked
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    continue
                k += 1
        self.dropped += k
        return k

    def _rx_error(self, m, exc: Exception) -> None:
        self.rx_errors += 1
        if self.rx_errors == 1 or self.rx_errors % 1000 == 0:
            self.log(f"ignored a {m.get_type()} that could not be handled ({type(exc).__name__}: {exc}); "
                     f"{self.rx_errors} so far")

    def statustext(self, text: str, severity: int = M.MAV_SEVERITY_WARNING, kind: str = "") -> None:
        """One STATUSTEXT to every link (at most one per ``kind`` per wall second)."""
        now = time.monotonic()
        key = kind or text
        if now - self._statustext_wall.get(key, -math.inf) < STATUSTEXT_EVERY_S:
            return
        self._statustext_wall[key] = now
        self.send(self.mav.statustext_encode(severity, text.encode("ascii", "replace")[:50]))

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
                    value = self.params.from_wire(p, m.param_value, m.param_type)
                    why = p.refusal(value)
                    if why is None:
                        self.params.set(p.name, value)
                    else:  # refused: PX4 answers with the current value
                        self.statustext(f"param refused: {why}"[:50], kind="param")
                    self._send_param(p, None)  # PX4 broadcasts the (new or kept) value on all links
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
        follow_up = None
        try:
            r, follow_up = self._run_command(m, c, is_int)
        except BadParam as e:
            r = cm.DENIED
            self.statustext(f"cmd {c}: {e}", kind=f"cmd{c}")
        self._ack(m, r, ep)
        if follow_up:
            self.send_message(follow_up, ep)
        if c in (CMD_ARM_DISARM, CMD_DO_SET_MODE, CMD_NAV_TAKEOFF, CMD_NAV_LAND) and r == cm.ACCEPTED:
            self.send_message("HEARTBEAT")  # state change visible at once, as PX4 does
            self.send_message("EXTENDED_SYS_STATE")

    def _run_command(self, m, c: int, is_int: bool) -> tuple[int, str | None]:
        """(MAV_RESULT, message to send after the ACK). Parameters are checked before use: a
        NaN in a parameter the command may leave unset means "unset" (MAVLink's rule); any
        other NaN/inf or out-of-range value raises :class:`BadParam` (-> DENIED)."""
        t, est = self.now_us, self.est.state
        p1, p2, p3 = m.param1, m.param2, m.param3
        p7 = m.z if is_int else m.param7
        if c == CMD_ARM_DISARM:
            arm = _int_param("param1", p1, 0, 1)
            if arm:
                return self.cmd.arm(t, est, self.est.ready), None
            force = _int_param("param2", p2, -(2 ** 31), 2 ** 31, nan_ok=True)
            return self.cmd.disarm(t, est, force=force == cm.FORCE_MAGIC), None
        if c == CMD_NAV_TAKEOFF:
            if not (math.isnan(p7) or math.isfinite(p7)):
                raise BadParam(f"param7 (altitude) {p7}: not finite")
            home_alt = self.est.origin[2] if self.est.origin else None
            if math.isfinite(p7) and home_alt is not None:
                rel = p7 - home_alt
                if not (0.0 <= rel <= float(self.params["GF_MAX_VER_DIST"])):
                    raise BadParam(f"take-off altitude {rel:.1f} m above home outside [0, GF_MAX_VER_DIST]")
            return self.cmd.takeoff(t, est, alt_amsl_m=p7, home_alt_m=home_alt), None
        if c == CMD_NAV_LAND:
            return self.cmd.land(t, est), None
        if c == CMD_DO_SET_MODE:
            base = _int_param("param1", p1, 0, 255)
            if not (base & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
                return cm.UNSUPPORTED, None
            main = _int_param("param2", p2, 0, 255)
            sub = _int_param("param3", p3, 0, 255, nan_ok=True) or 0
            return self.cmd.set_mode(t, est, main, sub), None
        if c == CMD_NAV_LOITER_UNLIM:
            return self.cmd.set_mode(t, est, cm.MAIN_AUTO, cm.SUB_LOITER), None
        if c == CMD_SET_MESSAGE_INTERVAL:
            msg_id = _int_param("param1", p1, 0, 2 ** 24 - 1)
            if not math.isfinite(p2):
                raise BadParam(f"param2 (interval) {p2}: not finite")
            return self._set_interval(msg_id, p2), None
        if c == CMD_REQUEST_MESSAGE:
            name = NAME_OF_ID.get(_int_param("param1", p1, 0, 2 ** 24 - 1))
            if name is None:
                return cm.UNSUPPORTED, None
            if name == "HOME_POSITION" and self.est.origin is None:
                return cm.TEMPORARILY_REJECTED, None
            return cm.ACCEPTED, name
        if c == CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return cm.ACCEPTED, "AUTOPILOT_VERSION"
        if c == CMD_GET_HOME_POSITION:
            if self.est.origin is None:
                return cm.TEMPORARILY_REJECTED, None
            return cm.ACCEPTED, "HOME_POSITION"
        if c == M.MAV_CMD_MISSION_START:
            return self._mission_start(p1), None
        if c == CMD_NAV_RETURN_TO_LAUNCH:
            return self.cmd.return_to_launch(t, est), None
        if c in (CMD_PREFLIGHT_REBOOT_SHUTDOWN, CMD_DO_SET_HOME):
            return cm.DENIED, None
        return cm.UNSUPPORTED, None

    def _mission_start(self, first: float) -> int:
        """MAV_CMD_MISSION_START: AUTO.MISSION, from item ``first`` (param1) when it is one."""
        if math.isfinite(first) and 0 < int(first) < self.missions.count(0):
            self.missions.current_seq = int(first)
        return self.cmd.set_mode(self.now_us, self.est.state, cm.MAIN_AUTO, cm.SUB_MISSION, mission_start=True)

    def _set_interval(self, msg_id: int, interval: float) -> int:
        name = NAME_OF_ID.get(msg_id)
        if name is None or name == "AUTOPILOT_VERSION":
            return cm.UNSUPPORTED
        iv = int(max(-1.0, min(interval, 1e9)))  # finite (checked); > 1000 s is "very rarely"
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
        """SET_POSITION_TARGET_LOCAL_NED. Per MAVLink/PX4, a NaN in a used field means "not
        set": a NaN position axis keeps the current target on that axis, a NaN velocity axis is
        no feed-forward, a NaN yaw keeps the yaw. ±inf in a used field refuses the message; a
        position outside the geofence is refused too (STATUSTEXT, the last target holds)."""
        mask = int(m.type_mask)
        frame = int(m.coordinate_frame)
        pos = None if mask & _PT_POS == _PT_POS else [m.x, m.y, m.z]
        vel = None if mask & _PT_VEL == _PT_VEL else [m.vx, m.vy, m.vz]
        yaw = None if mask & _PT_YAW else float(m.yaw)
        bad = [v for v in (pos or []) + (vel or []) + ([yaw] if yaw is not None else []) if math.isinf(v)]
        if bad:
            self.cmd.refused_setpoints += 1
            self.statustext("offboard target refused: infinite field", kind="sp_inf")
            return
        if yaw is not None and math.isnan(yaw):
            yaw = None
        if vel is not None:
            if all(math.isnan(v) for v in vel):
                vel = None
            else:
                vel = [0.0 if math.isnan(v) else v for v in vel]
        if frame == M.MAV_FRAME_LOCAL_NED:
            if pos is not None:
                if all(math.isnan(v) for v in pos):
                    pos = None
                elif any(math.isnan(v) for v in pos):
                    keep = self.cmd.offboard_target() if self.cmd.offboard_target() is not None else self.est.state.position_ned
                    pos = [float(keep[k]) if math.isnan(v) else v for k, v in enumerate(pos)]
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
        if pos is None and vel is None and yaw is None:
            return
        why = self.cmd.offboard_position(self.now_us, pos=pos, vel=vel, yaw=yaw)
        if why is not None:
            self.statustext(f"offboard target refused: {why}"[:50], kind="sp_fence")

    # ------------------------------------------------------------------ params
    def _send_param(self, p, ep) -> None:
        idx = self.params.index(p.name)
        self.send(self.mav.param_value_encode(p.name.encode(), self.params.wire_value(p), p.type, len(self.params), idx), ep)

    def _drain_param_stream(self, budget: int = PARAM_STREAM_PER_CALL) -> None:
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
        fast = _FAST_FRAMES.get(name)
        if fast is not None:  # the high-rate streams: straight to bytes (the frames _build + _pack give)
            buf = fast(self)
            if buf is None:
                return False
            self._send_bytes(buf, ep)
            return True
        msg = self._build(name)
        if msg is None:
            return False
        if name == "HEARTBEAT":
            self._last_hb_wall = time.monotonic()
        self.send(msg, ep)
        return True

    # the high-rate streams (150 of the ~200 messages a second of sim time at the default rates)
    # packed from the estimate without a pymavlink message: the values _build gives, in wire order
    def _frame_attitude_quaternion(self) -> bytes | None:
        est = self.est
        if not est.have_state:
            return None
        s = est.state
        q = [float(x) for x in s.quat]
        return _FP_ATTITUDE_QUATERNION.frame(self, (self.now_us // 1000) & 0xFFFFFFFF, *q, *map(float, s.omega_frd),
                                             0.0, 0.0, 0.0, 0.0)

    def _frame_local_position_ned(self) -> bytes | None:
        est = self.est
        if not est.have_state:
            return None
        s = est.state
        return _FP_LOCAL_POSITION_NED.frame(self, (self.now_us // 1000) & 0xFFFFFFFF, *map(float, s.position_ned),
                                            *map(float, s.velocity_ned))

    def _frame_attitude(self) -> bytes | None:
        est = self.est
        if not est.have_state:
            return None
        s = est.state
        r, p, y = quat_to_euler(s.quat)
        return _FP_ATTITUDE.frame(self, (self.now_us // 1000) & 0xFFFFFFFF, r, p, y, *map(float, s.omega_frd))

    def _frame_global_position_int(self) -> bytes | None:
        est = self.est
        if not est.have_state:
            return None
        s = est.state
        rel_mm = int(round(-s.position_ned[2] * 1000.0))
        v = np.clip(np.round(s.velocity_ned * 100.0), -32768, 32767).astype(int)
        hdg = int(round(math.degrees(quat_to_euler(s.quat)[2]) * 100.0)) % 36000
        return _FP_GLOBAL_POSITION_INT.frame(self, (self.now_us // 1000) & 0xFFFFFFFF, s.lat_e7, s.lon_e7, s.alt_mm, rel_mm,
                                             int(v[0]), int(v[1]), int(v[2]), hdg)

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


_PACKERS: dict[type, tuple | None] = {}


def _packer_spec(cls):
    """(FramePacker, [(field, array length or 0)] in wire order) for pymavlink message class
    ``cls``; None for a message with text fields (pymavlink packs those)."""
    if any(t == "char" for t in cls.fieldtypes):
        return None
    return FramePacker(cls), [(f, n) for f, n in zip(cls.ordered_fieldnames, cls.array_lengths
                                                    if len(cls.array_lengths) == len(cls.ordered_fieldnames) else [0] * len(cls.ordered_fieldnames))]


_FP_ATTITUDE_QUATERNION = FramePacker(M.MAVLink_attitude_quaternion_message)
_FP_LOCAL_POSITION_NED = FramePacker(M.MAVLink_local_position_ned_message)
_FP_ATTITUDE = FramePacker(M.MAVLink_attitude_message)
_FP_GLOBAL_POSITION_INT = FramePacker(M.MAVLink_global_position_int_message)
_FAST_FRAMES = {"ATTITUDE_QUATERNION": GcsLink._frame_attitude_quaternion, "LOCAL_POSITION_NED": GcsLink._frame_local_position_ned,
                "ATTITUDE": GcsLink._frame_attitude, "GLOBAL_POSITION_INT": GcsLink._frame_global_position_int}


class BadParam(ValueError):
    """A COMMAND_LONG/INT parameter that is not finite or out of range (-> MAV_RESULT_DENIED)."""


def _int_param(name: str, x: float, lo: int, hi: int, nan_ok: bool = False) -> int | None:
    """``x`` as an integer in ``[lo, hi]``; NaN -> None when ``nan_ok`` (unset), else BadParam."""
    x = float(x)
    if math.isnan(x) and nan_ok:
        return None
    if not math.isfinite(x):
        raise BadParam(f"{name} {x}: not finite")
    if not (lo - 0.5 <= x <= hi + 0.5):
        raise BadParam(f"{name} {x:g}: outside [{lo}, {hi}]")
    return int(round(x))


def parse_datagram(data: bytes, max_msgs: int | None = None) -> list:
    """Every valid MAVLink message in one UDP datagram (the first ``max_msgs`` of them). Each
    datagram is parsed on its own (a fresh pymavlink parser), so a damaged or partial frame in
    one datagram can never hold back the next datagram's messages."""
    p = M.MAVLink(None)
    p.robust_parsing = True
    out = []
    chunk = bytes(data)
    for _ in range(len(data) + 1):  # each call consumes at least one byte or returns None
        try:
            m = p.parse_char(chunk)
        except Exception:  # noqa: BLE001 - pymavlink raises on some undecodable payloads
            m = p  # not a message; keep scanning what is left
        chunk = b""
        if m is None:
            break
        if m is not p and m.get_type() != "BAD_DATA" and not m.get_type().startswith("UNKNOWN"):
            out.append(m)
            if max_msgs is not None and len(out) >= max_msgs:
                break
    return out


def _param_name(pid) -> str:
    if isinstance(pid, bytes):
        pid = pid.decode("ascii", "ignore")
    return pid.split("\x00", 1)[0]
