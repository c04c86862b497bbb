"""Replay a flight log: a tiltsil MCAP or a PX4 ULog, checked against a vehicle's envelope.

* tiltsil MCAP (``tiltsil fly``): the log is read up to any damage (:mod:`logs.log_reader`:
  a SIGKILLed ``.part`` or a cut-off copy gives what it holds, with "log cut off at t = ... s");
  the live summary is taken from ``/summary``, or recomputed from ``/telemetry`` when the
  flight did not finish; the envelope check uses the flight's own ``/envelope`` margins, or
  re-solves them from the attitude when ``--config`` names another vehicle.
* PX4 ULog (``.ulg``, :mod:`logs.ulog_source`): the attitude flown, the motor outputs
  through the vehicle's thrust model and the servo outputs as tilts, against the
  ``--config`` vehicle (required).

Result keys: ``source`` (``tiltsil`` / ``px4-ulog``), ``duration_s``, ``envelope_margin_min``,
``outside_envelope_s``, ``saturated_s``, ``max_thrust_ratio``, ``topics_used`` (which topic fed
each figure), ``topics_absent``, ``cut_off`` / ``cut_off_at_s``, plots.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .log_reader import LogError, read_mcap
from .flight_data import SLICES, FlightData, flight_figures
from .recorder import from_log_number

__all__ = ["LogError", "read_log", "replay", "is_ulog"]

ULOG_MAGIC = b"ULog\x01\x12\x35"
from orjson import loads as _json_loads  # (JSONDecodeError is a ValueError)
_TILTSIL_TOPICS = ("/mission", "/preflight", "/summary", "/mission/status", "/mission/events")
#: the channels replay decodes (the others are only counted)
_READ_TOPICS = _TILTSIL_TOPICS + ("/telemetry", "/envelope", "/actuators", "/setpoint/pose")


class _ConvertedULog(Exception):
    """The MCAP is a ``tiltsil ulog2mcap`` conversion (no /mission): replayed by its channels."""

    def __init__(self, metadata: dict):
        super().__init__("ulog2mcap log")
        self.metadata = metadata


def is_ulog(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(7) == ULOG_MAGIC
    except OSError:
        return False


def _loads(data: bytes, where: str):
    try:
        return _json_loads(data)
    except ValueError as e:
        raise LogError(f"{where}: a message is not JSON ({e})") from None


def _row_array(rows: list) -> np.ndarray:
    try:
        return np.array(rows, dtype=float)
    except (TypeError, ValueError):  # None (older logs' NaN) or "nan"/"inf"/"-inf"
        return np.array([[from_log_number(x) for x in r] for r in rows], dtype=float)


def read_log(path: str | Path) -> dict:
    """Decode a tiltsil MCAP log into ``{"mission", "preflight", "summary", "status", "events",
    "data", "topics", "envelope", "actuators_raw", "setpoint_raw", "attachments", "metadata", "epoch_ns",
    "cut_off", "damage"}`` (``data``: a :class:`FlightData` rebuilt from ``/telemetry``)."""
    p = Path(path)
    c = read_mcap(p, topics=_READ_TOPICS)
    out: dict = {"mission": None, "preflight": None, "summary": None, "status": None, "events": [], "topics": c.topic_counts(),
                 "attachments": c.attachments, "metadata": c.metadata, "damage": c.damage, "cut_off": bool(c.damage),
                 "finished": c.finished, "salvaged_messages": c.salvaged}
    try:
        epoch_ns = int(c.metadata.get("tiltsil.log", {}).get("epoch_ns", 0))
    except ValueError:
        epoch_ns = 0
    out["epoch_ns"] = epoch_ns
    ids: dict[str, set] = {}
    for cid, (topic, _, _) in c.channels.items():
        ids.setdefault(topic, set()).add(cid)
    rows, rows_t, env_t, env_m, act = [], [], [], [], []
    tel = ids.get("/telemetry", set())
    env = ids.get("/envelope", set())
    acts = ids.get("/actuators", set())
    sps = ids.get("/setpoint/pose", set())
    sp_raw = []
    named = {cid: topic for topic in _TILTSIL_TOPICS for cid in ids.get(topic, ())}
    for cid, t, data in c.messages:
        if cid in tel:
            m = _loads(data, str(p))
            rows.append(m["row"])
            rows_t.append(t)
        elif cid in env:
            m = _loads(data, str(p))
            env_t.append((t - epoch_ns) * 1e-9)
            env_m.append(from_log_number(m.get("margin")))
        elif cid in acts:
            act.append((t, data))  # decoded when re-simulating
        elif cid in sps:
            sp_raw.append((t, data))
        elif cid in named:
            topic = named[cid]
            m = _loads(data, str(p))
            if topic == "/mission":
                out["mission"] = m
            elif topic == "/preflight":
                out["preflight"] = m
            elif topic == "/summary":
                out["summary"] = m
            elif topic == "/mission/status":
                out["status"] = m
            else:
                out["events"].append(m)
    if out["mission"] is None and "tiltsil.ulog" in c.metadata:
        raise _ConvertedULog(c.metadata["tiltsil.ulog"])
    if out["mission"] is None:
        why = f" ({c.damage})" if c.damage else ""
        raise LogError(f"{p}: no /mission message (not a tiltsil flight log, or cut off before it){why}")
    fields = out["mission"].get("telemetry_fields") or {}
    order = np.argsort(np.asarray(rows_t, dtype=np.int64), kind="stable") if rows else np.zeros(0, int)
    data = FlightData(len(rows) + 1)
    if rows and fields:
        arr = _row_array([rows[i] for i in order])
        cols = np.concatenate([np.arange(SLICES[f].start, SLICES[f].stop) for f in fields])
        if arr.ndim == 2 and arr.shape[1] == len(cols):
            data.raw[: len(arr)][:, cols] = arr
            data.n = len(arr)
    out["data"] = data
    out["envelope"] = (np.array(env_t, dtype=float), np.array(env_m, dtype=float))
    act.sort(key=lambda x: x[0])
    out["actuators_raw"] = act
    sp_raw.sort(key=lambda x: x[0])
    out["setpoint_raw"] = sp_raw
    return out


def _tiltsil_replay(p: Path, out_dir, plots: bool, config, resim: bool, closed_loop: bool, resimulator=None) -> dict:
    from .envelope_check import check, plot_check

    log = read_log(p)
    data: FlightData = log["data"]
    t_m, m = log["envelope"]
    if data.n and len(t_m):
        idx = np.clip(np.searchsorted(data["t"], t_m), 0, data.n - 1)
        data.raw[idx, SLICES["margin"].start] = m
    summary = log["summary"]
    recomputed = False
    mission = log["mission"]
    rates = mission.get("rates", {})
    period = 1.0 / float(rates.get("record_hz", 50.0))
    if summary is None and data.n:
        summary = dict(flight_figures(data, period))
        summary["note"] = "recomputed from /telemetry at the record rate (no /summary: flight did not finish)"
        recomputed = True
    cfg, cfg_source = _vehicle_for(log, config)
    t = data["t"] if data.n else np.zeros(0)
    eul = data["euler"] if data.n else np.zeros((0, 3))
    own_margins = config is None and len(t_m) > 0
    res_env = None
    if cfg is not None and data.n:
        res_env = check(cfg, t, eul[:, 0], eul[:, 1], t, data["thrust_ratio"], tilt_t_s=t, tilt_deg=data["tilt"], saturated=data["saturated"],
                        margin_t_s=t_m if own_margins else None, margin=m if own_margins else None)
    elif data.n:  # no vehicle: the log's own margins only
        res_env = check(None, t, eul[:, 0], eul[:, 1], t, data["thrust_ratio"], tilt_t_s=t, tilt_deg=data["tilt"], saturated=data["saturated"],
                        margin_t_s=t_m, margin=m)
    cut_at = float(t[-1]) if data.n else None
    res = {
        "log": str(p),
        "source": "tiltsil",
        "mission": mission.get("name"),
        "vehicle": mission.get("vehicle"),
        "config": cfg_source,
        "status": (log["status"] or {}).get("status") if log["status"] else ("cut_off" if log["cut_off"] else None),
        "status_detail": (log["status"] or {}).get("detail"),
        "cut_off": log["cut_off"],
        "cut_off_at_s": cut_at if log["cut_off"] else None,
        "damage": log["damage"] or None,
        "summary": summary,
        "summary_recomputed": recomputed,
        "preflight": log["preflight"],
        "events": log["events"],
        "topics": log["topics"],
        "telemetry_rows": data.n,
        "attachments": sorted(log["attachments"]),
        "metadata": log["metadata"],
        "topics_used": {"attitude": "/telemetry (euler)", "margin": "/envelope" if own_margins else f"solved from /telemetry attitude with {cfg_source}",
                        "thrust": "/telemetry (thrust_ratio)", "tilt": "/telemetry (tilt)", "saturation": "/telemetry (saturated)"},
        "topics_absent": [x for x in ("/telemetry", "/envelope", "/summary", "/actuators") if x not in log["topics"]],
        "plots": [],
    }
    if log["cut_off"]:
        res["note"] = f"log cut off at t = {cut_at:.1f} s ({log['damage']})" if cut_at is not None else f"log cut off ({log['damage']})"
    _figures_into(res, res_env)
    if resim or closed_loop:
        cfg_override = cfg if config is not None else None
        public = resimulator.public
        r = resimulator.resimulate_tiltsil(log, closed_loop=closed_loop, vehicle=cfg_override)
        res["resimulation"] = public(r)
        if not closed_loop and r.get("max_thrust_ratio") is not None:
            # every control tick re-simulated: the thrust figure at the flight's own rate
            res["max_thrust_ratio_control_rate"] = r["max_thrust_ratio"]
        res["topics_used"]["resimulation"] = "/setpoint/pose" if closed_loop else "/actuators"
        if plots:
            res["plots"] += _plot_departure(r, Path(out_dir) if out_dir is not None else p.parent, f"{res['mission']}_replay")
    if plots and data.n:
        from .plots import make_plots

        od = Path(out_dir) if out_dir is not None else p.parent
        lim = mission.get("max_thrust_to_weight")
        name = f"{res['mission']}_replay"
        res["plots"] = [str(x) for x in make_plots(data, od, name, title=f"{res['mission']} (replay)", limit=lim)] + res["plots"]
        if res_env is not None:
            res["plots"] += [str(x) for x in plot_check(res_env, od, name, lim or 1.0, res["topics_used"])]
    return res


def _figures_into(res: dict, env: dict | None) -> None:
    keys = ("duration_s", "envelope_margin_min", "outside_envelope_s", "saturated_s", "max_thrust_ratio")
    if env is None:
        for k in keys:
            res[k] = None
        return
    f = env["figures"]
    for k in keys:
        res[k] = f[k]
    res["outside_envelope_phases_s"] = f["outside_envelope_phases_s"]
    res["saturated_phases_s"] = f["saturated_phases_s"]
    res["max_tilt_deg"] = f["max_tilt_deg"]


def _vehicle_for(log: dict, config):
    """(VehicleConfig or None, where it came from): ``--config``, else the log's attachment."""
    from tiltsil.config import load_vehicle

    if config is not None:
        return load_vehicle(config), str(config)
    data = log["attachments"].get("vehicle.toml")
    if data is not None:
        from tiltsil.config import vehicle_from_bytes

        return vehicle_from_bytes(data, "vehicle.toml (attached to the log)"), "vehicle.toml (attached)"
    return None, None


def _plot_departure(r: dict, od: Path, name: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tiltsil.atomic_io import save_png

    fig, ax = plt.subplots(figsize=(8, 3.5))
    t, d = r.get("_t"), r.get("_d")
    if t is None:
        t = [x[0] for x in r["departure_by_second_m"]]
        d = [x[1] for x in r["departure_by_second_m"]]
    ax.plot(t, d)
    ax.set_xlabel("time s")
    ax.set_ylabel("|p_resim - p_logged| m")
    ax.set_title(f"re-simulation departure ({r['mode']})")
    fig.tight_layout()
    od.mkdir(parents=True, exist_ok=True)
    path = od / f"{name}_resimulation.png"
    save_png(fig, path)
    return [str(path)]


def attitude_error_deg(att_t_us: np.ndarray, q: np.ndarray, sp_t_us: np.ndarray, q_sp: np.ndarray) -> np.ndarray:
    """Rotation angle [deg] from each attitude sample to the attitude setpoint held at its time
    (the latest setpoint at or before it; NaN before the first or where either is not finite)."""
    from tiltsil.frames import quat_angle

    k = np.searchsorted(sp_t_us, att_t_us, side="right") - 1
    out = np.full(len(att_t_us), np.nan)
    for i in np.flatnonzero(k >= 0).tolist():
        a, b = q[i], q_sp[k[i]]
        if np.isfinite(a).all() and np.isfinite(b).all() and abs(np.linalg.norm(b) - 1.0) < 1e-3:
            out[i] = np.degrees(quat_angle(np.ascontiguousarray(a), np.ascontiguousarray(b)))
    return out


def _ulog_replay(p: Path, out_dir, plots: bool, config, resim: bool = False, resimulator=None, thrust_model: bool = False) -> dict:
    """A PX4 ULog: PX4's own mapping and motor commands, the attitude against its setpoint, the
    envelope of the ``--config`` vehicle; its thrust model only when ``thrust_model``."""
    import datetime

    from tiltsil.config import load_vehicle
    from tiltsil.frames import quat_to_euler

    from .envelope_check import check, plot_check, thrust_ratio_from_motor_outputs, tilt_deg_from_servo_outputs
    from .ulog_source import read_ulog

    if config is None:
        raise LogError(f"{p}: a PX4 ULog needs --config VEHICLE.toml (the vehicle to check the flight against)")
    cfg = load_vehicle(config)
    tr = read_ulog(p)
    q = tr.attitude.v
    eul = np.array([quat_to_euler(np.ascontiguousarray(r)) for r in q]).reshape(-1, 3)
    t0 = tr.attitude.t_us[0]
    att_t = (tr.attitude.t_us - t0) * 1e-6
    hover = tr.hover_columns[:4]
    cmd = tr.motors.v[:, tr.hover_columns] if tr.motors is not None and tr.hover_columns else None
    if cmd is not None:
        thr_t = (tr.motors.t_us - t0) * 1e-6
        # saturation and the plot: V's thrust ratios when asked, else PX4's own commands
        thr = thrust_ratio_from_motor_outputs(cfg, tr.motor_output.v[:, hover]) if thrust_model else cmd
    else:
        thr_t, thr = np.zeros(0), np.zeros((0, 4))
    tilt_t = tilt = None
    if tr.servos is not None:
        tilt_t = (tr.servos.t_us - t0) * 1e-6
        tilt = tilt_deg_from_servo_outputs(cfg, tr.servos.v[:, :4])
    env = check(cfg, att_t, eul[:, 0], eul[:, 1], thr_t, thr, tilt_t_s=tilt_t, tilt_deg=tilt)
    thrust_src = (tr.topics["motors"] + (f" through {cfg.name}'s thrust model" if thrust_model else " (PX4's normalised command)")) if cmd is not None else None
    used = {
        "attitude": tr.topics["attitude"],
        "margin": f"solved from {tr.topics['attitude']} with {config}",
        "thrust": thrust_src,
        "tilt": tr.topics["tilts"],
        "position": tr.topics["position"],
        "setpoint": tr.topics["position_setpoint"],
        "attitude_setpoint": tr.topics["attitude_setpoint"],
    }
    absent = [k for k, v in tr.topics.items() if v is None]
    err = (attitude_error_deg(tr.attitude.t_us, q, tr.attitude_sp.t_us, tr.attitude_sp.v) if tr.attitude_sp is not None
           else np.full(len(att_t), np.nan))
    ok = np.isfinite(err)
    date = None
    if tr.utc_epoch_us is not None:
        date = datetime.datetime.fromtimestamp((tr.utc_epoch_us + int(t0)) * 1e-6, tz=datetime.timezone.utc).isoformat()
    mot_all = tr.motors.v if tr.motors is not None else None
    res = {
        "log": str(p),
        "source": "px4-ulog",
        "config": str(config),
        "vehicle": cfg.name,
        "px4": {k: tr.info.get(k) for k in ("ver_hw", "sys_name", "ver_sw", "ver_sw_release") if k in tr.info},
        "airframe": tr.parameters.get("SYS_AUTOSTART"),
        "start_utc": date,
        "mapping": tr.mapping.as_dict() if tr.mapping else None,
        "topics_used": used,
        "topics_absent": absent,
        "samples": {"attitude": len(att_t), "motors": len(thr_t), "tilts": 0 if tilt_t is None else len(tilt_t),
                    "position": 0 if tr.position is None else len(tr.position.t_us)},
        "rows": tr.rows,
        "px4_events": tr.events,
        "warnings": tr.warnings,
        "log_messages": len(tr.messages),
        "px4_motor_command_max": float(np.max(mot_all)) if mot_all is not None and mot_all.size else None,
        "px4_motor_command_max_by_motor": mot_all.max(axis=0).tolist() if mot_all is not None and len(mot_all) else None,
        "attitude_error_deg_max": float(np.max(err[ok])) if ok.any() else None,
        "attitude_error_deg_median": float(np.median(err[ok])) if ok.any() else None,
        "attitude_error_samples": int(ok.sum()),
        "thrust_model": cfg.name if thrust_model else None,
        "plots": [],
    }
    _figures_into(res, env)
    ratio = res.pop("max_thrust_ratio")
    # (None also when the log has no lift motor to put through the model: a fixed wing)
    res["tiltsil_thrust_ratio_max"] = ratio if thrust_model and cmd is not None and np.isfinite(ratio) else None
    od = Path(out_dir) if out_dir is not None else p.parent
    if resim:
        r = resimulator.resimulate_ulog(tr, cfg)
        res["resimulation"] = r
        if plots:
            res["plots"] += _plot_departure(r, od, p.stem)
    if plots:
        res["plots"] = [str(x) for x in plot_check(env, od, p.stem, cfg.rotor.max_thrust_to_weight, used)] + res["plots"]
    return res


def _converted_replay(p: Path, log_md: dict, out_dir, plots: bool, config, thrust_model: bool = False) -> dict:
    """An MCAP that ``tiltsil ulog2mcap`` wrote: the same figures as the ULog's replay, from
    its channels (``/attitude``, ``/px4/actuators``, ``/rotors``, ``/envelope``)."""
    from tiltsil.config import load_vehicle

    from .envelope_check import check, plot_check

    c = read_mcap(p, topics=("/attitude", "/px4/actuators", "/rotors", "/envelope"))
    ep = 0
    att_t, roll, pitch, err, act_t, cmd, rot_t, ratio, env_t, env_m = ([] for _ in range(10))
    for topic, rows in ((t, c.topic_messages(t)) for t in ("/attitude", "/px4/actuators", "/rotors", "/envelope")):
        for t_ns, data in rows:
            m = _loads(data, str(p))
            ts = (t_ns - ep) * 1e-9
            if topic == "/attitude":
                att_t.append(ts)
                roll.append(np.radians(from_log_number(m.get("roll_deg"))))
                pitch.append(np.radians(from_log_number(m.get("pitch_deg"))))
                err.append(from_log_number(m.get("attitude_error_deg")))
            elif topic == "/px4/actuators":
                act_t.append(ts)
                cmd.append([from_log_number(x) for x in m.get("motor_command", [])])
            elif topic == "/rotors":
                rot_t.append(ts)
                ratio.append([from_log_number(x) for x in m.get("thrust_ratio", [])])
            else:
                env_t.append(ts)
                env_m.append(from_log_number(m.get("margin")))
    if not att_t:
        raise LogError(f"{p}: a ulog2mcap log without /attitude messages{f' ({c.damage})' if c.damage else ''}")
    t0 = att_t[0]
    cfg = load_vehicle(config) if config is not None else None
    use_model = thrust_model and ratio
    thr_t = np.array(rot_t if use_model else act_t) - t0
    thr = np.array(ratio if use_model else cmd, dtype=float) if (ratio if use_model else cmd) else np.zeros((0, 4))
    own = cfg is None
    env = check(cfg, np.array(att_t) - t0, np.array(roll), np.array(pitch), thr_t, thr,
                margin_t_s=(np.array(env_t) - t0) if own else None, margin=np.array(env_m) if own else None)
    e = np.array(err, dtype=float)
    ok = np.isfinite(e)
    cmd_a = np.array(cmd, dtype=float) if cmd else None
    res = {
        "log": str(p),
        "source": "px4-ulog (ulog2mcap)",
        "ulog": log_md.get("ulog"),
        "vehicle": log_md.get("vehicle") or None,
        "config": str(config) if config is not None else None,
        "mapping": log_md.get("mapping"),
        "vehicle_type": log_md.get("vehicle_type"),
        "date": log_md.get("date"),
        "topics": c.topic_counts(),
        "topics_used": {"attitude": "/attitude", "margin": "/envelope" if own else f"solved from /attitude with {config}",
                        "thrust": ("/rotors (thrust_ratio)" if use_model else "/px4/actuators (motor_command)") if len(thr) else None},
        "topics_absent": [x for x in ("/attitude", "/px4/actuators", "/rotors", "/envelope") if x not in c.topic_counts()],
        "cut_off": bool(c.damage),
        "damage": c.damage or None,
        "px4_motor_command_max": float(np.nanmax(cmd_a)) if cmd_a is not None and cmd_a.size else None,
        "attitude_error_deg_max": float(np.max(e[ok])) if ok.any() else None,
        "attitude_error_deg_median": float(np.median(e[ok])) if ok.any() else None,
        "plots": [],
    }
    _figures_into(res, env)
    r = res.pop("max_thrust_ratio")
    res["tiltsil_thrust_ratio_max"] = r if use_model else None
    if plots:
        od = Path(out_dir) if out_dir is not None else p.parent
        res["plots"] = [str(x) for x in plot_check(env, od, p.stem, cfg.rotor.max_thrust_to_weight if cfg else 1.0, res["topics_used"])]
    return res


def replay(path: str | Path, out_dir: str | Path | None = None, plots: bool = True, config: str | Path | None = None,
           resimulate: bool = False, closed_loop: bool = False, resimulator=None, thrust_model: bool = False) -> dict:
    """Summary and envelope check of a log (+ plots into ``out_dir``, default next to the log);
    ``resimulate``: also re-simulate it (open loop; ``closed_loop``: through the controller).
    ``thrust_model`` (PX4 logs): also put the motor commands through the ``config`` vehicle's
    thrust model (``tiltsil_thrust_ratio_max``); without it only PX4's own normalised commands
    are reported (``px4_motor_command_max``).

    Re-simulation flies the log, which is the missions wing's job: ``resimulator`` is the module
    that does it (``tiltsil.missions.resimulate``: ``resimulate_tiltsil``, ``resimulate_ulog``,
    ``public``), handed in by the caller so that ``tiltsil.logs`` never imports the flight code
    above it (docs/ARCHITECTURE.md)."""
    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: no such log file")
    if (resimulate or closed_loop) and resimulator is None:
        raise ValueError("re-simulation needs resimulator=tiltsil.missions.resimulate")
    if is_ulog(p):
        return _ulog_replay(p, out_dir, plots, config, resimulate or closed_loop, resimulator, thrust_model)
    try:
        return _tiltsil_replay(p, out_dir, plots, config, resimulate, closed_loop, resimulator)
    except _ConvertedULog as c:
        if resimulate or closed_loop:
            raise LogError(f"{p}: a ulog2mcap log has no actuator record to re-simulate from: replay the .ulg itself with --resimulate") from None
        return _converted_replay(p, c.metadata, out_dir, plots, config, thrust_model)
