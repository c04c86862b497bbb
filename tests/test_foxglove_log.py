"""Foxglove-native flight logs: every message valid against its schema, official schemas, frames,
vehicle scene, GPS, log panel, epoch, attachments/metadata, and re-flying from the file alone."""

from __future__ import annotations

import json
import math
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from tiltsil.frames import NED_IN_ENU_QUAT_WXYZ, quat_to_dcm
from tiltsil.logs import foxglove_schemas
from tiltsil.logs.recorder import FOXGLOVE_TOPICS, McapRecorder

ROOT = Path(__file__).resolve().parents[1]
PIL = ROOT / "configs" / "paper_pil.toml"

MISSION = f"""
vehicle = "{PIL}"
name = "fox"
seed = 7
duration_limit_s = 30
[[steps]]
kind = "takeoff"
altitude_m = 2.0
[[steps]]
kind = "attitude_step"
roll_deg = 15
[[steps]]
kind = "hold"
seconds = 1.0
"""


def _strict_loads(data: bytes):
    """json.loads that refuses NaN/Infinity tokens (JSON has none)."""

    def bad(tok):
        raise ValueError(f"non-JSON constant {tok}")

    return json.loads(data, parse_constant=bad)


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    from tiltsil.missions.runner import fly
    from tiltsil.missions.schema import load_mission

    d = tmp_path_factory.mktemp("fox")
    p = d / "fox.toml"
    p.write_text(MISSION)
    return fly(load_mission(p), d / "out", plots=False)


@pytest.fixture(scope="module")
def messages(flown):
    out = {}
    with open(flown.mcap_path, "rb") as f:
        r = make_reader(f)
        for schema, ch, msg in r.iter_messages(log_time_order=True):
            out.setdefault(ch.topic, {"schema": schema, "channel": ch, "msgs": []})["msgs"].append((msg.log_time, _strict_loads(msg.data)))
    return out


def test_every_message_of_every_channel_validates(messages):
    """Against the file's own declared schema, and for Foxglove's channels also against the
    schema derived afresh from foxglove-sdk's definition."""
    n = 0
    for topic, m in messages.items():
        assert m["schema"].encoding == "jsonschema" and m["channel"].message_encoding == "json"
        own = jsonschema.Draft202012Validator(json.loads(m["schema"].data))
        official = None
        if topic in FOXGLOVE_TOPICS:
            assert m["schema"].name == "foxglove." + FOXGLOVE_TOPICS[topic]
            official = jsonschema.Draft202012Validator(foxglove_schemas.json_schema(FOXGLOVE_TOPICS[topic]))
        for _, msg in m["msgs"]:
            own.validate(msg)
            if official is not None:
                official.validate(msg)
            n += 1
    assert n > 2000  # every channel, a few seconds of flight (the count follows the mission's length)
    for t in ("/tf_static", "/tf", "/scene", "/gps", "/log", "/attitude", "/velocity", "/actuators", "/telemetry"):
        assert t in messages, t


def test_derived_schemas_match_foxglove_protobuf_definitions():
    """Second source: the field names of foxglove-schemas-protobuf's messages (Foxglove's
    other published form of the same definitions) are the properties of our JSON schemas."""
    import importlib

    for name in set(FOXGLOVE_TOPICS.values()) | {"SceneEntity", "ArrowPrimitive", "CylinderPrimitive", "LinePrimitive"}:
        mod = importlib.import_module(f"foxglove_schemas_protobuf.{name}_pb2")
        fields = {f.name for f in getattr(mod, name).DESCRIPTOR.fields}
        s = foxglove_schemas.json_schema(name)
        assert s["title"] == f"foxglove.{name}"
        assert set(s["properties"]) >= fields - {"metadata"}, name
        assert set(s["required"]) <= set(s["properties"])
    # nested titles and required (what a hand-written subset lacked)
    fts = foxglove_schemas.json_schema("FrameTransforms")
    item = fts["properties"]["transforms"]["items"]
    assert item["title"] == "foxglove.FrameTransform" and "rotation" in item["required"]
    assert item["properties"]["rotation"]["title"] == "foxglove.Quaternion"


def test_map_enu_to_world_ned_static_transform(messages):
    static = {m["child_frame_id"]: m for _, m in messages["/tf_static"]["msgs"]}
    assert set(static) == {"world", "gps"} and static["gps"]["parent_frame_id"] == "body"  # (LocationFix's frame)
    tf = static["world"]
    assert tf["parent_frame_id"] == "map"
    r = tf["rotation"]
    R = quat_to_dcm(np.array([r["w"], r["x"], r["y"], r["z"]]))
    # NED north/east/down seen in ENU: (0,1,0), (1,0,0), (0,0,-1) -- the vehicle flies above the grid
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0]) and np.allclose(R @ [0, 1, 0], [1, 0, 0]) and np.allclose(R @ [0, 0, 1], [0, 0, -1])
    assert tuple(NED_IN_ENU_QUAT_WXYZ) == (r["w"], r["x"], r["y"], r["z"])
    # in flight the body is above the map's ground: ENU z of world->body translation > 0
    last_tf = messages["/tf"]["msgs"][-1][1]["transforms"][0]
    p = last_tf["translation"]
    assert (R @ [p["x"], p["y"], p["z"]])[2] > 1.0


def test_epoch_anchored_times_and_sim_time_field(flown, messages):
    with open(flown.mcap_path, "rb") as f:
        md = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    epoch = int(md["tiltsil.log"]["epoch_ns"])
    from tiltsil.vehicle_model.sensors import DEFAULT_UTC_EPOCH_US

    assert epoch == DEFAULT_UTC_EPOCH_US * 1000  # the sensors' configured UTC date (2025-01-01)
    for t, m in messages["/telemetry"]["msgs"]:
        assert m["sim_time_us"] * 1000 + epoch == t
        assert m["timestamp"]["sec"] * 10**9 + m["timestamp"]["nsec"] == t
    first = messages["/telemetry"]["msgs"][0][1]
    assert first["columns"][0] == "t" and len(first["columns"]) == len(first["row"])


def test_attitude_channel_in_degrees(messages):
    tel = messages["/telemetry"]["msgs"]
    cols = tel[0][1]["columns"]
    i_roll = cols.index("euler[0]")
    att = messages["/attitude"]["msgs"]
    tfs = messages["/tf"]["msgs"]
    assert len(att) == len(tel) == len(tfs)
    worst = 0.0
    for (t, a), (_, row), (_, tf) in zip(att, tel, tfs):
        assert math.isclose(a["roll_deg"], math.degrees(row["row"][i_roll]), rel_tol=1e-6, abs_tol=1e-5)
        r = tf["transforms"][0]["rotation"]
        R = quat_to_dcm(np.array([r["w"], r["x"], r["y"], r["z"]]))
        # tilt from vertical: angle between the body z axis (R e_z) and the world down axis
        worst = max(worst, abs(a["tilt_from_vertical_deg"] - math.degrees(math.acos(np.clip(R[2, 2], -1, 1)))))
    assert worst < 1e-6
    schema = json.loads(messages["/attitude"]["schema"].data)
    assert "degrees" in schema["description"] and all(k.endswith("_deg") for k in schema["properties"] if k != "timestamp")
    assert max(abs(a["roll_deg"]) for _, a in att) > 10.0  # the 15 deg step, in degrees


def test_scene_vehicle_model(flown, messages):
    sc = messages["/scene"]["msgs"]
    assert 30 < len(sc) < 100  # 10 Hz over the ~6 s flight
    rot = {t: m for t, m in messages["/rotors"]["msgs"]}
    _, msg = sc[-1]
    ents = {e["id"]: e for e in msg["entities"]}
    assert set(ents) == {"arms", "rotor1", "rotor2", "rotor3", "rotor4"}
    assert ents["arms"]["frame_id"] == "body" and len(ents["arms"]["lines"][0]["points"]) == 8
    t_last = sc[-1][0]
    ratio = rot[t_last]["thrust_ratio"]
    from tiltsil.logs.foxglove_scene import VehicleScene
    from tiltsil.vehicle_model.rotor_geometry import geometry_from_config

    arrow_m = VehicleScene(geometry_from_config(flown.mission.vehicle).position, 0.0).arrow_m
    for i in range(4):
        e = ents[f"rotor{i + 1}"]
        assert e["frame_id"] == f"rotor{i + 1}" and e["frame_locked"] is True
        a = e["arrows"][0]
        assert math.isclose(a["shaft_length"] + a["head_length"], arrow_m * ratio[i], rel_tol=1e-9)
        assert a["color"]["g"] > a["color"]["r"]  # not saturated in this flight: green


def test_scene_colours_saturated_rotor_and_outside_envelope():
    from tiltsil.logs.foxglove_scene import RED, VehicleScene

    s = VehicleScene(np.array([[0.2, 0.2, 0], [-0.2, 0.2, 0], [-0.2, -0.2, 0], [0.2, -0.2, 0]]), 0.0)
    m = s.message({"sec": 1, "nsec": 0}, [1.0, 0.5, 0.5, 0.5], [1.0, 0, 0, 0], True)
    jsonschema.validate(m, foxglove_schemas.json_schema("SceneUpdate"))
    ents = {e["id"]: e for e in m["entities"]}
    assert ents["rotor1"]["arrows"][0]["color"] == RED and ents["rotor2"]["arrows"][0]["color"] != RED
    assert ents["arms"]["lines"][0]["color"] == RED


def test_location_fix_and_log_panel(flown, messages):
    fixes = messages["/gps"]["msgs"]
    assert len(fixes) > 10
    # independent: the home position of the vehicle config, and the flight's NED track through
    # the closed-form geodesy (pymap3d, a second implementation)
    import pymap3d

    for t, f in fixes:
        assert f["position_covariance_type"] == 2 and f["position_covariance"][0] > 0
    tel = messages["/telemetry"]["msgs"]
    cols = tel[0][1]["columns"]
    by_t = {t: m["row"] for t, m in tel}
    t, f = fixes[-1]
    row = by_t[t]
    n, e, d_ = (row[cols.index(f"pos[{i}]")] for i in range(3))
    lat0, lon0, h0 = fixes[0][1]["latitude"], fixes[0][1]["longitude"], fixes[0][1]["altitude"]
    lat, lon, h = pymap3d.ned2geodetic(n, e, d_, lat0, lon0, h0)
    # GPS noise (configured sigma ~ metres) bounds the agreement
    nn, ee, dd = pymap3d.geodetic2ned(f["latitude"], f["longitude"], f["altitude"], lat, lon, h)
    assert (nn * nn + ee * ee) ** 0.5 < 10.0 and abs(dd) < 20.0
    events = messages["/mission/events"]["msgs"]
    logs = messages["/log"]["msgs"]
    assert len(logs) == len(events) + 1  # + the start line
    assert all(m["level"] in (1, 2, 3, 4, 5) and m["message"] for _, m in logs)


def test_actuator_commands_at_the_control_rate(flown, messages):
    acts = messages["/actuators"]["msgs"]
    ticks = sum(len(m["motor_speed_rad_s"]) for _, m in acts)
    ctrl_hz = flown.mission.rates.control_hz
    assert ticks == pytest.approx(flown.summary.flight_time_s * ctrl_hz, abs=2)
    t = [m["t0_us"] + k * m["dt_us"] for _, m in acts for k in range(len(m["motor_speed_rad_s"]))]
    assert np.all(np.diff(t) == round(1e6 / ctrl_hz))


def test_self_contained_attachments_and_metadata(flown):
    with open(flown.mcap_path, "rb") as f:
        r = make_reader(f)
        att = {a.name: a.data for a in r.iter_attachments()}
        md = {m.name: m.metadata for m in r.iter_metadata()}
    assert att["vehicle.toml"] == PIL.read_bytes()
    assert att["mission.toml"] == Path(flown.mission.source).read_bytes()
    v = md["tiltsil.versions"]
    import numba
    import numpy

    assert v["numpy"] == numpy.__version__ and v["numba"] == numba.__version__ and v["cvxpy"] and v["pymavlink"] and v["tiltsil"]
    assert md["tiltsil.flight"]["seed"] == "7"


def test_fly_from_log_reproduces_the_flight(flown, tmp_path):
    """The mission rebuilt from the file alone (attachments + logged seed) flies the same flight."""
    from tiltsil.missions.cli import _mission_from_log
    from tiltsil.missions.runner import fly

    import dataclasses

    m = _mission_from_log(str(flown.mcap_path), None, extract_dir=tmp_path / "x")
    assert m.seed == 7 and m.steps == flown.mission.steps
    assert dataclasses.replace(m.vehicle, source=flown.mission.vehicle.source) == flown.mission.vehicle
    again = fly(m, tmp_path / "again", plots=False)
    with open(again.mcap_path, "rb") as f:
        assert {a.name for a in make_reader(f).iter_attachments()} == {"mission.toml", "vehicle.toml"}
    a, b = again.summary.to_dict(), flown.summary.to_dict()
    for k in ("max_thrust_ratio", "max_position_error_m", "envelope_margin_min", "saturated_s", "flight_time_s", "verdict"):
        assert a[k] == b[k], k


def test_non_finite_values_are_valid_json_with_one_representation(tmp_path):
    """An infinite demand in /telemetry, /rotors and /envelope still gives valid JSON: the
    strings "inf"/"-inf"/"nan", which every tiltsil schema declares; Foxglove-schema messages
    with a non-finite number are dropped (counted), never written invalid."""
    from tiltsil.logs.flight_log import TELEMETRY_COLS, telemetry_message
    from tiltsil.logs.log_schemas import custom_schemas

    row = [0.5] * len(TELEMETRY_COLS)
    row[3], row[4], row[5] = math.inf, -math.inf, math.nan
    with McapRecorder(tmp_path / "nf.mcap") as rec:
        ts = rec.stamp(4000)
        rec.write_raw("/telemetry", 4000, telemetry_message(ts, 4000, np.array(row)))
        rec.write("/rotors", 4000, {"thrust_ratio": [1.0, math.inf, 0.2, 0.1], "demand_ratio": math.inf})
        rec.write("/envelope", 4000, {"margin": -math.inf, "chi": math.inf, "roll_deg": 0.0, "pitch_deg": 95.0, "limit": 1.2})
        rec.write("/setpoint/pose", 4000, {"frame_id": "world", "pose": {"position": {"x": math.nan, "y": 0.0, "z": 0.0},
                                                               "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}})
        assert rec.dropped_nonfinite == 1
    got = {}
    with open(rec.path, "rb") as f:
        for schema, ch, msg in make_reader(f).iter_messages():
            m = _strict_loads(msg.data)
            jsonschema.validate(m, json.loads(schema.data))
            got[ch.topic] = m
    assert got["/telemetry"]["row"][3:6] == ["inf", "-inf", "nan"]
    assert got["/rotors"]["demand_ratio"] == "inf" and got["/envelope"]["margin"] == "-inf"
    assert "/setpoint/pose" not in got
    def walk(where, v):
        if not isinstance(v, dict):
            return
        if v.get("type") == "number" or v.get("type") == ["number"]:
            raise AssertionError(f"{where}: a bare number type (non-finite values would not validate)")
        for k, x in v.get("properties", {}).items():
            walk(f"{where}.{k}", x)
        if isinstance(v.get("items"), dict):
            walk(f"{where}[]", v["items"])

    for topic, s in custom_schemas().items():  # every tiltsil number is declared the same way, nested too
        walk(topic, s)


def test_nanmax_keeps_an_infinite_demand():
    from tiltsil.logs.flight_data import FlightData, SLICES, flight_figures

    d = FlightData(8)
    for k in range(5):
        r = d.row()
        r[SLICES["demand"].start] = [0.5, math.inf, math.nan, 0.7, 0.2][k]
        r[SLICES["thrust_ratio"]] = 0.3
        r[SLICES["saturated"].start] = 0.0
        r[SLICES["att_window"].start] = 0.0
        r[SLICES["pos_window"].start] = 0.0
    assert flight_figures(d, 0.004)["max_demand_ratio"] == math.inf
