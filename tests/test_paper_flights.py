"""The other four paper flights, each guarding what README's flights table and *Paper vs tiltsil*
say about it (pil_beta61 is flown in tests/test_missions_paper.py and tests/test_reproduce.py).

The paper is the truth for the verdicts it reports (Figs. 11-13, 17-22: tracked); for pil_beta63
the paper lost the attitude (Fig. 10) and tiltsil documents why it tracks here with the default
prioritized allocator and loses it with PX4's clip allocation (docs/flying.md, the fig7_10
campaign). Numeric bounds are the README's figures with room for a different seed-independent
machine (the flights are deterministic: same code, same numbers), not tuned to pass.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tiltsil.missions.schema import load_mission


def _fly(name):
    from tiltsil.missions.runner import fly

    return fly(load_mission(name), None, plots=False, record=False)


def _peak_attitude_error_deg(res) -> float:
    """Largest attitude error over the airborne flight, transients included."""
    air = res.data["airborne"] > 0.5
    err = res.data["att_err"][air]
    return float(np.nanmax(err))


def _error_after(res, t0: float, t1: float) -> np.ndarray:
    """Attitude error [deg] over sim time [t0, t1) [s]."""
    t = res.data["t"]
    return res.data["att_err"][(t >= t0) & (t < t1)]


def _step_angle_deg(roll_deg: float, pitch_deg: float) -> float:
    """Rotation angle of the attitude step from level to (roll, pitch), ZYX (eq. (2))."""
    from tiltsil.frames import euler_to_quat

    q = euler_to_quat(np.radians(roll_deg), np.radians(pitch_deg), 0.0)
    return math.degrees(2.0 * math.acos(min(1.0, abs(float(q[0])))))


@pytest.fixture(scope="module")
def flights():
    return {n: _fly(n) for n in ("pil_beta63", "min_thrust_beta90", "hw_exp1_pos40", "hw_exp2_neg40")}


def test_pil_beta63_is_flagged_outside_yet_tracks(flights):
    r = flights["pil_beta63"]
    s = r.summary
    # README: pre-flight "outside (-0.0074)": 63 deg is beyond the 61.18 deg diagonal limit
    assert not r.preflight.feasible and -0.02 < r.preflight.margin_min < 0.0
    # tracked (the paper lost it, Fig. 10): holding 63 deg needs chi = 0.452 < 0.5, and when the
    # shaped move drives the loaded rotors to F_max the prioritized allocator keeps gravity
    # compensation and the moment and gives up lateral force (docs/flying.md: 1.2 deg, 1.7 s)
    assert s.verdict == "tracked", s.verdict_reasons
    assert s.max_attitude_error_deg < 2.0 and s.max_position_error_m < 0.3
    assert s.max_thrust_ratio > 0.995 and s.max_demand_ratio > 1.0 and 0.5 < s.saturated_s < 5.0
    # README: the loaded rotors are F1/F2 (the y-arm rotors carrying the body-x force at 63 deg)
    peak = np.nanmax(r.data["thrust_ratio"], axis=0)
    assert set(np.argsort(peak)[-2:]) == {0, 1}, peak


def test_min_thrust_beta90_tracks_the_ramp_to_90_deg(flights):
    r = flights["min_thrust_beta90"]
    s = r.summary
    assert r.preflight.feasible and 0.0 < r.preflight.margin_min < 0.02  # README: inside (0.0085)
    assert s.verdict == "tracked", s.verdict_reasons  # paper: tracked (Figs. 11-13)
    assert s.max_attitude_error_deg < 5.0 and s.max_position_error_m < 0.3  # the verdict's 5 deg; on the EKF 4.1 deg, 0.16 m (truth: 2.5 deg, 0.08 m)
    assert 0.85 < s.max_thrust_ratio <= 1.0 and s.saturated_s == 0.0  # README: 0.92, 0.00 s
    # README: after the 90 deg ramp the error is 6.7-7.5 deg for a few seconds (Table II's slow
    # attitude loop; here: its largest value from 2 s after the ramp's end until the loop's
    # settling time), and within 5 deg once that time has passed (the verdict's window)
    ref = r.data["euler_ref"][:, 0]
    t_end = float(r.data["t"][np.argmax(ref >= math.pi / 2 - 1e-9)])
    assert 6.0 < _error_after(r, t_end + 2.0, t_end + s.attitude_settle_s).max() < 8.0
    assert _error_after(r, t_end + s.attitude_settle_s, t_end + 3 * s.attitude_settle_s).max() < 5.0


@pytest.mark.parametrize("name,pos_err_max", [("hw_exp1_pos40", 0.5), ("hw_exp2_neg40", 0.3)])
def test_hardware_40_deg_flights_track_in_wind(flights, name, pos_err_max):
    r = flights[name]
    s = r.summary
    # README: pre-flight "outside (-inf (tilt limit))": beyond 34.18 deg one vertex wrench needs f_v < 0
    assert not r.preflight.feasible and r.preflight.margin_min == -math.inf
    assert r.preflight.wind_speed_m_s == pytest.approx(1.0)
    # the paper's hardware flew them (Figs. 17-22); the envelope is sufficient, not necessary
    assert s.verdict == "tracked", s.verdict_reasons
    assert s.max_attitude_error_deg < 1.5 and s.max_position_error_m < pos_err_max  # README: 0.5 deg
    # no saturation episode: at most a control tick or two commanded at >= 99.5 % of F_max on the
    # estimate's noise (0.004 s on the EKF; 0.00 s on truth); docs/flying.md: 0.96 / 0.97
    assert 0.7 < s.max_thrust_ratio < 0.995 and s.saturated_s <= 0.02
    # the peak during transients is the step itself: at the step the error is the rotation from
    # level to roll = pitch = +-40 deg
    sign = 1.0 if name.endswith("pos40") else -1.0
    assert _peak_attitude_error_deg(r) == pytest.approx(_step_angle_deg(40 * sign, 40 * sign), abs=1.0)
    # README: after the 40 deg step the error is 6.7-7.5 deg for a few seconds (from 2 s after the
    # step until the loop's settling time), below 1.5 deg after that
    ref = r.data["euler_ref"][:, 0]
    t_step = float(r.data["t"][np.argmax(np.abs(ref) > 0.1)])
    assert 6.0 < _error_after(r, t_step + 2.0, t_step + s.attitude_settle_s).max() < 8.0
    # (until the reference next changes: the shaped move is over sooner than two settling times)
    t = r.data["t"]
    later = np.where((t > t_step + 1.0) & (np.abs(ref - ref[np.argmax(t >= t_step + 1.0)]) > 1e-9))[0]
    t_next = float(t[later[0]]) if later.size else t_step + 2 * s.attitude_settle_s
    assert _error_after(r, t_step + s.attitude_settle_s, min(t_next, t_step + 2 * s.attitude_settle_s)).max() < 1.5
