"""PX4's mission semantics in the autopilot (issue 16 §2), on the in-process rig
(tests/_ap_harness.py): upload format and coordinate checks, feasibility after upload, a
mission cleared or replaced while AUTO.MISSION flies, MISSION_SET_CURRENT, the geofence
(polygons, circles, GF_MAX_*, GF_ACTION, no arming when breached) and RTL (rally points, the
cone). Every case asserts that every HIL_SENSOR was answered and no stage of the tick failed.
The expected texts and codes are PX4 v1.15's (../shared/reference/px4-flight-stack.md §4-5;
docs/autopilot.md has them beside real PX4's answers)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _ap_harness import SYS, Harness, lat_lon_e7, wp
from pymavlink.dialects.v20 import common as M

from tiltsil.autopilot import rtl as rtl_mod
from tiltsil.autopilot.commander import MAIN_AUTO, SUB_MISSION

ACCEPTED = M.MAV_MISSION_ACCEPTED


def _healthy(h: Harness) -> None:
    assert h.unanswered() == 0
    assert h.ap.stats.stage_failures == {}, h.ap.stats.errors


def _fly_mission(h: Harness, items) -> None:
    assert h.upload(items) == ACCEPTED
    h.step(5)
    assert h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert h.command(M.MAV_CMD_MISSION_START, 0, 0) == M.MAV_RESULT_ACCEPTED


def _three_wps():
    return [wp(0, 0, 0, 10, cmd=M.MAV_CMD_NAV_TAKEOFF), wp(1, 60, 0, 10), wp(2, 60, 60, 10), wp(3, 0, 60, 10)]


# ---------------------------------------------------------------------------- the reproducers
def test_clear_all_mid_mission_loiters_where_it_is():
    """Reproducer: MISSION_CLEAR_ALL while leg 1 is flown raised IndexError in AutoMission.step
    on every HIL_SENSOR and froze sim time. Now as the real PX4 SITL: "No valid mission
    available, loitering" and Hold where the vehicle is (then a Land is the GCS's call)."""
    h = Harness()
    _fly_mission(h, _three_wps())
    h.run_until(lambda: h.ap.gcs.missions.current_seq == 2, 60, "on leg 2")
    out = h.send(M.MAVLink_mission_clear_all_message(SYS, 1, 0))
    assert [m.type for m in out if m.get_type() == "MISSION_ACK"] == [ACCEPTED]
    h.step(2)
    assert h.said("No valid mission available, loitering")
    assert h.mode == "HOLD"
    here = h.pos.copy()
    h.step(500)  # 2 s of sim time: it holds there
    assert np.linalg.norm(h.pos - here) < 0.5 and h.ap.commander.armed
    assert h.command(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
    h.run_until(lambda: not h.ap.commander.armed, 120, "landed and disarmed")
    _healthy(h)


def test_one_item_reupload_mid_leg_continues_from_the_clamped_index():
    """Reproducer: a 1-item re-upload while leg 1 is flown (IndexError before). PX4: the old
    index clamped to the new count (0 here), flown from where the vehicle is."""
    h = Harness()
    _fly_mission(h, _three_wps())
    h.run_until(lambda: h.ap.gcs.missions.current_seq == 2, 60, "on leg 2")
    assert h.upload([wp(0, -30, -30, 15)]) == ACCEPTED
    h.step(2)
    assert h.mode == "MISSION" and h.ap.commander.auto.index == 0
    h.run_until(lambda: np.linalg.norm(h.pos - np.array([-30, -30, -15])) < 0.3, 60, "at the new item")
    h.run_until(lambda: h.mode == "HOLD", 10, "the mission finished")
    assert h.said("Mission finished, loitering")  # and Hold, as the real PX4 SITL
    _healthy(h)


def test_reupload_with_a_flagged_current_item_continues_there():
    h = Harness()
    _fly_mission(h, _three_wps())
    h.run_until(lambda: h.ap.gcs.missions.current_seq == 1, 60, "on leg 1")
    assert h.upload([wp(0, 10, 0, 10), wp(1, 20, 0, 10), wp(2, 0, 40, 12, current=1)]) == ACCEPTED
    h.step(2)
    assert h.ap.commander.auto.index == 2 and h.ap.gcs.missions.current_seq == 2
    h.run_until(lambda: np.linalg.norm(h.pos - np.array([0, 40, -12])) < 0.3, 60, "at the flagged item")
    _healthy(h)


def test_replacement_that_is_not_feasible_is_no_valid_mission():
    h = Harness()
    _fly_mission(h, _three_wps())
    h.run_until(lambda: h.ap.gcs.missions.current_seq == 1, 60, "on leg 1")
    assert h.upload([wp(0, 10, 0, 800)]) == ACCEPTED  # above GF_MAX_VER_DIST 500: stored, infeasible
    h.step(2)
    assert h.said("Geofence violation for waypoint 1") and h.said("No valid mission available, loitering")
    assert h.mode == "HOLD"
    _healthy(h)


@pytest.mark.parametrize("field, value, code", [
    ("z", 1e38, M.MAV_MISSION_INVALID_PARAM7),  # reproducer: flown to 1,380 m before
    ("z", math.inf, M.MAV_MISSION_INVALID_PARAM7),
    ("z", math.nan, M.MAV_MISSION_INVALID_PARAM7),
    ("x", 2 ** 31 - 1, M.MAV_MISSION_INVALID_PARAM5_X),  # reproducer: lat 214.7 deg, flown into the ground
    ("x", -(2 ** 31), M.MAV_MISSION_INVALID_PARAM5_X),
    ("y", 2 ** 31 - 1, M.MAV_MISSION_INVALID_PARAM6_Y),
])
def test_upload_refuses_non_finite_or_out_of_range_coordinates(field, value, code):
    """Beyond PX4 (it stores lat 214 deg): refused with MAVLink's own code; the old list stays."""
    h = Harness()
    assert h.upload([wp(0, 5, 5, 5)]) == ACCEPTED
    bad = wp(1, 0, 0, 5)
    setattr(bad, field, value)
    assert h.upload([wp(0, 1, 1, 5), bad]) == code
    assert h.ap.gcs.missions.count(0) == 1 and h.ap.gcs.missions.mission[0].z == 5.0
    assert any("IGN MISSION_ITEM: Invalid item" in t for t in h.texts())


@pytest.mark.parametrize("lat, lon, code", [(math.nan, 8.5, M.MAV_MISSION_INVALID_PARAM5_X), (91.0, 8.5, M.MAV_MISSION_INVALID_PARAM5_X),
                                             (47.0, -181.0, M.MAV_MISSION_INVALID_PARAM6_Y), (47.0, math.inf, M.MAV_MISSION_INVALID_PARAM6_Y)])
def test_float_mission_item_coordinates_checked_too(lat, lon, code):
    h = Harness()
    h.send(M.MAVLink_mission_count_message(SYS, 1, 1, 0))
    out = h.send(M.MAVLink_mission_item_message(SYS, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, 16, 0, 1, 0, 0, 0, 0, lat, lon, 5.0, 0))
    assert [m.type for m in out if m.get_type() == "MISSION_ACK"] == [code]


def test_format_errors_keep_px4_codes():
    h = Harness()
    assert h.upload([wp(0, 0, 0, 5, cmd=31999)]) == M.MAV_MISSION_UNSUPPORTED
    assert h.upload([wp(0, 0, 0, 5, frame=M.MAV_FRAME_BODY_FRD)]) == M.MAV_MISSION_UNSUPPORTED_FRAME
    out = h.send(M.MAVLink_mission_count_message(SYS, 1, 5000, 0))
    assert [m.type for m in out if m.get_type() == "MISSION_ACK"] == [M.MAV_MISSION_NO_SPACE]
    out = h.send(M.MAVLink_mission_count_message(SYS, 1, 3, 7))
    assert [m.type for m in out if m.get_type() == "MISSION_ACK"] == [M.MAV_MISSION_INVALID]
    # a fence vertex inside a mission upload; wrong mission_type of an item
    assert h.upload([wp(0, 0, 0, 5, cmd=5001, p1=3)]) == M.MAV_MISSION_ERROR
    h.send(M.MAVLink_mission_count_message(SYS, 1, 2, 0))
    out = h.send(wp(0, 0, 0, 5, mtype=1))
    assert [m.type for m in out if m.get_type() == "MISSION_ACK"] == [M.MAV_MISSION_ERROR]
    # out of order: ignored, the request is repeated
    h.send(M.MAVLink_mission_count_message(SYS, 1, 2, 0))
    assert [m for m in h.send(wp(1, 0, 0, 5)) if m.get_type() == "MISSION_ACK"] == []
    _healthy(h)


# ---------------------------------------------------------------------------- feasibility
@pytest.mark.parametrize("params, items, text", [
    ({}, [wp(0, 10, 0, 1380)], "Geofence violation for waypoint 1"),
    ({}, [wp(0, 2000, 0, 10)], "Geofence violation for waypoint 1"),  # beyond GF_MAX_HOR_DIST: the fence first
    ({}, [wp(0, 950, 0, 10)], "First waypoint too far away: 950m, 900 max"),
    ({"MIS_TKO_LAND_REQ": 1}, [wp(0, 10, 0, 10)], "Mission rejected: Takeoff waypoint required."),
    ({"MIS_TKO_LAND_REQ": 2}, [wp(0, 10, 0, 10)], "Mission rejected: Landing waypoint/pattern required."),
    ({"MIS_TKO_LAND_REQ": 4}, [wp(0, 0, 0, 10, cmd=22), wp(1, 10, 0, 10)], "Mission rejected: Takeoff or Landing item missing."),
    ({}, [wp(0, 10, 0, 10), wp(1, 0, 0, 10, cmd=22)], "Mission rejected: takeoff not first waypoint item"),
    ({}, [wp(0, 0, 0, -5, cmd=22)], "Takeoff altitude below home altitude!"),
    ({}, [wp(0, 5, 0, 0, cmd=21)], "Mission rejected: starts with landing"),
    ({"GF_MAX_HOR_DIST": 100}, [wp(0, 10, 0, 10), wp(1, 150, 0, 10)], "Geofence violation for waypoint 2"),
])
def test_infeasible_mission_is_stored_but_start_is_denied(params, items, text):
    h = Harness(**params)
    assert h.upload(items) == ACCEPTED  # PX4: the ACK does not depend on feasibility
    assert h.ap.gcs.missions.count(0) == len(items)
    h.step(3)
    assert h.command(M.MAV_CMD_MISSION_START, 0, 0) == M.MAV_RESULT_DENIED
    h.step(1)
    assert h.said(text) and h.said("Mission start denied! No valid mission")
    assert h.command(M.MAV_CMD_DO_SET_MODE, 1, MAIN_AUTO, SUB_MISSION) == M.MAV_RESULT_DENIED
    assert h.mode == "HOLD"
    _healthy(h)


def test_no_home_no_mission():
    h = Harness()
    h.est.origin = None
    assert h.upload([wp(0, 10, 0, 10)]) == ACCEPTED
    assert h.command(M.MAV_CMD_MISSION_START, 0, 0) == M.MAV_RESULT_DENIED
    h.step(1)
    assert h.said("Not yet ready for mission, no position lock")


def test_set_current_out_of_range_is_not_in_list_and_in_range_jumps():
    h = Harness()
    _fly_mission(h, _three_wps())
    h.run_until(lambda: h.ap.gcs.missions.current_seq == 1, 60, "on leg 1")
    for seq in (4, 65535):
        out = h.send(M.MAVLink_mission_set_current_message(SYS, 1, seq))
        assert [m.text for m in out if m.get_type() == "STATUSTEXT"] == ["WPM: WP CURR CMD: Not in list\t"]
        assert h.ap.gcs.missions.current_seq == 1
    h.send(M.MAVLink_mission_set_current_message(SYS, 1, 3))
    h.step(1)
    assert h.ap.commander.auto.index == 3
    h.run_until(lambda: np.linalg.norm(h.pos - np.array([0, 60, -10])) < 0.3, 60, "at item 3")
    _healthy(h)


# ---------------------------------------------------------------------------- geofence
def _square(n0, e0, half, cmd=5001, mtype=1):
    pts = [(n0 - half, e0 - half), (n0 - half, e0 + half), (n0 + half, e0 + half), (n0 + half, e0 - half)]
    return [wp(k, n, e, 0, cmd=cmd, mtype=mtype, frame=M.MAV_FRAME_GLOBAL_INT, p1=4) for k, (n, e) in enumerate(pts)]


def _circle(seq, n, e, r, cmd=5003):
    return wp(seq, n, e, 0, cmd=cmd, mtype=1, frame=M.MAV_FRAME_GLOBAL_INT, p1=r)


def _hover_then_offboard_to(h: Harness, target):
    assert h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert h.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == M.MAV_RESULT_ACCEPTED
    h.run_until(lambda: h.mode == "HOLD", 30, "take-off complete")
    sp = M.MAVLink_set_position_target_local_ned_message(0, SYS, 1, M.MAV_FRAME_LOCAL_NED, 0x9F8, *target, 0, 0, 0, 0, 0, 0, 0, 0)
    h.send(sp)
    assert h.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == M.MAV_RESULT_ACCEPTED
    return sp


@pytest.mark.parametrize("action, mode", [(2, "HOLD"), (3, "RTL"), (5, "LAND"), (1, "OFFBOARD")])
def test_polygon_breach_triggers_gf_action(action, mode):
    h = Harness(GF_ACTION=action, COM_OF_LOSS_T=600, RTL_RETURN_ALT=5, RTL_DESCEND_ALT=3)
    assert h.upload(_square(0, 0, 40), mtype=1) == ACCEPTED
    sp = _hover_then_offboard_to(h, (80.0, 0.0, -2.5))
    h.run_until(lambda: h.ap.commander.fence_breach is not None, 30, "breach")
    assert h.said("Geofence violation: approaching or outside geofence")
    h.step(2)
    assert h.mode == mode
    assert 38 < h.pos[0] < 43  # caught within one 200 ms check (12 m/s) of the boundary
    if action == 3:
        h.run_until(lambda: not h.ap.commander.armed, 120, "back home, landed")
        assert np.hypot(*h.pos[:2]) < 0.5
    del sp
    _healthy(h)


def test_terminate_disarms():
    h = Harness(GF_ACTION=4, COM_OF_LOSS_T=600)
    assert h.upload([_circle(0, 0, 0, 30)], mtype=1) == ACCEPTED
    _hover_then_offboard_to(h, (0.0, 60.0, -2.5))
    h.run_until(lambda: not h.ap.commander.armed, 30, "terminated")
    assert any("Flight termination" in t for t in h.texts())
    _healthy(h)


def test_exclusion_circle_and_max_distance():
    h = Harness(GF_ACTION=2, GF_MAX_HOR_DIST=200, COM_OF_LOSS_T=600)
    assert h.upload([_circle(0, 50, 0, 10, cmd=5004)], mtype=1) == ACCEPTED
    _hover_then_offboard_to(h, (100.0, 0.0, -2.5))
    h.run_until(lambda: h.ap.commander.fence_breach is not None, 30, "breach")
    assert h.ap.commander.fence_breach == "fence" and 38 < h.pos[0] < 43
    # a mission item inside the exclusion zone is infeasible
    assert h.upload([wp(0, 50, 0, 5)]) == ACCEPTED
    assert h.command(M.MAV_CMD_MISSION_START, 0, 0) == M.MAV_RESULT_DENIED
    h.step(1)
    assert h.said("Geofence violation for waypoint 1")


def test_max_distance_breach_text():
    h = Harness(GF_ACTION=2, GF_MAX_HOR_DIST=30, COM_OF_LOSS_T=600)
    _hover_then_offboard_to(h, (0.0, 25.0, -2.5))
    h.run_until(lambda: h.mode == "OFFBOARD" and abs(h.pos[1] - 25) < 0.1, 30, "at 25 m")
    assert h.ap.commander.fence_breach is None
    h.ap.params.set("GF_MAX_HOR_DIST", 20)
    h.step(60)
    assert h.said("Geofence violation: exceeding maximum distance to Home") and h.mode == "HOLD"


def test_breached_vehicle_cannot_arm_and_fence_excluding_home_is_dropped():
    h = Harness(GF_ACTION=2)
    assert h.upload([_circle(0, 0, 0, 50)], mtype=1) == ACCEPTED
    h.teleport((80.0, 0.0, 0.0))  # on the ground outside the inclusion circle
    h.step(3)
    assert h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_DENIED
    h.step(1)
    assert any("Geofence violation: approaching or outside" in t for t in h.texts())
    h.teleport((0.0, 0.0, 0.0))
    h.step(3)
    assert h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_ACCEPTED
    # a fence that leaves home out is dropped (PX4's _updateFence), the upload still ACCEPTED
    assert h.upload([_circle(0, 500, 0, 50)], mtype=1) == ACCEPTED
    h.step(3)
    assert h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    h.step(1)
    assert h.said("Geofence invalid, doesn't contain Home position")


# ---------------------------------------------------------------------------- RTL
def _rally(seq, n, e, alt):
    return wp(seq, n, e, alt, cmd=5100, mtype=2)


def test_rtl_climbs_returns_descends_and_lands_at_the_closest_rally_point():
    h = Harness(COM_OF_LOSS_T=600, RTL_RETURN_ALT=15, RTL_DESCEND_ALT=6, RTL_LAND_DELAY=1)
    assert h.upload([_rally(0, 50, 0, 0), _rally(1, 5, 0, 0), _rally(2, -300, 0, 0)], mtype=2) == ACCEPTED
    _hover_then_offboard_to(h, (60.0, 10.0, -5.0))
    h.run_until(lambda: np.linalg.norm(h.pos - np.array([60, 10, -5])) < 0.2, 60, "out there")
    assert h.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_ACCEPTED
    assert h.mode == "RTL" and h.ap.commander.rtl.dest_name == "rally point 0"
    h.run_until(lambda: h.ap.commander.rtl.state == rtl_mod.MOVE, 30, "climbed")
    assert abs(h.pos[2] + 15) < 0.5  # RTL_RETURN_ALT above the destination
    h.run_until(lambda: h.ap.commander.rtl.state == rtl_mod.LOITER, 60, "descended")
    assert abs(h.pos[2] + 6) < 0.6 and np.hypot(h.pos[0] - 50, h.pos[1]) < 1.0
    h.run_until(lambda: not h.ap.commander.armed, 120, "landed, disarmed")
    assert np.hypot(h.pos[0] - 50, h.pos[1]) < 0.5 and h.pos[2] > -0.1
    assert h.said("RTL: land at destination")
    _healthy(h)


def test_rtl_cone_near_the_destination_and_never_below_current_altitude():
    class P(dict):
        pass

    p = P(RTL_RETURN_ALT=30.0, NAV_ACC_RAD=0.3, RTL_CONE_ANG=45, RTL_MIN_DIST=10.0)
    assert rtl_mod.return_altitude(p, 100.0, 0.0) == 30.0
    assert rtl_mod.return_altitude(p, 5.0, 0.0) == pytest.approx(5.0)  # d / tan(45 deg)
    assert rtl_mod.return_altitude(p, 0.2, 0.0) == pytest.approx(0.6)  # 2 NAV_ACC_RAD floor (2 d = 0.4)
    assert rtl_mod.return_altitude(p, 100.0, 45.0) == 45.0  # never below the current altitude
    p["RTL_CONE_ANG"] = 0
    assert rtl_mod.return_altitude(p, 5.0, 0.0) == 30.0
    # a rally point within 10 m of home does not count; one must be 2 m closer than home
    d, what = rtl_mod.destination([20.0, 0.0, -5.0], [np.array([5.0, 0.0, 0.0]), np.array([19.0, 0.0, 0.0])])
    assert what == "home" or (what == "rally point 1" and d[0] == 19.0)
    assert rtl_mod.destination([20.0, 0.0, -5.0], [np.array([5.0, 0.0, 0.0])])[1] == "home"
    assert rtl_mod.destination([11.5, 0.0, -5.0], [np.array([11.0, 0.0, 0.0])])[1] == "rally point 0"


def test_rtl_on_the_ground_is_idle_and_without_home_denied():
    h = Harness()
    h.step(3)
    assert h.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert h.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_ACCEPTED
    h.step(10)
    assert h.ap.commander.rtl.state == rtl_mod.IDLE and h.pos[2] == 0.0
    h2 = Harness()
    h2.est.origin = None
    assert h2.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_DENIED


def test_lat_lon_helper_round_trip():
    lat, lon = lat_lon_e7(100.0, -50.0)
    assert abs(lat - 473986413) < 100 and lon < 85455940
