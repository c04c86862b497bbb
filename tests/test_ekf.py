"""The error-state EKF (autopilot.ekf) against independent truth: closed-form trajectories
(tests/_ekf_truth.py) through the real sensor models, at any attitude, on the shipped vehicle
and on a config of this test's own (tests/ekf_configs/heavy_noisy.toml: other rates, noise,
biases, GPS delay, home in the southern hemisphere)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from tiltsil.autopilot import ekf as K
from tiltsil.autopilot.ekf import triad
from tiltsil.config import load_vehicle
from tiltsil.frames import euler_to_quat, quat_to_dcm
from tiltsil.vehicle_model import sensor_sampling as ss

from _ekf_truth import Trajectory, att_error_rad, run

ROOT = Path(__file__).resolve().parents[1]
PIL = load_vehicle(ROOT / "configs" / "paper_pil.toml")
HEAVY = load_vehicle(Path(__file__).parent / "ekf_configs" / "heavy_noisy.toml")
ATTITUDES = {
    "level_yaw170": (0.0, 0.0, math.radians(170)),
    "pitch90": (0.3, math.pi / 2, 1.0),
    "inverted": (math.pi, 0.2, -2.5),
    "roll61_pitch61": (math.radians(61), math.radians(61), 0.7),
}


def _with_sensors(cfg, **kw):
    return dataclasses.replace(cfg, sensors=dataclasses.replace(cfg.sensors, **kw))


def test_triad_exact_at_any_attitude():
    """Noise-free gravity and field: TRIAD returns the attitude exactly (no Euler angles)."""
    m_ned = np.array([0.21, 0.01, 0.43])
    rng = np.random.default_rng(3)
    for _ in range(200):
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        R = quat_to_dcm(q)
        f = R.T @ np.array([0.0, 0.0, -9.8])
        qe = triad(f, R.T @ m_ned, m_ned)
        assert np.linalg.norm(att_error_rad(qe, q)) < 1e-9


# a still vehicle cannot tell a horizontal accelerometer bias from a tilt (|b_a|/g rad): the
# alignment test runs HEAVY's noise, rates and delay without the biases
HEAVY_UNBIASED = _with_sensors(HEAVY, gyro_bias_sigma=0.0, accel_bias_sigma=0.0)


@pytest.mark.parametrize("cfg", [PIL, HEAVY_UNBIASED], ids=["paper_pil", "heavy_noisy"])
@pytest.mark.parametrize("name", list(ATTITUDES))
def test_static_alignment_recovers_known_attitude(cfg, name):
    q0 = euler_to_quat(*ATTITUDES[name])
    f, r = run(cfg, Trajectory(q0, t_move=1e9), 6.0, seed=4)
    first = np.argmax(r[:, -1] > 0)  # ready
    assert r[first, 0] < 1.0, "ready within a second of a still vehicle"
    err0 = np.degrees(np.linalg.norm(r[first, 1:4]))
    assert err0 < 3.0
    sd = np.sqrt(r[-1, 10:13])
    err = r[-1, 1:4]
    assert np.degrees(np.linalg.norm(err)) < 1.0
    assert np.all(np.abs(err) < 4 * sd)  # and the filter knows how well it knows it


def test_constant_biases_converge():
    """Constant gyro and accelerometer biases (corr time >> flight) on a rotating, moving
    vehicle: the estimates converge to the true biases."""
    cfg = _with_sensors(HEAVY, gyro_bias_corr_s=1e7, accel_bias_corr_s=1e7, gyro_bias_sigma=0.02, accel_bias_sigma=0.2)
    traj = Trajectory(euler_to_quat(0.2, -0.3, 1.0), t_move=1.0, omega=(0.3, -0.25, 0.4), amp=3.0, w=0.4)
    truth = {}

    def hook(t, so, suite):
        truth["bg"], truth["ba"] = suite.gyro_bias, suite.accel_bias

    f, r = run(cfg, traj, 90.0, seed=2, hook=hook)
    assert np.linalg.norm(truth["bg"]) > 0.01 and np.linalg.norm(truth["ba"]) > 0.1
    sd_g = np.sqrt(np.diag(f.P)[K.E_BG:K.E_BG + 3])
    sd_a = np.sqrt(np.diag(f.P)[K.E_BA:K.E_BA + 3])
    assert np.all(np.abs(f.gyro_bias - truth["bg"]) < np.maximum(4 * sd_g, 1e-3))
    assert np.all(np.abs(f.accel_bias - truth["ba"]) < np.maximum(4 * sd_a, 0.02))
    assert np.linalg.norm(f.gyro_bias - truth["bg"]) < 0.1 * np.linalg.norm(truth["bg"])
    assert np.linalg.norm(f.accel_bias - truth["ba"]) < 0.2 * np.linalg.norm(truth["ba"])


@pytest.mark.parametrize("cfg", [PIL, HEAVY], ids=["paper_pil", "heavy_noisy"])
def test_nees_within_chi_square_bounds(cfg):
    """Monte Carlo over seeds: the mean NEES of (attitude, velocity, position) at each time is
    chi^2(9 M)/M distributed for a consistent filter; its time average lies in the two-sided
    95 % bounds and >= 70 % of the instants do."""
    M = 12
    traj = Trajectory(euler_to_quat(0.4, 1.2, -0.5), t_move=1.0, omega=(0.2, -0.3, 0.25), amp=2.0, w=0.5)
    nees = np.array([run(cfg, traj, 20.0, seed=100 + s)[1][:, -2] for s in range(M)])
    t = np.arange(nees.shape[1])
    nees = nees[:, t > t.size // 4]  # after the start-up transient
    mean = nees.mean(axis=0)
    lo, hi = chi2.ppf(0.025, 9 * M) / M, chi2.ppf(0.975, 9 * M) / M
    assert lo <= float(mean.mean()) <= hi, (float(mean.mean()), lo, hi)
    assert np.mean((mean >= lo) & (mean <= hi)) >= 0.7  # (a consistent filter: 0.95; instants are correlated)


def test_gate_rejects_a_50_m_gps_jump():
    traj = Trajectory(euler_to_quat(0.1, 0.2, 0.3), t_move=1.0, omega=(0.0, 0.0, 0.1), amp=2.0, w=0.3)

    def glitch(t, so, suite):
        if 20e6 <= t < 23e6 and so[ss.SO_HAS_GPS]:
            so[ss.SO_GPS_POS] += 50.0

    f0, r0 = run(PIL, traj, 30.0, seed=7)
    f, r = run(PIL, traj, 30.0, seed=7, hook=glitch)
    n_glitch = 30  # 3 s at 10 Hz
    assert f.counts()["gps_pos_rejected"] - f0.counts()["gps_pos_rejected"] == n_glitch
    assert f.counts()["gps_resets"] == 0
    during = (r[:, 0] >= 20) & (r[:, 0] < 24)
    assert np.max(np.linalg.norm(r[during, 7:10], axis=1)) < 1.0  # never pulled towards the jump
    assert np.max(r[during, -2]) < chi2.ppf(0.9999, 9)


def test_persistent_gps_offset_resets_after_the_timeout():
    """A jump that stays (a new GPS solution) is rejected for EKF2's reset timeout, then the
    position resets to GPS (counted)."""
    traj = Trajectory(euler_to_quat(0.0, 0.0, 0.3), t_move=1e9)

    def offset(t, so, suite):
        if t >= 10e6 and so[ss.SO_HAS_GPS]:
            so[ss.SO_GPS_POS + 1] += 50.0

    f, r = run(PIL, traj, 20.0, seed=1, hook=offset)
    assert f.counts()["gps_resets"] == 1
    assert abs(f.position_ned[1] - 50.0) < 1.0


@pytest.mark.parametrize("cfg", [PIL, HEAVY], ids=["paper_pil", "heavy_noisy"])
def test_gps_outage_dead_reckoning(cfg):
    """No GPS for 10 s: the horizontal position covariance grows monotonically (a heading fusion
    may take off < 0.1 % through the yaw-position correlation it has built), the error stays
    within its 3-sigma bound (and bounded), and the filter re-converges once GPS is back."""
    traj = Trajectory(euler_to_quat(0.3, 0.4, 2.0), t_move=1.0, omega=(0.1, 0.1, -0.2), amp=2.0, w=0.4)

    def outage(t, so, suite):
        if 20e6 <= t < 30e6:
            so[ss.SO_HAS_GPS] = 0.0

    f, r = run(cfg, traj, 40.0, seed=3, hook=outage)
    out = (r[:, 0] >= 20.05) & (r[:, 0] < 30)
    var_n = r[out, 10 + K.E_P]
    var_e = r[out, 10 + K.E_P + 1]
    for v in (var_n, var_e):
        assert np.all(np.diff(v) >= -1e-3 * v[:-1])
        assert np.all(v[250::250] > v[:-250:250])  # and grows over every second
    assert var_n[-1] > 4 * var_n[0]
    err_h = np.abs(r[out, 7:9])
    assert np.all(err_h <= 3 * np.sqrt(np.stack([var_n, var_e], axis=1)) + 0.05)
    assert np.max(err_h) < 10.0
    after = r[:, 0] > 35
    assert np.max(np.linalg.norm(r[after, 7:9], axis=1)) < 4 * np.sqrt(cfg.sensors.gps_horizontal_sigma_m**2 + 0.01)


def test_magnetometer_disturbance_is_gated():
    traj = Trajectory(euler_to_quat(0.2, 0.1, 1.0), t_move=1e9)

    def disturbance(t, so, suite):
        if 10e6 <= t < 12e6 and so[ss.SO_HAS_MAG]:
            so[ss.SO_MAG:ss.SO_MAG + 3] += np.array([0.0, 0.25, 0.0])  # a motor's field, gauss FRD

    f0, _ = run(PIL, traj, 20.0, seed=5)
    f, r = run(PIL, traj, 20.0, seed=5, hook=disturbance)
    assert f.counts()["mag_rejected"] - f0.counts()["mag_rejected"] >= 190  # ~all of 2 s at 100 Hz
    assert np.degrees(np.max(np.linalg.norm(r[r[:, 0] > 5, 1:4], axis=1))) < 1.0


@pytest.mark.parametrize("name", ["pitch90", "inverted", "roll61_pitch61"])
def test_accurate_while_rotating_at_any_attitude(name):
    traj = Trajectory(euler_to_quat(*ATTITUDES[name]), t_move=1.0, omega=(0.15, -0.25, 0.35), amp=3.0, w=0.5)
    f, r = run(HEAVY, traj, 40.0, seed=9)
    m = r[:, 0] > 5
    att = np.degrees(np.linalg.norm(r[m, 1:4], axis=1))
    assert np.sqrt(np.mean(att**2)) < 1.0
    assert np.sqrt(np.mean(np.sum(r[m, 7:10] ** 2, axis=1))) < 0.5
    assert f.counts()["gps_resets"] == 0
