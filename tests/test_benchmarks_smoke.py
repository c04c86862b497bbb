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

#: A 3 s flight for the benchmarks that take a mission file.
TINY_MISSION = """\
name = "tiny"
description = "benchmark smoke run: take off to 1 m, hold 1 s, land"
vehicle = "paper_pil"
seed = 2
duration_limit_s = 30

[[steps]]
kind = "takeoff"
altitude_m = 1.0

[[steps]]
kind = "hold"
seconds = 1.0

[[steps]]
kind = "land"
"""

#: The tiny-size arguments of each benchmark (``--smoke`` where the script has it; a callable
#: gets the path of TINY_MISSION).
SMOKE_ARGS = {
    "envelope.py": ["--smoke"],
    "physics_step.py": ["--smoke"],
    "tick_kernel.py": ["--smoke"],
    "bridge.py": ["--smoke"],
    "startup.py": ["--smoke"],
    "sim.py": ["--smoke"],
    "parser.py": ["--smoke"],
    "campaign.py": ["--smoke"],
    "live_view.py": ["--smoke"],
    "replay.py": lambda mission: [str(mission), "--repeat", "1"],
    "mission.py": lambda mission: [str(mission), "--speed-factor", "0", "--px4", "none", "--split-steps", "600"],
    "hitl_jitter.py": ["--seconds", "2"],
    "fig1.py": ["paper_pil"],
    "gcs_flood.py": ["--rate", "2000", "--seconds", "1"],
}


def _scripts():
    return sorted(p.name for p in (ROOT / "benchmarks").glob("*.py") if not p.name.startswith("_"))


def test_every_benchmark_has_smoke_arguments():
    missing = set(_scripts()) - set(SMOKE_ARGS)
    assert not missing, f"add the tiny-size arguments of {sorted(missing)} to SMOKE_ARGS"


@pytest.mark.parametrize("script", _scripts())
def test_benchmark_runs(script, tmp_path):
    args = SMOKE_ARGS[script]
    if callable(args):
        mission = tmp_path / "tiny.toml"
        mission.write_text(TINY_MISSION)
        args = args(mission)
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *args], cwd=ROOT,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, f"{script}: {r.stderr[-2000:]}"
    first = r.stdout.splitlines()[0] if r.stdout else ""
    assert first.startswith("machine: ") and " cores, load " in first and "probe sum(range(1000))" in first, first
    assert len(r.stdout.splitlines()) >= 3  # and some figures after it
