"""PX4 flights read by PX4's own description of them (tiltsil.logs.px4_actuators, ulog_source).

* The mapping of PX4's own airframe files (the shared PX4 build's ``etc/``: their
  ``param set-default`` lines): quad, hexa, octo (omnicopter), standard / tiltrotor / tailsitter
  VTOL, fixed wing, and tiltsil's airframe.
* Acceptance: the four shared ULogs and the PX4 logs made by tests/data/make_sih_ulogs.py (SIH
  fixed wing and tailsitter, tiltsil's airframe through the bridge) give the mapping PX4 states
  and motor/servo commands equal to pyulog's raw values under it.
* The attitude setpoint is kept and compared; dropped and NaN rows are counted; a log without a
  date gets none; pyulog never touches the network and never prints on stdout; a damaged ULog is
  converted up to the damage or refused in one line, never leaving a file under the final name;
  ``replay`` reads what ``ulog2mcap`` wrote.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tiltsil.logs.log_reader import LogError
from tiltsil.logs.px4_actuators import actuator_mapping
from tiltsil.logs.ulog_source import read_ulog

ROOT = Path(__file__).resolve().parents[1]
PIL = ROOT / "configs" / "paper_pil.toml"
SHARED = ROOT.parent / "shared" / "data" / "ulog"
DATA = ROOT / "tests" / "data"
AIRFRAMES = ROOT.parent / "shared" / "px4-sitl" / "etc"
CA_TOPICS = {"actuator_motors", "actuator_servos"}  # (what a v1.13+ log of these airframes holds)


def _airframe_params(path: Path) -> dict:
    """The ``param set-default`` values of a PX4 airframe file and the defaults files it sources."""
    out: dict = {}
    for line in path.read_text().splitlines():
        m = re.match(r"^\s*\.\s+\$\{R\}(etc/\S+)", line)
        if m:
            out.update(_airframe_params(AIRFRAMES.parent / m.group(1)))
            continue
        m = re.match(r"^\s*param set-default\s+(\S+)\s+(\S+)", line)
        if m:
            v = m.group(2)
            out[m.group(1)] = float(v) if re.match(r"^-?\d+\.\d*$", v) else int(v) if re.match(r"^-?\d+$", v) else v
    return out


def _af(name: str) -> dict:
    if name.startswith("22100"):
        return _airframe_params(ROOT / "bridge" / "airframes" / name)
    p = AIRFRAMES / "init.d-posix" / "airframes" / name
    if not p.exists():
        pytest.skip(f"no PX4 airframe file {p}")
    return _airframe_params(p)


def _motors(mp):
    return [(m.number, m.role, m.outputs) for m in mp.motors]


def _servos(mp):
    return [(s.number, s.role, s.outputs) for s in mp.servos]


# -------------------------------------------------------------- PX4's own airframe files
def test_multicopters_quad_hexa_octo():
    q = actuator_mapping(_af("10040_sihsim_quadx"), CA_TOPICS)
    assert q.vehicle == "multirotor" and _motors(q) == [(i, "hover", [f"PWM_MAIN{i}"]) for i in range(1, 5)] and q.servos == []
    h = actuator_mapping(_af("3011_jsbsim_hexarotor_x"), CA_TOPICS)  # (no CA_ROTOR_COUNT in the file: the outputs say 6)
    assert h.vehicle == "multirotor" and _motors(h) == [(i, "hover", [f"PWM_MAIN{i}"]) for i in range(1, 7)]
    o = actuator_mapping(_af("10019_gazebo-classic_omnicopter"), CA_TOPICS)
    assert o.vehicle == "multirotor" and len(o.motors) == 8 and o.hover_motors == list(range(1, 9))
    assert not q.unknown and not o.unknown


def test_vtols_standard_tiltrotor_tailsitter():
    s = actuator_mapping(_af("1040_gazebo-classic_standard_vtol"), CA_TOPICS)
    assert s.vehicle == "vtol_standard"
    assert _motors(s) == [(1, "hover", ["PWM_MAIN1"]), (2, "hover", ["PWM_MAIN2"]), (3, "hover", ["PWM_MAIN3"]), (4, "hover", ["PWM_MAIN4"]),
                          (5, "forward", ["PWM_MAIN5"])]  # CA_ROTOR4_AX 1: the pusher
    assert _servos(s) == [(1, "left_aileron", ["PWM_MAIN6"]), (2, "right_aileron", ["PWM_MAIN7"]), (3, "elevator", ["PWM_MAIN8"])]
    t = actuator_mapping(_af("1042_gazebo-classic_tiltrotor"), CA_TOPICS)
    assert t.vehicle == "vtol_tiltrotor" and t.hover_motors == [1, 2, 3, 4]
    assert [m.tilt_servo for m in t.motors] == [1, None, 2, None]
    # allocation order: control surfaces, then tilts; Servo4/5 on PWM_MAIN5/6 are the tilts
    assert _servos(t) == [(1, "left_aileron", ["PWM_MAIN7"]), (2, "right_aileron", ["PWM_MAIN8"]), (3, "elevator", ["PWM_MAIN9"]),
                          (4, "tilt1", ["PWM_MAIN5"]), (5, "tilt2", ["PWM_MAIN6"])]
    assert t.tilt_servos == [4, 5]
    for name in ("1041_gazebo-classic_tailsitter", "1045_gazebo-classic_quadtailsitter", "10042_sihsim_xvert"):
        ts = actuator_mapping(_af(name), CA_TOPICS)
        assert ts.vehicle == "vtol_tailsitter" and ts.motors and all(m.role == "hover+forward" for m in ts.motors), name
    x = actuator_mapping(_af("10042_sihsim_xvert"), CA_TOPICS)
    assert _motors(x) == [(1, "hover+forward", ["PWM_MAIN1"]), (2, "hover+forward", ["PWM_MAIN2"])]
    assert _servos(x) == [(1, "left_elevon", ["PWM_MAIN5"]), (2, "right_elevon", ["PWM_MAIN6"])]


def test_fixed_wing_and_tiltsil_airframe():
    a = actuator_mapping(_af("10041_sihsim_airplane"), CA_TOPICS)
    assert a.vehicle == "fixed_wing" and _motors(a) == [(1, "forward", ["PWM_MAIN6"])] and a.hover_motors == []
    assert _servos(a) == [(1, "left_aileron", ["PWM_MAIN3"]), (2, "elevator", ["PWM_MAIN4"]), (3, "rudder", ["PWM_MAIN5"])]
    t = actuator_mapping(_af("22100_tiltsil_paper_pil"), CA_TOPICS)
    assert t.vehicle == "multirotor_with_tilt" and t.hover_motors == [1, 2, 3, 4]
    assert [m.tilt_servo for m in t.motors] == [1, 2, 3, 4]
    assert _servos(t) == [(k, f"tilt{k}", [f"PWM_MAIN{k + 4}"]) for k in range(1, 5)]


def test_an_unknown_mapping_is_said_not_guessed():
    mp = actuator_mapping({"MAV_TYPE": 1, "SYS_AUTOSTART": 2100})  # a mixer-era fixed wing
    assert mp.motors == [] and any("mixer file" in u for u in mp.unknown)
    mp = actuator_mapping({"CA_AIRFRAME": 9, "PWM_MAIN_FUNC1": 101})  # "custom" effectiveness
    assert mp.motors[0].role == "unknown" and any("does not say which motors lift" in u for u in mp.unknown)
    mp = actuator_mapping({"MAV_TYPE": 22, "VT_TYPE": 2, "VT_MOT_ID": 5678})
    assert mp.hover_motors == [1, 2, 3, 4] and [m.outputs for m in mp.motors] == [["MAIN5"], ["MAIN6"], ["MAIN7"], ["MAIN8"]]
    assert any("pusher" in u for u in mp.unknown)


# -------------------------------------------------------------- acceptance on real logs
#: log -> (vehicle, motors [(number, role, outputs)], servos [(number, role)], motor topic)
EXPECTED = {
    "sample_px4_events": ("multirotor", [(i, "hover", [f"PWM_MAIN{i}"]) for i in range(1, 5)], [], "actuator_motors"),
    "sample_logging_tagged_and_default_params": ("multirotor", [(i, "hover", [f"MAIN{i}"]) for i in range(1, 5)], [], "actuator_outputs"),
    "sample_appended_multiple": ("multirotor", [(i, "hover", [f"MAIN{i}"]) for i in range(1, 5)], [], "actuator_outputs"),
    # VT_MOT_ID 5678: the multicopter motors are MAIN 5-8 (outputs 1-4 are surfaces and the pusher)
    "sample_log_small": ("vtol_standard", [(i, "hover", [f"MAIN{i + 4}"]) for i in range(1, 5)], [], "actuator_outputs"),
    "sih_airplane": ("fixed_wing", [(1, "forward", ["PWM_MAIN6"])], [(1, "left_aileron"), (2, "elevator"), (3, "rudder")], "actuator_motors"),
    "sih_xvert": ("vtol_tailsitter", [(1, "hover+forward", ["PWM_MAIN1"]), (2, "hover+forward", ["PWM_MAIN2"])],
                  [(1, "left_elevon"), (2, "right_elevon")], "actuator_motors"),
    "sih_tiltsil": ("multirotor_with_tilt", [(i, "hover", [f"PWM_MAIN{i}"]) for i in range(1, 5)], [(k, f"tilt{k}") for k in range(1, 5)],
                    "actuator_motors"),
}
LOGS = {n: (SHARED if n.startswith("sample") else DATA) / f"{n}.ulg" for n in EXPECTED}


def _pwm_norm(params, ch: int, raw):
    lo = next((float(params[k]) for k in (f"PWM_MAIN_MIN{ch}", "PWM_MAIN_MIN", "PWM_MIN") if params.get(k, -1) > 0), 1000.0)
    hi = next((float(params[k]) for k in (f"PWM_MAIN_MAX{ch}", "PWM_MAIN_MAX", "PWM_MAX") if params.get(k, -1) > 0), 2000.0)
    return np.clip(np.nan_to_num((np.asarray(raw, float) - lo) / (hi - lo)), 0.0, 1.0)


@pytest.mark.parametrize("name", list(EXPECTED))
def test_mapping_and_commands_equal_pyulogs_raw_values(name):
    from pyulog import ULog

    path = LOGS[name]
    if not path.exists():
        pytest.skip(f"no {path}")
    vehicle, motors, servos, topic = EXPECTED[name]
    tr = read_ulog(path)
    mp = tr.mapping
    assert mp.vehicle == vehicle and _motors(mp) == motors and [(s.number, s.role) for s in mp.servos] == servos, mp.as_dict()
    assert tr.topics["motors"] == topic
    u = ULog(str(path))
    if topic == "actuator_motors":
        d = u.get_dataset("actuator_motors").data
        raw = np.column_stack([np.clip(np.nan_to_num(np.asarray(d[f"control[{n - 1}]"], float)), 0, 1) for n, _, _ in motors])
    else:  # mixer era: instance 0 (MAIN), the channels PX4's parameters name, PWM normalised
        d = u.get_dataset("actuator_outputs", 0).data
        ch = [int(o[0][4:]) for _, _, o in motors]
        raw = np.column_stack([_pwm_norm(u.initial_parameters, c, d[f"output[{c - 1}]"]) for c in ch])
    assert np.array_equal(tr.motors.t_us, d["timestamp"]) and np.array_equal(tr.motors.v, raw)
    if servos:
        s = u.get_dataset("actuator_servos").data
        sraw = np.column_stack([np.nan_to_num(np.asarray(s[f"control[{k - 1}]"], float)) for k, _ in servos])
        assert np.array_equal(tr.servo_commands.v, sraw)
        if vehicle == "multirotor_with_tilt":
            assert np.array_equal(tr.servos.v, sraw)  # the tilts, in tilt order
    # the figures replay reports are those values
    from tiltsil.logs.replay import replay

    r = replay(path, plots=False, config=PIL)
    assert r["px4_motor_command_max"] == float(raw.max())
    assert r["mapping"]["source"] == mp.source


def test_px4_command_and_tiltsil_ratio_are_distinct():
    """sample_px4_events: PX4's normalised thrust peaks at 0.556; tiltsil's thrust model (asked
    for) gives k_f (u w_max)^2 / F_max = 0.309 for paper_pil (F_max = k_f w_max^2, THR_MDL_FAC 0)."""
    from tiltsil.logs.replay import replay

    r = replay(SHARED / "sample_px4_events.ulg", plots=False, config=PIL)
    assert r["px4_motor_command_max"] == pytest.approx(0.5555, abs=1e-3) and r["tiltsil_thrust_ratio_max"] is None
    m = replay(SHARED / "sample_px4_events.ulg", plots=False, config=PIL, thrust_model=True)
    assert m["tiltsil_thrust_ratio_max"] == pytest.approx(m["px4_motor_command_max"] ** 2, rel=1e-9)
    assert m["tiltsil_thrust_ratio_max"] == pytest.approx(0.309, abs=1e-3)


def test_attitude_setpoint_kept_and_rows_counted(tmp_path):
    from mcap.reader import make_reader
    from pyulog import ULog

    from tiltsil.logs.ulog2mcap import convert

    path = SHARED / "sample_px4_events.ulg"
    u = ULog(str(path))
    ts = u.get_dataset("trajectory_setpoint").data
    nan_rows = int(np.isnan(np.column_stack([ts[f"position[{i}]"] for i in range(3)])).any(axis=1).sum())
    assert nan_rows == 50 and len(ts["timestamp"]) == 157  # (pyulog's own count)
    res = convert(path, tmp_path / "e.mcap", config=PIL)
    assert res["rows"]["trajectory_setpoint"]["nan_rows"] == 50
    assert sum(res["dropped"]["/setpoint/pose"].values()) == 50 + sum(v for k, v in res["dropped"]["/setpoint/pose"].items() if "no attitude" in k)
    assert res["channels"]["/setpoint/pose"] + sum(res["dropped"]["/setpoint/pose"].values()) == 157
    asp = u.get_dataset("vehicle_attitude_setpoint").data
    qsp = np.column_stack([asp[f"q_d[{i}]"] for i in range(4)])
    att = u.get_dataset("vehicle_attitude").data
    q = np.column_stack([att[f"q[{i}]"] for i in range(4)])
    poses, atts = [], []
    with open(res["mcap"], "rb") as f:
        for _s, ch, m in make_reader(f).iter_messages(topics=["/setpoint/pose", "/attitude"]):
            (poses if ch.topic == "/setpoint/pose" else atts).append((m.log_time - res["epoch_us"] * 1000, json.loads(m.data)))
    poses = [x for _, x in poses]
    o = poses[-1]["pose"]["orientation"]
    assert (o["x"], o["y"], o["z"], o["w"]) != (0.0, 0.0, 0.0, 1.0)  # not identity: the setpoint's q_d
    assert [o["w"], o["x"], o["y"], o["z"]] in qsp.tolist()
    # /attitude's error against an independent 2 acos |q . q_sp| with the held setpoint
    errs = {t // 1000: a["attitude_error_deg"] for t, a in atts}
    k = np.searchsorted(asp["timestamp"], att["timestamp"], side="right") - 1
    for i in range(len(att["timestamp"]) // 3, len(att["timestamp"]), 97):
        want = math.degrees(2 * math.acos(min(1.0, abs(float(np.dot(q[i].astype(float), qsp[k[i]].astype(float)))))))
        assert errs[int(att["timestamp"][i])] == pytest.approx(want, abs=1e-9)
    assert sum(isinstance(e, float) for e in errs.values()) > 0.9 * len(errs)


def test_no_invented_date(tmp_path):
    from mcap.reader import make_reader

    from tiltsil.logs.replay import replay
    from tiltsil.logs.ulog2mcap import convert

    path = SHARED / "sample_appended_multiple.ulg"  # 2017, no GPS
    res = convert(path, tmp_path / "old.mcap")
    assert res["date"] == "absent" and res["epoch_us"] is None
    with open(res["mcap"], "rb") as f:
        r = make_reader(f)
        md = {m.name: m.metadata for m in r.iter_metadata()}
        first = next(r.iter_messages())[2].log_time
    assert md["tiltsil.ulog"]["date"].startswith("absent")
    assert first < 10**15  # PX4's time since boot (1970 in Foxglove), not 2025-01-01
    assert replay(path, plots=False, config=PIL)["start_utc"] is None
    assert replay(SHARED / "sample_log_small.ulg", plots=False, config=PIL)["start_utc"].startswith("2021-04-21")


def test_pyulog_offline_and_silent(monkeypatch, capsys):
    import urllib.request

    def no_network(*a, **k):
        raise AssertionError("pyulog went to the network")

    monkeypatch.setattr(urllib.request, "urlopen", no_network)
    tr = read_ulog(SHARED / "sample_logging_tagged_and_default_params.ulg")  # events, no definitions in the log
    assert tr.events["skipped"] == tr.events["events"] == 1 and tr.events["decoded"] == 0
    ev = read_ulog(SHARED / "sample_px4_events.ulg")  # definitions carried in the log (metadata_events)
    assert ev.events["definitions"] and ev.events["decoded"] > 0
    assert any("Takeoff detected" in m for _, _, m in ev.messages)
    assert capsys.readouterr().out == ""


def test_replay_json_stdout_is_one_object():
    p = subprocess.run([sys.executable, "-m", "tiltsil", "replay", str(SHARED / "sample_logging_tagged_and_default_params.ulg"), "--config",
                        str(PIL), "--json", "--no-plots"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["px4_events"]["skipped"] == 1 and "events skipped" in p.stderr


def test_replay_reads_what_ulog2mcap_writes(tmp_path):
    from tiltsil.logs.replay import replay
    from tiltsil.logs.ulog2mcap import convert

    for name in ("sample_px4_events", "sample_log_small"):
        res = convert(SHARED / f"{name}.ulg", tmp_path / f"{name}.mcap", config=PIL)
        a = replay(SHARED / f"{name}.ulg", plots=False, config=PIL)
        b = replay(res["mcap"], plots=False)
        assert b["source"] == "px4-ulog (ulog2mcap)" and b["mapping"] == a["mapping"]["source"]
        assert b["px4_motor_command_max"] == pytest.approx(a["px4_motor_command_max"])
        assert b["envelope_margin_min"] == pytest.approx(a["envelope_margin_min"])
        assert b["attitude_error_deg_max"] == pytest.approx(a["attitude_error_deg_max"])


def _flipped(src: bytes, seed: int, n: int = 50) -> bytes:
    rng = np.random.default_rng(seed)
    b = bytearray(src)
    for pos in rng.integers(0, len(b), n):
        b[pos] ^= 1 << int(rng.integers(0, 8))
    return bytes(b)


def test_damaged_ulogs_converted_up_to_the_damage_or_refused(tmp_path):
    """50 flipped bits (several seeds) and cuts: converted (a finished MCAP both readers accept)
    or refused with one LogError line; never a traceback, never a file under the final name
    after a refusal, never a .part left."""
    from mcap.reader import make_reader

    from tiltsil.logs.ulog2mcap import convert

    src = (SHARED / "sample_px4_events.ulg").read_bytes()
    cases = [(f"flip{s}", _flipped(src, s)) for s in range(8)] + [(f"cut{k}", src[: len(src) * k // 10]) for k in (1, 5, 9)]
    outcomes = {}
    for name, data in cases:
        p = tmp_path / f"{name}.ulg"
        p.write_bytes(data)
        dst = tmp_path / f"{name}.mcap"
        try:
            res = convert(p, dst, config=PIL)
        except LogError as e:
            assert "\n" not in str(e) and not dst.exists(), name
            outcomes[name] = "refused"
        else:
            with open(res["mcap"], "rb") as f:
                n = sum(1 for _ in make_reader(f).iter_messages())
            assert n > 0
            outcomes[name] = "converted"
        assert not list(tmp_path.glob("*.part")), name
    assert "converted" in outcomes.values()
    # the command: exit 0 or 2, one line, no traceback
    p = subprocess.run([sys.executable, "-m", "tiltsil", "ulog2mcap", str(tmp_path / "flip0.ulg"), "--out", str(tmp_path / "cli.mcap")],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode in (0, 2) and "Traceback" not in p.stderr
