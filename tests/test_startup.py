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
