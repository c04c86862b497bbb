"""Shared test fixtures: the shipped vehicle configs, and the repository root as working
directory (several tests name files as `configs/...`, as a user at the repo root would)."""

import os
import sys
from pathlib import Path

import pytest

from tiltsil.config import load_vehicle

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))  # test helpers: _procs, px4_peer


@pytest.fixture(scope="session", autouse=True)
def _at_repo_root():
    old = os.getcwd()
    os.chdir(ROOT)
    yield
    os.chdir(old)


@pytest.fixture(scope="session")
def pil():
    """configs/paper_pil.toml: Table I, F_max = m g / 2, tilt unlimited."""
    return load_vehicle(ROOT / "configs" / "paper_pil.toml")


@pytest.fixture(scope="session")
def hw():
    """configs/inhouse_hw.toml: §V, F_max = 0.51 m g, tilt +-90 deg (upward thrust only)."""
    return load_vehicle(ROOT / "configs" / "inhouse_hw.toml")
