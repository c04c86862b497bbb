"""The MAVLink hot path's own packers and decoders against pymavlink (the second method), byte
for byte and value for value:

* ``GcsLink._pack`` (a precompiled FramePacker per message) writes the frames pymavlink's
  ``msg.pack`` writes, for every message of the dialect without text fields, with the sequence
  numbers running on; pymavlink parses them back;
* the high-rate streams packed straight from the estimate (ATTITUDE_QUATERNION, LOCAL_POSITION_NED,
  ATTITUDE, GLOBAL_POSITION_INT) are the bytes of ``_build`` + pymavlink's pack;
* a step's streams go out one message per datagram, as pymavlink reads them;
* the light tuples (``bridge.mavlink_io.LightMessage``) carry pymavlink's values, and the parser's
  back-to-back fast path gives what pymavlink's stream parser gives, damage included;
* the actuator maps in Python floats (bridge ``decode_controls``, autopilot ``_controls_of``) are
  bit for bit the numpy functions they replace, and still reject NaN.
"""

from __future__ import annotations

import math
import socket

import numpy as np
import pytest
from _procs import free_port
from pymavlink.dialects.v20 import common as M

from tiltsil.autopilot import runner as runner_mod
from tiltsil.autopilot.estimate import GpsFix, StateEstimate
from tiltsil.autopilot.runner import Autopilot, Ports
from tiltsil.bridge.actuators import BadControls, decode_controls
from tiltsil.bridge.mavlink_io import Parser
from tiltsil.config import load_vehicle
from pathlib import Path
from tiltsil.vehicle_model.actuator_map import (control_from_motor_speed, control_from_tilt, motor_speed_from_control,
                                                tilt_from_control)

CFG = load_vehicle(Path(__file__).resolve().parent.parent / "configs" / "paper_pil.toml")


def _value(rng, t: str, n: int):
    def one():
        if t in ("float", "double"):
            return float(np.float32(rng.normal(0, 1e3))) if t == "float" else float(rng.normal(0, 1e3))
        bits = int(t.rstrip("_t").lstrip("u").replace("int", "") or 8)
        lo, hi = (0, 2**bits - 1) if t.startswith("u") else (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1)
        return lo + int(rng.integers(0, 2**32)) * (hi - lo) // (2**32 - 1)  # (uint64 past int64)

    return [one() for _ in range(n)] if n else one()


def _link():
    ap = Autopilot(CFG, Ports(sim_port=free_port(), mavsdk_port=free_port(socket.SOCK_DGRAM),
                              mavsdk_local_port=free_port(socket.SOCK_DGRAM), qgc_port=0))
    return ap


def test_every_message_packs_as_pymavlink():
    ap = _link()
    try:
        link = ap.gcs
        ref = M.MAVLink(None, srcSystem=link.mav.srcSystem, srcComponent=link.mav.srcComponent)
        rng = np.random.default_rng(11)
        n = 0
        for cls in sorted(M.mavlink_map.values(), key=lambda c: c.id):
            if any(t == "char" for t in cls.fieldtypes):
                continue
            for k in range(3):
                vals = [_value(rng, t, cls.array_lengths[cls.ordered_fieldnames.index(f)] if cls.array_lengths else 0)
                        for f, t in zip(cls.fieldnames, cls.fieldtypes)]
                if k == 2:  # zeros at the end: MAVLink 2's truncated payload
                    vals = [[0] * len(v) if isinstance(v, list) else 0 for v in vals]
                msg = cls(*vals)
                ref.seq = link.mav.seq
                want = bytes(msg.pack(ref))
                got = link._pack(msg)
                assert got == want, (cls.msgname, k)
                back = M.MAVLink(None).decode(bytearray(got))
                assert back.get_type() == cls.msgname
                n += 1
        assert n > 300 and link.mav.seq == n % 256
    finally:
        ap.gcs.close()


def test_fast_streams_are_the_built_frames():
    ap = _link()
    try:
        link = ap.gcs
        est = link.est
        rng = np.random.default_rng(5)
        est.have_state = True
        est.sensor_time_us = 123_456_789
        ref = M.MAVLink(None, srcSystem=link.mav.srcSystem, srcComponent=link.mav.srcComponent)
        for _ in range(200):
            s = est.state
            q = rng.normal(size=4)
            s.quat = q / np.linalg.norm(q)
            s.omega_frd = rng.normal(0, 2, 3)
            s.position_ned = rng.normal(0, 50, 3)
            s.velocity_ned = rng.normal(0, 400, 3)  # past int16 cm/s: GLOBAL_POSITION_INT's clip
            s.lat_e7, s.lon_e7, s.alt_mm = 473977420, 85455940, int(rng.integers(0, 10**6))
            for name in ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ATTITUDE", "GLOBAL_POSITION_INT"):
                ref.seq = link.mav.seq
                want = bytes(link._build(name).pack(ref))
                got = {"ATTITUDE_QUATERNION": link._frame_attitude_quaternion, "LOCAL_POSITION_NED": link._frame_local_position_ned,
                       "ATTITUDE": link._frame_attitude, "GLOBAL_POSITION_INT": link._frame_global_position_int}[name]()
                assert got == want, name
        est.have_state = False
        assert link._frame_local_position_ned() is None
    finally:
        ap.gcs.close()


def test_a_steps_streams_are_datagrams_pymavlink_reads():
    """Every stream due at the first step goes out, one message per datagram (a step's streams in
    one datagram were tried: MAVSDK's Mission-plugin flight broke), with running sequence numbers."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    ap = Autopilot(CFG, Ports(sim_port=free_port(), mavsdk_port=rx.getsockname()[1],
                              mavsdk_local_port=free_port(socket.SOCK_DGRAM), qgc_port=0))
    try:
        link = ap.gcs
        est = link.est
        est.have_state = True
        est.sensor_count = 1
        est.gps = GpsFix(0, 473977420, 85455940, 488000, 30, 40, 0, 0, 0, 0, 65535, 3, 12)
        est.origin_e7 = (473977420, 85455940, 488000)
        est.state = StateEstimate()
        est.sensor_time_us = 4000
        link.tick(4000)  # the first step: every stream is due
        rx.settimeout(0.3)
        grams = []
        try:
            while True:
                grams.append(rx.recvfrom(65536)[0])
        except socket.timeout:
            pass
        batches = [M.MAVLink(None).parse_buffer(g) for g in grams]
        assert all(len(b) == 1 for b in batches)
        msgs = [b[0] for b in batches]
        names = [m.get_type() for m in msgs]
        assert {"HEARTBEAT", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "SYS_STATUS"} <= set(names)
        assert len(names) >= 10 and link.endpoints[0].tx == len(names)
        assert [m.get_seq() for m in msgs] == [(msgs[0].get_seq() + k) % 256 for k in range(len(msgs))]
    finally:
        ap.gcs.close()
        rx.close()


def _sim_frames(rng, mav):
    f = lambda: float(np.float32(rng.normal(0, 100)))  # noqa: E731
    out = []
    for k in range(60):
        for m in (M.MAVLink_hil_sensor_message(int(rng.integers(0, 2**60)), *[f() for _ in range(13)], 0x1FFF, k % 3),
                  M.MAVLink_hil_gps_message(int(rng.integers(0, 2**60)), 3, 473977418, 85455938, 488000, 30, 50, 10, -5, 7, 0,
                                            65535, 10, 0, 0),
                  M.MAVLink_hil_state_quaternion_message(int(rng.integers(0, 2**60)), [f(), f(), f(), f()], f(), f(), f(),
                                                         473977418, 85455938, 488000, 1, -2, 3, 4, 5, -6, 7, -8),
                  M.MAVLink_hil_actuator_controls_message(int(rng.integers(0, 2**60)), [f() for _ in range(16)], 129, 1),
                  M.MAVLink_heartbeat_message(2, 12, 128, 0, 4, 3),
                  M.MAVLink_hil_sensor_message(0, *([0.0] * 13), 0, 0)):
            out.append(bytes(m.pack(mav)))
            mav.seq = (mav.seq + 1) % 256
    return out


@pytest.mark.parametrize("damage", [False, True])
def test_light_parser_gives_pymavlinks_messages(damage):
    rng = np.random.default_rng(9)
    frames = _sim_frames(rng, M.MAVLink(None, srcSystem=1, srcComponent=200))
    stream = bytearray(b"".join(frames))
    if damage:  # flipped bytes and a cut: faults, and every intact frame still found
        for i in rng.choice(len(stream), 25, replace=False):
            stream[i] ^= 0x5A
        del stream[len(stream) // 2: len(stream) // 2 + 7]
    light = Parser(light=(M.MAVLINK_MSG_ID_HIL_SENSOR, M.MAVLINK_MSG_ID_HIL_GPS, M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION,
                          M.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS))
    plain = Parser()
    got, want = [], []
    pos = 0
    while pos < len(stream):  # reads of uneven sizes, as TCP gives them
        n = int(rng.integers(1, 400))
        got += light.feed(bytes(stream[pos:pos + n]))
        want += plain.feed(bytes(stream[pos:pos + n]))
        pos += n
    assert len(got) == len(want) and len(got) > 0
    for a, b in zip(got, want):
        assert type(a).__name__ == type(b).__name__ or a.get_type() == b.get_type()
        if hasattr(b, "kind"):  # a fault: the same fault
            assert (a.kind, a.nbytes) == (b.kind, b.nbytes)
            continue
        if hasattr(b, "msgid"):  # an unknown frame
            assert a == b
            continue
        da, db = a.to_dict(), b.to_dict()
        assert da.keys() == db.keys()
        for k in db:
            va, vb = da[k], db[k]
            assert va == vb or (isinstance(vb, float) and math.isnan(vb) and math.isnan(va)), (b.get_type(), k)
            assert type(va) is type(vb), (b.get_type(), k)
        assert a.get_msgId() == b.get_msgId()
    if not damage:  # pymavlink's own stream parser: the same messages
        ref = M.MAVLink(None).parse_buffer(bytes(stream))
        assert [m.get_type() for m in ref] == [m.get_type() for m in got]
        assert getattr(got[0], "id", None) == ref[0].id  # HIL_SENSOR's own field "id"


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # np.sin(inf), as the numpy maps warn
def test_actuator_maps_in_floats_are_numpys():
    rng = np.random.default_rng(2)
    edge = [-0.0, 0.0, 1.0, -1.0, -1e-3, 1.001, -1.001, 5e-324, -5e-324, 0.9999999999999999, 0.5]
    n_ok = 0
    for k in range(4000):
        v = [float(x) for x in rng.uniform(-1.001, 1.001, 8)]
        if k < 1500:
            v = [edge[(k * 7 + i * 3 + k // 11) % len(edge)] for i in range(8)]
        try:
            cmd = decode_controls(CFG, v + [0.0] * 8, 129)
        except BadControls:
            continue
        n_ok += 1
        assert cmd.motor_speed_rad_s.tobytes() == motor_speed_from_control(CFG, np.array(v[:4])).tobytes()
        assert cmd.tilt_rad.tobytes() == tilt_from_control(CFG, np.array(v[4:8])).tobytes()
    assert n_ok > 500
    wmax = CFG.rotor.max_speed_rad_s
    for k in range(4000):
        omega = rng.uniform(-0.2, 1.2, 4) * wmax
        alpha = rng.uniform(-7, 7, 4)
        if k % 5 == 0:
            omega[k % 4] = [-0.0, 0.0, wmax, np.inf][k % 4]
        got = runner_mod._controls_of(CFG, omega, alpha)
        want = np.zeros(16)
        want[0:4] = control_from_motor_speed(CFG, omega)
        want[4:8] = control_from_tilt(CFG, alpha)
        assert got.tobytes() == want.tobytes()
    for bad in (np.array([np.nan, 1.0, 1.0, 1.0]),):
        with pytest.raises(FloatingPointError):
            runner_mod._controls_of(CFG, bad, np.zeros(4))
    with pytest.raises(FloatingPointError):
        runner_mod._controls_of(CFG, np.ones(4), np.array([0.0, np.inf, 0.0, 0.0]))
    for bad in (math.nan, math.inf, -math.inf, 1.5, -0.01):
        with pytest.raises(BadControls):
            decode_controls(CFG, [bad, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0] + [0.0] * 8, 129)
