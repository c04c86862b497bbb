"""A PX4 ULog as a flight trace for the envelope check (read with ``pyulog``).

Topics (the first instance of each; which one fed each series is recorded in ``topics``):

* attitude: ``vehicle_attitude`` (``q[0..3]``, w x y z, body FRD -> NED, as tiltsil's convention);
* position and velocity: ``vehicle_local_position`` (``x y z``, ``vx vy vz``, NED m, m/s);
* setpoint: ``trajectory_setpoint`` (``position[0..2]``) or, in older logs,
  ``vehicle_local_position_setpoint``; attitude setpoint ``vehicle_attitude_setpoint`` (``q_d``);
* motors: ``actuator_motors`` (``control[0..3]``, PX4's normalised thrust, v1.13+; turned into
  the motor output u with the log's ``THR_MDL_FAC``, as PX4's output stage does), else
  ``actuator_outputs`` (``output[0..3]``, PWM us) normalised with the log's PWM parameters
  (``PWM_MAIN_MINn/MAXn``, else ``PWM_MAIN_MIN/MAX``, else ``PWM_MIN/MAX``, else 1000/2000 us);
* tilt servos: ``actuator_servos`` (``control[0..3]``, [-1, 1]), else the ``actuator_outputs``
  channels whose ``PWM_MAIN_FUNCn`` is a servo (201..208) normalised about the PWM centre;
  absent otherwise (the tilts are then unknown, not zero);
* GPS (for ``ulog2mcap``): ``vehicle_global_position`` or ``sensor_gps`` /
  ``vehicle_gps_position``; log messages: ``logged_messages``.

Timestamps are PX4's ``timestamp`` [us] (the simulated clock under SITL lockstep).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .log_reader import LogError

TOPICS = ("vehicle_attitude", "vehicle_local_position", "trajectory_setpoint", "vehicle_local_position_setpoint", "vehicle_attitude_setpoint",
          "actuator_motors", "actuator_servos", "actuator_outputs", "vehicle_global_position", "sensor_gps", "vehicle_gps_position", "vehicle_status",
          "event")


@dataclass
class Series:
    t_us: np.ndarray  # (n,) int64
    v: np.ndarray  # (n, k)
    topic: str


@dataclass
class ULogTrace:
    path: Path
    attitude: Series | None = None  # q w x y z
    position: Series | None = None  # x y z NED
    velocity: Series | None = None
    position_sp: Series | None = None
    attitude_sp: Series | None = None
    motors: Series | None = None  # normalised [0, 1]
    servos: Series | None = None  # normalised [-1, 1]
    gps: Series | None = None  # lat deg, lon deg, alt m
    messages: list = field(default_factory=list)  # (t_us, level name, text)
    parameters: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    topics: dict = field(default_factory=dict)  # series name -> topic (None: absent)
    start_us: int = 0
    last_us: int = 0


def _cols(d: dict, names: list[str]) -> np.ndarray:
    return np.column_stack([np.asarray(d[n], dtype=float) for n in names])


def _pwm_bounds(params: dict, ch: int) -> tuple[float, float]:
    def p(*keys, default):
        for k in keys:
            v = params.get(k)
            if v is not None and v > 0:
                return float(v)
        return default

    lo = p(f"PWM_MAIN_MIN{ch}", "PWM_MAIN_MIN", "PWM_MIN", default=1000.0)
    hi = p(f"PWM_MAIN_MAX{ch}", "PWM_MAIN_MAX", "PWM_MAX", default=2000.0)
    return lo, hi if hi > lo else lo + 1000.0


def motor_output_from_thrust_setpoint(c: np.ndarray, f: float) -> np.ndarray:
    """Motor output u in [0, 1] from ``actuator_motors``' control c (PX4's normalised thrust):
    PX4's output stage solves ``c = f u^2 + (1 - f) u`` for u with f = ``THR_MDL_FAC``
    (PX4 ``FunctionMotors::updateValues``); f = 0: u = c."""
    if f <= 0.0:
        return c
    f = min(f, 1.0)
    return (-(1.0 - f) + np.sqrt((1.0 - f) ** 2 + 4.0 * f * c)) / (2.0 * f)


def read_ulog(path: str | Path) -> ULogTrace:
    """Read the trace of a ULog file; one-line :class:`LogError` when pyulog cannot."""
    from pyulog import ULog

    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: no such log file")
    try:
        u = ULog(str(p), message_name_filter_list=list(TOPICS))
    except Exception as e:  # noqa: BLE001 - pyulog raises a variety of errors on bad files
        raise LogError(f"{p}: not a readable PX4 ULog ({type(e).__name__}: {e})") from None
    ds = {}
    for d in u.data_list:
        if d.name not in ds or d.multi_id < ds[d.name].multi_id:
            ds[d.name] = d
    tr = ULogTrace(path=p, parameters=dict(u.initial_parameters), info={k: str(v) for k, v in u.msg_info_dict.items()},
                   start_us=int(u.start_timestamp), last_us=int(u.last_timestamp))

    def ser(name: str, topic: str, cols: list[str]) -> Series | None:
        d = ds.get(topic)
        if d is None or not all(c in d.data for c in cols):
            return None
        return Series(np.asarray(d.data["timestamp"], dtype=np.int64), _cols(d.data, cols), topic)

    tr.attitude = ser("attitude", "vehicle_attitude", ["q[0]", "q[1]", "q[2]", "q[3]"])
    tr.position = ser("position", "vehicle_local_position", ["x", "y", "z"])
    tr.velocity = ser("velocity", "vehicle_local_position", ["vx", "vy", "vz"])
    tr.position_sp = ser("setpoint", "trajectory_setpoint", ["position[0]", "position[1]", "position[2]"]) or ser(
        "setpoint", "vehicle_local_position_setpoint", ["x", "y", "z"])
    tr.attitude_sp = ser("attitude_sp", "vehicle_attitude_setpoint", ["q_d[0]", "q_d[1]", "q_d[2]", "q_d[3]"])
    tr.motors = ser("motors", "actuator_motors", [f"control[{i}]" for i in range(4)])
    if tr.motors is not None:
        c = np.clip(np.nan_to_num(tr.motors.v, nan=0.0), 0.0, 1.0)  # NaN = disarmed / stopped
        tr.motors.v = motor_output_from_thrust_setpoint(c, float(tr.parameters.get("THR_MDL_FAC", 0.0) or 0.0))
    tr.servos = ser("servos", "actuator_servos", [f"control[{i}]" for i in range(4)])
    if tr.servos is not None:
        tr.servos.v = np.nan_to_num(tr.servos.v, nan=0.0)
    out = ser("outputs", "actuator_outputs", [f"output[{i}]" for i in range(8)])
    if out is not None and tr.motors is None:
        u01 = np.empty((len(out.t_us), 4))
        for i in range(4):
            lo, hi = _pwm_bounds(tr.parameters, i + 1)
            u01[:, i] = np.clip((out.v[:, i] - lo) / (hi - lo), 0.0, 1.0)
        tr.motors = Series(out.t_us, u01, "actuator_outputs")
    if out is not None and tr.servos is None:
        ch = [i for i in range(8) if 201 <= int(tr.parameters.get(f"PWM_MAIN_FUNC{i + 1}", 0)) <= 208]
        if len(ch) >= 4:
            s = np.empty((len(out.t_us), 4))
            for k, i in enumerate(ch[:4]):
                lo, hi = _pwm_bounds(tr.parameters, i + 1)
                s[:, k] = np.clip((out.v[:, i] - 0.5 * (lo + hi)) / (0.5 * (hi - lo)), -1.0, 1.0)
            tr.servos = Series(out.t_us, s, "actuator_outputs")
    g = ser("gps", "vehicle_global_position", ["lat", "lon", "alt"])
    if g is None:
        for topic in ("sensor_gps", "vehicle_gps_position"):
            d = ds.get(topic)
            if d is not None and all(c in d.data for c in ("lat", "lon", "alt")):
                lat = np.asarray(d.data["lat"], dtype=float)
                scale = 1e-7 if np.nanmax(np.abs(lat)) > 1000 else 1.0  # degE7 / mm in the older message
                g = Series(np.asarray(d.data["timestamp"], dtype=np.int64),
                           np.column_stack([lat * scale, np.asarray(d.data["lon"], float) * scale,
                                            np.asarray(d.data["alt"], float) * (1e-3 if scale != 1.0 else 1.0)]), topic)
                break
    tr.gps = g
    # PX4's log messages and its events (``event`` topic, decoded by pyulog's PX4Events), merged as
    # pyulog's own ``ulog_messages`` does (a message ending in a tab duplicates an event)
    msgs = [(int(m.timestamp), m.log_level_str().lower(), m.message) for m in u.logged_messages]
    if u.msg_info_dict.get("sys_name", "") == "PX4" and "event" in ds:
        try:
            from pyulog.px4_events import PX4Events

            events = [(int(t), str(lvl).lower(), msg) for t, lvl, msg in PX4Events().get_logged_events(u)]
            msgs = sorted(events + [m for m in msgs if not m[2].endswith("\t")], key=lambda m: m[0])
        except Exception:  # noqa: BLE001 - events are extra; the log messages stand alone
            pass
    tr.messages = msgs
    tr.topics = {
        "attitude": tr.attitude.topic if tr.attitude else None,
        "position": tr.position.topic if tr.position else None,
        "velocity": tr.velocity.topic if tr.velocity else None,
        "position_setpoint": tr.position_sp.topic if tr.position_sp else None,
        "attitude_setpoint": tr.attitude_sp.topic if tr.attitude_sp else None,
        "motors": tr.motors.topic if tr.motors else None,
        "tilts": tr.servos.topic if tr.servos else None,
        "gps": tr.gps.topic if tr.gps else None,
    }
    if tr.attitude is None:
        raise LogError(f"{p}: no vehicle_attitude topic (cannot check the attitude flown)")
    return tr
