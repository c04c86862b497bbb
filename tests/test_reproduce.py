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
    assert (tmp_path / "index.md").read_text().count("pil_beta61") >= 1
    assert json.loads((tmp_path / "summary.json").read_text())["flights"]
    assert not list(tmp_path.rglob("*.part"))


def test_reproduce_rejects_unknown_mission(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "tiltsil", "reproduce", "--out", str(tmp_path), "--missions", "nope"],
        capture_output=True, text=True, cwd=ROOT,
    )
    assert r.returncode == 2 and "nope" in r.stderr and "Traceback" not in r.stderr
