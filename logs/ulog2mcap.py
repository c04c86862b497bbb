"""``tiltsil ulog2mcap``: a PX4 ULog as a Foxglove-native MCAP in tiltsil's layout.

Channels (same names and schemas as a ``tiltsil fly`` log, :mod:`logs.recorder`):
``/tf_static`` (map ENU -> world NED), ``/tf`` (world -> body from ``vehicle_attitude`` and
``vehicle_local_position``, body -> rotor<i> at the servo tilts when a vehicle is given),
``/attitude`` (deg), ``/velocity`` (m/s), ``/setpoint/pose``, ``/rotors`` (thrust
ratios through the vehicle's thrust model, with ``--config``), ``/envelope`` (margin of the
attitude flown, with ``--config``), ``/scene`` (with ``--config``), ``/gps``
(``foxglove.LocationFix``), ``/log`` (PX4's logged messages as ``foxglove.Log``).

Log time = the ULog timestamp anchored to UTC: from the GPS UTC time when the log has one,
else the sensors' default epoch; the metadata record ``tiltsil.ulog`` names the source topics.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .recorder import McapRecorder, library_versions, log_message

#: PX4 log level (syslog) -> foxglove.Log level
_LEVEL = {"emergency": "fatal", "alert": "fatal", "critical": "fatal", "error": "error", "warning": "warning", "notice": "info", "info": "info",
          "debug": "debug"}


def _utc_epoch_us(path: Path, trace) -> int:
    from pyulog import ULog

    from tiltsil.vehicle_model.sensors import DEFAULT_UTC_EPOCH_US

    try:
        u = ULog(str(path), message_name_filter_list=["sensor_gps", "vehicle_gps_position"])
        for d in u.data_list:
            utc = d.data.get("time_utc_usec")
            if utc is not None:
                ok = np.flatnonzero(np.asarray(utc) > 1_000_000_000_000_000)
                if len(ok):
                    return int(utc[ok[0]]) - int(d.data["timestamp"][ok[0]])
    except Exception:  # noqa: BLE001 - fall back to the default date
        pass
    return DEFAULT_UTC_EPOCH_US


def convert(path: str | Path, out: str | Path | None = None, config: str | Path | None = None) -> dict:
    from tiltsil.config import load_vehicle
    from tiltsil.frames import NED_IN_ENU_QUAT_WXYZ, quat_to_euler

    from .envelope_check import decimate, margins, thrust_ratio_from_motor_outputs, tilt_deg_from_servo_outputs
    from .foxglove_scene import VehicleScene
    from .flight_data import SAT_LEVEL
    from .ulog_source import read_ulog

    p = Path(path)
    tr = read_ulog(p)
    cfg = load_vehicle(config) if config is not None else None
    dst = Path(out) if out is not None else p.with_suffix(".mcap")
    epoch_us = _utc_epoch_us(p, tr)
    t0 = int(tr.attitude.t_us[0])
    md = {"tiltsil.ulog": {"source": "px4-ulog", "ulog": p.name, **{f"topic.{k}": v or "absent" for k, v in tr.topics.items()},
                           "vehicle": cfg.name if cfg else "", "t0_us": str(t0)},
          "tiltsil.versions": library_versions(),
          "px4.info": {k: v for k, v in tr.info.items() if k.startswith(("ver_", "sys_"))}}
    att = {"vehicle.toml": Path(cfg.source).read_bytes()} if cfg is not None and Path(cfg.source).is_file() else {}
    counts: dict = {}
    with McapRecorder(dst, epoch_ns=epoch_us * 1000, metadata=md, attachments=att, library="tiltsil ulog2mcap") as rec:
        def w(topic, t_us, msg):
            rec.write(topic, t_us, msg)
            counts[topic] = counts.get(topic, 0) + 1

        wq, xq, yq, zq = NED_IN_ENU_QUAT_WXYZ
        w("/tf_static", t0, {"timestamp": rec.stamp(t0), "parent_frame_id": "map", "child_frame_id": "world", "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
                             "rotation": {"x": xq, "y": yq, "z": zq, "w": wq}})
        pos = tr.position
        vel = tr.velocity
        geom = scene = None
        if cfg is not None:
            from tiltsil.vehicle_model.rotor_geometry import geometry_from_config

            geom = geometry_from_config(cfg)
            scene = VehicleScene(geom.position, 0.0)
            axes = geom.tilt_axis.tolist()
            hubs = [{"x": h[0], "y": h[1], "z": h[2]} for h in geom.position.tolist()]
        tilts = np.radians(tilt_deg_from_servo_outputs(cfg, tr.servos.v)) if cfg is not None and tr.servos is not None else None

        def tilt_rad_at(t):
            if tilts is None:
                return None
            k = max(0, int(np.searchsorted(tr.servos.t_us, t, side="right")) - 1)
            return tilts[k]
        for i, t in enumerate(tr.attitude.t_us.tolist()):
            q = tr.attitude.v[i].tolist()
            if not all(math.isfinite(x) for x in q):
                continue
            ts = rec.stamp(t)
            rot = {"x": q[1], "y": q[2], "z": q[3], "w": q[0]}
            tf = []
            if pos is not None:
                k = min(max(0, int(np.searchsorted(pos.t_us, t, side="right")) - 1), len(pos.t_us) - 1)
                pp = pos.v[k].tolist()
                if all(math.isfinite(x) for x in pp):
                    tra = {"x": pp[0], "y": pp[1], "z": pp[2]}
                    tf.append({"timestamp": ts, "parent_frame_id": "world", "child_frame_id": "body", "translation": tra, "rotation": rot})
            if geom is not None:
                al = tilt_rad_at(t) if tilts is not None else np.zeros(4)
                for r, a in enumerate(al.tolist()):
                    s = math.sin(0.5 * a)
                    ax = axes[r]
                    tf.append({"timestamp": ts, "parent_frame_id": "body", "child_frame_id": f"rotor{r + 1}", "translation": hubs[r],
                               "rotation": {"x": s * ax[0], "y": s * ax[1], "z": s * ax[2], "w": math.cos(0.5 * a)}})
            if tf:
                w("/tf", t, {"timestamp": ts, "transforms": tf})
            e = quat_to_euler(np.asarray(q, dtype=float))
            c33 = 1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2])
            w("/attitude", t, {"timestamp": ts, "roll_deg": math.degrees(e[0]), "pitch_deg": math.degrees(e[1]), "yaw_deg": math.degrees(e[2]),
                               "tilt_from_vertical_deg": math.degrees(math.acos(max(-1.0, min(1.0, c33)))), "attitude_error_deg": math.nan})
        if vel is not None:
            for i, t in enumerate(vel.t_us.tolist()):
                v = vel.v[i].tolist()
                w("/velocity", t, {"ned": {"x": v[0], "y": v[1], "z": v[2]}})
        if tr.position_sp is not None:
            for i, t in enumerate(tr.position_sp.t_us.tolist()):
                v = tr.position_sp.v[i].tolist()
                if all(math.isfinite(x) for x in v):
                    w("/setpoint/pose", t, {"timestamp": rec.stamp(t), "frame_id": "world", "pose": {"position": {"x": v[0], "y": v[1], "z": v[2]},
                                                                                                   "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}})
        if cfg is not None and tr.motors is not None:
            thr = thrust_ratio_from_motor_outputs(cfg, tr.motors.v)
            for i, t in enumerate(tr.motors.t_us.tolist()):
                r = thr[i].tolist()
                sat = [1.0 if x >= SAT_LEVEL else 0.0 for x in r]
                tilt = np.degrees(tilt_rad_at(t)).tolist() if tilts is not None else [math.nan] * 4
                w("/rotors", t, {"thrust_n": [x * cfg.max_thrust_n for x in r], "thrust_ratio": r, "tilt_deg": tilt, "saturated": sat})
                if i % 5 == 0:
                    w("/scene", t, scene.message(rec.stamp(t), r, sat, False))
        if cfg is not None:
            idx = decimate((tr.attitude.t_us - t0) * 1e-6, 10.0)
            eul = np.array([quat_to_euler(np.ascontiguousarray(tr.attitude.v[i])) for i in idx])
            ok = np.isfinite(eul).all(axis=1)
            m = np.full(len(idx), np.nan)
            if ok.any():
                m[ok] = margins(cfg, eul[ok, 0], eul[ok, 1])
            for k, i in enumerate(idx.tolist()):
                w("/envelope", int(tr.attitude.t_us[i]), {"roll_deg": math.degrees(eul[k, 0]), "pitch_deg": math.degrees(eul[k, 1]),
                                                          "chi": cfg.rotor.max_thrust_to_weight - m[k], "limit": cfg.rotor.max_thrust_to_weight,
                                                          "margin": m[k]})
        if tr.gps is not None:
            for i, t in enumerate(tr.gps.t_us.tolist()):
                la, lo, al = tr.gps.v[i].tolist()
                if all(math.isfinite(x) for x in (la, lo, al)):
                    w("/gps", t, {"timestamp": rec.stamp(t), "frame_id": "gps", "latitude": la, "longitude": lo, "altitude": al,
                                  "position_covariance": [0.0] * 9, "position_covariance_type": 0})
        for t, level, text in tr.messages:
            w("/log", t, log_message(rec.stamp(t), _LEVEL.get(level, "info"), text, name="px4"))
    return {"mcap": str(rec.path), "source": "px4-ulog", "channels": counts, "topics_used": tr.topics,
            "topics_absent": [k for k, v in tr.topics.items() if v is None], "epoch_us": epoch_us, "dropped_nonfinite": rec.dropped_nonfinite}
