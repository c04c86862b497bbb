"""Lockstep throughput of the PX4 bridge. A script, not a test.

    python benchmarks/bridge.py [configs/paper_pil.toml] [--seconds 10]

Prints, per lockstep step (one 4000 us interval = 4 physics steps at 1 kHz + one HIL_SENSOR
and, as PX4 asks for it, one HIL_STATE_QUATERNION):

1. physics + sensors alone (Simulator.command/advance + SensorSuite.sample);
2. the bridge's LockstepSession in-process (physics + packing + parsing, no sockets): the
   bridge's own per-step overhead is (2) - (1);
3. end to end over loopback TCP: ``tiltsil bridge --speed-factor 0`` and ``tiltsil autopilot``
   (the PX4 stand-in, running the paper's controller) as two processes, armed-idle on the
   ground; and the same with a bare PX4-rule peer (bridge.px4peer) instead of the autopilot.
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

from bridge.cli import physics_factory  # noqa: E402
from bridge.px4peer import Px4TestPeer  # noqa: E402
from bridge.session import LockstepSession, SessionOptions  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402
from tiltsil.config import load_vehicle  # noqa: E402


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


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def _bridge_proc(config: str, port: int) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "tiltsil.cli", "bridge", "--config", config, "--link", f"tcp://127.0.0.1:{port}",
         "--speed-factor", "0", "--max-peers", "1", "--json", "--quiet"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def e2e_autopilot(config: str, seconds: float) -> dict:
    port = _free_port()
    br = _bridge_proc(config, port)
    # no probe connection (it would be the bridge's one peer): give it time to load and bind
    time.sleep(3.0)
    ap = subprocess.Popen(
        [sys.executable, "-m", "tiltsil.cli", "autopilot", "--config", config, "--sim-port", str(port),
         "--qgc-port", "0", "--mavsdk-port", str(_free_port()), "--mavsdk-local-port", str(_free_port()),
         "--speed-factor", "20", "--quiet"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    t0 = time.monotonic()
    time.sleep(seconds)
    ap.send_signal(signal.SIGTERM)
    try:
        ap.wait(timeout=30)
    except subprocess.TimeoutExpired:
        ap.kill()
    wall = time.monotonic() - t0
    out, err = br.communicate(timeout=60)
    st = json.loads(out)
    sess = st["sessions"][0]
    lock_steps = sess["answers"]
    return {"wall_s": wall, "status": st, "lockstep_steps": lock_steps, "ap_err": ap.stderr.read()[-500:]}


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
    ap.add_argument("--seconds", type=float, default=10.0, help="wall seconds of the autopilot run")
    ap.add_argument("--steps", type=int, default=5000, help="lockstep steps of the bare-peer run")
    args = ap.parse_args()
    cfg = load_vehicle(args.config)
    print(f"bridge benchmark, vehicle {cfg.name}, {os.cpu_count()} CPUs, Python {sys.version.split()[0]}")
    t_phys = physics_only(cfg, 2000)
    t_sess = session_only(cfg, 2000)
    print(f"  physics + sensors alone      : {t_phys * 1e6:8.1f} us/step")
    print(f"  LockstepSession in-process   : {t_sess * 1e6:8.1f} us/step  -> bridge overhead {max(0.0, t_sess - t_phys) * 1e6:.1f} us/step"
          f" (max {1 / t_sess:,.0f} steps/s = {4000e-6 / t_sess:.0f}x real time)")
    r = e2e_bare_peer(args.config, args.steps)
    print(f"  TCP, bare PX4-rule peer      : {r['steps'] / r['wall_s']:8.0f} steps/s = {r['steps'] * 4000e-6 / r['wall_s']:.1f}x real time"
          f", {r['wall_s'] / r['steps'] * 1e6:.0f} us/step round trip, timeouts {r['status']['timeouts']}")
    a = e2e_autopilot(args.config, args.seconds)
    st = a["status"]
    sess = st["sessions"][0]
    lock = sess["answers"]
    sim_s = st["sim_time_us"] / 1e6
    print(f"  TCP, tiltsil autopilot       : {lock / a['wall_s']:8.0f} lockstep steps/s over {a['wall_s']:.1f} s wall "
          f"(sim {sim_s:.1f} s = {sim_s / a['wall_s']:.1f}x real time incl. start-up), timeouts {st['timeouts']}, "
          f"faults {st['faults'] or 'none'}")


if __name__ == "__main__":
    main()
