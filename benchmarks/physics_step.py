"""Print the cost of the physics step (after numba warm-up). A script, not a test.

    python benchmarks/physics_step.py [configs/paper_pil.toml]
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

from tiltsil.config import load_vehicle
from tiltsil.vehicle_model.sensors import SensorSuite
from tiltsil.vehicle_model.simulator import Simulator
from tiltsil.vehicle_model.wind import TurbulentWind


def _best(fn, reps: int, rounds: int = 5) -> float:
    """Best-of-rounds mean wall time [s] per call of fn (the least-disturbed round)."""
    best = math.inf
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        best = min(best, (time.perf_counter() - t0) / reps)
    return best


def main(path: str) -> None:
    cfg = load_vehicle(path)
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

    t1 = _best(one_step, 1000, rounds=10)
    t4 = _best(lambda: sim.advance(4000), 500, rounds=10)
    tl = _best(long_advance, 2, rounds=10) / 1000
    tc = _best(control_tick, 500, rounds=10)
    ts = _best(lambda: suite.sample(sim.state), 500, rounds=10)
    steps_per_tick = 4000 // period
    print(f"config {cfg.name}, physics {1e6 / period:.0f} Hz, RK4 over {len(sim.state.to_vector())} states")
    print("  (best of 10 rounds; wall-clock figures on a shared machine are upper bounds)")
    print(f"  kernel, 1000 steps per call, no wind    : {tl * 1e6:7.2f} us/step")
    print(f"  advance(4000) = {steps_per_tick} steps, turbulent wind: {t4 / steps_per_tick * 1e6:7.2f} us/step ({t4 * 1e6:.1f} us/call)")
    print(f"  advance(period) = 1 step per call       : {t1 * 1e6:7.2f} us/step")
    print(f"  sensors.sample(sim.state)                : {ts * 1e6:7.2f} us/call")
    print(f"  250 Hz tick (command+advance+sensors): {tc * 1e6:7.1f} us -> {4e-3 / tc:6.0f}x real time (physics+sensors only)")
    assert sim.state.position_ned[2] < 0.0  # it flew


if __name__ == "__main__":
    default = Path(__file__).resolve().parents[1] / "configs" / "paper_pil.toml"
    main(sys.argv[1] if len(sys.argv) > 1 else str(default))
