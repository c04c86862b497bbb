"""Start-up a user does not wait for (issue 7 §2): heavy imports only where needed, and the numba
compile on a cold cache announced once on stderr, with its time kept out of reported figures."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("cvxpy", "matplotlib", "scipy.stats")

_PROBE = r"""
import json, sys
from tiltsil.app.cli import main
code = main(sys.argv[1:])
sys.stdout.flush()
print("\n" + json.dumps({"code": code, "modules": sorted(sys.modules)}))
"""


def _modules_after(args, env=None, cwd=None):
    r = subprocess.run([sys.executable, "-c", _PROBE, *args], capture_output=True, text=True, timeout=900,
                       env=env, cwd=cwd or ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    tail = json.loads(r.stdout.strip().splitlines()[-1])
    assert tail["code"] == 0
    return set(tail["modules"]), r


def _loaded(mods, name):
    return any(m == name or m.startswith(name + ".") for m in mods)


def test_envelope_check_imports_no_heavy_library():
    mods, _ = _modules_after(["envelope", "check", "--config", "paper_pil", "--phi", "30", "--theta", "30", "--json"])
    assert not [h for h in HEAVY if _loaded(mods, h)]


def test_grid_without_plots_imports_no_plotting(tmp_path):
    mods, _ = _modules_after(["envelope", "grid", "--config", "paper_pil", "--out", str(tmp_path), "--no-plots",
                              "--json"])
    assert not [h for h in HEAVY if _loaded(mods, h)]
    assert (tmp_path / "envelope_grid.csv").is_file() and not list(tmp_path.glob("*.png"))


def test_fly_help_imports_no_numba():
    r = subprocess.run([sys.executable, "-c", "import sys\nfrom tiltsil.app.cli import main\n"
                        "try:\n    main(['fly', '--help'])\nexcept SystemExit:\n    pass\n"
                        "print('NUMBA' if 'numba' in sys.modules else 'none')"],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.stdout.strip().splitlines()[-1] == "none"


def test_cold_cache_is_announced_once_and_warm_cache_is_silent(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba-cache"))
    cmd = [sys.executable, "-m", "tiltsil", "envelope", "check", "--config", "paper_pil", "--phi", "10",
           "--theta", "20", "--json"]
    cold = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=900)
    assert cold.returncode == 0, cold.stderr[-2000:]
    assert cold.stderr.count("compiling kernels (first run only)") == 1, cold.stderr
    warm = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=900)
    assert warm.returncode == 0 and "compiling" not in warm.stderr, warm.stderr
    assert json.loads(cold.stdout) == json.loads(warm.stdout)  # same answer, compiled or loaded


def test_compile_time_is_counted_apart(capfd):
    """The listener counts a cache miss (a fresh kernel) and its time; the line is printed once."""
    import numba

    from tiltsil import compile_notice

    compile_notice.install()
    before_s, before_n = compile_notice.compile_seconds(), compile_notice.kernels_compiled()
    announced = compile_notice._announced

    @numba.njit(cache=False)
    def _fresh_kernel_a(x):
        return x * 2.0 + 1.0

    @numba.njit(cache=False)
    def _fresh_kernel_b(x):
        return x - 3.0

    assert _fresh_kernel_a(1.0) == 3.0 and _fresh_kernel_b(4.0) == 1.0
    assert compile_notice.kernels_compiled() == before_n + 2
    assert compile_notice.compile_seconds() > before_s
    err = capfd.readouterr().err
    assert err.count("compiling kernels (first run only)") == (0 if announced else 1)


def test_envelope_check_imports_only_its_command_and_no_scipy_linalg():
    """Subcommands load by name (tiltsil.app.cli): an envelope check imports no bridge, autopilot or
    mission module; cached kernels load without numba's compiler set-up (tiltsil.kernel_load), so
    numba's arraymath -- and scipy.linalg with it -- is never imported."""
    mods, r = _modules_after(["envelope", "check", "--config", "paper_pil", "--phi", "30", "--theta", "30", "--json"])
    assert not [m for m in ("tiltsil.bridge", "tiltsil.autopilot", "tiltsil.missions", "tiltsil.campaigns")
                if _loaded(mods, m)]
    if "compiling" not in r.stderr:  # a warm cache: only loads (a cold one compiles, which needs all)
        assert not _loaded(mods, "scipy.linalg") and "numba.np.arraymath" not in mods


_KERNELS = r"""
import hashlib, json, sys
import numpy as np
if sys.argv[1] == "lean":
    from tiltsil import kernel_load
    assert kernel_load.install()
from tiltsil.allocator.report import run_check
from tiltsil.config import load_vehicle
from tiltsil.missions import runner
from tiltsil.missions.schema import load_mission
h = hashlib.sha256(json.dumps(run_check(load_vehicle("paper_pil"), 30.0, 30.0), sort_keys=True, default=str).encode())
r = runner.fly(load_mission("pil_beta61"), None, plots=False, record=False, stop_after_s=4.0)
for k, v in sorted(vars(r.data).items()):
    if isinstance(v, np.ndarray):
        h.update(k.encode()); h.update(np.ascontiguousarray(v).tobytes())
import numba
@numba.njit(cache=False)
def fresh(a):  # a compile after the loads: numba refreshes its contexts itself
    return np.linalg.norm(a) + np.sum(np.sin(a))
h.update(np.float64(fresh(np.arange(5.0))).tobytes())
print(h.hexdigest())
print("arraymath-before-compile" if "numba.np.arraymath" in sys.modules else "", file=sys.stderr)
"""


def test_lean_kernel_load_gives_the_same_numbers():
    """The same envelope check and the same 4 s of flight, bit for bit, with numba's own cache
    loader and with tiltsil.kernel_load's (the cache is filled by the first run)."""
    def run(mode):
        p = subprocess.run([sys.executable, "-c", _KERNELS, mode], capture_output=True, text=True, cwd=ROOT,
                           timeout=900)
        assert p.returncode == 0, p.stderr[-2000:]
        return p.stdout.strip().splitlines()[-1]

    assert run("numba") == run("lean")


# ---------------------------------------------------------------- issue 18: only what a command uses
#: Never needed by an envelope check (--json, warm cache): plotting, the convex solver, MAVLink,
#: the console tables, the cluster, numba's optional checks (tiltsil.kernel_load), numpy.ma.
NOT_FOR_A_CHECK = ("matplotlib", "cvxpy", "pymavlink", "mavsdk", "rich", "dask", "distributed", "pyarrow", "mcap",
                   "yaml")
NOT_FOR_A_WARM_CHECK = ("scipy", "numpy.ma", "numba.np.arrayobj", "numba.np.linalg")


def test_envelope_check_imports_only_what_it_uses():
    mods, r = _modules_after(["envelope", "check", "--config", "paper_pil", "--phi", "30", "--theta", "30", "--json"])
    assert not [m for m in NOT_FOR_A_CHECK if _loaded(mods, m)]
    if "compiling" not in r.stderr:  # a cold cache compiles, and the compiler needs them all
        assert not [m for m in NOT_FOR_A_WARM_CHECK if _loaded(mods, m)]


def test_help_and_a_taken_sitl_instance_never_import_numba(tmp_path):
    """numba is set up when a command first imports it (tiltsil.kernel_load.install_on_import):
    ``tiltsil --help`` and ``tiltsil sitl -i N`` with N taken exit without numpy or numba."""
    lock = tmp_path / "px4_lock-3"
    hold = ("import fcntl, os, sys; fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o666); "
            "fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB); print('held', flush=True); sys.stdin.read()")
    h = subprocess.Popen([sys.executable, "-c", hold, str(lock)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         text=True)
    assert h.stdout.readline().strip() == "held"
    probe = ("import sys\nfrom pathlib import Path\nfrom tiltsil.bridge import px4_instances as p\n"
             f"p.LOCK_DIR = Path({str(tmp_path)!r})\nfrom tiltsil.app.cli import main\n"
             "try:\n    code = main(sys.argv[1:])\nexcept SystemExit as e:\n    code = e.code\n"
             "print('CODE', code, 'numba' in sys.modules, 'numpy' in sys.modules)\n")
    try:
        taken = subprocess.run([sys.executable, "-c", probe, "sitl", "--config", "paper_pil", "-i", "3"],
                               capture_output=True, text=True, cwd=ROOT, timeout=120)
        helped = subprocess.run([sys.executable, "-c", probe, "--help"], capture_output=True, text=True, cwd=ROOT,
                                timeout=120)
    finally:
        h.stdin.close()
        h.wait(10)
    assert taken.stdout.strip().splitlines()[-1] == "CODE 2 False False", taken.stdout + taken.stderr
    assert f"held by pid {h.pid}" in taken.stderr and len(taken.stderr.strip().splitlines()) == 1
    assert helped.stdout.strip().splitlines()[-1] == "CODE 0 False False"


def test_every_command_help_is_the_same_when_registered_alone():
    """The CLI imports only the module of the command named; each command's --help (its options)
    is the same as with every command registered."""
    import argparse

    from tiltsil.app.cli import _COMMAND_MODULES, build_parser

    def helps(parser, prefix=()):
        out = {}
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, child in a.choices.items():
                    out[prefix + (name,)] = child.format_help()
                    out.update(helps(child, prefix + (name,)))
        return out

    full = helps(build_parser())
    for names in _COMMAND_MODULES.values():
        for n in names:
            alone = helps(build_parser([n, "--help"]))
            assert {k: v for k, v in full.items() if k[0] == n} == {k: v for k, v in alone.items() if k[0] == n}, n


_LEAN_NUMBA = r"""
import sys
from tiltsil import kernel_load
kernel_load.install_on_import()
import numba
from numba.core import entrypoints
from numba.core.runtime import rtsys
from tiltsil.allocator.report import run_check
from tiltsil.config import load_vehicle
a = run_check(load_vehicle("paper_pil"), 30.0, 30.0)
warm = "numba.np.arrayobj" not in sys.modules
state = [kernel_load._installed, entrypoints._already_initialized, rtsys._init]
assert "scipy" not in sys.modules or not warm
import scipy, yaml  # the imports numba skipped are still there for whoever wants them
@numba.njit(cache=False)
def fresh(x):  # a compile after lean loads: entry points run, NRT's library is compiled for it
    return x.sum() * 2.0
import numpy as np
assert fresh(np.arange(4.0)) == 12.0
import json
print(json.dumps({"warm": warm, "state": state, "deferred": kernel_load._entrypoints_deferred,
                  "library": rtsys.library is not None}))
"""


def test_numba_set_up_on_first_import_still_compiles():
    r = subprocess.run([sys.executable, "-c", _LEAN_NUMBA], capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["state"] == [True, True, True] and not out["deferred"] and out["library"], out
