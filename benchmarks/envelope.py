"""Envelope benchmark: full 1-degree grid (fast, exact margins), cvxpy per attitude, their ratio, and
the run-time allocation cost per call (if ``allocator.runtime`` exists).

    python benchmarks/envelope.py [--config configs/paper_pil.toml] [--repeat 5] [--sample 60] [--smoke]

``--smoke`` (CI): a 10° grid, one repeat, three cvxpy attitudes, few allocation calls -- the
script runs, its figures mean nothing.

All timings are after warm-up (numba JIT/cache load, cvxpy compilation); the machine's core count
and load average are printed with them because the grid kernel is parallel (numba prange).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import machine_line  # noqa: E402

from tiltsil.allocator.envelope import compute_grid  # noqa: E402
from tiltsil.allocator.feasibility import required_chi  # noqa: E402
from tiltsil.config import load_vehicle  # noqa: E402


def _best(fn, repeat):
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return min(ts), statistics.median(ts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/paper_pil.toml")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--sample", type=int, default=60, help="attitudes for the cvxpy timing")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes: check that the script runs (CI)")
    a = ap.parse_args(argv)
    step = 10.0 if a.smoke else 1.0
    if a.smoke:
        a.repeat, a.sample = 1, 3
    print(machine_line())
    cfg = load_vehicle(a.config)
    try:
        import numba

        threads = numba.get_num_threads()
    except Exception:  # pragma: no cover
        threads = "?"
    print(f"config {cfg.name}; numba threads {threads}")

    # warm-up: numba (JIT or cache load) and thread pool
    compute_grid(cfg, step_deg=10.0)
    g = compute_grid(cfg, step_deg=step)
    c0 = time.process_time()
    best, med = _best(lambda: compute_grid(cfg, step_deg=step), a.repeat)
    cpu = (time.process_time() - c0) / a.repeat
    n = len(g.angles_deg)
    print(f"fast grid, {n} x {n} = {g.chi.size} attitudes ({g.evaluated} solved, quadrant symmetry), "
          f"{64 if cfg.upward_only else 32} wrenches each, exact margins: "
          f"best {best * 1e3:.0f} ms, median {med * 1e3:.0f} ms wall (after warm-up; goal < 1 s); "
          f"{cpu * 1e3:.0f} ms CPU per grid, i.e. ~{cpu / max(1, os.cpu_count() or 1) * 1e3:.0f} ms wall on idle cores")
    per_fast = best / g.evaluated

    # cvxpy reference, per attitude, deterministic sample of the quadrant
    rng = np.random.default_rng(0)
    pts = np.radians(rng.uniform(0.0, 90.0, (a.sample, 2)))
    required_chi(cfg, 0.1, 0.2, method="cvxpy")  # compile the DPP problem once
    t0 = time.perf_counter()
    cvx = np.array([float(required_chi(cfg, p, t, method="cvxpy")) for p, t in pts])
    per_cvx = (time.perf_counter() - t0) / a.sample
    fast = required_chi(cfg, pts[:, 0], pts[:, 1])
    fin = np.isfinite(fast)
    rel = float(np.max(np.abs(cvx[fin] - fast[fin]) / fast[fin])) if fin.any() else float("nan")
    print(f"cvxpy/Clarabel: {per_cvx * 1e3:.2f} ms per attitude ({a.sample}-attitude sample; max rel. "
          f"diff to fast {rel:.1e}); full grid would take {per_cvx * g.evaluated:.0f} s with symmetry")
    print(f"fast: {per_fast * 1e6:.1f} us per attitude; ratio cvxpy / fast = {per_cvx / per_fast:.0f}x")

    try:
        from tiltsil.allocator.runtime import Allocator
    except ImportError:
        print("run-time allocation: allocator.runtime not available yet")
        return 0
    alloc = Allocator(cfg)
    w_easy = np.array([0.3, -0.2, -cfg.weight_n, 0.05, -0.05, 0.02])  # near hover: min-norm suffices
    ph, th = np.radians(55.0), np.radians(55.0)
    from tiltsil.allocator.wrench_set import weight_body

    w_hard = np.concatenate([-weight_body(cfg, ph, th), [0.5, 0.5, 0.2]])  # tilted: null space needed
    w_sat = np.array([0.0, 0.0, -3 * cfg.weight_n, 0.0, 0.0, 0.0])  # beyond the vehicle
    for name, w in (("unsaturated (near hover)", w_easy), ("tilted 55/55 deg", w_hard), ("saturated", w_sat)):
        for _ in range(200):
            out = alloc.allocate(w)
        n = 5000 if name.startswith("unsat") else 1000
        n = 50 if a.smoke else n
        t0 = time.perf_counter()
        for _ in range(n):
            out = alloc.allocate(w)
        dt = (time.perf_counter() - t0) / n
        goal = " (goal < 50 us)" if name.startswith("unsat") else ""
        print(f"run-time allocation, {name}: {dt * 1e6:.1f} us per call, mode {out.mode}{goal}")

    # why the hot-path records use tiltsil.records.fast_instance: the frozen __init__ vs it
    import dataclasses

    from tiltsil.allocator.runtime import Allocation
    from tiltsil.records import fast_instance

    fields = {f.name: getattr(out, f.name) for f in dataclasses.fields(out)}
    n = 200 if a.smoke else 20000
    t_init, _ = _best(lambda: [Allocation(**fields) for _ in range(n)], 3)
    t_fast, _ = _best(lambda: [fast_instance(Allocation, fields) for _ in range(n)], 3)
    print(f"Allocation record: dataclass __init__ {t_init / n * 1e6:.2f} us, fast_instance {t_fast / n * 1e6:.2f} us "
          f"(saves {(t_init - t_fast) / n * 1e6:.2f} us per allocation)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
