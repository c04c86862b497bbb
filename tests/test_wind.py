"""Wind models and the sign/size of the wind force (vehicle_model.wind, dynamics)."""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from tiltsil.config import load_vehicle
from tiltsil.frames import euler_to_quat
from tiltsil.vehicle_model.simulator import Simulator
from tiltsil.vehicle_model.state import VEL
from tiltsil.vehicle_model.wind import ConstantWind, GustWind, TurbulentWind, as_wind

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.fixture(scope="module")
def cfg():
    return load_vehicle(CONFIGS / "paper_pil.toml")


def test_from_direction_is_meteorological():
    np.testing.assert_allclose(ConstantWind.from_direction(5.0, 0.0).velocity_ned(0), [-5, 0, 0], atol=1e-15)
    np.testing.assert_allclose(ConstantWind.from_direction(5.0, 90.0).velocity_ned(0), [0, -5, 0], atol=1e-14)


@pytest.mark.parametrize("from_deg,axis,sign", [(0.0, 0, -1), (90.0, 1, -1), (180.0, 0, +1), (270.0, 1, +1)])
def test_wind_pushes_downwind(cfg, from_deg, axis, sign):
    # wind FROM the north pushes a vehicle at rest south, etc.
    v = 5.0
    sim = Simulator(cfg, wind=ConstantWind.from_direction(v, from_deg))
    sim.reset(position_ned=(0, 0, -10))
    acc = sim.derivative()[VEL]
    a = cfg.airframe
    k = 0.5 * cfg.environment.air_density_kg_m3 * a.reference_area_m2 * a.aero_drag_coefficient
    expect = (k * v * v + a.linear_drag_kg_s * v) / a.mass_kg  # quadratic (§III-C) + eq. (4)
    assert sign * acc[axis] == pytest.approx(expect, rel=1e-12)
    assert abs(acc[1 - axis]) < 1e-12


def test_wind_force_matches_paper_magnitude(cfg):
    # ||d_f|| = 1/2 rho A C_d ||v_w||^2 (text before eq. (56)) for the quadratic part; attitude-independent
    c = dataclasses.replace(cfg, airframe=dataclasses.replace(cfg.airframe, linear_drag_kg_s=0.0))
    w = np.array([3.0, -2.0, 1.0])
    sim = Simulator(c, wind=w)
    sim.reset(position_ned=(0, 0, -10), quat=euler_to_quat(0.4, -0.3, 2.0))
    acc = sim.derivative()[VEL] - [0, 0, c.environment.gravity_m_s2]
    a = c.airframe
    mag = 0.5 * c.environment.air_density_kg_m3 * a.reference_area_m2 * a.aero_drag_coefficient * np.dot(w, w)
    assert np.linalg.norm(acc) * a.mass_kg == pytest.approx(mag, rel=1e-12)
    np.testing.assert_allclose(acc / np.linalg.norm(acc), w / np.linalg.norm(w), atol=1e-12)  # along the wind


def test_drifting_with_the_wind_feels_no_drag(cfg):
    w = np.array([2.0, 1.0, 0.0])
    sim = Simulator(cfg, wind=w)
    sim.reset(position_ned=(0, 0, -10), velocity_ned=w)
    np.testing.assert_allclose(sim.derivative()[VEL], [0, 0, cfg.environment.gravity_m_s2], atol=1e-13)


def test_gust_shape():
    g = GustWind(mean_ned=(1, 0, 0), gust_ned=(0, 4, 0), start_us=1_000_000, duration_us=2_000_000)
    np.testing.assert_allclose(g.velocity_ned(0), [1, 0, 0])
    np.testing.assert_allclose(g.velocity_ned(2_000_000), [1, 4, 0], atol=1e-12)  # peak at mid-gust
    np.testing.assert_allclose(g.velocity_ned(1_500_000), [1, 2, 0], atol=1e-12)
    np.testing.assert_allclose(g.velocity_ned(3_500_000), [1, 0, 0])


def test_turbulence_deterministic_and_sized():
    def run(seed):
        t = TurbulentWind(np.random.default_rng(seed), mean_ned=(1, 2, 0), sigma_m_s=(1.0, 0.5, 0.2), tau_s=0.5)
        return np.array([t.velocity_ned(4000 * k) for k in range(50000)])

    a, b = run(1), run(1)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, run(2))
    np.testing.assert_allclose(a.mean(axis=0), [1, 2, 0], atol=0.15)
    np.testing.assert_allclose(a.std(axis=0), [1.0, 0.5, 0.2], rtol=0.15)


def test_simulator_samples_wind_model(cfg):
    g = GustWind(gust_ned=(0, 3, 0), start_us=0, duration_us=1_000_000)
    sim = Simulator(cfg, wind=g)
    sim.advance(500_000)
    # zero-order hold: the wind in force is the one sampled at the start of the last 4 ms
    np.testing.assert_array_equal(sim.wind_ned, g.velocity_ned(496_000))
    assert sim.wind_ned[1] == pytest.approx(3.0, abs=1e-3)
    assert sim.state.on_ground  # a 3 m/s gust does not move a vehicle resting on the ground


def test_as_wind():
    assert as_wind(None) is None
    np.testing.assert_allclose(as_wind((1, 2, 3)).velocity_ned(0), [1, 2, 3])
    with pytest.raises(ValueError):
        ConstantWind((math.nan, 0, 0))
