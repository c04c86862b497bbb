"""``tiltsil mission run`` with the built-in autopilot (``tiltsil bridge`` + ``tiltsil autopilot``
started on free loopback ports), flown with the real MAVSDK: the paper's missions give the same
verdict as ``tiltsil fly`` (the in-process peer), with position and attitude errors within 2x of
it; pil_beta63 is refused by the pre-flight check and flown with ``allow_infeasible``.

Every wait is on telemetry (sim time) inside the runner; the tests wait on its result only.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from pathlib import Path

import pytest

from tiltsil.missions.capabilities import MissionRefused, envelope_refusal
from tiltsil.missions.mavlink_runner import arun
from tiltsil.missions.precheck import preflight_check
from tiltsil.missions.schema import load_mission

SPEED = 3.0  # bridge pacing x real time (as tests/test_mavsdk_flight.py)
WAYPOINTS = (Path(__file__).parent / "missions" / "waypoints_land.toml").read_text()


def _mcap_status(path) -> dict:
    from mcap.reader import make_reader

    status = None
    with open(path, "rb") as f:
        for _, ch, msg in make_reader(f).iter_messages(topics=["/mission/status"]):
            status = json.loads(msg.data)
    return status


def test_beta63_refused_before_anything_starts(tmp_path):
    m = load_mission("pil_beta63")
    text = envelope_refusal(preflight_check(m))
    assert text is not None and "steps[0]" in text and "attitude_ramp" in text
    # the margin in the table is the precheck's own (negative) margin
    (c,) = [c for c in preflight_check(m).checks if c.step_index == 0]
    assert c.margin < 0 and f"{c.margin:+.4f}" in text
    with pytest.raises(MissionRefused, match="leaves the feasibility envelope"):
        asyncio.run(arun(m, out_dir=tmp_path))
    assert not list(tmp_path.rglob("*.log"))  # no helper was started
    # the command: one table on stderr, exit 2, nothing on stdout
    p = subprocess.run([sys.executable, "-m", "tiltsil", "mission", "run", "pil_beta63", "--json", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and p.stdout == "" and "steps[0]" in p.stderr and "--allow-infeasible" in p.stderr


async def test_paper_missions_over_mavlink_match_fly(tmp_path):
    """pil_beta61 (tracked) and pil_beta63 with --allow-infeasible, both over MAVLink at once
    (two stacks on distinct free ports), against tiltsil fly of the same files."""
    from tiltsil.missions.runner import fly

    m61, m63 = load_mission("pil_beta61"), load_mission("pil_beta63")
    r61, r63 = await asyncio.gather(
        arun(m61, speed_factor=SPEED, out_dir=tmp_path / "61"),
        arun(m63, speed_factor=SPEED, out_dir=tmp_path / "63", allow_infeasible=True),
    )
    f61 = (await asyncio.to_thread(fly, m61, None, plots=False, record=False)).summary.to_dict()
    s = r61.summary
    assert s["backend"] == "tiltsil-autopilot" and s["full_pose"] and s["autopilot_version"].startswith("PX4 v")
    assert s["full_pose_source"] == "TS_FULL_POSE = 1"
    assert s["status"] == "finished" and r61.exit_code == 0
    assert s["verdict"] == f61["verdict"] == "tracked", s["verdict_reasons"]
    assert s["steps_completed"] == s["steps_total"] == 5
    assert s["max_attitude_error_deg"] <= 2 * f61["max_attitude_error_deg"] + 1e-9
    assert s["max_position_error_m"] <= 2 * f61["max_position_error_m"] + 1e-9
    assert s["helpers"]["autopilot_unanswered_steps"] == 0 and s["helpers"]["bridge_timeouts"] == 0
    # the same summary keys as tiltsil fly, plus the MAVLink ones
    assert set(f61) <= set(s) and {"backend", "autopilot_version", "via"} <= set(s)
    assert _mcap_status(r61.mcap_path)["status"] == "finished"
    # 63 deg: flown and reported (outside the envelope: the pre-flight margin is negative)
    t = r63.summary
    assert t["status"] == "finished" and t["preflight_feasible"] is False and t["preflight_margin_min"] < 0
    assert t["steps_total"] == 5 and t["flight_time_s"] > 20
    assert _mcap_status(r63.mcap_path)["status"] == "finished"
    # the MCAP is in fly's layout: replay reads it
    from tiltsil.logs.replay import replay

    rp = replay(r61.mcap_path, plots=False)
    assert rp["status"] == "finished" and rp["summary"]["verdict"] == "tracked"


def test_connect_timeout_is_a_clear_error(tmp_path):
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    p = subprocess.run([sys.executable, "-m", "tiltsil", "mission", "run", "pil_beta61", "--connect", f"udpin://127.0.0.1:{port}",
                        "--connect-timeout", "2", "--json", "--out", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and p.stdout == ""
    assert f"no autopilot answered on udpin://127.0.0.1:{port} within 2 s" in p.stderr
    assert "Traceback" not in p.stderr


async def test_waypoints_via_mission_protocol_on_tiltsil_autopilot(tmp_path):
    """The client side of issue 9 §3 against tiltsil autopilot: the waypoints uploaded with
    MAVSDK's Mission plugin and flown in AUTO.MISSION by the autopilot's mission protocol."""
    # the mission protocol's flow on the true state (the mission's estimator reaches the built-in
    # autopilot); on the EKF this mission's held move read 0.52 m of altitude deviation (README, gaps)
    (tmp_path / "wp.toml").write_text(WAYPOINTS.replace('seed = 1\n', 'seed = 1\nestimator = "truth"\n'))
    m = load_mission(tmp_path / "wp.toml")
    assert m.estimator == "truth"
    r = await arun(m, speed_factor=SPEED, via="mission", out_dir=tmp_path / "run")
    s = r.summary
    assert s["via"] == "mission" and s["status"] == "finished" and s["verdict"] == "tracked", s["verdict_reasons"]
    assert s["steps_completed"] == 4 and s["backend"] == "tiltsil-autopilot"
    assert s["full_pose_source"] == "TS_FULL_POSE = 1"  # the autopilot's declared capability
    import numpy as np

    pos = r.data["pos"]
    for wp in ([3.0, 0.0, -3.0], [3.0, 3.0, -3.0]):  # it flew to both uploaded waypoints
        assert np.min(np.linalg.norm(pos - wp, axis=1)) < 0.5



def test_ctrl_c_lands_and_finishes_the_log(tmp_path):
    """SIGINT (what Ctrl-C sends) after take-off: Land is commanded, the helpers are stopped
    (the autopilot reports its status at exit), the MCAP is finished as interrupted, exit 130."""
    import signal
    import threading

    (tmp_path / "wp.toml").write_text(WAYPOINTS)
    p = subprocess.Popen([sys.executable, "-m", "tiltsil", "mission", "run", str(tmp_path / "wp.toml"), "--speed-factor", str(SPEED),
                          "--json", "--out", str(tmp_path / "run")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = threading.Event()
    lines = []

    def read():
        for line in iter(p.stderr.readline, ""):
            lines.append(line)
            if "steps[0] takeoff: done" in line:
                seen.set()
        seen.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    assert seen.wait(180) and any("takeoff: done" in x for x in lines), "".join(lines)
    p.send_signal(signal.SIGINT)
    out = p.stdout.read()  # (stderr is the reader's alone)
    assert p.wait(timeout=120) == 130
    reader.join(30)
    s = json.loads(out)
    assert s["status"] == "interrupted" and "interrupted" in s["failures"]
    assert any("interrupted: Land commanded" in x for x in lines), "".join(lines)
    assert s["helpers"]["autopilot_unanswered_steps"] == 0  # the autopilot exited cleanly (its status JSON)
    assert _mcap_status(s["mcap"])["status"] == "interrupted"
