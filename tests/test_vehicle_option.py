"""``--vehicle`` on fly / mission run / replay / campaigns, and a mission's ``vehicle = "NAME"``
found as NAME.toml beside the mission or in the current directory."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tiltsil.errors import ConfigError
from tiltsil.missions.schema import load_mission

ROOT = Path(__file__).resolve().parents[1]
PIL = (ROOT / "configs" / "paper_pil.toml").read_text()
HOLD = '[[steps]]\nkind = "takeoff"\naltitude_m = 1.0\n[[steps]]\nkind = "hold"\nseconds = 0.5\n'


def _myquad(d: Path, name: str = "myquad") -> Path:
    p = d / f"{name}.toml"
    p.write_text(PIL.replace('name = "paper_pil"', f'name = "{name}"', 1))
    return p


def test_bare_vehicle_name_is_found_beside_the_mission_then_in_the_working_directory(tmp_path, monkeypatch):
    mdir = tmp_path / "missions"
    mdir.mkdir()
    m = mdir / "m.toml"
    m.write_text('vehicle = "myquad"\n' + HOLD)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match=r"vehicle = 'myquad'.*no such vehicle config file"):
        load_mission(m)
    _myquad(tmp_path)  # the working directory
    assert load_mission(m).vehicle.name == "myquad"
    _myquad(mdir, "myquad")  # beside the mission: wins
    (mdir / "myquad.toml").write_text(PIL.replace('name = "paper_pil"', 'name = "beside"', 1))
    assert load_mission(m).vehicle.name == "beside"


def test_a_shipped_mission_ignores_a_same_named_file_in_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "paper_pil.toml").write_text(PIL.replace('name = "paper_pil"', 'name = "impostor"', 1))
    assert load_mission("pil_beta61").vehicle.name == "paper_pil"


def test_vehicle_override_of_a_shipped_mission(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _myquad(tmp_path)
    for name in ("myquad", "myquad.toml", str(tmp_path / "myquad.toml")):
        m = load_mission("pil_beta61", vehicle=name)
        assert m.vehicle.name == "myquad" and m.vehicle_path == name and len(m.steps) == 5
    with pytest.raises(ConfigError, match=r"^--vehicle 'nope'"):
        load_mission("pil_beta61", vehicle="nope")


def test_campaign_vehicle_override(tmp_path, monkeypatch):
    from tiltsil.campaigns.spec import load_campaign

    monkeypatch.chdir(tmp_path)
    _myquad(tmp_path)
    c = load_campaign("beta_sweep", vehicle="myquad")
    assert c.vehicle["name"] == "myquad" and c.vehicle_source.endswith("myquad.toml")
    assert load_campaign("beta_sweep").vehicle["name"] == "paper_pil"


def test_cli_fly_vehicle(tmp_path):
    _myquad(tmp_path)
    m = tmp_path / "m.toml"
    m.write_text('name = "short"\nvehicle = "paper_pil"\nduration_limit_s = 20\n' + HOLD)
    r = subprocess.run([sys.executable, "-m", "tiltsil", "fly", str(m), "--vehicle", "myquad", "--no-plots", "--out", str(tmp_path / "o"),
                        "--json"], capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["vehicle"] == "myquad"
    r = subprocess.run([sys.executable, "-m", "tiltsil", "fly", str(m), "--vehicle", "nope", "--json"], capture_output=True, text=True,
                       cwd=tmp_path, timeout=300)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "--vehicle 'nope'" in r.stderr


def test_every_flying_command_takes_vehicle():
    from tiltsil.app.cli import build_parser

    p = build_parser()
    assert p.parse_args(["fly", "pil_beta61", "--vehicle", "myquad.toml"]).vehicle == "myquad.toml"
    assert p.parse_args(["mission", "run", "pil_beta61", "--vehicle", "myquad.toml"]).vehicle == "myquad.toml"
    assert p.parse_args(["replay", "x.mcap", "--resimulate", "--vehicle", "myquad.toml"]).config == "myquad.toml"  # = --config
    assert p.parse_args(["campaign", "run", "beta_sweep", "--vehicle", "myquad.toml"]).vehicle == "myquad.toml"
