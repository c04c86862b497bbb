"""Vehicle config: the shipped files load; bad input gives one line naming file, key, value."""

import subprocess
import sys
from pathlib import Path

import pytest

from tiltsil.config import load_vehicle
from tiltsil.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
GOOD = (ROOT / "configs" / "paper_pil.toml").read_text()


@pytest.mark.parametrize("name", ["paper_pil", "paper_min_thrust", "inhouse_hw"])
def test_shipped_configs_load(name):
    cfg = load_vehicle(ROOT / "configs" / f"{name}.toml")
    assert cfg.name == name
    assert cfg.max_thrust_n == pytest.approx(cfg.rotor.max_thrust_to_weight * 2.1 * 9.8)
    # k_f is the same vehicle for all three (omega_max scaled as in §IV-2)
    assert cfg.kf == pytest.approx(10.29 / 1200.0**2, rel=1e-6)


def test_config_is_frozen():
    cfg = load_vehicle(ROOT / "configs" / "paper_pil.toml")
    with pytest.raises(AttributeError):
        cfg.airframe.mass_kg = 3.0  # type: ignore[misc]


def _write(tmp_path, text):
    p = tmp_path / "vehicle.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "old,new,expect",
    [
        ("mass_kg = 2.1 ", "mass_kg = -2.1 ", ["airframe.mass_kg", "-2.1"]),
        ("mass_kg = 2.1 ", "mass_kg = 0 ", ["airframe.mass_kg", "0"]),
        ("arm_length_m = 0.22 ", "arm_length_m = 0.0 ", ["airframe.arm_length_m", "0.0"]),
        ("max_speed_rad_s = 1200.0 ", "max_speed_rad_s = -5.0 ", ["rotor.max_speed_rad_s", "-5.0"]),
        ("max_thrust_to_weight = 0.5 ", "max_thrust_to_weight = 0.2 ", ["rotor.max_thrust_to_weight", "0.2", "lift"]),
        ("mass_kg = 2.1 ", "mass_kg = \"heavy\" ", ["airframe.mass_kg", "heavy"]),
        ("mass_kg = 2.1 ", "mass = 2.1 ", ["airframe.mass", "unknown"]),
        ("range_deg = 180.0 ", "range_deg = 120.0 ", ["tilt.range_deg", "120.0"]),
        ("inertia_kg_m2 = [0.025, 0.025, 0.045]", "inertia_kg_m2 = [0.025, 0.025]", ["airframe.inertia_kg_m2"]),
    ],
)
def test_bad_values_name_file_key_and_value(tmp_path, old, new, expect):
    assert old in GOOD
    p = _write(tmp_path, GOOD.replace(old, new, 1))
    with pytest.raises(ConfigError) as e:
        load_vehicle(p)
    msg = str(e.value)
    assert "\n" not in msg and str(p) in msg
    for word in expect:
        assert word in msg


def test_missing_key_and_section(tmp_path):
    p = _write(tmp_path, GOOD.replace("km_over_kf_m = 0.038 ", "", 1))
    with pytest.raises(ConfigError, match=r"rotor\.km_over_kf_m is missing"):
        load_vehicle(p)
    p = _write(tmp_path, GOOD.split("[rotor]")[0])
    with pytest.raises(ConfigError, match=r"\[rotor\] is missing"):
        load_vehicle(p)


def test_unknown_section_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="motors"):
        load_vehicle(_write(tmp_path, GOOD + "\n[motors]\nx = 1\n"))
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_vehicle(_write(tmp_path, "mass = = 3"))
    with pytest.raises(ConfigError, match="no such"):
        load_vehicle(tmp_path / "absent.toml")


def test_cli_prints_one_line_not_a_traceback(tmp_path):
    p = _write(tmp_path, GOOD.replace("mass_kg = 2.1 ", "mass_kg = -1 ", 1))
    r = subprocess.run(
        [sys.executable, "-m", "tiltsil", "envelope", "check", "--config", str(p), "--phi", "10", "--theta", "10"],
        capture_output=True, text=True, cwd=ROOT,
    )
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and "airframe.mass_kg" in lines[0] and "-1" in lines[0]
