"""Mission files: parsing errors, the step executor on sim time, determinism, the CLI."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from tiltsil.missions.executor import MissionExecutor
from tiltsil.missions.schema import AttitudeRamp, Goto, Hold, Land, Takeoff, load_mission
from tiltsil.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
PIL = ROOT / "configs" / "paper_pil.toml"
PAPER = ROOT / "missions" / "paper"


def _write(tmp_path: Path, body: str, vehicle: str | None = None, name: str = "m.toml") -> Path:
    v = vehicle if vehicle is not None else str(PIL)
    p = tmp_path / name
    p.write_text(f'vehicle = "{v}"\n' + body)
    return p


SHORT = """
name = "short"
seed = 3
duration_limit_s = 30
[[steps]]
kind = "takeoff"
altitude_m = 2.0
[[steps]]
kind = "attitude_step"
roll_deg = 20
pitch_deg = -10
[[steps]]
kind = "hold"
seconds = 11.0   # > the attitude loop's settling time (the verdict's default settle_s, ~9.1 s)
"""


# ------------------------------------------------------------------------------ parsing
@pytest.mark.parametrize("path", sorted(PAPER.glob("*.toml")), ids=lambda p: p.stem)
def test_paper_missions_parse(path):
    m = load_mission(path)
    assert m.steps and m.vehicle.name in ("paper_pil", "paper_min_thrust", "inhouse_hw")


def test_paper_mission_contents():
    m61 = load_mission(PAPER / "pil_beta61.toml")
    ramp = [s for s in m61.steps if isinstance(s, AttitudeRamp)][0]
    assert (ramp.beta_deg, ramp.trigger_z_m, ramp.duration_s) == (61.0, -2.0, 5.0)
    assert [s.position_ned_m for s in m61.steps if isinstance(s, Goto)] == [(10.0, 10.0, -5.0)]
    assert m61.vehicle.rotor.max_thrust_to_weight == 0.5
    assert load_mission(PAPER / "min_thrust_beta90.toml").vehicle.rotor.max_thrust_to_weight == 0.57
    hw1 = load_mission(PAPER / "hw_exp1_pos40.toml")
    assert [s.position_ned_m for s in hw1.steps if isinstance(s, Goto)] == [(-2.5, 12.5, -5.0), (7.5, 12.5, -5.5)]
    assert isinstance(hw1.steps[-1], Land) and hw1.wind.design_speed_m_s == pytest.approx(1.0)
    assert load_mission(PAPER / "pil_beta61.toml", seed=9).seed == 9


@pytest.mark.parametrize(
    "body, expect",
    [
        ('[[steps]]\nkind = "jump"\n', r"steps\[0\]: kind = 'jump': unknown step kind"),
        ('[[steps]]\nkind = "goto"\n', r"steps\[0\] \(goto\): position_ned_m is missing"),
        ('[[steps]]\nkind = "hold"\nseconds = 1\n[[steps]]\nkind = "goto"\nposition_ned_m = [1, 2]\n', r"steps\[1\] \(goto\): position_ned_m = \[1, 2\]: expected a list of 3"),
        ('[[steps]]\nkind = "takeoff"\naltitude_m = -1\n', r"steps\[0\] \(takeoff\): altitude_m = -1: must be > 0"),
        ('[[steps]]\nkind = "hold"\nseconds = "x"\n', r"steps\[0\] \(hold\): seconds = 'x': expected a number"),
        ('[[steps]]\nkind = "hold"\nseconds = 1\nspeed = 3\n', r"steps\[0\] \(hold\): speed = 3: unknown field"),
        ('[[steps]]\nkind = "attitude_step"\nroll_deg = 200\n', r"roll_deg = 200: outside \[-180, 180\] deg"),
        ('[[steps]]\nhold = 1\n', r"steps\[0\]: kind is missing"),
        ("[wind]\ngust_std_m_s = -1\n[[steps]]\nkind = 'hold'\nseconds = 1\n", r"wind\.gust_std_m_s = -1: must be >= 0"),
        ("[rates]\ncontrol_hz = 300\n[[steps]]\nkind = 'hold'\nseconds = 1\n", r"rates\.control_hz = 300"),
        ("steps = []\n", r"steps = \[\]: expected a non-empty list"),
        ("colour = 1\n[[steps]]\nkind = 'hold'\nseconds = 1\n", r"colour = 1: unknown key"),
        ("[[steps]]\nkind = 'hold'\nseconds = \n", r"not valid TOML"),
    ],
)
def test_bad_missions_give_one_line_errors(tmp_path, body, expect):
    p = _write(tmp_path, body)
    with pytest.raises(ConfigError, match=expect) as ei:
        load_mission(p)
    msg = str(ei.value)
    assert "\n" not in msg and str(p) in msg


def test_bad_vehicle_path_names_both_files(tmp_path):
    p = _write(tmp_path, "[[steps]]\nkind = 'hold'\nseconds = 1\n", vehicle="nope/missing.toml")
    with pytest.raises(ConfigError, match=r"m\.toml: vehicle = 'nope/missing\.toml': .*missing\.toml: no such vehicle config file"):
        load_mission(p)


def test_missing_mission_file(tmp_path):
    with pytest.raises(ConfigError, match="no such mission file"):
        load_mission(tmp_path / "absent.toml")


def test_cli_bad_mission_is_one_line_exit_2(tmp_path):
    p = _write(tmp_path, '[[steps]]\nkind = "jump"\n')
    r = subprocess.run([sys.executable, "-m", "tiltsil", "fly", str(p), "--json"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "unknown step kind" in r.stderr and "Traceback" not in r.stderr


# ------------------------------------------------------------------------------ executor
@dataclass
class Tel:
    time_us: int
    position_ned: np.ndarray
    velocity_ned: np.ndarray
    quat: np.ndarray
    on_ground: bool = False


def _tel(t_s, p, v=(0.0, 0.0, 0.0), ground=False):
    return Tel(int(round(t_s * 1e6)), np.array(p, float), np.array(v, float), np.array([1.0, 0, 0, 0]), ground)


def test_executor_sequence_waits_on_telemetry_in_sim_time():
    exe = MissionExecutor([AttitudeRamp(beta_deg=30.0), Takeoff(altitude_m=5.0), Goto((3.0, 0.0, -5.0), timeout_s=10.0), Hold(2.0), Land()])
    i = exe.update(_tel(0.0, (0, 0, 0), ground=True))
    assert i.step_kind == "takeoff" and np.allclose(i.setpoint.position_ned, [0, 0, -5])
    assert np.allclose(i.euler_ref_rad, 0.0) and i.attitude_constant_since_us is None
    # climbing through z = -2 starts the ramp (eq. (57)); halfway after 2.5 s
    exe.update(_tel(1.0, (0, 0, -2.1), v=(0, 0, -1)))
    i = exe.update(_tel(3.5, (0, 0, -4.0), v=(0, 0, -1)))
    assert math.degrees(i.euler_ref_rad[0]) == pytest.approx(15.0) and i.euler_ref_rad[0] == i.euler_ref_rad[1]
    # inside the tolerance but still fast: not reached
    i = exe.update(_tel(4.0, (0, 0, -4.9), v=(0, 0, -1)))
    assert i.step_kind == "takeoff"
    i = exe.update(_tel(4.1, (0, 0, -4.95)))
    assert i.step_kind == "goto" and np.allclose(i.setpoint.position_ned, [3, 0, -5]) and i.waypoint_reached_since_us is None
    i = exe.update(_tel(6.5, (3.0, 0.1, -5.0)))
    assert i.step_kind == "hold" and i.waypoint_reached_since_us == 6_500_000
    assert math.degrees(i.euler_ref_rad[0]) == pytest.approx(30.0) and i.attitude_constant_since_us == 6_000_000
    i = exe.update(_tel(8.4, (3.0, 0.0, -5.0)))
    assert i.step_kind == "hold"
    i = exe.update(_tel(8.5, (3.0, 0.0, -5.0)))
    assert i.step_kind == "land"
    i = exe.update(_tel(10.5, (3.0, 0.0, -4.0)))
    assert i.setpoint.position_ned[2] == pytest.approx(-5.0 + 0.5 * 2.0)
    i = exe.update(_tel(20.0, (3.0, 0.0, 0.0), ground=True))
    assert i.done and not exe.failures
    kinds = [(e.kind, e.event) for e in exe.events]
    assert ("attitude_ramp", "ramp_start") in kinds and ("attitude_ramp", "ramp_done") in kinds and kinds[-1] == ("", "mission_done")


def test_executor_timeout_is_sim_time_and_mission_goes_on():
    exe = MissionExecutor([Takeoff(altitude_m=5.0, timeout_s=3.0), Hold(1.0)])
    exe.update(_tel(0.0, (0, 0, 0), ground=True))
    assert exe.update(_tel(2.99, (0, 0, -1))).step_kind == "takeoff"
    assert exe.update(_tel(3.0, (0, 0, -1))).step_kind == "hold"
    assert exe.failures and "steps[0] (takeoff): timed out after 3 s" in exe.failures[0]


def test_goto_with_speed_moves_the_setpoint():
    exe = MissionExecutor([Goto((4.0, 0.0, -5.0), speed_m_s=1.0)])
    exe.update(_tel(0.0, (0, 0, -5)))
    i = exe.update(_tel(2.0, (1.5, 0, -5)))
    assert np.allclose(i.setpoint.position_ned, [2.0, 0, -5])


# ------------------------------------------------------------------------------ flights
def _imu_accel(mcap_path) -> np.ndarray:
    """The recorded accelerometer samples (N, 3) of a flight log, in log order."""
    from mcap.reader import make_reader

    with open(mcap_path, "rb") as f:
        return np.array([json.loads(m.data)["accel_m_s2"]
                         for _, _, m in make_reader(f).iter_messages(topics=["/sensors/imu"])])


def test_short_flight_and_determinism(tmp_path):
    from tiltsil.missions.runner import fly

    p = _write(tmp_path, SHORT)
    a = fly(load_mission(p), tmp_path / "a", plots=False)
    b = fly(load_mission(p), tmp_path / "b", plots=False)
    sa, sb = a.summary.to_dict(), b.summary.to_dict()
    for s in (sa, sb):
        for k in ("wall_time_s", "realtime_factor"):
            s.pop(k)
    assert sa == sb
    assert np.array_equal(a.data.array, b.data.array, equal_nan=True)
    assert sa["verdict"] == "tracked", sa
    assert sa["max_attitude_error_deg"] < 5.0 and sa["steps_completed"] == 3
    # a different seed changes the sensor noise (recorded), not the truth-fed flight
    c = fly(load_mission(p, seed=4), tmp_path / "c", plots=False)
    ia, ib, ic = (_imu_accel(r.mcap_path) for r in (a, b, c))
    assert np.array_equal(ia, ib)  # same seed, same noise
    n = min(len(ia), len(ic))
    d = ia[:n] - ic[:n]
    assert np.all(np.abs(d) > 0)  # every sample's noise differs
    # and by what the config's noise model says: independent draws differ by sqrt(2) sigma
    sn = load_mission(p).vehicle.sensors
    sigma = sn.accel_noise_density * np.sqrt(sn.imu_rate_hz)
    spread = (d - d.mean(axis=0)).std(axis=0)
    assert np.all(spread > 0.7 * np.sqrt(2) * sigma) and np.all(spread < 1.5 * np.sqrt(2) * sigma), (spread, sigma)
    assert np.array_equal(a.data["pos"], c.data["pos"])  # the flight itself is fed the truth


def test_cli_fly_json(tmp_path):
    p = _write(tmp_path, SHORT)
    out = tmp_path / "out"
    r = subprocess.run(
        [sys.executable, "-m", "tiltsil", "fly", str(p), "--out", str(out), "--json"], capture_output=True, text=True, cwd=ROOT, timeout=300
    )
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    for k in ("verdict", "max_attitude_error_deg", "max_position_error_m", "max_thrust_ratio", "saturated_s", "envelope_margin_min", "realtime_factor"):
        assert k in s
    assert s["verdict"] == "tracked"  # the same flight as test_short_flight_and_determinism
    assert Path(s["mcap"]).exists() and len(s["plots"]) == 3 and all(Path(x).exists() for x in s["plots"])
    assert s["preflight"]["feasible"] is True
