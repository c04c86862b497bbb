"""Sensor units, rates, delay and noise statistics (vehicle_model.sensors, vehicle_model.geodesy)."""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from tiltsil.config import load_vehicle
from tiltsil.frames import euler_to_quat, quat_to_dcm
from tiltsil.vehicle_model.geodesy import (
    Home,
    decimal_year,
    geodetic_to_ned,
    home_from_config,
    magnetic_field_ned_gauss,
    ned_to_geodetic,
    ned_to_geodetic_pymap3d,
)
from tiltsil.vehicle_model.sensors import DEFAULT_UTC_EPOCH_US, SensorSuite, isa_altitude_m, isa_pressure_pa
from tiltsil.vehicle_model.simulator import Simulator
from tiltsil.vehicle_model.state import VehicleState

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.fixture(scope="module")
def cfg():
    return load_vehicle(CONFIGS / "paper_pil.toml")


def replace(cfg, **sections):
    parts = {name: dataclasses.replace(getattr(cfg, name), **kw) for name, kw in sections.items()}
    return dataclasses.replace(cfg, **parts)


def quiet(cfg, **env):
    """Noise-free sensors (baro keeps a tiny noise: it must be > 0)."""
    s = dict(gyro_noise_density=0.0, accel_noise_density=0.0, mag_noise_density=0.0, baro_noise_pa=1e-9,
             gps_horizontal_sigma_m=0.0, gps_vertical_sigma_m=0.0, gps_velocity_sigma_m_s=0.0)
    return replace(cfg, sensors=s, environment=env) if env else replace(cfg, sensors=s)


def state(t_us, pos=(0, 0, 0), vel=(0, 0, 0), quat=(1, 0, 0, 0), omega=(0, 0, 0), sf=(0, 0, -9.8)):
    f = lambda v: np.array(v, dtype=float)
    return VehicleState(t_us, f(pos), f(vel), f(quat), f(omega), np.zeros(4), np.zeros(4), False, f(sf))


# ------------------------------------------------------------------ barometer
def test_baro_sea_level_isa(cfg):
    c = replace(cfg, environment=dict(home_alt_m=0.0))
    suite = SensorSuite(c, np.random.default_rng(0))
    b = suite.sample(state(0)).baro
    assert b.abs_pressure_hpa == pytest.approx(1013.25, abs=0.1)  # 1 Pa noise = 0.01 hPa
    assert b.temperature_c == pytest.approx(15.0, abs=1e-9)
    assert b.pressure_alt_m == pytest.approx(0.0, abs=1.0)


def test_baro_isa_at_altitude(cfg):
    c = quiet(cfg)
    suite = SensorSuite(c, np.random.default_rng(0))
    b = suite.sample(state(0, pos=(0, 0, -12.0))).baro
    h = c.environment.home_alt_m + 12.0
    p = 101325.0 * (1 - 0.0065 * h / 288.15) ** 5.256  # independent ISA
    assert b.abs_pressure_hpa == pytest.approx(p / 100.0, rel=1e-7)
    assert b.temperature_c == pytest.approx(15.0 - 0.0065 * h, abs=1e-6)
    assert b.pressure_alt_m == pytest.approx(h, abs=1e-3)
    assert isa_altitude_m(isa_pressure_pa(h)) == pytest.approx(h, abs=1e-6)


def test_baro_noise_is_present_and_sized(cfg):
    suite = SensorSuite(cfg, np.random.default_rng(1))
    p = [suite.sample(state(20_000 * k)).baro.abs_pressure_hpa * 100.0 for k in range(4000)]
    assert np.std(p) == pytest.approx(cfg.sensors.baro_noise_pa, rel=0.05)


# ------------------------------------------------------------------ magnetometer
def test_mag_field_magnitude_and_rotation(cfg):
    suite = SensorSuite(quiet(cfg), np.random.default_rng(0))
    b_ned = suite.mag_field_ned_gauss
    assert 0.3 < np.linalg.norm(b_ned) < 0.6
    assert b_ned[2] > 0 and b_ned[0] > 0  # northern hemisphere: points north and down
    m0 = suite.sample(state(0)).mag
    np.testing.assert_allclose(m0, b_ned, atol=1e-15)
    # yaw 90 deg (nose east): body x = east, body y = south
    m = suite.sample(state(10_000, quat=euler_to_quat(0.0, 0.0, math.pi / 2))).mag
    np.testing.assert_allclose(m, [b_ned[1], -b_ned[0], b_ned[2]], atol=1e-12)


def test_mag_declination_zurich_plausible(cfg):
    b = magnetic_field_ned_gauss(47.397742, 8.545594, 488.0, decimal_year(DEFAULT_UTC_EPOCH_US))
    decl = math.degrees(math.atan2(b[1], b[0]))
    incl = math.degrees(math.atan2(b[2], math.hypot(b[0], b[1])))
    assert 1.0 < decl < 6.0  # ~ +3.5 deg east in 2025
    assert 60.0 < incl < 66.0


def test_decimal_year():
    assert decimal_year(DEFAULT_UTC_EPOCH_US) == pytest.approx(2025.0, abs=1e-12)


# ------------------------------------------------------------------ GPS / geodesy
def test_gps_at_origin_is_home(cfg):
    c = quiet(cfg)
    suite = SensorSuite(c, np.random.default_rng(0))
    g = suite.sample(state(0)).gps
    e = c.environment
    assert g.lat_deg_e7 == round(e.home_lat_deg * 1e7)
    assert g.lon_deg_e7 == round(e.home_lon_deg * 1e7)
    assert g.alt_mm == round(e.home_alt_m * 1000)
    assert (g.fix_type, g.satellites) == (3, 10)
    assert g.time_utc_us == DEFAULT_UTC_EPOCH_US
    assert (g.eph_cm, g.epv_cm) == (1, 1)  # zero sigma -> floor of 1 cm


def test_geodesy_ellipsoidal_not_flat(cfg):
    home = home_from_config(cfg)
    lat, lon, alt = ned_to_geodetic(home, (1000.0, 0.0, 0.0))
    # independent: WGS-84 meridian radius of curvature M = a (1 - e^2) / (1 - e^2 sin^2 phi)^1.5
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    phi = math.radians(home.lat_deg)
    M = a * (1 - e2) / (1 - e2 * math.sin(phi) ** 2) ** 1.5
    assert math.radians(lat - home.lat_deg) * (M + home.alt_m) == pytest.approx(1000.0, rel=1e-5)
    assert lon == pytest.approx(home.lon_deg, abs=1e-12)
    # the tangent plane rises above the curved ellipsoid by ~ d^2 / (2 R) = 8 cm at 1 km
    assert alt == pytest.approx(home.alt_m + 1000.0**2 / (2 * 6.37e6), abs=0.01)
    np.testing.assert_allclose(geodetic_to_ned(home, lat, lon, alt), [1000.0, 0.0, 0.0], atol=1e-6)


def test_fast_geodetic_equals_pymap3d():
    rng = np.random.default_rng(0)
    for home in (Home(47.397742, 8.545594, 488.0), Home(0.0, 0.0, 0.0), Home(-33.9, 151.2, 50.0), Home(78.2, 15.6, -10.0)):
        for _ in range(50):
            ned = rng.uniform(-30_000.0, 30_000.0, 3)
            ned[2] = rng.uniform(-5000.0, 100.0)
            a, b = ned_to_geodetic(home, ned), ned_to_geodetic_pymap3d(home, ned)
            assert abs(a[0] - b[0]) < 1e-10 and abs(a[1] - b[1]) < 1e-10 and abs(a[2] - b[2]) < 1e-4


def test_gps_delay_rate_and_units(cfg):
    c = quiet(cfg)
    suite = SensorSuite(c, np.random.default_rng(0), utc_epoch_us=1_700_000_000_000_000)
    delay = int(c.sensors.gps_delay_s * 1e6)
    home = home_from_config(c)
    fixes = []
    for k in range(500):  # 2 s at 250 Hz, flying north-east-up at (3, 4, -1) m/s
        t = 4000 * k
        ts = t * 1e-6
        s = suite.sample(state(t, pos=(3 * ts, 4 * ts, -ts), vel=(3, 4, -1)))
        if s.gps is not None:
            fixes.append((t, s.gps))
    assert len(fixes) == 2 * int(c.sensors.gps_rate_hz)
    assert np.all(np.diff([t for t, _ in fixes]) == 1_000_000 // int(c.sensors.gps_rate_hz))
    for t, g in fixes:
        tm = max(0, t - delay)
        assert g.time_utc_us == 1_700_000_000_000_000 + tm
        lat, lon, alt = ned_to_geodetic(home, (3e-6 * tm, 4e-6 * tm, -1e-6 * tm))
        assert g.lat_deg_e7 == round(lat * 1e7) and g.lon_deg_e7 == round(lon * 1e7)
        assert g.alt_mm == round(alt * 1000)
        assert g.vel_ned_cm_s == (300, 400, -100)
        assert g.vel_cm_s == 500
        assert g.cog_cdeg == round(math.degrees(math.atan2(4, 3)) * 100)


def test_gps_noise_sized(cfg):
    suite = SensorSuite(cfg, np.random.default_rng(5))
    home = home_from_config(cfg)
    north, vel = [], []
    for k in range(3000):
        g = suite.sample(state(100_000 * k)).gps
        north.append(geodetic_to_ned(home, g.lat_deg_e7 * 1e-7, g.lon_deg_e7 * 1e-7, g.alt_mm * 1e-3)[0])
        vel.append(g.vel_ned_cm_s[0] * 0.01)
    assert np.std(north) == pytest.approx(cfg.sensors.gps_horizontal_sigma_m, rel=0.06)
    assert np.std(vel) == pytest.approx(cfg.sensors.gps_velocity_sigma_m_s, rel=0.1)  # cm quantisation


# ------------------------------------------------------------------ IMU
def test_imu_at_rest_reads_minus_g(cfg):
    sim = Simulator(cfg)
    suite = SensorSuite(cfg, np.random.default_rng(2))
    acc = []
    for _ in range(2500):
        s = suite.sample(sim.state)
        acc.append(s.accel)
        sim.advance(4000)
    np.testing.assert_allclose(np.mean(acc, axis=0), [0, 0, -cfg.environment.gravity_m_s2], atol=0.01)


def test_imu_noise_statistics(cfg):
    suite = SensorSuite(cfg, np.random.default_rng(11))
    rate = cfg.sensors.imu_rate_hz
    w_true = np.array([0.1, -0.2, 0.3])
    gy, ac = [], []
    a = float(np.linalg.norm(w_true))
    for k in range(20000):
        # a consistent rotation at w_true (the gyro reads the rotation over each interval)
        ang = a * 0.004 * k
        q = np.concatenate([[math.cos(ang / 2)], math.sin(ang / 2) * w_true / a])
        f = quat_to_dcm(q).T @ np.array([0.0, 0.0, -cfg.environment.gravity_m_s2])
        s = suite.sample(state(4000 * k, omega=w_true, quat=q, sf=f))
        gy.append(s.gyro)
        ac.append(s.accel - f)  # the noise (gravity at the mid-interval attitude differs by < 0.01 m/s^2: < 0.5 % of the std)
    gy, ac = np.array(gy), np.array(ac)
    # 20000 samples: the std's standard error is 1/sqrt(2n) = 0.5 %; 3 % is a 6-sigma band
    np.testing.assert_allclose(gy.std(axis=0), cfg.sensors.gyro_noise_density * math.sqrt(rate), rtol=0.03)
    np.testing.assert_allclose(ac.std(axis=0), cfg.sensors.accel_noise_density * math.sqrt(rate), rtol=0.03)
    np.testing.assert_allclose(gy.mean(axis=0), w_true, atol=5 * gy.std() / math.sqrt(len(gy)))


def test_gyro_bias_gauss_markov(cfg):
    c = replace(cfg, sensors=dict(gyro_noise_density=0.0, gyro_bias_sigma=0.01, gyro_bias_corr_s=0.5))
    suite = SensorSuite(c, np.random.default_rng(4))
    b = np.array([suite.sample(state(4000 * k)).gyro for k in range(50000)])  # 200 s = 400 tau
    assert np.std(b) == pytest.approx(0.01, rel=0.15)
    phi = math.exp(-1 / (250 * 0.5))
    lag1 = np.corrcoef(b[:-1, 0], b[1:, 0])[0, 1]
    assert lag1 == pytest.approx(phi, abs=0.01)


def test_sensor_rates(cfg):
    suite = SensorSuite(cfg, np.random.default_rng(0))
    counts = dict(accel=0, gyro=0, mag=0, baro=0, gps=0)
    for k in range(1000):  # sampled every 1 ms for 1 s
        s = suite.sample(state(1000 * k))
        for key in counts:
            counts[key] += getattr(s, key) is not None
    sc = cfg.sensors
    assert counts == dict(accel=sc.imu_rate_hz, gyro=sc.imu_rate_hz, mag=sc.mag_rate_hz, baro=sc.baro_rate_hz, gps=sc.gps_rate_hz)


def test_time_must_not_go_backwards(cfg):
    suite = SensorSuite(cfg, np.random.default_rng(0))
    suite.sample(state(8000))
    with pytest.raises(ValueError):
        suite.sample(state(4000))


# ------------------------------------------------------------------ determinism
def test_same_seed_same_sensor_stream(cfg):
    def run(seed):
        sim = Simulator(cfg)
        suite = SensorSuite(cfg, np.random.default_rng(seed))
        w = math.sqrt(cfg.weight_n / (4 * cfg.kf)) * 1.05
        sim.command([w] * 4, [0.05, -0.05, 0.02, 0.0])
        out = []
        for _ in range(500):
            s = suite.sample(sim.state)
            out.append(repr(s))
            sim.advance(4000)
        return out

    a, b, c = run(3), run(3), run(4)
    assert a == b
    assert a != c
