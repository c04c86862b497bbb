"""The estimator in the loop: the mission key, flights on the EKF (compiled loop bit-identical to
the per-tick path, sensors on a config of this test's own), seeds giving distinct flights,
the log's estimate channels, and the autopilot's EKF from HIL_SENSOR/HIL_GPS with its arming gate."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import orjson
import pytest
from mcap.reader import make_reader

from tiltsil.errors import ConfigError
from tiltsil.missions.runner import fly
from tiltsil.missions.schema import load_mission, mission_from_dict

HERE = Path(__file__).parent
HEAVY = HERE / "ekf_configs" / "heavy_noisy.toml"


def _mission(tmp_path, body: str, name="m") -> Path:
    p = tmp_path / f"{name}.toml"
    p.write_text(f'vehicle = "{HEAVY}"\nname = "{name}"\n' + body)
    return p


HOVER_GOTO = '''seed = 3
duration_limit_s = 30
# the heavy-noise sensors (1 m GPS, noisy baro) put ~0.2-0.4 m into the height estimate the
# controller flies on: the independence bound of this mission says so (default 0.3 m)
[verdict]
held_move_altitude_tol_m = 0.6
held_move_cross_track_tol_m = 0.6
[[steps]]
kind = "takeoff"
altitude_m = 3.0
[[steps]]
kind = "goto"
position_ned_m = [3.0, -2.0, -3.0]
tolerance_m = 0.3
timeout_s = 15
[[steps]]
kind = "attitude_step"
roll_deg = 30
pitch_deg = 45
[[steps]]
kind = "hold"
seconds = 4.0
'''


def test_estimator_key_default_and_errors(tmp_path):
    m = load_mission(_mission(tmp_path, HOVER_GOTO))
    assert m.estimator == "ekf"
    with pytest.raises(ConfigError, match=r"estimator = 'kalman'"):
        mission_from_dict({"name": "x", "vehicle": str(HEAVY), "estimator": "kalman", "steps": [{"kind": "hold", "seconds": 1}]})


def test_ekf_flight_bit_identical_and_tracks_on_own_config(tmp_path):
    """A biased, noisy IMU at 400 Hz, 5 Hz GPS with 0.2 s delay: the compiled loop equals the
    per-tick path bit for bit, the vehicle tracks on the estimate, the estimate is close."""
    m = load_mission(_mission(tmp_path, HOVER_GOTO))
    slow = fly(m, tmp_path / "slow", plots=False, fast=False)
    quick = fly(m, tmp_path / "fast", plots=False)
    assert np.array_equal(slow.data.array, quick.data.array, equal_nan=True)
    a, b = slow.summary.to_dict(), quick.summary.to_dict()
    for k in ("wall_time_s", "realtime_factor"):
        a.pop(k), b.pop(k)
    assert a == b
    s = quick.summary
    assert s.estimator == "ekf" and s.ekf_ready
    assert s.verdict == "tracked", s.verdict_reasons
    # 10 mg accelerometer bias: at rest a tilt of |b_a|/g (0.8 deg) that no filter can tell from
    # the bias until the vehicle rotates (the paper's vehicle and sensors: < 1 deg, docs/estimator.md)
    assert s.est_attitude_rms_deg < 2.0 and s.est_position_rms_m < 0.5
    assert s.ekf_counts["gps_fused"] > 50 and s.ekf_counts["gps_resets"] == 0  # 5 Hz GPS
    # the log: the estimate beside the truth, every record tick, with declared fields
    with open(quick.mcap_path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()}
        assert {"/estimate", "/estimate/pose", "/estimate/innovations", "/tf"} <= topics
        schema = {summary.schemas[c.schema_id].name: orjson.loads(summary.schemas[c.schema_id].data)
                  for c in summary.channels.values() if c.topic == "/estimate"}["tiltsil.Estimate"]
        msgs = [orjson.loads(m.data) for _, _, m in make_reader(open(quick.mcap_path, "rb")).iter_messages(topics=["/estimate"])]
    assert set(msgs[-1]) - {"timestamp"} == set(schema["properties"]) - {"timestamp"}
    for k, v in schema["properties"].items():
        assert k == "timestamp" or "description" in v  # every field with its unit
    ready = [m for m in msgs if m["ready"]]
    assert len(ready) > 0.9 * len(msgs)
    # and the errors are what the filter says it knows (1-sigma 0.6-1.7 deg per axis here: the bias
    # couples into the heading through the field's 64 deg inclination in Sydney)
    for m in ready:
        assert m["attitude_error_deg"] <= 4.0 * math.sqrt(sum(s * s for s in m["attitude_std_deg"]))


def test_truth_estimator_flies_on_the_true_state(tmp_path):
    m = dataclasses.replace(load_mission(_mission(tmp_path, HOVER_GOTO)), estimator="truth")
    r = fly(m, None, plots=False, stop_after_s=8.0)
    assert r.summary.estimator == "truth" and math.isnan(r.summary.est_attitude_rms_deg)


def test_twenty_seeds_give_distinct_flights(tmp_path):
    base = load_mission(_mission(tmp_path, HOVER_GOTO))
    figs = set()
    for seed in range(20):
        r = fly(dataclasses.replace(base, seed=seed), None, plots=False, stop_after_s=4.0)
        figs.add((r.summary.max_position_error_m, r.summary.max_attitude_error_deg))
    assert len(figs) >= 15


# ------------------------------------------------------------------ the autopilot's estimate
def _hil_stream(cfg, seconds, seed=0):
    """(HIL_SENSOR, HIL_GPS or None) pairs of a vehicle at rest, as the bridge packs them."""
    from pymavlink.dialects.v20 import common as M

    from tiltsil.bridge import messages
    from tiltsil.bridge.mavlink_io import Encoder
    from tiltsil.vehicle_model.sensors import SensorSuite
    from tiltsil.vehicle_model.simulator import Simulator

    sim = Simulator(cfg, rng=np.random.default_rng(seed))
    suite = SensorSuite(cfg, np.random.default_rng(seed + 1))
    enc = Encoder()
    mav = M.MAVLink(None)
    for _ in range(int(seconds * cfg.sensors.imu_rate_hz)):
        smp = suite.sample(sim.state)
        frame, _ = messages.hil_sensor(enc, sim.time_us, smp)
        sens = mav.parse_char(frame)
        gps = mav.parse_char(messages.hil_gps(enc, smp.gps)) if smp.gps is not None else None
        yield sens, gps
        sim.advance(round(1e6 / cfg.sensors.imu_rate_hz))


def test_autopilot_estimate_ready_gate_and_reason():
    from tiltsil.autopilot.commander import DENIED, Commander
    from tiltsil.autopilot.estimate import Estimator
    from tiltsil.autopilot.params import ParamStore
    from tiltsil.config import load_vehicle

    cfg = dataclasses.replace(load_vehicle(HEAVY), sensors=dataclasses.replace(load_vehicle(HEAVY).sensors, imu_rate_hz=250.0))
    est = Estimator(mode="ekf", cfg=cfg)
    cmd = Commander(ParamStore(cfg))
    assert not est.ready and "no sensor data" in est.state.not_ready_reason
    reasons = []
    t_ready = None
    for sens, gps in _hil_stream(cfg, 4.0):
        if gps is not None and sens.time_usec >= 1_000_000:  # no fix in the first second
            est.on_hil_gps(gps)
        est.on_hil_sensor(sens)
        if not est.ready:
            reasons.append(est.state.not_ready_reason)
        elif t_ready is None:
            t_ready = sens.time_usec
    assert t_ready is not None and 1_000_000 < t_ready < 2_500_000
    assert reasons[0] == "ekf2 not ready: no 3D GPS fix"  # (the filter starts at the first fix)
    assert est.ekf.counts()["gps_fused"] > 5
    # at rest at home: the estimate is the truth within its noise
    assert np.linalg.norm(est.state.position_ned) < 1.5 and np.linalg.norm(est.state.velocity_ned) < 0.3
    roll, pitch, _ = est.state.euler
    assert abs(roll) < math.radians(1.5) and abs(pitch) < math.radians(1.5)
    # the arming gate: a not-ready estimate is refused with the reason (STATUSTEXT text)
    fresh = Estimator(mode="ekf", cfg=cfg)
    assert not fresh.ready
    assert cmd.arm(0, fresh.state, fresh.ready) == DENIED
    assert cmd.events[-1][1].startswith("arm denied: ekf2 not ready")
    assert len(cmd.events[-1][1]) <= 50


def test_replay_estimate_on_a_bridge_sensor_record(tmp_path):
    """The bridge's tlog (what PX4 is sent + the truth) read back by ``replay --estimate``: the
    offline EKF's errors against the recorded truth, consistent NEES/NIS."""
    from tiltsil.bridge import messages
    from tiltsil.bridge.mavlink_io import Encoder
    from tiltsil.bridge.sensor_record import SensorRecord
    from tiltsil.config import load_vehicle
    from tiltsil.logs.estimate_check import check_tlog
    from tiltsil.vehicle_model.geodesy import home_from_config, ned_to_geodetic
    from tiltsil.vehicle_model.sensors import SensorSuite
    from tiltsil.vehicle_model.simulator import Simulator

    cfg = load_vehicle(HERE.parent / "configs" / "paper_pil.toml")
    sim = Simulator(cfg, rng=np.random.default_rng(0))
    suite = SensorSuite(cfg, np.random.default_rng(1))
    enc = Encoder()
    rec = SensorRecord(tmp_path / "s.tlog")
    home = home_from_config(cfg)
    for _ in range(250 * 20):
        st = sim.state
        smp = suite.sample(st)
        frames = [messages.hil_sensor(enc, st.time_us, smp)[0]]
        if smp.gps is not None:
            frames.append(messages.hil_gps(enc, smp.gps))
        rec.write(st.time_us, frames, st, *ned_to_geodetic(home, st.position_ned))
        sim.advance(4000)
    assert not (tmp_path / "s.tlog").exists()  # .part until closed
    rec.close()
    r = check_tlog(tmp_path / "s.tlog", cfg, airborne_only=False)
    f = r["tiltsil"]
    assert f["samples"] > 4000
    assert f["attitude_rms_deg"] < 1.0 and f["position_rms_m"] < 0.3
    assert 3.0 < f["nees_mean"] < 13.0 and f["nees_in_95pct"] > 0.8
    assert 0.5 < f["nis_mean"]["gps_pos"] < 1.6 and 0.5 < f["nis_mean"]["gps_vel"] < 1.6
