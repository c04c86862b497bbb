"""Campaign outputs tried as a new user (issue 15 §3): the spreads and median, a failed case
exits non-zero and shows its error, a non-grid design is drawn as a scatter with rounded labels,
a resume with nothing left starts no cluster, designs are lazy and equal to the full draw."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from tiltsil.app.cli import main
from tiltsil.campaigns import engine, report
from tiltsil.campaigns.spec import design_point, load_campaign


def test_percentiles_are_numpys_linear_and_the_even_median_is_the_mean_of_the_middle_two():
    assert report.percentile([4.0, 1.0, 3.0, 2.0], 50) == 2.5
    x = list(np.random.default_rng(1).normal(size=37))
    for q in (0, 5, 25, 50, 75, 95, 100):
        assert report.percentile(x, q) == pytest.approx(float(np.percentile(x, q)), abs=1e-12)
    s = report.spread([1.0, 2.0, float("nan"), 3.0, 4.0])
    assert s["n"] == 4 and s["p50"] == 2.5 and s["std"] == pytest.approx(np.std([1, 2, 3, 4], ddof=1))
    lo, hi = report.wilson(180, 200)
    assert lo == pytest.approx(0.8506, abs=1e-3) and hi == pytest.approx(0.9342, abs=1e-3)  # Wilson 1927, z = 1.96


def _campaign(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "c.toml"
    p.write_text('name = "c"\nkind = "flight"\nmission = "pil_beta61"\n' + text)
    return p


def _rows(c, fail: set = frozenset()) -> list[dict]:
    rows = []
    rng = np.random.default_rng(0)
    for case in c.cases:
        r = {"key": case.key, "case": case.index, **{f"axis.{k}": v for k, v in case.point.items()}}
        if case.index in fail:
            r.update(status="error", error=f"ConfigError: case {case.index} | exploded\nsecond line", wall_s=0.1, worker="w")
        else:
            r.update(status="ok", error="", verdict="tracked" if case.index % 3 else "not_tracked", wall_s=0.1, worker="w",
                     max_attitude_error_deg=float(case.index), max_position_error_m=float(rng.uniform(0.1, 0.2)),
                     envelope_margin_min=-0.005, max_thrust_ratio=0.9, saturated_s=0.0)
        rows.append(r)
    return rows


def _write_parts(out: Path, rows: list[dict]) -> None:
    engine._write_part(out, rows, 0)


def test_resume_of_a_finished_campaign_starts_no_cluster_and_a_failed_case_exits_1(tmp_path, capsys, monkeypatch):
    c = load_campaign(_campaign(tmp_path, "[axes]\nseed = { start = 1, stop = 6 }\n"))
    out = tmp_path / "out"
    _write_parts(out, _rows(c, fail={4}))

    def no_cluster(*a, **k):
        raise AssertionError("a resume with nothing to run opened a Dask client")

    monkeypatch.setattr(engine, "open_client", no_cluster)
    code = main(["campaign", "run", str(tmp_path / "c.toml"), "--out", str(out), "--json"])
    cap = capsys.readouterr()
    res = json.loads(cap.out)
    assert code == 1, cap.err
    assert res["ran"] == 0 and res["skipped"] == 6 and res["failed_total"] == 1
    assert "case 4 (error): ConfigError: case 4 | exploded second line" in res["errors"][0]
    summary = (out / "summary.md").read_text()
    assert "## Failed cases (1)" in summary and "case 4 \\| exploded second line" in summary
    assert res["tracked"]["k"] == 3 and res["tracked"]["n"] == 6  # cases 1, 2, 5 tracked; 0, 3 not; 4 failed
    assert "fraction tracked: 3/6 = 0.500" in summary
    # without --json the error is on stderr too
    code = main(["campaign", "run", str(tmp_path / "c.toml"), "--out", str(out), "--no-plots"])
    err = capsys.readouterr().err
    assert code == 1 and "failed: case 4 (error): ConfigError" in err and "Traceback" not in err


def test_summary_reports_spreads_with_the_true_median(tmp_path):
    c = load_campaign(_campaign(tmp_path, "[axes]\nseed = { start = 1, stop = 4 }\n"))
    rows = _rows(c)
    st = engine.RunStats(total=4, skipped=4)
    rep = report.write_outputs(c, rows, tmp_path, st, plots=False)
    line = next(ln for ln in (tmp_path / "summary.md").read_text().splitlines() if ln.startswith("| max_attitude_error_deg |"))
    cells = [x.strip() for x in line.strip("|").split("|")]
    assert cells[:3] == ["max_attitude_error_deg", "4", "1.5"]  # n, mean of 0..3
    assert cells[7] == "1.5"  # the median of 0, 1, 2, 3 (the upper median would say 2)
    assert rep["spreads"]["max_attitude_error_deg"]["p50"] == 1.5


def test_lhs_design_is_a_scatter_with_rounded_labels(tmp_path):
    c = load_campaign(_campaign(tmp_path, 'design = "lhs"\nsamples = 40\nseed = 3\n[axes]\nwind_mean_m_s = { low = 0.0, high = 3.0 }\n'
                                          'beta_deg = { low = 55.0, high = 70.0 }\n'))
    rows = _rows(c)
    assert len({r["axis.wind_mean_m_s"] for r in rows}) == 40  # no two cases share a grid line
    rep = report.write_outputs(c, rows, tmp_path, engine.RunStats(total=40, skipped=40), plots=True)
    text = (tmp_path / "summary.md").read_text()
    assert "(binned)" in text and not re.search(r"\d\.\d{6,}", text.split("## Spreads")[0])  # no 17-digit headers
    hm = Path(rep["plots"][0])
    assert hm.name == "heatmap.png" and hm.stat().st_size > 5000
    import matplotlib.image as mpimg

    img = mpimg.imread(hm)
    assert img.shape[0] > 300 and img.shape[1] > 400


def test_random_design_is_lazy_and_equals_the_full_draw(tmp_path):
    c = load_campaign(_campaign(tmp_path, 'design = "random"\nsamples = 9000\nseed = 5\n[axes]\nwind_mean_m_s = { low = 0.0, high = 3.0 }\n'
                                          'seed = { low = 1, high = 100, integer = true }\n'))
    u = np.random.default_rng(5).random((9000, 2))  # what the design drew when it was one array
    for i in (0, 1, 4095, 4096, 8999):
        pt = design_point(c, i)
        assert pt == {"wind_mean_m_s": 0.0 + u[i, 0] * 3.0, "seed": int(round(1 + u[i, 1] * 99))}, i
    assert [x.point for x in c.cases][4097] == design_point(c, 4097)


def test_resume_of_a_finished_campaign_imports_no_cluster_solver_or_plotting(tmp_path):
    """Nothing to run: the resume reads one Parquet file and writes the summary; no Dask, no numba
    (the axes are checked against the schemas without the allocator's kernels), no pandas (one
    file read without pyarrow's dataset layer), no matplotlib (the plots are fresh)."""
    import subprocess
    import sys

    c = load_campaign(_campaign(tmp_path, "[axes]\nseed = { start = 1, stop = 3 }\n"))
    out = tmp_path / "out"
    _write_parts(out, _rows(c))
    assert main(["campaign", "run", str(tmp_path / "c.toml"), "--out", str(out), "--json"]) == 0  # merges, plots
    probe = ("import json, sys\nfrom tiltsil.app.cli import main\ncode = main(sys.argv[1:])\nsys.stdout.flush()\n"
             "print('\\n' + json.dumps({'code': code, 'modules': sorted(sys.modules)}))\n")
    r = subprocess.run([sys.executable, "-c", probe, "campaign", "run", str(tmp_path / "c.toml"), "--out", str(out), "--json"],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    tail = json.loads(r.stdout.strip().splitlines()[-1])
    assert tail["code"] == 0, r.stderr[-2000:]
    assert json.loads(r.stdout.strip().splitlines()[0])["ran"] == 0
    heavy = ("dask", "distributed", "numba", "pandas", "matplotlib", "cvxpy", "pymavlink")
    assert not [m for m in tail["modules"] if m.split(".")[0] in heavy]
