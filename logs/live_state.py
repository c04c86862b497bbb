"""The live view of a process that writes no MCAP: ``tiltsil bridge`` and ``tiltsil autopilot``.

:class:`StatePublisher` advertises the flight log's channels on the active
:class:`logs.live_view.LiveView` (same topics, same schemas as a ``tiltsil fly`` log) and
publishes, at most ``rate_hz`` per second of sim time, what the process knows:

* the bridge (the simulator's true state): ``/tf`` (world -> body, body -> rotor<i> at the
  tilts), ``/attitude``, ``/velocity``, ``/rotors`` (thrust ratios from the rotor speeds, tilts),
  ``/scene``;
* the autopilot (its estimate and setpoint): ``/tf``, ``/attitude`` with the setpoint attitude,
  ``/velocity``, ``/setpoint/pose``, ``/rotors`` (the allocator's thrusts and tilts);
* both: ``/tf_static`` (map ENU -> world NED), latched for late viewers.

Log time = ``epoch_ns`` + sim time. Nothing is built while no viewer subscribes (one attribute
test per call), and a publisher error never reaches the flight: it is counted and the view
stops for that process (``errors``).
"""

from __future__ import annotations

import math

import numpy as np

from .recorder import _dumps, stamp

TOPICS = ("/tf_static", "/tf", "/attitude", "/velocity", "/rotors", "/setpoint/pose", "/scene")


class StatePublisher:
    def __init__(self, view, cfg, epoch_ns: int = 0, rate_hz: float = 50.0):
        from tiltsil.frames import NED_IN_ENU_QUAT_WXYZ
        from tiltsil.vehicle_model.rotor_geometry import geometry_from_config

        from . import foxglove_schemas
        from .foxglove_scene import VehicleScene
        from .log_schemas import STATIC
        from .recorder import FOXGLOVE_TOPICS

        self.view = view
        self.epoch_ns = int(epoch_ns)
        self.period_us = int(round(1e6 / rate_hz))
        self.fmax = cfg.max_thrust_n
        self.kf = cfg.kf
        g = geometry_from_config(cfg)
        self._axes = g.tilt_axis.tolist()
        self._hubs = [{"x": p[0], "y": p[1], "z": p[2]} for p in g.position.tolist()]
        self.scene = VehicleScene(g.position, 0.0)
        self._next = 0
        self._n = 0
        self.errors = 0
        self.published = 0
        schemas = {}
        for t in TOPICS:
            if t in FOXGLOVE_TOPICS:
                schemas[t] = ("foxglove." + FOXGLOVE_TOPICS[t], foxglove_schemas.json_schema_bytes(FOXGLOVE_TOPICS[t]))
            else:
                import json

                schemas[t] = (STATIC[t]["title"], json.dumps(STATIC[t]).encode())
        view.open(schemas, {})
        w, x, y, z = NED_IN_ENU_QUAT_WXYZ
        zero = {"x": 0.0, "y": 0.0, "z": 0.0}
        view.latch("/tf_static", self.epoch_ns, _dumps({"timestamp": stamp(self.epoch_ns), "parent_frame_id": "map", "child_frame_id": "world",
                                                        "translation": zero, "rotation": {"x": x, "y": y, "z": z, "w": w}}))

    def _due(self, t_us: int) -> bool:
        if not self.view.any or self.errors:
            return False
        if t_us < self._next and t_us >= self._next - 10 * self.period_us:
            return False
        self._next = t_us + self.period_us
        return True

    def vehicle(self, t_us: int, position_ned, quat, velocity_ned, rotor_speed_rad_s=None, tilt_rad=None, thrust_n=None,
                setpoint_position_ned=None, setpoint_quat=None) -> None:
        """Publish the vehicle at sim time ``t_us`` (arrays: NED m, [w x y z], NED m/s, rad/s, rad, N)."""
        if not self._due(int(t_us)):
            return
        try:
            self._publish(int(t_us), position_ned, quat, velocity_ned, rotor_speed_rad_s, tilt_rad, thrust_n, setpoint_position_ned, setpoint_quat)
        except Exception:  # noqa: BLE001 - the view must never break a flight
            self.errors += 1

    def _publish(self, t, p, q, v, speed, tilt, thrust, sp_p, sp_q) -> None:
        from tiltsil.frames import quat_angle, quat_to_euler

        t_ns = self.epoch_ns + t * 1000
        ts = stamp(t_ns)
        q = np.asarray(q, float)
        ql = q.tolist()
        pl = np.asarray(p, float).tolist()
        out = []
        tf = [{"timestamp": ts, "parent_frame_id": "world", "child_frame_id": "body", "translation": {"x": pl[0], "y": pl[1], "z": pl[2]},
               "rotation": {"x": ql[1], "y": ql[2], "z": ql[3], "w": ql[0]}}]
        tl = np.asarray(tilt, float).tolist() if tilt is not None else None
        if tl is not None and all(math.isfinite(a) for a in tl):
            for i, a in enumerate(tl[: len(self._hubs)]):
                s, ax = math.sin(0.5 * a), self._axes[i]
                tf.append({"timestamp": ts, "parent_frame_id": "body", "child_frame_id": f"rotor{i + 1}", "translation": self._hubs[i],
                           "rotation": {"x": s * ax[0], "y": s * ax[1], "z": s * ax[2], "w": math.cos(0.5 * a)}})
        if all(math.isfinite(x) for x in pl + ql):
            out.append(("/tf", {"transforms": tf}))
        e = quat_to_euler(q)
        c33 = 1.0 - 2.0 * (ql[1] ** 2 + ql[2] ** 2)
        att = {"timestamp": ts, "roll_deg": math.degrees(e[0]), "pitch_deg": math.degrees(e[1]), "yaw_deg": math.degrees(e[2]),
               "tilt_from_vertical_deg": math.degrees(math.acos(max(-1.0, min(1.0, c33)))), "attitude_error_deg": "nan"}
        if sp_q is not None:
            sq = np.asarray(sp_q, float)
            er = quat_to_euler(sq)
            att.update(attitude_error_deg=math.degrees(quat_angle(q, sq)), roll_ref_deg=math.degrees(er[0]), pitch_ref_deg=math.degrees(er[1]),
                       yaw_ref_deg=math.degrees(er[2]))
            if sp_p is not None:
                spl = np.asarray(sp_p, float).tolist()
                sql = sq.tolist()
                if all(math.isfinite(x) for x in spl + sql):
                    out.append(("/setpoint/pose", {"timestamp": ts, "frame_id": "world", "pose": {"position": {"x": spl[0], "y": spl[1], "z": spl[2]},
                                                                                                 "orientation": {"x": sql[1], "y": sql[2], "z": sql[3], "w": sql[0]}}}))
        out.append(("/attitude", att))
        vl = np.asarray(v, float).tolist()
        out.append(("/velocity", {"timestamp": ts, "ned": {"x": vl[0], "y": vl[1], "z": vl[2]}}))
        if thrust is None and speed is not None:
            w = np.asarray(speed, float)
            thrust = self.kf * w * w
        if thrust is not None:
            thr = (np.asarray(thrust, float) / self.fmax).tolist()
            rot = {"timestamp": ts, "thrust_n": np.asarray(thrust, float).tolist(), "thrust_ratio": thr}
            if speed is not None:
                rot["speed_rad_s"] = np.asarray(speed, float).tolist()
            if tl is not None:
                rot["tilt_deg"] = [math.degrees(a) for a in tl]
            out.append(("/rotors", rot))
            if self._n % 5 == 0 and len(thr) == len(self._hubs):
                self.view.publish_topic("/scene", t_ns, self.scene.encoded(ts, thr, [x >= 0.995 for x in thr], False))
        self._n += 1
        for topic, msg in out:
            data = _dumps(msg)
            if b"null" in data:  # a non-finite number: the log's strings / dropped for Foxglove's schemas
                from .recorder import encode

                data, finite = encode(msg)
                if not finite and topic in ("/tf", "/setpoint/pose"):
                    continue
            self.view.publish_topic(topic, t_ns, data)
            self.published += 1
