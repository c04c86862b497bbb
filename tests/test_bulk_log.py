"""The compiled recording path (logs.json_templates, logs.flight_messages,
FlightLog.stretch) against the dict path it replaces: the same bytes, message by message,
including hostile numbers (NaN, +-inf, -0.0, subnormals, huge values)."""

from __future__ import annotations

import math

import numpy as np
import orjson
import pytest
from mcap.reader import make_reader

from tiltsil.logs import json_templates as jt
from tiltsil.logs.flight_data import FIELDS, SLICES
from tiltsil.logs.flight_log import FlightLog
from tiltsil.logs.recorder import clean
from tiltsil.missions import fast_loop as fl
from tiltsil.missions.schema import load_mission
from tiltsil.vehicle_model import sensor_sampling as ss
from tiltsil.vehicle_model.rotor_geometry import geometry_from_config
from tiltsil.vehicle_model.sensors import SensorSuite
from tiltsil.autopilot.ekf_record import NER

HOSTILE = [math.nan, math.inf, -math.inf, -0.0, 0.0, 5e-324, -2.2250738585072014e-308, 1.7976931348623157e308, 1e16, 0.1, -123.456, 1e-7]


def _numbers(rng, n, hostile_share=0.1):
    v = rng.normal(size=n) * 10.0 ** rng.integers(-8, 8, n)
    pick = rng.random(n) < hostile_share
    v[pick] = rng.choice(HOSTILE, pick.sum())
    return v


def _fill(tmpl, floats, ints):
    """The template dict with its placeholders replaced by the given values, in order."""
    fi, ii = iter(floats), iter(ints)

    def walk(o):
        if isinstance(o, dict):
            return {k: walk(v) for k, v in o.items()}
        if isinstance(o, list):
            return [walk(v) for v in o]
        if o == jt.F:
            return float(next(fi))
        if o == jt.I:
            return int(next(ii))
        if o == jt.B:
            return bool(next(ii))
        return o

    return walk(tmpl)


def test_assemble_equals_orjson_of_the_cleaned_dict():
    rng = np.random.default_rng(7)
    F, I, B = jt.F, jt.I, jt.B
    shapes = [{"timestamp": {"sec": I, "nsec": I}, "a": [F, F, F], "b": {"x": F, "flag": B}, "s": "text \"quoted\" \u00e9", "n": [[F, F], [F, F]]},
              {"row": [F] * 40, "k": I}, {"empty": [], "c": 1.5, "f": F}]
    ts = jt.TemplateSet()
    for s in shapes:
        ts.add(s)
    n_msg = 300
    tids = rng.integers(0, len(shapes), n_msg)
    nf = sum(ts.counts[t][0] for t in tids)
    ni = sum(ts.counts[t][1] for t in tids)
    V = _numbers(rng, nf, 0.2)
    IV = rng.integers(-(2**62), 2**62, ni)
    IV[::7] = 0
    chs = rng.integers(1, 5, n_msg)
    tns = np.sort(rng.integers(0, 2**62, n_msg))
    arr = ts.arrays()
    out = np.empty(jt.bound(n_msg, sum(ts.literal_bytes(t) for t in tids), nf, ni), dtype=np.uint8)
    seq = np.array([0, 10, 20, 30, 40], dtype=np.int64)
    offs = np.empty(n_msg, dtype=np.int64)
    n = jt.assemble(out, tids, chs, tns, n_msg, V, *jt.float_text(V), IV, seq, *arr[:7], offs)
    data = out[:n].tobytes()
    fi = ii = 0
    seen = {c: 0 for c in range(5)}
    templates = {i: s for i, s in enumerate(shapes)}
    for m in range(n_msg):
        t = int(tids[m])
        cf, ci = ts.counts[t]
        want = orjson.dumps(clean(_fill(templates[t], V[fi:fi + cf], IV[ii:ii + ci])))
        fi, ii = fi + cf, ii + ci
        o = int(offs[m])
        end = int(offs[m + 1]) if m + 1 < n_msg else n
        assert data[o] == 0x05
        assert int.from_bytes(data[o + 1:o + 9], "little") == end - o - 9
        c = int.from_bytes(data[o + 9:o + 11], "little")
        assert c == chs[m]
        assert int.from_bytes(data[o + 11:o + 15], "little") == [0, 10, 20, 30, 40][c] + seen[c]
        seen[c] += 1
        assert int.from_bytes(data[o + 15:o + 23], "little") == tns[m] == int.from_bytes(data[o + 23:o + 31], "little")
        assert data[o + 31:end] == want, m


def _log_messages(path):
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.sequence, m.data) for _, c, m in make_reader(f).iter_messages(log_time_order=False)
                if c.topic not in ("/mission", "/summary")]


@pytest.mark.parametrize("use_ekf,fast", [(True, True), (False, True), (True, False)])
def test_stretch_writes_what_the_per_tick_methods_write(tmp_path, use_ekf, fast):
    """Random ticks (with hostile numbers) through FlightLog.stretch in uneven stretches, and
    through command/sensors/estimate/tick one tick at a time: the same log (also when the
    stretch's records go through mcap's own Writer.add_message)."""
    mission = load_mission("pil_beta61")
    cfg = mission.vehicle
    geom = geometry_from_config(cfg)
    rng = np.random.default_rng(3)
    K, dt, rec_every, sens_every = 700, 4000, 5, 5
    ncol = sum(FIELDS.values()) + 1
    rows = _numbers(rng, K * ncol, 0.03).reshape(K, -1)[:, :ncol].copy()
    rows[:40, SLICES["pos_sp"].start] = math.nan  # no setpoint yet
    cmd = SLICES["cmd_ratio"].start
    rows[rng.random(K) < 0.2, cmd] = 1.0  # saturated rotors
    aux = _numbers(rng, K * fl.NAUX, 0.02).reshape(K, fl.NAUX)
    aux[::3, fl.AUX_TILT:fl.AUX_TILT + 4] = aux[0, fl.AUX_TILT:fl.AUX_TILT + 4]  # tilts that stay (transforms not re-sent)
    so = _numbers(rng, K * ss.NSO, 0.02).reshape(K, ss.NSO)
    flags = rng.random((K, 4)) < np.array([0.5, 0.3, 0.3, 0.05])
    so[:, ss.SO_HAS_IMU:ss.SO_HAS_GPS + 1] = flags
    so[:, ss.SO_GPS_POS:ss.SO_GPS_POS + 3] = rng.normal(size=(K, 3)) * 50.0  # a GPS fix is finite
    so[:, ss.SO_GPS_VEL:ss.SO_GPS_VEL + 3] = rng.normal(size=(K, 3))
    so[:, ss.SO_GPS_TM] = np.arange(K) * dt
    er = _numbers(rng, K * NER, 0.02).reshape(K, NER)
    from tiltsil.autopilot.ekf_record import ER_COUNT, ER_MODE, ER_READY

    er[:, ER_COUNT:ER_COUNT + 8] = rng.integers(0, 10_000, (K, 8))
    er[:, ER_READY] = rng.random(K) < 0.5
    er[:, ER_MODE] = rng.random(K) < 0.5
    sensors = SensorSuite(cfg, np.random.default_rng(0))
    layout = (fl.AUX_QUAT, fl.AUX_QSP, fl.AUX_TILT, fl.AUX_SPEED_CMD, fl.AUX_TILT_CMD)
    k0, t0 = 3, 12_000

    def gps_of(t, s):
        return sensors.to_sample(t, s).gps

    logs = []
    for mode in ("stretch", "dict"):
        log = FlightLog(tmp_path / f"{mode}.mcap", mission, geom, epoch_us=sensors.utc_epoch_us, control_period_us=dt, record_every=rec_every,
                        fast=fast or mode == "dict")  # (fast=False: the Writer's add_message path for the blocks)
        if mode == "stretch":
            j = 0
            for n in (1, 1, 7, 250, 3, 200, 1000):
                n = min(n, K - j)
                if n <= 0:
                    break
                log.stretch(k0 + j, t0 + j * dt, rows[j:j + n], aux[j:j + n], so[j:j + n], er[j:j + n], use_ekf=use_ekf, sens_every=sens_every,
                            aux_layout=layout, gps_of=gps_of).run()
                j += n
        else:
            for j in range(K):
                k, t = k0 + j, t0 + j * dt
                a, r, s = aux[j], rows[j], so[j]
                log.command(t, a[fl.AUX_SPEED_CMD:fl.AUX_SPEED_CMD + 4], a[fl.AUX_TILT_CMD:fl.AUX_TILT_CMD + 4])
                imu = k % sens_every == 0
                if (imu and s[ss.SO_HAS_IMU]) or s[ss.SO_HAS_MAG] or s[ss.SO_HAS_BARO] or s[ss.SO_HAS_GPS]:
                    s2 = s.copy()
                    if not imu:
                        s2[ss.SO_HAS_IMU] = 0.0
                    log.sensors(t, sensors.to_sample(t, s2))
                if k % rec_every == 0:
                    if use_ekf:
                        log.estimate(t, er[j])
                    P = SLICES
                    log.tick(t, r[P["pos"]], a[fl.AUX_QUAT:fl.AUX_QUAT + 4], r[P["vel"]], a[fl.AUX_TILT:fl.AUX_TILT + 4], a[fl.AUX_QSP:fl.AUX_QSP + 4], r,
                             a[fl.AUX_SPEED_CMD:fl.AUX_SPEED_CMD + 4], "hold")
        dropped = log.rec.dropped_nonfinite
        log.close()
        logs.append((_log_messages(log.path), dropped))
    (a, da), (b, db) = logs
    assert da == db > 0  # Foxglove messages with a non-finite number dropped alike
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x == y


def test_message_indexes_of_a_flight_log_point_at_their_messages(tmp_path):
    """Every MessageIndex entry of a recorded flight (blocks and single messages in one chunk)
    names a Message record of its channel at its log time, and every message is indexed once."""
    import zstandard
    from mcap.records import Chunk, Message, MessageIndex
    from mcap.stream_reader import StreamReader, breakup_chunk

    from tiltsil.missions.runner import fly

    res = fly(load_mission("pil_beta61"), tmp_path, plots=False, record=True, stop_after_s=6.0)
    chunks, n_msgs, n_indexed = [], 0, 0
    with open(res.mcap_path, "rb") as f:
        for rec in StreamReader(f, skip_magic=False, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                raw = zstandard.ZstdDecompressor().decompress(rec.data, max_output_size=rec.uncompressed_size) if rec.compression else rec.data
                msgs = [r for r in breakup_chunk(Chunk(**{**rec.__dict__, "compression": "", "data": raw}), validate_crc=False) if isinstance(r, Message)]
                offs, o = [], 0  # the Message records' offsets in the chunk
                while o < len(raw):
                    if raw[o] == 0x05:
                        offs.append(o)
                    o += 9 + int.from_bytes(raw[o + 1:o + 9], "little")
                assert len(offs) == len(msgs)
                chunks.append((dict(zip(offs, msgs)), []))
                n_msgs += len(offs)
            elif isinstance(rec, MessageIndex):
                chunks[-1][1].append(rec)
    for msgs, indexes in chunks:
        seen = set()
        for mi in indexes:
            for t, off in mi.records:
                m = msgs[off]
                assert (m.channel_id, m.log_time) == (mi.channel_id, t)
                assert off not in seen
                seen.add(off)
        n_indexed += len(seen)
        assert seen == set(msgs)
    assert n_indexed == n_msgs > 1000
