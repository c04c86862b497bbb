"""LockstepSession (pure state machine) with injected wall time: lockstep rules, bounded wait,
bad input, actuator mapping, ground truth, HITL forwarding. No sockets, no sleeps."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace as NS

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from tiltsil.bridge.faults import FaultLog
from tiltsil.bridge.mavlink_io import Parser
from tiltsil.bridge.messages import ACCEL_BITS, BARO_BITS, GYRO_BITS, MAG_BITS
from tiltsil.bridge.session import LockstepSession, SessionOptions
from tiltsil.config import load_vehicle

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.fixture(scope="module")
def cfg():
    return load_vehicle(CONFIGS / "paper_pil.toml")


class StandInPhysics:
    """Test-only stand-in for vehicle_model.simulator.Simulator (records commands/advances)."""

    period_us = 1000

    def __init__(self):
        self.time_us = 0
        self.commands = []
        self.advances = []

    @property
    def state(self):
        return NS(
            time_us=self.time_us,
            position_ned=np.array([1.0, 2.0, -3.0]),
            velocity_ned=np.array([0.5, 0.0, -0.25]),
            quat=np.array([1.0, 0.0, 0.0, 0.0]),
            omega_frd=np.array([0.1, 0.2, 0.3]),
            specific_force_frd=np.array([0.0, 0.0, -9.80665]),
        )

    def command(self, motor, tilt):
        self.commands.append((np.array(motor), np.array(tilt)))

    def advance(self, dt_us):
        assert dt_us % self.period_us == 0
        self.advances.append(dt_us)
        self.time_us += dt_us


class StandInSensors:
    def sample(self, st):
        t = st.time_us
        return NS(
            accel=np.array([0.0, 0.0, -9.8]),
            gyro=np.zeros(3),
            mag=np.array([0.21, 0.0, 0.42]) if t % 12000 == 0 else None,
            baro=NS(abs_pressure_hpa=955.98, pressure_alt_m=488.0, temperature_c=25.0) if t % 20000 == 0 else None,
            gps=None,
        )


class Wire:
    """The peer's side of the byte stream: its own encoder and a parser of what it receives."""

    def __init__(self):
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser = Parser()

    def enc(self, msg) -> bytes:
        b = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return b

    def act(self, t, controls=None, mode=1, flags=1) -> bytes:
        c = (list(controls) if controls is not None else []) + [0.0] * 16
        return self.enc(self.mav.hil_actuator_controls_encode(t, c[:16], mode, flags))

    def gt_request(self, interval=5000) -> bytes:
        return self.enc(self.mav.command_long_encode(0, 0, 511, 0, 115, interval, 0, 0, 0, 0, 0))

    def decode(self, out) -> list:
        msgs = []
        for frame in out.to_peer:
            msgs += [m for m in self.parser.feed(frame) if hasattr(m, "get_type")]
        return msgs


def _names(msgs):
    return [m.get_type() for m in msgs]


@pytest.fixture
def make(cfg):
    lines = []

    def _make(**kw):
        phys = StandInPhysics()
        faults = FaultLog(lines.append)
        sess = LockstepSession(cfg, phys, StandInSensors(), SessionOptions(**kw), faults, lines.append)
        return sess, phys, Wire(), lines

    return _make


def _sensors(msgs):
    return [m for m in msgs if m.get_type() == "HIL_SENSOR"]


def test_start_sends_heartbeat_and_first_sensor(make):
    sess, phys, w, _ = make(speed_factor=0)
    msgs = w.decode(sess.start(0.0))
    assert _names(msgs)[:2] == ["HEARTBEAT", "HIL_SENSOR"]
    s = _sensors(msgs)[0]
    assert s.time_usec == 4000 and s.id == 0
    assert s.fields_updated & (ACCEL_BITS | GYRO_BITS) == ACCEL_BITS | GYRO_BITS
    assert phys.advances == [4000]  # one interval = 4 physics steps of 1 ms


def test_free_run_then_lockstep_exact_steps(make):
    sess, phys, w, _ = make(speed_factor=1.0, timeout_s=10.0)
    w.decode(sess.start(0.0))
    # free-run: paced by wall time, no waiting for the peer
    msgs = w.decode(sess.tick(0.0200001))
    assert [s.time_usec for s in _sensors(msgs)] == [8000, 12000, 16000, 20000, 24000]
    assert sess.phase == sess.FREE_RUN
    # first lockstep answer (to the latest sensor): exactly one interval, next sensor released
    t = phys.time_us
    msgs = w.decode(sess.receive(w.act(t), 0.021))
    assert sess.phase == sess.LOCKSTEP
    assert phys.time_us == t + 4000
    # sensor is paced to real time: held until its wall time
    assert _sensors(msgs) == []
    assert sess.next_wakeup(0.021) == pytest.approx(0.004, abs=1e-9)
    # without an answer, wall time passing never advances sim time (only the timeout re-sends)
    msgs = w.decode(sess.tick(0.026))
    assert [s.time_usec for s in _sensors(msgs)] == [t + 4000]
    for _ in range(5):
        w.decode(sess.tick(0.5))
    assert phys.time_us == t + 4000
    assert all(a == 4000 for a in phys.advances)


def test_lockstep_fast_one_interval_per_answer(make):
    sess, phys, w, _ = make(speed_factor=0, timeout_s=10.0)
    msgs = w.decode(sess.start(0.0))
    times = []
    for _ in range(50):
        s = _sensors(msgs)[-1]
        times.append(s.time_usec)
        msgs = w.decode(sess.receive(w.act(s.time_usec), 0.0))
    assert np.all(np.diff(times) == 4000)
    assert sess.steps == 51 and sess.answers == 50 and sess.timeouts == 0


def test_free_run_sensors_answered_late_are_stale(make):
    sess, phys, w, _ = make(speed_factor=0, timeout_s=10.0)
    w.decode(sess.start(0.0))
    w.decode(sess.tick(0.02))  # free run at 1x: 5 more sensors (8000..24000)
    latest = phys.time_us
    # PX4 answers an older free-run sensor first: lockstep engages, but waits for the latest
    msgs = w.decode(sess.receive(w.act(8000), 0.021))
    assert sess.phase == sess.LOCKSTEP and phys.time_us == latest and _sensors(msgs) == []
    for t in (12000, 16000, 20000):
        w.decode(sess.receive(w.act(t), 0.021))
    assert phys.time_us == latest and sess.stale_answers == 4
    msgs = w.decode(sess.receive(w.act(latest), 0.021))
    assert phys.time_us == latest + 4000
    assert [s.time_usec for s in _sensors(msgs)] == [latest + 4000]


def test_bounded_wait_resends_without_advancing(make):
    sess, phys, w, lines = make(speed_factor=0, timeout_s=0.1)
    w.decode(sess.start(0.0))
    w.decode(sess.receive(w.act(4000), 0.0))
    t = phys.time_us
    assert t == 8000
    assert sess.next_wakeup(0.0) == pytest.approx(0.1)
    resent = []
    now = 0.0
    for _ in range(7):
        now += 0.1001
        resent += _sensors(w.decode(sess.tick(now)))
    assert sess.timeouts == 7
    assert [s.time_usec for s in resent] == [t] * 7  # the same HIL_SENSOR again
    assert phys.time_us == t  # sim time held
    assert sum("lockstep timeout" in ln for ln in lines) == 1  # rate-limited log
    # the peer answers the re-sent sensor twice: only one interval
    w.decode(sess.receive(w.act(t) + w.act(t), now))
    assert phys.time_us == t + 4000 and sess.stale_answers == 1


def test_actuator_mapping_armed_and_disarmed(make, cfg):
    sess, phys, w, _ = make(speed_factor=0, timeout_s=10.0)
    w.decode(sess.start(0.0))
    c = [0.5, 1.0, 0.0, 0.25, 1.0, -1.0, 0.5, 0.0] + [0.7] * 8
    w.decode(sess.receive(w.act(4000, c, mode=129), 0.0))
    motor, tilt = phys.commands[-1]
    wmax = cfg.rotor.max_speed_rad_s
    amax = math.radians(min(cfg.tilt.range_deg, 180.0))
    np.testing.assert_allclose(motor, np.array([0.5, 1.0, 0.0, 0.25]) * wmax)
    np.testing.assert_allclose(tilt, np.array([1.0, -1.0, 0.5, 0.0]) * amax)
    # disarmed (mode without bit 128, e.g. HITL-style 1|64): motors 0, tilts 0
    w.decode(sess.receive(w.act(8000, c, mode=1 | 64), 0.0))
    motor, tilt = phys.commands[-1]
    assert np.all(motor == 0) and np.all(tilt == 0)
    # HITL-style armed mode mask (custom|stabilize|hil|armed) still counts as armed
    w.decode(sess.receive(w.act(12000, c, mode=1 | 16 | 32 | 128), 0.0))
    assert phys.commands[-1][0][1] == pytest.approx(wmax)


def _corrupt_crc(frame: bytes) -> bytes:
    b = bytearray(frame)
    b[-1] ^= 0xFF
    return bytes(b)


def _unknown_id(frame: bytes) -> bytes:
    b = bytearray(frame)
    b[7], b[8], b[9] = 0x60, 0xEA, 0x00  # message id 60000: not in common.xml
    return bytes(b)


@pytest.mark.parametrize(
    "kind, make_bad",
    [
        ("garbage", lambda w, t: b"\x00\x01hello, not mavlink\x02" * 5),
        ("bad_crc", lambda w, t: _corrupt_crc(w.act(t, mode=129))),
        ("truncated_frame", lambda w, t: w.act(t, mode=129)[:40]),
        ("nonfinite_controls", lambda w, t: w.act(t, [float("nan")] * 4, mode=129)),
        ("nonfinite_controls", lambda w, t: w.act(t, [0.5, float("inf"), 0.5, 0.5], mode=129)),
        ("controls_out_of_range", lambda w, t: w.act(t, [0.5, 0.5, 1.5, 0.5], mode=129)),
        ("controls_out_of_range", lambda w, t: w.act(t, [0.5] * 4 + [0.0, -3.0], mode=129)),
    ],
)
def test_bad_input_never_steps_physics(make, kind, make_bad):
    sess, phys, w, lines = make(speed_factor=0, timeout_s=0.1)
    w.decode(sess.start(0.0))
    w.decode(sess.receive(w.act(4000), 0.0))  # lockstep engaged, now awaiting t = 8000
    t, n_adv, n_cmd = phys.time_us, len(phys.advances), len(phys.commands)
    bad = make_bad(w, t)
    out = sess.receive(bad, 0.01)
    assert _sensors(w.decode(out)) == []
    assert phys.time_us == t and len(phys.advances) == n_adv and len(phys.commands) == n_cmd
    if kind == "truncated_frame":  # the cut frame is noticed when the next one arrives
        w.decode(sess.receive(w.act(t), 0.02))
        assert phys.time_us == t + 4000  # ... and that next frame is not lost
    else:
        w.decode(sess.receive(w.act(t), 0.02))
        assert phys.time_us == t + 4000
    assert sess.faults.counts[kind] >= 1
    assert sum(f"fault {kind}" in ln for ln in lines) == 1


def test_fault_flood_logs_once_per_kind(make):
    sess, phys, w, lines = make(speed_factor=0)
    w.decode(sess.start(0.0))
    for _ in range(500):
        sess.receive(b"\x01\x02\x03" + _corrupt_crc(w.act(4000)), 0.0)
    # re-synchronising inside a bad frame can occasionally merge or split one (a magic byte
    # in its payload); the count stays close to the truth and the log stays short
    assert 480 <= sess.faults.counts["bad_crc"] <= 520
    assert sum("fault" in ln for ln in lines) <= 3


def test_ground_truth_only_after_request(make):
    sess, phys, w, _ = make(speed_factor=0, timeout_s=10.0)
    msgs = w.decode(sess.start(0.0))
    msgs = w.decode(sess.receive(w.act(4000), 0.0))
    assert "HIL_STATE_QUATERNION" not in _names(msgs)
    sess.receive(w.gt_request(), 0.0)
    msgs = w.decode(sess.receive(w.act(8000), 0.0))
    gt = [m for m in msgs if m.get_type() == "HIL_STATE_QUATERNION"]
    assert len(gt) == 1
    g = gt[0]
    assert g.time_usec == 12000
    assert list(g.attitude_quaternion) == [1.0, 0.0, 0.0, 0.0]
    assert (g.rollspeed, g.pitchspeed, g.yawspeed) == pytest.approx((0.1, 0.2, 0.3))
    assert (g.vx, g.vy, g.vz) == (50, 0, -25)  # cm/s
    assert g.zacc == -1000  # mG
    assert g.alt == pytest.approx((488.0 + 3.0) * 1000, abs=2)  # mm, 3 m up
    sess.receive(w.gt_request(-1), 0.0)
    msgs = w.decode(sess.receive(w.act(12000), 0.0))
    assert "HIL_STATE_QUATERNION" not in _names(msgs)


def test_fields_updated_groups(make):
    sess, phys, w, _ = make(speed_factor=0, timeout_s=10.0)
    msgs = w.decode(sess.start(0.0))
    seen = []
    for _ in range(60):
        s = _sensors(msgs)[-1]
        seen.append(s)
        msgs = w.decode(sess.receive(w.act(s.time_usec), 0.0))
    for s in seen:
        f = s.fields_updated
        for group in (ACCEL_BITS, GYRO_BITS, MAG_BITS, BARO_BITS):
            assert f & group in (0, group)  # every bit of a group, or none
        assert bool(f & MAG_BITS) == (s.time_usec % 12000 == 0)
        assert bool(f & BARO_BITS) == (s.time_usec % 20000 == 0)
        if f & BARO_BITS:
            assert s.abs_pressure == pytest.approx(955.98) and s.temperature == 25.0
        else:
            assert s.abs_pressure == 0.0


def test_hitl_heartbeats_until_answered_then_realtime_and_forwarding(make):
    sess, phys, w, _ = make(hitl=True)
    msgs = w.decode(sess.start(0.0))
    assert _names(msgs) == ["HEARTBEAT"]
    hb = 0
    for k in range(1, 11):
        hb += _names(w.decode(sess.tick(k * 0.1001))).count("HEARTBEAT")
    assert hb == 10 and phys.time_us == 0  # nothing but heartbeats, no physics
    # the board answers with its heartbeat: forwarded to the GCS side, sensors start
    board_hb = w.enc(w.mav.heartbeat_encode(2, 12, 0, 0, 3))
    out = sess.receive(board_hb, 1.05)
    assert out.to_gcs == [board_hb]
    msgs = w.decode(sess.tick(1.05 + 0.02 + 1e-9))
    # 20 ms in one late tick: physics steps all 6 intervals (real time), but only the newest
    # HIL_SENSOR goes (PX4 would stamp a burst of them with one reception time)
    assert phys.time_us == 6 * 4000 and sess.phase == sess.HITL_RUN
    assert [s.time_usec for s in _sensors(msgs)] == [6 * 4000] and sess.sensors_coalesced == 5
    assert w.decode(sess.tick(1.05 + 0.024 + 1e-9)) and sess.sensors_coalesced == 5  # on time: one step, one sample
    # HITL: ground-truth requests are ignored, no lockstep: actuators do not step physics
    sess.receive(w.gt_request(), 1.1)
    t = phys.time_us
    out = sess.receive(w.act(123, [0.5] * 4, mode=1 | 32 | 128, flags=0b1111), 1.07)
    assert phys.time_us == t and out.to_gcs == []
    msgs = w.decode(sess.tick(1.09))
    assert "HIL_STATE_QUATERNION" not in _names(msgs)
    assert phys.commands[-1][0][0] > 0  # latest command in use
    # GCS -> board: valid frames forwarded, garbage dropped and counted
    gcs_hb = w.enc(w.mav.heartbeat_encode(6, 8, 0, 0, 4))
    out = sess.receive_gcs(b"junk" + gcs_hb, 1.1)
    assert out.to_peer == [gcs_hb]
    assert sess.faults.counts["gcs_garbage"] == 1


def test_options_validation():
    with pytest.raises(ValueError):
        SessionOptions(speed_factor=-1)
    with pytest.raises(ValueError):
        SessionOptions(timeout_s=0)


def test_non_lockstep_peer_stays_free_running(make, cfg):
    """A PX4 built without lockstep (flags bit 0 clear): commands apply, time stays paced."""
    sess, phys, w, _ = make(speed_factor=1.0, timeout_s=0.1)
    w.decode(sess.start(0.0))
    w.decode(sess.receive(w.act(4000, [0.5] * 4, mode=129, flags=0), 0.001))
    assert sess.phase == sess.FREE_RUN and phys.time_us == 4000
    msgs = w.decode(sess.tick(0.0120001))
    assert [s.time_usec for s in _sensors(msgs)] == [8000, 12000, 16000]
    assert phys.commands[-1][0][0] == pytest.approx(0.5 * cfg.rotor.max_speed_rad_s)
    assert sess.timeouts == 0


def test_reused_message_objects_carry_no_stale_fields():
    """messages.py re-fills one pymavlink message object per encoder: a sample without a group
    must not inherit the previous sample's values, and the frames decode to what was given."""
    from tiltsil.bridge import messages
    from tiltsil.bridge.mavlink_io import Encoder

    enc = Encoder()
    full = NS(accel=np.array([0.1, 0.2, -9.8]), gyro=np.array([0.01, 0.02, 0.03]), mag=np.array([0.2, 0.0, 0.4]),
              baro=NS(abs_pressure_hpa=955.5, pressure_alt_m=488.0, temperature_c=21.0))
    imu_only = NS(accel=np.array([1.0, 2.0, 3.0]), gyro=np.array([4.0, 5.0, 6.0]), mag=None, baro=None)
    p = Parser()
    f1, bits1 = messages.hil_sensor(enc, 4000, full)
    f2, bits2 = messages.hil_sensor(enc, 8000, imu_only)
    m1, m2 = p.feed(f1 + f2)
    assert bits1 == ACCEL_BITS | GYRO_BITS | MAG_BITS | BARO_BITS and bits2 == ACCEL_BITS | GYRO_BITS
    assert (m1.time_usec, m1.abs_pressure, m1.temperature) == (4000, pytest.approx(955.5), pytest.approx(21.0))
    assert (m2.time_usec, m2.fields_updated) == (8000, bits2)
    assert (m2.xmag, m2.ymag, m2.zmag, m2.abs_pressure, m2.pressure_alt, m2.temperature) == (0, 0, 0, 0, 0, 0)
    assert [m2.xacc, m2.ygyro] == [1.0, 5.0]
    assert m1.get_seq() + 1 == m2.get_seq()


def test_fast_paths_match_their_references(cfg):
    """The per-step shortcuts give exactly what the plain formulas give: HIL_STATE_QUATERNION
    (one-call clamps) byte for byte against the _clamp_int construction, the session's geodesy
    (precomputed frame, reuse while still) against ned_to_geodetic, and decode_controls' one-
    expression check against the per-channel checks (same command, same fault kind)."""
    from tiltsil.bridge import actuators, messages
    from tiltsil.bridge.mavlink_io import Encoder
    from tiltsil.vehicle_model.geodesy import ned_to_geodetic

    rng = np.random.default_rng(7)
    edge = [0.0, -0.0, 0.005, 0.015, 327.675, 1e9, -1e9, math.nan, math.inf, -math.inf]
    enc_a, enc_b = Encoder(), Encoder()
    for k in range(400):
        v = rng.normal(0, 5, 9) if k >= 40 else np.array([edge[k % 10]] * 9)
        st = NS(time_us=4000 * k, quat=np.array([1.0, 0.0, 0.0, 0.0]), omega_frd=v[:3], velocity_ned=v[3:6],
                specific_force_frd=v[6:9] * 3)
        lat, lon, alt = 47.0 + float(v[0]), 8.0 + float(v[1]), float(v[2]) * 1e3
        ref = mavlink2.MAVLink_hil_state_quaternion_message(
            st.time_us, [1.0, 0.0, 0.0, 0.0], *(float(x) for x in v[:3]),
            messages._clamp_int(lat * 1e7, -2**31 + 1, 2**31 - 1), messages._clamp_int(lon * 1e7, -2**31 + 1, 2**31 - 1),
            messages._clamp_int(alt * 1000.0, -2**31 + 1, 2**31 - 1),
            *(messages._clamp_int(x * 100.0, -32767, 32767) for x in v[3:6]),
            *[messages._clamp_int(math.sqrt(sum((x * 100.0) ** 2 for x in v[3:6])), 0, 65535)] * 2,
            *(messages._clamp_int(x * 3 / messages.G0 * 1000.0, -32767, 32767) for x in v[6:9]))
        assert messages.hil_state_quaternion(enc_a, st, lat, lon, alt) == enc_b.pack(ref)
    sim = NS(time_us=0, period_us=1000)
    sess = LockstepSession(cfg, sim, None, SessionOptions(), log=lambda s: None)
    for k in range(200):
        p = rng.normal(0, 100, 3) if k % 3 else np.array([0.0, -0.0, 0.0])
        assert sess._geodetic(p) == ned_to_geodetic(sess._home, p)
        assert sess._geodetic(p.copy()) == ned_to_geodetic(sess._home, p)

    def slow(c, mode):  # the per-channel checks alone (a numpy float is not `float`: fast path off)
        try:
            return actuators.decode_controls(cfg, [np.float64(c[0]) if type(c[0]) is float else c[0]] + c[1:], mode)
        except actuators.BadControls as e:
            return e.kind

    for k in range(2000):
        c = rng.uniform(-1.01, 1.01, 16).tolist()
        c[:4] = rng.uniform(-0.002, 1.002, 4).tolist()
        if k % 7 == 0:
            c[k % 8] = [math.nan, math.inf, 1, True][k % 4]
        mode = [1, 129][k % 2]
        try:
            got = actuators.decode_controls(cfg, c, mode)
        except actuators.BadControls as e:
            got = e.kind
        want = slow(c, mode)
        if isinstance(want, str):
            assert got == want
        else:
            assert got.armed == want.armed and got.motor_speed_rad_s.tobytes() == want.motor_speed_rad_s.tobytes()
            assert got.tilt_rad.tobytes() == want.tilt_rad.tobytes()


def _frame_of_id(w, msgid: int, payload: bytes) -> bytes:
    """A MAVLink 2 frame of ``msgid`` (an id outside the common dialect; the CRC is what such a
    sender would compute with some CRC_EXTRA: the bridge cannot check it)."""
    from pymavlink import mavutil

    hdr = bytes([0xFD, len(payload), 0, 0, 7, 1, 1, msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16])
    crc = mavutil.x25crc(hdr[1:] + payload)
    crc.accumulate(bytes([123]))
    return hdr + payload + crc.crc.to_bytes(2, "little")


def test_unknown_id_is_counted_apart_from_faults_and_never_steps(make):
    sess, phys, w, lines = make(speed_factor=0, timeout_s=0.1)
    w.decode(sess.start(0.0))
    w.decode(sess.receive(w.act(4000), 0.0))
    t = phys.time_us
    out = sess.receive(_unknown_id(w.act(t)) + w.act(t), 0.01)
    assert phys.time_us == t + 4000 and len(_sensors(w.decode(out))) == 1  # the good frame after it stepped
    assert sess.unknown_ids == {60000: 1} and "unknown_message" not in sess.faults.counts
    assert not any("fault" in ln for ln in lines)
    assert sess.status()["unknown_ids"] == {"60000": 1}


def test_hitl_forwards_frames_of_unknown_ids_both_ways_byte_for_byte(make):
    """PX4's EVENT (410), CURRENT_EVENT_SEQUENCE (411) and CURRENT_MODE (436) are not in the
    bridge's dialect: they reach the ground stations unchanged, and a GCS's REQUEST_EVENT (412)
    reaches the board."""
    sess, phys, w, _ = make(hitl=True)
    sess.start(0.0)
    event = _frame_of_id(w, 410, bytes(range(40)))
    seq = _frame_of_id(w, 411, b"\x05\x00\x00")
    mode = _frame_of_id(w, 436, b"\x00\x00\x04\x03" * 2 + b"\x01")
    hb = w.enc(w.mav.heartbeat_encode(2, 12, 0, 0, 3))
    out = sess.receive(b"\x00junk" + event + seq + hb + mode, 1.0)
    assert out.to_gcs == [event, seq, bytes(hb), mode]
    assert sess.phase == sess.HITL_RUN  # an unknown id is an answer of the board too
    assert sess.unknown_ids == {410: 1, 411: 1, 436: 1} and set(sess.faults.counts) == {"garbage"}
    req = _frame_of_id(w, 412, b"\x01\x01\x05\x00\x05\x00")
    assert sess.receive_gcs(req, 1.1).to_peer == [req]
    assert sess.gcs_unknown_ids == {412: 1}
