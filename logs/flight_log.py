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
  and ``/log``).

Frames: ``map`` (ENU, Foxglove's z-up convention) -> ``world`` (NED) is one static transform on
``/tf_static``; ``world`` -> ``body`` (FRD) and ``body`` -> ``rotor<i>`` are on ``/tf``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import orjson as _orjson

from tiltsil.frames import NED_IN_ENU_QUAT_WXYZ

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
        self._n_rec = 0
        self._axes = geometry.tilt_axis.tolist()
        self._hubs = [{"x": p[0], "y": p[1], "z": p[2]} for p in geometry.position.tolist()]
        self._cm: list = []  # motor speed commands of the ticks since the last /actuators (lists of 4)
        self._ct: list = []  # tilt commands
        self._tilt_sent: list | None = None  # tilts of the last body -> rotor transforms sent, and when
        self._tilt_sent_us = 0
        self._t_tick = 0  # time of the latest tick() and how many commands were collected then
        self._n_at_tick = 0
        self.write = self.rec.write  # (/envelope, /summary, ...)
        ch = self.rec.channel
        self._ch = {t: ch(t) for t in ("/tf", "/setpoint/pose", "/rotors", "/wrench", "/attitude", "/velocity", "/scene",
                                       "/telemetry")}
        self._foxglove = {self._ch[t] for t in ("/tf", "/setpoint/pose", "/scene")} | {ch("/gps")}
        self._sch = [ch(t) for t in ("/sensors/imu", "/sensors/mag", "/sensors/baro", "/gps")]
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
        self._cm.append(np.array(motor_speed_rad_s, dtype=float))
        self._ct.append(np.array(tilt_rad, dtype=float))

    def command_sinks(self):
        """``(append_motor, append_tilt)``: the fast form of :meth:`command` for a runner whose
        command arrays are fresh every tick (kept by reference until the next ``/actuators``)."""
        return self._cm.append, self._ct.append

    def flush_commands(self, t_last: int | None = None) -> None:
        """Write the commands collected so far as one ``/actuators`` message; the last one is
        the tick at ``t_last`` (default: the latest :meth:`tick`'s time)."""
        cm, ct = self._cm, self._ct
        n = min(len(cm), len(ct))
        if not n:
            return
        if t_last is None:
            t_last = self._t_tick + (n - self._n_at_tick) * self.dt_us
        t0 = int(t_last) - (n - 1) * self.dt_us
        self.rec.write("/actuators", t0, {"t0_us": t0, "dt_us": self.dt_us, "motor_speed_rad_s": np.array(cm[:n]).tolist(),
                                          "tilt_rad": np.array(ct[:n]).tolist()})
        del cm[:n], ct[:n]
        self._n_at_tick = 0

    # ------------------------------------------------------------- per record tick
    def tick(self, t: int, position_ned, quat, velocity_ned, tilt_rad, setpoint_quat, row: np.ndarray, motor_speed_cmd, step_kind: str) -> None:
        """The record-rate messages at sim time ``t`` [us], from the tick's state arrays, its
        FlightData row and the motor speed command; the numbers are the row's (same float64
        values, degrees as the row holds them)."""
        rec = self.rec
        if len(self._cm) >= ACTUATOR_BLOCK:
            self.flush_commands(t)
        self._t_tick, self._n_at_tick = t, len(self._cm)
        ts = rec.stamp(t)
        R = row.tolist()
        C = self._ch
        out: list = []
        q = quat.tolist()
        p = position_ned.tolist()
        rot = {"x": q[1], "y": q[2], "z": q[3], "w": q[0]}
        pos = {"x": p[0], "y": p[1], "z": p[2]}
        tf = [{"timestamp": ts, "parent_frame_id": "world", "child_frame_id": "body", "translation": pos, "rotation": rot}]
        axes, hubs = self._axes, self._hubs
        tl = tilt_rad.tolist()
        last = self._tilt_sent
        # body -> rotor<i> only when a tilt moved by more than TILT_RESEND_RAD since it was last
        # sent (Foxglove holds a frame's latest transform; the exact tilts are in /rotors)
        if last is None or max(abs(x - y) for x, y in zip(tl, last)) > TILT_RESEND_RAD or t - self._tilt_sent_us >= 1_000_000:
            self._tilt_sent, self._tilt_sent_us = tl, t
            for i, a in enumerate(tl):
                ax = axes[i]
                s = math.sin(0.5 * a)
                tf.append({"timestamp": ts, "parent_frame_id": "body", "child_frame_id": f"rotor{i + 1}", "translation": hubs[i],
                           "rotation": {"x": s * ax[0], "y": s * ax[1], "z": s * ax[2], "w": math.cos(0.5 * a)}})
        out.append((C["/tf"], {"transforms": tf}))
        psp = R[_C_POS_SP]
        qsp = setpoint_quat.tolist()
        if psp[0] == psp[0]:  # (no setpoint pose before the mission sets one)
            out.append((C["/setpoint/pose"], {"timestamp": ts, "frame_id": "world", "pose": {"position": {"x": psp[0], "y": psp[1], "z": psp[2]},
                                                                                         "orientation": {"x": qsp[1], "y": qsp[2], "z": qsp[3], "w": qsp[0]}}}))
        eref = R[_C_EUL_REF]
        thr = R[_C_THR]
        cmd = R[_C_CMD]
        sat = [1.0 if c >= SAT_LEVEL else 0.0 for c in cmd]
        demand = R[_C_DEMAND]
        out.append((C["/rotors"], {"timestamp": ts, "thrust_n": [x * self.fmax for x in thr], "thrust_ratio": thr, "thrust_cmd_ratio": cmd,
                                 "speed_rad_s": R[_C_SPEED], "speed_cmd_rad_s": motor_speed_cmd.tolist(), "tilt_deg": R[_C_TILT],
                                 "tilt_cmd_deg": R[_C_TILT_CMD], "saturated": sat, "demand_ratio": demand}))
        out.append((C["/wrench"], {"timestamp": ts, "requested_frd": R[_C_WRENCH], "achieved_frd": R[_C_ACH], "force_disturbance_ned": R[_C_DF],
                                 "moment_disturbance_frd": R[_C_DM]}))
        eul = R[_C_EUL]
        # angle of body z from the world's vertical: cos = R33 = 1 - 2 (x^2 + y^2)
        c33 = 1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2])
        out.append((C["/attitude"], {"timestamp": ts, "roll_deg": eul[0] * _DEG, "pitch_deg": eul[1] * _DEG, "yaw_deg": eul[2] * _DEG,
                                   "tilt_from_vertical_deg": math.degrees(math.acos(max(-1.0, min(1.0, c33)))), "attitude_error_deg": R[_C_ATT_ERR],
                                   "roll_ref_deg": eref[0] * _DEG, "pitch_ref_deg": eref[1] * _DEG, "yaw_ref_deg": eref[2] * _DEG}))
        v = velocity_ned.tolist()
        out.append((C["/velocity"], {"timestamp": ts, "ned": {"x": v[0], "y": v[1], "z": v[2]}}))
        items = []
        if self._n_rec % self.scene_every == 0:
            items.append((C["/scene"], self.scene.encoded(ts, thr, sat, demand == demand and demand > 1.0)))
        if self._n_rec == 0:
            items.append((C["/telemetry"], _dumps({"timestamp": ts, "sim_time_us": int(t), "columns": TELEMETRY_COLUMN_NAMES,
                                                   "row": clean(row[TELEMETRY_COLS].tolist())})))
        else:
            items.append((C["/telemetry"], telemetry_message(ts, t, row[TELEMETRY_COLS])))
        self._put_all(t, out, items)
        self._n_rec += 1

    # ------------------------------------------------------------- sensors, events
    def sensors(self, t: int, smp) -> None:
        """The sensor sample of this tick: ``/sensors/imu|mag|baro`` and ``/gps``
        (``foxglove.LocationFix``), written together."""
        rec = self.rec
        ts = rec.stamp(t)
        out = []
        C = self._sch
        if smp.gyro is not None:
            out.append((C[0], {"timestamp": ts, "accel_m_s2": smp.accel.tolist(), "gyro_rad_s": smp.gyro.tolist()}))
        if smp.mag is not None:
            out.append((C[1], {"timestamp": ts, "mag_gauss": smp.mag.tolist()}))
        if smp.baro is not None:
            b = smp.baro
            out.append((C[2], {"timestamp": ts, "abs_pressure_hpa": b.abs_pressure_hpa, "pressure_alt_m": b.pressure_alt_m, "temperature_c": b.temperature_c}))
        if smp.gps is not None:
            g = smp.gps
            h = (g.eph_cm * 0.01) ** 2
            vv = (g.epv_cm * 0.01) ** 2
            vn, ve, vd = g.vel_ned_cm_s
            # the HIL_GPS-style sample (degE7, mm, cm/s, cm) as Foxglove's LocationFix: deg, m,
            # covariance diag(eph^2, eph^2, epv^2) m^2, velocity m/s
            out.append((C[3], {"timestamp": ts, "frame_id": "gps", "latitude": g.lat_deg_e7 * 1e-7, "longitude": g.lon_deg_e7 * 1e-7,
                               "altitude": g.alt_mm * 1e-3, "position_covariance": [h, 0.0, 0.0, 0.0, h, 0.0, 0.0, 0.0, vv],
                               "position_covariance_type": 2,
                               # Foxglove's velocity is ENU (x east, y north, z up), m/s
                               "velocity": {"x": ve * 0.01, "y": vn * 0.01, "z": -vd * 0.01}}))
        self._put_all(t, out)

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
