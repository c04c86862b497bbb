"""SITL contract tests over loopback TCP: the real Simulator/SensorSuite behind the bridge,
and a PX4-side peer following PX4 v1.15's rules (tests/px4_peer.py, on autopilot.sim_link). Assertions count messages
per *sim* second and compare sim times; wall time only bounds how long a test may wait."""

from __future__ import annotations

import socket
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from tiltsil.bridge.cli import physics_factory
from tiltsil.bridge.messages import ACCEL_BITS, BARO_BITS, GYRO_BITS, MAG_BITS
from px4_peer import Px4TestPeer
from tiltsil.bridge.session import SessionOptions
from tiltsil.bridge.sitl import SitlServer
from tiltsil.config import load_vehicle
from _procs import free_port  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.fixture(scope="module")
def cfg():
    return load_vehicle(CONFIGS / "paper_pil.toml")


@pytest.fixture
def bridge(cfg):
    """Start a bridge on an ephemeral loopback port; yields a starter, stops everything after."""
    started = []
    lines: list[str] = []

    def start(**opts):
        o = dict(speed_factor=0.0, timeout_s=5.0)
        o.update(opts)
        srv = SitlServer(cfg, physics_factory(cfg, seed=1), port=0, options=SessionOptions(**o), log=lines.append)
        srv.bind()
        th = threading.Thread(target=srv.serve, daemon=True)
        th.start()
        started.append((srv, th))
        srv.lines = lines
        return srv

    yield start
    for srv, th in started:
        srv.stop()
        th.join(timeout=10)
        assert not th.is_alive()


def _wait(pred, timeout=15.0):
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached")
        time.sleep(0.01)


def _by_sensor_step(peer):
    """Assign every received message to the sim time of the latest HIL_SENSOR before it."""
    t = 0
    out = []
    for r in peer.received:
        if r.name == "HIL_SENSOR":
            t = r.msg.time_usec
        out.append((t, r.name, r.msg))
    return out


def test_contract_message_set_rates_and_units(bridge, cfg):
    srv = bridge()
    peer = Px4TestPeer(port=srv.port)
    peer.connect()
    peer.run(2500, timeout=60)  # 10 s of sim time
    peer.close()
    names = Counter(r.name for r in peer.received)
    assert set(names) == {"HEARTBEAT", "HIL_SENSOR", "HIL_GPS", "HIL_STATE_QUATERNION"}
    sensors = peer.of_type("HIL_SENSOR")
    times = np.array([s.time_usec for s in sensors])
    assert times[0] == 4000 and np.all(np.diff(times) == 4000)  # exact 4000 us steps
    assert all(s.id == 0 for s in sensors)
    # rates per sim second (seconds 1..9 are complete)
    tagged = _by_sensor_step(peer)
    for sec in range(1, 9):
        lo, hi = sec * 1_000_000, (sec + 1) * 1_000_000
        c = Counter(n for t, n, _ in tagged if lo <= t < hi)
        assert c["HIL_SENSOR"] == 250
        assert c["HIL_STATE_QUATERNION"] == 250  # requested at connect: every step
        assert c["HIL_GPS"] == round(cfg.sensors.gps_rate_hz)
        assert c["HEARTBEAT"] == 1
        mags = sum(1 for t, n, m in tagged if n == "HIL_SENSOR" and lo <= t < hi and m.fields_updated & MAG_BITS)
        baros = sum(1 for t, n, m in tagged if n == "HIL_SENSOR" and lo <= t < hi and m.fields_updated & BARO_BITS)
        assert abs(mags - cfg.sensors.mag_rate_hz) <= 1
        assert abs(baros - cfg.sensors.baro_rate_hz) <= 1
    # fields_updated: every bit of each group, or none of it
    for s in sensors:
        for g in (ACCEL_BITS, GYRO_BITS, MAG_BITS, BARO_BITS):
            assert s.fields_updated & g in (0, g)
        assert s.fields_updated & (ACCEL_BITS | GYRO_BITS) == ACCEL_BITS | GYRO_BITS
    # units (vehicle at rest on the ground, disarmed)
    acc = np.array([[s.xacc, s.yacc, s.zacc] for s in sensors])
    assert abs(acc[:, 2].mean() + cfg.environment.gravity_m_s2) < 0.2  # m/s^2, FRD specific force
    assert np.abs(np.array([[s.xgyro, s.ygyro, s.zgyro] for s in sensors])).mean() < 0.05  # rad/s
    mag = [np.linalg.norm([s.xmag, s.ymag, s.zmag]) for s in sensors if s.fields_updated & MAG_BITS]
    assert 0.2 < np.mean(mag) < 0.7  # gauss
    baro = [s for s in sensors if s.fields_updated & BARO_BITS]
    assert 940 < np.mean([b.abs_pressure for b in baro]) < 970  # hPa at 488 m
    assert abs(np.mean([b.pressure_alt for b in baro]) - cfg.environment.home_alt_m) < 5  # m
    assert -20 < np.mean([b.temperature for b in baro]) < 40  # degC
    gps = peer.of_type("HIL_GPS")
    g = gps[-1]
    assert g.fix_type == 3 and g.satellites_visible >= 6
    assert abs(g.lat - cfg.environment.home_lat_deg * 1e7) < 2000  # degE7
    assert abs(g.lon - cfg.environment.home_lon_deg * 1e7) < 2000
    assert abs(g.alt - cfg.environment.home_alt_m * 1000) < 5000  # mm
    assert 0 < g.eph < 1000 and 0 < g.epv < 1000  # cm
    assert g.time_usec > 1_500_000_000_000_000  # UTC us
    dt = np.diff([m.time_usec for m in gps])
    assert np.all(dt >= 0) and np.median(dt) == 1_000_000 // round(cfg.sensors.gps_rate_hz)  # UTC of the fix
    gt = peer.of_type("HIL_STATE_QUATERNION")[-1]
    assert gt.attitude_quaternion[0] == pytest.approx(1.0, abs=1e-6)
    assert abs(gt.alt - cfg.environment.home_alt_m * 1000) < 100  # mm, on the ground
    assert abs(gt.zacc + 1000 * cfg.environment.gravity_m_s2 / 9.80665) <= 2  # mG
    _wait(lambda: srv.session is None)
    st = srv.status()
    assert st["steps"] == 2501 and st["timeouts"] == 0 and st["faults"] == {}


def test_free_run_until_first_actuator_then_lockstep(bridge):
    srv = bridge(speed_factor=1.0)
    peer = Px4TestPeer(port=srv.port, answer_from=12)  # 'booting': ignores the first 12 sensors
    peer.connect()
    peer.run(1, timeout=10)
    first_answered = peer.of_type("HIL_SENSOR")[11]
    free_run = [s.time_usec for s in peer.of_type("HIL_SENSOR")[:12]]
    assert free_run == [4000 * (k + 1) for k in range(12)]  # sent without any answer
    assert first_answered.time_usec == 48000
    # lockstep from now on: sensors only come as answers go out
    _wait(lambda: srv.session is not None and srv.session.phase == "lockstep")
    peer.run(20, timeout=10)
    st = srv.session.status()
    assert st["lockstep_since_us"] >= 48000
    # every answered sensor advanced the clock by exactly one interval
    ts = [s.time_usec for s in peer.of_type("HIL_SENSOR")]
    assert np.all(np.diff(ts) == 4000)
    peer.close()


def test_bounded_wait_when_peer_stops_answering(bridge):
    srv = bridge(timeout_s=0.05)
    peer = Px4TestPeer(port=srv.port)
    peer.connect()
    peer.run(20, timeout=10)
    # stop answering: the bridge times out, re-sends the same HIL_SENSOR, never advances
    _wait(lambda: srv.session.timeouts >= 2)
    held = srv.session.time_us
    t0 = srv.session.timeouts
    n_before = len(peer.of_type("HIL_SENSOR"))
    _wait(lambda: srv.session.timeouts >= t0 + 4)
    deadline = time.monotonic() + 5
    while len(peer.of_type("HIL_SENSOR")) < n_before + 4 and time.monotonic() < deadline:
        peer.read(timeout=0.2)
    resent = peer.of_type("HIL_SENSOR")[n_before:]
    assert len(resent) >= 3 and {s.time_usec for s in resent} == {held}
    assert srv.session.time_us == held
    assert srv.session.status()["sent"]["HIL_SENSOR_RESENT"] >= 4
    n_lines = sum("lockstep timeout" in ln for ln in srv.lines)
    assert 1 <= n_lines < srv.session.timeouts  # logged first, then counted (summary every 10 s)
    # the peer comes back: answering the held sensor (even twice) advances exactly one interval
    peer.answer(resent[-1])
    peer.answer(resent[-1])
    _wait(lambda: srv.session.time_us == held + 4000)
    peer.run(10, timeout=10)
    _wait(lambda: srv.session.time_us > held + 4000)
    assert (srv.session.time_us - held) % 4000 == 0
    assert srv.session.stale_answers >= 1
    peer.close()


def test_new_peer_gets_fresh_simulation(bridge):
    srv = bridge()
    p1 = Px4TestPeer(port=srv.port, controls_fn=lambda m: ([1.0] * 4 + [0.0] * 4, 129))  # full thrust: climbs
    p1.connect()
    p1.run(250, timeout=20)
    # a second PX4 while the first is active is refused
    extra = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
    extra.settimeout(5)
    assert extra.recv(100) == b""
    extra.close()
    gt = p1.of_type("HIL_STATE_QUATERNION")[-1]
    assert gt.vz < -100  # climbing (cm/s, NED)
    p1.close()
    _wait(lambda: srv.session is None)
    p2 = Px4TestPeer(port=srv.port)
    p2.connect()
    p2.run(5, timeout=10)
    s = p2.of_type("HIL_SENSOR")
    assert s[0].time_usec == 4000  # sim time restarts for the new PX4
    gt2 = p2.of_type("HIL_STATE_QUATERNION")[-1]
    assert gt2.vz == 0 and abs(gt2.alt - gt.alt) > 100  # back on the ground
    p2.close()
    _wait(lambda: srv.session is None)
    st = srv.status()
    assert st["peers"] == 2 and st["refused_peers"] == 1
    assert [x["ended"] for x in st["sessions"]] == ["peer disconnected", "peer disconnected"]


def test_bad_input_over_tcp_and_peer_vanishing_mid_frame(bridge):
    srv = bridge(timeout_s=0.05)
    peer = Px4TestPeer(port=srv.port)
    peer.connect()
    peer.run(5, timeout=10)
    _wait(lambda: srv.session.steps == 6)
    t = srv.session.time_us
    good = peer.actuator_msg(t, mode=129).pack(peer.mav)
    bad_crc = bytearray(good)
    bad_crc[-2] ^= 0x55
    peer.send_raw(b"\xff\x00 random garbage \x13\x37" * 3)
    peer.send_raw(bytes(bad_crc))
    peer.send(peer.actuator_msg(t, [float("nan")] * 8, mode=129))
    peer.send(peer.actuator_msg(t, [2.0] * 4, mode=129))
    unknown = bytearray(peer.mav.heartbeat_encode(0, 12, 0, 0, 0).pack(peer.mav))
    unknown[7:10] = b"\x60\xea\x00"
    peer.send_raw(bytes(unknown))
    _wait(lambda: sum(srv.faults.counts.values()) >= 4 and srv.session.unknown_ids)
    assert srv.session.time_us == t  # nothing stepped the physics
    peer.send(peer.actuator_msg(t))
    _wait(lambda: srv.session.time_us == t + 4000)
    f = srv.status()["faults"]
    for kind in ("garbage", "bad_crc", "nonfinite_controls", "controls_out_of_range"):
        assert f.get(kind, 0) >= 1, kind
    assert "unknown_message" not in f and srv.status()["unknown_ids"] == {"60000": 1}  # counted apart, not a fault
    # the peer vanishes in the middle of a frame
    half = peer.actuator_msg(t + 4000).pack(peer.mav)[:30]
    peer.send_raw(half)
    peer.close()
    _wait(lambda: srv.session is None)
    assert srv.faults.counts["truncated_frame"] >= 1
    # the bridge is alive and serves the next PX4
    p2 = Px4TestPeer(port=srv.port)
    p2.connect()
    p2.run(3, timeout=10)
    p2.close()
    assert srv.status()["peers"] == 2




def test_lockstep_with_tiltsil_autopilot_process(bridge):
    """The project's PX4 stand-in (`tiltsil autopilot`, another process) against the bridge."""
    import signal
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    srv = bridge(timeout_s=5.0)
    ap = subprocess.Popen(
        [sys.executable, "-m", "tiltsil", "autopilot", "--config", str(CONFIGS / "paper_pil.toml"),
         "--sim-port", str(srv.port), "--qgc-port", "0", "--mavsdk-port", str(free_port()),
         "--mavsdk-local-port", str(free_port()), "--quiet"],
        cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    try:
        _wait(lambda: srv.session is not None and srv.session.answers >= 500, timeout=120)
        st = srv.session.status()
    finally:
        ap.send_signal(signal.SIGTERM)
        try:
            ap.wait(timeout=30)
        except subprocess.TimeoutExpired:
            ap.kill()
    assert st["phase"] == "lockstep" and st["hil_state_requested"]
    assert st["timeouts"] == 0 and srv.faults.as_dict() == {}
    assert st["received"]["HIL_ACTUATOR_CONTROLS"] >= 500
