"""``tiltsil ulog2mcap``: a PX4 ULog as a Foxglove-native MCAP in tiltsil's layout.

Channels (same names and schemas as a ``tiltsil fly`` log, :mod:`logs.recorder`):

* ``/tf_static``: map (ENU) -> world (NED), body -> gps (the GPS fix's frame, at the centre of
  gravity); ``/tf``: world -> body from ``vehicle_attitude`` and ``vehicle_local_position``
  (body -> rotor<i> at the servo tilts when a vehicle is given);
* ``/attitude`` (deg) with the setpoint attitude (``vehicle_attitude_setpoint.q_d``, held until
  the next one) and the angle between them; ``/velocity`` (m/s);
* ``/setpoint/pose``: ``trajectory_setpoint`` positions with the attitude setpoint's orientation;
* ``/px4/actuators``: PX4's normalised motor command per motor and servo command per servo, by
  PX4's own mapping (:mod:`logs.px4_actuators`);
* with ``--config V`` only (V's thrust model, asked for): ``/rotors`` (thrust ratios of the lift
  motors through V's model), ``/envelope``, ``/scene``;
* ``/gps`` (``foxglove.LocationFix``), ``/log`` (PX4's messages and decoded events).

Log time = the ULog timestamp anchored to UTC by the GPS receiver's UTC time. A log without one
holds no date: its log time is PX4's time since boot (epoch 0, shown as 1970 in Foxglove) and
``date`` says ``absent`` -- no date is made up.

Every row that is not written is counted, per channel and reason (``dropped``). The output is
written to ``<out>.part`` and renamed only when the conversion succeeded; a ULog that cannot be
read is refused with one line (:class:`logs.log_reader.LogError`), a damaged one is converted up
to its damage (:mod:`logs.ulog_source`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .log_reader import LogError
from .recorder import McapRecorder, library_versions, log_message

#: PX4 log level (syslog) -> foxglove.Log level
_LEVEL = {"emergency": "fatal", "alert": "fatal", "critical": "fatal", "error": "error", "warning": "warning", "notice": "info", "info": "info",
          "debug": "debug"}
_MAX_T_NS = 2**63 - 1


def _zoh(t_src: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index of the latest ``t_src`` sample at or before each ``t`` (-1: none yet)."""
    return np.searchsorted(t_src, t, side="right") - 1


def convert(path: str | Path, out: str | Path | None = None, config: str | Path | None = None) -> dict:
    """Convert ``path``; the result names what was written, from which topics, and what was
    dropped. One-line :class:`LogError` on a file that cannot be converted (nothing is left
    under the output name)."""
    from tiltsil.config import load_vehicle

    from .ulog_source import read_ulog

    p = Path(path)
    tr = read_ulog(p)
    cfg = load_vehicle(config) if config is not None else None
    dst = Path(out) if out is not None else p.with_suffix(".mcap")
    epoch_us = tr.utc_epoch_us if tr.utc_epoch_us is not None and tr.utc_epoch_us >= 0 else 0
    t0 = int(tr.attitude.t_us[0])
    md = {"tiltsil.ulog": {"source": "px4-ulog", "ulog": p.name, **{f"topic.{k}": v or "absent" for k, v in tr.topics.items()},
                           "vehicle": cfg.name if cfg else "", "t0_us": str(t0),
                           "date": "from the GPS UTC time" if tr.utc_epoch_us is not None else "absent (log time = PX4 time since boot)",
                           "mapping": tr.mapping.source if tr.mapping else "", "vehicle_type": tr.mapping.vehicle if tr.mapping else ""},
          "tiltsil.versions": library_versions(),
          "px4.info": {k: v for k, v in tr.info.items() if k.startswith(("ver_", "sys_"))}}
    att = {"vehicle.toml": Path(cfg.source).read_bytes()} if cfg is not None and Path(cfg.source).is_file() else {}
    from .log_schemas import PX4_ACTUATORS

    rec = McapRecorder(dst, epoch_ns=epoch_us * 1000, metadata=md, attachments=att, library="tiltsil ulog2mcap", live=None,
                       schemas={"/px4/actuators": PX4_ACTUATORS})
    try:
        counts, dropped = _write_all(rec, tr, cfg, t0)
        rec.close("finished")
    except BaseException as e:
        rec.discard()
        if isinstance(e, (LogError, KeyboardInterrupt, SystemExit)):
            raise
        raise LogError(f"{p}: cannot convert ({type(e).__name__}: {e})"[:400]) from None
    return {"mcap": str(rec.path), "source": "px4-ulog", "channels": counts, "topics_used": tr.topics,
            "topics_absent": [k for k, v in tr.topics.items() if v is None], "epoch_us": epoch_us if tr.utc_epoch_us is not None else None,
            "date": "gps" if tr.utc_epoch_us is not None else "absent", "mapping": tr.mapping.as_dict() if tr.mapping else None,
            "rows": tr.rows, "dropped": dropped, "px4_events": tr.events, "warnings": tr.warnings, "dropped_nonfinite": rec.dropped_nonfinite}


def _write_all(rec: McapRecorder, tr, cfg, t0: int) -> tuple[dict, dict]:
    from tiltsil.frames import NED_IN_ENU_QUAT_WXYZ, quat_angle, quat_to_euler

    from .envelope_check import decimate, margins, thrust_ratio_from_motor_outputs, tilt_deg_from_servo_outputs
    from .flight_data import SAT_LEVEL
    from .foxglove_scene import VehicleScene

    counts: dict = {}
    dropped: dict = {}

    def drop(topic: str, why: str, n: int = 1) -> None:
        if n:
            d = dropped.setdefault(topic, {})
            d[why] = d.get(why, 0) + int(n)

    def w(topic, t_us, msg):
        if not 0 <= rec.epoch_ns + int(t_us) * 1000 <= _MAX_T_NS:
            drop(topic, "time out of range")
            return
        before = rec.dropped_nonfinite
        rec.write(topic, t_us, msg)
        if rec.dropped_nonfinite != before:
            drop(topic, "a non-finite number in a Foxglove message")
            return
        counts[topic] = counts.get(topic, 0) + 1

    wq, xq, yq, zq = NED_IN_ENU_QUAT_WXYZ
    zero = {"x": 0.0, "y": 0.0, "z": 0.0}
    w("/tf_static", t0, {"timestamp": rec.stamp(t0), "parent_frame_id": "map", "child_frame_id": "world", "translation": zero,
                         "rotation": {"x": xq, "y": yq, "z": zq, "w": wq}})
    w("/tf_static", t0, {"timestamp": rec.stamp(t0), "parent_frame_id": "body", "child_frame_id": "gps", "translation": zero,
                         "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}})
    pos, vel, asp = tr.position, tr.velocity, tr.attitude_sp
    hover = tr.hover_columns
    geom = scene = None
    n_rot = 0
    if cfg is not None:
        from tiltsil.vehicle_model.rotor_geometry import geometry_from_config

        geom = geometry_from_config(cfg)
        n_rot = len(geom.position)
        scene = VehicleScene(geom.position, 0.0)
        axes = geom.tilt_axis.tolist()
        hubs = [{"x": h[0], "y": h[1], "z": h[2]} for h in geom.position.tolist()]
    tilts = None
    if cfg is not None and tr.servos is not None:
        tilts = np.radians(tilt_deg_from_servo_outputs(cfg, tr.servos.v[:, :n_rot]))
    # attitude (+ setpoint, held) and /tf
    att_t = tr.attitude.t_us
    k_sp = _zoh(asp.t_us, att_t) if asp is not None else np.full(len(att_t), -1)
    k_pos = np.clip(_zoh(pos.t_us, att_t), 0, len(pos.t_us) - 1) if pos is not None and len(pos.t_us) else None
    k_tl = np.clip(_zoh(tr.servos.t_us, att_t), 0, None) if tilts is not None else None
    nan_q = 0
    for i, t in enumerate(att_t.tolist()):
        q = tr.attitude.v[i].tolist()
        if not all(math.isfinite(x) for x in q):
            nan_q += 1
            continue
        ts = rec.stamp(t)
        rot = {"x": q[1], "y": q[2], "z": q[3], "w": q[0]}
        tf = []
        if k_pos is not None:
            pp = pos.v[k_pos[i]].tolist()
            if all(math.isfinite(x) for x in pp):
                tf.append({"timestamp": ts, "parent_frame_id": "world", "child_frame_id": "body", "translation": {"x": pp[0], "y": pp[1], "z": pp[2]},
                           "rotation": rot})
        if geom is not None:
            al = tilts[k_tl[i]] if tilts is not None else np.zeros(n_rot)
            for r, a in enumerate(al.tolist()):
                s = math.sin(0.5 * a)
                ax = axes[r]
                tf.append({"timestamp": ts, "parent_frame_id": "body", "child_frame_id": f"rotor{r + 1}", "translation": hubs[r],
                           "rotation": {"x": s * ax[0], "y": s * ax[1], "z": s * ax[2], "w": math.cos(0.5 * a)}})
        if tf:
            w("/tf", t, {"transforms": tf})
        qa = np.asarray(q, dtype=float)
        e = quat_to_euler(qa)
        c33 = 1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2])
        m = {"timestamp": ts, "roll_deg": math.degrees(e[0]), "pitch_deg": math.degrees(e[1]), "yaw_deg": math.degrees(e[2]),
             "tilt_from_vertical_deg": math.degrees(math.acos(max(-1.0, min(1.0, c33)))), "attitude_error_deg": math.nan}
        if k_sp[i] >= 0:
            qs = asp.v[k_sp[i]]
            if np.isfinite(qs).all() and abs(np.linalg.norm(qs) - 1.0) < 1e-3:
                er = quat_to_euler(np.ascontiguousarray(qs))
                m.update(attitude_error_deg=math.degrees(quat_angle(qa, qs)), roll_ref_deg=math.degrees(er[0]), pitch_ref_deg=math.degrees(er[1]),
                         yaw_ref_deg=math.degrees(er[2]))
        w("/attitude", t, m)
    drop("/attitude", "vehicle_attitude rows with a NaN quaternion", nan_q)
    if vel is not None:
        for i, t in enumerate(vel.t_us.tolist()):
            v = vel.v[i].tolist()
            w("/velocity", t, {"ned": {"x": v[0], "y": v[1], "z": v[2]}})
    if tr.position_sp is not None:
        sp = tr.position_sp
        k = _zoh(asp.t_us, sp.t_us) if asp is not None else np.full(len(sp.t_us), -1)
        for i, t in enumerate(sp.t_us.tolist()):
            v = sp.v[i].tolist()
            if not all(math.isfinite(x) for x in v):
                drop("/setpoint/pose", f"{sp.topic} rows with a NaN position (PX4: that axis is not position-controlled)")
                continue
            if k[i] < 0 or not np.isfinite(asp.v[k[i]]).all():
                drop("/setpoint/pose", "no attitude setpoint yet (vehicle_attitude_setpoint)")
                continue
            qs = asp.v[k[i]].tolist()
            w("/setpoint/pose", t, {"timestamp": rec.stamp(t), "frame_id": "world",
                                    "pose": {"position": {"x": v[0], "y": v[1], "z": v[2]}, "orientation": {"x": qs[1], "y": qs[2], "z": qs[3], "w": qs[0]}}})
    sv = tr.servo_commands
    if tr.motors is not None:
        ks = _zoh(sv.t_us, tr.motors.t_us) if sv is not None else None
        for i, t in enumerate(tr.motors.t_us.tolist()):
            msg = {"motor_command": tr.motors.v[i].tolist()}
            if ks is not None and ks[i] >= 0:
                msg["servo_command"] = sv.v[ks[i]].tolist()
            w("/px4/actuators", t, msg)
    elif sv is not None:
        drop("/px4/actuators", "servo commands without motor commands", len(sv.t_us))
    if cfg is not None and tr.motor_output is not None and hover:
        u = tr.motor_output.v[:, hover[:n_rot]]
        thr = thrust_ratio_from_motor_outputs(cfg, u)
        kt = np.clip(_zoh(tr.servos.t_us, tr.motors.t_us), 0, None) if tilts is not None else None
        for i, t in enumerate(tr.motors.t_us.tolist()):
            r = thr[i].tolist()
            sat = [1.0 if x >= SAT_LEVEL else 0.0 for x in r]
            msg = {"thrust_n": [x * cfg.max_thrust_n for x in r], "thrust_ratio": r, "saturated": sat}
            if kt is not None:
                msg["tilt_deg"] = np.degrees(tilts[kt[i]]).tolist()
            w("/rotors", t, msg)
            if i % 5 == 0 and len(r) == n_rot:
                w("/scene", t, scene.message(rec.stamp(t), r, sat, False))
    if cfg is not None:
        idx = decimate((tr.attitude.t_us - t0) * 1e-6, 10.0)
        eul = np.array([quat_to_euler(np.ascontiguousarray(tr.attitude.v[i])) for i in idx]).reshape(-1, 3)
        ok = np.isfinite(eul).all(axis=1)
        mg = np.full(len(idx), np.nan)
        if ok.any():
            mg[ok] = margins(cfg, eul[ok, 0], eul[ok, 1])
        for k, i in enumerate(idx.tolist()):
            w("/envelope", int(tr.attitude.t_us[i]), {"roll_deg": math.degrees(eul[k, 0]), "pitch_deg": math.degrees(eul[k, 1]),
                                                      "chi": cfg.rotor.max_thrust_to_weight - mg[k], "limit": cfg.rotor.max_thrust_to_weight,
                                                      "margin": mg[k]})
    if tr.gps is not None:
        for i, t in enumerate(tr.gps.t_us.tolist()):
            la, lo, al = tr.gps.v[i].tolist()
            if all(math.isfinite(x) for x in (la, lo, al)) and abs(la) <= 90 and abs(lo) <= 180:
                w("/gps", t, {"timestamp": rec.stamp(t), "frame_id": "gps", "latitude": la, "longitude": lo, "altitude": al,
                              "position_covariance": [0.0] * 9, "position_covariance_type": 0})
            else:
                drop("/gps", f"{tr.gps.topic} rows without a valid fix (NaN or out of range)")
    for t, level, text in tr.messages:
        w("/log", t, log_message(rec.stamp(t), _LEVEL.get(level, "info"), text, name="px4"))
    return counts, dropped
