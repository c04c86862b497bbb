"""The per-lockstep-step CPU split of a MAVLink flight, measured in one process (for
benchmarks/mission.py): the bridge's ``LockstepSession`` and ``tiltsil autopilot``'s ``Autopilot``
(EKF, the paper's controller) wired back to back with no sockets, a ground station's messages
injected at fixed sim times (offboard setpoints at 20 Hz, arm, OFFBOARD, a level move and an
attitude step), and each stage wrapped in a thread-CPU timer. Deterministic: the same bytes on
both links every run (``digests``), so it doubles as the "same flight" check of a change.

Stages, CPU us per step: each side's total is thread CPU time (``time.thread_time_ns``, less its
own cost, calibrated), shared among its stages in the proportions ``time.perf_counter_ns`` gives
them (thread_time is a system call, ~7 us here: too dear per stage; a preemption lands in a
stage in proportion to its time, so the shares hold under load). The timer's ~0.4 us a call is
in the stages:

* bridge: ``physics`` (Simulator.command + advance), ``sensors`` (SensorSuite.sample),
  ``encode`` (HIL_SENSOR / HIL_GPS / HIL_STATE_QUATERNION frames, the sensor record),
  ``decode`` (the peer parser + decode_controls), ``other`` (the session's own Python);
* autopilot: ``decode`` (SimLink.read: framing, CRC, the light tuples), ``estimator`` (EKF feed
  + publish, the truth of HIL_STATE_QUATERNION), ``commander`` (modes, offboard, AUTO shaping),
  ``controller`` (the controller + allocator + actuator map), ``answer`` (HIL_ACTUATOR_CONTROLS
  packed), ``gcs`` (the telemetry streams, packed), ``other``.
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
import time
from collections import defaultdict

_T = time.perf_counter_ns  # (thread_time_ns is a system call here, ~7 us: it would be most of the figure)


class _Sock:
    """Stands in for both sockets: keeps what is sent, gives what is put in ``inbox``."""

    def __init__(self):
        self.out: list[bytes] = []
        self.inbox = b""

    def send(self, b):
        self.out.append(bytes(b))
        return len(b)

    def sendall(self, b):
        self.out.append(bytes(b))

    def sendto(self, b, addr):
        self.out.append(bytes(b))
        return len(b)

    def recv(self, n):
        if not self.inbox:
            raise BlockingIOError
        b, self.inbox = self.inbox, b""
        return b

    def recvfrom(self, n):
        raise BlockingIOError

    def setblocking(self, flag):
        pass

    def close(self):
        pass

    def fileno(self):
        return -1


def _timed(acc: dict, key: str, fn):
    def wrapper(*a, **k):
        t0 = _T()
        try:
            return fn(*a, **k)
        finally:
            acc[key] += _T() - t0
    return wrapper


def split(cfg, steps: int = 7500, seed: int = 7, warm: int = 500) -> dict:
    """Fly the scripted flight for ``steps`` lockstep steps; CPU us per step by stage (after
    ``warm`` steps), the totals, and digests of the two links, the GCS stream and the sensor record."""
    from pymavlink.dialects.v20 import common as M

    from tiltsil.autopilot.gcs_link import parse_datagram
    from tiltsil.autopilot.runner import Autopilot, Ports
    from tiltsil.bridge import messages, session as session_mod
    from tiltsil.bridge.cli import physics_factory
    from tiltsil.bridge.session import LockstepSession, SessionOptions

    b, a = defaultdict(int), defaultdict(int)
    rec = os.path.join(tempfile.mkdtemp(prefix="tiltsil-split-"), "sensors.tlog")
    sim, suite = physics_factory(cfg, seed)(0)
    sess = LockstepSession(cfg, sim, suite, SessionOptions(speed_factor=0, timeout_s=60, record_sensors=rec), log=lambda s: None)
    ap = Autopilot(cfg, Ports(sim_port=1, mavsdk_port=9, mavsdk_local_port=0, qgc_port=0))
    for e in ap.gcs.endpoints:
        e.sock.close()
        e.sock = _Sock()
    ap.prepare()
    sock = ap.sim.sock = _Sock()
    ap.sim.send_hello(False)
    for x in sock.out:
        sess.receive(x, 0.0)
    sock.out.clear()
    data = b"".join(sess.start(0.0).to_peer)
    gcs = M.MAVLink(None, srcSystem=255, srcComponent=190)

    # the stages (instance attributes shadow the methods; module functions patched and restored)
    sim.command, sim.advance = _timed(b, "physics", sim.command), _timed(b, "physics", sim.advance)
    suite.sample = _timed(b, "sensors", suite.sample)
    sess.parser.feed = _timed(b, "decode", sess.parser.feed)
    patched = [(session_mod, "decode_controls", "decode")]
    patched += [(messages, n, "encode") for n in ("hil_sensor", "hil_gps", "hil_state_quaternion", "hil_state_quaternion_payload",
                                                  "frame_hil_state_quaternion") if hasattr(messages, n)]  # (older trees: fewer)
    saved = [(mod, n, getattr(mod, n)) for mod, n, _ in patched]
    for mod, n, key in patched:
        setattr(mod, n, _timed(b, key, getattr(mod, n)))
    if sess._sens_rec is not None:
        sess._sens_rec.write = _timed(b, "encode", sess._sens_rec.write)
    est = ap.estimator
    for n in ("on_hil_sensor", "on_hil_gps", "on_hil_state_quaternion"):
        setattr(est, n, _timed(a, "estimator", getattr(est, n)))
    ap.commander.step = _timed(a, "commander", ap.commander.step)
    ap._auto_shaper.apply = _timed(a, "commander", ap._auto_shaper.apply)
    ap._safe_update = _timed(a, "controller", ap._safe_update)
    ap.sim.send_actuators = _timed(a, "answer", ap.sim.send_actuators)
    ap.gcs.tick = _timed(a, "gcs", ap.gcs.tick)
    read = _timed(a, "decode", ap.sim.read)

    def inject(m):
        buf = m.pack(gcs)
        gcs.seq = (gcs.seq + 1) % 256
        for mm in parse_datagram(buf):
            ap.gcs.handle(mm, ap.gcs.endpoints[0])

    h_down, h_up = hashlib.sha256(), hashlib.sha256()
    armed_at = None
    tot_b = tot_a = cpu_b = cpu_a = 0
    _C = time.thread_time_ns
    cal = min(-_C() + _C() for _ in range(50))  # what one interval between two calls reads with no work
    try:
        for k in range(steps):
            if k == warm:
                b.clear()
                a.clear()
                tot_b = tot_a = cpu_b = cpu_a = 0
            h_down.update(data)
            sock.inbox = data
            c0 = _C()
            t0 = _T()
            ap._handle_sim_messages(read())
            t1 = _T()
            c1 = _C()
            ans = b"".join(sock.out)
            sock.out.clear()
            h_up.update(ans)
            c2 = _C()
            t2 = _T()
            data = b"".join(sess.receive(ans, 0.0).to_peer)
            t3 = _T()
            c3 = _C()
            tot_a += t1 - t0
            tot_b += t3 - t2
            cpu_a += c1 - c0 - cal
            cpu_b += c3 - c2 - cal
            t = sess.time_us
            # the ground station (sim time): offboard setpoints at 20 Hz from 4 s, arm at 6 s, OFFBOARD
            # 0.5 s later, up 2 m, 3 m north at 9 s, a 17 deg roll at 10 s, down at 14 s
            if t >= 4_000_000 and k % 12 == 0:
                z = -2.0 if t < 14_000_000 else 0.3
                x = 0.0 if t < 9_000_000 else 3.0
                inject(M.MAVLink_set_position_target_local_ned_message(t // 1000, 1, 1, M.MAV_FRAME_LOCAL_NED, 2552, x, 0.0, z,
                                                                       0, 0, 0, 0, 0, 0, 0, 0))
                if t >= 10_000_000:
                    q = [math.cos(0.15), math.sin(0.15), 0.0, 0.0]
                    inject(M.MAVLink_set_attitude_target_message(t // 1000, 1, 1, 71, q, 0, 0, 0, 0))
            if t >= 6_000_000 and armed_at is None and ap.estimator.ready:
                inject(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
                armed_at = t
            if armed_at is not None and t == armed_at + 500_000:
                inject(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0))
    finally:
        for mod, n, fn in saved:
            setattr(mod, n, fn)
        sess.close()
        gcs_out = b"".join(x for e in ap.gcs.endpoints for x in e.sock.out)
        ap.gcs.close()
    n = max(1, steps - warm)
    fb, fa = cpu_b / max(1, tot_b), cpu_a / max(1, tot_a)  # CPU / wall of each side
    us = lambda v, f=1.0: round(v * f / n / 1e3, 1)  # noqa: E731
    br = {k: us(v, fb) for k, v in b.items()}
    br["other"] = round(us(cpu_b) - sum(br.values()), 1)
    au = {k: us(v, fa) for k, v in a.items()}
    au["other"] = round(us(cpu_a) - sum(au.values()), 1)
    with open(rec, "rb") as f:
        tlog = f.read()
    return {"steps": steps, "bridge_us": br, "bridge_total_us": us(cpu_b), "autopilot_us": au, "autopilot_total_us": us(cpu_a),
            "cpu_per_wall": [round(fb, 3), round(fa, 3)],
            "armed": bool(ap.commander.armed), "mode": ap.commander.mode_name, "control_steps": ap.stats.control_steps,
            "digests": {"to_autopilot": h_down.hexdigest()[:16], "to_bridge": h_up.hexdigest()[:16],
                        "sensor_record": hashlib.sha256(tlog).hexdigest()[:16],
                        "gcs": hashlib.sha256(gcs_out).hexdigest()[:16]},
            "final_position_ned": [round(float(x), 6) for x in sim.state.position_ned]}
