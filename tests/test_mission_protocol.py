"""The MAVLink mission protocol and AUTO.MISSION of ``tiltsil autopilot``, against independent
truth: the real PX4 SITL answering the same ground-station probe, the real MAVSDK Mission plugin
flying an uploaded mission, and the protocol's own rules on sim time (pure state machine).

* ``test_probe_*``: ``tests/gcs_probe.py`` (a QGroundControl-style pymavlink client) against
  ``tiltsil autopilot`` and against PX4 SITL (``../shared/px4-sitl`` or ``TILTSIL_PX4``), each
  behind ``tiltsil bridge`` at PX4's fixed ports inside its own ``unshare -rn`` namespace.
* ``test_mavsdk_mission_*``: MAVSDK 4 (native) uploads take-off, two waypoints and land with
  its Mission plugin, starts the mission, and the flight is tracked on sim-time telemetry.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from tiltsil.autopilot.mission_protocol import RETRY_US, TIMEOUT_US, MissionLink, MissionStore, wrap_deg_px4
from _procs import free_port  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
PROBE = ROOT / "tests" / "gcs_probe.py"
SYS = 1
GCS = (255, 190)


# --------------------------------------------------------------------------- the state machine
def _msg(cls, *args):
    m = cls(*args)
    m._header = M.MAVLink_header(m.id, srcSystem=GCS[0], srcComponent=GCS[1])
    return m


def _item(seq, cmd, x, y, z, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mtype=0, p=(0.0, 0.0, 0.0, 0.0), cur=0):
    return _msg(M.MAVLink_mission_item_int_message, SYS, 1, seq, frame, cmd, cur, 1, *p, x, y, z, mtype)


def _upload(link, items, mtype=0, t0=1_000_000):
    out = link.handle(_msg(M.MAVLink_mission_count_message, SYS, 1, len(items), mtype), t0)
    got = []
    for k, it in enumerate(items):
        assert out[-1].get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and out[-1].seq == k
        got.append(out[-1])
        out = link.handle(it, t0 + 1000 * (k + 1))
    return got, out


def test_empty_lists_answer_count_zero():
    link = MissionLink(MissionStore(), SYS)
    for t in (0, 1, 2):
        out = link.handle(_msg(M.MAVLink_mission_request_list_message, SYS, 1, t), 1000)
        assert [(m.get_type(), m.count, m.mission_type) for m in out] == [("MISSION_COUNT", 0, t)]
        assert (out[0].target_system, out[0].target_component) == GCS
    # not for us (another system id, or the broadcast id 0 that PX4 does not take): no answer
    assert link.handle(_msg(M.MAVLink_mission_request_list_message, 7, 1, 0), 2000) == []
    assert link.handle(_msg(M.MAVLink_mission_request_list_message, 0, 1, 0), 2000) == []


def test_upload_download_roundtrip_and_px4_normalisation():
    store = MissionStore()
    link = MissionLink(store, SYS)
    items = [_item(0, 22, 473977420, 85455940, 5.0, p=(0, 0, 0, math.nan)),
             _item(1, 16, 473978320, 85455940, 5.0, p=(1.0, 0.5, 7.0, -90.0)),  # param3 dropped, yaw wrapped
             _item(2, 21, 473978320, 85456840, 0.0, p=(0, 0, 0, 45.0))]
    req, out = _upload(link, items)
    assert req[0].get_type() == "MISSION_REQUEST"  # before any *_INT message (PX4's _int_mode)
    assert [m.get_type() for m in req[1:]] == ["MISSION_REQUEST_INT"] * 2
    assert [(m.get_type(), m.type) for m in out] == [("MISSION_ACK", M.MAV_MISSION_ACCEPTED)]
    assert store.version == 1 and store.current_seq == -1  # no item marked current
    out = link.handle(_msg(M.MAVLink_mission_request_list_message, SYS, 1, 0), 10_000_000)
    assert out[0].count == 3
    down = []
    for k in range(3):
        down += link.handle(_msg(M.MAVLink_mission_request_int_message, SYS, 1, k, 0), 10_000_000 + k)
    assert link.handle(_msg(M.MAVLink_mission_ack_message, SYS, 1, 0, 0), 10_100_000) == []
    assert link.state == 0
    for a, b in zip(items, down):
        assert (a.command, a.frame, a.x, a.y, a.z, a.param1, a.param2) == (b.command, b.frame, b.x, b.y, b.z, b.param1, b.param2)
    assert math.isnan(down[0].param4) and down[1].param3 == 0.0
    # PX4's float32 degrees(wrap_2pi(radians(-90))): 270 within float32 rounding
    assert down[1].param4 == pytest.approx(270.0, abs=1e-4) and down[1].param4 == wrap_deg_px4(-90.0)
    assert np.float32(down[2].param4) == np.float32(np.float32(45.0) * np.float32(np.float32(math.pi) / np.float32(180))
                                                    * np.float32(np.float32(180) / np.float32(math.pi)))


def test_retry_after_250ms_and_timeout_after_5s_of_sim_time():
    store = MissionStore()
    link = MissionLink(store, SYS)
    t0 = 2_000_000
    out = link.handle(_msg(M.MAVLink_mission_count_message, SYS, 1, 2, 0), t0)
    assert out[0].seq == 0
    assert link.tick(t0 + RETRY_US) == []  # not yet (strictly more than 250 ms)
    r = link.tick(t0 + RETRY_US + 1)
    assert r[0].get_type() == "MISSION_REQUEST" and r[0].seq == 0  # asked again
    t, retries, texts = t0 + RETRY_US + 1, [t0 + RETRY_US + 1], []
    while link.state != 0 and t < t0 + 2 * TIMEOUT_US:  # 4 ms steps, as the lockstep calls tick
        t += 4000
        for m in link.tick(t):
            if m.get_type() == "STATUSTEXT":
                texts.append((t, m.text))
            else:
                retries.append(t)
    assert np.all(np.diff(retries) > RETRY_US) and np.all(np.diff(retries) <= RETRY_US + 4000)
    assert texts == [(texts[0][0], "Operation timeout\t")] and t0 + TIMEOUT_US < texts[0][0] <= t0 + TIMEOUT_US + 8000
    assert not store.transfer_in_progress
    assert store.count(0) == 0  # nothing stored


def test_busy_clear_all_set_current_and_bad_items():
    store = MissionStore()
    link = MissionLink(store, SYS)
    link.handle(_msg(M.MAVLink_mission_request_list_message, SYS, 1, 2), 1000)  # count 0, no ACK from us
    out = link.handle(_msg(M.MAVLink_mission_count_message, SYS, 1, 1, 0), 2000)
    assert [(m.get_type(), getattr(m, "type", None)) for m in out] == [("STATUSTEXT", None), ("MISSION_ACK", M.MAV_MISSION_ERROR)]
    assert out[0].text == "WPM: IGN MISSION_COUNT: Busy\t" and out[1].mission_type == 2  # as PX4 answers it
    link.handle(_msg(M.MAVLink_mission_ack_message, SYS, 1, 0, 2), 3000)
    _, out = _upload(link, [_item(0, 16, 1, 2, 3.0), _item(1, 16, 4, 5, 6.0)], t0=4000)
    assert out[0].type == M.MAV_MISSION_ACCEPTED
    assert link.handle(_msg(M.MAVLink_mission_set_current_message, SYS, 1, 1), 9000) == [] and store.current_seq == 1
    assert link.handle(_msg(M.MAVLink_mission_set_current_message, SYS, 1, 5), 9000)[0].text == "WPM: WP CURR CMD: Not in list\t"
    # an unsupported command, an unsupported frame, a fence vertex in a mission: refused, list kept
    for bad, res in ((_item(0, 31000, 1, 2, 3.0), M.MAV_MISSION_UNSUPPORTED),
                     (_item(0, 16, 1, 2, 3.0, frame=M.MAV_FRAME_BODY_FRD), M.MAV_MISSION_UNSUPPORTED_FRAME),
                     (_item(0, 5001, 1, 2, 3.0, p=(4, 0, 0, 0)), M.MAV_MISSION_ERROR)):
        _, out = _upload(link, [bad], t0=20_000)
        assert out[-1].get_type() == "MISSION_ACK" and out[-1].type == res
        assert store.count(0) == 2
    out = link.handle(_msg(M.MAVLink_mission_clear_all_message, SYS, 1, M.MAV_MISSION_TYPE_ALL), 30_000)
    assert (out[0].type, out[0].mission_type) == (M.MAV_MISSION_ACCEPTED, 255) and store.count(0) == 0
    # the tiltsil extension: LOCAL_NED items (x, y in m * 1e4), stored verbatim
    _, out = _upload(link, [_item(0, 16, 20000, -10000, -3.0, frame=M.MAV_FRAME_LOCAL_NED)], t0=40_000)
    assert out[0].type == M.MAV_MISSION_ACCEPTED and store.mission[0].x == 20000


def test_full_pose_parameter_is_read_only():
    from tiltsil.autopilot.params import MAV_PARAM_TYPE_INT32, ParamStore, float_bits_of_int
    from tiltsil.config import load_vehicle

    ps = ParamStore(load_vehicle("paper_pil"))
    p = ps.get_param("TS_FULL_POSE")
    assert p.type == MAV_PARAM_TYPE_INT32 and ps["TS_FULL_POSE"] == 1
    ps.set("TS_FULL_POSE", ps.from_wire(p, float_bits_of_int(0), MAV_PARAM_TYPE_INT32))
    assert ps["TS_FULL_POSE"] == 1 and ps.wire_value(p) == float_bits_of_int(1)


def test_auto_mission_flies_the_items_in_process():
    """AUTO.MISSION with the simulator and the paper's controller (no MAVLink): take-off, speed,
    two waypoints with a hold, land; the straight legs are tracked and it lands on the last point."""
    from tiltsil.autopilot.auto_mission import AutoMission
    from tiltsil.autopilot.controller import FullPoseController, PoseSetpoint
    from tiltsil.autopilot.mission_protocol import Item
    from tiltsil.autopilot.params import ParamStore
    from tiltsil.config import load_vehicle
    from tiltsil.vehicle_model.simulator import Simulator

    cfg = load_vehicle("paper_pil")
    store = MissionStore()
    L = M.MAV_FRAME_LOCAL_NED
    store.replace(0, [Item(L, 22, 1, 0, 0, 0, math.nan, 0, 0, -5.0), Item(2, 178, 1, 1, 2.0, -1, 0, 0, 0, 0.0),
                      Item(L, 16, 1, 1.0, 0.3, 0, math.nan, 80000, 0, -5.0),
                      Item(L, 16, 1, 1.0, 0.3, 0, math.nan, 80000, 60000, -5.0),
                      Item(L, 21, 1, 0, 0, 0, math.nan, 80000, 60000, 0.0)], 0)
    am = AutoMission(ParamStore(cfg), store)
    sim = Simulator(cfg, rng=np.random.default_rng(0))
    ctrl = FullPoseController(cfg)
    assert am.start(sim.state.time_us, sim.state)
    track, currents = [], []
    while sim.state.time_us < 90_000_000:
        s = sim.state
        r = am.step(s.time_us, s)
        if r is None:
            break
        currents.append(store.current_seq)
        out = ctrl.update(s.time_us, s, PoseSetpoint(r[0], r[2], r[1]))
        sim.command(out.motor_speed_rad_s, out.tilt_rad)
        sim.advance(4000)
        track.append((am.index, s.position_ned.copy()))
    assert am.landed and am.finished and am.reached == [0, 1, 2, 3, 4]
    assert sorted(set(currents)) == [0, 1, 2, 3, 4]  # each item current in turn (the DO item for one step)
    pos = np.array([p for _, p in track])
    for w in ((8.0, 0.0, -5.0), (8.0, 6.0, -5.0)):
        assert float(np.min(np.linalg.norm(pos - w, axis=1))) < 0.3
    leg = np.array([p for i, p in track if i == 3])  # from (8, 0) to (8, 6) at 5 m: on the line
    assert float(np.max(np.abs(leg[:, 0] - 8.0))) < 0.3 and float(np.max(np.abs(leg[:, 2] + 5.0))) < 0.3
    assert float(np.max(pos[:, 2])) <= 0.01 and float(np.linalg.norm(pos[-1][:2] - (8.0, 6.0))) < 0.2


# --------------------------------------------------------------------------- probes
def _can_unshare() -> bool:
    if shutil.which("unshare") is None:
        return False
    return subprocess.run(["unshare", "-rn", "true"], capture_output=True).returncode == 0


def _probe(autopilot: str, tmp: Path) -> dict:
    if not _can_unshare():
        pytest.skip("the probe runs PX4's fixed ports (4560, 14550) in a private network namespace: `unshare -rn` is not available")
    cmd = f"ip link set lo up && exec {sys.executable} {PROBE} --autopilot {autopilot} --work {tmp}"
    r = subprocess.run(["unshare", "-rn", "sh", "-c", cmd], capture_output=True, text=True, timeout=240, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout)
    assert "error" not in res, res
    return res


def _px4_dir():
    sys.path.insert(0, str(PROBE.parent))
    try:
        import gcs_probe
    finally:
        sys.path.pop(0)
    return gcs_probe.find_px4()


@pytest.fixture(scope="module")
def probe_tiltsil(tmp_path_factory):
    return _probe("tiltsil", tmp_path_factory.mktemp("probe_tiltsil"))


@pytest.fixture(scope="module")
def probe_px4(tmp_path_factory):
    if _px4_dir() is None:
        pytest.skip("no PX4 SITL build: set TILTSIL_PX4 or provide ../shared/px4-sitl (bin/px4, etc/)")
    return _probe("px4", tmp_path_factory.mktemp("probe_px4"))


def _answers(res: dict) -> dict:
    """The mission-protocol part of a probe result (what must be the same on both autopilots).
    ``mission_state`` is left out: PX4 reports UNKNOWN (0) for this test mission, whose RTL item
    its feasibility check refuses ("RTL: unsupported MAV_FRAME"); tiltsil reports NOT_STARTED."""
    keys = ("heartbeat", "empty", "upload_busy", "download_after_busy", "upload", "download", "bad_item",
            "after_bad_count", "clear_all", "after_clear", "set_interval_ack")
    out = {k: res[k] for k in keys}
    # the items are placed about each vehicle's own position (PX4's EKF vs tiltsil's estimate
    # differ by centimetres): compare lat/lon as offsets from what was sent
    out["download"] = {t: dict(d, items=[dict(it, x=it["x"] - s["x"], y=it["y"] - s["y"])
                                         for it, s in zip(d["items"], res["sent"][t])])
                       for t, d in res["download"].items()}
    out["set_current"] = {k: v for k, v in res["set_current"].items() if k != "mission_state"}
    return out


def test_probe_tiltsil_answers_the_mission_protocol(probe_tiltsil):
    r = probe_tiltsil
    assert all(v["count"] == 0 for v in r["empty"].values())
    for t in ("0", "1", "2"):
        assert r["upload"][t]["ack"]["type"] == M.MAV_MISSION_ACCEPTED
        assert r["download"][t]["count"] == len(r["sent"][t])
    # round trip: the mission comes back as sent (values chosen to survive PX4's normalisation)
    assert r["download"]["0"]["items"] == r["sent"]["0"]
    assert r["after_clear"] == {"0": 0, "1": 0, "2": 0} and r["clear_all"]["type"] == 0
    assert r["set_current"]["seq"] == 1 and r["set_current"]["total"] == len(r["sent"]["0"])
    for name in ("SERVO_OUTPUT_RAW", "ATTITUDE_TARGET", "POSITION_TARGET_LOCAL_NED", "VFR_HUD", "MISSION_CURRENT",
                 "HEARTBEAT", "GLOBAL_POSITION_INT"):
        assert r["streams"].get(name, 0) > 0, name
    # VFR_HUD at the 10 Hz the probe asked for with SET_MESSAGE_INTERVAL (sim time ~ wall time here)
    assert 0.5 * 10 * r["stream_s"] <= r["streams"]["VFR_HUD"] <= 1.5 * 10 * r["stream_s"]
    assert r["servo_output_raw_last"] == [900] * 16  # disarmed, as PX4 SITL
    assert "WPM: IGN MISSION_COUNT: Busy\t" in r["statustext"]


def test_probe_same_answers_as_px4_sitl(probe_tiltsil, probe_px4):
    assert _answers(probe_tiltsil) == _answers(probe_px4)
    # both stream what a ground station and the mission runner read
    for name in ("SERVO_OUTPUT_RAW", "ATTITUDE_TARGET", "POSITION_TARGET_LOCAL_NED", "VFR_HUD", "MISSION_CURRENT"):
        assert probe_px4["streams"].get(name, 0) > 0 and probe_tiltsil["streams"].get(name, 0) > 0, name
    assert probe_px4["servo_output_raw_last"] == probe_tiltsil["servo_output_raw_last"]


# --------------------------------------------------------------------------- MAVSDK Mission plugin


class _Stack:
    """``tiltsil bridge`` + ``tiltsil autopilot`` on free loopback ports (as tests/test_mavsdk_flight.py)."""

    def __init__(self, tmp: Path, speed: float = 3.0, extra_ap_args=()):
        self.sim_port, self.api_port = free_port(socket.SOCK_STREAM), free_port(socket.SOCK_DGRAM)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        py = [sys.executable, "-m", "tiltsil"]
        vehicle = str(ROOT / "configs" / "paper_pil.toml")
        self.bridge = subprocess.Popen(
            py + ["bridge", "--config", vehicle, "--link", f"tcp://127.0.0.1:{self.sim_port}", "--speed-factor", str(speed),
                  "--max-peers", "1", "--json", "--lockstep-timeout-ms", "10000"],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=open(tmp / "bridge.stderr", "wb"))
        self.autopilot = subprocess.Popen(
            py + ["autopilot", "--config", vehicle, "--speed-factor", str(speed), "--sim-port", str(self.sim_port),
                  "--instance", "5", "--mavsdk-port", str(self.api_port), "--mavsdk-local-port", str(free_port(socket.SOCK_DGRAM)),
                  "--qgc-port", "0", "--json", *extra_ap_args],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=open(tmp / "autopilot.stderr", "wb"))
        self.url = f"udpin://127.0.0.1:{self.api_port}"

    def stop(self) -> tuple[dict, dict]:
        import signal

        res = []
        if self.autopilot.poll() is None:
            self.autopilot.send_signal(signal.SIGTERM)
        for p in (self.autopilot, self.bridge):
            try:
                out, _ = p.communicate(timeout=20)
                res.append(json.loads(out) if out.strip() else {})
            except subprocess.TimeoutExpired:
                p.kill()
                p.communicate()
                res.append({})
        return res[0], res[1]


async def test_mavsdk_mission_plugin_flies_takeoff_two_waypoints_land(tmp_path):
    from mavsdk.asyncio.plugins.mission import MissionAsync
    from mavsdk.plugins.mission.mission import MissionItem, MissionPlan

    from tiltsil.config import load_vehicle
    from tiltsil.missions.mavsdk_link import MavsdkLink
    from tiltsil.vehicle_model.geodesy import home_from_config, ned_to_geodetic

    home = home_from_config(load_vehicle("paper_pil"))
    alt = 5.0
    wps = [np.array([8.0, 0.0, -alt]), np.array([8.0, 6.0, -alt])]
    VA = MissionItem.VehicleAction

    def item(ned, action=VA.NONE, loiter_s=1.0):
        lat, lon, _ = ned_to_geodetic(home, ned)
        return MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=-float(ned[2]), speed_m_s=2.0,
                           is_fly_through=False, gimbal_pitch_deg=math.nan, gimbal_yaw_deg=math.nan,
                           camera_action=MissionItem.CameraAction.NONE, loiter_time_s=loiter_s,
                           camera_photo_interval_s=math.nan, acceptance_radius_m=0.3, yaw_deg=math.nan,
                           camera_photo_distance_m=math.nan, vehicle_action=action)

    plan = MissionPlan([item(np.array([0.0, 0.0, -alt]), VA.TAKEOFF, math.nan), item(wps[0]), item(wps[1]),
                        item(wps[1], VA.LAND)])  # MAVSDK: a waypoint at the item's altitude, then NAV_LAND
    # the mission protocol flown on the true state: on the EKF the local NED origin is its first GPS
    # fix, whose noise shifts every waypoint by decimetres (the EKF in the loop: tests/test_ekf_loop.py)
    stack = _Stack(tmp_path, extra_ap_args=("--param", "COM_OF_LOSS_T=30", "--estimator", "truth"))
    samples = []
    try:
        link = MavsdkLink(stack.url)
        await link.connect(timeout_s=30)
        try:
            mission = MissionAsync(link.system)
            await link.wait_ready()
            await mission.upload_mission(plan)
            down = await mission.download_mission()  # MAVSDK reads back what the autopilot stored
            assert len(down.mission_items) == 4
            for a, b in zip(plan.mission_items, down.mission_items):
                assert a.latitude_deg == pytest.approx(b.latitude_deg, abs=1e-7)
                assert a.relative_altitude_m == pytest.approx(b.relative_altitude_m, abs=1e-4)
                assert a.vehicle_action == b.vehicle_action
            await link.action.arm()
            await link.wait_until(lambda s: s.armed, sim_timeout_s=5)
            await mission.start_mission()
            tel = await link.wait_until(lambda s: s.flight_mode == "MISSION", sim_timeout_s=5)
            t0 = tel.time_us
            while True:  # the flight, sample by sample, until the autopilot disarms after landing
                tel = await link.next_sample()
                samples.append(tel)
                if not tel.armed:
                    break
                assert tel.time_us - t0 < 90_000_000, "mission not finished within 90 s of sim time"
            finished = await mission.is_mission_finished()
        finally:
            await link.close()
    finally:
        ap, br = stack.stop()
    assert finished, json.dumps(ap.get("mission"))
    assert br.get("timeouts") == 0 and ap.get("unanswered_steps") == 0
    pos = np.array([s.position_ned for s in samples])
    # each waypoint reached within its acceptance radius (+ the estimate's cm quantisation)
    for w in wps:
        assert float(np.min(np.linalg.norm(pos - w, axis=1))) < 0.32
    # the take-off climbs over the start point; the legs between the waypoints stay on the line
    at_alt = int(np.argmax(pos[:, 2] < -alt + 0.3))
    assert at_alt > 0 and float(np.max(np.linalg.norm(pos[:at_alt, :2], axis=1))) < 0.1
    first_leg = int(np.argmin(np.linalg.norm(pos - wps[0], axis=1)))  # closest to each waypoint
    second = first_leg + int(np.argmin(np.linalg.norm(pos[first_leg:] - wps[1], axis=1)))
    d = (wps[1] - wps[0]) / np.linalg.norm(wps[1] - wps[0])
    rel = pos[first_leg:second] - wps[0]
    cross = np.linalg.norm(rel - np.outer(rel @ d, d), axis=1)
    assert float(np.max(cross)) < 0.3
    # landed at the last waypoint, on the ground
    assert float(np.linalg.norm(pos[-1][:2] - wps[1][:2])) < 0.3 and pos[-1][2] > -0.1
    events = [e["event"] for e in ap["events"]]
    assert "mode MISSION" in events and any(e.startswith("disarmed") for e in events)


def test_hostile_mission_messages_never_raise():
    """Random MISSION_* messages (NaN/inf/huge values, unknown types and frames): always a list of
    messages back, never an exception, and the store stays consistent."""
    rng = np.random.default_rng(11)
    store = MissionStore()
    link = MissionLink(store, SYS)
    vals = [math.nan, math.inf, -math.inf, 1e30, -1e30, 0.0, 3.0, -90.0, 5001.0]
    t = 0
    for _ in range(3000):
        t += int(rng.integers(1, 400_000))
        k = int(rng.integers(0, 7))
        mtype = int(rng.choice([0, 1, 2, 7, 255]))
        if k == 0:
            m = _msg(M.MAVLink_mission_count_message, SYS, 1, int(rng.integers(0, 5)), mtype)
        elif k == 1:
            cmd = int(rng.choice([16, 17, 19, 20, 21, 22, 93, 177, 178, 80, 5001, 5003, 5100, 31000]))
            fr = int(rng.choice([0, 1, 2, 3, 5, 6, 12]))
            p = [float(rng.choice(vals)) for _ in range(4)]
            if rng.random() < 0.5:
                m = _msg(M.MAVLink_mission_item_int_message, SYS, 1, link.seq, fr, cmd, 0, 1, *p,
                         int(rng.integers(-2**31, 2**31)), int(rng.integers(-2**31, 2**31)), float(rng.choice(vals)), mtype)
            else:
                m = _msg(M.MAVLink_mission_item_message, SYS, 1, link.seq, fr, cmd, 0, 1, *p,
                         float(rng.choice(vals)), float(rng.choice(vals)), float(rng.choice(vals)), mtype)
        elif k == 2:
            m = _msg(M.MAVLink_mission_request_list_message, SYS, 1, mtype)
        elif k == 3:
            m = _msg(M.MAVLink_mission_request_int_message, SYS, 1, int(rng.integers(0, 6)), mtype)
        elif k == 4:
            m = _msg(M.MAVLink_mission_ack_message, SYS, 1, int(rng.integers(0, 16)), mtype)
        elif k == 5:
            m = _msg(M.MAVLink_mission_clear_all_message, SYS, 1, mtype)
        else:
            m = _msg(M.MAVLink_mission_set_current_message, SYS, 1, int(rng.integers(0, 6)))
        out = link.handle(m, t) + link.tick(t)
        for o in out:
            o.pack(M.MAVLink(None, srcSystem=SYS, srcComponent=1))  # every answer is a valid frame
        assert all(store.count(x) <= 5 for x in (0, 1, 2))


def test_mission_mode_and_mission_start_through_the_gcs_face():
    """DO_SET_MODE AUTO.MISSION / MAV_CMD_MISSION_START: DENIED without a mission, ACCEPTED with
    one (MISSION_START param1 sets the first item); the HEARTBEAT then shows AUTO.MISSION."""
    from tiltsil.autopilot.auto_mission import AutoMission
    from tiltsil.autopilot.commander import MAIN_AUTO, SUB_MISSION, Commander, custom_mode
    from tiltsil.autopilot.estimate import Estimator
    from tiltsil.autopilot.gcs_link import GcsLink
    from tiltsil.autopilot.params import ParamStore
    from tiltsil.config import load_vehicle

    params = ParamStore(load_vehicle("paper_pil"))
    cmd, est = Commander(params), Estimator()
    g = GcsLink(cmd, est, params, sysid=SYS, endpoints=[])
    cmd.auto = AutoMission(params, g.missions)
    sent = []
    g.send = lambda msg, only=None: sent.append(msg)

    def command(c, *p):
        sent.clear()
        g.handle(_msg(M.MAVLink_command_long_message, SYS, 1, c, 0, *(list(p) + [0.0] * 7)[:7]), None)
        return [m.result for m in sent if m.get_type() == "COMMAND_ACK"][0]

    assert command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MAIN_AUTO, SUB_MISSION) == M.MAV_RESULT_DENIED
    assert command(M.MAV_CMD_MISSION_START, 0, 0) == M.MAV_RESULT_DENIED
    _upload(MissionLink(g.missions, SYS), [_item(i, 16, 473977420 + 100 * i, 85455940, 3.0) for i in range(3)])
    assert g.missions.count(0) == 3
    # PX4's feasibility check needs home (a position lock): stored, but not startable yet
    cmd.origin_fn = cmd.auto.origin_fn = lambda: (47.397742, 8.545594, 488.0)
    assert command(M.MAV_CMD_MISSION_START, 2, 0) == M.MAV_RESULT_ACCEPTED
    assert (cmd.main, cmd.sub) == (MAIN_AUTO, SUB_MISSION) and g.missions.current_seq == 2
    hb = [m for m in sent if m.get_type() == "HEARTBEAT"]
    assert cmd.custom_mode == custom_mode(MAIN_AUTO, SUB_MISSION) and (not hb or hb[-1].custom_mode == cmd.custom_mode)
    assert command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MAIN_AUTO, SUB_MISSION) == M.MAV_RESULT_ACCEPTED
