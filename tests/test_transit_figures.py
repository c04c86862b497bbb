"""Transit and independence figures (logs.transit_figures) against analytic truth, on synthetic
flights whose overshoot, path bulge, settling time and attitude coupling are known by construction."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tiltsil.logs.flight_data import SLICES, FlightData, flight_figures
from tiltsil.logs.transit_figures import PathSegment, path_geometry, transit_figures

DT = 0.01


def _flight(n, pos, euler_ref, att_err, step):
    d = FlightData(n)
    for k in range(n):
        r = d.row()
        r[SLICES["t"]] = k * DT
        r[SLICES["pos"]] = pos[k]
        r[SLICES["pos_sp"]] = pos[k]
        r[SLICES["euler_ref"]] = euler_ref[k]
        r[SLICES["att_err"]] = att_err[k]
        r[SLICES["pos_err"]] = 0.0
        r[SLICES["step"]] = step[k]
        r[SLICES["att_window"]] = 0.0
        r[SLICES["pos_window"]] = 0.0
        r[SLICES["saturated"]] = 0.0
        r[SLICES["thrust_ratio"]] = 0.5
        r[SLICES["airborne"]] = 1.0
        r[SLICES["demand"]] = 0.5
    return d


def _goto_flight(bulge_z=0.4, bulge_y=0.25, over=1.5, att_bump=2.0, ramp_during_goto=False):
    """Step 0: hold at A = (0, 0, -5) for 1 s; step 1: goto B = (10, 0, -5) over 4 s, the
    along-track coordinate rising as 10 s^2 (3 - 2 s) ... then overshooting to 10 + ``over`` at
    s = 1 and decaying back by t = 6 s; altitude bulge ``bulge_z`` sin(pi s), cross-track
    ``bulge_y`` sin(pi s); step 2: hold at B until t = 9 s. Attitude reference constant 30 deg
    roll (set at t = 0); ``att_bump`` deg of error during the move."""
    n = 900
    t = np.arange(n) * DT
    pos = np.tile([0.0, 0.0, -5.0], (n, 1))
    ref = np.tile([math.radians(30), 0.0, 0.0], (n, 1))
    att = np.zeros(n)
    step = np.zeros(n)
    mv = (t >= 1.0) & (t < 7.0)
    step[mv] = 1
    step[t >= 7.0] = 2
    # along-track: smooth rise to 10 + over at t = 5, then back to 10 at t = 6 and stay
    for k in np.flatnonzero(t >= 1.0):
        if t[k] < 5.0:
            s = (t[k] - 1.0) / 4.0
            pos[k, 0] = (10.0 + over) * s * s * (3 - 2 * s)
            pos[k, 1] = bulge_y * math.sin(math.pi * s)
            pos[k, 2] = -5.0 - bulge_z * math.sin(math.pi * s)
            att[k] = att_bump * math.sin(math.pi * s)
        elif t[k] < 6.0:
            pos[k, 0] = 10.0 + over * (6.0 - t[k])
        else:
            pos[k, 0] = 10.0
    if ramp_during_goto:
        ramp = (t >= 2.0) & (t < 3.0)
        ref[ramp, 1] = np.radians(10 * (t[ramp] - 2.0))
        ref[t >= 3.0, 1] = math.radians(10)
    segs = [PathSegment(0, "hold", (0, 0, -5), (0, 0, -5)), PathSegment(1, "goto", (0, 0, -5), (10, 0, -5), 0.3),
            PathSegment(2, "hold", (10, 0, -5), (10, 0, -5))]
    return _flight(n, pos, ref, att, step), segs


def test_geometry_of_a_diagonal_path():
    # a point 1 m above the middle of a horizontal diagonal: altitude 1, cross-track 0
    g = path_geometry(np.array([[5.0, 5.0, -6.0], [12.0, 12.0, -5.0]]), (0, 0, -5), (10, 10, -5))
    assert g["altitude"][0] == pytest.approx(1.0) and g["cross_track"][0] == pytest.approx(0.0, abs=1e-12)
    assert g["s"][1] - g["length"] == pytest.approx(2 * math.sqrt(2))  # 2 sqrt 2 m past the end
    assert g["distance"][1] == pytest.approx(2 * math.sqrt(2)) and g["deviation"][1] == pytest.approx(0.0, abs=1e-12)


def test_overshoot_bulge_and_settling_are_the_constructed_ones():
    d, segs = _goto_flight()
    f = transit_figures(d, segs, settle_s=2.0, period_s=DT)
    (wp,) = f["waypoints"]
    assert wp["step"] == 1 and wp["distance_m"] == pytest.approx(10.0)
    assert wp["overshoot_m"] == pytest.approx(1.5, abs=1e-9)
    assert wp["overshoot_pct"] == pytest.approx(15.0, abs=1e-7)
    assert wp["transit_altitude_dev_max_m"] == pytest.approx(0.4, abs=1e-4)
    assert wp["transit_cross_track_max_m"] == pytest.approx(0.25, abs=1e-4)
    assert wp["transit_path_deviation_max_m"] == pytest.approx(math.hypot(0.4, 0.25), abs=1e-4)
    # inside 0.3 m of B for good once 10 + 1.5 (6 - t) <= 10.3, i.e. t >= 5.8 s: 4.8 s after the start
    assert wp["settling_time_s"] == pytest.approx(4.8, abs=DT + 1e-9)
    assert wp["settled_error_max_m"] == pytest.approx(0.0, abs=1e-12)
    assert f["held_move_altitude_dev_max_m"] == pytest.approx(0.4, abs=1e-4)
    assert f["held_move_cross_track_max_m"] == pytest.approx(0.25, abs=1e-4)
    assert f["held_move_attitude_dev_max_deg"] == pytest.approx(2.0, abs=1e-3)
    assert f["held_move_s"] == pytest.approx(6.0, abs=DT)
    assert f["overshoot_max_pct"] == pytest.approx(15.0, abs=1e-7)


def test_a_move_without_a_held_attitude_is_not_a_held_move():
    """The reference ramps 2-3 s into the goto: only the first second of it is a held move (bulge
    up to sin(pi/4) of its peak), and the ramp's rows count as an attitude manoeuvre."""
    d, segs = _goto_flight(ramp_during_goto=True)
    f = transit_figures(d, segs, settle_s=1.0, period_s=DT)
    assert f["held_move_s"] == pytest.approx(1.0, abs=DT + 1e-9)
    assert f["held_move_altitude_dev_max_m"] == pytest.approx(0.4 * math.sin(math.pi / 4), abs=1e-2)
    # manoeuvre: t in [0, 1) (the 30 deg reference set at t = 0, from level) and t in (2, 4) (ramp to 3 s, then
    # settle_s = 1 s); deviation there: 0 at the first hold, the bulge up to its peak at t = 3 s in the move
    assert f["attitude_manoeuvre_s"] == pytest.approx(3.0, abs=2 * DT)
    assert f["attitude_manoeuvre_position_dev_max_m"] == pytest.approx(math.hypot(0.4, 0.25), abs=1e-3)


def test_position_deviation_during_an_attitude_step_at_a_hold():
    """Hold at (0, 0, -5); an attitude step at t = 2 s pushes the vehicle 0.2 m sideways; no goto."""
    n = 600
    t = np.arange(n) * DT
    pos = np.tile([0.0, 0.0, -5.0], (n, 1))
    pos[:, 1] = np.where((t >= 2.0) & (t < 4.0), 0.2 * np.sin(np.pi * (t - 2.0) / 2.0), 0.0)
    pos[:, 0] = np.where(t >= 5.5, 0.05, 0.0)  # after the manoeuvre window (settle 3 s): not counted
    ref = np.zeros((n, 3))
    ref[t >= 2.0, 0] = math.radians(20)
    d = _flight(n, pos, ref, np.zeros(n), np.zeros(n))
    f = transit_figures(d, [PathSegment(0, "hold", (0, 0, -5), (0, 0, -5))], settle_s=3.0, period_s=DT)
    assert f["attitude_manoeuvre_position_dev_max_m"] == pytest.approx(0.2, abs=1e-4)
    assert f["attitude_manoeuvre_s"] == pytest.approx(3.0, abs=DT + 1e-9)
    assert math.isnan(f["held_move_altitude_dev_max_m"]) and f["held_move_s"] == 0.0 and f["waypoints"] == []


def test_never_settled_is_inf_and_no_attitude_command_means_no_held_move():
    d, segs = _goto_flight()
    d.raw[: d.n, SLICES["pos"].start] += np.where(d["t"] >= 1.0, 1.0, 0.0)  # ends 1 m past B, outside 0.3 m
    f = transit_figures(d, segs, settle_s=2.0, period_s=DT, attitude_commanded=False)
    assert f["waypoints"][0]["settling_time_s"] == math.inf and f["settling_time_max_s"] == math.inf
    assert math.isnan(f["held_move_altitude_dev_max_m"]) and f["held_move_s"] == 0.0


def test_flight_figures_and_the_verdict_apply_the_independence_bounds():
    from tiltsil.missions.schema import VerdictRule
    from tiltsil.missions.verdict import decide

    d, segs = _goto_flight(bulge_z=0.4, bulge_y=0.1)
    fig = flight_figures(d, DT, segs, settle_s=2.0)
    verdict, reasons = decide(fig, VerdictRule(), [], False)
    assert verdict == "not_tracked" and len(reasons) == 1 and "altitude deviation 0.400 m > 0.3 m" in reasons[0]
    assert decide(fig, VerdictRule(held_move_altitude_tol_m=0.5), [], False)[0] == "tracked"
    d, segs = _goto_flight(bulge_z=0.2, bulge_y=0.35)
    v, r = decide(flight_figures(d, DT, segs, settle_s=2.0), VerdictRule(), [], False)
    assert v == "not_tracked" and "cross-track deviation 0.350 m" in r[0]


def test_path_segments_follow_the_executor():
    from tiltsil.missions.schema import load_mission
    from tiltsil.missions.verdict import path_segments

    m = load_mission("pil_beta61")
    segs = path_segments(m, (0.0, 0.0, 0.0))
    assert [(s.step, s.kind) for s in segs] == [(1, "takeoff"), (2, "hold"), (3, "goto"), (4, "hold")]
    assert segs[0].end_ned == (0.0, 0.0, -5.0) and segs[2].start_ned == (0.0, 0.0, -5.0) and segs[2].end_ned == (10.0, 10.0, -5.0)
    assert segs[2].length_m == pytest.approx(math.sqrt(200))


def test_arriving_along_the_path_during_a_hold_is_no_departure():
    """Take-off to z = -5 counted reached at -4.8 (tolerance 0.3 m); during the hold after it an
    attitude step is flown while the vehicle finishes the climb (0.2 m along the path) and drifts
    0.1 m sideways: the departure is the 0.1 m, not the 0.2 m of arrival."""
    n = 400
    t = np.arange(n) * DT
    step = np.where(t < 2.0, 0, 1)
    pos = np.zeros((n, 3))
    pos[:, 2] = np.where(t < 2.0, -4.8 * t / 2.0, -4.8 - 0.2 * np.minimum(1.0, (t - 2.0)))
    pos[:, 0] = np.where(t >= 2.0, 0.1 * np.minimum(1.0, (t - 2.0)), 0.0)
    ref = np.zeros((n, 3))
    ref[t >= 2.0, 0] = math.radians(30)
    d = _flight(n, pos, ref, np.zeros(n), step)
    segs = [PathSegment(0, "takeoff", (0, 0, 0), (0, 0, -5), 0.3), PathSegment(1, "hold", (0, 0, -5), (0, 0, -5))]
    f = transit_figures(d, segs, settle_s=10.0, period_s=DT)
    assert f["attitude_manoeuvre_position_dev_max_m"] == pytest.approx(0.1, abs=1e-9)
    assert f["waypoints"][0]["settled_error_max_m"] == pytest.approx(0.2, abs=0.01)  # at the hold start, 0.2 m short


def test_rows_on_the_ground_are_no_held_move():
    """Over MAVLink the goto's rows can run on past a touchdown (the autopilot's progress lags):
    those rows, 5 m below the path, are not counted."""
    d, segs = _goto_flight()
    late = (d["t"] >= 6.5) & (d["t"] < 7.0)
    d.raw[: d.n, SLICES["pos"].start + 2] = np.where(late, 0.0, d["pos"][:, 2])
    d.raw[: d.n, SLICES["airborne"].start] = np.where(late, 0.0, 1.0)
    f = transit_figures(d, segs, settle_s=2.0, period_s=DT)
    assert f["held_move_altitude_dev_max_m"] == pytest.approx(0.4, abs=1e-4)
