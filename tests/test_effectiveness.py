"""Eq. (10): the allocator's matrix is the simulator's force/moment kernel, and equals the paper."""

from pathlib import Path

import numpy as np
import pytest

from tiltsil.allocator.model import build_model
from tiltsil.config import load_vehicle
from tiltsil.vehicle_model.rotor_geometry import effectiveness_matrix

ROOT = Path(__file__).resolve().parents[1]


def paper_eq10(l, k):
    """M exactly as printed in eq. (10) (k = k_m / k_f)."""
    return np.array(
        [
            [-1, 0, -1, 0, 0, 0, 0, 0],
            [0, 0, 0, 0, 1, 0, 1, 0],
            [0, -1, 0, -1, 0, -1, 0, -1],
            [k, -l, k, l, 0, 0, 0, 0],
            [0, 0, 0, 0, k, l, k, -l],
            [l, k, -l, k, l, -k, -l, -k],
        ],
        dtype=float,
    )


@pytest.mark.parametrize("name", ["paper_pil", "inhouse_hw"])
def test_matrix_is_eq10_and_the_python_model(name):
    cfg = load_vehicle(ROOT / "configs" / f"{name}.toml")
    m = build_model(cfg)
    l, k = cfg.airframe.arm_length_m, cfg.rotor.km_over_kf_m
    np.testing.assert_allclose(m.M, paper_eq10(l, k), atol=1e-12)
    np.testing.assert_allclose(m.M, effectiveness_matrix(m.geom), atol=1e-12)
    # (rank, det(M M^T) and M f vs the rotor-by-rotor wrench: tests/test_feasibility.py)


def test_other_geometry_scales_as_the_closed_form(tmp_path):
    text = (ROOT / "configs" / "paper_pil.toml").read_text()
    text = text.replace("arm_length_m = 0.22 ", "arm_length_m = 0.31 ").replace("km_over_kf_m = 0.038 ", "km_over_kf_m = 0.017 ")
    p = tmp_path / "v.toml"
    p.write_text(text)
    m = build_model(load_vehicle(p))
    np.testing.assert_allclose(m.M, paper_eq10(0.31, 0.017), atol=1e-12)


def test_null_space_structure_used_by_the_fast_solver():
    m = build_model(load_vehicle(ROOT / "configs" / "paper_pil.toml"))
    np.testing.assert_allclose(m.M @ m.n_a, 0, atol=1e-12)
    np.testing.assert_allclose(m.M @ m.n_b, 0, atol=1e-12)
    assert np.all(m.n_a[1::2] == 0.0)  # f_v independent of a
    assert abs(m.n_a @ m.n_b) < 1e-12

