"""Every script in benchmarks/ runs (tiny sizes) and prints its machine line first, so none can rot.

The figures of a smoke run mean nothing and are not checked; the benchmarks themselves are run by
hand (README, Benchmarks). Each runs as its own process from the repo root, as a user runs it.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: The tiny-size arguments of each benchmark (``--smoke`` where the script has it).
SMOKE_ARGS = {
    "envelope.py": ["--smoke"],
    "physics_step.py": ["--smoke"],
    "bridge.py": ["--smoke"],
    "startup.py": ["--smoke"],
    "sim.py": ["--smoke"],
}


def _scripts():
    return sorted(p.name for p in (ROOT / "benchmarks").glob("*.py") if not p.name.startswith("_"))


def test_every_benchmark_has_smoke_arguments():
    assert set(_scripts()) <= set(SMOKE_ARGS), f"add the new benchmark's tiny-size flags here: {_scripts()}"


@pytest.mark.parametrize("script", _scripts())
def test_benchmark_runs(script):
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *SMOKE_ARGS[script]], cwd=ROOT,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, f"{script}: {r.stderr[-2000:]}"
    first = r.stdout.splitlines()[0] if r.stdout else ""
    assert first.startswith("machine: ") and " cores, load " in first and "probe sum(range(1000))" in first, first
    assert len(r.stdout.splitlines()) >= 3  # and some figures after it
