"""Dryden turbulence (MIL-F-8785C / MIL-HDBK-1797 low-altitude model), checked against its own
closed forms: the scale lengths and intensities, the variance and the PSD (Welch estimate of a
long simulated record), and seeded determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tiltsil.vehicle_model.wind import FT, DrydenWind, dryden_low_altitude, dryden_psd


def test_low_altitude_parameters_match_the_handbook_formulas():
    # h = 100 ft, W20 = 30 kt (moderate): L_w = 100 ft, L_u = 100 / (0.177 + 0.0823)^1.2 ft, sigma_w = 3 kt
    (lu, lv, lw), (su, sv, sw) = dryden_low_altitude(100 * FT, 30 * 0.514444)
    assert lw == pytest.approx(100 * FT)
    assert lu == lv == pytest.approx(100 / 0.2593**1.2 * FT, rel=1e-9)  # 505.2 ft
    assert lu / FT == pytest.approx(505.17, abs=0.01)
    assert sw == pytest.approx(0.1 * 30 * 0.514444)
    assert su == sv == pytest.approx(sw / 0.2593**0.4, rel=1e-9)  # sigma_u / sigma_w = 1.716
    assert su / sw == pytest.approx(1.716, abs=1e-3)
    # below 10 ft the 10 ft values are used
    assert dryden_low_altitude(0.5, 5.0) == dryden_low_altitude(10 * FT, 5.0)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_variance_and_psd_match_the_dryden_spectra(axis):
    from scipy.signal import welch

    v = 20.0  # fast airspeed: T = L/V ~ 1-3 s, so a 2000 s record holds ~1000 correlation times
    w = DrydenWind(np.random.default_rng(7), mean_ned=(v, 0.0, 0.0), w20_m_s=8.0, altitude_m=15.0, period_us=4000)
    n = 500_000
    rec = np.empty(n)
    for k in range(n):
        rec[k] = w.velocity_ned(k * 4000)[axis]
    rec -= (v, 0.0, 0.0)[axis]
    sigma, scale = w.sigma_m_s[axis], w.scale_m[axis]
    assert rec.std() == pytest.approx(sigma, rel=0.05)
    f, p = welch(rec, fs=250.0, nperseg=16384)
    om = 2 * np.pi * f
    ana = dryden_psd(om, sigma, scale, v, "u" if axis == 0 else "v")
    band = (f > 0.05) & (f < 5.0)
    ratio = (p / (2 * np.pi))[band] / ana[band]  # Welch's one-sided PSD per Hz -> per rad/s
    assert np.median(ratio) == pytest.approx(1.0, abs=0.05)
    # averaged over octaves the estimate follows the shape within 15 %
    for lo in (0.05, 0.1, 0.2, 0.4, 0.8, 1.6):
        sel = (f >= lo) & (f < 2 * lo)
        assert np.mean((p / (2 * np.pi))[sel]) / np.mean(ana[sel]) == pytest.approx(1.0, abs=0.15), lo
    # the analytic PSD integrates to sigma^2 (the spectra's own normalisation)
    x = np.linspace(0, 2000, 2_000_001)
    assert np.trapezoid(dryden_psd(x, sigma, scale, v, "u" if axis == 0 else "w"), x) == pytest.approx(sigma**2, rel=2e-3)


def test_components_follow_the_mean_wind_direction_and_the_seed():
    a = DrydenWind(np.random.default_rng(1), mean_ned=(0.0, 3.0, 0.0), w20_m_s=5.0)
    b = DrydenWind(np.random.default_rng(1), mean_ned=(0.0, 3.0, 0.0), w20_m_s=5.0)
    c = DrydenWind(np.random.default_rng(2), mean_ned=(0.0, 3.0, 0.0), w20_m_s=5.0)
    ta = np.array([a.velocity_ned(k * 4000) for k in range(2000)])
    tb = np.array([b.velocity_ned(k * 4000) for k in range(2000)])
    tc = np.array([c.velocity_ned(k * 4000) for k in range(2000)])
    assert np.array_equal(ta, tb) and not np.array_equal(ta, tc)
    # the mean wind blows east: u (along it) is the east component, v the (negative) north one
    u = a.components()
    assert a.velocity_ned(2000 * 4000 - 1) == pytest.approx(np.array([-u[1], 3.0 + u[0], u[2]]))
    assert a.airspeed_m_s == 3.0 and DrydenWind(np.random.default_rng(1)).airspeed_m_s == 1.0


def test_a_dryden_mission_flies_compiled_and_seeds_differ():
    from pathlib import Path
    import tomllib

    from tiltsil.missions.runner import fly
    from tiltsil.missions.schema import load_mission, mission_from_dict

    base = load_mission("pil_beta61")
    d = tomllib.loads(Path(base.source).read_text())
    d["duration_limit_s"] = 10.0
    d["wind"] = {"velocity_ned_m_s": [1.0, 0.0, 0.0], "turbulence": "dryden", "dryden_w20_m_s": 3.0}
    out = []
    for seed in (1, 2):
        d["wind"]["seed"] = seed
        m = mission_from_dict(d, source=base.source, base_dir=Path(base.source).parent)
        assert m.wind.design_speed_m_s == pytest.approx(1.0 + 2 * dryden_low_altitude(5.0, 3.0)[1][0])
        out.append(fly(m, None, plots=False, record=False).summary.max_position_error_m)
    assert out[0] != out[1]
    ref = fly(m, None, plots=False, record=False, fast=False).summary.max_position_error_m
    assert ref == out[1]  # the compiled loop flies the same Dryden flight bit for bit
    assert math.isfinite(ref)
