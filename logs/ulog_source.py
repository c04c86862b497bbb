"""A PX4 ULog as a flight trace, read by PX4's own description of the flight (``pyulog``).

Topics (the first instance of each; which one fed each series is recorded in ``topics``):

* attitude: ``vehicle_attitude`` (``q[0..3]``, w x y z, body FRD -> NED, tiltsil's convention);
  attitude setpoint: ``vehicle_attitude_setpoint`` (``q_d[0..3]``);
* position and velocity: ``vehicle_local_position`` (``x y z``, ``vx vy vz``, NED m, m/s);
* position setpoint: ``trajectory_setpoint`` (``position[0..2]``; NaN = that axis is not
  position-controlled, PX4's convention) or, in older logs, ``vehicle_local_position_setpoint``;
* actuators: PX4's own mapping (:mod:`logs.px4_actuators`: output functions, control
  allocation, airframe): ``actuator_motors`` / ``actuator_servos`` (v1.13+), or in mixer-era logs
  the ``actuator_outputs`` channels the log's parameters name (PWM normalised with the log's
  ``PWM_MAIN_MINn/MAXn``, ``PWM_MAIN_MIN/MAX`` or ``PWM_MIN/MAX``);
* GPS: ``vehicle_global_position`` or ``sensor_gps`` / ``vehicle_gps_position``; the UTC date
  from the GPS receiver's ``time_utc_usec`` (none: the log has no date, :attr:`ULogTrace.utc_epoch_us`
  is None);
* log messages: ``logged_messages``, and PX4 events (``event``) decoded with the definitions the
  log itself carries (``metadata_events``, PX4's component information). pyulog would download
  them from the internet otherwise; here it never does: without them the events are skipped and
  counted (``events["skipped"]``).

Nothing pyulog prints reaches stdout: its lines are collected in ``warnings`` (the commands print
them on stderr). Every topic's rows are counted (``rows``): read, with a NaN, dropped (a damaged
timestamp). A damaged file is read up to its damage (pyulog resynchronises on the next valid
message; rows whose timestamp runs backwards or jumps past the log's end are dropped and
counted) or refused with one line (:class:`LogError`).

Timestamps are PX4's ``timestamp`` [us] (the simulated clock under SITL lockstep).
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .log_reader import LogError
from .px4_actuators import ActuatorMapping, actuator_mapping

TOPICS = ("vehicle_attitude", "vehicle_local_position", "trajectory_setpoint", "vehicle_local_position_setpoint", "vehicle_attitude_setpoint",
          "actuator_motors", "actuator_servos", "actuator_outputs", "vehicle_global_position", "sensor_gps", "vehicle_gps_position", "vehicle_status",
          "event")
#: a timestamp more than this past the previous row's is damage [us] (one hour)
MAX_GAP_US = 3_600_000_000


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
    position_sp: Series | None = None  # x y z NED (NaN: axis not position-controlled)
    attitude_sp: Series | None = None  # q_d w x y z
    #: PX4's normalised motor command, one column per motor of ``mapping.motors`` ([0, 1];
    #: actuator_motors' control, or the normalised PWM output in mixer-era logs; NaN -> 0: stopped)
    motors: Series | None = None
    #: the motor signal after PX4's thrust curve (``THR_MDL_FAC``), what sets rotor speed
    motor_output: Series | None = None
    hover_columns: list = field(default_factory=list)  # columns of ``motors`` that are lift motors
    servos: Series | None = None  # the tilt servos, in tilt order, [-1, 1] (None: no tilt servos)
    servo_commands: Series | None = None  # every servo of ``mapping.servos``, [-1, 1]
    gps: Series | None = None  # lat deg, lon deg, alt m
    mapping: ActuatorMapping | None = None
    messages: list = field(default_factory=list)  # (t_us, level name, text)
    parameters: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    topics: dict = field(default_factory=dict)  # series name -> topic (None: absent)
    rows: dict = field(default_factory=dict)  # topic -> {"rows", "nan_rows", "dropped_rows"}
    events: dict = field(default_factory=dict)  # {"decoded", "skipped", "definitions"}
    warnings: list = field(default_factory=list)  # what pyulog printed, and what was dropped
    utc_epoch_us: int | None = None  # UTC time of PX4 timestamp 0 (None: the log holds no date)
    start_us: int = 0
    last_us: int = 0


def _pwm_bounds(params: dict, group: str, ch: int) -> tuple[float, float]:
    def p(*keys, default):
        for k in keys:
            v = params.get(k)
            if isinstance(v, (int, float)) and v > 0:
                return float(v)
        return default

    lo = p(f"{group}_MIN{ch}", f"{group}_MIN", "PWM_MIN", default=1000.0)
    hi = p(f"{group}_MAX{ch}", f"{group}_MAX", "PWM_MAX", default=2000.0)
    return lo, hi if hi > lo else lo + 1000.0


def motor_output_from_thrust_setpoint(c: np.ndarray, f: float) -> np.ndarray:
    """Motor output u in [0, 1] from ``actuator_motors``' control c (PX4's normalised thrust):
    PX4's output stage solves ``c = f u^2 + (1 - f) u`` for u with f = ``THR_MDL_FAC``
    (PX4 ``FunctionMotors::updateValues``); f = 0: u = c."""
    if f <= 0.0:
        return c
    f = min(f, 1.0)
    return (-(1.0 - f) + np.sqrt((1.0 - f) ** 2 + 4.0 * f * c)) / (2.0 * f)


def _clean_params(raw: dict, warnings: list) -> dict:
    out = {}
    bad = 0
    for k, v in raw.items():
        if isinstance(v, (int, float, np.integer, np.floating)) and np.isfinite(v):
            out[str(k)] = v.item() if hasattr(v, "item") else v
        else:
            bad += 1
    if bad:
        warnings.append(f"{bad} parameters with a value that is not a number (damaged) ignored")
    return out


def _valid_rows(t: np.ndarray, last_us: int) -> np.ndarray:
    """Rows up to the damage: timestamps that never run backwards, never jump by more than
    :data:`MAX_GAP_US` and stay within the log (``last_us``)."""
    ok = np.zeros(len(t), bool)
    prev = None
    for i, x in enumerate(t.tolist()):
        if x < 0 or x > last_us + MAX_GAP_US or (prev is not None and (x < prev or x - prev > MAX_GAP_US)):
            continue
        ok[i] = True
        prev = x
    return ok


def read_ulog(path: str | Path) -> ULogTrace:
    """Read the trace of a ULog file; one-line :class:`LogError` when pyulog cannot."""
    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: no such log file")
    if p.is_dir():
        raise LogError(f"{p}: is a directory, not a log file")
    printed = io.StringIO()
    try:
        with contextlib.redirect_stdout(printed):
            return _read(p, printed)
    except LogError:
        raise
    except MemoryError:
        raise LogError(f"{p}: not a readable PX4 ULog (out of memory reading it: damaged sizes)") from None
    except Exception as e:  # noqa: BLE001 - pyulog raises a variety of errors on bad files
        raise LogError(f"{p}: not a readable PX4 ULog ({type(e).__name__}: {e})"[:400]) from None


def _read(p: Path, printed: io.StringIO) -> ULogTrace:
    from pyulog import ULog

    u = ULog(str(p), message_name_filter_list=list(TOPICS))
    warnings = [ln for ln in printed.getvalue().splitlines() if ln.strip()]
    params = _clean_params(dict(u.initial_parameters), warnings)
    ds = {}
    for d in u.data_list:
        if d.name not in ds or d.multi_id < ds[d.name].multi_id:
            ds[d.name] = d
    last = int(u.last_timestamp)
    tr = ULogTrace(path=p, parameters=params, info={k: str(v) for k, v in u.msg_info_dict.items()}, start_us=int(u.start_timestamp),
                   last_us=last, warnings=warnings)
    kept: dict[str, np.ndarray] = {}  # topic -> valid-row mask
    for name, d in ds.items():
        t = np.asarray(d.data.get("timestamp", np.zeros(0)), dtype=np.int64)
        ok = _valid_rows(t, last)
        kept[name] = ok
        tr.rows[name] = {"rows": int(len(t)), "nan_rows": 0, "dropped_rows": int((~ok).sum())}
        if (~ok).any():
            tr.warnings.append(f"{name}: {(~ok).sum()} of {len(t)} rows dropped (damaged timestamp)")

    def ser(topic: str, cols: list[str], instance_ok=True) -> Series | None:
        d = ds.get(topic)
        if d is None or not all(c in d.data for c in cols):
            return None
        ok = kept[topic]
        v = np.column_stack([np.asarray(d.data[c], dtype=float)[ok] for c in cols])
        nan = int((~np.isfinite(v)).any(axis=1).sum())
        r = tr.rows[topic]
        r["nan_rows"] = max(r["nan_rows"], nan)
        return Series(np.asarray(d.data["timestamp"], dtype=np.int64)[ok], v, topic)

    tr.attitude = ser("vehicle_attitude", ["q[0]", "q[1]", "q[2]", "q[3]"])
    tr.position = ser("vehicle_local_position", ["x", "y", "z"])
    tr.velocity = ser("vehicle_local_position", ["vx", "vy", "vz"])
    tr.position_sp = ser("trajectory_setpoint", ["position[0]", "position[1]", "position[2]"]) or ser(
        "vehicle_local_position_setpoint", ["x", "y", "z"])
    tr.attitude_sp = ser("vehicle_attitude_setpoint", ["q_d[0]", "q_d[1]", "q_d[2]", "q_d[3]"])
    _actuators(tr, ds, ser)
    _gps(tr, ds, kept)
    _messages(tr, u, ds)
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
    if tr.attitude is None or not len(tr.attitude.t_us):
        raise LogError(f"{p}: no vehicle_attitude topic (cannot check the attitude flown)")
    return tr


def _actuators(tr: ULogTrace, ds: dict, ser) -> None:
    """Motors and servos by PX4's mapping (:func:`logs.px4_actuators.actuator_mapping`)."""
    mp = actuator_mapping(tr.parameters, set(ds))
    tr.mapping = mp
    f = float(tr.parameters.get("THR_MDL_FAC", 0.0) or 0.0)
    nums = [m.number for m in mp.motors]
    if mp.motor_topic == "actuator_motors" and nums:
        s = ser("actuator_motors", [f"control[{n - 1}]" for n in nums if n <= 12])
        if s is not None:
            s.v = np.clip(np.nan_to_num(s.v, nan=0.0), 0.0, 1.0)  # NaN = stopped / disarmed (PX4)
            tr.motors = s
            tr.motor_output = Series(s.t_us, motor_output_from_thrust_setpoint(s.v, f), s.topic)
    elif mp.motor_topic == "actuator_outputs[0]" and mp.mixer_channels:
        chans = [mp.mixer_channels[n] for n in nums]
        s = ser("actuator_outputs", [f"output[{c}]" for c in chans])
        if s is not None:
            u01 = np.empty_like(s.v)
            for k, c in enumerate(chans):
                lo, hi = _pwm_bounds(tr.parameters, "PWM_MAIN", c + 1)
                u01[:, k] = np.clip(np.nan_to_num((s.v[:, k] - lo) / (hi - lo), nan=0.0), 0.0, 1.0)
            s.v = u01
            s.topic = "actuator_outputs"
            tr.motors = s
            tr.motor_output = Series(s.t_us, u01, s.topic)  # (the mixer's output: after its thrust curve)
    tr.hover_columns = [k for k, m in enumerate(mp.motors) if m.role.startswith("hover")]
    if mp.servo_topic == "actuator_servos" and mp.servos:
        s = ser("actuator_servos", [f"control[{sv.number - 1}]" for sv in mp.servos if sv.number <= 8])
        if s is not None:
            s.v = np.nan_to_num(s.v, nan=0.0)
            tr.servo_commands = s
            tilts = mp.tilt_servos
            if tilts:
                tr.servos = Series(s.t_us, s.v[:, [t - 1 for t in tilts]], s.topic)


def _gps(tr: ULogTrace, ds: dict, kept: dict) -> None:
    d = ds.get("vehicle_global_position")
    if d is not None and all(c in d.data for c in ("lat", "lon", "alt")):
        ok = kept["vehicle_global_position"]
        tr.gps = Series(np.asarray(d.data["timestamp"], dtype=np.int64)[ok],
                        np.column_stack([np.asarray(d.data[c], float)[ok] for c in ("lat", "lon", "alt")]), "vehicle_global_position")
    for topic in ("sensor_gps", "vehicle_gps_position"):
        d = ds.get(topic)
        if d is None:
            continue
        ok = kept[topic]
        t = np.asarray(d.data["timestamp"], dtype=np.int64)[ok]
        utc = d.data.get("time_utc_usec")
        if utc is not None and tr.utc_epoch_us is None:
            utc = np.asarray(utc)[ok]
            good = np.flatnonzero(utc > 1_000_000_000_000_000)  # after 2001-09 (a receiver's 0 = no time yet)
            if len(good):
                tr.utc_epoch_us = int(utc[good[0]]) - int(t[good[0]])
        if tr.gps is None and all(c in d.data for c in ("lat", "lon", "alt")):
            lat = np.asarray(d.data["lat"], dtype=float)[ok]
            scale = 1e-7 if len(lat) and np.nanmax(np.abs(lat)) > 1000 else 1.0  # degE7 / mm in the older message
            tr.gps = Series(t, np.column_stack([lat * scale, np.asarray(d.data["lon"], float)[ok] * scale,
                                                np.asarray(d.data["alt"], float)[ok] * (1e-3 if scale != 1.0 else 1.0)]), topic)


def _messages(tr: ULogTrace, u, ds: dict) -> None:
    """PX4's log messages and its events, merged as pyulog's ``ulog_messages`` does (a message
    ending in a tab duplicates an event). Events are decoded only with the definitions the log
    carries (``metadata_events``): pyulog's download of PX4's definitions is switched off."""
    msgs = [(int(m.timestamp), m.log_level_str().lower(), m.message) for m in u.logged_messages]
    n_events = len(ds["event"].data.get("id", ())) if "event" in ds else 0
    tr.events = {"events": n_events, "decoded": 0, "skipped": 0, "definitions": None}
    if n_events and u.msg_info_dict.get("sys_name", "") == "PX4":
        has_defs = "metadata_events" in u.msg_info_multiple_dict and "metadata_events_sha256" in u.msg_info_dict
        if not has_defs:
            tr.events["skipped"] = n_events
            tr.warnings.append(f"{n_events} PX4 events skipped: the log carries no event definitions (metadata_events)")
        else:
            from pyulog.px4_events import PX4Events

            ev = PX4Events()
            ev.set_default_json_definitions_cb(lambda _already: None)  # never the network
            got = ev.get_logged_events(u)
            decoded = [(int(t), str(lvl).lower(), m) for t, lvl, m in got if not str(m).startswith("[Unknown event")]
            tr.events.update(decoded=len(decoded), skipped=n_events - len(decoded), definitions="metadata_events (in the log)")
            msgs = [m for m in msgs if not m[2].endswith("\t")] + decoded
    tr.messages = sorted(msgs, key=lambda m: m[0])
