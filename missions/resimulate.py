"""Re-simulate a logged flight and measure how far the re-simulated trajectory departs.

* Open loop (tiltsil MCAP): the simulator of the flight (the attached vehicle and mission,
  the logged seed and wind) is driven by the logged actuator commands of every control tick
  (``/actuators``: motor speed and tilt commands, exactly what the flight gave
  ``Simulator.command``). For an in-process flight this reproduces the trajectory; the
  departure measures determinism and the log's fidelity.
* Closed loop (``closed_loop=True``): the logged setpoints (``/setpoint/pose`` at the record rate,
  each held until the next; for a mission flown with PX4's AUTO shaping, linear between samples
  with the velocity and acceleration feed-forwards rebuilt by differences, as the log does not
  carry them) go through a fresh :class:`autopilot.controller.FullPoseController` driving the
  simulator: how the controller flies the same references. It flies on the simulator's true
  state: for a flight flown on the EKF (``estimator = "ekf"``, the default) the departure also
  holds the estimator's effect on the original flight (its position error, ~0.1 m RMS on the
  paper's flights), for a truth-fed flight it is the controller's alone.
* PX4 ULog (:func:`resimulate_ulog`): the simulator driven by the logged motor and servo
  outputs (through :mod:`vehicle_model.actuator_map`), from the logged state at the first
  armed motor output: a model check -- how well the vehicle config explains the real flight.

Departure = |p_resim(t) - p_logged(t)| [m] at the logged position samples.
"""

from __future__ import annotations

import json
import tomllib

import numpy as np

from tiltsil.logs.log_reader import LogError
from tiltsil.logs.flight_data import FlightData


def mission_from_log(log: dict, vehicle=None, extract_dir=None):
    """The :class:`missions.schema.Mission` flown, rebuilt from the log's attachments (the
    logged seed wins; ``vehicle`` overrides the attached vehicle). ``extract_dir``: write the
    two attached files there (``mission.toml``, ``vehicle.toml``) and read them from there, so
    a re-flown log attaches them in turn."""
    import dataclasses
    from pathlib import Path

    from tiltsil.atomic_io import atomic_write_bytes

    from tiltsil.config import vehicle_from_bytes
    from .schema import mission_from_dict

    att = log["attachments"]
    if "mission.toml" not in att or (vehicle is None and "vehicle.toml" not in att):
        raise LogError("the log carries no mission.toml/vehicle.toml attachments (written by an older tiltsil): cannot re-run it")
    msrc, vsrc = "mission.toml (attached to the log)", "vehicle.toml (attached to the log)"
    if extract_dir is not None:
        d = Path(extract_dir)
        d.mkdir(parents=True, exist_ok=True)
        msrc, vsrc = str(d / "mission.toml"), str(d / "vehicle.toml")
        atomic_write_bytes(msrc, att["mission.toml"])
        if "vehicle.toml" in att:
            atomic_write_bytes(vsrc, att["vehicle.toml"])
    cfg = vehicle if vehicle is not None else vehicle_from_bytes(att["vehicle.toml"], vsrc)
    try:
        data = tomllib.loads(att["mission.toml"].decode())
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise LogError(f"mission.toml attached to the log is not valid TOML ({e})") from None
    m = mission_from_dict(data, source=msrc, vehicle=cfg)
    seed = (log.get("mission") or {}).get("seed")
    if seed is not None and seed != m.seed:
        m = dataclasses.replace(m, seed=int(seed))
    return m


def _departure(t_s: np.ndarray, p_ref: np.ndarray, t_sim: np.ndarray, p_sim: np.ndarray) -> dict:
    """Departure at the reference times (the re-simulated sample at the same sim time)."""
    idx = np.searchsorted(t_sim, t_s - 1e-9)
    ok = (idx < len(t_sim)) & ~np.isnan(p_ref).any(axis=1)
    idx = np.clip(idx, 0, max(0, len(t_sim) - 1))
    ok &= np.abs(t_sim[idx] - t_s) < 1e-6 if len(t_sim) else False
    d = np.linalg.norm(p_sim[idx[ok]] - p_ref[ok], axis=1) if ok.any() else np.zeros(0)
    tt = t_s[ok]
    out = {"samples": int(ok.sum()), "max_departure_m": float(d.max()) if d.size else None,
           "final_departure_m": float(d[-1]) if d.size else None, "rms_departure_m": float(np.sqrt(np.mean(d * d))) if d.size else None}
    # departure over time: the max in each second
    over = []
    if d.size:
        sec = np.floor(tt).astype(int)
        for s in np.unique(sec):
            over.append([float(s), float(d[sec == s].max())])
    out["departure_by_second_m"] = over
    out["_t"] = tt
    out["_d"] = d
    return out


def resimulate_tiltsil(log: dict, *, closed_loop: bool = False, vehicle=None) -> dict:
    """Re-simulate a tiltsil log (see the module docstring); returns the departure figures and
    a :class:`FlightData`-like record of the re-simulated thrust ratios."""
    from tiltsil.vehicle_model.simulator import Simulator

    from .runner import _wind_model

    mission = mission_from_log(log, vehicle)
    cfg = mission.vehicle
    acts = [json.loads(d) for _, d in log.get("actuators_raw") or []]
    if not acts and not closed_loop:
        raise LogError("the log has no /actuators channel (written by an older tiltsil): cannot re-simulate open loop")
    ss = np.random.SeedSequence(mission.seed)
    rng_sim, _ = (np.random.default_rng(s) for s in ss.spawn(2))
    sim = Simulator(cfg, rng=rng_sim, wind=_wind_model(mission), physics_rate_hz=mission.rates.physics_hz)
    data: FlightData = log["data"]
    if data.n == 0:
        raise LogError("the log has no /telemetry rows to compare with")
    t_ref = data["t"]
    p_ref = data["pos"]
    ts, ps, thr = [], [], []
    kf, fmax = cfg.kf, cfg.max_thrust_n
    if not closed_loop:
        for a in acts:
            t0, dt = int(a["t0_us"]), int(a["dt_us"])
            ms = np.asarray(a["motor_speed_rad_s"], dtype=float)
            tl = np.asarray(a["tilt_rad"], dtype=float)
            if sim.time_us > t0:
                continue  # (a block already covered)
            if sim.time_us < t0:
                sim.advance(t0 - sim.time_us)
            for k in range(len(ms)):
                st = sim.state
                ts.append(st.time_us * 1e-6)
                ps.append(st.position_ned)
                w = st.rotor_speed_rad_s
                thr.append(kf * w * w / fmax)
                sim.command(ms[k], tl[k])
                sim.advance(dt)
        mode = "open_loop"
    else:
        from tiltsil.autopilot.controller import FullPoseController, PoseSetpoint
        from tiltsil.clock import rate_to_period_us

        epoch = log.get("epoch_ns", 0)
        sp = []
        for t_ns, raw in log.get("setpoint_raw") or []:
            m = json.loads(raw)["pose"]  # foxglove.PoseInFrame
            pp, o = m["position"], m["orientation"]
            sp.append(((t_ns - epoch) // 1000, np.array([pp["x"], pp["y"], pp["z"]], float), np.array([o["w"], o["x"], o["y"], o["z"]], float)))
        if not sp:
            raise LogError("the log has no /setpoint/pose messages: cannot re-simulate closed loop")
        ctrl = FullPoseController(cfg)
        ctrl_us = rate_to_period_us(mission.rates.control_hz)
        auto = getattr(mission, "setpoints", "offboard") == "auto"
        t_sp = np.array([s[0] for s in sp])
        end_us = int(round(t_ref[-1] * 1e6))
        j = 0
        while sim.time_us <= end_us:
            st = sim.state
            t = st.time_us
            while j + 1 < len(sp) and t_sp[j + 1] <= t:
                j += 1
            pos, q = sp[j][1], sp[j][2]
            vff = aff = None
            if auto and j + 1 < len(sp) and t_sp[j + 1] > t_sp[j]:
                # an AUTO flight's setpoint is PX4's smooth trajectory with velocity and
                # acceleration feed-forwards (autopilot.setpoint_shaping), which the log does not
                # carry: rebuilt from the logged track (linear between samples, differences)
                h = (t_sp[j + 1] - t_sp[j]) * 1e-6
                vff = (sp[j + 1][1] - sp[j][1]) / h
                pos = sp[j][1] + vff * ((t - t_sp[j]) * 1e-6)
                if j > 0 and t_sp[j] > t_sp[j - 1]:
                    aff = (vff - (sp[j][1] - sp[j - 1][1]) / ((t_sp[j] - t_sp[j - 1]) * 1e-6)) / h
            ts.append(t * 1e-6)
            ps.append(st.position_ned)
            w = st.rotor_speed_rad_s
            thr.append(kf * w * w / fmax)
            out = ctrl.update(t, st, PoseSetpoint(position_ned=pos, quat=q, velocity_ned=vff, accel_ned=aff))
            sim.command(out.motor_speed_rad_s, out.tilt_rad)
            sim.advance(ctrl_us)
        mode = "closed_loop"
    t_sim = np.array(ts)
    p_sim = np.array(ps).reshape(-1, 3)
    dep = _departure(t_ref, p_ref, t_sim, p_sim)
    thr = np.array(thr).reshape(-1, 4)
    dep.update({"mode": mode, "resimulated_ticks": len(t_sim), "max_thrust_ratio": float(np.nanmax(thr)) if thr.size else None})
    dep["_thr_t"] = t_sim
    dep["_thr"] = thr
    return dep


def resimulate_ulog(trace, cfg, control_hz: float = 250.0) -> dict:
    """Model check of a PX4 flight: the simulator driven by the logged motor/servo outputs."""
    from tiltsil.vehicle_model.actuator_map import motor_speed_from_control, tilt_from_control
    from tiltsil.vehicle_model.simulator import Simulator
    from tiltsil.clock import rate_to_period_us

    if trace.motors is None or trace.position is None:
        raise LogError(f"{trace.path}: needs motor outputs and vehicle_local_position to re-simulate")
    # the motor signal after PX4's thrust curve, of the lift motors by PX4's own mapping
    out = getattr(trace, "motor_output", None) or trace.motors
    cols = list(getattr(trace, "hover_columns", None) or range(out.v.shape[1]))[:4]  # (the vehicle model has four rotors)
    mt, mu = out.t_us, out.v[:, cols]
    armed = np.flatnonzero(mu.max(axis=1) > 0.0)
    if not len(armed):
        raise LogError(f"{trace.path}: the motors never run in this log: nothing to re-simulate")
    t_start = int(mt[armed[0]])
    pos = trace.position
    i0 = min(int(np.searchsorted(pos.t_us, t_start)), len(pos.t_us) - 1)
    a = trace.attitude
    j0 = min(int(np.searchsorted(a.t_us, t_start)), len(a.t_us) - 1)
    vel = trace.velocity.v[i0] if trace.velocity is not None else np.zeros(3)
    sim = Simulator(cfg, rng=np.random.default_rng(0))
    p0 = pos.v[i0]
    sim.reset(position_ned=tuple(p0), velocity_ned=tuple(np.nan_to_num(vel)), quat=tuple(a.v[j0] / np.linalg.norm(a.v[j0])))
    ctrl_us = rate_to_period_us(control_hz)
    t_end = int(min(mt[-1], pos.t_us[-1]))
    ts, ps = [], []
    servo = trace.servos
    while t_start + sim.time_us <= t_end:
        tl = t_start + sim.time_us
        k = max(0, int(np.searchsorted(mt, tl, side="right")) - 1)
        w = motor_speed_from_control(cfg, mu[k])
        if servo is not None:
            ks = max(0, int(np.searchsorted(servo.t_us, tl, side="right")) - 1)
            tilt = tilt_from_control(cfg, servo.v[ks])
        else:
            tilt = np.zeros(4)
        ts.append(tl)
        ps.append(sim.state.position_ned)
        sim.command(w, tilt)
        sim.advance(ctrl_us)
    t_sim = (np.array(ts) - t_start) * 1e-6
    sel = (pos.t_us >= t_start) & (pos.t_us <= t_end)
    t_ref = (pos.t_us[sel] - t_start) * 1e-6
    # compare at the nearest re-simulated tick (the log's samples are not on the tick grid)
    idx = np.clip(np.searchsorted(t_sim, t_ref), 0, len(t_sim) - 1)
    d = np.linalg.norm(np.array(ps)[idx] - (pos.v[sel] - p0 + p0), axis=1)
    over = []
    for s in np.unique(np.floor(t_ref).astype(int)):
        over.append([float(s), float(d[np.floor(t_ref).astype(int) == s].max())])
    return {"mode": "open_loop_from_px4_outputs", "samples": int(len(d)), "max_departure_m": float(d.max()) if len(d) else None,
            "final_departure_m": float(d[-1]) if len(d) else None, "departure_by_second_m": over,
            "from_s": (t_start - trace.attitude.t_us[0]) * 1e-6, "topics": {"motors": trace.motors.topic, "tilts": servo.topic if servo else None}}


def public(d: dict) -> dict:
    return {k: v for k, v in d.items() if not k.startswith("_")}

