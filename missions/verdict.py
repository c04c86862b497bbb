"""The flight verdict, from the figures of :func:`tiltsil.logs.flight_data.flight_figures`.

Verdict rule (``verdict`` in the summary):

``"tracked"`` iff all of

1. every mission step completed before its sim-time timeout;
2. ``max_attitude_error_deg <= verdict.attitude_tol_deg`` (default 5 deg), where the attitude
   error is the rotation angle between the vehicle's and the reference attitude, taken over
   the samples where the attitude reference has been constant for at least
   ``verdict.settle_s`` -- i.e. after a step has settled or a ramp of eq. (57) has completed --
   while airborne (from the end of the take-off to the first touchdown). By default settle_s is
   the attitude loop's own 2 % settling time, 4 / |Re p|_min of its closed-loop poles with the
   vehicle's gains and inertia (``autopilot.controller.attitude_settling_time_s``; ~9.1 s for
   Table II's gains): the error counted is tracking error, not the loop's step response. (Until
   this revision the default was a fixed 2 s, which counted the Table II loop's own step/ramp
   transient -- ~1 rad/s, zeta ~0.44 -- as tracking error; README gives both figures.);
3. ``max_position_error_m <= verdict.position_tol_m`` (default 0.5 m), the distance to the
   position setpoint over the samples after each waypoint was reached (inside its tolerance)
   and until the position setpoint next changes;
4. no ground contact between the end of the take-off and the start of the landing;
5. independence, the paper's claim (:mod:`logs.transit_figures`): during a held-attitude move
   (the transit of a ``goto`` while the attitude reference stays as it was when the goto
   started) ``held_move_altitude_dev_max_m <= verdict.held_move_altitude_tol_m`` (default
   0.3 m) and ``held_move_cross_track_max_m <= verdict.held_move_cross_track_tol_m`` (default
   0.3 m): the deviation from the straight path between the waypoints, vertical and
   horizontal parts. A mission without a goto, or an autopilot without full pose (the
   attitude is not commanded), has no held-attitude move: the criterion is not applied.

Otherwise ``"not_tracked"``, with the reasons listed in ``verdict_reasons``.
"""

from __future__ import annotations

import math

import numpy as np

from tiltsil.logs.transit_figures import PathSegment

from .schema import Goto, Hold, Land, Takeoff


def path_segments(mission, start_ned) -> list[PathSegment]:
    """The straight path of each position step, as :class:`missions.executor.MissionExecutor`
    flies it: a take-off from the previous target (at first ``start_ned``, the first
    telemetry position [m, NED]) straight up to ``altitude_m`` above ``start_ned``; a goto
    from the previous target to its ``position_ned_m``; a hold at the previous target; a land
    from the previous target straight down to ``start_ned``'s altitude. Attitude steps have
    no path (they run alongside)."""
    start = np.asarray(start_ned, dtype=float)
    prev = start.copy()
    out = []
    for i, st in enumerate(mission.steps):
        if isinstance(st, Takeoff):
            end = start + np.array([0.0, 0.0, -st.altitude_m])
            out.append(PathSegment(i, st.kind, tuple(prev), tuple(end), st.tolerance_m))
        elif isinstance(st, Goto):
            end = np.array(st.position_ned_m, dtype=float)
            out.append(PathSegment(i, st.kind, tuple(prev), tuple(end), st.tolerance_m))
        elif isinstance(st, Hold):
            end = prev
            out.append(PathSegment(i, st.kind, tuple(prev), tuple(prev)))
        elif isinstance(st, Land):
            end = np.array([prev[0], prev[1], start[2]])
            out.append(PathSegment(i, st.kind, tuple(prev), tuple(end)))
        else:
            continue
        prev = np.asarray(end, dtype=float)
    return out


def decide(fig: dict, rule, failures: list, crashed: bool) -> tuple[str, list]:
    reasons = list(failures)
    a = fig["max_attitude_error_deg"]
    p = fig["max_position_error_m"]
    if math.isfinite(a) and a > rule.attitude_tol_deg:
        reasons.append(f"attitude error {a:.2f} deg > {rule.attitude_tol_deg:g} deg after the reference settled")
    if math.isfinite(p) and p > rule.position_tol_m:
        reasons.append(f"position error {p:.3f} m > {rule.position_tol_m:g} m after reaching a waypoint")
    if crashed:
        reasons.append("ground contact while airborne")
    for key, tol, what in (("held_move_altitude_dev_max_m", rule.held_move_altitude_tol_m, "altitude"),
                           ("held_move_cross_track_max_m", rule.held_move_cross_track_tol_m, "cross-track")):
        v = fig.get(key, float("nan"))
        if math.isfinite(v) and v > tol:
            reasons.append(f"{what} deviation {v:.3f} m > {tol:g} m from the straight path while the attitude was held and the position moved")
    return ("tracked" if not reasons else "not_tracked"), reasons
