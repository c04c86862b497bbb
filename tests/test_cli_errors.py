"""Bad command lines, files and numbers end as one line naming the problem, exit 2, no
traceback, and nothing written outside --out (issue 8, "Command line, files and numbers")."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tiltsil.app.cli import main

ROOT = Path(__file__).resolve().parents[1]
MISSION = (ROOT / "missions" / "paper" / "pil_beta61.toml").read_text()
VEHICLE = (ROOT / "configs" / "paper_pil.toml").read_text()


def run(argv, capsys) -> tuple[int, str]:
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    return code, err


def one_line_error(code: int, err: str, *needles: str) -> None:
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("tiltsil: error:"), err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], (n, lines[0])


def _bad_outs(tmp_path: Path):
    f = tmp_path / "a_file"
    f.write_text("x")
    return {"a file": (f, "is a file"), "under a file": (f / "sub", "is a file"), "under /proc": ("/proc/tiltsil-x", "/proc")}


@pytest.mark.parametrize("case", ["a file", "under a file", "under /proc"])
@pytest.mark.parametrize("cmd", ["fly", "reproduce", "envelope"])
def test_bad_out_is_one_line_before_computing(tmp_path, capsys, cmd, case):
    out, needle = _bad_outs(tmp_path)[case]
    argv = {"fly": ["fly", "pil_beta61", "--out", out, "--no-plots"],
            "reproduce": ["reproduce", "--out", out, "--no-flights", "--configs", "paper_pil"],
            "envelope": ["envelope", "grid", "--config", "paper_pil", "--out", out]}[cmd]
    before = sorted(p.name for p in tmp_path.iterdir())
    code, err = run(argv, capsys)
    one_line_error(code, err, "--out", needle)
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written


def test_read_only_out_is_one_line(tmp_path):
    """A read-only file system (a tmpfs mounted ro in a private mount namespace: root ignores
    permission bits, a read-only mount it cannot)."""
    if shutil.which("unshare") is None:
        pytest.skip("unshare(1) is not installed: no private mount namespace for a read-only mount")
    ro = tmp_path / "ro"
    ro.mkdir()
    script = (f"mount -t tmpfs -o ro none {ro} && exec {sys.executable} -m tiltsil envelope grid --config paper_pil "
              f"--out {ro}/results")
    r = subprocess.run(["unshare", "-rm", "sh", "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=120)
    if "mount" in r.stderr and r.returncode != 2:
        pytest.skip(f"no read-only mount possible here: {r.stderr.strip()}")
    one_line_error(r.returncode, r.stderr, "--out", "read-only")


@pytest.mark.parametrize("name", ["../../escape", "/abs/escape", "a/b", ".hidden"])
def test_mission_name_must_be_file_name_safe(tmp_path, capsys, name):
    m = tmp_path / "m.toml"
    m.write_text(MISSION.replace('name = "pil_beta61"', f'name = "{name}"'))
    out = tmp_path / "out"
    code, err = run(["fly", m, "--out", out, "--no-plots"], capsys)
    one_line_error(code, err, "name", repr(name))
    assert not out.exists() and not (tmp_path.parent / "escape").exists() and not Path("/abs").exists()


@pytest.mark.parametrize("seed", ["-5", "1e23", "abc", str(2 ** 64)])
def test_bad_seed_is_one_line(capsys, seed):
    code, err = run(["fly", "pil_beta61", "--seed", seed], capsys)
    one_line_error(code, err, "--seed", seed)


def test_autopilot_bad_port_fails_at_once():
    r = subprocess.run([sys.executable, "-m", "tiltsil", "autopilot", "--sim-port", "99999"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    one_line_error(r.returncode, r.stderr, "--sim-port", "99999")


@pytest.mark.parametrize("old, new, key, hint", [
    ("mass_kg = 2.1", "mass_kg = 2100", "airframe.mass_kg", "grams"),
    ("arm_length_m = 0.22", "arm_length_m = 220", "airframe.arm_length_m", "millimetres"),
    ("arm_length_m = 0.22", "arm_length_m = 1e200", "airframe.arm_length_m", "implausible"),
    ("range_deg = 180.0", "range_deg = 200.0", "tilt.range_deg", "unlimited"),
    ("[environment]", "[environment]\nhome_lat_deg = 1000", "environment.home_lat_deg", "latitude"),
    ("[airframe]", "[sensors]\nimu_rate_hz = 1e-6\n\n[airframe]", "sensors.imu_rate_hz", "Hz"),
    ("[airframe]", "[tilt_x]\n", "tilt_x", "unknown"),
])
def test_absurd_vehicle_values_name_the_unit_slip(tmp_path, capsys, old, new, key, hint):
    assert old in VEHICLE
    v = tmp_path / "v.toml"
    v.write_text(VEHICLE.replace(old, new, 1))
    code, err = run(["envelope", "check", "--config", v, "--phi", "0", "--theta", "0"], capsys)
    one_line_error(code, err, key, hint)


def test_absurd_time_constant_names_the_unit_slip(tmp_path, capsys):
    v = tmp_path / "v.toml"
    text = VEHICLE.replace("time_constant_s = 0.03", "time_constant_s = 1e9", 1)
    assert "time_constant_s = 1e9" in text
    v.write_text(text)
    code, err = run(["envelope", "check", "--config", v, "--phi", "0", "--theta", "0"], capsys)
    one_line_error(code, err, "tilt.time_constant_s", "milliseconds")


def test_mission_beta_above_90_is_refused(tmp_path, capsys):
    m = tmp_path / "m.toml"
    m.write_text(MISSION.replace("beta_deg = 61", "beta_deg = 120"))
    code, err = run(["fly", m, "--out", tmp_path / "o"], capsys)
    one_line_error(code, err, "beta_deg", "120")


def test_mission_rate_absurd_is_refused(tmp_path, capsys):
    m = tmp_path / "m.toml"
    m.write_text(MISSION.replace("record_hz = 50", "record_hz = 1e-6"))
    code, err = run(["fly", m, "--out", tmp_path / "o"], capsys)
    one_line_error(code, err, "rates.record_hz", "Hz")


def test_envelope_wind_error_names_the_users_flag(capsys):
    code, err = run(["envelope", "disturbance", "--config", "paper_pil", "--wind", "1e308"], capsys)
    one_line_error(code, err, "--wind", "1e308")
    assert "--d " not in err


@pytest.mark.parametrize("argv, flag", [
    (["autopilot", "--sim-host", "no.such.host.invalid"], "--sim-host"),
    (["autopilot", "--instance", "-1"], "--instance"),
    (["autopilot", "--param", "MIS_TAKEOFF_ALT=1e30"], "MIS_TAKEOFF_ALT"),
    (["autopilot", "--speed-factor", "nan"], "--speed-factor"),
    (["bridge", "--config", "paper_pil", "--seed", "-5"], "--seed"),
    (["bridge", "--config", "paper_pil", "--idle-timeout-s", "0"], "--idle-timeout-s"),
])
def test_long_running_commands_refuse_bad_flags_at_once(capsys, argv, flag):
    code, err = run(argv, capsys)
    one_line_error(code, err, flag)
