"""`tiltsil reproduce` (the README's main job) writes its index and summary; bad subsets are one line."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_reproduce_one_config_one_flight(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "tiltsil", "reproduce", "--out", str(tmp_path), "--configs", "paper_pil",
         "--missions", "pil_beta61", "--json"],
        capture_output=True, text=True, cwd=ROOT, timeout=600,
    )
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["flights"]["pil_beta61"]["verdict"] == "tracked"
    assert abs(s["envelope"]["paper_pil"]["max_attitude"]["bisection_deg"] - 61.1321) < 0.1
    index = (tmp_path / "index.md").read_text()
    assert index.count("pil_beta61") >= 1
    # the headline table comes first, with this run's numbers beside the paper's
    head = index.split("## Envelope")[0]
    assert "## Paper vs tiltsil" in head and "61.1321°" in head
    rows = {ln.split(" | ")[0]: ln for ln in head.splitlines() if ln.startswith("| ")}
    diag = s["envelope"]["paper_pil"]["grid"]["diagonal_limit_deg"]
    row = next(v for k, v in rows.items() if "φmax = θmax" in k)
    assert f"**{diag:.2f}°**" in row and "| agrees |" in row and "difference within ±0.1°" in row
    chi1 = s["envelope"]["paper_pil"]["min_thrust"]["chi1_max"]
    row = next(v for k, v in rows.items() if "χ1" in k)
    assert 0.56 < chi1 <= 0.57 and f"**{chi1:.4f}**" in row and "| agrees |" in row
    row = next(v for k, v in rows.items() if "flight `pil_beta61`" in k)
    f = s["flights"]["pil_beta61"]
    # the independence figures are in the headline (loop14's PX4 force limiter: altitude <= 0.3 m, overshoot <= 10 %)
    assert "**tracked (held-attitude move: altitude" in row and "| agrees |" in row
    assert f"altitude {f['held_move_altitude_dev_max_m']:.2f} m" in row and f["held_move_altitude_dev_max_m"] <= 0.3
    assert f["overshoot_max_pct"] <= 10.0
    assert "inhouse_hw" not in head  # not run: no row
    # the flight table says when attitude error counts, and gives the transient peak beside it
    f = s["flights"]["pil_beta61"]
    assert "settling time" in index and "peak attitude error" in index
    assert f["peak_attitude_error_deg"] >= f["max_attitude_error_deg"]
    assert json.loads((tmp_path / "summary.json").read_text())["flights"]
    assert not list(tmp_path.rglob("*.part"))


def test_reproduce_rejects_unknown_mission(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "tiltsil", "reproduce", "--out", str(tmp_path), "--missions", "nope"],
        capture_output=True, text=True, cwd=ROOT,
    )
    assert r.returncode == 2 and "nope" in r.stderr and "Traceback" not in r.stderr


def test_headline_marks_a_differing_verdict_and_gives_its_reason():
    from tiltsil.app.headline import headline_markdown, headline_rows

    r = {"envelope": {}, "flights": {"pil_beta63": {"verdict": "tracked"}, "pil_beta61": {"verdict": "not_tracked"}}}
    rows = {row["quantity"]: row for row in headline_rows(r)}
    r63 = rows["flight `pil_beta63` (Fig. 10)"]
    assert not r63["agrees"] and "envelope" in r63["reason"]  # the paper lost 63 deg; here it tracks
    assert not rows["flight `pil_beta61` (Figs. 7-9)"]["agrees"]
    md = headline_markdown(r)
    assert md.count("| **differs** |") == 2 and "| agrees |" not in md
    assert "paper not tracked, tiltsil tracked" in md  # says what differs: no "differs (same verdict)"


def test_headline_says_what_differs_and_by_how_much():
    from tiltsil.app.headline import headline_markdown

    md = headline_markdown({"envelope": {"inhouse_hw": {"grid": {"diagonal_limit_deg": 34.18}}}, "flights": {}})
    (row,) = [ln for ln in md.splitlines() if "inhouse_hw" in ln]
    cells = [c.strip() for c in row.strip("|").split(" | ")]
    assert cells[1] == "41° (Fig. 15)" and cells[2] == "**34.18°**"
    assert cells[3] == "−6.82° (tiltsil lower)" and cells[4] == "difference within ±1°" and cells[5] == "**differs**"
