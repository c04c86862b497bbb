"""Whole-command start-up: what a user waits for, against the computing the command does.

    python benchmarks/startup.py [--repeat 3] [--no-cold] [--smoke]

Times four commands as a user runs them (a fresh ``python -m tiltsil`` process each, wall clock):

* ``tiltsil envelope check --config paper_pil --phi 30 --theta 30 --json``
* ``tiltsil envelope grid --config paper_pil --out TMP --no-plots --json``
* ``tiltsil envelope grid --config paper_pil --out TMP --json`` (with its figures)
* ``tiltsil fly --help``

warm (the numba cache filled: best of ``--repeat``) and cold (``NUMBA_CACHE_DIR`` set to an empty
folder: every kernel the command needs is compiled; one run, as a first-time user sees it). Beside
each the command's own computing time: the function the command runs (``run_check``, ``run_grid``
with its CSV output), timed in this process after a warm-up; for ``--help`` zero. (``grid``'s own
``grid_seconds`` covers the 1° grid only, not the exact edge bisections that follow.)

Goals (issue 18): ``envelope check`` <= 0.8 s warm; the whole ``envelope grid`` with its figures
<= its computing time + 1.5 s; every whole command within 1.5x its own computing time + 1 s
(warm, issue 7). The cold figures show the one-off compile cost. On a loaded machine compare
with ``--baseline DIR`` (another checkout with its own ``.venv``, e.g. main): each command is
then run alternately in both trees, so both see the same load.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from _machine import machine_line  # noqa: E402

CHECK = ["envelope", "check", "--config", "paper_pil", "--phi", "30", "--theta", "30", "--json"]
HELP = ["fly", "--help"]


def _grid(out: str, plots: bool = False) -> list[str]:
    return ["envelope", "grid", "--config", "paper_pil", "--out", out, *([] if plots else ["--no-plots"]), "--json"]


_CPU: dict = {}  # (python, command name) -> best CPU seconds (user + sys) of the child


def _child_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run(args: list[str], env: dict, cwd: str, python: str = sys.executable) -> tuple[float, str]:
    c0 = _child_cpu()
    t0 = time.perf_counter()
    r = subprocess.run([python, "-m", "tiltsil", *args], env=env, cwd=cwd, capture_output=True,
                       text=True, timeout=1800)
    dt = time.perf_counter() - t0
    key = (python, args[0] if args[0] != "envelope" else " ".join(args[:2]) + (" --no-plots" if "--no-plots" in args else ""))
    _CPU[key] = min(_CPU.get(key, float("inf")), _child_cpu() - c0)
    if r.returncode != 0:
        raise SystemExit(f"tiltsil {' '.join(args)} failed ({r.returncode}): {r.stderr.strip()[-400:]}")
    return dt, r.stdout


def _best(fn, repeat: int) -> float:
    fn()  # warm-up: kernels loaded from the cache
    best = float("inf")
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _compute_s(repeat: int, tmp: str, smoke: bool) -> dict:
    """The computing each command does, timed in this process after a warm-up [s] (``smoke``:
    the grid's own ``grid_seconds`` stands in, filled in by the caller)."""
    from tiltsil.allocator.report import run_check, run_grid
    from tiltsil.config import load_vehicle

    cfg = load_vehicle("paper_pil")
    return {
        "envelope check": _best(lambda: run_check(cfg, 30.0, 30.0), repeat),
        "envelope grid --no-plots": None if smoke else _best(
            lambda: run_grid(cfg, out=f"{tmp}/inproc", figures=False), repeat),
        "envelope grid (figures)": None if smoke else _best(
            lambda: run_grid(cfg, out=f"{tmp}/inproc", figures=False), repeat),
        "fly --help": 0.0,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="warm runs per command (best is reported)")
    ap.add_argument("--no-cold", action="store_true", help="skip the cold-cache runs (they compile every kernel)")
    ap.add_argument("--smoke", action="store_true", help="one warm run each, no cold runs (CI: the script runs)")
    ap.add_argument("--baseline", metavar="DIR", help="another checkout (with DIR/.venv): its warm figures beside these, "
                    "runs alternating")
    a = ap.parse_args(argv)
    base_py = str(Path(a.baseline).resolve() / ".venv" / "bin" / "python") if a.baseline else None
    repeat = 1 if a.smoke else max(1, a.repeat)
    cold = not (a.no_cold or a.smoke)
    print(machine_line())
    env = dict(os.environ)
    env.pop("NUMBA_CACHE_DIR", None)
    rows = []
    grid_s = float("nan")
    with tempfile.TemporaryDirectory(prefix="tiltsil-startup-") as tmp:
        cwd = tmp  # an empty folder: nothing found through the working directory
        pythons = [sys.executable] + ([base_py] if base_py else [])
        if not a.smoke:
            for py in pythons:
                _run(CHECK, env, cwd, py)  # fill the (in-tree) caches if they are empty
                _run(_grid(tmp + "/g0", plots=True), env, cwd, py)
        compute = _compute_s(repeat, tmp, a.smoke)
        cases = (("envelope check", CHECK), ("envelope grid --no-plots", False), ("envelope grid (figures)", True),
                 ("fly --help", HELP))
        for name, args in cases:
            warm = [float("inf")] * len(pythons)
            for k in range(repeat):
                for i, py in enumerate(pythons):  # alternating: both trees see the same load
                    cmd = args if isinstance(args, list) else _grid(f"{tmp}/g{k + 1}-{i}", plots=args)
                    dt, out = _run(cmd, env, cwd, py)
                    warm[i] = min(warm[i], dt)
                    if args is False and i == 0:
                        grid_s = float(json.loads(out)["grid_seconds"])
            comp = compute[name] if compute[name] is not None else grid_s
            cold_s = None
            if cold:
                cenv = dict(env, NUMBA_CACHE_DIR=tempfile.mkdtemp(prefix="numba-cold-", dir=tmp))
                cold_s, _ = _run(args if isinstance(args, list) else _grid(f"{tmp}/gc", plots=args), cenv, cwd)
            rows.append((name, warm, cold_s, comp))
    bh = f" {'baseline':>9s}" if base_py else ""
    print(f"{'command':28s} {'warm [s]':>9s}{bh} {'cold [s]':>9s} {'compute [s]':>12s} {'goal [s]':>9s}  met   CPU [s]{'  baseline CPU' if base_py else ''}")
    ok = True
    for name, warm, cold_s, comp in rows:
        goal = 1.5 * comp + 1.0
        if name == "envelope check":
            goal = min(goal, 0.8)
        elif name == "envelope grid (figures)":
            goal = comp + 1.5
        met = warm[0] <= goal
        ok &= met
        cs = f"{cold_s:9.2f}" if cold_s is not None else f"{'-':>9s}"
        bs = f" {warm[1]:9.2f}" if base_py else ""
        key = {"envelope check": "envelope check", "envelope grid --no-plots": "envelope grid --no-plots",
               "envelope grid (figures)": "envelope grid", "fly --help": "fly"}[name]
        cpu = [_CPU.get((py, key), float("nan")) for py in pythons]
        cpus = "  ".join(f"{c:7.2f}" for c in cpu)
        print(f"{name:28s} {warm[0]:9.2f}{bs} {cs} {comp:12.3f} {goal:9.2f}  {'yes' if met else 'NO ':3s}  {cpus}")
    print(f"(the 1° grid alone, as `envelope grid` reports it: {grid_s:.2f} s)")
    if base_py:
        print(f"baseline = {a.baseline} (same commands, run alternately with these)")
    print("CPU = the child's user + sys time, best run (on a loaded machine closer to the idle wall time than wall is).")
    print("goals: envelope check <= 0.8 s warm; envelope grid with figures <= compute + 1.5 s; every whole command "
          "<= 1.5 x compute + 1 s (warm). cold = empty NUMBA_CACHE_DIR (one-off compile, announced on stderr).")
    print("all goals met" if ok else "some goals NOT met on this run (see the load average above)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
