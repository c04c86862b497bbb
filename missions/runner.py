"""In-process flight: simulator + sensors + controller + mission executor, faster than real time.

One control tick (``rates.control_hz``, default 250 Hz) is, in effect::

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

Logging rates (MCAP, :mod:`logs.recorder`): ``/tf``, ``/pose``, ``/setpoint/pose``,
``/setpoint``, ``/rotors``, ``/wrench`` and ``/telemetry`` at ``rates.record_hz`` (default
50 Hz: Foxglove's 3D panel and plots need no more, and every control-rate row is kept in
``FlightData`` anyway); ``/sensors/*`` at the sensor sampling (``sensor_hz``, each sensor only
when it has a new reading, e.g. GPS at 10 Hz); ``/envelope`` at 10 Hz; events as they happen.
Where nothing can happen in the mission (no step can complete or time out, no ramp start or
end), the ticks up to the next sensor sample run compiled in one call
(:mod:`missions.fast_loop`: the same numbers, bit for bit); the objects above then compute one
tick in Python only where the mission may change. :class:`_Flight` holds the flight's steps
in reading order: setup, loop, bookkeeping, verdict. Per 4 ms control tick the flight costs
~30 us with the log on, on the 2-core machine with light other load (``python
benchmarks/sim.py`` prints it beside the per-tick path and RotorPy).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Callable

import numpy as np

from tiltsil.autopilot.controller import FullPoseController
from tiltsil.clock import US_PER_S, rate_to_period_us, s_to_us
from tiltsil.compile_notice import compile_seconds
from tiltsil.vehicle_model.rotor_geometry import geometry_from_config

from tiltsil.vehicle_model.state import NX, VehicleState

from . import fast_loop as fl
from . import sense_estimate as se
from .executor import MissionExecutor
from tiltsil.logs.flight_data import SAT_LEVEL, SLICES, FlightData, Summary, flight_figures
from .verdict import decide, path_segments
from .precheck import PreflightResult, preflight_check
from tiltsil.logs.flight_messages import PH_EVENTS, PH_MARGIN
from tiltsil.logs.recorder import worker
from tiltsil.logs.flight_log import TELEMETRY_FIELDS, FlightLog  # noqa: F401 (TELEMETRY_FIELDS: the /telemetry columns)

MARGIN_RATE_HZ = 10.0
#: offsets in the aux row of quaternion, setpoint quaternion, tilts, motor speed and tilt commands
_AUX_LAYOUT = (fl.AUX_QUAT, fl.AUX_QSP, fl.AUX_TILT, fl.AUX_SPEED_CMD, fl.AUX_TILT_CMD)
TAIL_S = 1.0  # keep flying this long after the last step
_O_EUL = SLICES["euler"].start
_C_AIRBORNE = SLICES["airborne"].start
_C_POS = SLICES["pos"].start
_C_VEL = SLICES["vel"].start
_C_CMD = SLICES["cmd_ratio"].start
_C_ATT_ERR = SLICES["att_err"].start
#: a saturation episode ends this long after the last tick with a rotor at its limit [us]; the
#: attitude error over that time is "what the attitude does next"
SAT_AFTER_US = 2_000_000


class _SaturationWatch:
    """Rotor-saturation episodes as mission events (``/mission/events`` and ``/log`` in the MCAP,
    ``FlightResult.events``): ``rotor_limit`` when a rotor's commanded thrust reaches
    ``SAT_LEVEL`` F_max (which rotors, the attitude error then); ``rotor_limit_end``
    :data:`SAT_AFTER_US` after the last such tick (episodes closer than that merge), with the
    rotors that were at the limit, for how long, and the attitude error at the start, its peak
    during the episode and its peak in the time after."""

    def __init__(self):
        self.events: list = []
        self._start_us: int | None = None
        self._last_us = 0
        self._rotors: set[int] = set()
        self._att0 = self._att_during = self._att_after = 0.0

    def tick(self, t: int, row, step_index: int) -> list:
        from .executor import MissionEvent

        out = []
        at = [i for i in range(4) if row[_C_CMD + i] >= SAT_LEVEL]
        att = float(row[_C_ATT_ERR])
        if at:
            if self._start_us is None:
                self._start_us, self._rotors, self._att0, self._att_during, self._att_after = t, set(), att, att, 0.0
                names = " ".join(f"F{i + 1}" for i in at)
                out.append(MissionEvent(t, step_index, "saturation", "rotor_limit",
                                        f"{names} at F_max (commanded {max(row[_C_CMD + i] for i in at):.3f}); attitude error {att:.2f} deg"))
            self._rotors.update(at)
            self._last_us = t
            self._att_during = max(self._att_during, att)
            self._att_after = 0.0
        elif self._start_us is not None:
            self._att_after = max(self._att_after, att)
            if t - self._last_us >= SAT_AFTER_US:
                out.append(self._end(t, step_index))
        self.events.extend(out)
        return out

    def run(self, t0: int, dt_us: int, rows: np.ndarray, step_index: int) -> list:
        """:meth:`tick` over ``len(rows)`` consecutive ticks (tick ``j`` at ``t0 + j dt_us``),
        tick by tick only where a rotor is at its limit or an episode may end; returns
        ``[(j, event)]``."""
        at_any = (rows[:, _C_CMD:_C_CMD + 4] >= SAT_LEVEL).any(axis=1)
        K = len(rows)
        if self._start_us is None and not at_any.any():
            return []
        out = []
        j = 0
        while j < K:
            if self._start_us is not None and not at_any[j]:
                nxt = np.flatnonzero(at_any[j:])
                m = j + int(nxt[0]) if len(nxt) else K
                i_end = max(j, -(-(self._last_us + SAT_AFTER_US - t0) // dt_us))  # first tick that may end the episode
                stop = min(m, i_end)
                self._fold_after(rows[j:stop, _C_ATT_ERR])
                j = stop
                if j >= m:
                    continue
            elif self._start_us is None:
                nxt = np.flatnonzero(at_any[j:])
                if not len(nxt):
                    break
                j += int(nxt[0])
            else:  # more ticks at the limit in an open episode: no event, only the books
                nxt = np.flatnonzero(~at_any[j:])
                m = j + int(nxt[0]) if len(nxt) else K
                at = rows[j:m, _C_CMD:_C_CMD + 4] >= SAT_LEVEL
                self._rotors.update(np.flatnonzero(at.any(axis=0)).tolist())
                self._last_us = t0 + (m - 1) * dt_us
                a = rows[j:m, _C_ATT_ERR]
                a = a[~np.isnan(a)]
                if len(a) and not math.isnan(self._att_during):
                    self._att_during = max(self._att_during, float(a.max()))
                self._att_after = 0.0
                j = m
                continue
            out.extend((j, ev) for ev in self.tick(t0 + j * dt_us, rows[j], step_index))
            j += 1
        return out

    def _fold_after(self, att: np.ndarray) -> None:
        """``_att_after = max(_att_after, a)`` for each ``a`` of ``att`` (Python's max: a NaN
        is never larger)."""
        a = att[~np.isnan(att)]
        if len(a) and not math.isnan(self._att_after):
            self._att_after = max(self._att_after, float(a.max()))

    def _end(self, t: int, step_index: int):
        from .executor import MissionEvent

        names = " ".join(f"F{i + 1}" for i in sorted(self._rotors))
        ev = MissionEvent(t, step_index, "saturation", "rotor_limit_end",
                          f"{names} at F_max from t = {self._start_us * 1e-6:.2f} to {self._last_us * 1e-6:.2f} s; attitude error "
                          f"{self._att0:.2f} deg at the start, peak {self._att_during:.2f} deg during, peak {self._att_after:.2f} deg in the "
                          f"{SAT_AFTER_US * 1e-6:g} s after")
        self._start_us = None
        return ev

    def finish(self, t: int, step_index: int) -> list:
        if self._start_us is None:
            return []
        ev = self._end(t, step_index)
        self.events.append(ev)
        return [ev]


@dataclass
class FlightResult:
    mission: Any
    summary: Summary
    data: FlightData
    preflight: PreflightResult
    events: list
    mcap_path: Path | None = None
    plot_paths: list = field(default_factory=list)
    true_vehicle: dict = field(default_factory=dict)  # the drawn TRUE parameters (``true.*``; empty: nominal)


class _MarginBatch:
    """In-flight envelope margin ``F_max/(m g) - chi(roll, pitch)``, sampled at 10 Hz and solved
    in batches of ``batch`` samples (~0.2 ms per attitude); results go to the data rows and
    ``/envelope``.

    A batch is solved in a worker thread while the flight goes on (the kernel,
    :func:`allocator.minmax.solve_max_seq_serial`, releases the GIL; the same values as
    :func:`allocator.feasibility.required_chi`, which the flight would otherwise wait ~4 ms
    for every 2 s of flight); its results are written by the flight's thread when the batch
    after next is submitted (``pipeline`` = 2 batches in flight: a compiled stretch of 4 s yields
    two batches at once, and the second must not wait for the first; a MAVLink flight, which
    reads the newest margin live, uses 1) and at :meth:`flush` -- fixed points of the tick
    sequence, so the log and the rows do not depend on thread timing."""

    def __init__(self, cfg, data: FlightData, rec, batch: int = 20, pipeline: int = 1):
        self.cfg = cfg
        self.limit = cfg.rotor.max_thrust_to_weight
        self.data, self.rec, self.batch, self.pipeline = data, rec, batch, max(1, int(pipeline))
        self._pending: list[tuple[int, int, float, float]] = []  # (row, time_us, roll, pitch)
        self._jobs: list[tuple] = []  # (future, samples, result dict), oldest first

    def add(self, row: int, time_us: int, roll: float, pitch: float) -> None:
        self._pending.append((row, time_us, roll, pitch))
        if len(self._pending) >= self.batch:
            self._submit()

    def _chi(self, samples, res: dict) -> None:
        """chi of the samples' attitudes: :func:`allocator.feasibility.required_chi` on this
        (worker) thread only."""
        from tiltsil.allocator.feasibility import required_chi

        try:
            p = np.array(samples)
            res["chi"] = required_chi(self.cfg, p[:, 2], p[:, 3], serial=True)
        except BaseException as e:  # re-raised by the flight's thread in _finish
            res["error"] = e

    def _submit(self) -> None:
        while len(self._jobs) >= self.pipeline:
            self._finish()
        samples, self._pending = self._pending, []
        res: dict = {}
        th = worker("envelope-margin").submit(self._chi, samples, res)
        self._jobs.append((th, samples, res))

    def _finish(self) -> None:
        """Wait for the oldest batch and write its results (rows and ``/envelope``)."""
        if not self._jobs:
            return
        th, samples, res = self._jobs.pop(0)
        th.result()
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
        while self._jobs:
            self._finish()


def _wind_model(mission):
    from tiltsil.vehicle_model.wind import ConstantWind, DrydenWind, TurbulentWind

    w = mission.wind
    if w.turbulence == "dryden":
        return DrydenWind(np.random.default_rng(w.seed), mean_ned=w.velocity_ned_m_s, w20_m_s=w.dryden_w20_m_s,
                          altitude_m=w.dryden_altitude_m, airspeed_m_s=w.dryden_airspeed_m_s)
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


#: the flight's verdict when the physics left finite numbers (see :class:`_Flight`)
DIVERGED = "diverged"
#: FlightData rows allocated up front (the buffer grows as the flight goes; memory follows
#: the flight's length, not ``duration_limit_s``)
_INITIAL_ROWS = 15_000  # 60 s at 250 Hz, 7.6 MB


class _Flight:
    """One in-process flight, in the order a reader follows it: :meth:`__init__` sets up the
    simulator, sensors, controller, executor and log; :meth:`run` is the loop (compiled
    stretches of ticks via :mod:`missions.fast_loop` where nothing can happen, one Python
    tick where the mission may change); :meth:`_book` keeps the per-tick books (mission phase,
    margins, log messages, progress); :meth:`result` decides the verdict and builds the
    summary."""

    def __init__(self, mission, out_dir, *, allocator, record: bool, stop_after_s, fast: bool, preflight=None):
        from tiltsil.autopilot.ekf_setup import Ekf
        from tiltsil.vehicle_model.sensors import SensorSuite
        from tiltsil.vehicle_model.simulator import Simulator

        self.mission = mission
        cfg = self.cfg = mission.vehicle
        rates = mission.rates
        self.ctrl_us = rate_to_period_us(rates.control_hz)
        self.rec_every = max(1, rate_to_period_us(rates.record_hz) // self.ctrl_us)
        self.sens_every = max(1, rate_to_period_us(rates.sensor_hz) // self.ctrl_us)
        self.margin_every = max(1, int(round(rates.control_hz / MARGIN_RATE_HZ)))
        rng_sim, rng_sens = (np.random.default_rng(s) for s in np.random.SeedSequence(mission.seed).spawn(2))
        self.pre = preflight if preflight is not None else preflight_check(mission)
        # the simulator flies the TRUE vehicle (a draw of the mission's [uncertainty], else the nominal
        # one); the controller, allocator and margins keep the nominal config
        true_cfg, self.true_vehicle = mission.true_vehicle()
        self.sim = Simulator(true_cfg, rng=rng_sim, wind=_wind_model(mission), physics_rate_hz=rates.physics_hz)
        self.sensors = SensorSuite(cfg, rng_sens)
        self.ctrl = FullPoseController(cfg, allocator=allocator)
        self.exe = MissionExecutor(mission.steps, setpoints=getattr(mission, "setpoints", "offboard"), position_control=cfg.position_control)
        self.geom = geometry_from_config(cfg)
        self.fmax, self.kf = cfg.max_thrust_n, cfg.kf
        self.settle_us = s_to_us(effective_settle_s(mission))
        limit_s = mission.duration_limit_s if stop_after_s is None else min(stop_after_s, mission.duration_limit_s)
        self.limit_us = s_to_us(limit_s)
        self.data = FlightData(capacity=int(min(self.limit_us // self.ctrl_us + 2, _INITIAL_ROWS)))
        self.rec = None
        if record and out_dir is not None:
            self.rec = FlightLog(Path(out_dir) / f"{mission.name}.mcap", mission, self.geom, epoch_us=self.sensors.utc_epoch_us,
                                 control_period_us=self.ctrl_us, record_every=self.rec_every)
        self.margins = _MarginBatch(cfg, self.data, self.rec, pipeline=2)
        self.saturation = _SaturationWatch()
        self.fast = bool(fast) and self.ctrl.compiled and self.sim.wind_position_free
        self.phase = "pre"  # pre -> air (after the first take-off completes) -> landing
        self.crashed = False
        self.diverged_at_us: int | None = None
        self.n_events = 0
        self.done_at_us: int | None = None
        self.k = 0  # control ticks run
        self.next_progress = 0
        self.aux = np.empty((STRETCH_TICKS, fl.NAUX))
        self.wall_s = 0.0
        # the compiled loop's fixed arguments, made once
        x, u, prm, dt, ground, _, wconst, wsteps, wmax, amax, wrap = self.sim.loop_handle()
        steps = self.ctrl_us // self.sim.period_us
        self._rp = np.array([self.ctrl_us, steps, wsteps, -(-steps // wsteps), 1 if wconst else 0, 1 if ground else 0, fl.PHASE_PRE,
                             self.settle_us, 1 if wrap else 0], dtype=np.int64)
        self._wind_const = wconst
        self._sim_args = (x, u, prm, dt)
        self._lim = (wmax, amax)
        self._res = np.zeros(6, dtype=np.int64)
        self._sfo = np.empty(3)
        # ---- sensing and estimation (missions.sense_estimate; the same kernel in both paths)
        self.use_ekf = mission.estimator == "ekf"
        self.ekf = Ekf.for_vehicle(cfg, self.sensors.mag_field_ned_gauss)
        self._sens = self.sensors.kernel_args()
        self._ekfa = self.ekf.kernel_args()
        self.so = self.sensors.out
        self.xe = np.empty(NX)  # the state the executor and controller see (estimate or truth)
        self.er = np.zeros(se.NER)
        self.eacc = np.zeros(se.NEA)
        self.srows = np.empty((STRETCH_TICKS, len(self.so)))
        self.erows = np.empty((STRETCH_TICKS, se.NER))
        self._sense()

    # ------------------------------------------------------------------ the loop
    def _sense(self) -> None:
        """Sensors and estimate at the simulator's current time (after its physics)."""
        sim = self.sim
        x = self._sim_args[0]
        se.sense_and_estimate(sim.time_us, x, sim.state.specific_force_frd, *self._sens, self.so, self.use_ekf, *self._ekfa, self.xe, self.er,
                              self.eacc)

    def _end_us(self) -> int:
        """Sim time at which the loop stops (the limit, or the tail after the last step)."""
        end = self.limit_us
        if self.done_at_us is not None:
            end = min(end, self.done_at_us + s_to_us(TAIL_S))
        return end

    def run(self, progress, stop_event) -> None:
        sim = self.sim
        seg = None  # the executor's segment while compiled stretches run (None: re-read)
        while True:
            if stop_event is not None and stop_event.is_set():
                raise KeyboardInterrupt
            t = sim.time_us
            end = self._end_us()
            if t >= end:
                break
            if self.fast and self.k > 0:
                if seg is None:
                    seg = self.exe.quiet_segment()
                if seg is not None:
                    n = min(STRETCH_TICKS, -(-(end - t) // self.ctrl_us))
                    ran, reason = self._compiled_ticks(n, seg, progress)
                    if reason == fl.REASON_DIVERGED:
                        break
                    if reason == fl.REASON_N:
                        continue
                    self.exe.apply_quiet(seg[0], seg[1])
                    seg = None
            self._python_tick(progress)
            seg = None
            if self.diverged_at_us is not None:
                break
        self.margins.flush()
        for ev in self.saturation.finish(sim.time_us, self.exe.step_index):
            if self.rec is not None:
                self.rec.event(ev)

    def _python_tick(self, progress) -> None:
        """One tick as the executor, controller and simulator objects compute it."""
        sim, exe = self.sim, self.exe
        st = sim.state
        t = st.time_us
        est = VehicleState.from_vector(t, self.xe, st.on_ground, st.specific_force_frd)  # what the autopilot knows
        info = exe.update(est)
        out = self.ctrl.update(t, est, info.setpoint)
        sim.command(out.motor_speed_rad_s, out.tilt_rad)
        if len(exe.events) > self.n_events:
            self._on_events(exe.events[self.n_events :])
            self.n_events = len(exe.events)
        on_ground = st.on_ground
        if self.phase == "air" and on_ground:
            self.crashed = True
        if self.done_at_us is None and exe.done:
            self.done_at_us = t
        airborne = self.phase != "pre" and not on_ground
        a = out.allocation
        sp = info.setpoint
        since = info.attitude_constant_since_us
        row = self.data.row()
        fl.fill_row(
            row, fl.ROW_OFFSETS, t * 1e-6, st.position_ned, sp.position_ned, st.velocity_ned, st.quat, sp.quat, info.euler_ref_rad,
            st.rotor_speed_rad_s, self.kf, a.thrust_n, self.fmax, st.tilt_rad, out.tilt_rad, out.wrench_frd, a.achieved_wrench,
            out.force_disturbance_ned, out.moment_disturbance_frd, SAT_LEVEL, a.demand_ratio, a.saturated,
            airborne and since is not None and t >= since + self.settle_us, airborne and info.waypoint_reached_since_us is not None,
            airborne, info.step_index,
        )
        aux = self.aux[0]
        aux[fl.AUX_QUAT : fl.AUX_QUAT + 4] = st.quat
        aux[fl.AUX_QSP : fl.AUX_QSP + 4] = sp.quat
        aux[fl.AUX_TILT : fl.AUX_TILT + 4] = st.tilt_rad
        aux[fl.AUX_SPEED_CMD : fl.AUX_SPEED_CMD + 4] = out.motor_speed_rad_s
        aux[fl.AUX_TILT_CMD : fl.AUX_TILT_CMD + 4] = out.tilt_rad
        ri = self.data.n - 1
        self._book(t, ri, self.data.raw[ri:ri + 1], self.aux[:1], self.so[None, :], self.er[None, :], info.step_index, info.step_kind, progress)
        sim.advance(self.ctrl_us)
        if not sim.state_finite:
            self.diverged_at_us = t
        else:
            self._sense()

    def _compiled_ticks(self, n: int, seg, progress) -> tuple[int, int]:
        """Up to ``n`` quiet ticks in one :func:`missions.fast_loop.run_ticks` call; returns
        (ticks run, reason)."""
        sim, data = self.sim, self.data
        sf, si, kind = seg
        t0 = sim.time_us
        x, u, prm, dt = self._sim_args
        wind = _NO_WIND if self._wind_const else sim.wind_samples(t0, n, self.ctrl_us)[0]
        cp, cs, al = self.ctrl.loop_handle()
        rp, res, sfo = self._rp, self._res, self._sfo
        rp[fl.RP_PHASE] = _PHASES[self.phase]
        row0 = data.reserve(n)
        td, last = fl.run_ticks(n, t0, x, u, prm, dt, sim.on_ground, sfo, wind, rp, cp, cs, self.ctrl.last_time_us, *al, *self._lim, sf, si,
                                data.raw, row0, fl.ROW_OFFSETS, self.fmax, SAT_LEVEL, self.aux, res, *self._sens, self.so, self.use_ekf,
                                *self._ekfa, self.xe, self.er, self.eacc, self.srows, self.erows)
        ran, reason = int(res[fl.R_TICKS]), int(res[fl.R_REASON])
        if not self._wind_const:
            sim.wind_used(ran)
        data.n = row0 + ran
        if ran:
            self.ctrl.set_last_time(last)
            sim.loop_done(t0 + ran * self.ctrl_us, bool(res[fl.R_GROUNDED]), sfo, td if res[fl.R_TOUCHDOWN] else None, int(res[fl.R_BAD]))
        if res[fl.R_CRASHED]:
            self.crashed = True
        if ran:
            self._book(t0, row0, data.raw[row0:row0 + ran], self.aux[:ran], self.srows[:ran], self.erows[:ran], int(si[fl.SI_STEP]), kind, progress)
        if reason == fl.REASON_DIVERGED:
            self.diverged_at_us = t0 + max(ran - 1, 0) * self.ctrl_us
        return ran, reason

    # ------------------------------------------------------------------ bookkeeping
    def _on_events(self, events) -> None:
        for ev in events:
            if ev.event == "done" and ev.kind == "takeoff" and self.phase == "pre":
                self.phase = "air"
            if ev.event == "start" and ev.kind == "land":
                self.phase = "landing"
            if self.rec is not None:
                self.rec.event(ev)

    def _book(self, t0: int, ri0: int, rows, aux, srows, erows, step_index: int, step_kind: str, progress) -> None:
        """After ``K = len(rows)`` ticks from ``t0`` (tick ``j``'s row ``rows[j]`` is data row
        ``ri0 + j``; ``aux``, ``srows``, ``erows``: its aux numbers, sensor output and estimate
        record): saturation events, margin samples, log messages (in the order a per-tick
        booking writes them: :meth:`logs.flight_log.FlightLog.stretch`), progress."""
        K = len(rows)
        k0, dt, rec = self.k, self.ctrl_us, self.rec
        actions = []
        for j, ev in self.saturation.run(t0, dt, rows, step_index):
            if rec is not None:
                actions.append((10 * j + PH_EVENTS, partial(rec.event, ev)))
        me = self.margin_every
        js = np.arange((-k0) % me, K, me)
        for j in js[rows[js, _C_AIRBORNE] > 0.5].tolist():
            actions.append((10 * j + PH_MARGIN, partial(self.margins.add, ri0 + j, t0 + j * dt, float(rows[j, _O_EUL]), float(rows[j, _O_EUL + 1]))))
        if rec is not None:
            rec.stretch(k0, t0, rows, aux, srows, erows, use_ekf=self.use_ekf, sens_every=self.sens_every, aux_layout=_AUX_LAYOUT,
                        gps_of=self._gps_of).run(actions)
        else:
            for _, act in actions:
                act()
        self.k = k0 + K
        if progress is not None:
            t_last = t0 + (K - 1) * dt
            while t_last >= self.next_progress:
                t = max(t0, t0 + -(-(self.next_progress - t0) // dt) * dt)  # the first tick at or after it
                progress(t * 1e-6, self.limit_us * 1e-6, step_kind)
                self.next_progress = t + US_PER_S

    def _gps_of(self, t: int, so: np.ndarray):
        return self.sensors.to_sample(t, so).gps

    # ------------------------------------------------------------------ verdict
    def _estimation_figures(self) -> dict:
        """What the controller flew on, and (EKF) the estimation errors and counters."""
        if not self.use_ekf:
            return {"estimator": "truth"}
        return {"estimator": "ekf", **se.error_figures(self.eacc), "ekf_counts": self.ekf.counts(), "ekf_ready": self.ekf.ready}

    def result(self) -> FlightResult:
        mission, cfg, exe, sim = self.mission, self.cfg, self.exe, self.sim
        flight_s = sim.time_us * 1e-6
        fig = flight_figures(self.data, self.ctrl_us * 1e-6, *_segments_of(mission, self.data), settle_s=self.settle_us * 1e-6)
        failures = list(exe.failures)
        if self.diverged_at_us is None and not exe.done:
            failures.append(f"mission not finished within {self.limit_us * 1e-6:g} s (at steps[{exe.step_index}])")
        verdict, reasons = decide(fig, mission.verdict, failures, self.crashed)
        if self.diverged_at_us is not None:
            verdict = DIVERGED
            reasons = [f"physics diverged (state not finite) at t = {self.diverged_at_us * 1e-6:.3f} s"] + reasons
        summary = Summary(
            mission=mission.name,
            vehicle=cfg.name,
            seed=mission.seed,
            verdict=verdict,
            verdict_reasons=reasons,
            preflight_feasible=self.pre.feasible,
            preflight_feasible_in_wind=self.pre.feasible_in_wind,
            preflight_margin_min=self.pre.margin_min,
            preflight_margin_wind_min=self.pre.margin_wind_min,
            flight_time_s=flight_s,
            wall_time_s=self.wall_s,
            realtime_factor=flight_s / self.wall_s if self.wall_s > 0 else float("inf"),
            steps_completed=sum(1 for e in exe.events if e.event == "done"),
            steps_total=len(mission.steps),
            failures=failures,
            attitude_settle_s=self.settle_us * 1e-6,
            **fig,
            **self._estimation_figures(),
        )
        events = sorted(list(exe.events) + self.saturation.events, key=lambda e: e.time_us)  # stable: same-time order kept
        return FlightResult(mission=mission, summary=summary, data=self.data, preflight=self.pre, events=events,
                            true_vehicle=dict(self.true_vehicle))


def _segments_of(mission, data) -> tuple:
    """``(segments,)`` for :func:`logs.flight_data.flight_figures`: the mission's straight paths
    from the first row's position (the executor's start point); ``(None,)`` without rows."""
    return (path_segments(mission, data["pos"][0]),) if data.n else (None,)


_PHASES = {"pre": fl.PHASE_PRE, "air": fl.PHASE_AIR, "landing": fl.PHASE_LANDING}
#: most control ticks per compiled call (the size of the per-tick buffers: 4 s at 250 Hz)
STRETCH_TICKS = 1000
_NO_WIND = np.zeros((0, 3))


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
    fast: bool = True,
    preflight: PreflightResult | None = None,
) -> FlightResult:
    """Fly ``mission`` (a :class:`missions.schema.Mission`) in-process and return the result.

    ``out_dir``: where ``<name>.mcap`` and the PNGs go (None: nothing is written).
    ``allocator``: injected into the controller (default ``allocator.runtime.Allocator``; an
    injected one runs every tick in Python).
    ``progress(sim_s, limit_s, step_kind)`` is called about once per simulated second.
    ``stop_after_s``: end the flight at this sim time (tests, benchmarks).
    ``stop_event``: a ``threading.Event``; when set (by a signal handler) the loop stops at the
    next tick boundary and raises ``KeyboardInterrupt`` from Python code, so the log is
    finished cleanly (a handler raising inside a compiled kernel would corrupt the call).
    ``fast``: run the quiet stretches compiled (:mod:`missions.fast_loop`; the same flight
    bit for bit); False runs every tick in Python (the reference the tests compare with).
    ``preflight``: this mission's :func:`missions.precheck.preflight_check` result if the caller
    has it already (campaigns: the same for every seed), else it is computed.
    A flight whose physics leaves finite numbers ends with verdict ``"diverged"``."""
    f = _Flight(mission, out_dir, allocator=allocator, record=record, stop_after_s=stop_after_s, fast=fast, preflight=preflight)
    rec = f.rec
    wall0 = time.perf_counter()
    compile0 = compile_seconds()  # a cold cache's numba compile is not flight time
    try:
        if rec is not None:
            rec.write("/preflight", 0, f.pre.to_dict())
        f.run(progress, stop_event)
    except KeyboardInterrupt:
        if rec is not None:
            rec.close("interrupted", f"KeyboardInterrupt at sim t = {f.sim.time_us * 1e-6:.3f} s")
        raise
    except BaseException as e:
        if rec is not None:
            rec.close("error", f"{type(e).__name__}: {e}")
        raise
    f.wall_s = time.perf_counter() - wall0 - (compile_seconds() - compile0)
    result = f.result()
    if rec is not None:
        rec.write("/summary", f.sim.time_us, dict(result.summary.__dict__))  # non-finite figures -> "nan"/"inf"/"-inf"
        status = "finished" if f.diverged_at_us is None else DIVERGED
        result.mcap_path = rec.close(status, result.summary.verdict_reasons[0] if f.diverged_at_us is not None else "")
    if plots and out_dir is not None:
        from tiltsil.logs.plots import make_plots

        result.plot_paths = make_plots(f.data, Path(out_dir), mission.name, title=f"{mission.name} ({f.cfg.name})", limit=f.cfg.rotor.max_thrust_to_weight,
                                       segments=_segments_of(mission, f.data)[0])
    return result
