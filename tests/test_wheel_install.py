"""A plain (non-editable) install works without the source tree (issue 7 §1).

Builds the wheel with pip, checks that it installs nothing but ``tiltsil`` at the top level,
installs it into a fresh venv, and from an empty temporary directory runs what a new user runs:
``tiltsil envelope check``, a short flight with a mission file naming the shipped ``paper_pil``,
and ``tiltsil reproduce --no-flights`` for one config. Every ``tiltsil.*`` module of the installed
copy must come from the venv's ``tiltsil`` package, not from this checkout.

The fresh venv gets no pip and no copies of the dependencies: a ``.pth`` file puts the test venv's
site-packages (numpy, numba, cvxpy, ...) on its path. ``.pth`` files inside that folder are not
processed, so the test venv's *editable* hook for tiltsil is not active in the fresh venv. The
installed copy has its own (cold) numba cache, so the kernels are compiled once here (announced
on stderr), shared by the three commands through one ``NUMBA_CACHE_DIR``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

TINY_MISSION = """\
name = "tiny"
description = "wheel-install smoke flight: take off to 1 m and hold 1 s"
vehicle = "paper_pil"
seed = 3
duration_limit_s = 10

[[steps]]
kind = "takeoff"
altitude_m = 1.0
tolerance_m = 0.3

[[steps]]
kind = "hold"
seconds = 1.0
"""


def _pip(*args, **kw):
    env = dict(os.environ, PIP_RETRIES="0", PIP_DISABLE_PIP_VERSION_CHECK="1")
    return subprocess.run([sys.executable, "-m", "pip", *args], capture_output=True, text=True, env=env,
                          timeout=600, **kw)


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(wheel path, venv python, venv bin dir, empty working dir, env) of a fresh install."""
    base = tmp_path_factory.mktemp("wheel")
    dist = base / "dist"
    r = _pip("wheel", "--no-deps", "-q", "-w", str(dist), str(ROOT))
    assert r.returncode == 0, r.stderr[-2000:]
    (wheel,) = dist.glob("tiltsil-*.whl")
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    purelib = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                  capture_output=True, text=True, check=True).stdout.strip())
    (purelib / "tiltsil_test_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    r = _pip("--python", str(py), "install", "-q", "--no-deps", "--no-index", str(wheel))
    assert r.returncode == 0, r.stderr[-2000:]
    work = base / "empty"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    env["NUMBA_CACHE_DIR"] = str(base / "numba-cache")
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    return {"wheel": wheel, "python": py, "bin": venv / "bin", "purelib": purelib, "work": work, "env": env}


def _run(inst, *args, timeout=900):
    r = subprocess.run([str(inst["bin"] / "tiltsil"), *args], cwd=inst["work"], env=inst["env"],
                       capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"tiltsil {' '.join(args)}: {r.stderr[-2000:]}"
    assert "Traceback" not in r.stderr
    return r


def test_wheel_holds_only_tiltsil(installed):
    names = zipfile.ZipFile(installed["wheel"]).namelist()
    tops = {n.split("/")[0] for n in names}
    dist_info = {t for t in tops if t.endswith(".dist-info")}
    assert len(dist_info) == 1 and next(iter(dist_info)).startswith("tiltsil-")
    assert tops - dist_info == {"tiltsil"}, sorted(tops)
    # package data: the shipped configs, the paper's missions, the PX4 airframes
    for must in ("tiltsil/configs/paper_pil.toml", "tiltsil/missions/paper/pil_beta61.toml",
                 "tiltsil/vehicle_model/__init__.py", "tiltsil/app/cli.py"):
        assert must in names, must
    assert any(n.startswith("tiltsil/bridge/airframes/") for n in names)
    assert "tiltsil/bridge/px4/rcS-hitl" in names  # tiltsil sitl --hitl's PX4 start-up
    # and nothing else was installed next to it
    installed_tops = {p.name for p in installed["purelib"].iterdir()} - {"tiltsil_test_deps.pth", "__pycache__"}
    assert {t for t in installed_tops if not t.endswith(".dist-info")} == {"tiltsil"}, installed_tops


def test_every_module_comes_from_the_installed_package(installed):
    probe = r"""
import importlib, json, pkgutil, sys
import tiltsil
mods = {}
for m in pkgutil.walk_packages(tiltsil.__path__, "tiltsil."):
    if m.name.endswith("__main__"):
        continue
    mod = importlib.import_module(m.name)
    mods[m.name] = mod.__file__
mods["tiltsil"] = tiltsil.__file__
stray = sorted(n for n in sys.modules if n.split(".")[0] in
               ("allocator", "bridge", "missions", "autopilot", "vehicle_model", "configs"))
print(json.dumps({"mods": mods, "stray": stray, "path": sys.path}))
"""
    r = subprocess.run([str(installed["python"]), "-c", probe], cwd=installed["work"], env=installed["env"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    pkg = (installed["purelib"] / "tiltsil").resolve()
    assert not out["stray"]
    assert str(ROOT) not in out["path"]
    outside = {n: f for n, f in out["mods"].items() if not Path(f).resolve().is_relative_to(pkg)}
    assert not outside, outside
    # every module of the source distribution is there (the wheel lost none)
    expected = {"tiltsil.allocator.runtime", "tiltsil.vehicle_model.dynamics", "tiltsil.bridge.sitl",
                "tiltsil.autopilot.controller", "tiltsil.missions.runner", "tiltsil.app.reproduce",
                "tiltsil.configs", "tiltsil.resources"}
    assert expected <= set(out["mods"])


def test_envelope_check_from_an_empty_directory(installed):
    before = sorted(installed["work"].iterdir())
    r = _run(installed, "envelope", "check", "--config", "paper_pil", "--phi", "30", "--theta", "30", "--json")
    got = json.loads(r.stdout)
    # the same answer as the source tree's solver in this process (same code, other copy)
    from tiltsil.allocator.report import run_check
    from tiltsil.config import load_vehicle

    want = run_check(load_vehicle("paper_pil"), 30.0, 30.0)
    assert got["feasible"] is True and got["chi"] == pytest.approx(want["chi"], rel=1e-12)
    assert sorted(installed["work"].iterdir()) == before  # wrote nothing into the working directory


def test_short_flight_from_an_empty_directory(installed):
    work = installed["work"] / "flight"
    work.mkdir()
    (work / "tiny.toml").write_text(TINY_MISSION)
    r = subprocess.run([str(installed["bin"] / "tiltsil"), "fly", "tiny.toml", "--out", "out", "--json", "--no-plots"],
                       cwd=work, env=installed["env"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert s["vehicle"] == "paper_pil" and s["steps_completed"] == s["steps_total"] == 2
    assert s["verdict"] == "tracked"
    assert list((work / "out").glob("*.mcap"))


def test_reproduce_envelope_from_an_empty_directory(installed):
    work = installed["work"] / "reproduce"
    work.mkdir()
    r = subprocess.run([str(installed["bin"] / "tiltsil"), "reproduce", "--no-flights", "--configs", "paper_pil",
                        "--out", "paper", "--json"],
                       cwd=work, env=installed["env"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout)
    diag = res["envelope"]["paper_pil"]["grid"]["diagonal_limit_deg"]
    assert abs(diag - 61.1321) < 0.1  # the paper's eq. (50) value, within the acceptance of docs/envelope.md
    assert (work / "paper" / "index.md").is_file()
    assert (work / "paper" / "envelope" / "paper_pil" / "fig1_envelope.png").is_file()
