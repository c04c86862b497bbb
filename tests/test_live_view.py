"""The live Foxglove view (``--foxglove``): a real ``foxglove.websocket.v1`` client (the
``websockets`` package, tests/foxglove_ws_client.py) subscribes to foxglove-sdk's server while a
flight runs, decodes the messages and checks them against the channels' schemas and the MCAP
written at the same time; a slow viewer loses frames and the flight does not wait for it; the
bridge's and the autopilot's observers publish the vehicle they see."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from argparse import Namespace
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from foxglove_ws_client import FoxgloveClient
from test_schemas_strict import strict

ROOT = Path(__file__).resolve().parents[1]
PIL = ROOT / "configs" / "paper_pil.toml"
MISSION = f"""
vehicle = "{PIL}"
name = "live"
seed = 3
duration_limit_s = 30
[[steps]]
kind = "takeoff"
altitude_m = 1.5
[[steps]]
kind = "attitude_step"
roll_deg = 10
[[steps]]
kind = "hold"
seconds = 1.0
"""
TOPICS = ("/tf_static", "/tf", "/attitude", "/rotors", "/mission", "/mission/status", "/summary", "/gps", "/scene")


def _until(pred, timeout: float, what: str) -> None:
    ev = threading.Event()
    for _ in range(int(timeout / 0.05)):
        if pred():
            return
        ev.wait(0.05)  # (polling an observable condition, not a timed wait)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def view():
    from tiltsil.logs import live_view

    v = live_view.start("127.0.0.1:0")
    yield v
    live_view.stop()


def _fly(tmp_path, name="live"):
    from tiltsil.missions.runner import fly
    from tiltsil.missions.schema import load_mission

    tmp_path.mkdir(parents=True, exist_ok=True)
    p = tmp_path / f"{name}.toml"
    p.write_text(MISSION.replace('name = "live"', f'name = "{name}"'))
    return fly(load_mission(p), tmp_path / "out", plots=False)


def _mcap(path) -> dict:
    out = {}
    with open(path, "rb") as f:
        for _s, ch, m in make_reader(f).iter_messages():
            out.setdefault(ch.topic, []).append((m.log_time, bytes(m.data)))
    return out


def test_fly_is_served_live_to_a_foxglove_client(view, tmp_path):
    c = FoxgloveClient(view.url, topics=TOPICS).start()
    try:
        # the flight's channels are advertised when its recorder opens: a first flight makes the
        # client subscribe, the second is the one checked (subscribed from its first message on)
        _fly(tmp_path / "a", name="warmup")
        _until(lambda: all(view.subscribed(t) for t in TOPICS) or c.error is not None, 60, "the client's subscriptions")
        res = _fly(tmp_path / "b")

        def start_of_b(cl):  # the second flight opens with its /mission message (the first flight's tail may still arrive before it)
            return next((i for i, (tp, _, d) in enumerate(cl.messages) if tp == "/mission" and b'"live"' in d), None)

        c.wait_for(lambda cl: start_of_b(cl) is not None
                   and any(tp == "/mission/status" for tp, _, _ in cl.messages[start_of_b(cl):]), 60)
        c.messages[:] = c.messages[start_of_b(c):]
    finally:
        c.stop()
    assert c.error is None, c.error
    assert res.summary.steps_completed == res.summary.steps_total
    adv = {ch["topic"]: ch for ch in c.channels.values()}
    logged = _mcap(res.mcap_path)
    # the same channels as the MCAP: topics, encodings, schema names and schemas
    with open(res.mcap_path, "rb") as f:
        summ = make_reader(f).get_summary()
    for ch in summ.channels.values():
        s = summ.schemas[ch.schema_id]
        a = adv[ch.topic]
        assert a["encoding"] == "json" and a["schemaName"] == s.name and json.loads(a["schema"]) == json.loads(s.data), ch.topic
    got: dict = {}
    for topic, t, payload in c.messages:
        got.setdefault(topic, []).append((t, payload))
    for topic, msgs in got.items():
        v = jsonschema.Draft202012Validator(strict(json.loads(adv[topic]["schema"])))
        in_file = set(logged[topic])
        for t, payload in msgs:
            assert (t, payload) in in_file, topic  # the very bytes the MCAP holds, at the same log time
            v.validate(json.loads(payload))
    assert {"/tf_static", "/mission", "/tf", "/attitude", "/rotors", "/mission/status"} <= set(got)
    assert len(got["/tf_static"]) == 2  # latched: world and gps frames (written before the first subscription)
    # served up to the end: the last /tf the file holds reached the client
    assert max(t for t, _ in got["/tf"]) >= max(t for t, _ in logged["/tf"]) - 100_000_000
    tf = json.loads(got["/tf"][-1][1])["transforms"][0]
    assert tf["child_frame_id"] == "body" and tf["translation"]["z"] < -1.0  # (NED: 1.5 m up)


def test_a_slow_viewer_loses_frames_and_the_flight_does_not_wait(tmp_path):
    from tiltsil.logs import live_view

    v = live_view.LiveView("127.0.0.1", 0, backlog=64)  # (the control plane shares the size: > the channels)
    live_view._active = v
    try:
        c = FoxgloveClient(v.url, topics=("/tf", "/attitude", "/telemetry")).start()
        res = None
        try:
            # subscribe first: the flight's channels appear when its recorder opens, so a first
            # flight advertises them; the measured flight is the second one
            _fly(tmp_path / "a", "warm")
            _until(lambda: v.subscribed("/tf") and v.subscribed("/telemetry"), 60, "subscriptions")
            c.slow_s = 0.25  # from now on a slow viewer: 4 frames a second
            n0 = len(c.messages)
            res = _fly(tmp_path / "b", "warm")
            n_written = sum(len(x) for k, x in _mcap(res.mcap_path).items() if k in ("/tf", "/attitude", "/telemetry"))
            n_seen = len(c.messages) - n0
        finally:
            c.stop()
    finally:
        live_view.stop()
    assert res.summary.steps_completed == res.summary.steps_total
    # the client reads 4 frames a second; the flight wrote hundreds and finished: it never
    # waited for the viewer, whose oldest frames were dropped (backlog 64)
    assert n_written > 500 and n_seen < n_written / 4, (n_seen, n_written)


def test_no_client_nothing_is_sent(view, tmp_path):
    res = _fly(tmp_path, "quiet")
    assert res.summary.steps_completed == res.summary.steps_total and view.published == 0 and not view.any


def test_bridge_and_autopilot_observers_publish_the_vehicle(view):
    from tiltsil.config import load_vehicle
    from tiltsil.logs.live_cli import observer
    from tiltsil.vehicle_model.simulator import Simulator

    topics = ("/tf", "/attitude", "/rotors", "/tf_static", "/setpoint/pose")
    c = FoxgloveClient(view.url, topics=topics).start()
    try:
        bridge = observer("bridge", Namespace(config=str(PIL)), view)
        _until(lambda: all(view.subscribed(t) for t in topics), 60, "subscriptions")
        cfg = load_vehicle(PIL)
        sim = Simulator(cfg, rng=np.random.default_rng(0))
        sim.reset(position_ned=(1.0, 2.0, -3.0), velocity_ned=(0.0, 0.0, 0.0), quat=(np.cos(0.1), np.sin(0.1), 0.0, 0.0))
        w = np.full(4, 0.6 * cfg.rotor.max_speed_rad_s)
        states = []
        for _ in range(50):
            sim.command(w, np.radians([5.0, -5.0, 5.0, -5.0]))
            sim.advance(4000)
            st = sim.state
            states.append(st)
            bridge(st.time_us, st, None)
        ap = observer("autopilot", Namespace(vehicle=str(PIL)), view)
        est = Namespace(position_ned=np.array([0.0, 0.0, -2.0]), velocity_ned=np.zeros(3), quat=np.array([1.0, 0.0, 0.0, 0.0]))
        sp = Namespace(position_ned=np.array([0.0, 0.0, -2.5]), quat=np.array([np.cos(0.05), 0.0, np.sin(0.05), 0.0]))
        outs = Namespace(thrust_n=np.full(4, 3.0), tilt_rad=np.zeros(4))
        for k in range(20):
            ap(1_000_000 + 20_000 * k, est, sp, outs)
        c.wait_for(lambda cl: any(tp == "/setpoint/pose" for tp, _, _ in cl.messages), 60)
    finally:
        c.stop()
    adv = {ch["topic"]: ch for ch in c.channels.values()}
    vs = {t: jsonschema.Draft202012Validator(strict(json.loads(a["schema"]))) for t, a in adv.items()}
    for topic, _t, payload in c.messages:
        vs[topic].validate(json.loads(payload))
    tf = [m for _, m in c.by_topic("/tf")]
    first = tf[0]["transforms"][0]
    st = states[0]
    assert first["translation"] == pytest.approx(dict(zip("xyz", st.position_ned.tolist())))
    assert len(tf[0]["transforms"]) == 5  # body + 4 rotors at their tilts
    rot = c.by_topic("/rotors")[0][1]
    assert rot["thrust_ratio"] == pytest.approx((cfg.kf * st.rotor_speed_rad_s ** 2 / cfg.max_thrust_n).tolist())
    att = [m for _, m in c.by_topic("/attitude") if m.get("roll_ref_deg") is not None]
    assert att and att[-1]["attitude_error_deg"] == pytest.approx(np.degrees(0.1))
    assert c.by_topic("/tf_static")  # latched for a viewer that subscribed before it was published, too


def test_foxglove_flag_on_the_four_commands_and_stdout_stays_json(tmp_path):
    import argparse

    from tiltsil.app.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    run = next(a for a in sub.choices["mission"]._actions if isinstance(a, argparse._SubParsersAction)).choices["run"]
    for name, parser in (("fly", sub.choices["fly"]), ("mission run", run), ("bridge", sub.choices["bridge"]), ("autopilot", sub.choices["autopilot"])):
        assert "--foxglove" in parser.format_help(), name
    p = tmp_path / "cli.toml"
    p.write_text(MISSION.replace('name = "live"', 'name = "cli"'))
    r = subprocess.run([sys.executable, "-m", "tiltsil", "fly", str(p), "--out", str(tmp_path / "o"), "--no-plots", "--json",
                        "--foxglove", "127.0.0.1:0"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    json.loads(r.stdout)  # one JSON object, nothing else on stdout
    assert "live Foxglove view on ws://127.0.0.1:" in r.stderr
    r = subprocess.run([sys.executable, "-m", "tiltsil", "fly", str(p), "--foxglove", "127.0.0.1:99999"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "--foxglove" in r.stderr and "Traceback" not in r.stderr
