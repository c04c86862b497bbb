"""Lockstep throughput of the PX4 bridge. A script, not a test.

    python benchmarks/bridge.py [configs/paper_pil.toml] [--seconds 10]

Prints, per lockstep step (one 4000 us interval = 4 physics steps at 1 kHz + one HIL_SENSOR
and, as PX4 asks for it, one HIL_STATE_QUATERNION):

1. physics + sensors alone (Simulator.command/advance + SensorSuite.sample);
2. the bridge's LockstepSession in-process (physics + packing + parsing, no sockets): the
   bridge's own per-step overhead is (2) - (1);
3. the autopilot's per-step work in-process (``tiltsil autopilot``'s simulator-link path fed
   with the session's frames, no sockets): parse + estimate + commander + answer + telemetry;
4. end to end over loopback TCP: ``tiltsil bridge --speed-factor 0`` and ``tiltsil autopilot``
   (the PX4 stand-in) as two processes, disarmed on the ground (the controller runs only when
   armed), with the split each process measures for itself (``step_wall_us`` in their --json):
   bridge = answer read -> next frames packed, autopilot = frames read -> answer packed, the
   two send() calls, and the rest of the round trip (wake-ups, scheduling) as "transport".
   Run twice: as the OS places the processes, and both pinned to CPU 0 (informational: on a
   small VM a wake-up across vCPUs costs more than the step itself);
5. the same with a bare PX4-rule peer (tests/px4_peer.py, on autopilot.sim_link) instead of the autopilot.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tiltsil.bridge.cli import physics_factory  # noqa: E402
sys.path.insert(0, str(ROOT / "tests"))
from px4_peer import Px4TestPeer  # noqa: E402  (test-only helper)
from tiltsil.bridge.session import LockstepSession, SessionOptions  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402
from tiltsil.config import load_vehicle  # noqa: E402

sys.path.insert(0, str(ROOT / "benchmarks"))
from _machine import machine_line  # noqa: E402


def _best(fn, reps: int, rounds: int = 5) -> float:
    best = math.inf
    for _ in range(rounds):
        t0 = time.perf_counter()
        fn(reps)
        best = min(best, (time.perf_counter() - t0) / reps)
    return best


def physics_only(cfg, reps: int) -> float:
    sim, suite = physics_factory(cfg, 0)(0)
    w = np.zeros(4)

    def run(n):
        for _ in range(n):
            sim.command(w, w)
            sim.advance(4000)
            suite.sample(sim.state)

    run(100)
    return _best(run, reps)


def session_only(cfg, reps: int) -> float:
    sim, suite = physics_factory(cfg, 0)(0)
    sess = LockstepSession(cfg, sim, suite, SessionOptions(speed_factor=0, timeout_s=60), log=lambda s: None)
    peer = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    sess.receive(peer.command_long_encode(0, 0, 511, 0, 115, 5000, 0, 0, 0, 0, 0).pack(peer), 0.0)
    sess.start(0.0)
    controls = [0.0] * 16

    def frames(n):  # the peer's answers, packed outside the timed loop
        t = sess.time_us
        return [peer.hil_actuator_controls_encode(t + 4000 * k, controls, 1, 1).pack(peer) for k in range(n)]

    best = math.inf
    for n in (100, reps, reps, reps, reps, reps):
        fs = frames(n)
        t0 = time.perf_counter()
        for f in fs:
            out = sess.receive(f, 0.0)
        best = min(best, (time.perf_counter() - t0) / n)
        assert out.to_peer and sess.stale_answers == 0
    return best


class _FakeSock:
    """Stands in for the autopilot's simulator socket: keeps what it is sent."""

    def __init__(self):
        self.out = []

    def send(self, b):
        self.out.append(bytes(b))
        return len(b)

    def sendall(self, b):
        self.out.append(bytes(b))

    def setblocking(self, flag):
        pass

    def close(self):
        pass


def autopilot_only(cfg, reps: int) -> tuple[float, float]:
    """(autopilot, bridge) seconds per step, the two state machines wired back to back in one
    process: the autopilot parses the session's frames and answers, the session steps on it."""
    from tiltsil.autopilot.runner import Autopilot, Ports

    sim, suite = physics_factory(cfg, 0)(0)
    sess = LockstepSession(cfg, sim, suite, SessionOptions(speed_factor=0, timeout_s=60), log=lambda s: None)
    ap = Autopilot(cfg, Ports(sim_port=1, mavsdk_port=_free_port(), mavsdk_local_port=0, qgc_port=0))
    ap.prepare()
    fake = _FakeSock()
    ap.sim.sock = fake
    ap.sim.send_hello(False)
    for b in fake.out:
        sess.receive(b, 0.0)
    fake.out.clear()
    data = b"".join(sess.start(0.0).to_peer)
    parse = ap.sim.mav.parse_buffer
    best_a = best_b = math.inf
    try:
        for n in (200, reps, reps, reps, reps, reps):
            ta = tb = 0.0
            for _ in range(n):
                t0 = time.perf_counter()
                ap._handle_sim_messages(parse(data) or [])
                t1 = time.perf_counter()
                ans = fake.out[-1]
                fake.out.clear()
                data = b"".join(sess.receive(ans, 0.0).to_peer)
                tb += time.perf_counter() - t1
                ta += t1 - t0
            best_a, best_b = min(best_a, ta / n), min(best_b, tb / n)
        assert sess.stale_answers == 0 and ap.stats.answered == ap.stats.sensor_steps
    finally:
        ap.gcs.close()
    return best_a, best_b


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def _bridge_proc(config: str, port: int) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "tiltsil", "bridge", "--config", config, "--link", f"tcp://127.0.0.1:{port}",
         "--speed-factor", "0", "--max-peers", "1", "--json", "--quiet"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def _pin_cpu0():
    os.sched_setaffinity(0, {0})


def e2e_autopilot(config: str, seconds: float, pin: bool = False) -> dict:
    port = _free_port()
    pre = _pin_cpu0 if pin else None
    br = subprocess.Popen(
        [sys.executable, "-m", "tiltsil", "bridge", "--config", config, "--link", f"tcp://127.0.0.1:{port}",
         "--speed-factor", "0", "--max-peers", "1", "--json", "--quiet"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=pre,
    )
    # no probe connection (it would be the bridge's one peer): give it time to load and bind
    time.sleep(3.0)
    ap = subprocess.Popen(
        [sys.executable, "-m", "tiltsil", "autopilot", "--config", config, "--sim-port", str(port),
         "--qgc-port", "0", "--mavsdk-port", str(_free_port()), "--mavsdk-local-port", str(_free_port()),
         "--speed-factor", "20", "--json"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=pre,
    )
    # time the lockstep, not the start-up (numba cache loads can take seconds): SIGTERM only
    # once the autopilot says it is connected; the rates come from the two processes' own clocks
    deadline = time.monotonic() + 120
    for line in ap.stderr:
        if "Simulator connected" in line or time.monotonic() > deadline:
            break
    time.sleep(seconds)
    ap.send_signal(signal.SIGTERM)
    try:
        ap_out, _ = ap.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        ap.kill()
        ap_out, _ = ap.communicate()
    out, err = br.communicate(timeout=60)
    st = json.loads(out)
    return {"status": st, "ap": json.loads(ap_out) if ap_out.strip() else {}}


def e2e_bare_peer(config: str, steps: int) -> dict:
    port = _free_port()
    br = _bridge_proc(config, port)
    time.sleep(3.0)
    peer = Px4TestPeer(port=port)
    peer.connect(timeout=60)
    peer.run(200, timeout=60)  # warm-up
    t0 = time.perf_counter()
    peer.run(steps, timeout=600)
    dt = time.perf_counter() - t0
    peer.close()
    out, _ = br.communicate(timeout=60)
    return {"steps": steps, "wall_s": dt, "status": json.loads(out)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("config", nargs="?", default=str(ROOT / "configs" / "paper_pil.toml"))
    ap.add_argument("--seconds", type=float, default=8.0, help="wall seconds of each autopilot run (after it connected)")
    ap.add_argument("--steps", type=int, default=5000, help="lockstep steps of the bare-peer run")
    ap.add_argument("--smoke", action="store_true",
                    help="CI: the in-process parts with 100 steps each, no two-process runs (figures mean nothing)")
    args = ap.parse_args()
    print(machine_line())
    cfg = load_vehicle(args.config)
    print(f"bridge benchmark, vehicle {cfg.name}")
    reps = 100 if args.smoke else 2000
    t_phys = physics_only(cfg, reps)
    t_sess = session_only(cfg, reps)
    print(f"  physics + sensors alone      : {t_phys * 1e6:8.1f} us/step")
    print(f"  LockstepSession in-process   : {t_sess * 1e6:8.1f} us/step  -> bridge overhead {max(0.0, t_sess - t_phys) * 1e6:.1f} us/step"
          f" (max {1 / t_sess:,.0f} steps/s = {4000e-6 / t_sess:.0f}x real time)")
    t_ap, t_br = autopilot_only(cfg, reps)
    print(f"  autopilot + bridge in-process: {t_ap * 1e6:8.1f} + {t_br * 1e6:.1f} us/step (no sockets: "
          f"{1 / (t_ap + t_br):,.0f} steps/s if the round trip cost nothing else)")
    if args.smoke:
        return
    for pin in (False, True):
        a = e2e_autopilot(args.config, args.seconds, pin=pin)
        st, apst = a["status"], a["ap"]
        sess = st["sessions"][0]
        bw, aw = sess.get("step_wall_us") or {}, apst.get("step_wall_us") or {}
        rate = aw.get("steps_per_s") or 0.0
        label = "TCP, autopilot, CPU 0 pinned" if pin else "TCP, tiltsil autopilot      "
        if not rate:
            print(f"  {label}: no lockstep steps measured ({apst.get('sensor_steps')} steps)")
            continue
        per = 1e6 / rate
        b, bs, w, ws, after = bw.get("work", 0), bw.get("send", 0), aw.get("answer", 0), aw.get("send", 0), aw.get("after", 0)
        print(f"  {label}: {rate:8.0f} lockstep steps/s = {rate * 4000e-6:.1f}x real time, {per:.0f} us/step: "
              f"bridge {b:.0f} + send {bs:.0f}, autopilot {w:.0f} + send {ws:.0f} (+{after:.0f} after the answer), "
              f"transport/wake-ups {max(0.0, per - b - bs - w - ws):.0f}; {apst['sensor_steps']} steps, "
              f"longest {apst['max_step_wall_ms']:.1f} ms, timeouts {st['timeouts']}, faults {st['faults'] or 'none'}")
    r = e2e_bare_peer(args.config, args.steps)
    print(f"  TCP, bare PX4-rule peer      : {r['steps'] / r['wall_s']:8.0f} steps/s = {r['steps'] * 4000e-6 / r['wall_s']:.1f}x real time"
          f", {r['wall_s'] / r['steps'] * 1e6:.0f} us/step round trip, timeouts {r['status']['timeouts']}")


if __name__ == "__main__":
    main()
