"""The issue-16 mission reproducers against the real processes (``tiltsil bridge`` physics and
``tiltsil autopilot``, loopback, free ports): a MISSION_CLEAR_ALL while leg 1 of AUTO.MISSION is
flown, and the two missions that used to be ACCEPTED and flown (a waypoint at 1e38 m, latitude
2^31 - 1). Asserted on what a ground station sees: sim time keeps advancing (telemetry flows),
PX4's texts and codes, Hold as the real PX4, then RTL on command back to the ground at home; and
in the JSON stats every step answered and no stage of the tick failed."""

from __future__ import annotations

import json
import math

import pytest
from _procs import Proc, free_port
from pymavlink.dialects.v20 import common as M
from test_faces_fuzz import Gcs, _heartbeat_mode

LAT0, LON0 = 473977420, 85455940  # paper_pil's home, degE7


@pytest.fixture(scope="module")
def stack():
    bport = free_port()
    bridge = Proc(["bridge", "--config", "paper_pil", "--link", f"tcp://127.0.0.1:{bport}", "--speed-factor", "0",
                   "--lockstep-timeout-ms", "2000", "--json"])
    gcs = Gcs()
    ap = Proc(["autopilot", "--config", "paper_pil", "--sim-port", str(bport), "--mavsdk-local-port", str(gcs.ap_port),
               "--mavsdk-port", str(gcs.port), "--qgc-port", "0", "--param", "RTL_RETURN_ALT=6", "--param",
               "RTL_DESCEND_ALT=3", "--param", "MPC_LAND_SPEED=1.5", "--json"])
    try:
        bridge.wait_line("lockstep engaged", 180)
        gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and m.system_status == M.MAV_STATE_STANDBY, 60, "STANDBY")
        yield bridge, ap, gcs
    finally:
        ap.stop()
        bridge.stop()
        gcs.close()


def _upload(gcs: Gcs, items: list) -> int:
    """MISSION_COUNT + items on request; the final MISSION_ACK type."""
    mav = gcs.mav
    gcs.send(mav.mission_count_encode(1, 1, len(items), 0))
    while True:
        m = gcs.wait(lambda m: m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"), 10, "request/ACK")
        if m.get_type() == "MISSION_ACK":
            return m.type
        gcs.send(items[m.seq])


def _item(seq, lat, lon, alt, cmd=M.MAV_CMD_NAV_WAYPOINT):
    return M.MAVLink_mission_item_int_message(1, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, cmd, 0, 1, 0, 0, 0,
                                              math.nan, lat, lon, alt, 0)


def _said(gcs: Gcs, text: str, timeout: float = 20.0) -> None:
    """A STATUSTEXT containing ``text`` arrived (Gcs records every one it reads)."""
    import time

    end = time.monotonic() + timeout
    while not any(text in str(t) for t in gcs.statustexts):
        assert time.monotonic() < end, f"no STATUSTEXT {text!r} within {timeout} s: {gcs.statustexts[-10:]}"
        gcs.recv(0.2)


def _sim_s(gcs: Gcs) -> float:
    return gcs.wait(lambda m: m.get_type() == "ATTITUDE_QUATERNION", 10).time_boot_ms * 1e-3


def test_bad_coordinates_refused_at_upload(stack):
    _, ap, gcs = stack
    assert _upload(gcs, [_item(0, LAT0, LON0, 1e38)]) == M.MAV_MISSION_INVALID_PARAM7
    assert _upload(gcs, [_item(0, 2 ** 31 - 1, LON0, 5.0)]) == M.MAV_MISSION_INVALID_PARAM5_X
    assert _upload(gcs, [_item(0, LAT0, 2 ** 31 - 1, 5.0)]) == M.MAV_MISSION_INVALID_PARAM6_Y
    # 1,380 m: a valid number, stored, but above GF_MAX_VER_DIST 500: no mission to start
    assert _upload(gcs, [_item(0, LAT0 + 100, LON0, 1380.0)]) == M.MAV_MISSION_ACCEPTED
    assert gcs.command(M.MAV_CMD_MISSION_START, 0, 0) == M.MAV_RESULT_DENIED
    _said(gcs, "Mission start denied! No valid mission")
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_ACCEPTED
    assert ap.alive(), ap.stderr


def test_clear_all_during_leg_1_keeps_time_flowing_and_returns_home(stack):
    bridge, ap, gcs = stack
    items = [_item(0, LAT0, LON0, 5.0, cmd=M.MAV_CMD_NAV_TAKEOFF), _item(1, LAT0 + 900, LON0, 5.0),  # ~10 m north
             _item(2, LAT0 + 900, LON0 + 1300, 5.0)]
    assert _upload(gcs, items) == M.MAV_MISSION_ACCEPTED
    assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert gcs.command(M.MAV_CMD_MISSION_START, 0, 0) == M.MAV_RESULT_ACCEPTED
    gcs.wait(lambda m: m.get_type() == "MISSION_CURRENT" and m.seq == 1, 120, "leg 1")
    gcs.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.x > 2.0, 60, "on leg 1")
    gcs.send(gcs.mav.mission_clear_all_encode(1, 1, 0))
    t0 = _sim_s(gcs)
    _said(gcs, "No valid mission available, loitering")
    gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and _heartbeat_mode(m) == (4, 3), 20, "Hold, as real PX4")
    gcs.wait(lambda m: m.get_type() == "ATTITUDE_QUATERNION" and m.time_boot_ms * 1e-3 > t0 + 1.0, 30,
             "sim time moving on")  # it froze before
    assert gcs.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_ACCEPTED  # the GCS brings it home
    gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and _heartbeat_mode(m) == (4, 5), 20, "RTL")
    gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, 240, "landed, disarmed")
    lp = gcs.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED", 10)
    assert math.hypot(lp.x, lp.y) < 1.0 and abs(lp.z) < 0.3, (lp.x, lp.y, lp.z)
    code, out = ap.stop()
    st = json.loads(out)
    assert st["unanswered_steps"] == 0 and st["stage_failures"] == {}, st
    assert json.loads(bridge.stop()[1])["timeouts"] == 0
