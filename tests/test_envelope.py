"""The feasible set S: Algorithm 1's grid, its boundary, the largest square, the diagonal bisection,
and the ``tiltsil envelope`` CLI contract (one JSON object, one-line errors, atomic outputs)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from tiltsil.allocator import envelope as env
from tiltsil.allocator.feasibility import required_chi
from tiltsil.app.cli import main
from tiltsil.config import load_vehicle


@pytest.fixture(scope="module")
def pil_summary(pil):
    return env.summarize(pil)


def test_grid_shape_and_mirror(pil, pil_summary):
    g = pil_summary.grid
    assert g.chi.shape == (181, 181) and g.angles_deg[0] == -90 and g.angles_deg[-1] == 90
    assert g.evaluated == 91 * 91
    # mirrored entries equal a direct evaluation at negative angles
    rng = np.random.default_rng(5)
    for i, j in rng.integers(0, 181, (30, 2)):
        direct = required_chi(pil, math.radians(g.angles_deg[i]), math.radians(g.angles_deg[j]))
        assert float(direct) == g.chi[i, j]


def test_tight_grid_is_computed_in_full(pil):
    g = env.compute_grid(pil, step_deg=10.0, vertices="tight")
    assert g.evaluated == 19 * 19


def test_paper_pil_diagonal_limit(pil, pil_summary):
    d = pil_summary.diagonal_deg
    assert abs(d - 61.1321) < 0.1
    lim = pil.rotor.max_thrust_to_weight
    # bisection resolved to better than 1e-6 deg on the exact margin
    assert required_chi(pil, math.radians(d), math.radians(d)) <= lim
    d2 = d + 1e-6
    assert required_chi(pil, math.radians(d2), math.radians(d2)) > lim
    assert pil_summary.antidiagonal_deg == pytest.approx(d, abs=1e-9)


def test_paper_pil_square_and_axes(pil_summary):
    s = pil_summary
    assert s.max_square_deg == 61.0
    assert s.max_square_exact_deg == pytest.approx(s.diagonal_deg, abs=2e-6)
    # the '+' layout is symmetric under x <-> y: roll and pitch axis limits coincide
    assert s.max_theta_deg_at_phi0 == pytest.approx(s.max_phi_deg_at_theta0, abs=1e-9)
    assert 0.5 < s.feasible_fraction < 0.7


def test_boundary_points(pil_summary):
    g, b = pil_summary.grid, pil_summary.boundary
    assert len(b) > 100
    for phi, theta in b[::7]:
        i, j = g.index(phi), g.index(theta)
        assert g.feasible[i, j]
        nb = [(i + di, j + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)) if 0 <= i + di < 181 and 0 <= j + dj < 181]
        assert any(not g.feasible[p] for p in nb)
    # symmetric about both axes (Fig. 1)
    pts = {tuple(p) for p in b.tolist()}
    assert all((-p, t) in pts and (p, -t) in pts for p, t in pts)


def test_literal_algorithm1_is_degenerate(pil_summary):
    """Algorithm 1 as printed breaks at the first violation: theta = -90 is always infeasible, so it
    only ever records (phi - q, -90) -- why tiltsil implements the text's intent instead."""
    lit = env.algorithm1_literal(pil_summary.grid)
    assert len(lit) == 180 and np.all(lit[:, 1] == -90.0)


def test_inhouse_envelope(hw):
    s = env.summarize(hw)
    assert s.diagonal_deg == pytest.approx(34.178, abs=1e-3)
    assert s.max_square_deg == 34.0
    assert np.isinf(s.grid.chi).any()  # f_v >= 0 alone rules attitudes out


def test_min_thrust_config_everything_feasible():
    cfg = load_vehicle("configs/paper_min_thrust.toml")
    g = env.compute_grid(cfg)
    assert g.feasible_fraction == 1.0
    assert np.max(g.chi) <= 0.57


def test_bad_step(pil):
    from tiltsil.errors import TiltsilError

    with pytest.raises(TiltsilError):
        env.compute_grid(pil, step_deg=7.0)


# ---------------------------------------------------------------- CLI
def _json(capsys, argv):
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    return json.loads(out)


def test_cli_grid_json_and_files(capsys, tmp_path):
    d = _json(capsys, ["envelope", "grid", "--config", "configs/paper_pil.toml", "--out", str(tmp_path), "--json"])
    for k in ("max_theta_deg_at_phi0", "max_phi_deg_at_theta0", "max_square_deg", "feasible_fraction"):
        assert k in d
    assert d["max_square_deg"] == 61.0
    names = {p.name for p in tmp_path.iterdir()}
    assert {"envelope_grid.csv", "envelope_boundary.csv", "fig1_envelope.png"} <= names
    assert not [n for n in names if n.endswith(".tmp")]
    assert len((tmp_path / "envelope_grid.csv").read_text().splitlines()) == 181 * 181 + 1


def test_cli_check_json(capsys):
    d = _json(capsys, ["envelope", "check", "--config", "configs/paper_pil.toml", "--phi", "61", "--theta", "-61",
                       "--json"])
    assert d["feasible"] is True and d["binding_rotor"] in (1, 2, 3, 4) and d["margin"] > 0
    d = _json(capsys, ["envelope", "check", "--config", "configs/inhouse_hw.toml", "--phi", "40", "--theta", "40",
                       "--json"])
    assert d["feasible"] is False and d["chi"] is None  # inf -> null in strict JSON


def test_cli_check_table(capsys):
    assert main(["envelope", "check", "--config", "configs/paper_pil.toml", "--phi", "10", "--theta", "20"]) == 0
    out = capsys.readouterr().out
    assert "FEASIBLE" in out and "binding_wrench" in out


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["check", "--config", "configs/paper_pil.toml", "--phi", "91", "--theta", "0"], "out of range"),
        (["check", "--config", "configs/paper_pil.toml", "--phi", "x", "--theta", "0"], "expected a number"),
        (["check", "--config", "configs/paper_pil.toml", "--phi", "inf", "--theta", "0"], "finite"),
        (["grid", "--config", "configs/nope.toml"], "no such vehicle config"),
        (["grid"], "--config"),
        (["grid", "--config", "configs/paper_pil.toml", "--vertices", "all"], "--vertices"),
        (["grid", "--config", "configs/paper_pil.toml", "--method", "mosek"], "--method"),
        (["disturbance", "--config", "configs/paper_pil.toml", "--d", "-0.1"], ">= 0"),
        (["disturbance", "--config", "configs/paper_pil.toml", "--wind-reading", "x"], "--wind-reading"),
    ],
)
def test_cli_bad_input_one_line(capsys, argv, msg):
    assert main(["envelope", *argv]) == 2
    cap = capsys.readouterr()
    assert cap.out == ""
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tiltsil: error:") and msg in lines[0]


def test_bad_config_file(capsys, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(Path("configs/paper_pil.toml").read_text().replace("mass_kg = 2.1", "mass_kg = -2.1"))
    assert main(["envelope", "grid", "--config", str(bad)]) == 2
    assert "mass_kg" in capsys.readouterr().err


def test_atomic_write_survives_interrupt(tmp_path, monkeypatch):
    from tiltsil.allocator import plots

    target = tmp_path / "x.csv"
    plots.write_csv(target, ["a"], [[1.0]])
    before = target.read_text()

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        plots.write_csv(target, ["a"], [[2.0]])
    assert target.read_text() == before
    assert [p.name for p in tmp_path.iterdir()] == ["x.csv"]
