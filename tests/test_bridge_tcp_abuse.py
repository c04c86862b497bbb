"""Bridge TCP abuse (issue 16 §5): the one PX4 slot of ``tiltsil bridge`` cannot be held by a
peer that is not a PX4 -- slowloris (a byte at a time, never a frame), many simultaneous
connections, a peer that says HEARTBEAT and then goes silent (half-open) -- and
HIL_ACTUATOR_CONTROLS with NaN / +-inf / 1e30 and time going backwards step nothing wrong. A
legitimate PX4-side peer is served afterwards each time: the test peer, and ``tiltsil
autopilot``, which retries its simulator connection as PX4's simulator_mavlink does.

Loopback only, free ports, bounded counts; waits are on printed lines and received messages."""

from __future__ import annotations

import json
import math
import select
import socket
import threading

import pytest
from _procs import Proc, free_port
from px4_peer import Px4TestPeer


@pytest.fixture()
def bridge():
    port = free_port()
    b = Proc(["bridge", "--config", "paper_pil", "--link", f"tcp://127.0.0.1:{port}", "--speed-factor", "0",
              "--lockstep-timeout-ms", "200", "--json"])  # the default 20 s idle timeout: not what saves us
    b.wait_line("waiting for PX4", 120)
    try:
        yield b, port
    finally:
        b.kill()


class Slowloris(threading.Thread):
    """Connects and trickles one garbage byte per read of the bridge's stream (never a frame)."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=10)
        self.sent = 0
        self.closed_by_bridge = threading.Event()

    def run(self):
        try:
            while True:
                r, _, _ = select.select([self.sock], [], [], 30)
                if not r or not self.sock.recv(4096):
                    break
                self.sock.sendall(b"\xfd" if self.sent == 0 else b"\x00")
                self.sent += 1
        except OSError:
            pass
        self.closed_by_bridge.set()


def _served(port: int, steps: int = 5) -> Px4TestPeer:
    p = Px4TestPeer(port=port)
    p.connect(timeout=30)
    p.run(steps, timeout=60)
    return p


def test_slowloris_and_connection_storms_do_not_hold_the_px4_slot(bridge):
    b, port = bridge
    sl = Slowloris(port)
    sl.start()
    b.wait_line("peer 1 connected", 60)
    p = _served(port)  # while the slowloris still trickles: it is replaced, not us refused
    assert sl.closed_by_bridge.wait(30) and sl.sent > 0
    b.wait_line("replaced by a new connection (sent no valid MAVLink)", 30)
    p.close()
    # many connections at once: silent ones, garbage, a frame header announcing 255 bytes
    storm = []
    for k in range(40):
        s = socket.create_connection(("127.0.0.1", port), timeout=10)
        if k % 3 == 1:
            s.sendall(bytes(range(k, k + 17)))
        elif k % 3 == 2:
            s.sendall(b"\xfd\xff\x00\x00")
        storm.append(s)
    p = _served(port)
    p.run(20, timeout=60)  # and it keeps the slot against the rest of the storm
    for s in storm:
        s.close()
    p.run(5, timeout=60)
    assert b.alive(), b.stderr
    p.close()
    code, out = b.stop()
    st = json.loads(out)
    assert code == 0 and st["preempted_peers"] >= 1 and st["faults"].get("internal_error", 0) == 0, st


def test_bad_actuator_values_and_time_going_backwards(bridge):
    b, port = bridge
    p = _served(port, 10)
    last = p.of_type("HIL_SENSOR")[-1].time_usec
    steps_before = len(p.of_type("HIL_SENSOR"))
    for bad in (math.nan, math.inf, -math.inf, 1e30, -1e30):
        for k in (0, 3, 8, 15):
            c = [0.1] * 16
            c[k] = bad
            p.send(p.actuator_msg(last, c, mode=129))
    p.read(timeout=0.2)
    assert len(p.of_type("HIL_SENSOR")) - steps_before <= 2  # no answer among them: nothing stepped
    for back in (4000, 40_000, 10 ** 9, last):  # stamps going backwards: counted, 1:1 stepping kept
        p.send(p.actuator_msg(max(0, last - back)))
        p.run(1, timeout=20)
    p.run(10, timeout=60)
    times = [m.time_usec for m in p.of_type("HIL_SENSOR")]
    assert all(b2 >= a for a, b2 in zip(times, times[1:]))  # the bridge's sim time never goes back
    p.close()
    code, out = b.stop()
    f = json.loads(out)["faults"]
    assert f.get("nonfinite_controls", 0) + f.get("controls_out_of_range", 0) > 0, f
    assert f.get("answer_time_mismatch", 0) > 0 and f.get("internal_error", 0) == 0, f


def test_autopilot_is_served_after_a_silent_peer_and_retries_until_then(bridge, tmp_path):
    """Reproducer: a peer holding the slot made a connecting ``tiltsil autopilot`` exit
    ("simulator closed"). A HEARTBEAT-then-silent peer holds it now for at most PREEMPT_AFTER_S;
    the autopilot, refused meanwhile, retries and is then served (lockstep engaged)."""
    b, port = bridge
    silent = socket.create_connection(("127.0.0.1", port), timeout=10)
    silent.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    from pymavlink.dialects.v20 import common as M

    silent.sendall(bytes(M.MAVLink(None, srcSystem=1, srcComponent=1).heartbeat_encode(0, 12, 0, 0, 0).pack(
        M.MAVLink(None, srcSystem=1, srcComponent=1))))
    b.wait_line("peer 1 connected", 60)
    ap = Proc(["autopilot", "--config", "paper_pil", "--sim-port", str(port), "--mavsdk-local-port",
               str(free_port(socket.SOCK_DGRAM)), "--qgc-port", "0", "--json"])
    try:
        b.wait_line("lockstep engaged", 180)
        assert ap.alive(), ap.stderr
    finally:
        code, out = ap.stop()
        silent.close()
    st = json.loads(out)
    assert st["sensor_steps"] > 0 and st["unanswered_steps"] == 0, st
    bst = json.loads(b.stop()[1])
    assert bst["preempted_peers"] >= 1, bst


def test_autopilot_retries_a_simulator_that_closes_before_the_first_sensor():
    """PX4's simulator_mavlink waits for a simulator that accepts; a connection closed before
    the first HIL_SENSOR (a slot taken, a simulator restarting) is retried, not an exit."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    srv.settimeout(120)
    port = srv.getsockname()[1]
    ap = Proc(["autopilot", "--config", "paper_pil", "--sim-port", str(port), "--mavsdk-local-port",
               str(free_port(socket.SOCK_DGRAM)), "--qgc-port", "0", "--json"])
    try:
        for _ in range(3):  # accepted and closed at once, three times
            c, _ = srv.accept()
            c.close()
        ap.wait_line("retrying", 60)
        c, _ = srv.accept()  # then a simulator that steps: answered
        from pymavlink.dialects.v20 import common as M

        mav = M.MAVLink(None, srcSystem=1, srcComponent=200)
        c.sendall(bytes(mav.hil_sensor_encode(4000, 0, 0, -9.8, 0, 0, 0, 0.2, 0, 0.4, 955.0, 0, 488.0, 20, 0x1FFF, 0).pack(mav)))
        c.settimeout(30)
        got = b""
        p = M.MAVLink(None)
        p.robust_parsing = True
        answered = False
        while not answered:
            data = c.recv(4096)
            assert data, ap.stderr
            got += data
            answered = any(m.get_type() == "HIL_ACTUATOR_CONTROLS" for m in (p.parse_buffer(data) or []))
        c.close()
        ap.wait_line("simulator link closed", 30)  # after a session: PX4 does not reconnect either
    finally:
        code, out = ap.stop()
        srv.close()
    st = json.loads(out)
    assert st["sim_reconnects"] == 3 and st["answered_steps"] == 1, st
