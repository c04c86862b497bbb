"""Declared vehicle parameter uncertainty (issue 15 §3): the simulator flies a TRUE vehicle drawn
from the seed while the controller keeps the nominal config; the drawn values are recorded."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from tiltsil.config import load_vehicle
from tiltsil.errors import ConfigError
from tiltsil.missions.schema import load_mission, mission_from_dict
from tiltsil.vehicle_model.rotor_geometry import body_wrench, geometry_from_config
from tiltsil.vehicle_model.simulator import Simulator
from tiltsil.vehicle_model.uncertainty import Distribution, draw_true_vehicle, parse_uncertainty

PIL = load_vehicle("paper_pil")
SPEC = {"mass_rel": {"dist": "normal", "std": 0.02}, "inertia_rel": {"dist": "uniform", "low": -0.1, "high": 0.1},
        "kf_rel": {"dist": "normal", "std": 0.03}, "km_rel": {"dist": "normal", "std": 0.05},
        "rotor_time_constant_rel": {"dist": "uniform", "low": -0.2, "high": 0.5}, "tilt_gain_rel": {"dist": "normal", "std": 0.01},
        "tilt_bias_deg": {"dist": "normal", "std": 0.5, "low": -1.5, "high": 1.5}, "cog_offset_m": {"dist": "normal", "std": 0.005}}


def test_truncated_normal_and_uniform_stay_in_bounds_with_the_right_moments():
    rng = np.random.default_rng(3)
    d = Distribution("normal", -0.05, 0.05, 0.0, 0.03)
    x = d.draw(rng, 20000)
    assert x.min() >= -0.05 and x.max() <= 0.05
    # truncated at +-5/3 sigma: std = sigma sqrt(1 - 2 a phi(a) / (2 Phi(a) - 1)), a = 5/3 (closed form)
    a = 5.0 / 3.0
    phi = math.exp(-a * a / 2) / math.sqrt(2 * math.pi)
    big_phi = 0.5 * (1 + math.erf(a / math.sqrt(2)))
    assert x.std() == pytest.approx(0.03 * math.sqrt(1 - 2 * a * phi / (2 * big_phi - 1)), rel=0.03)
    u = Distribution("uniform", -0.2, 0.5).draw(rng, 20000)
    assert u.min() >= -0.2 and u.max() <= 0.5 and u.mean() == pytest.approx(0.15, abs=0.005)
    assert u.std() == pytest.approx(0.7 / math.sqrt(12), rel=0.03)


def test_true_vehicle_keeps_the_one_model_with_other_parameters():
    spec = parse_uncertainty("u", SPEC)
    true, drawn = draw_true_vehicle(PIL, spec, np.random.default_rng(11))
    assert true.airframe.mass_kg == drawn["true.mass_kg"] != PIL.airframe.mass_kg
    assert true.kf == pytest.approx(drawn["true.kf"], rel=1e-12)  # F_max = k_f omega_max^2 with the true mass
    assert true.km == pytest.approx(drawn["true.km"], rel=1e-12)
    assert true.rotor.max_speed_rad_s == PIL.rotor.max_speed_rad_s  # the same motor
    assert list(true.airframe.cog_offset_m) == drawn["true.cog_offset_m"] and any(c != 0 for c in true.airframe.cog_offset_m)
    assert abs(drawn["true.mass_kg"] / PIL.airframe.mass_kg - 1) <= 0.06 + 1e-12
    # same seed, same vehicle; another seed, another
    assert draw_true_vehicle(PIL, spec, np.random.default_rng(11))[1] == drawn
    assert draw_true_vehicle(PIL, spec, np.random.default_rng(12))[1] != drawn
    assert draw_true_vehicle(PIL, {}, np.random.default_rng(1)) == (PIL, {})


def test_cog_offset_moves_the_moment_arms_only():
    """p_i = hub_i - c, so M(c) = M(0) - c x F for any thrusts and tilts (rigid-body identity)."""
    rng = np.random.default_rng(5)
    c = np.array([0.01, -0.02, 0.005])
    off = dataclasses.replace(PIL, airframe=dataclasses.replace(PIL.airframe, cog_offset_m=tuple(c)))
    g0, g1 = geometry_from_config(PIL), geometry_from_config(off)
    for _ in range(5):
        f, a = rng.uniform(0, 5, 4), rng.uniform(-np.pi, np.pi, 4)
        w0, w1 = body_wrench(g0, f, a), body_wrench(g1, f, a)
        assert np.allclose(w1[:3], w0[:3], atol=1e-14)
        assert np.allclose(w1[3:], w0[3:] - np.cross(c, w0[:3]), atol=1e-13)


def test_servo_settles_at_gain_times_command_plus_bias():
    tilt = dataclasses.replace(PIL.tilt, gain=1.05, bias_deg=(1.0, -2.0, 0.5, 0.0))
    cfg = dataclasses.replace(PIL, tilt=tilt)
    sim = Simulator(cfg, ground=False)
    cmd = np.radians([10.0, -20.0, 30.0, 0.0])
    sim.command(np.zeros(4), cmd)
    sim.advance(2_000_000)  # 2 s >> the 0.03 s servo lag
    want = 1.05 * cmd + np.radians(tilt.bias_deg)
    assert np.allclose(sim.state.tilt_rad, want, atol=1e-9)
    nominal = Simulator(PIL, ground=False)
    nominal.command(np.zeros(4), cmd)
    nominal.advance(2_000_000)
    assert np.allclose(nominal.state.tilt_rad, cmd, atol=1e-12)


def test_bad_uncertainty_tables_are_one_line():
    for t, msg in (({"mass": {"dist": "normal", "std": 0.1}}, "unknown parameter"),
                   ({"mass_rel": {"dist": "gauss", "std": 0.1}}, "expected one of normal, uniform"),
                   ({"mass_rel": {"dist": "normal"}}, "needs std"),
                   ({"mass_rel": {"dist": "uniform", "low": 0.1}}, "needs low and high"),
                   ({"mass_rel": {"dist": "uniform", "low": 0.1, "high": -0.1}}, "high = -0.1 < low"),
                   ({"mass_rel": {"dist": "normal", "std": 0.6}}, "outside [0, 0.5]"),
                   ({"mass_rel": {"dist": "normal", "std": 0.1, "mean": 0.2, "high": 0.1}}, "outside [low, high]"),
                   ({"mass_rel": 0.1}, "expected a table")):
        with pytest.raises(ConfigError, match="uncertainty") as ei:
            parse_uncertainty("m.toml: uncertainty", t)
        assert msg in str(ei.value) and "\n" not in str(ei.value), (t, str(ei.value))


def _short(seed: int, unc: dict | None, **wind) -> object:
    base = load_mission("pil_beta61")
    import tomllib
    from pathlib import Path

    d = tomllib.loads(Path(base.source).read_text())
    d["seed"] = seed
    d["duration_limit_s"] = 12.0
    if unc is not None:
        d["uncertainty"] = unc
    if wind:
        d["wind"] = wind
    return mission_from_dict(d, source=base.source, base_dir=Path(base.source).parent)


def _figs(s) -> tuple:
    return tuple(repr(round(x, 9)) for x in (s.max_attitude_error_deg, s.max_position_error_m, s.max_thrust_ratio, s.envelope_margin_min))


def test_twenty_seeds_give_at_least_fifteen_distinct_flights_and_record_the_draw(tmp_path):
    """Parameter uncertainty alone (no gusts, the controller on the true state) makes each seed
    its own flight; the drawn vehicle is in the result and in the log's /mission message."""
    from tiltsil.missions.runner import fly

    figs = set()
    for seed in range(1, 21):
        res = fly(_short(seed, SPEC), None, plots=False, record=False)
        s = res.summary
        figs.add(_figs(s))
        assert res.true_vehicle["true.mass_kg"] == _short(seed, SPEC).true_vehicle()[1]["true.mass_kg"]
    assert len(figs) >= 15, figs
    import dataclasses

    # without uncertainty (or gusts) and on the true state the seeds are one flight; on the EKF the
    # sensor noise of each seed reaches the controller (tests/test_ekf_loop.py)
    nominal = {_figs(fly(dataclasses.replace(_short(s, None), estimator="truth"), None, plots=False, record=False).summary)
               for s in (1, 2, 3)}
    assert len(nominal) == 1


def test_the_log_records_the_true_vehicle(tmp_path):
    import json

    from mcap.reader import make_reader

    from tiltsil.missions.runner import fly

    m = _short(4, SPEC)
    m = dataclasses.replace(m, duration_limit_s=0.5)
    res = fly(m, tmp_path, plots=False, record=True)
    with open(res.mcap_path, "rb") as f:
        msgs = [json.loads(msg.data) for _, ch, msg in make_reader(f).iter_messages(topics=["/mission"])]
    assert msgs[0]["true_vehicle"] == res.true_vehicle and msgs[0]["uncertainty"]["mass_rel"]["std"] == 0.02
