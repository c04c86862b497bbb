"""In-process flight: simulator + sensors + controller + mission executor, faster than real time.

One control tick (``rates.control_hz``, default 250 Hz) is::

    state = sim.state                    # truth (an ideal estimator, see below)
    sample = sensors.sample(state)       # every 1/rates.sensor_hz (default 50 Hz), recorded
    info = executor.update(state)        # mission steps -> full-pose setpoint (sim time)
    out = controller.update(t, state, info.setpoint)
    sim.command(out.motor_speed_rad_s, out.tilt_rad)
    sim.advance(control period)          # rates.physics_hz RK4 steps (default 1 kHz)

The controller is fed the true state (the paper's PIL flights used PX4's EKF; the MAVLink
autopilot's estimate is ground truth too, ``autopilot.estimate``); the sensor samples are recorded so a
log carries what an estimator would have seen. Everything runs on the integer-µs sim clock;
the only wall-clock reads are for the real-time factor and the progress display.

The sensors only feed the log (the controller uses the true state), so they are sampled at
``rates.sensor_hz`` (default 50 Hz) rather than at the IMU rate (~17 us a sample with every
sensor due; the geodesy is the closed form of :func:`vehicle_model.geodesy.ned_to_geodetic`).

The envelope margin of the current roll/pitch is sampled at 10 Hz while airborne and solved as
:func:`allocator.feasibility.required_chi` does, in batches of 20 (2 s of flight), each in a
worker thread while the flight goes on (see :class:`_MarginBatch`).

Logging rates (MCAP, :mod:`missions.recorder`): ``/tf``, ``/pose``, ``/setpoint/pose``,
``/setpoint``, ``/rotors``, ``/wrench`` and ``/telemetry`` at ``rates.record_hz`` (default
50 Hz: Foxglove's 3D panel and plots need no more, and every control-rate row is kept in
``FlightData`` anyway); ``/sensors/*`` at the sensor sampling (``sensor_hz``, each sensor only
when it has a new reading, e.g. GPS at 10 Hz); ``/envelope`` at 10 Hz; events as they happen.
Per 4 ms control tick the flight costs ~60-80 us on the shared 2-core machine with the log on
(``python benchmarks/sim.py`` prints the parts).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from numba import njit

from tiltsil.autopilot.controller import FullPoseController
from tiltsil.clock import US_PER_S, rate_to_period_us, s_to_us
from tiltsil.compile_notice import compile_seconds
from tiltsil.frames import quat_angle, quat_to_euler
from tiltsil.vehicle_model.rotor_geometry import geometry_from_config

from .executor import MissionExecutor
from .metrics import SAT_LEVEL, SLICES, FlightData, Summary, decide, flight_figures
from .precheck import PreflightResult, preflight_check
from .flight_log import TELEMETRY_FIELDS, FlightLog  # noqa: F401 (TELEMETRY_FIELDS: the /telemetry columns)

MARGIN_RATE_HZ = 10.0
TAIL_S = 1.0  # keep flying this long after the last step


@dataclass
class FlightResult:
    mission: Any
    summary: Summary
    data: FlightData
    preflight: PreflightResult
    events: list
    mcap_path: Path | None = None
    plot_paths: list = field(default_factory=list)


_OFF = np.array([SLICES[f].start for f in ("t", "pos", "pos_sp", "vel", "euler", "euler_ref", "att_err", "pos_err", "thrust_ratio", "cmd_ratio", "tilt", "tilt_cmd", "speed", "wrench", "achieved", "d_force", "d_moment",
                                            "demand", "saturated", "att_window", "pos_window", "airborne", "step")])
_O_EUL = SLICES["euler"].start


@njit(cache=True)
def _fill_row(r, o, t_s, pos, pos_sp, vel, q, q_sp, eul_ref, speed, kf, thrust_cmd, fmax, tilt, tilt_cmd, wrench, achieved, d_f, d_m,
              sat_level, demand, alloc_saturated, att_window, pos_window, airborne, step):
    """Write one control-rate row (the columns of missions.metrics.FIELDS): thrust ratio
    k_f omega_i^2 / F_max from the actual rotor speeds, commanded ratio F_i / F_max; "saturated"
    is the allocator's flag or any commanded ratio at ``sat_level``."""
    r[o[0]] = t_s
    eul = quat_to_euler(q)
    pe = 0.0
    for i in range(3):
        r[o[1] + i] = pos[i]
        r[o[2] + i] = pos_sp[i]
        r[o[3] + i] = vel[i]
        r[o[4] + i] = eul[i]
        r[o[5] + i] = eul_ref[i]
        r[o[15] + i] = d_f[i]
        r[o[16] + i] = d_m[i]
        pe += (pos_sp[i] - pos[i]) ** 2
    r[o[6]] = math.degrees(quat_angle(q, q_sp))
    r[o[7]] = math.sqrt(pe)
    sat = alloc_saturated
    for i in range(4):
        w = speed[i]
        cmd = thrust_cmd[i] / fmax
        r[o[8] + i] = kf * w * w / fmax  # == Simulator.rotor_thrust_n / F_max
        r[o[9] + i] = cmd
        r[o[10] + i] = math.degrees(tilt[i])
        r[o[11] + i] = math.degrees(tilt_cmd[i])
        r[o[12] + i] = w
        if cmd >= sat_level:
            sat = True
    for i in range(6):
        r[o[13] + i] = wrench[i]
        r[o[14] + i] = achieved[i]
    r[o[17]] = demand
    r[o[18]] = 1.0 if sat else 0.0
    r[o[19]] = 1.0 if att_window else 0.0
    r[o[20]] = 1.0 if pos_window else 0.0
    r[o[21]] = 1.0 if airborne else 0.0
    r[o[22]] = step


class _MarginBatch:
    """In-flight envelope margin ``F_max/(m g) - chi(roll, pitch)``, sampled at 10 Hz and solved
    in batches of ``batch`` samples (~0.2 ms per attitude); results go to the data rows and
    ``/envelope``.

    A batch is solved in a worker thread while the flight goes on (the kernel,
    :func:`allocator.minmax.solve_max_batch_serial`, releases the GIL; the same values as
    :func:`allocator.feasibility.required_chi`, which the flight would otherwise wait ~4 ms
    for every 2 s of flight); its results are written by the flight's thread when the next
    batch is submitted and at :meth:`flush` -- fixed points of the tick sequence, so the log
    and the rows do not depend on thread timing."""

    def __init__(self, cfg, data: FlightData, rec, batch: int = 20):
        from tiltsil.allocator.feasibility import model_for

        self.cfg = cfg
        self.model = model_for(cfg)
        self.limit = cfg.rotor.max_thrust_to_weight
        self.data, self.rec, self.batch = data, rec, batch
        self._pending: list[tuple[int, int, float, float]] = []  # (row, time_us, roll, pitch)
        self._job: tuple | None = None  # (thread, samples, result dict)

    def add(self, row: int, time_us: int, roll: float, pitch: float) -> None:
        self._pending.append((row, time_us, roll, pitch))
        if len(self._pending) >= self.batch:
            self._submit()

    def _chi(self, samples, res: dict) -> None:
        """chi of the samples' attitudes, as required_chi(cfg, roll, pitch) computes it."""
        from tiltsil.allocator.minmax import solve_max_batch_serial
        from tiltsil.allocator.wrench_set import attitude_wrenches

        try:
            p = np.array(samples)
            m = self.model
            u = attitude_wrenches(self.cfg, p[:, 2], p[:, 3], None, None, "paper")
            k = u.shape[-2]
            f0 = u.reshape(-1, k, 6) @ m.M_pinv.T
            P = np.ascontiguousarray(f0[..., 0::2])
            Q = np.ascontiguousarray(f0[..., 1::2])
            t, _, _, _, _ = solve_max_batch_serial(P, Q, m.coeff_A, m.coeff_B, m.coeff_C, m.tilt_cone, 10)
            res["chi"] = t.reshape(u.shape[:-2]) / self.cfg.weight_n
        except BaseException as e:  # re-raised by the flight's thread in _finish
            res["error"] = e

    def _submit(self) -> None:
        self._finish()
        samples, self._pending = self._pending, []
        res: dict = {}
        th = threading.Thread(target=self._chi, args=(samples, res), name="envelope-margin", daemon=True)
        th.start()
        self._job = (th, samples, res)

    def _finish(self) -> None:
        if self._job is None:
            return
        th, samples, res = self._job
        self._job = None
        th.join()
        if "error" in res:
            raise res["error"]
        chi = np.atleast_1d(res["chi"])
        col = SLICES["margin"].start
        for (row, t, r, q), c in zip(samples, chi):
            m = self.limit - float(c)
            self.data.raw[int(row), col] = m
            if self.rec is not None:
                self.rec.write(
                    "/envelope", int(t), {"roll_deg": math.degrees(r), "pitch_deg": math.degrees(q), "chi": float(c), "limit": self.limit, "margin": m}
                )

    def flush(self) -> None:
        if self._pending:
            self._submit()
        self._finish()


def _wind_model(mission):
    from tiltsil.vehicle_model.wind import ConstantWind, TurbulentWind

    w = mission.wind
    if w.gust_std_m_s > 0:
        s = w.gust_std_m_s
        return TurbulentWind(np.random.default_rng(w.seed), mean_ned=w.velocity_ned_m_s, sigma_m_s=(s, s, 0.5 * s), tau_s=w.gust_tau_s)
    if any(v != 0.0 for v in w.velocity_ned_m_s):
        return ConstantWind(w.velocity_ned_m_s)
    return None


def effective_settle_s(mission) -> float:
    """The verdict's settle time [s]: the mission's ``[verdict] settle_s``, or by default the
    attitude loop's own 2 % settling time (:func:`autopilot.controller.attitude_settling_time_s`)."""
    if mission.verdict.settle_s is not None:
        return float(mission.verdict.settle_s)
    from tiltsil.autopilot.controller import attitude_settling_time_s

    return attitude_settling_time_s(mission.vehicle)


def fly(
    mission,
    out_dir: str | Path | None = None,
    *,
    allocator=None,
    progress: Callable[[float, float, str], None] | None = None,
    plots: bool = True,
    record: bool = True,
    stop_after_s: float | None = None,
    stop_event=None,
) -> FlightResult:
    """Fly ``mission`` (a :class:`missions.schema.Mission`) in-process and return the result.

    ``out_dir``: where ``<name>.mcap`` and the PNGs go (None: nothing is written).
    ``allocator``: injected into the controller (default ``allocator.runtime.Allocator``).
    ``progress(sim_s, limit_s, step_kind)`` is called about once per simulated second.
    ``stop_after_s``: end the flight at this sim time (tests, benchmarks).
    ``stop_event``: a ``threading.Event``; when set (by a signal handler) the loop stops at the
    next tick boundary and raises ``KeyboardInterrupt`` from Python code, so the log is
    finished cleanly (a handler raising inside a compiled kernel would corrupt the call)."""
    from tiltsil.vehicle_model.sensors import SensorSuite
    from tiltsil.vehicle_model.simulator import Simulator

    cfg = mission.vehicle
    rates = mission.rates
    ctrl_us = rate_to_period_us(rates.control_hz)
    rec_every = rate_to_period_us(rates.record_hz) // ctrl_us
    margin_every = max(1, int(round(rates.control_hz / MARGIN_RATE_HZ)))
    ss = np.random.SeedSequence(mission.seed)
    rng_sim, rng_sens = (np.random.default_rng(s) for s in ss.spawn(2))
    pre = preflight_check(mission)

    sim = Simulator(cfg, rng=rng_sim, wind=_wind_model(mission), physics_rate_hz=rates.physics_hz)
    sensors = SensorSuite(cfg, rng_sens)
    ctrl = FullPoseController(cfg, allocator=allocator)
    exe = MissionExecutor(mission.steps)
    geom = geometry_from_config(cfg)
    fmax = cfg.max_thrust_n
    kf = cfg.kf
    settle_us = s_to_us(effective_settle_s(mission))
    limit_us = s_to_us(mission.duration_limit_s if stop_after_s is None else min(stop_after_s, mission.duration_limit_s))
    data = FlightData(capacity=int(limit_us // ctrl_us) + 2)

    rec = None
    if record and out_dir is not None:
        rec = FlightLog(Path(out_dir) / f"{mission.name}.mcap", mission, geom, epoch_us=sensors.utc_epoch_us, control_period_us=ctrl_us,
                        record_every=rec_every)
        cmd_m, cmd_t = rec.command_sinks()
    margins = _MarginBatch(cfg, data, rec)
    sens_every = rate_to_period_us(mission.rates.sensor_hz) // ctrl_us
    wall0 = time.perf_counter()
    compile0 = compile_seconds()  # a cold cache's numba compile is not flight time
    phase = "pre"  # pre -> air (after the first take-off completes) -> landing
    crashed = False
    n_events = 0
    done_at_us: int | None = None
    k = 0
    next_progress = 0
    status = "finished"
    try:
        if rec is not None:
            rec.write("/preflight", 0, pre.to_dict())
        while True:
            if stop_event is not None and stop_event.is_set():
                raise KeyboardInterrupt
            st = sim.state
            t = st.time_us
            if t >= limit_us or (done_at_us is not None and t >= done_at_us + s_to_us(TAIL_S)):
                break
            smp = sensors.sample(st) if k % sens_every == 0 else None
            info = exe.update(st)
            out = ctrl.update(t, st, info.setpoint)
            sim.command(out.motor_speed_rad_s, out.tilt_rad)
            if rec is not None:
                cmd_m(out.motor_speed_rad_s)  # (FlightLog.command_sinks: this tick's actuator command)
                cmd_t(out.tilt_rad)
            # ---- mission phase bookkeeping
            if len(exe.events) > n_events:
                for ev in exe.events[n_events:]:
                    if ev.event == "done" and ev.kind == "takeoff" and phase == "pre":
                        phase = "air"
                    if ev.event == "start" and ev.kind == "land":
                        phase = "landing"
                    if rec is not None:
                        rec.event(ev)
                n_events = len(exe.events)
            on_ground = st.on_ground
            if phase == "air" and on_ground:
                crashed = True
            if done_at_us is None and exe.done:
                done_at_us = t
            airborne = phase != "pre" and not on_ground
            # ---- record row
            a = out.allocation
            r = data.row()
            sp = info.setpoint
            since = info.attitude_constant_since_us
            _fill_row(
                r, _OFF, t * 1e-6, st.position_ned, sp.position_ned, st.velocity_ned, st.quat, sp.quat, info.euler_ref_rad,
                st.rotor_speed_rad_s, kf, a.thrust_n, fmax, st.tilt_rad, out.tilt_rad, out.wrench_frd, a.achieved_wrench,
                out.force_disturbance_ned, out.moment_disturbance_frd, SAT_LEVEL, a.demand_ratio, a.saturated,
                airborne and since is not None and t >= since + settle_us, airborne and info.waypoint_reached_since_us is not None,
                airborne, info.step_index,
            )
            if airborne and k % margin_every == 0:
                margins.add(data.n - 1, t, float(r[_O_EUL]), float(r[_O_EUL + 1]))
            if rec is not None:
                if smp is not None:
                    rec.sensors(t, smp)
                if k % rec_every == 0:
                    rec.tick(t, st.position_ned, st.quat, st.velocity_ned, st.tilt_rad, sp.quat, r, out.motor_speed_rad_s, info.step_kind)
            if progress is not None and t >= next_progress:
                progress(t * 1e-6, limit_us * 1e-6, info.step_kind)
                next_progress = t + US_PER_S
            sim.advance(ctrl_us)
            k += 1
        margins.flush()
    except KeyboardInterrupt:
        status = "interrupted"
        if rec is not None:
            rec.close("interrupted", f"KeyboardInterrupt at sim t = {sim.time_us * 1e-6:.3f} s")
        raise
    except BaseException as e:
        if rec is not None:
            rec.close("error", f"{type(e).__name__}: {e}")
        raise
    wall = time.perf_counter() - wall0 - (compile_seconds() - compile0)
    flight_s = sim.time_us * 1e-6
    fig = flight_figures(data, ctrl_us * 1e-6)
    failures = list(exe.failures)
    if not exe.done:
        failures.append(f"mission not finished within {limit_us * 1e-6:g} s (at steps[{exe.step_index}])")
    verdict, reasons = decide(fig, mission.verdict, failures, crashed)
    completed = sum(1 for e in exe.events if e.event == "done")
    summary = Summary(
        mission=mission.name,
        vehicle=cfg.name,
        seed=mission.seed,
        verdict=verdict,
        verdict_reasons=reasons,
        preflight_feasible=pre.feasible,
        preflight_feasible_in_wind=pre.feasible_in_wind,
        preflight_margin_min=pre.margin_min,
        preflight_margin_wind_min=pre.margin_wind_min,
        flight_time_s=flight_s,
        wall_time_s=wall,
        realtime_factor=flight_s / wall if wall > 0 else float("inf"),
        steps_completed=completed,
        steps_total=len(mission.steps),
        failures=failures,
        attitude_settle_s=settle_us * 1e-6,
        **fig,
    )
    result = FlightResult(mission=mission, summary=summary, data=data, preflight=pre, events=list(exe.events))
    if rec is not None:
        rec.write("/summary", sim.time_us, dict(summary.__dict__))  # non-finite figures -> "nan"/"inf"/"-inf"
        result.mcap_path = rec.close(status)
    if plots and out_dir is not None:
        from .plots import make_plots

        result.plot_paths = make_plots(data, Path(out_dir), mission.name, title=f"{mission.name} ({cfg.name})", limit=cfg.rotor.max_thrust_to_weight)
    return result
