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
4. no ground contact between the end of the take-off and the start of the landing.

Otherwise ``"not_tracked"``, with the reasons listed in ``verdict_reasons``.
"""

from __future__ import annotations

import math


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
    return ("tracked" if not reasons else "not_tracked"), reasons
