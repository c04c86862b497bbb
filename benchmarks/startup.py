"""Whole-command start-up: what a user waits for, against the computing the command does.

    python benchmarks/startup.py [--repeat 5] [--no-cold] [--smoke] [--json] [--baseline DIR]

Times each command as a user runs it (a fresh process each, wall clock, best of ``--repeat``):

* ``import numpy, numba`` alone: the floor every computing command stands on;
* ``tiltsil envelope check --config paper_pil --phi 30 --theta 30 --json``;
* ``tiltsil envelope grid --config paper_pil --out TMP --no-plots --json``, and with its figure;
* ``tiltsil --help`` and ``tiltsil fly --help``;
* ``tiltsil sitl -i 3 --config paper_pil`` with instance 3 taken (a lock held on ``px4_lock-3`` in
  a private folder; no PX4 needed): the one-line refusal, exit 2;
* ``tiltsil campaign run`` of a campaign already finished (2 short flights run first, on a
  cluster, before the clock): nothing to run, so no cluster is started.

warm (the numba cache filled) and, for the envelope commands, cold (``NUMBA_CACHE_DIR`` set to an
empty folder: every kernel the command needs is compiled; one run, as a first-time user sees it).
Beside each the command's own computing time: the function the command runs (``run_check``;
``run_grid`` with its CSV output, for both grid rows: the goal counts the figure as overhead),
timed in this process after a warm-up; zero for the others.

Then the kernels an ``envelope check`` loads from the numba cache, with what each load costs
(the first pays numba's runtime set-up), timed in a fresh process.

Goals (issue 18): ``envelope check`` <= 0.8 s warm; the whole ``envelope grid`` with its figure
<= its computing time + 1.5 s; a taken ``sitl -i N`` <= 2 s; the resume of a finished campaign
< 2 s; every other whole command within 1.5x its own computing time + 1 s (warm, issue 7). The
issue's figures were taken where the machine line's probe reads ~9 us: a probe of P us makes a
figure ~P/9 times slower (the "x9/probe" column scales to that machine). The child processes
run with bytecode caching on (``PYTHONDONTWRITEBYTECODE`` removed), as an installed tiltsil
runs. On a loaded machine compare with ``--baseline DIR`` (another checkout with its own
``.venv``, e.g. main): each command then runs alternately in both trees, so both see the same
load.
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

from _machine import machine, machine_line  # noqa: E402

CHECK = ["envelope", "check", "--config", "paper_pil", "--phi", "30", "--theta", "30", "--json"]
ISSUE_PROBE_US = 9.0  # the issue's machine: sum(range(1000)) ~ 9 us

#: A campaign of 2 short flights: run once (on a cluster) before the clock, then resumed.
CAMPAIGN = """\
name = "startup-bench"
kind = "flight"
mission = "pil_beta61"
[axes]
seed = { start = 1, stop = 2, step = 1 }
"mission.duration_limit_s" = { values = [1.0] }
"""

#: ``tiltsil sitl -i 3`` with the PX4 lock folder redirected to DIR (argv[1]); the rest is the CLI's.
SITL_PROBE = ("import sys; from pathlib import Path; from tiltsil.bridge import px4_instances as p; "
              "p.LOCK_DIR = Path(sys.argv.pop(1)); from tiltsil.app.cli import main; sys.exit(main(sys.argv[1:]))")
HOLD_LOCK = ("import fcntl, os, sys; fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o666); "
             "fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB); print('held', flush=True); sys.stdin.read()")

#: Times each cached kernel load of an envelope check (a fresh process; prints one JSON line).
KERNEL_LOADS = r"""
import json, sys, time
t0 = time.perf_counter()
from tiltsil import kernel_load
kernel_load.install_on_import()
import numba
t1 = time.perf_counter()
from numba.core import caching
loads = []
numba_load = caching.Cache.load_overload
def timed(self, sig, ctx):
    a = time.perf_counter()
    r = numba_load(self, sig, ctx)
    loads.append([str(self._name).split(" ")[1] if " " in str(self._name) else str(self._name),
                  round((time.perf_counter() - a) * 1e3, 2), r is not None])
    return r
caching.Cache.load_overload = timed
from tiltsil.allocator.report import run_check
from tiltsil.config import load_vehicle
t2 = time.perf_counter()
cfg = load_vehicle("paper_pil")
run_check(cfg, 30.0, 30.0)
t3 = time.perf_counter()
run_check(cfg, 30.0, 30.0)
t4 = time.perf_counter()
print(json.dumps({"numpy_numba_s": t1 - t0, "tiltsil_imports_s": t2 - t1, "first_check_s": t3 - t2,
                  "second_check_s": t4 - t3, "loads": loads}))
"""


def _child_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run(argv: list[str], env: dict, cwd: str, python: str, ok=(0,)) -> tuple[float, float, str]:
    """(wall s, CPU s of the child, stdout) of ``python *argv``."""
    c0 = _child_cpu()
    t0 = time.perf_counter()
    r = subprocess.run([python, *argv], env=env, cwd=cwd, capture_output=True, text=True, timeout=1800)
    dt = time.perf_counter() - t0
    if r.returncode not in ok:
        raise SystemExit(f"{' '.join(argv)} failed ({r.returncode}): {r.stderr.strip()[-400:]}")
    return dt, _child_cpu() - c0, r.stdout


def _best(fn, repeat: int) -> float:
    fn()  # warm-up: kernels loaded from the cache
    best = float("inf")
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _compute_s(repeat: int, tmp: str, smoke: bool) -> dict:
    """The computing each envelope command does, timed in this process after a warm-up [s]
    (``smoke``: the grid's own ``grid_seconds`` stands in, filled in by the caller)."""
    from tiltsil.allocator.report import run_check, run_grid
    from tiltsil.config import load_vehicle

    cfg = load_vehicle("paper_pil")
    grid = None if smoke else _best(lambda: run_grid(cfg, out=f"{tmp}/inproc", figures=False), repeat)
    return {"check": _best(lambda: run_check(cfg, 30.0, 30.0), repeat), "grid": grid}


def _cases(tmp: str) -> list[dict]:
    grid = ["-m", "tiltsil", "envelope", "grid", "--config", "paper_pil", "--json"]
    return [
        {"name": "import numpy, numba", "argv": ["-c", "import numpy, numba"], "compute": "zero", "goal": None},
        {"name": "envelope check", "argv": ["-m", "tiltsil", *CHECK], "compute": "check", "goal": "check", "cold": True},
        {"name": "envelope grid --no-plots", "argv": [*grid, "--no-plots", "--out", f"{tmp}/g"], "compute": "grid",
         "goal": "default", "cold": True},
        {"name": "envelope grid (figure)", "argv": [*grid, "--out", f"{tmp}/gf"], "compute": "grid", "goal": "figure",
         "cold": True},
        {"name": "tiltsil --help", "argv": ["-m", "tiltsil", "--help"], "compute": "zero", "goal": "default"},
        {"name": "fly --help", "argv": ["-m", "tiltsil", "fly", "--help"], "compute": "zero", "goal": "default"},
        {"name": "sitl -i 3, instance taken", "argv": ["-c", SITL_PROBE, f"{tmp}/locks", "sitl", "--config", "paper_pil",
                                                      "-i", "3"], "compute": "zero", "goal": 2.0, "ok": (2,)},
        {"name": "campaign resume (finished)", "argv": ["-m", "tiltsil", "campaign", "run", f"{tmp}/camp.toml", "--out",
                                                       f"{tmp}/camp", "--json"], "compute": "zero", "goal": 2.0},
    ]


def _goal(case: dict, comp: float) -> float | None:
    g = case["goal"]
    if g is None or isinstance(g, float):
        return g
    default = 1.5 * comp + 1.0
    return {"check": min(default, 0.8), "figure": comp + 1.5, "default": default}[g]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="warm runs per command (best is reported)")
    ap.add_argument("--no-cold", action="store_true", help="skip the cold-cache runs (they compile every kernel)")
    ap.add_argument("--smoke", action="store_true", help="one warm run each, no cold runs (CI: the script runs)")
    ap.add_argument("--json", action="store_true", help="print one JSON object on stdout, nothing else")
    ap.add_argument("--baseline", metavar="DIR", help="another checkout (with DIR/.venv): its warm figures beside these, "
                    "runs alternating")
    a = ap.parse_args(argv)
    base_py = str(Path(a.baseline).resolve() / ".venv" / "bin" / "python") if a.baseline else None
    repeat = 1 if a.smoke else max(1, a.repeat)
    cold = not (a.no_cold or a.smoke)
    m = machine()
    if not a.json:
        print(machine_line(m), flush=True)
    env = dict(os.environ)
    env.pop("NUMBA_CACHE_DIR", None)
    env.pop("PYTHONDONTWRITEBYTECODE", None)  # as installed: bytecode cached
    pythons = [sys.executable] + ([base_py] if base_py else [])
    rows = []
    grid_s = float("nan")
    with tempfile.TemporaryDirectory(prefix="tiltsil-startup-") as tmp:
        cwd = tmp  # an empty folder: nothing found through the working directory
        Path(tmp, "locks").mkdir()
        Path(tmp, "camp.toml").write_text(CAMPAIGN)
        holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, f"{tmp}/locks/px4_lock-3"], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, text=True)
        try:
            assert holder.stdout.readline().strip() == "held"
            cases = _cases(tmp)
            for py in pythons:  # fill the caches (numba's, the bytecode) and finish the campaign once
                for c in cases:
                    if not a.smoke or c["name"].startswith("campaign"):
                        _run(c["argv"], env, cwd, py, c.get("ok", (0,)))
            compute = _compute_s(repeat, tmp, a.smoke)
            for c in cases:
                warm, cpu = [float("inf")] * len(pythons), [float("inf")] * len(pythons)
                for _ in range(repeat):
                    for i, py in enumerate(pythons):  # alternating: both trees see the same load
                        dt, ct, out = _run(c["argv"], env, cwd, py, c.get("ok", (0,)))
                        warm[i], cpu[i] = min(warm[i], dt), min(cpu[i], ct)
                        if c["name"] == "envelope grid --no-plots" and i == 0:
                            grid_s = float(json.loads(out)["grid_seconds"])
                comp = 0.0 if c["compute"] == "zero" else compute[c["compute"]]
                if comp is None:
                    comp = grid_s
                cold_s = None
                if cold and c.get("cold"):
                    cenv = dict(env, NUMBA_CACHE_DIR=tempfile.mkdtemp(prefix="numba-cold-", dir=tmp))
                    cold_s = _run(c["argv"], cenv, cwd, sys.executable)[0]
                goal = _goal(c, comp)
                rows.append({"command": c["name"], "warm_s": warm[0], "cpu_s": cpu[0], "compute_s": comp, "cold_s": cold_s,
                             "goal_s": goal, "met": None if goal is None else warm[0] <= goal,
                             "scaled_to_issue_machine_s": warm[0] * ISSUE_PROBE_US / m["probe_sum_range_1000_us"],
                             **({"baseline_warm_s": warm[1], "baseline_cpu_s": cpu[1]} if base_py else {})})
            kl = json.loads(_run(["-c", KERNEL_LOADS], env, cwd, sys.executable)[2].strip().splitlines()[-1])
        finally:
            holder.stdin.close()
            holder.wait(10)
    ok = all(r["met"] is not False for r in rows)
    out = {"machine": m, "commands": rows, "grid_seconds": grid_s, "check_kernel_loads": kl, "all_goals_met": ok,
           "baseline": a.baseline}
    if a.json:
        print(json.dumps(out))
        return 0
    bh = f" {'baseline':>9s}" if base_py else ""
    print(f"{'command':28s} {'warm [s]':>9s}{bh} {'x9/probe':>9s} {'CPU [s]':>8s} {'cold [s]':>9s} {'compute [s]':>12s} "
          f"{'goal [s]':>9s}  met")
    for r in rows:
        cs = f"{r['cold_s']:9.2f}" if r["cold_s"] is not None else f"{'-':>9s}"
        bs = f" {r['baseline_warm_s']:9.2f}" if base_py else ""
        gs = f"{r['goal_s']:9.2f}" if r["goal_s"] is not None else f"{'-':>9s}"
        met = "-" if r["met"] is None else ("yes" if r["met"] else "NO")
        print(f"{r['command']:28s} {r['warm_s']:9.2f}{bs} {r['scaled_to_issue_machine_s']:9.2f} {r['cpu_s']:8.2f} {cs} "
              f"{r['compute_s']:12.3f} {gs}  {met}")
    print(f"(the 1° grid alone, as `envelope grid` reports it: {grid_s:.2f} s)")
    loads = ", ".join(f"{n} {ms:.1f} ms" for n, ms, _ in kl["loads"])
    print(f"envelope check in one process: numpy + numba {kl['numpy_numba_s']:.3f} s, tiltsil's modules "
          f"{kl['tiltsil_imports_s']:.3f} s, first check {kl['first_check_s']:.3f} s (again: {kl['second_check_s']:.4f} s); "
          f"{len(kl['loads'])} kernels loaded from the cache: {loads}")
    if base_py:
        print(f"baseline = {a.baseline} (same commands, run alternately with these)")
    print("CPU = the child's user + sys time, best run (on a loaded machine closer to the idle wall time than wall is); "
          f"x9/probe = warm x {ISSUE_PROBE_US:g} us / this machine's probe (the issue's machine kind).")
    print("goals: envelope check <= 0.8 s warm; envelope grid with its figure <= compute + 1.5 s; a taken sitl -i N "
          "<= 2 s; a finished campaign's resume < 2 s; the others <= 1.5 x compute + 1 s (warm). cold = empty "
          "NUMBA_CACHE_DIR (one-off compile, announced on stderr).")
    print("all goals met" if ok else "some goals NOT met on this run (see the load average above)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
