"""The shipped Fig. 7-10 campaigns: the matrix docs/flying.md reports, case by case, and one of
its cases flown the way a worker flies it (the mechanism: clip loses 61 deg once PX4's move
saturates the loaded rotors, prioritized keeps it)."""

from __future__ import annotations

import itertools

from tiltsil.campaigns.spec import expand, load_campaign


def test_matrix_is_force_limit_x_allocation_x_beta():
    c = load_campaign("fig7_10")
    cases = expand(c)
    assert len(cases) == 45 and len({k.key for k in cases}) == 45
    got = {(p.point["beta_deg"], p.point["vehicle.controller.force_limit"], p.point["policy"]) for p in cases}
    assert got == set(itertools.product([61, 62, 63, 65, 70], ["px4", "envelope_box", "none"], ["prioritized", "clip", "desaturate"]))


def test_acceleration_sweep_is_shipped():
    cases = expand(load_campaign("fig7_10_acc"))
    assert len(cases) == 18
    assert {p.point["vehicle.position_control.MPC_ACC_HOR"] for p in cases} == {0.8, 1.0, 1.2, 1.5, 2.0, 3.0}


def test_a_matrix_case_flies_as_documented():
    """beta = 61 deg, px4 limit: clip loses the attitude (docs/flying.md: 59 deg), the default
    prioritized allocator tracks (1.1 deg); both with F1/F2 at F_max during the move."""
    from tiltsil.campaigns.cases import run_case

    by = {(p.point["beta_deg"], p.point["vehicle.controller.force_limit"], p.point["policy"]): p for p in expand(load_campaign("fig7_10"))}
    clip = run_case(by[(61, "px4", "clip")].payload())
    prio = run_case(by[(61, "px4", "prioritized")].payload())
    assert clip["status"] == "ok" and prio["status"] == "ok"
    assert clip["verdict"] == "not_tracked" and clip["max_attitude_error_deg"] > 30.0
    assert prio["verdict"] == "tracked" and prio["max_attitude_error_deg"] < 2.0
    assert clip["saturated_s"] > 0.5 and prio["saturated_s"] > 0.5
