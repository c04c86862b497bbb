"""The paper's scenarios: pre-flight verdicts, and the 61 deg PIL flight (Figs. 7-9) end to end."""

from __future__ import annotations

from pathlib import Path

import pytest

from tiltsil.missions.precheck import preflight_check
from tiltsil.missions.schema import load_mission

PAPER = Path(__file__).resolve().parents[1] / "missions" / "paper"


def test_preflight_flags_63_deg_and_passes_61_and_90():
    p61 = preflight_check(load_mission(PAPER / "pil_beta61.toml"))
    p63 = preflight_check(load_mission(PAPER / "pil_beta63.toml"))
    p90 = preflight_check(load_mission(PAPER / "min_thrust_beta90.toml"))
    assert p61.feasible and 0.0 < p61.margin_min < 0.005  # 61 deg is just inside (61.13 deg, eq. (50))
    assert not p63.feasible and p63.margin_min < 0.0
    assert p90.feasible  # F_max = 0.57 m g covers every attitude (§III-B)
    assert "OUTSIDE ENVELOPE" in "\n".join(p63.lines())


def test_preflight_hw_reports_wind_disturbance():
    pre = preflight_check(load_mission(PAPER / "hw_exp1_pos40.toml"))
    assert pre.wind_speed_m_s == pytest.approx(1.0)
    assert pre.disturbance_n == pytest.approx(0.5 * 1.225 * 0.16 * 0.2 * 1.0)
    d = pre.to_dict()
    assert len(d["checks"]) == 2 and {c["phi_deg"] for c in d["checks"]} == {40.0, 0.0}


def test_pil_beta61_flight_tracks_with_rotors_at_the_limit(tmp_path):
    from tiltsil.missions.runner import fly

    res = fly(load_mission(PAPER / "pil_beta61.toml"), tmp_path, plots=False, record=False)
    s = res.summary
    assert s.verdict == "tracked", s.verdict_reasons
    assert s.max_attitude_error_deg < 5.0
    assert s.max_position_error_m < 0.3
    # Fig. 9: during the move the two loaded rotors reach their limit (here F1 and F2, the rotors
    # carrying the body-x force at 61 deg; the paper numbers them F3/F4), for about a second and
    # a half, and the attitude holds (PX4's world-frame force limit + the prioritized allocator)
    import numpy as np

    d = res.data
    goto = [i for i, st in enumerate(res.mission.steps) if st.kind == "goto"][0]
    at = (d["cmd_ratio"] >= 0.995) & (d["airborne"] > 0.5)[:, None]
    assert s.max_thrust_ratio > 0.995 and s.saturated_s > 0.5
    assert set(np.where(at.any(axis=0))[0]) == {0, 1}
    assert (d["step"][at.any(axis=1)] == goto).all()  # only during the move
    sat = [e for e in res.events if e.kind == "saturation"]
    assert sat and sat[0].event == "rotor_limit" and sat[-1].event == "rotor_limit_end"
    # independence (issue 14): the altitude holds during the held-61-deg move, no overshoot
    mv = d["step"] == goto
    tgt = np.array(res.mission.steps[goto].position_ned_m)
    pos = d["pos"]
    assert np.abs(pos[mv, 2] - tgt[2]).max() <= 0.3
    start = pos[np.where(mv)[0][0]]
    u = (tgt - start) / np.linalg.norm(tgt - start)
    after = d["step"] >= goto
    assert ((pos[after] - start) @ u).max() - np.linalg.norm(tgt - start) <= 0.10 * np.linalg.norm(tgt - start)
