"""tiltsil replay of its own MCAP logs: live figures reproduced, open/closed-loop re-simulation,
truncated and damaged files (summary or one-line refusal, recovery up to the damage), and the
MCAP conformance files of every group read as their expected records say."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tiltsil.logs.log_reader import read_mcap
from tiltsil.missions import resimulate as resimulator
from tiltsil.logs.replay import LogError, replay

ROOT = Path(__file__).resolve().parents[1]
PIL = ROOT / "configs" / "paper_pil.toml"
CONFORMANCE = ROOT.parent / "shared" / "data" / "mcap-conformance"

MISSION = f"""
vehicle = "{PIL}"
name = "rep"
seed = 11
duration_limit_s = 30
[[steps]]
kind = "takeoff"
altitude_m = 2.0
[[steps]]
kind = "attitude_step"
roll_deg = 20
[[steps]]
kind = "hold"
seconds = 1.5
"""


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    from tiltsil.missions.runner import fly
    from tiltsil.missions.schema import load_mission

    d = tmp_path_factory.mktemp("rep")
    p = d / "rep.toml"
    p.write_text(MISSION)
    return fly(load_mission(p), d / "out", plots=False)


def test_replay_reproduces_the_live_summary(flown):
    res = replay(flown.mcap_path, plots=False, resimulate=True, resimulator=resimulator)
    live = flown.summary.to_dict()
    assert res["source"] == "tiltsil" and res["summary"]["verdict"] == live["verdict"]
    # the envelope check from the log: margins are the flight's own samples
    assert res["envelope_margin_min"] == live["envelope_margin_min"]
    assert res["outside_envelope_s"] == 0.0 and res["saturated_s"] == live["saturated_s"] == 0.0
    # thrust: the record-rate rows bound it from below; the re-simulated control-rate ticks give it exactly
    assert res["max_thrust_ratio"] <= live["max_thrust_ratio"] + 1e-6
    assert res["max_thrust_ratio_control_rate"] == live["max_thrust_ratio"]
    assert res["duration_s"] == pytest.approx(live["flight_time_s"], abs=0.05)
    for k in ("duration_s", "envelope_margin_min", "outside_envelope_s", "saturated_s", "max_thrust_ratio"):
        assert k in res
    assert res["topics_used"]["margin"] == "/envelope" and res["topics_absent"] == []


def test_open_loop_resimulation_departs_less_than_a_centimetre(flown):
    r = replay(flown.mcap_path, plots=False, resimulate=True, resimulator=resimulator)["resimulation"]
    assert r["mode"] == "open_loop" and r["samples"] == replay(flown.mcap_path, plots=False)["telemetry_rows"]
    assert r["max_departure_m"] < 0.01
    # (the logged positions carry 7 significant digits: the departure is their rounding)
    assert r["max_departure_m"] < 1e-5


def test_closed_loop_resimulation_reports_departure_over_time(flown, tmp_path):
    from tiltsil.missions.runner import fly
    from tiltsil.missions.schema import load_mission

    # the resimulation flies on the true state: for a truth-fed flight the departure is the
    # controller's alone (setpoints held at the record rate)
    p = tmp_path / "rep_truth.toml"
    p.write_text(MISSION.replace('name = "rep"', 'name = "rep_truth"\nestimator = "truth"'))
    truth_fed = fly(load_mission(p), tmp_path / "truth", plots=False)
    d = replay(truth_fed.mcap_path, plots=False, closed_loop=True, resimulator=resimulator)["resimulation"]
    assert d["max_departure_m"] < 0.05
    # for the EKF-flown log it also holds the estimator's effect on the original flight (~0.1 m RMS)
    r = replay(flown.mcap_path, out_dir=tmp_path, plots=True, closed_loop=True, resimulator=resimulator)
    d = r["resimulation"]
    assert d["mode"] == "closed_loop" and d["samples"] > 100
    assert d["max_departure_m"] < 0.5
    assert [s for s, _ in d["departure_by_second_m"]] == list(range(len(d["departure_by_second_m"])))
    assert any(p.endswith("_resimulation.png") and Path(p).exists() for p in r["plots"])


def _cut(src: Path, n: int, dst: Path) -> Path:
    dst.write_bytes(src.read_bytes()[:n])
    return dst


def test_truncated_logs_give_a_summary_or_a_one_line_refusal(flown, tmp_path):
    size = flown.mcap_path.stat().st_size
    full_rows = replay(flown.mcap_path, plots=False)["telemetry_rows"]
    cuts = list(range(1, 8)) + [size * k // 50 for k in range(1, 50)]
    got_summary = 0
    for n in cuts:
        p = _cut(flown.mcap_path, n, tmp_path / f"c{n}.mcap")
        try:
            r = replay(p, plots=False)
        except LogError as e:
            assert "\n" not in str(e) and str(p) in str(e)
            continue
        got_summary += 1
        assert r["cut_off"] is True and r["summary"] is not None
        assert r["note"].startswith("log cut off at t = ")
        assert r["telemetry_rows"] <= full_rows
    assert got_summary >= 40


def test_ninety_percent_of_a_file_recovers_most_of_the_flight(flown, tmp_path):
    size = flown.mcap_path.stat().st_size
    full = replay(flown.mcap_path, plots=False)
    r = replay(_cut(flown.mcap_path, size * 9 // 10, tmp_path / "c90.mcap"), plots=False)
    t_full = full["duration_s"]
    assert r["cut_off_at_s"] >= 0.8 * t_full and r["duration_s"] >= 0.8 * t_full
    assert f"log cut off at t = {r['cut_off_at_s']:.1f} s" in r["note"]


def test_cli_on_truncated_files_never_prints_a_traceback(flown, tmp_path):
    size = flown.mcap_path.stat().st_size
    for n in (3, size // 50, size // 2):
        p = _cut(flown.mcap_path, n, tmp_path / f"k{n}.mcap")
        r = subprocess.run([sys.executable, "-m", "tiltsil", "replay", str(p), "--json", "--no-plots"], capture_output=True, text=True, timeout=120,
                           env={**os.environ, "PYTHONPATH": ""})
        assert "Traceback" not in r.stderr
        if r.returncode == 0:
            out = json.loads(r.stdout)
            assert out["cut_off"] is True
        else:
            assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def test_sigkilled_part_file_is_read_up_to_its_last_data(flown, tmp_path):
    """A .part with no summary or footer (as a SIGKILL leaves it): cut a finished log right
    after its data, before DataEnd: every message is recovered, the log says it was cut off."""
    c = read_mcap(flown.mcap_path)
    from mcap.reader import make_reader

    with open(flown.mcap_path, "rb") as f:
        summ = make_reader(f).get_summary()
    end = max(ci.chunk_start_offset + ci.chunk_length for ci in summ.chunk_indexes)
    p = _cut(flown.mcap_path, end, tmp_path / "rep.mcap.part")
    d = read_mcap(p)
    assert not d.finished and d.damage
    assert len(d.messages) == len(c.messages)
    r = replay(p, plots=False)
    assert r["cut_off"] and r["telemetry_rows"] == replay(flown.mcap_path, plots=False)["telemetry_rows"]


# ------------------------------------------------------------------ conformance files
def _expected(js: dict) -> dict:
    e = {"schemas": {}, "channels": {}, "messages": [], "attachments": {}, "metadata": {}}
    for r in js["records"]:
        f = dict(r["fields"])
        t = r["type"]
        if t == "Schema":
            e["schemas"][int(f["id"])] = (f["name"], f["encoding"], bytes(int(x) for x in f["data"]))
        elif t == "Channel":
            e["channels"][int(f["id"])] = (f["topic"], int(f["schema_id"]), f["message_encoding"])
        elif t == "Message":
            e["messages"].append((int(f["channel_id"]), int(f["log_time"]), bytes(int(x) for x in f["data"])))
        elif t == "Attachment":
            e["attachments"][f["name"]] = bytes(int(x) for x in f["data"])
        elif t == "Metadata":
            e["metadata"][f["name"]] = dict(f["metadata"])
    return e


GROUPS = ("NoData", "OneAttachment", "OneMetadata", "OneMessage", "OneSchemalessMessage", "TenMessages")


@pytest.mark.skipif(not CONFORMANCE.exists(), reason=f"no MCAP conformance data at {CONFORMANCE}")
@pytest.mark.parametrize("group", GROUPS)
def test_conformance_group_reads_as_expected(group):
    files = sorted((CONFORMANCE / group).glob("*.mcap"))
    assert files, group
    for f in files:
        c = read_mcap(f)
        e = _expected(json.loads(f.with_suffix(".json").read_text()))
        assert c.finished and not c.damage, f.name
        assert {k: (v[0], v[1], bytes(v[2])) for k, v in c.schemas.items()} == e["schemas"], f.name
        assert c.channels == e["channels"], f.name
        assert [(a, b, bytes(d)) for a, b, d in c.messages] == e["messages"], f.name
        assert c.attachments == e["attachments"], f.name
        assert c.metadata == e["metadata"], f.name
        # not tiltsil flight logs: one-line refusal, never a traceback
        with pytest.raises(LogError, match="no /mission"):
            replay(f, plots=False)


@pytest.mark.skipif(not CONFORMANCE.exists(), reason=f"no MCAP conformance data at {CONFORMANCE}")
def test_conformance_files_truncated_anywhere_never_raise_anything_else(tmp_path):
    for f in sorted((CONFORMANCE / "TenMessages").glob("*.mcap"))[::10]:
        data = f.read_bytes()
        for n in range(0, len(data), 7):
            p = tmp_path / "t.mcap"
            p.write_bytes(data[:n])
            try:
                c = read_mcap(p)
            except LogError:
                continue
            e = _expected(json.loads(f.with_suffix(".json").read_text()))
            # what is read is a prefix of the expected messages
            got = [(a, b, bytes(d)) for a, b, d in c.messages]
            assert got == e["messages"][: len(got)] or sorted(got) == sorted(e["messages"])[: len(got)]


def test_replay_envelope_margin_with_another_vehicle(flown):
    """--config names another vehicle: the margins are solved for it from the attitude flown
    (independent check: required_chi of the logged roll/pitch)."""
    from tiltsil.allocator.feasibility import required_chi
    from tiltsil.config import load_vehicle

    cfg = load_vehicle("paper_min_thrust") if (ROOT / "configs" / "paper_min_thrust.toml").exists() else load_vehicle(PIL)
    r = replay(flown.mcap_path, plots=False, config=ROOT / "configs" / f"{cfg.name}.toml")
    assert r["topics_used"]["margin"].startswith("solved from /telemetry")
    d = replay(flown.mcap_path, plots=False)
    assert r["envelope_margin_min"] <= d["duration_s"] * 100  # a number
    from tiltsil.logs.replay import read_log

    data = read_log(flown.mcap_path)["data"]
    e = data["euler"]
    chi = required_chi(cfg, e[:, 0], e[:, 1])
    assert r["envelope_margin_min"] >= float(np.min(cfg.rotor.max_thrust_to_weight - chi)) - 1e-9
