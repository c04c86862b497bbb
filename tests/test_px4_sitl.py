"""Against real PX4 SITL (``../shared/px4-sitl``, ``$TILTSIL_PX4``): ``tiltsil sitl`` and
``tiltsil mission run`` with the real MAVSDK.

* two ``tiltsil sitl`` instances at once (4560/4561, 14540/14541): both fly a waypoint mission
  (take-off, two waypoints, land) and track; Ctrl-C stops both and keeps console and ULogs;
* a mission with attitude steps is refused before arming with the stock-PX4 reason;
* the same waypoints uploaded with MAVSDK's Mission plugin, flown in AUTO.MISSION;
* PX4 killed mid-flight: link lost reported, MCAP finished, exit 1.

PX4 uses fixed ports (4560+i, 14540+i, 14550): run these in a private network namespace,
``unshare -rn bash -c 'ip link set lo up; pytest tests/test_px4_sitl.py'``. Waits are on
printed lines / telemetry with timeouts; PX4 runs at ``PX4_SIM_SPEED_FACTOR`` = SPEED.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from _lines import Lines

from tiltsil.bridge.px4_sitl import Px4Sitl, find_build
from tiltsil.config import load_vehicle
from tiltsil.missions.capabilities import MissionRefused
from tiltsil.missions.mavlink_runner import arun
from tiltsil.missions.schema import load_mission

ROOT = Path(__file__).resolve().parents[1]
BUILD = find_build(os.environ.get("TILTSIL_PX4"), search=(ROOT.parent / "shared" / "px4-sitl",))
pytestmark = pytest.mark.skipif(BUILD is None, reason="no PX4 SITL build: set TILTSIL_PX4 or provide ../shared/px4-sitl")
SPEED = 4.0

WAYPOINTS = (ROOT / "tests" / "missions" / "waypoints_land.toml").read_text()

ATTITUDE = WAYPOINTS.replace('name = "waypoints_land"', 'name = "attitude"') + """
[[steps]]
kind = "attitude_step"
roll_deg = 20.0
"""


def _ports_free(instances) -> bool:
    for i in instances:
        for kind, port in ((socket.SOCK_STREAM, 4560 + i), (socket.SOCK_DGRAM, 14540 + i), (socket.SOCK_DGRAM, 14580 + i),
                           (socket.SOCK_DGRAM, 18570 + i)):
            s = socket.socket(socket.AF_INET, kind)
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                return False
            finally:
                s.close()
    return True


@pytest.fixture
def ports01():
    if not _ports_free((0, 1)):
        pytest.skip("PX4's fixed ports (4560/4561, 14540/14541) are taken: run in a private network namespace (unshare -rn)")


def _mission(tmp_path, text, name="m.toml"):
    p = tmp_path / name
    p.write_text(text)
    return load_mission(p)


def _mcap_status(path) -> dict:
    from mcap.reader import make_reader

    st = None
    with open(path, "rb") as f:
        for _, _, msg in make_reader(f).iter_messages(topics=["/mission/status"]):
            st = json.loads(msg.data)
    return st


async def test_two_sitl_instances_fly_side_by_side(tmp_path, ports01):
    # (half speed: two PX4s, two bridges and two MAVSDK clients share the 2 cores; at SPEED
    # PX4 was seen to report "GPS Horizontal Pos Drift too high" and auto-disarm under load)
    procs, logs = [], []
    for i in (0, 1):
        p = subprocess.Popen([sys.executable, "-m", "tiltsil", "sitl", "--px4", str(BUILD.root), "--config", "paper_pil",
                              "-i", str(i), "--speed-factor", f"{SPEED / 2:g}", "--out", str(tmp_path / f"sitl{i}"), "--json"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        procs.append(p)
        logs.append(Lines(p.stderr))
    try:
        for i, lg in enumerate(logs):
            assert lg.wait_for(f"MAVSDK     udpin://0.0.0.0:{14540 + i}"), "".join(x for x in lg.lines if x)
        m = _mission(tmp_path, WAYPOINTS)
        r0, r1 = await asyncio.gather(arun(m, connect="udpin://0.0.0.0:14540", out_dir=tmp_path / "f0"),
                                      arun(m, connect="udpin://0.0.0.0:14541", out_dir=tmp_path / "f1"))
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        outs = [p.stdout.read() for p in procs]  # (stderr is the Lines reader's alone)
        for p in procs:
            p.wait(timeout=60)
    for r in (r0, r1):
        s = r.summary
        assert s["backend"] == "px4-sitl" and not s["full_pose"] and "PX4 v1.15" in s["autopilot_version"]
        assert s["status"] == "finished" and s["verdict"] == "tracked", (s["verdict_reasons"], s["statustexts"])
        # PX4's own take-off transient peaks at 0.86-0.99 of F_max here and, with two PX4s
        # sharing two cores, can touch 1.0 for a sample: a rotor may reach its limit, briefly
        assert s["steps_completed"] == 4 and s["max_thrust_ratio"] <= 1.0 and s["saturated_s"] < 0.5, (s["max_thrust_ratio"], s["saturated_s"])
    for i, (p, out) in enumerate(zip(procs, outs)):
        assert p.returncode == 130
        st = json.loads(out)
        assert st["endpoints"]["api_udp_port"] == 14540 + i and st["endpoints"]["simulator"] == f"tcp://127.0.0.1:{4560 + i}"
        assert st["px4_exit"] == 0 and st["bridge"]["timeouts"] == 0 and st["bridge"]["peers"] == 1
        assert st["ulogs"] and all(Path(u).stat().st_size > 0 for u in st["ulogs"])
        assert "PX4 Exiting" in Path(st["console"]).read_text()
        assert "Armed by external command" in Path(st["console"]).read_text()


async def test_attitude_steps_refused_by_stock_px4(tmp_path, ports01):
    m = _mission(tmp_path, ATTITUDE)
    with pytest.raises(MissionRefused) as e:
        await arun(m, px4=str(BUILD.root), speed_factor=SPEED, out_dir=tmp_path)
    msg = str(e.value)
    assert "steps[4] (attitude_step)" in msg and "PX4 v1.15" in msg and "no TS_FULL_POSE parameter" in msg
    assert "yaw only" in msg
    console = (tmp_path / "sitl" / "px4-console.log").read_text()
    assert "Armed by external command" not in console  # refused before arming


async def test_waypoints_via_mission_protocol_on_px4(tmp_path, ports01):
    m = _mission(tmp_path, WAYPOINTS)
    r = await arun(m, px4=str(BUILD.root), speed_factor=SPEED, via="mission", out_dir=tmp_path)
    s = r.summary
    assert s["via"] == "mission" and s["status"] == "finished"
    assert s["verdict"] == "tracked", s["verdict_reasons"]
    assert s["steps_completed"] == 4
    # the vehicle went to both waypoints (PX4 flew the uploaded items)
    import numpy as np

    pos = r.data["pos"]
    for wp in ([3.0, 0.0, -3.0], [3.0, 3.0, -3.0]):
        assert np.min(np.linalg.norm(pos - wp, axis=1)) < 0.5
    console = (tmp_path / "sitl" / "px4-console.log").read_text()
    assert "Armed by external command" in console


def test_px4_killed_mid_flight(tmp_path, ports01):
    (tmp_path / "wp.toml").write_text(WAYPOINTS)
    sitl = Px4Sitl(BUILD, load_vehicle("paper_pil"), instance=0, speed_factor=SPEED, out_dir=tmp_path / "sitl").start()
    try:
        p = subprocess.Popen([sys.executable, "-m", "tiltsil", "mission", "run", str(tmp_path / "wp.toml"), "--connect",
                              "udpin://0.0.0.0:14540", "--link-timeout", "3", "--json", "--out", str(tmp_path / "run")],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        lines = Lines(p.stderr)
        assert lines.wait_for("steps[0] takeoff: done"), "".join(x for x in lines.lines if x)
        sitl.kill_px4()
        out = p.stdout.read()  # (stderr is the Lines reader's alone)
        p.wait(timeout=90)
        lines.join(30)
    finally:
        sitl.stop()
    assert p.returncode == 1
    s = json.loads(out)
    assert s["status"] == "link_lost" and s["verdict"] == "not_tracked"
    assert any("link lost" in f for f in s["failures"])
    assert lines.wait_for("link lost")
    assert _mcap_status(s["mcap"])["status"] == "link_lost"  # the MCAP was finished


async def test_px4_refusing_to_arm_shows_its_reasons(tmp_path, ports01):
    """PX4 with arm authorisation required (COM_ARM_AUTH_REQ 1, no authoriser on the link)
    never becomes armable: the run is refused before arming, quoting PX4's STATUSTEXTs."""
    m = _mission(tmp_path, WAYPOINTS)
    with Px4Sitl(BUILD, load_vehicle("paper_pil"), instance=0, speed_factor=SPEED, out_dir=tmp_path / "sitl",
                 params={"COM_ARM_AUTH_REQ": 1}):
        with pytest.raises(MissionRefused) as e:
            await arun(m, connect="udpin://0.0.0.0:14540", out_dir=tmp_path / "run", ready_timeout_s=15.0)
    msg = str(e.value)
    assert "not ready to arm" in msg and "Arm auth: No response" in msg, msg
    console = (tmp_path / "sitl" / "px4-console.log").read_text()
    assert "Armed by external command" not in console


async def test_user_config_airframe_is_what_px4_runs(tmp_path, ports01):
    """A vehicle config that is not shipped gets a generated airframe (free autostart id) in the
    private copy, and PX4 runs it: its parameters, read back over MAVLink, are the generated ones."""
    from mavsdk.asyncio.plugins.param import ParamAsync

    from tiltsil.bridge.airframe import geometry_params
    from tiltsil.missions.mavsdk_link import MavsdkLink

    src = (ROOT / "configs" / "paper_pil.toml").read_text()
    p = tmp_path / "heavy_quad.toml"
    p.write_text(src.replace('name = "paper_pil"', 'name = "heavy_quad"').replace("mass_kg = 2.1 ", "mass_kg = 2.3 "))
    cfg = load_vehicle(p)
    want = geometry_params(cfg)
    with Px4Sitl(BUILD, cfg, instance=0, speed_factor=SPEED, out_dir=tmp_path / "sitl") as s:
        assert s.airframe.name.endswith("_tiltsil_heavy_quad") and s.autostart >= 22190
        link = MavsdkLink("udpin://0.0.0.0:14540")
        await link.connect(timeout_s=60)
        try:
            par = ParamAsync(link.system)
            assert await par.get_param_int("SYS_AUTOSTART") == s.autostart
            assert await par.get_param_float("MPC_THR_HOVER") == pytest.approx(want["MPC_THR_HOVER"], abs=1e-6)
            assert await par.get_param_float("CA_ROTOR0_CT") == pytest.approx(want["CA_ROTOR0_CT"], abs=1e-4)
        finally:
            await link.close()
