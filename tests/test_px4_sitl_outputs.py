"""Against real PX4 SITL (``../shared/px4-sitl``): ``tiltsil mission run --px4`` writes fly's plots
beside the MCAP and records PX4's own setpoints (ATTITUDE_TARGET, POSITION_TARGET_LOCAL_NED) beside
the vehicle; the verdict carries the same transit figures as fly. PX4 uses fixed ports: run in a
private network namespace (see tests/test_px4_sitl.py)."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import numpy as np
import pytest

from tiltsil.bridge.px4_sitl import find_build
from tiltsil.missions.mavlink_runner import arun
from tiltsil.missions.schema import load_mission

ROOT = Path(__file__).resolve().parents[1]
BUILD = find_build(os.environ.get("TILTSIL_PX4"), search=(ROOT.parent / "shared" / "px4-sitl",))
pytestmark = pytest.mark.skipif(BUILD is None, reason="no PX4 SITL build: set TILTSIL_PX4 or provide ../shared/px4-sitl")
WAYPOINTS = (ROOT / "tests" / "missions" / "waypoints_land.toml").read_text()


@pytest.fixture
def port0():
    for kind, port in ((socket.SOCK_STREAM, 4560), (socket.SOCK_DGRAM, 14540), (socket.SOCK_DGRAM, 18570)):
        s = socket.socket(socket.AF_INET, kind)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            pytest.skip("PX4's fixed ports are taken: run in a private network namespace (unshare -rn)")
        finally:
            s.close()


async def test_px4_flight_has_fly_outputs_and_px4_setpoints(tmp_path, port0):
    (tmp_path / "wp.toml").write_text(WAYPOINTS)
    m = load_mission(tmp_path / "wp.toml")
    r = await arun(m, px4=str(BUILD.root), speed_factor=4.0, out_dir=tmp_path / "run")
    s = r.summary
    assert s["backend"] == "px4-sitl" and s["status"] == "finished", s.get("failures")
    names = sorted(Path(p).name for p in s["plots"])
    assert names == [f"waypoints_land_{k}.png" for k in ("attitude", "inputs", "position")]
    assert all((tmp_path / "run" / n).is_file() for n in names) and (tmp_path / "run" / "waypoints_land.mcap").is_file()
    assert set(s["autopilot_setpoints"]) == {"ATTITUDE_TARGET", "POSITION_TARGET_LOCAL_NED"}
    d = r.data
    air = d["airborne"] > 0.5
    ap_pos, ap_att = d["ap_pos_sp"], d["ap_euler_sp"]
    assert np.isfinite(ap_pos[air]).all(axis=1).mean() > 0.8 and np.isfinite(ap_att[air]).all(axis=1).mean() > 0.8
    # PX4's position setpoint is ours (offboard passes it on) once it has had a second to arrive
    t = d["t"]
    for step in (1, 2):  # the two gotos
        rows = np.flatnonzero(d["step"] == step)
        late = rows[(t[rows] > t[rows[0]] + 1.0) & np.isfinite(ap_pos[rows]).all(axis=1)]
        assert len(late) > 10 and np.max(np.linalg.norm(ap_pos[late] - d["pos_sp"][late], axis=1)) < 0.05
    # PX4's attitude setpoint is its own (it tilts to move): near the vehicle's attitude, not the mission's level reference
    move = air & np.isfinite(ap_att).all(axis=1)
    assert np.degrees(np.max(np.abs(ap_att[move, :2]))) > 2.0
    assert np.median(np.degrees(np.abs(ap_att[move, :2] - d["euler"][move, :2]))) < 5.0
    # the same transit figures as fly; without full pose there is no held-attitude move
    assert [(w["step"], w["kind"]) for w in s["waypoints"]] == [(0, "takeoff"), (1, "goto"), (2, "goto")]
    assert s["full_pose"] is False and s["held_move_altitude_dev_max_m"] is None
    assert all(w["transit_path_deviation_max_m"] is not None for w in s["waypoints"])
