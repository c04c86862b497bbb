"""PX4 ULogs: the four shared real logs read sample for sample as pyulog reads them, replayed
against a vehicle config (topics named), converted to Foxglove-native MCAP, re-simulated."""

from __future__ import annotations

import json
import re
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from tiltsil.missions import resimulate as resimulator
from tiltsil.logs.replay import LogError, replay
from tiltsil.logs.ulog_source import read_ulog

ROOT = Path(__file__).resolve().parents[1]
ULOGS = ROOT.parent / "shared" / "data" / "ulog"
PIL = ROOT / "configs" / "paper_pil.toml"
NAMES = ("sample_px4_events", "sample_logging_tagged_and_default_params", "sample_log_small", "sample_appended_multiple")
pytestmark = pytest.mark.skipif(not ULOGS.exists(), reason=f"no shared ULogs at {ULOGS}")


@pytest.mark.parametrize("name", NAMES)
def test_attitude_and_position_equal_pyulogs_reading(name):
    """Sample for sample against pyulog reading the whole file itself (no topic filter)."""
    from pyulog import ULog

    path = ULOGS / f"{name}.ulg"
    tr = read_ulog(path)
    u = ULog(str(path))
    att = u.get_dataset("vehicle_attitude").data
    pos = u.get_dataset("vehicle_local_position").data
    assert np.array_equal(tr.attitude.t_us, att["timestamp"])
    assert np.array_equal(tr.attitude.v, np.column_stack([att[f"q[{i}]"] for i in range(4)]).astype(float), equal_nan=True)
    assert np.array_equal(tr.position.t_us, pos["timestamp"])
    assert np.array_equal(tr.position.v, np.column_stack([pos[k] for k in ("x", "y", "z")]).astype(float), equal_nan=True)
    assert tr.topics["attitude"] == "vehicle_attitude" and tr.topics["position"] == "vehicle_local_position"


@pytest.mark.parametrize("name", NAMES)
def test_logged_messages_match_pyulogs_golden_output(name):
    """PX4's log messages as read, against pyulog's expected ``ulog_messages`` output."""
    from pyulog import ULog

    golden = (ULOGS / f"{name}_messages.txt").read_text().splitlines()
    tr = read_ulog(ULOGS / f"{name}.ulg")
    ours = [(lvl.upper(), text) for _, lvl, text in tr.messages]
    plain = {m.message for m in ULog(str(ULOGS / f"{name}.ulg"), ["event"]).logged_messages}
    events_decoded = len(ours) > len(plain)  # PX4 events need their metadata (offline only for newer logs)
    checked = 0
    for line in golden:
        m = re.match(r"^\S+ (\w+): (.*)$", line)
        assert m, line
        if m.group(2) not in plain and not events_decoded:
            continue  # an event line whose metadata pyulog would download: not available offline
        assert (m.group(1), m.group(2)) in ours, line
        checked += 1
    assert checked >= 1


@pytest.mark.parametrize("name", NAMES)
def test_replay_of_each_ulog_names_its_topics(name, tmp_path):
    r = replay(ULOGS / f"{name}.ulg", out_dir=tmp_path, config=PIL)
    assert r["source"] == "px4-ulog"
    for k in ("duration_s", "envelope_margin_min", "outside_envelope_s", "saturated_s", "px4_motor_command_max"):
        assert isinstance(r[k], float), k
    assert "max_thrust_ratio" not in r and r["tiltsil_thrust_ratio_max"] is None  # the vehicle's thrust model only when asked
    u = r["topics_used"]
    assert u["attitude"] == "vehicle_attitude"
    assert u["thrust"].startswith("actuator_motors" if name == "sample_px4_events" else "actuator_outputs")
    assert "tilts" in r["topics_absent"]  # none of these quads has tilt servos
    assert u["tilt"] is None
    assert r["duration_s"] > 5.0 and r["samples"]["attitude"] > 100
    assert all(Path(p).exists() for p in r["plots"])
    json.dumps(r)  # JSON-able as --json prints it (after the CLI's clean)


def test_motor_outputs_two_px4_topics_agree_and_thrust_model():
    """actuator_motors (normalised) and actuator_outputs (PWM 1000..2000) of the same flight
    give the same motor output (THR_MDL_FAC = 0 in this log); the thrust ratio is
    k_f (u omega_max)^2 / F_max. And the THR_MDL_FAC inversion solves PX4's thrust curve."""
    from tiltsil.logs.ulog_source import motor_output_from_thrust_setpoint

    u = np.linspace(0, 1, 11)
    for f in (0.0, 0.3, 1.0):
        assert np.allclose(motor_output_from_thrust_setpoint(f * u * u + (1 - f) * u, f), u)
    from pyulog import ULog

    from tiltsil.config import load_vehicle
    from tiltsil.logs.envelope_check import thrust_ratio_from_motor_outputs

    path = ULOGS / "sample_px4_events.ulg"
    u = ULog(str(path), message_name_filter_list=["actuator_motors", "actuator_outputs"])
    mot = u.get_dataset("actuator_motors").data
    out = u.get_dataset("actuator_outputs").data
    assert np.array_equal(mot["timestamp"], out["timestamp"])
    c = np.nan_to_num(np.asarray(mot["control[0]"], float))
    pwm = np.asarray(out["output[0]"], float)
    on = c > 0.05
    assert on.sum() > 50
    assert np.max(np.abs((pwm[on] - 1000.0) / 1000.0 - c[on])) < 1.5e-3  # PWM is whole microseconds
    cfg = load_vehicle(PIL)
    tr = read_ulog(path)
    thr = thrust_ratio_from_motor_outputs(cfg, tr.motor_output.v)
    w = tr.motor_output.v * cfg.rotor.max_speed_rad_s
    assert np.allclose(thr, cfg.kf * w * w / cfg.max_thrust_n)


def test_ulog_without_config_is_refused_in_one_line(tmp_path):
    with pytest.raises(LogError, match="--config"):
        replay(ULOGS / "sample_px4_events.ulg", plots=False)
    bad = tmp_path / "bad.ulg"
    bad.write_bytes(b"ULog\x01\x12\x35" + b"\x00" * 40)
    with pytest.raises(LogError):
        replay(bad, plots=False, config=PIL)


def test_ulog2mcap_writes_the_foxglove_native_layout(tmp_path):
    from tiltsil.logs import foxglove_schemas
    from tiltsil.logs.recorder import FOXGLOVE_TOPICS
    from tiltsil.logs.ulog2mcap import convert

    res = convert(ULOGS / "sample_px4_events.ulg", tmp_path / "ev.mcap", config=PIL)
    tr = read_ulog(ULOGS / "sample_px4_events.ulg")
    counts = {}
    validators: dict = {}
    with open(res["mcap"], "rb") as f:
        r = make_reader(f)
        for schema, ch, msg in r.iter_messages():
            m = json.loads(msg.data)
            if ch.topic not in validators:  # (one validator per channel: checking the schema per message is slow)
                vs = [jsonschema.Draft202012Validator(json.loads(schema.data))]
                if ch.topic in FOXGLOVE_TOPICS:
                    vs.append(jsonschema.Draft202012Validator(foxglove_schemas.json_schema(FOXGLOVE_TOPICS[ch.topic])))
                validators[ch.topic] = vs
            if counts.get(ch.topic, 0) % 10 == 0:  # every 10th (tests/test_schemas_strict.py checks them strictly)
                for v in validators[ch.topic]:
                    v.validate(m)
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
        md = {m.name: m.metadata for m in r.iter_metadata()}
    assert counts["/attitude"] == len(tr.attitude.t_us)
    assert counts["/rotors"] == len(tr.motors.t_us)
    for t in ("/tf_static", "/tf", "/gps", "/log", "/envelope", "/scene", "/velocity"):
        assert counts.get(t), t
    assert md["tiltsil.ulog"]["topic.attitude"] == "vehicle_attitude" and md["tiltsil.ulog"]["source"] == "px4-ulog"
    # a real clock: the log's GPS UTC time anchors it (this SITL flight's clock is UTC already: 2024-03-18)
    assert res["epoch_us"] + int(tr.attitude.t_us[0]) > 1_700_000_000 * 10**6


def test_ulog_resimulation_is_a_model_check():
    r = replay(ULOGS / "sample_px4_events.ulg", plots=False, config=PIL, resimulate=True, resimulator=resimulator)["resimulation"]
    assert r["mode"] == "open_loop_from_px4_outputs" and r["samples"] > 100
    assert np.isfinite(r["max_departure_m"]) and r["topics"]["motors"] == "actuator_motors"
