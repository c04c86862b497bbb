"""Every fault class of issue 8 replayed against the real processes on loopback (free ports):
``python -m tiltsil bridge`` and ``python -m tiltsil autopilot``, with bounded counts.

Faces and faults:

* the autopilot's MAVLink (GCS/MAVSDK) face: garbage datagrams, bit-flips, truncations, a
  junk datagram that used to swallow the next commands, NaN / ±inf / extremes in every numeric
  field of every message it accepts, parameter abuse (every parameter, NaN/inf/out of range),
  and in flight bad offboard setpoints (NaN position, z = +inf, NaN velocity, z = +1e9);
* the autopilot's simulator face (it is a TCP client: the test is its simulator): garbage,
  bit-flips, truncations, NaN/inf in every float field of HIL_SENSOR / HIL_STATE_QUATERNION
  and extremes in HIL_GPS;
* the bridge's PX4 face: garbage, bit-flips, truncations, NaN/inf in every control of
  HIL_ACTUATOR_CONTROLS and every param of COMMAND_LONG 511, answers stamped 0 / in the
  future / in the past, connect/kill cycles, reconnect at once, an idle peer, a second PX4.

After each case the process is alive and answers the next good command; in flight the vehicle
holds its altitude (checked on the autopilot's own LOCAL_POSITION_NED). Waits are on messages
and printed lines with timeouts, never on sleeps.
"""

from __future__ import annotations

import copy
import json
import math
import random
import select
import socket
import time

import pytest
from _procs import Proc, free_port
from pymavlink.dialects.v20 import common as M
from px4_peer import Px4TestPeer

BAD_FLOATS = (math.nan, math.inf, -math.inf, 1e38, -1e38)
INT_RANGES = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535), "int16_t": (-32768, 32767),
              "uint32_t": (0, 2 ** 32 - 1), "int32_t": (-(2 ** 31), 2 ** 31 - 1), "uint64_t": (0, 2 ** 64 - 1),
              "int64_t": (-(2 ** 63), 2 ** 63 - 1)}
RNG = random.Random(8)
HOVER_Z = -2.5  # MIS_TAKEOFF_ALT default


def variants(msg):
    """Copies of ``msg`` with one numeric field (or array element) set to a bad value each:
    NaN/±inf/±1e38 for floats, the type's extremes for integers."""
    out = []
    for name, typ in zip(msg.fieldnames, msg.fieldtypes):
        val = getattr(msg, name)
        if typ in ("float", "double"):
            bads = BAD_FLOATS
        elif typ in INT_RANGES:
            bads = INT_RANGES[typ]
        else:
            continue  # char (names)
        idx = range(len(val)) if isinstance(val, list) else [None]
        for i in idx:
            for b in bads:
                m = copy.copy(msg)
                if i is None:
                    setattr(m, name, b)
                else:
                    arr = list(getattr(m, name))
                    arr[i] = b
                    setattr(m, name, arr)
                out.append((f"{name}{'' if i is None else f'[{i}]'}={b}", m))
    return out


def damaged(frame: bytes, n: int):
    """Bit-flipped copies and every truncation of a valid frame."""
    out = []
    for _ in range(n):
        b = bytearray(frame)
        k = RNG.randrange(len(b) * 8)
        b[k // 8] ^= 1 << (k % 8)
        out.append(bytes(b))
    out += [frame[:k] for k in range(1, len(frame))]
    return out


# ---------------------------------------------------------------------------- GCS side
class Gcs:
    """The test's ground station: a UDP socket the autopilot streams to."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.ap_port = free_port(socket.SOCK_DGRAM)
        self.mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
        self.last: dict[str, object] = {}
        self.statustexts: list[str] = []
        self._queue: list = []

    def raw(self, data: bytes) -> None:
        self.sock.sendto(data, ("127.0.0.1", self.ap_port))

    def pack(self, msg) -> bytes:
        b = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return b

    def send(self, msg) -> None:
        self.raw(self.pack(msg))

    def recv(self, timeout: float):
        """Messages waiting now, or the first datagram(s) to arrive within ``timeout``."""
        out, self._queue = self._queue, []
        wait = timeout if not out else 0.0
        while True:
            r, _, _ = select.select([self.sock], [], [], wait)
            if not r:
                return out
            wait = 0.0  # something came: take what is there, do not wait for more
            data = self.sock.recv(65536)
            p = M.MAVLink(None)
            p.robust_parsing = True
            for m in p.parse_buffer(data) or []:
                t = m.get_type()
                if t == "BAD_DATA":
                    continue
                self.last[t] = m
                if t == "STATUSTEXT":
                    self.statustexts.append(m.text)
                out.append(m)

    def wait(self, pred, timeout: float = 30.0, what: str = ""):
        """The first message matching ``pred``; those after it in the same read are kept for
        the next :meth:`wait` / :meth:`recv`."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            got = self.recv(0.2)
            for k, m in enumerate(got):
                if pred(m):
                    self._queue = got[k + 1:] + self._queue
                    return m
        raise AssertionError(f"no {what or 'message'} within {timeout} s")

    def command(self, cmd: int, *params, timeout: float = 15.0) -> int:
        """COMMAND_LONG, re-sent every second until ACKed (the MAVLink command protocol: a UDP
        datagram may be dropped when the receiver's buffer is full after a flood)."""
        p = (list(params) + [0.0] * 7)[:7]
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.send(self.mav.command_long_encode(1, 1, cmd, 0, *p))
            try:
                ack = self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, 1.0, f"ACK of {cmd}")
                return ack.result
            except AssertionError:
                continue
        raise AssertionError(f"no ACK of {cmd} within {timeout} s")

    def alive_check(self) -> None:
        """The next good command is answered."""
        assert self.command(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == M.MAV_RESULT_ACCEPTED

    def z(self, timeout: float = 10.0) -> float:
        return self.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED", timeout, "LOCAL_POSITION_NED").z

    def close(self):
        self.sock.close()


def _heartbeat_mode(m) -> tuple[int, int]:
    return (m.custom_mode >> 16) & 0xFF, (m.custom_mode >> 24) & 0xFF


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """A bridge and an autopilot process linked on loopback, and the test's GCS socket."""
    bport = free_port()
    bridge = Proc(["bridge", "--config", "paper_pil", "--link", f"tcp://127.0.0.1:{bport}", "--speed-factor", "0",
                   "--lockstep-timeout-ms", "2000", "--json"])
    gcs = Gcs()
    ap = Proc(["autopilot", "--config", "paper_pil", "--sim-port", str(bport), "--mavsdk-local-port", str(gcs.ap_port),
               "--mavsdk-port", str(gcs.port), "--qgc-port", "0", "--param", "COM_OF_LOSS_T=600", "--json"])
    try:
        bridge.wait_line("waiting for PX4", 120)
        bridge.wait_line("lockstep engaged", 180)
        # pre-arm checks pass (estimate + GPS): MAV_STATE_STANDBY
        gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and m.system_status == M.MAV_STATE_STANDBY, 60, "STANDBY")
        yield bridge, ap, gcs
    finally:
        ap.stop()
        bridge.stop()
        gcs.close()


def _gcs_messages(gcs: Gcs):
    """One good instance of every message the autopilot's GCS face handles."""
    mav = gcs.mav
    cmds = []
    for c, base in ((M.MAV_CMD_COMPONENT_ARM_DISARM, [0.0]), (M.MAV_CMD_NAV_TAKEOFF, [0, 0, 0, math.nan, math.nan, math.nan, math.nan]),
                    (M.MAV_CMD_NAV_LAND, []), (M.MAV_CMD_DO_SET_MODE, [1, 4, 3]), (M.MAV_CMD_NAV_LOITER_UNLIM, []),
                    (M.MAV_CMD_SET_MESSAGE_INTERVAL, [32, 100000]), (M.MAV_CMD_REQUEST_MESSAGE, [148]),
                    (M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, [1]), (M.MAV_CMD_GET_HOME_POSITION, []),
                    (M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, []), (M.MAV_CMD_NAV_RETURN_TO_LAUNCH, []),
                    (M.MAV_CMD_DO_SET_HOME, []), (M.MAV_CMD_MISSION_START, [0, 0]), (31999, [])):
        p = (list(base) + [0.0] * 7)[:7]
        cmds.append(mav.command_long_encode(1, 1, c, 0, *p))
        cmds.append(mav.command_int_encode(1, 1, M.MAV_FRAME_GLOBAL, c, 0, 0, *p[:4], 0, 0, p[6]))
    return cmds + [
        mav.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0, 0.0, 0.0, HOVER_Z, 0, 0, 0, 0, 0, 0, 0, 0),
        mav.set_attitude_target_encode(0, 1, 1, 0, [1.0, 0, 0, 0], 0, 0, 0, 0.5),
        mav.param_set_encode(1, 1, b"MPC_LAND_SPEED", 0.7, M.MAV_PARAM_TYPE_REAL32),
        mav.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1),
        mav.param_request_list_encode(1, 1),
        mav.ping_encode(1, 0, 0, 0),
        mav.timesync_encode(0, 5),
        mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0),
        # the mission protocol (autopilot/mission_protocol.py)
        mav.mission_request_list_encode(1, 1, 0),
        mav.mission_count_encode(1, 1, 2, 0),
        mav.mission_item_int_encode(1, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, 0, 1,
                                    0, 0, 0, math.nan, 473977420, 85455940, 5.0, 0),
        mav.mission_item_encode(1, 1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_CMD_NAV_WAYPOINT, 0, 1,
                                0, 0, 0, math.nan, 47.397742, 8.545594, 5.0, 0),
        mav.mission_request_int_encode(1, 1, 0, 0),
        mav.mission_set_current_encode(1, 1, 0),
        mav.mission_ack_encode(1, 1, 0, 0),
        mav.mission_clear_all_encode(1, 1, 0),
    ]


def test_autopilot_gcs_face_survives_garbage_and_bad_fields_on_the_ground(flight):
    bridge, ap, gcs = flight
    gcs.alive_check()
    # garbage datagrams, then the junk datagram that used to swallow the next six commands
    for n in (1, 10, 100, 1000, 65000):
        gcs.raw(bytes(RNG.randrange(256) for _ in range(n)))
    gcs.alive_check()
    gcs.raw(b"\xfd\xff" + bytes(8))  # 10 bytes: a frame header announcing 255 bytes
    for _ in range(6):
        gcs.send(gcs.mav.command_long_encode(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0))
    acks = []
    end = time.monotonic() + 10
    while len(acks) < 6 and time.monotonic() < end:
        acks += [m for m in gcs.recv(0.2) if m.get_type() == "COMMAND_ACK"]
    assert len(acks) == 6  # each datagram parsed on its own: none swallowed
    # bit-flips and truncations of every message
    msgs = _gcs_messages(gcs)
    for m in msgs:
        for d in damaged(gcs.pack(m), 4):
            gcs.raw(d)
    gcs.alive_check()
    # NaN / inf / extremes in every numeric field of every message
    sent = 0
    for m in msgs:
        for _, v in variants(m):
            gcs.send(v)
            sent += 1
        gcs.recv(0.0)
    assert sent > 1000
    assert ap.alive(), ap.stderr
    gcs.alive_check()
    assert gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 0) == M.MAV_RESULT_ACCEPTED  # default rate again
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, 1, 4, 3) == M.MAV_RESULT_ACCEPTED  # back to Hold
    # the commands NaN used to kill: now DENIED, not a crash
    for c, params in ((M.MAV_CMD_COMPONENT_ARM_DISARM, [0, math.nan]), (M.MAV_CMD_COMPONENT_ARM_DISARM, [math.nan]),
                      (M.MAV_CMD_DO_SET_MODE, [math.nan, 4, 3]), (M.MAV_CMD_SET_MESSAGE_INTERVAL, [math.inf, 1000]),
                      (M.MAV_CMD_REQUEST_MESSAGE, [math.nan])):
        r = gcs.command(c, *params)
        assert r in (M.MAV_RESULT_DENIED, M.MAV_RESULT_FAILED, M.MAV_RESULT_ACCEPTED), (c, params, r)
        if c != M.MAV_CMD_COMPONENT_ARM_DISARM or math.isnan(params[0]):
            assert r in (M.MAV_RESULT_DENIED, M.MAV_RESULT_FAILED), (c, params, r)
    assert ap.alive(), ap.stderr


def _param_table(gcs: Gcs) -> dict[str, object]:
    gcs.send(gcs.mav.param_request_list_encode(1, 1))
    seen = {}
    first = gcs.wait(lambda m: m.get_type() == "PARAM_VALUE", 10, "PARAM_VALUE")
    seen[first.param_id] = first
    end = time.monotonic() + 20
    while len(seen) < first.param_count and time.monotonic() < end:
        for m in gcs.recv(0.2):
            if m.get_type() == "PARAM_VALUE":
                seen[m.param_id] = m
    assert len(seen) == first.param_count
    return seen


def _take_off(gcs: Gcs) -> None:
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert gcs.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == M.MAV_RESULT_ACCEPTED
    gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and _heartbeat_mode(m) == (4, 2), 30, "take-off mode")
    gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and _heartbeat_mode(m) == (4, 3) and m.base_mode & 128, 120,
             "take-off complete (Hold)")


def _holds_altitude(gcs: Gcs, ap: Proc, n: int = 60, tol: float = 0.5) -> None:
    """``n`` LOCAL_POSITION_NED in a row (30 Hz of sim time) within ``tol`` of the hover altitude."""
    zs = []
    while len(zs) < n:
        zs.append(gcs.z())
    assert ap.alive(), ap.stderr
    assert all(abs(z - HOVER_Z) < tol for z in zs), zs


def _param_set(gcs: Gcs, pid: str, value: float, wire_type: int, what: str):
    """PARAM_SET and its PARAM_VALUE echo, re-sent when no echo comes within 2 s (the MAVLink
    parameter protocol's rule: a datagram may be dropped in a full receive buffer)."""
    for _ in range(5):
        gcs.send(gcs.mav.param_set_encode(1, 1, pid.encode(), value, wire_type))
        try:
            return gcs.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == pid, 2, f"{what} of {pid}")
        except AssertionError:
            continue
    raise AssertionError(f"no {what} of {pid} after 5 PARAM_SETs")


def test_parameter_abuse_in_flight_is_refused_with_the_current_value(flight):
    bridge, ap, gcs = flight
    _take_off(gcs)
    _holds_altitude(gcs, ap)
    table = _param_table(gcs)
    abused = 0
    for pid, pv in table.items():
        kind = pv.param_type
        if kind == M.MAV_PARAM_TYPE_INT32:
            bads = [(float(x), M.MAV_PARAM_TYPE_REAL32) for x in BAD_FLOATS]  # cast NaN/inf by a client
        else:
            bads = [(x, kind) for x in BAD_FLOATS + (-5.0,) if not (pid.startswith("COM_DISARM") and x == -5.0)]
        for value, wire_type in bads:
            echo = _param_set(gcs, pid, value, wire_type, "echo")
            refused = echo.param_value == pv.param_value or (math.isnan(echo.param_value) and math.isnan(pv.param_value))
            # a finite value inside a parameter's range is legal (CAL_* ids take any int32)
            if not refused:
                assert math.isfinite(value) and abs(value) < 1e38 and kind == M.MAV_PARAM_TYPE_REAL32, (pid, value, echo)
                _param_set(gcs, pid, pv.param_value, kind, "restore")
            abused += 1
    assert abused > 100
    # the examples of the issue: refused, value kept
    for pid, value in (("MIS_TAKEOFF_ALT", 1e30), ("MPC_TKO_SPEED", -5.0), ("COM_OF_LOSS_T", -1.0)):
        echo = _param_set(gcs, pid, value, M.MAV_PARAM_TYPE_REAL32, "echo")
        assert echo.param_value == pytest.approx(table[pid].param_value), pid
    _holds_altitude(gcs, ap)


def _setpoint(gcs: Gcs, x=0.0, y=0.0, z=HOVER_Z, vx=0.0, vy=0.0, vz=0.0, mask=0x9C0):
    # position + velocity + yaw used; acceleration (0x1C0) and yaw rate (0x800) ignored
    gcs.send(gcs.mav.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, mask, x, y, z, vx, vy, vz,
                                                           0, 0, 0, 0.0, 0.0))


def test_bad_offboard_setpoints_in_flight_hold_altitude(flight):
    bridge, ap, gcs = flight
    if not (gcs.last.get("HEARTBEAT") and gcs.last["HEARTBEAT"].base_mode & 128):
        _take_off(gcs)
    for _ in range(5):
        _setpoint(gcs)
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, 1, 6) == M.MAV_RESULT_ACCEPTED  # offboard
    _holds_altitude(gcs, ap, 10)
    nan, inf = math.nan, math.inf
    cases = [dict(x=nan, y=nan, z=nan), dict(z=inf), dict(z=-inf), dict(vx=nan, vy=nan, vz=nan), dict(vz=inf),
             dict(z=1e9), dict(x=1e9), dict(z=-1e9), dict(x=nan), dict(z=nan), dict(vz=nan)]
    for case in cases:
        for _ in range(3):
            _setpoint(gcs, **case)
        gcs.alive_check()
    for m in variants(gcs.mav.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0x9C0,
                                                                    0.0, 0.0, HOVER_Z, 0, 0, 0, 0, 0, 0, 0, 0)):
        if "coordinate_frame" in m[0] or "type_mask" in m[0]:
            continue  # another frame / another use of the fields is another (valid) setpoint
        gcs.send(m[1])
    for m in variants(gcs.mav.set_attitude_target_encode(0, 1, 1, 0, [1.0, 0, 0, 0], 0, 0, 0, 0.5)):
        if "type_mask" in m[0]:
            continue
        gcs.send(m[1])
    _setpoint(gcs)
    gcs.alive_check()
    _holds_altitude(gcs, ap)
    assert any("refused" in t for t in gcs.statustexts), gcs.statustexts
    # garbage and bad commands in flight change nothing either
    for n in (3, 300):
        gcs.raw(bytes(RNG.randrange(256) for _ in range(n)))
    for c in (M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_GET_HOME_POSITION):
        for k in range(7):
            for b in BAD_FLOATS:
                p = [0.0] * 7
                p[k] = b
                gcs.send(gcs.mav.command_long_encode(1, 1, c, 0, *p))
    _setpoint(gcs)
    _holds_altitude(gcs, ap)
    hb = gcs.wait(lambda m: m.get_type() == "HEARTBEAT", 10, "HEARTBEAT")
    assert _heartbeat_mode(hb)[0] == 6 and hb.base_mode & 128  # still armed, still offboard
    code, out = ap.stop()
    st = json.loads(out)
    assert st["armed"] is True and st["refused_setpoints"] > 0 and st["sim_disconnected"] is False


# ---------------------------------------------------------------------------- simulator side
class FakeSim:
    """The autopilot's simulator: a TCP server the autopilot connects to."""

    def __init__(self):
        self.srv = socket.socket()
        self.srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen(1)
        self.port = self.srv.getsockname()[1]
        self.mav = M.MAVLink(None, srcSystem=1, srcComponent=200)
        self.conn = None
        self.t = 0
        from tiltsil.bridge.mavlink_io import Parser

        self.parser = Parser()

    def accept(self, timeout=120):
        self.srv.settimeout(timeout)
        self.conn, _ = self.srv.accept()
        self.conn.settimeout(10)

    def pack(self, msg) -> bytes:
        b = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return b

    def sensor(self, **kw):
        self.t += 4000
        f = dict(xacc=0.0, yacc=0.0, zacc=-9.8, xgyro=0.0, ygyro=0.0, zgyro=0.0, xmag=0.2, ymag=0.0, zmag=0.4,
                 abs_pressure=955.0, diff_pressure=0.0, pressure_alt=488.0, temperature=20.0, fields_updated=0x1FFF, id=0)
        f.update(kw)
        return self.mav.hil_sensor_encode(self.t, *f.values())

    def state(self):
        return self.mav.hil_state_quaternion_encode(self.t, [1.0, 0, 0, 0], 0, 0, 0, 473977420, 85455940, 488000,
                                                    0, 0, 0, 0, 0, 0, 0, -1000)

    def gps(self):
        return self.mav.hil_gps_encode(self.t, 3, 473977420, 85455940, 488000, 30, 50, 0, 0, 0, 0, 65535, 10, 0, 0)

    def step(self, extra: bytes = b"", sensor=None) -> None:
        """Send ``extra`` bytes and one good (or the given) HIL_SENSOR; wait for its answer."""
        sensor = sensor or self.sensor()
        self.conn.sendall(extra + self.pack(self.state()) + self.pack(sensor))
        want = sensor.time_usec
        end = time.monotonic() + 10
        while time.monotonic() < end:
            for m in self.parser.feed(self.conn.recv(65536)):
                if getattr(m, "get_type", None) and m.get_type() == "HIL_ACTUATOR_CONTROLS" and m.time_usec == want:
                    return
        raise AssertionError(f"no answer to HIL_SENSOR {want}")

    def close(self):
        if self.conn:
            self.conn.close()
        self.srv.close()


def test_autopilot_simulator_face_survives_bad_sensor_input():
    sim = FakeSim()
    ap = Proc(["autopilot", "--config", "paper_pil", "--sim-port", str(sim.port), "--mavsdk-local-port",
               str(free_port(socket.SOCK_DGRAM)), "--qgc-port", "0", "--json"])
    try:
        sim.accept()
        sim.conn.sendall(sim.pack(sim.gps()))
        for _ in range(3):
            sim.step()
        good = sim.pack(sim.state())
        for n in (1, 7, 300, 5000):
            sim.step(bytes(RNG.randrange(256) for _ in range(n)))
        for d in damaged(good, 20)[:60]:
            sim.step(d)
        for name, m in variants(sim.sensor()):
            if name.startswith("time_usec"):
                continue  # the answer echoes the time: checked below
            sim.step(sensor=m)
        for name, m in variants(sim.state()) + variants(sim.gps()):
            sim.step(sim.pack(m))
        for t in (0, 2 ** 63, 5):  # time jumps: answered all the same
            m = sim.sensor()
            m.time_usec = t
            sim.step(sensor=m)
            sim.t = t
        assert ap.alive(), ap.stderr
    finally:
        sim.close()
    ap.wait_line("simulator link closed", 30)  # it ends by itself when its simulator goes away
    code, out = ap.stop()
    st = json.loads(out)
    assert st["sim_disconnected"] is True and st["unanswered_steps"] == 0, st
    assert st["rejected_sim_messages"].get("HIL_STATE_QUATERNION", 0) > 0


# ---------------------------------------------------------------------------- bridge side
@pytest.fixture()
def bridge_proc():
    port = free_port()
    b = Proc(["bridge", "--config", "paper_pil", "--link", f"tcp://127.0.0.1:{port}", "--speed-factor", "0",
              "--lockstep-timeout-ms", "50", "--idle-timeout-s", "1", "--json"])
    b.wait_line("waiting for PX4", 120)
    try:
        yield b, port
    finally:
        b.kill()


def test_bridge_survives_bad_frames_and_fields(bridge_proc):
    b, port = bridge_proc
    peer = Px4TestPeer(port=port)
    peer.connect(timeout=60)
    peer.run(5, timeout=120)
    last = lambda: peer.of_type("HIL_SENSOR")[-1].time_usec  # noqa: E731
    for n in (1, 3, 100, 10_000, 1_000_000):
        peer.send_raw(bytes(RNG.randrange(256) for _ in range(n)))
        peer.run(1, timeout=20)
    good = bytes(peer.actuator_msg(last(), mode=129).pack(peer.mav))
    for d in damaged(good, 50):
        peer.send_raw(d)
    peer.run(3, timeout=20)
    for name, m in variants(peer.actuator_msg(0, [0.1] * 16, mode=129)):
        if not name.startswith("time_usec"):
            m.time_usec = last()  # an answer to the pending sensor, one field bad
        peer.send(m)
        peer.read(timeout=0.0)
    peer.run(2, timeout=20)
    for _, m in variants(peer.mav.heartbeat_encode(0, 12, 0, 0, 0)):
        peer.send(m)
    peer.run(1, timeout=20)
    for _, m in variants(peer.mav.command_long_encode(0, 0, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 115, 5000, 0, 0, 0, 0, 0)):
        peer.send(m)  # (param2 = -1e38 / -inf-free variants may switch ground truth off: asked again below)
    peer.send(peer.mav.command_long_encode(0, 0, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 115, 5000, 0, 0, 0, 0, 0))
    n_gt = len(peer.of_type("HIL_STATE_QUATERNION"))
    peer.run(3, timeout=20)
    assert len(peer.of_type("HIL_STATE_QUATERNION")) > n_gt  # the session still obeys a good request
    for t in (0, 2 ** 63, 1):  # answer stamps that are no HIL_SENSOR's time
        peer.send(peer.actuator_msg(t))
        peer.run(1, timeout=20)
    assert b.alive(), b.stderr
    peer.close()
    b.wait_line("peer 1: peer disconnected", 20)
    code, out = b.stop()
    st = json.loads(out)
    f = st["faults"]
    assert code == 0 and f.get("internal_error", 0) == 0, st
    for kind in ("garbage", "bad_crc", "truncated_frame", "nonfinite_controls", "bad_command_param", "answer_time_mismatch"):
        assert f.get(kind, 0) > 0, (kind, f)


def _fds(pid: int) -> int:
    import os

    return len(os.listdir(f"/proc/{pid}/fd"))


def test_bridge_connect_kill_cycles_reconnect_idle_and_second_peer(bridge_proc):
    b, port = bridge_proc
    first = socket.create_connection(("127.0.0.1", port), timeout=10)  # the first session builds the
    first.close()  # physics (numba loads, opens what it keeps): count descriptors after it
    b.wait_line("peer 1: ", 60)
    fds0 = _fds(b.p.pid)
    for k in range(15):  # connect / kill, some mid-frame
        s = socket.create_connection(("127.0.0.1", port), timeout=10)
        if k % 3 == 1:
            s.sendall(b"\xfd\x51\x00")
        s.close()
    peers = []
    for k in range(3):  # close and reconnect at once: accepted each time, not refused
        p = Px4TestPeer(port=port)
        p.connect(timeout=20)
        p.run(3, timeout=60)
        p.close()
        peers.append(p)
    # an idle peer (never a valid frame) is dropped after --idle-timeout-s
    idle = socket.create_connection(("127.0.0.1", port), timeout=10)
    b.wait_line("no valid MAVLink within", 30)
    idle.close()
    # a second PX4 while one is active is refused; the first keeps stepping
    p1 = Px4TestPeer(port=port)
    p1.connect(timeout=20)
    p1.run(3, timeout=60)
    second = socket.create_connection(("127.0.0.1", port), timeout=10)
    second.settimeout(10)
    try:
        got = second.recv(100)
    except ConnectionResetError:
        got = b""
    assert got == b""  # closed by the bridge
    second.close()
    p1.run(3, timeout=60)
    assert b.alive(), b.stderr
    p1.close()
    b.wait_line(f"peer {1 + 15 + 3 + 2}: peer disconnected", 30)
    assert _fds(b.p.pid) <= fds0  # nothing leaked over the cycles
    code, out = b.stop()
    st = json.loads(out)
    assert code == 0 and st["refused_peers"] == 1 and st["idle_peers"] >= 1, st
    assert st["faults"].get("internal_error", 0) == 0
    assert all(s["steps"] >= 0 for s in st["sessions"])
