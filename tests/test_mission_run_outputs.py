"""``tiltsil mission run`` output as complete as ``tiltsil fly``'s (issue 19 §4): the same files in
the output directory (MCAP + the three PNGs), the same summary keys and verdict rule including the
transit and independence figures, ``--vehicle`` as in fly; flown against the built-in autopilot
(``tiltsil bridge`` + ``tiltsil autopilot`` on free loopback ports) with the real MAVSDK."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WAYPOINTS = (Path(__file__).parent / "missions" / "waypoints_land.toml").read_text()
PIL = (ROOT / "configs" / "paper_pil.toml").read_text()


def test_mission_run_writes_fly_layout_with_the_same_figures(tmp_path):
    (tmp_path / "wp.toml").write_text(WAYPOINTS)
    (tmp_path / "myquad.toml").write_text(PIL.replace('name = "paper_pil"', 'name = "myquad"', 1))
    run = subprocess.run([sys.executable, "-m", "tiltsil", "mission", "run", "wp.toml", "--vehicle", "myquad", "--speed-factor", "3",
                          "--connect-timeout", "600", "--json", "--out", "run"], capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    s = json.loads(run.stdout)
    fly = subprocess.run([sys.executable, "-m", "tiltsil", "fly", "wp.toml", "--vehicle", "myquad", "--json", "--out", "fly"],
                         capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert fly.returncode == 0, fly.stderr[-3000:]
    f = json.loads(fly.stdout)
    assert s["vehicle"] == f["vehicle"] == "myquad" and s["status"] == "finished"
    # the same layout: <name>.mcap and fly's PNGs, same names
    names = lambda d: sorted(p.name for p in (tmp_path / d).iterdir() if p.suffix in (".mcap", ".png"))  # noqa: E731
    assert names("run") == names("fly") == ["waypoints_land.mcap"] + [f"waypoints_land_{k}.png" for k in ("attitude", "inputs", "position")]
    assert sorted(Path(p).name for p in s["plots"]) == sorted(Path(p).name for p in f["plots"])
    # the same figures, computed by the same rule: fly's summary keys are all there
    assert set(f) - {"preflight", "plots", "mcap"} <= set(s)
    for k in ("held_move_altitude_dev_max_m", "held_move_cross_track_max_m", "held_move_attitude_dev_max_deg", "overshoot_max_pct"):
        assert isinstance(s[k], float) and math.isfinite(s[k]), (k, s[k])
    assert [(w["step"], w["kind"]) for w in s["waypoints"]] == [(w["step"], w["kind"]) for w in f["waypoints"]] == [
        (0, "takeoff"), (1, "goto"), (2, "goto")]
    assert s["held_move_s"] > 2.0  # both 3 m moves at the held (level) reference
    # the verdict: the independence bound applies over MAVLink as in fly
    assert (s["verdict"] == "tracked") == (s["held_move_altitude_dev_max_m"] <= 0.3 and s["held_move_cross_track_max_m"] <= 0.3
                                           and not s["verdict_reasons"])
    # the flight table (text mode) is fly's: spot-check the headings from a re-run of the table on the JSON
    from tiltsil.missions.flight_table import FLIGHT_ROWS

    assert {k for k, _ in FLIGHT_ROWS if k} <= set(s)
