"""Every channel of every kind of log against its schema, strictly.

For a ``tiltsil fly`` log, a ``tiltsil mission run`` log (MAVLink, tiltsil autopilot + bridge,
with the live view serving a real ``foxglove.websocket.v1`` client at the same time) and
``ulog2mcap`` conversions of every PX4 ULog at hand:

* each message against its channel's own schema (the one the file declares) made strict: every
  object schema refuses properties it does not declare (``additionalProperties: false``) --
  generic over the channels, so channels added later are covered the day they are written;
* Foxglove's channels also by protobuf's own JSON parser into ``foxglove-schemas-protobuf``'s
  message classes (unknown fields refused; Foxglove's ``{sec, nsec}`` times given to it as the
  proto3 JSON strings);
* every frame a message names is in the transform tree rooted at ``map``.
"""

from __future__ import annotations

import asyncio
import datetime
import json
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader

ROOT = Path(__file__).resolve().parents[1]
PIL = ROOT / "configs" / "paper_pil.toml"
ULOGS = [p for p in sorted((ROOT.parent / "shared" / "data" / "ulog").glob("*.ulg"))] + sorted((ROOT / "tests" / "data").glob("*.ulg"))
SHORT = f"""
vehicle = "{PIL}"
name = "{{name}}"
seed = 5
duration_limit_s = 40
[[steps]]
kind = "takeoff"
altitude_m = 1.5
[[steps]]
kind = "goto"
position_ned_m = [0.5, 0.0, -1.5]
[[steps]]
kind = "attitude_step"
roll_deg = 8
[[steps]]
kind = "hold"
seconds = 0.5
"""


def strict(schema):
    """``schema`` with ``additionalProperties: false`` on every object that lists properties
    (and does not say otherwise), recursively."""
    if isinstance(schema, list):
        return [strict(s) for s in schema]
    if not isinstance(schema, dict):
        return schema
    out = {k: strict(v) if k in ("items", "anyOf", "oneOf", "allOf", "not", "additionalProperties") else v for k, v in schema.items()}
    if "properties" in schema:
        out["properties"] = {k: strict(v) for k, v in schema["properties"].items()}
        out.setdefault("additionalProperties", False)
    return out


def _proto_class(schema_name: str):
    import importlib

    short = schema_name.removeprefix("foxglove.")
    mod = importlib.import_module(f"foxglove_schemas_protobuf.{short}_pb2")
    return getattr(mod, short)


def _to_proto_json(msg, descriptor):
    """Foxglove's JSON of a message -> proto3 JSON (times and durations as strings)."""
    out = {}
    for k, v in msg.items():
        f = descriptor.fields_by_name.get(k)
        if f is None or f.message_type is None:
            out[k] = v
            continue
        full = f.message_type.full_name

        def one(x):
            if full == "google.protobuf.Timestamp":
                t = datetime.datetime.fromtimestamp(x["sec"], tz=datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S")
                return f"{t}.{x['nsec']:09d}Z"
            if full == "google.protobuf.Duration":
                return f"{x['sec'] + x['nsec'] * 1e-9:.9f}s"
            return _to_proto_json(x, f.message_type)

        out[k] = [one(x) for x in v] if isinstance(v, list) else one(v)
    return out


def _frames_used(topic: str, m: dict) -> set:
    if topic in ("/gps", "/setpoint/pose"):
        return {m["frame_id"]}
    if topic == "/scene":
        return {e["frame_id"] for e in m["entities"]}
    return set()


#: messages checked per channel (evenly spread over the channel; every message of a smaller one):
#: JSON Schema validation costs ~1-2 ms a message on the shared machine
PER_CHANNEL = 120


def validate_log(path, per_channel: int = PER_CHANNEL) -> dict:
    """Validate the messages of ``path`` (see the module docstring): every channel, up to
    ``per_channel`` messages of each evenly spread; every transform. {topic: messages}."""
    from google.protobuf.json_format import ParseDict

    counts: dict = {}
    parent: dict = {}
    used: dict = {}
    with open(path, "rb") as f:
        r = make_reader(f)
        stats = r.get_summary().statistics.channel_message_counts
        every = {cid: max(1, -(-n // per_channel)) for cid, n in stats.items()}
        cache: dict = {}
        for schema, ch, msg in r.iter_messages():
            k = counts.get(ch.topic, 0)
            counts[ch.topic] = k + 1
            if ch.topic in ("/tf", "/tf_static"):
                for tf in (json.loads(msg.data)["transforms"] if ch.topic == "/tf" else [json.loads(msg.data)]):
                    parent[tf["child_frame_id"]] = tf["parent_frame_id"]
            if k % every[ch.id]:
                continue
            if schema.id not in cache:
                s = json.loads(schema.data)
                cache[schema.id] = (jsonschema.Draft202012Validator(strict(s)), _proto_class(schema.name) if schema.name.startswith("foxglove.") else None)
            v, proto = cache[schema.id]
            m = json.loads(msg.data)
            errs = sorted(v.iter_errors(m), key=str)
            assert not errs, f"{path.name} {ch.topic}: {errs[0].message} at {list(errs[0].absolute_path)}"
            if proto is not None:
                ParseDict(_to_proto_json(m, proto.DESCRIPTOR), proto())  # refuses unknown fields and wrong types
            for fr in _frames_used(ch.topic, m):
                used.setdefault(fr, ch.topic)
    for fr, topic in used.items():
        seen, x = set(), fr
        while x != "map":
            assert x in parent and x not in seen, f"{path.name} {topic}: frame {fr!r} is not in the transform tree (map -> ...)"
            seen.add(x)
            x = parent[x]
    return counts


@pytest.fixture(scope="module")
def fly_log(tmp_path_factory):
    from tiltsil.missions.runner import fly
    from tiltsil.missions.schema import load_mission

    d = tmp_path_factory.mktemp("strict_fly")
    p = d / "strict_fly.toml"
    p.write_text(SHORT.format(name="strict_fly"))
    return fly(load_mission(p), d / "out", plots=False).mcap_path


def test_every_channel_of_a_fly_log(fly_log):
    n = validate_log(fly_log)
    from tiltsil.logs.log_schemas import custom_schemas
    from tiltsil.logs.recorder import FOXGLOVE_TOPICS

    with open(fly_log, "rb") as f:
        declared = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert declared >= set(custom_schemas()) | set(FOXGLOVE_TOPICS)
    # a fly log writes every channel it declares
    assert declared - set(n) <= set(), sorted(declared - set(n))


def test_every_channel_of_a_mission_run_log_and_its_live_view(tmp_path):
    from foxglove_ws_client import FoxgloveClient
    from tiltsil.logs import live_view
    from tiltsil.missions.mavlink_runner import arun
    from tiltsil.missions.schema import load_mission

    (tmp_path / "strict_run.toml").write_text(SHORT.format(name="strict_run"))
    view = live_view.start("127.0.0.1:0")
    c = FoxgloveClient(view.url).start()  # subscribes to every channel as it is advertised
    try:
        r = asyncio.run(arun(load_mission(tmp_path / "strict_run.toml"), speed_factor=3.0, out_dir=tmp_path / "run"))
        c.wait_for(lambda cl: any(tp == "/mission/status" for tp, _, _ in cl.messages), 60)
    finally:
        c.stop()
        live_view.stop()
    assert r.status == "finished", r.summary.get("verdict_reasons")
    n = validate_log(r.mcap_path)
    assert {"/tf", "/attitude", "/rotors", "/summary", "/mission", "/preflight", "/telemetry", "/envelope"} <= set(n)
    # the live view served the same messages while it flew (a subset: it started at the advertisement)
    adv = {ch["topic"]: ch for ch in c.channels.values()}
    with open(r.mcap_path, "rb") as f:
        in_file = {(ch.topic, m.log_time, bytes(m.data)) for _, ch, m in make_reader(f).iter_messages()}
    assert c.error is None and len(c.messages) > 100
    vs = {t: jsonschema.Draft202012Validator(strict(json.loads(a["schema"]))) for t, a in adv.items()}
    for topic, t, payload in c.messages:
        assert (topic, t, payload) in in_file
        vs[topic].validate(json.loads(payload))
    assert {"/tf", "/attitude", "/mission/status", "/summary"} <= {tp for tp, _, _ in c.messages}


@pytest.mark.parametrize("ulg", ULOGS, ids=[p.stem for p in ULOGS])
def test_every_channel_of_a_converted_ulog(ulg, tmp_path):
    from tiltsil.logs.ulog2mcap import convert

    res = convert(ulg, tmp_path / f"{ulg.stem}.mcap", config=PIL)
    n = validate_log(Path(res["mcap"]))
    assert n.pop("/mission/status") == 1  # (the recorder's own record of how the file ended)
    assert n == res["channels"]
    assert {"/tf_static", "/tf", "/attitude", "/px4/actuators"} <= set(n)
