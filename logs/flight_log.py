"""The flight's MCAP log: what an in-process flight records, channel by channel.

:class:`FlightLog` wraps a :class:`logs.recorder.McapRecorder` for one mission; the runner
hands it plain arrays:

* :meth:`FlightLog.command` every control tick (the actuator commands given to the simulator;
  kept in a buffer and written as ``/actuators`` once per record tick -- what
  ``tiltsil replay --resimulate`` replays open loop);
* :meth:`FlightLog.tick` every record tick (``rates.record_hz``, default 50 Hz): ``/tf``
  (world -> body is the vehicle's pose), ``/setpoint/pose`` (the full-pose setpoint), ``/rotors``, ``/wrench``, ``/attitude``
  (with the reference attitude),
  ``/velocity``, ``/telemetry``, and every ``scene_every``-th record tick ``/scene`` (10 Hz);
* :meth:`FlightLog.sensors` at the sensor rate (``/sensors/imu|mag|baro``, GPS as
  ``/gps``, ``foxglove.LocationFix``); :meth:`FlightLog.event` for mission events (``/mission/events``
  and ``/log``);
* :meth:`FlightLog.estimate` every record tick of a flight on the EKF: ``/estimate/pose``,
  ``/estimate``, ``/estimate/innovations`` (:mod:`logs.estimate_channels`).

Frames: ``map`` (ENU, Foxglove's z-up convention) -> ``world`` (NED) is one static transform on
``/tf_static``; ``world`` -> ``body`` (FRD) and ``body`` -> ``rotor<i>`` are on ``/tf``.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from pathlib import Path

import numpy as np
import orjson as _orjson

from tiltsil.frames import NED_IN_ENU_QUAT_WXYZ

from . import flight_messages as fm
from . import json_templates as jt
from .estimate_channels import messages as estimate_messages
from .foxglove_scene import VehicleScene
from .flight_data import FIELDS, SAT_LEVEL, SLICES
from .recorder import McapRecorder, _dumps, clean, encode, git_commit, library_versions, log_message

SCENE_HZ = 10.0
#: columns of FlightData carried by /telemetry (what plots and replay need)
TELEMETRY_FIELDS = ("t", "pos", "pos_sp", "euler", "euler_ref", "att_err", "pos_err", "thrust_ratio", "cmd_ratio", "tilt", "demand", "saturated",
                    "att_window", "pos_window", "airborne", "step")
#: control ticks per /actuators message
ACTUATOR_BLOCK = 50
#: body -> rotor transforms are re-sent when a tilt moved by more than this [rad] (0.01 deg),
#: and at least once a second
TILT_RESEND_RAD = math.radians(0.01)
TELEMETRY_COLS = np.concatenate([np.arange(SLICES[f].start, SLICES[f].stop) for f in TELEMETRY_FIELDS])
TELEMETRY_COLUMN_NAMES = [f if FIELDS[f] == 1 else f"{f}[{i}]" for f in TELEMETRY_FIELDS for i in range(FIELDS[f])]
_TELEMETRY_HEAD = b'{"timestamp":{"sec":%d,"nsec":%d},"sim_time_us":%d,"row":'
_NUMPY = _orjson.OPT_SERIALIZE_NUMPY

_C_POS_SP, _C_EUL, _C_EUL_REF, _C_THR, _C_CMD, _C_TILT, _C_TILT_CMD, _C_SPEED, _C_WRENCH, _C_ACH, _C_DF, _C_DM = (
    SLICES[f] for f in ("pos_sp", "euler", "euler_ref", "thrust_ratio", "cmd_ratio", "tilt", "tilt_cmd", "speed", "wrench", "achieved", "d_force", "d_moment")
)
_C_DEMAND = SLICES["demand"].start
_C_ATT_ERR = SLICES["att_err"].start
_DEG = 180.0 / math.pi


_TEMPLATES: list = []


def _templates():
    """The flight's message templates (:func:`logs.flight_messages.templates`), made once."""
    if not _TEMPLATES:
        _TEMPLATES.append(fm.templates(TELEMETRY_COLUMN_NAMES))
    return _TEMPLATES[0]


def ss_has_gps() -> int:
    from tiltsil.vehicle_model.sensor_sampling import SO_HAS_GPS

    return SO_HAS_GPS


class StretchBlock:
    """The messages of a stretch of ticks (:meth:`FlightLog.stretch`): MCAP records framed in
    compiled code, keyed ``10 j + phase`` (:mod:`logs.flight_messages`), and ``own``: the
    ``(key, write)`` of the messages the log builds in Python among them. :meth:`run` writes
    all in key order, with the caller's ``(key, action)`` pairs (mission events, envelope
    samples) run in their places."""

    def __init__(self, rec, data: bytes, ch, t_ns, offsets, keys, n_channels: int):
        self.rec, self.data, self.ch, self.t_ns, self.offsets, self.keys = rec, data, ch, t_ns, offsets, keys
        self.n_channels = n_channels
        self.own: list = []
        self._pos = 0
        self._keys = keys.tolist()
        self._offs = offsets.tolist()

    def _write_until(self, key: int | None) -> None:
        a = self._pos
        n = len(self._keys)
        b = n if key is None else bisect_left(self._keys, key, a)
        if b <= a:
            return
        o0 = self._offs[a]
        self.rec.write_block(self.data[o0:self._offs[b] if b < n else len(self.data)], self.ch[a:b], self.t_ns[a:b], self.offsets[a:b], o0)
        self._pos = b

    def run(self, actions=()) -> None:
        """Write everything; ``actions``: ``(key, callable)`` of the caller, in key order."""
        acts = self.own + list(actions) if actions else self.own
        if len(acts) > 1:
            acts.sort(key=lambda x: x[0])
        for key, act in acts:
            self._write_until(key)
            act()
        self._write_until(None)


def telemetry_message(ts: dict, t: int, values: np.ndarray) -> bytes:
    """A ``/telemetry`` message (after the first, which also names the columns): the row's own
    float64 values, by orjson (Python's float formatting costs ~20x more per number); a
    non-finite value as the log's string."""
    if np.isfinite(values).all():
        return _TELEMETRY_HEAD % (ts["sec"], ts["nsec"], t) + _orjson.dumps(values, option=_NUMPY) + b"}"
    return _dumps({"timestamp": ts, "sim_time_us": int(t), "row": clean(values.tolist())})


def mission_files(mission) -> dict[str, bytes]:
    """The mission and vehicle TOML files flown, as attachments (missing files are skipped)."""
    from tiltsil.resources import resolve

    out = {}
    src = Path(mission.source)
    if src.is_file():
        out["mission.toml"] = src.read_bytes()
    try:
        vp = Path(mission.vehicle.source)
        vp = vp if vp.is_file() else resolve(mission.vehicle.source, "vehicle config")
        out["vehicle.toml"] = Path(vp).read_bytes()
    except Exception:  # noqa: BLE001 - a vehicle built in memory has no file
        pass
    return out


def mission_message(mission) -> dict:
    return {
        "name": mission.name,
        "source": mission.source,
        "vehicle": mission.vehicle.name,
        "vehicle_path": mission.vehicle_path,
        "seed": mission.seed,
        "wind": mission.wind.__dict__,
        "rates": mission.rates.__dict__,
        "verdict_rule": mission.verdict.__dict__,
        "steps": [dict(s.__dict__) for s in mission.steps],
        "telemetry_fields": {f: FIELDS[f] for f in TELEMETRY_FIELDS},
        "max_thrust_to_weight": mission.vehicle.rotor.max_thrust_to_weight,
        "duration_limit_s": mission.duration_limit_s,
        **_true_vehicle(mission),
    }


def _true_vehicle(mission) -> dict:
    """The mission's declared parameter uncertainty and the TRUE vehicle drawn from its seed
    (``missions.schema.Mission.true_vehicle``), when it declares one."""
    unc = getattr(mission, "uncertainty", None)
    if not unc:
        return {}
    from tiltsil.vehicle_model.uncertainty import spec_to_dict

    return {"uncertainty": spec_to_dict(unc), "true_vehicle": mission.true_vehicle()[1]}


def gps_message(ts: dict, g) -> dict:
    """``/gps``: the HIL_GPS-style sample (degE7, mm, cm/s, cm) as Foxglove's LocationFix: deg,
    m, covariance diag(eph^2, eph^2, epv^2) m^2, velocity m/s (ENU: x east, y north, z up)."""
    h = (g.eph_cm * 0.01) ** 2
    vv = (g.epv_cm * 0.01) ** 2
    vn, ve, vd = g.vel_ned_cm_s
    return {"timestamp": ts, "frame_id": "gps", "latitude": g.lat_deg_e7 * 1e-7, "longitude": g.lon_deg_e7 * 1e-7, "altitude": g.alt_mm * 1e-3,
            "position_covariance": [h, 0.0, 0.0, 0.0, h, 0.0, 0.0, 0.0, vv], "position_covariance_type": 2,
            "velocity": {"x": ve * 0.01, "y": vn * 0.01, "z": -vd * 0.01}}


class FlightLog:
    """The MCAP log of one in-process flight (see the module docstring)."""

    def __init__(self, path: str | Path, mission, geometry, *, epoch_us: int, control_period_us: int, record_every: int, fast: bool = True):
        cfg = mission.vehicle
        md = {"tiltsil.flight": {"mission": mission.name, "vehicle": cfg.name, "seed": str(mission.seed), "git_commit": git_commit(),
                                 "source": "tiltsil"},
              "tiltsil.versions": library_versions()}
        from .log_schemas import mission_schema

        self.rec = McapRecorder(path, fast=fast, epoch_ns=int(epoch_us) * 1000, attachments=mission_files(mission), metadata=md,
                                schemas={"/mission": mission_schema(mission)})
        self.path = self.rec.path
        self.fmax = cfg.max_thrust_n
        self.dt_us = int(control_period_us)
        self.scene = VehicleScene(geometry.position, 0.0)
        self.scene_every = max(1, int(round(1e6 / (SCENE_HZ * control_period_us * record_every))))
        self.record_every = max(1, int(record_every))
        self._n_rec = 0
        self._axes = geometry.tilt_axis.tolist()
        self._hub_list = geometry.position.tolist()
        self._hub_arr = np.ascontiguousarray(geometry.position, dtype=float)
        self._axes_arr = np.ascontiguousarray(geometry.tilt_axis, dtype=float)
        self._cm: list = []  # motor speed commands of the ticks since the last /actuators ((n, 4) arrays)
        self._ct: list = []  # tilt commands
        self._n_cmd = 0  # rows in _cm (and _ct)
        # body -> rotor transforms last sent: [sent yet, when (us)] and the tilts [rad]
        self._tst = np.zeros(2, dtype=np.int64)
        self._tsent = np.zeros(4)
        self._t_tick = 0  # time of the latest tick() and how many commands were collected then
        self._n_at_tick = 0
        self.write = self.rec.write  # (/envelope, /summary, ...)
        ch = self.rec.channel
        self._ch = {t: ch(t) for t in ("/tf", "/setpoint/pose", "/rotors", "/wrench", "/attitude", "/velocity", "/scene",
                                       "/telemetry")}
        self._foxglove = {self._ch[t] for t in ("/tf", "/setpoint/pose", "/scene")} | {ch("/gps")}
        self._sch = [ch(t) for t in ("/sensors/imu", "/sensors/mag", "/sensors/baro", "/gps")]
        self._ech: dict | None = None  # the estimator's channels (estimate())
        self._layout: dict | None = None  # the compiled path's arrays (stretch())
        self.rec.write("/mission", 0, mission_message(mission))
        w, x, y, z = NED_IN_ENU_QUAT_WXYZ
        self.rec.write("/tf_static", 0, {"timestamp": self.rec.stamp(0), "parent_frame_id": "map", "child_frame_id": "world",
                                         "translation": {"x": 0.0, "y": 0.0, "z": 0.0}, "rotation": {"x": x, "y": y, "z": z, "w": w}})
        # the GPS fix's frame (foxglove.LocationFix frame_id "gps"): the antenna at the centre of gravity
        self.rec.write("/tf_static", 0, {"timestamp": self.rec.stamp(0), "parent_frame_id": "body", "child_frame_id": "gps",
                                         "translation": {"x": 0.0, "y": 0.0, "z": 0.0}, "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}})
        self.rec.write("/log", 0, log_message(self.rec.stamp(0), "info", f"mission {mission.name} on {cfg.name}, seed {mission.seed}"))

    # ------------------------------------------------------------- per control tick
    def command(self, time_us: int, motor_speed_rad_s: np.ndarray, tilt_rad: np.ndarray) -> None:
        """The actuator command of this control tick (given to ``Simulator.command``); copied.
        Call it every control tick, before :meth:`tick` of the same tick."""
        self._commands(np.array(motor_speed_rad_s, dtype=float).reshape(1, 4), np.array(tilt_rad, dtype=float).reshape(1, 4))

    def _commands(self, speed: np.ndarray, tilt: np.ndarray) -> None:
        """Commands of ``len(speed)`` consecutive ticks ((n, 4) each; kept by reference)."""
        self._cm.append(speed)
        self._ct.append(tilt)
        self._n_cmd += len(speed)

    def flush_commands(self, t_last: int | None = None, n: int | None = None) -> None:
        """Write the first ``n`` commands collected (default: all) as one ``/actuators``
        message; the last one is the tick at ``t_last`` (default: the latest :meth:`tick`'s
        time)."""
        n = self._n_cmd if n is None else n
        if not n:
            return
        if t_last is None:
            t_last = self._t_tick + (n - self._n_at_tick) * self.dt_us
        self._write_commands(int(t_last), n)
        self._n_at_tick = 0

    def _write_commands(self, t_last: int, n: int) -> None:
        """``/actuators`` of the first ``n`` commands collected, the last at ``t_last``."""
        t0 = t_last - (n - 1) * self.dt_us
        cm = np.concatenate(self._cm) if len(self._cm) > 1 else self._cm[0]
        ct = np.concatenate(self._ct) if len(self._ct) > 1 else self._ct[0]
        self.rec.write("/actuators", t0, {"t0_us": t0, "dt_us": self.dt_us, "motor_speed_rad_s": np.ascontiguousarray(cm[:n]), "tilt_rad": np.ascontiguousarray(ct[:n])})
        rest = self._n_cmd - n
        self._cm, self._ct = ([cm[n:]], [ct[n:]]) if rest else ([], [])
        self._n_cmd = rest

    # ------------------------------------------------------------- per record tick
    def tick(self, t: int, position_ned, quat, velocity_ned, tilt_rad, setpoint_quat, row: np.ndarray, motor_speed_cmd, step_kind: str) -> None:
        """The record-rate messages at sim time ``t`` [us], from the tick's state arrays, its
        FlightData row and the motor speed command; the numbers are the row's (same float64
        values, degrees as the row holds them). (The general path, one record tick; an
        in-process flight writes whole stretches with :meth:`stretch`.)"""
        rec = self.rec
        if self._n_cmd >= ACTUATOR_BLOCK:
            self.flush_commands(t)
        self._t_tick, self._n_at_tick = t, self._n_cmd
        ts = rec.stamp(t)
        R = row.tolist()
        C = self._ch
        out: list = []
        q = quat.tolist()
        tl = tilt_rad.tolist()
        rotors = []
        # body -> rotor<i> only when a tilt moved by more than TILT_RESEND_RAD since it was last
        # sent (Foxglove holds a frame's latest transform; the exact tilts are in /rotors)
        last = self._tsent.tolist()
        if not self._tst[0] or max(abs(x - y) for x, y in zip(tl, last)) > TILT_RESEND_RAD or t - int(self._tst[1]) >= 1_000_000:
            self._tst[:] = (1, t)
            self._tsent[:] = tl
            for i, a in enumerate(tl):
                ax = self._axes[i]
                h = 0.5 * a
                s, c = (math.sin(h), math.cos(h)) if math.isfinite(h) else (math.nan, math.nan)  # (math raises on inf; the kernel gives NaN)
                rotors.append((self._hub_list[i], [s * ax[0], s * ax[1], s * ax[2], c]))
        out.append((C["/tf"], fm.tf_message(ts, position_ned.tolist(), q, rotors)))
        psp = R[_C_POS_SP]
        if psp[0] == psp[0]:  # (no setpoint pose before the mission sets one)
            out.append((C["/setpoint/pose"], fm.setpoint_message(ts, psp, setpoint_quat.tolist())))
        eref = R[_C_EUL_REF]
        thr = R[_C_THR]
        cmd = R[_C_CMD]
        sat = [1.0 if c >= SAT_LEVEL else 0.0 for c in cmd]
        demand = R[_C_DEMAND]
        out.append((C["/rotors"], fm.rotors_message(ts, [x * self.fmax for x in thr], thr, cmd, R[_C_SPEED], motor_speed_cmd.tolist(), R[_C_TILT],
                                                    R[_C_TILT_CMD], sat, demand)))
        out.append((C["/wrench"], fm.wrench_message(ts, R[_C_WRENCH], R[_C_ACH], R[_C_DF], R[_C_DM])))
        eul = R[_C_EUL]
        # angle of body z from the world's vertical: cos = R33 = 1 - 2 (x^2 + y^2)
        c33 = 1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2])
        out.append((C["/attitude"], fm.attitude_message(ts, [e * _DEG for e in eul], math.degrees(math.acos(max(-1.0, min(1.0, c33)))), R[_C_ATT_ERR],
                                                        [e * _DEG for e in eref])))
        out.append((C["/velocity"], fm.velocity_message(ts, velocity_ned.tolist())))
        items = []
        if self._n_rec % self.scene_every == 0:
            items.append((C["/scene"], self.scene.encoded(ts, thr, sat, demand == demand and demand > 1.0)))
        if self._n_rec == 0:
            items.append((C["/telemetry"], _dumps(fm.telemetry_message(ts, int(t), clean(row[TELEMETRY_COLS].tolist()), TELEMETRY_COLUMN_NAMES))))
        else:
            items.append((C["/telemetry"], telemetry_message(ts, t, row[TELEMETRY_COLS])))
        self._put_all(t, out, items)
        self._n_rec += 1

    # ------------------------------------------------------------- many ticks at once
    def stretch(self, k0: int, t0: int, rows: np.ndarray, aux: np.ndarray, srows: np.ndarray, erows: np.ndarray, *, use_ekf: bool, sens_every: int,
                aux_layout: tuple, gps_of) -> "StretchBlock":
        """The messages of ``len(rows)`` consecutive control ticks, the first being tick number
        ``k0`` at sim time ``t0`` [us]: per tick ``j`` its FlightData row ``rows[j]``, aux
        numbers ``aux[j]`` (``aux_layout`` = the offsets of quaternion, setpoint quaternion,
        tilts, motor speed command and tilt command), sensor output ``srows[j]`` and estimate
        record ``erows[j]``; ``gps_of(t, srow)`` gives the tick's ``GpsSample``. Everything the
        per-record-tick methods (:meth:`command`, :meth:`sensors`, :meth:`estimate`,
        :meth:`tick`) would write for these ticks, the same messages in the same order, with
        the record- and sensor-rate ones built in compiled code
        (:mod:`logs.flight_messages`). Nothing is written until :meth:`StretchBlock.run`."""
        K = len(rows)
        rec = self.rec
        L = self._stretch_layout(K, aux_layout)
        V, IV, m_tid, m_ch, m_tns, m_key, offs = L["buffers"]
        nm, nv, ni, dropped = fm.stretch_values(K, k0, t0, self.dt_us, rec.epoch_ns, self.record_every, sens_every, use_ekf, self._n_rec, rows, aux,
                                                srows, erows, fm.ROW_COLS, TELEMETRY_COLS, self.fmax, SAT_LEVEL, TILT_RESEND_RAD, self._hub_arr,
                                                self._axes_arr, L["ip"], self._tst, self._tsent, L["chs"], V, IV, m_tid, m_ch, m_tns, m_key)
        rec.dropped_nonfinite += dropped
        out, seq, bulk = L["out"], L["seq"], L["bulk_channels"]
        rec.sequences(bulk, seq)
        n = jt.assemble(out, m_tid, m_ch, m_tns, nm, V, *jt.float_text(V[:nv]), IV, seq, *L["templates"], offs)
        rec.set_sequences(bulk, seq)
        block = StretchBlock(rec, out[:n].tobytes(), m_ch[:nm].copy(), m_tns[:nm].copy(), offs[:nm].copy(), m_key[:nm].copy(), L["n_channels"])
        # ---- the Python-built messages among them: /gps, /actuators, /scene
        a_spd, a_tilt = aux_layout[3], aux_layout[4]
        n_before = self._n_cmd
        self._commands(aux[:K, a_spd:a_spd + 4].copy(), aux[:K, a_tilt:a_tilt + 4].copy())
        own = block.own
        for j in np.flatnonzero(srows[:K, ss_has_gps()] != 0.0).tolist():
            t = t0 + j * self.dt_us
            own.append((10 * j + fm.PH_GPS, self._gps_writer(t, gps_of(t, srows[j]))))
        re = self.record_every
        pend, pos = n_before, -1
        n_rec = self._n_rec
        for j in range((-k0) % re, K, re):
            t = t0 + j * self.dt_us
            pend += j - pos
            pos = j
            if pend >= ACTUATOR_BLOCK:
                own.append((10 * j + fm.PH_ACTUATORS, self._flush_writer(t, pend)))
                pend = 0
            self._t_tick, self._n_at_tick = t, pend
            if n_rec % self.scene_every == 0:
                own.append((10 * j + fm.PH_SCENE, self._scene_writer(t, rows[j])))
            n_rec += 1
        self._n_rec = n_rec
        return block

    def _gps_writer(self, t: int, g):
        return lambda: self._put_all(t, [(self._sch[3], gps_message(self.rec.stamp(t), g))])

    def _flush_writer(self, t: int, n: int):
        return lambda: self._write_commands(t, n)

    def _scene_writer(self, t: int, row: np.ndarray):
        def write():
            thr = row[_C_THR].tolist()
            sat = [1.0 if c >= SAT_LEVEL else 0.0 for c in row[_C_CMD].tolist()]
            demand = float(row[_C_DEMAND])
            self.rec.write_many(t, [(self._ch["/scene"], self.scene.encoded(self.rec.stamp(t), thr, sat, demand == demand and demand > 1.0))])

        return write

    def _stretch_layout(self, K: int, aux_layout: tuple) -> dict:
        """The compiled path's fixed arrays (made once) and buffers for ``K`` ticks."""
        L = self._layout
        if L is None:
            ts = _templates()
            L = self._layout = {"ts": ts, "templates": ts.arrays()[:7], "K": 0}
            chs = np.array([self.rec.channel(topic) for topic in fm.TOPICS], dtype=np.int64)
            L["chs"] = chs
            L["bulk_channels"] = np.unique(chs)
            L["n_channels"] = int(chs.max()) + 1
            L["seq"] = np.zeros(L["n_channels"], dtype=np.int64)
            L["ip"] = fm.kernel_params(tuple(aux_layout[:4]))
            self._foxglove.add(self.rec.channel("/estimate/pose"))
        if K > L["K"]:
            ts = L["ts"]
            nf = [c[0] for c in ts.counts]
            nint = [c[1] for c in ts.counts]
            per_rec = sum(nf[fm.T_EPOSE:]), sum(nint[fm.T_EPOSE:]), sum(ts.literal_bytes(t) for t in range(fm.T_EPOSE, len(nf)))
            per_tick = sum(nf[:fm.T_EPOSE]), sum(nint[:fm.T_EPOSE]), sum(ts.literal_bytes(t) for t in range(fm.T_EPOSE))
            n_rec = K // self.record_every + 1
            nfl = n_rec * per_rec[0] + K * per_tick[0]
            nin = n_rec * per_rec[1] + K * per_tick[1]
            nmsg = n_rec * (len(nf) - fm.T_EPOSE) + K * fm.T_EPOSE
            L["buffers"] = (np.empty(nfl), np.empty(nin, dtype=np.int64), np.empty(nmsg, dtype=np.int64), np.empty(nmsg, dtype=np.int64),
                            np.empty(nmsg, dtype=np.int64), np.empty(nmsg, dtype=np.int64), np.empty(nmsg, dtype=np.int64))
            L["out"] = np.empty(jt.bound(nmsg, n_rec * per_rec[2] + K * per_tick[2], nfl, nin), dtype=np.uint8)
            L["K"] = K
        return L

    # ------------------------------------------------------------- sensors, events
    def sensors(self, t: int, smp) -> None:
        """The sensor sample of this tick: ``/sensors/imu|mag|baro`` and ``/gps``
        (``foxglove.LocationFix``), written together."""
        rec = self.rec
        ts = rec.stamp(t)
        out = []
        C = self._sch
        if smp.gyro is not None:
            out.append((C[0], fm.imu_message(ts, smp.accel.tolist(), smp.gyro.tolist())))
        if smp.mag is not None:
            out.append((C[1], fm.mag_message(ts, smp.mag.tolist())))
        if smp.baro is not None:
            b = smp.baro
            out.append((C[2], fm.baro_message(ts, b.abs_pressure_hpa, b.pressure_alt_m, b.temperature_c)))
        if smp.gps is not None:
            out.append((C[3], gps_message(ts, smp.gps)))
        self._put_all(t, out)

    def estimate(self, t: int, er: np.ndarray) -> None:
        """The estimator's channels from one estimate record row (:mod:`logs.estimate_channels`)."""
        if self._ech is None:
            self._ech = {topic: self.rec.channel(topic) for topic in ("/estimate/pose", "/estimate", "/estimate/innovations")}
            self._foxglove.add(self._ech["/estimate/pose"])
        ts = self.rec.stamp(t)
        self._put_all(t, [(self._ech[topic], msg) for topic, msg in estimate_messages(ts, er)])

    def _put_all(self, t: int, out: list, extra: tuple = ()) -> None:
        """Encode ``[(channel, dict)]`` (non-finite numbers: the log's strings; a Foxglove
        message with one is dropped and counted) and write them with ``extra`` encoded ones."""
        rec = self.rec
        items = []
        fox = self._foxglove
        for ch, msg in out:
            data = _dumps(msg)
            if b"null" in data:  # a non-finite number (orjson writes null): the log's representation
                data, finite = encode(msg)
                if not finite and ch in fox:
                    rec.dropped_nonfinite += 1
                    continue
            items.append((ch, data))
        items.extend(extra)
        rec.write_many(t, items)

    def event(self, ev) -> None:
        d = ev.as_dict()
        self.rec.write("/mission/events", ev.time_us, d)
        bad = any(w in str(d.get("event", "")) for w in ("fail", "timeout", "abort"))
        self.rec.write("/log", ev.time_us, log_message(self.rec.stamp(ev.time_us), "warning" if bad else "info",
                                                       f"steps[{d['step_index']}] {d['kind']}: {d['event']} {d.get('detail') or ''}".strip()))

    def warn(self, t: int, text: str) -> None:
        self.rec.write("/log", t, log_message(self.rec.stamp(t), "warning", text))

    def close(self, status: str = "finished", detail: str = "") -> Path:
        self.flush_commands()
        return self.rec.close(status, detail)
