"""Print the cost of the physics step (after numba warm-up). A script, not a test.

    python benchmarks/physics_step.py [configs/paper_pil.toml] [--smoke]

``--smoke`` (CI): a few calls per figure -- the script runs, its figures mean nothing.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import machine_line  # noqa: E402

from tiltsil.config import load_vehicle  # noqa: E402
from tiltsil.vehicle_model.sensors import SensorSuite  # noqa: E402
from tiltsil.vehicle_model.simulator import Simulator  # noqa: E402
from tiltsil.vehicle_model.wind import TurbulentWind  # noqa: E402


def _best(fn, reps: int, rounds: int = 5) -> float:
    """Best-of-rounds mean wall time [s] per call of fn (the least-disturbed round)."""
    best = math.inf
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        best = min(best, (time.perf_counter() - t0) / reps)
    return best


def main(path: str, smoke: bool = False) -> None:
    print(machine_line())
    cfg = load_vehicle(path)
    k = 50 if smoke else 1  # --smoke: 1/50 of the calls, 2 rounds
    rng = np.random.default_rng(0)
    sim = Simulator(cfg, rng=rng, wind=TurbulentWind(rng, mean_ned=(-3.0, 1.0, 0.0)))
    suite = SensorSuite(cfg, rng)
    w = math.sqrt(cfg.weight_n / (4 * cfg.kf))
    cmd_w, cmd_t = np.full(4, 1.02 * w), np.array([0.1, -0.1, 0.05, 0.0])
    sim.command(cmd_w, cmd_t)
    sim.advance(500_000)  # warm-up (compiles or loads the numba cache) and take off
    period = sim.period_us

    def one_step():
        sim.advance(period)

    def control_tick():  # 250 Hz: command + 4 ms of physics + sensors
        sim.command(cmd_w, cmd_t)
        sim.advance(4000)
        suite.sample(sim.state)

    calm = Simulator(cfg, ground=False)  # no wind model: one kernel call per advance
    calm.command(cmd_w, cmd_t)
    calm.advance(1000 * period)

    def long_advance():
        calm.advance(1000 * period)

    rounds = 2 if smoke else 10
    t1 = _best(one_step, 1000 // k, rounds=rounds)
    t4 = _best(lambda: sim.advance(4000), 500 // k, rounds=rounds)
    tl = _best(long_advance, 2 // min(k, 2), rounds=rounds) / 1000
    tc = _best(control_tick, 500 // k, rounds=rounds)
    ts = _best(lambda: suite.sample(sim.state), 500 // k, rounds=rounds)
    steps_per_tick = 4000 // period
    print(f"config {cfg.name}, physics {1e6 / period:.0f} Hz, RK4 over {len(sim.state.to_vector())} states")
    print(f"  (best of {rounds} rounds; wall-clock figures on a shared machine are upper bounds)")
    print(f"  kernel, 1000 steps per call, no wind    : {tl * 1e6:7.2f} us/step")
    print(f"  advance(4000) = {steps_per_tick} steps, turbulent wind: {t4 / steps_per_tick * 1e6:7.2f} us/step ({t4 * 1e6:.1f} us/call)")
    print(f"  advance(period) = 1 step per call       : {t1 * 1e6:7.2f} us/step")
    print(f"  sensors.sample(sim.state)                : {ts * 1e6:7.2f} us/call")
    print(f"  250 Hz tick (command+advance+sensors): {tc * 1e6:7.1f} us -> {4e-3 / tc:6.0f}x real time (physics+sensors only)")
    assert sim.state.position_ned[2] < 0.0  # it flew


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default="paper_pil", help="vehicle config (path or shipped name)")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes: check that the script runs (CI)")
    a = ap.parse_args()
    main(a.config, a.smoke)
