"""``Autopilot``: the built-in controller behind PX4's two faces.

One thread, one ``select`` loop over the simulator TCP socket and the UDP endpoints:

* GCS datagrams are handled as they arrive (every command ACKed at once, in or out of a step);
* each HIL_SENSOR is one control step at its ``time_usec``: estimator -> commander -> the paper's
  controller (``autopilot.controller.FullPoseController``) -> ``vehicle_model.actuator_map`` ->
  exactly one HIL_ACTUATOR_CONTROLS, then the telemetry due at that sim time.

**One fault boundary per tick.** Every stage of the step (:data:`STAGES`: the estimator, the
commander and what it runs -- AUTO.MISSION, RTL, offboard --, the AUTO setpoint shaping, the
controller, the allocator / actuator map, the GCS streams, the live-view observer, the trace) runs inside its own ``try``; the step always answers
HIL_ACTUATOR_CONTROLS. A failed stage is counted (``stage_failures`` in the JSON stats), told in
a STATUSTEXT ("Failsafe: <stage> error, Hold") and, for a flight stage, is PX4's failsafe: Hold at
the current position, Land on a repeat within 2 s (:meth:`Commander.controller_failure`). If the
commander itself cannot run, the runner flies its own emergency setpoint (hold 2 s, then descend
at ``MPC_LAND_SPEED``, motors off on the ground). A failure of the GCS streams, the observer or the trace is
counted and told only: to the vehicle it is a data-link loss, whose PX4 default action
(``NAV_DLL_ACT`` 0) is none.

**Simulator first, GCS on a budget.** When the simulator socket and GCS sockets are readable
together the simulator is served first; GCS input gets at most ``GCS_BUDGET_PER_STEP`` messages
per HIL_SENSOR step (and per loop pass before the lockstep starts). What exceeds the budget is
read and dropped, counted in ``gcs_dropped`` (``GcsLink.poll``), so a flood can neither starve the
lockstep nor queue stale commands.

Messages that arrive in the same read as a HIL_SENSOR are applied before it is answered (the
bridge sends a step's HIL_SENSOR / HIL_GPS / HIL_STATE_QUATERNION together), so the state used is
the one of the step being answered.
"""

from __future__ import annotations

import gc
import selectors
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from tiltsil.clock import s_to_us, us_to_s
from tiltsil.config import VehicleConfig
from tiltsil.vehicle_model.actuator_map import control_from_motor_speed, control_from_tilt, tilt_max_rad

from .commander import FAILSAFE_ESCALATE_US, Commander
from .estimate import Estimator
from .gcs_link import GcsLink
from .params import ParamStore
from .sim_link import SimLink, SimLinkClosed
from tiltsil.bridge.mavlink_io import Parser

from pymavlink.dialects.v20 import common as _mavlink2

#: simulator messages decoded without a pymavlink object per frame (the step's hot set)
SIM_LIGHT_IDS = (_mavlink2.MAVLINK_MSG_ID_HIL_SENSOR, _mavlink2.MAVLINK_MSG_ID_HIL_GPS,
                 _mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION)


#: the stages of one tick, each inside the fault boundary (module doc)
STAGES = ("estimator", "commander", "auto_mission", "rtl", "offboard", "setpoint_shaping", "controller", "allocator",
          "gcs_streams", "observer", "trace")
#: stages whose failure is no flight failsafe (a telemetry failure is a data-link loss: NAV_DLL_ACT 0)
TELEMETRY_STAGES = ("gcs_streams", "observer", "trace")
#: GCS messages handled per HIL_SENSOR step (5 000/s at 250 Hz: MAVSDK's offboard stream at
#: 50 Hz, heartbeats and a mission transfer need a few hundred); the rest is dropped and counted
GCS_BUDGET_PER_STEP = 20


@dataclass
class Ports:
    instance: int = 0
    sim_host: str = "127.0.0.1"
    sim_port: int | None = None  # 4560 + i
    bind_host: str = "127.0.0.1"
    target_host: str = "127.0.0.1"
    mavsdk_port: int | None = None  # remote, 14540 + i
    mavsdk_local_port: int | None = None  # 14580 + i
    qgc_port: int | None = 14550  # remote; 0 disables the GCS link
    qgc_local_port: int | None = None  # 18570 + i

    def resolved(self) -> "Ports":
        i = self.instance
        return Ports(
            instance=i, sim_host=self.sim_host, sim_port=self.sim_port or 4560 + i, bind_host=self.bind_host,
            target_host=self.target_host, mavsdk_port=self.mavsdk_port or 14540 + i,
            mavsdk_local_port=self.mavsdk_local_port or 14580 + i, qgc_port=self.qgc_port,
            qgc_local_port=self.qgc_local_port or 18570 + i,
        )


@dataclass
class TracePoint:
    time_us: int
    position_ned: np.ndarray
    velocity_ned: np.ndarray
    quat: np.ndarray
    mode: str
    armed: bool


@dataclass
class RunStats:
    sensor_steps: int = 0
    answered: int = 0
    control_steps: int = 0
    sim_connected: bool = False
    sim_disconnected: bool = False
    first_time_us: int | None = None
    last_time_us: int | None = None
    non_monotonic: int = 0
    errors: list[str] = field(default_factory=list)
    max_step_wall_s: float = 0.0  # longest HIL_SENSOR -> HIL_ACTUATOR_CONTROLS processing (wall)
    max_step_at_us: int | None = None
    slow_steps: int = 0  # steps that took > 50 ms of wall time
    # per-step wall-time split (perf_counter_ns): read+decode+estimate+control+send of the
    # answer (what the simulator waits for), and the work after the answer went out (telemetry,
    # trace), which overlaps with the simulator's next physics step
    answer_ns: int = 0  # bytes read -> answer packed
    send_ns: int = 0  # the send() call (on loopback it runs the TCP stack for both ends)
    after_ns: int = 0
    first_sensor_wall_ns: int | None = None
    last_sensor_wall_ns: int | None = None
    gc_collections: int = 0  # full (generation 2) collections during the run
    gc_max_ms: float = 0.0
    controller_failures: int = 0  # updates that raised or gave a non-finite output (failsafe)
    stage_failures: dict = field(default_factory=dict)  # stage -> count (the tick's fault boundary)
    emergency_steps: int = 0  # steps flown on the runner's emergency setpoint (commander down)
    sim_reconnects: int = 0  # simulator connections that closed before the first HIL_SENSOR


_ZERO4 = np.zeros(4)
_ZERO4.flags.writeable = False
_ZERO16 = np.zeros(16)
_ZERO16.flags.writeable = False


_ZEROS8 = [0.0] * 8


def _controls_of(cfg: VehicleConfig, omega, alpha) -> np.ndarray:
    """The 16 HIL_ACTUATOR_CONTROLS values of rotor speeds ``omega`` and tilts ``alpha``:
    ``control_from_motor_speed`` in 0-3, ``control_from_tilt`` in 4-7 (``vehicle_model.
    actuator_map``), bit for bit -- the same numpy division and wrap, the clip in Python floats
    (np.clip's ``lo if x < lo else hi if x > hi else x``) -- with one array built instead of
    five; FloatingPointError when a value is not finite."""
    u = (np.asarray(omega, dtype=float) / cfg.rotor.max_speed_rad_s).tolist()
    a = np.asarray(alpha, dtype=float)
    v = (np.arctan2(np.sin(a), np.cos(a)) / tilt_max_rad(cfg)).tolist()
    if type(u) is not list or type(v) is not list or len(u) != 4 or len(v) != 4:  # not 4 + 4: as before
        controls = np.zeros(16)
        controls[0:4] = control_from_motor_speed(cfg, omega)
        controls[4:8] = control_from_tilt(cfg, alpha)
        if not np.all(np.isfinite(controls)):
            raise FloatingPointError("non-finite actuator output")
    else:
        vals = [0.0 if x < 0.0 else 1.0 if x > 1.0 else x for x in u] + [-1.0 if x < -1.0 else 1.0 if x > 1.0 else x for x in v]
        for x in vals:
            if x - x != 0.0:  # NaN (inf is clipped, as np.clip does)
                raise FloatingPointError("non-finite actuator output")
        controls = np.array(vals + _ZEROS8)
    return controls


def _default_controller_factory(cfg: VehicleConfig):
    from .controller import FullPoseController

    return FullPoseController(cfg)


class Autopilot:
    def __init__(self, cfg: VehicleConfig, ports: Ports | None = None,
                 controller_factory: Callable[[VehicleConfig], object] | None = None,
                 speed_factor: float = 1.0, trace_every: int = 0, log: Callable[[str], None] | None = None, estimator: str = "ekf"):
        self.cfg = cfg
        self.ports = (ports or Ports()).resolved()
        self.sysid = self.ports.instance + 1
        self.params = ParamStore(cfg)
        self.params.set("MAV_SYS_ID", self.sysid)
        if speed_factor and speed_factor != 1.0:  # as PX4's rcS does for PX4_SIM_SPEED_FACTOR
            self.params.set("COM_OF_LOSS_T", float(self.params["COM_OF_LOSS_T"]) * speed_factor)
        self.estimator = Estimator(mode=estimator, cfg=cfg)  # "ekf": EKF on HIL_SENSOR/HIL_GPS (ekf15)
        self.commander = Commander(self.params)
        from .auto_shaping import AutoShaper

        self._auto_shaper = AutoShaper(cfg, self.params)
        self._controller_factory = controller_factory or _default_controller_factory
        self.controller = None  # built when first needed (the allocator may be costly to set up)
        self._gains_dirty = True
        self.params.subscribe(self._on_param)
        p = self.ports
        eps = [("mavsdk", p.bind_host, p.mavsdk_local_port, p.target_host, p.mavsdk_port)]
        if p.qgc_port:
            eps.append(("qgc", p.bind_host, p.qgc_local_port, p.target_host, p.qgc_port))
        self._log = log or (lambda s: None)
        self.gcs = GcsLink(self.commander, self.estimator, self.params, sysid=self.sysid, endpoints=eps, log=self._log)
        self.sim = SimLink(p.sim_host, p.sim_port, sysid=self.sysid)
        # the lockstep step's messages as light tuples (bridge.mavlink_io.LightMessage): the
        # estimator reads their fields only; same framing, CRC checks and faults as before
        self.sim.parser = Parser(light=SIM_LIGHT_IDS)

        from .auto_mission import AutoMission  # AUTO.MISSION flies the uploaded mission

        self.commander.auto = AutoMission(self.params, self.gcs.missions)
        self.commander.auto.origin_fn = lambda: self.estimator.origin
        self.commander.origin_fn = lambda: self.estimator.origin
        self.stats = RunStats()
        self.trace: list[TracePoint] = []
        self.trace_every = trace_every
        self._stop = threading.Event()
        self._was_flying = False
        self._pending_sensor = None
        self._answer_sent_ns = 0
        self._answer_ready_ns = 0
        self._gc_t0: float | None = None
        self._log = log or (lambda s: None)
        self._wake_r, self._wake_w = None, None
        self._last_controls: np.ndarray | None = None
        self._emergency: list | None = None  # [t0, position, yaw, ramp_z, ground_since] (commander down)
        self._stage_log_n = 0
        self.gcs_budget_per_step = GCS_BUDGET_PER_STEP
        self._gcs_left = GCS_BUDGET_PER_STEP
        self._gcs_refill_ns = 0
        #: called every control step with (time_us, estimate, setpoint, outputs): the live view
        #: (``--foxglove``); inside the fault boundary (a stage of its own, telemetry)
        self.observer: Callable | None = None

    # ------------------------------------------------------------------ control
    def stop(self) -> None:
        """Ask :meth:`run` to return (thread-safe, signal-safe)."""
        self._stop.set()
        if self._wake_w is not None:
            try:
                self._wake_w.send(b"x")
            except OSError:
                pass

    def _on_param(self, name: str, value) -> None:
        if self.params.is_gain(name):
            self._gains_dirty = True

    # ------------------------------------------------------------------ the step
    def _on_sensor(self, msg, t_read_ns: int | None = None) -> None:
        w0 = time.perf_counter_ns()
        self._gcs_left = self.gcs_budget_per_step  # GCS input budget of this step (module doc)
        self._gcs_refill_ns = w0
        try:
            self._on_sensor_inner(msg)
        finally:
            w1 = time.perf_counter_ns()
            st = self.stats
            dt = (w1 - w0) * 1e-9
            if dt > st.max_step_wall_s:
                st.max_step_wall_s = dt
                st.max_step_at_us = int(msg.time_usec)
            if dt > 0.05:
                st.slow_steps += 1
            sent = self._answer_sent_ns or w1
            ready = self._answer_ready_ns or sent
            st.answer_ns += ready - (w0 if t_read_ns is None else t_read_ns)
            st.send_ns += sent - ready
            st.after_ns += w1 - sent
            if st.first_sensor_wall_ns is None:
                st.first_sensor_wall_ns = w0
            st.last_sensor_wall_ns = w1

    def _on_sensor_inner(self, msg) -> None:
        t = int(msg.time_usec)
        st = self.stats
        if st.last_time_us is not None and t <= st.last_time_us:
            st.non_monotonic += 1
        if st.first_time_us is None:
            st.first_time_us = t
        st.last_time_us = t
        st.sensor_steps += 1
        try:
            self.estimator.on_hil_sensor(msg, armed=self.commander.armed)
        except Exception as e:  # noqa: BLE001 - the fault boundary (module doc)
            self._stage_failure("estimator", t, e)
        self._control_step(t)

    def _control_step(self, t: int) -> None:
        cmd, est = self.commander, self.estimator
        try:
            sp = cmd.step(t, est.state)
            self._emergency = None
        except Exception as e:  # noqa: BLE001 - the fault boundary (module doc)
            sp = self._commander_failed(t, e)
        if est.have_state and self._emergency is None:  # PX4's per-mode setpoint shaping (AUTO:
            try:  # FlightTaskAuto; OFFBOARD: as is)
                sp = self._auto_shaper.apply(t, cmd, est.state, sp)
            except Exception as e:  # noqa: BLE001 - the fault boundary: the unshaped setpoint this step
                self._stage_failure("setpoint_shaping", t, e)
                try:
                    self._auto_shaper.reset()
                except Exception:  # noqa: BLE001
                    pass
        if cmd.flying and not self._was_flying:
            try:
                if self._gains_dirty or self.controller is None:
                    self.controller = self._controller_factory(self.params.controller_config(self.cfg))
                    self._gains_dirty = False
                self.controller.reset()
            except Exception as e:  # noqa: BLE001
                self._stage_failure("controller", t, e)
        self._was_flying = cmd.flying
        outputs = self.gcs.outputs
        if cmd.armed and sp is not None and est.have_state and self.controller is not None:
            _w = time.perf_counter()
            out, controls = self._safe_update(t, sp)
            _w = time.perf_counter() - _w
            if _w > 0.05:  # the bridge's default lockstep bound is 100 ms of wall time
                self._log(f"slow controller update: {_w * 1e3:.0f} ms of wall time at sim t = {t * 1e-6:.3f} s")
            self._answer_ready_ns = time.perf_counter_ns()
            self.sim.send_actuators(t, controls, cmd.armed)
            self._answer_sent_ns = time.perf_counter_ns()
            try:
                if out is not None:
                    th = getattr(out.allocation, "thrust_n", None)
                    outputs.thrust_n = np.asarray(self.cfg.kf * out.motor_speed_rad_s ** 2 if th is None else th, float)
                    outputs.tilt_rad = np.asarray(out.tilt_rad, float)
                outputs.controls = controls
                outputs.rate_sp = getattr(out, "rate_setpoint_frd", None)  # ATTITUDE_TARGET (gcs_streams)
            except Exception as e:  # noqa: BLE001
                self._stage_failure("gcs_streams", t, e)
            self.stats.control_steps += 1
        else:
            self._answer_ready_ns = time.perf_counter_ns()
            self.sim.send_actuators(t, _ZERO16, cmd.armed)
            self._answer_sent_ns = time.perf_counter_ns()
            if outputs.controls is not _ZERO16:
                outputs.thrust_n, outputs.tilt_rad, outputs.controls = _ZERO4, _ZERO4, _ZERO16
        self.stats.answered += 1
        try:
            self.gcs.tick(t)
        except Exception as e:  # noqa: BLE001
            self._stage_failure("gcs_streams", t, e)
        if self.observer is not None and est.have_state:
            try:
                self.observer(t, est.state, sp, outputs)
            except Exception as e:  # noqa: BLE001
                self._stage_failure("observer", t, e)
        if self.trace_every and est.have_state and self.stats.sensor_steps % self.trace_every == 0:
            try:
                s = est.state
                self.trace.append(TracePoint(t, s.position_ned.copy(), s.velocity_ned.copy(), s.quat.copy(),
                                             cmd.mode_name, cmd.armed))
            except Exception as e:  # noqa: BLE001
                self._stage_failure("trace", t, e)

    # ------------------------------------------------------------------ the fault boundary
    def _stage_failure(self, stage: str, t: int, e: BaseException, failsafe: bool = True) -> None:
        """Count, log (rate-limited), tell (STATUSTEXT) and, for a flight stage, fail safe."""
        st = self.stats
        st.stage_failures[stage] = st.stage_failures.get(stage, 0) + 1
        st.errors.append(f"{stage} at {t}: {type(e).__name__}: {e}")
        del st.errors[:-100]
        self._stage_log_n += 1
        if self._stage_log_n <= 10 or self._stage_log_n % 1000 == 0:
            self._log(f"{stage} failure at sim t = {t * 1e-6:.3f} s ({type(e).__name__}: {e}); "
                      f"{sum(st.stage_failures.values())} stage failures so far")
        telemetry = stage in TELEMETRY_STAGES
        try:
            from pymavlink.dialects.v20 import common as M

            self.gcs.statustext(f"Failsafe: {stage} error" + ("" if telemetry else ", Hold"),
                                M.MAV_SEVERITY_CRITICAL, kind=f"stage:{stage}")
        except Exception:  # noqa: BLE001 - the GCS link may be the failing stage
            pass
        if failsafe and not telemetry:
            try:
                self.commander.controller_failure(t, self.estimator.state, f"{stage}: {type(e).__name__}")
            except Exception:  # noqa: BLE001 - the commander is down: _commander_failed flies on
                pass

    def _commander_failed(self, t: int, e: BaseException):
        """``Commander.step`` raised: fail safe (Hold) and ask it again once; if it cannot run
        at all, the runner's emergency setpoint (hold 2 s, then land) keeps the vehicle flying."""
        self._stage_failure(getattr(self.commander, "stage", "commander"), t, e)
        cmd = self.commander
        try:
            sp = cmd.step(t, self.estimator.state)
            self._emergency = None
            return sp
        except Exception:  # noqa: BLE001
            pass
        self.stats.emergency_steps += 1
        return self._emergency_setpoint(t)

    def _emergency_setpoint(self, t: int):
        """Hold where the vehicle is for ``FAILSAFE_ESCALATE_US``, then descend at
        ``MPC_LAND_SPEED`` (the setpoint 0.5 m below the vehicle at most); 1 s on the ground ->
        disarmed (motors off). From the estimate only: nothing of the commander is used."""
        from tiltsil.frames import euler_to_quat, quat_to_euler
        from tiltsil.setpoint import PoseSetpoint

        s = self.estimator.state
        cmd = self.commander
        if self._emergency is None:
            yaw = float(quat_to_euler(s.quat)[2])
            self._emergency = [t, np.array(s.position_ned, dtype=float), yaw, float(s.position_ned[2]), None, t]
        t0, pos, yaw, ramp, ground_since, t_last = self._emergency
        self._emergency[5] = t
        if not cmd.armed:
            return None
        if t - t0 >= FAILSAFE_ESCALATE_US:
            v = float(self.params["MPC_LAND_SPEED"])
            ramp = min(ramp + v * us_to_s(max(0, t - t_last)), float(s.position_ned[2]) + 0.5)
            self._emergency[3] = ramp
            if s.on_ground:
                ground_since = t if ground_since is None else ground_since
                self._emergency[4] = ground_since
                if t - ground_since >= s_to_us(1.0):
                    cmd.armed = False
                    cmd.flying = False
                    return None
            else:
                self._emergency[4] = None
        return PoseSetpoint(np.array([pos[0], pos[1], ramp]), euler_to_quat(0.0, 0.0, yaw), None)

    def _safe_update(self, t: int, sp):
        """One controller update that never raises: (output or None, the 16 controls to send).

        A controller error or a non-finite output (a non-finite wrench) is a failsafe: the
        controller is reset, the commander goes to Hold (Land on a repeat, see
        :meth:`Commander.controller_failure`) and this step repeats the last good controls."""
        from .controller import PoseSetpoint

        est = self.estimator
        stage = "controller"
        try:
            out = self.controller.update(t, est.state, PoseSetpoint(sp.position_ned, sp.quat, sp.velocity_ned,
                                                                    accel_ned=getattr(sp, "accel_ned", None)))
            stage = "allocator"
            controls = _controls_of(self.cfg, out.motor_speed_rad_s, out.tilt_rad)
        except Exception as e:  # noqa: BLE001 - the controller must never end a flight
            self._stage_failure(stage, t, e, failsafe=False)  # the failsafe is the one below
            self.stats.controller_failures += 1
            if self.stats.controller_failures == 1 or self.stats.controller_failures % 250 == 0:
                self._log(f"controller failure at sim t = {t * 1e-6:.3f} s ({type(e).__name__}: {e}); failsafe "
                          f"({self.stats.controller_failures} so far)")
            try:
                self.commander.controller_failure(t, est.state, f"{stage}: {type(e).__name__}")
            except Exception:  # noqa: BLE001 - the commander's own failure is caught at its stage
                pass
            try:
                self.controller.reset()
            except Exception:  # noqa: BLE001
                pass
            last = self._last_controls
            return None, (last if last is not None else np.zeros(16))
        self._last_controls = controls
        return out, controls

    def _handle_sim_messages(self, msgs, t_read_ns: int | None = None) -> None:
        for m in msgs:
            typ = m.get_type()
            if typ == "HIL_SENSOR":
                if self._pending_sensor is not None:
                    self._on_sensor(self._pending_sensor, t_read_ns)
                    t_read_ns = None
                self._pending_sensor = m
            elif typ == "HIL_STATE_QUATERNION":
                self.estimator.on_hil_state_quaternion(m, armed=self.commander.armed)
            elif typ == "HIL_GPS":
                self.estimator.on_hil_gps(m)
            # HEARTBEAT etc. of the simulator: nothing to do (PX4 ignores them too)
        if self._pending_sensor is not None:
            m, self._pending_sensor = self._pending_sensor, None
            self._on_sensor(m, t_read_ns)

    def _gc_callback(self, phase: str, info: dict) -> None:
        if info.get("generation") != 2:
            return
        if phase == "start":
            self._gc_t0 = time.perf_counter()
        elif self._gc_t0 is not None:
            self.stats.gc_collections += 1
            self.stats.gc_max_ms = max(self.stats.gc_max_ms, (time.perf_counter() - self._gc_t0) * 1e3)
            self._gc_t0 = None

    def prepare(self) -> None:
        """Build the controller and run it once on a dummy state, so that numba compilation and
        allocator set-up happen before the lockstep starts (not inside a step the bridge waits on)."""
        if self.controller is not None and not self._gains_dirty:
            return
        from .controller import PoseSetpoint
        from .estimate import StateEstimate

        self.controller = self._controller_factory(self.params.controller_config(self.cfg))
        self._gains_dirty = False
        from tiltsil.frames import euler_to_quat

        s = StateEstimate()
        s.on_ground = False
        # hover, a large attitude, a large position error (saturation paths of the allocator)
        for k, (pos, roll) in enumerate(((np.zeros(3), 0.0), (np.array([0.0, 0.0, -1.0]), 1.2),
                                         (np.array([30.0, -30.0, -30.0]), 2.5), (np.array([0.0, 0.0, 30.0]), -3.0))):
            self.controller.update(4000 * (k + 1), s, PoseSetpoint(pos, euler_to_quat(roll, 0.3 * roll, 0.5 * roll)))
        self.controller.reset()

    # ------------------------------------------------------------------ main loop
    def run(self) -> RunStats:
        """Connect to the simulator and serve both faces until :meth:`stop` or the simulator closes."""
        import socket

        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        try:
            def service_gcs():
                self.gcs.poll()
                self.gcs.keepalive()

            self.prepare()
            # Everything built so far (modules, numba dispatchers, the allocator) lives for the
            # whole run: move it out of the collector's reach. A full collection then scans only
            # what the run itself allocates (~0.1 ms) instead of ~125 000 start-up objects
            # (25-35 ms, more under load), which used to land inside a step the simulator waits on.
            gc.collect()
            gc.freeze()
            gc.callbacks.append(self._gc_callback)
            while not self._stop.is_set():
                if not self.sim.connect(self._stop.is_set, on_wait=service_gcs, log=self._log):
                    return self.stats
                self.stats.sim_connected = True
                steps0 = self.stats.sensor_steps
                why = self._serve()
                if why is None:  # stopped
                    return self.stats
                if self.stats.sensor_steps > steps0:
                    self._log(f"simulator link closed: {why}")
                    self.stats.sim_disconnected = True
                    return self.stats
                # closed before the first HIL_SENSOR (a simulator whose only PX4 slot was taken,
                # or one restarting): back to PX4's connect loop, as simulator_mavlink waits
                self.stats.sim_reconnects += 1
                self._log(f"simulator closed the connection before the first HIL_SENSOR ({why}); retrying")
                self.sim.close()
            return self.stats
        finally:
            if self._gc_callback in gc.callbacks:
                gc.callbacks.remove(self._gc_callback)
            self.sim.close()
            self.gcs.close()
            for s in (self._wake_r, self._wake_w):
                if s is not None:
                    s.close()
            self._wake_r = self._wake_w = None

    def _serve(self) -> str | None:
        """Serve the connected simulator and the GCS link until :meth:`stop` (None) or the
        simulator closes (the reason)."""
        try:
            self.sim.send_hello(self.commander.armed)
        except SimLinkClosed as e:
            return str(e)
        sel = selectors.DefaultSelector()
        try:
            sel.register(self.sim.sock, selectors.EVENT_READ, "sim")
            for e in self.gcs.endpoints:
                sel.register(e.sock, selectors.EVENT_READ, "gcs")
            sel.register(self._wake_r, selectors.EVENT_READ, "wake")
            while not self._stop.is_set():
                kinds = {key.data for key, _ in sel.select(timeout=0.2)}
                if "sim" in kinds:  # the simulator first (module doc)
                    try:
                        t_read = time.perf_counter_ns()
                        self._handle_sim_messages(self.sim.read(), t_read)
                    except SimLinkClosed as e:
                        return str(e)
                    except Exception as e:  # noqa: BLE001 - bad simulator input must not end the flight
                        self.stats.errors.append(f"{type(e).__name__}: {e}")
                        del self.stats.errors[:-100]
                        self._log(f"ignored simulator input that could not be handled ({type(e).__name__}: {e})")
                if "gcs" in kinds:
                    try:
                        self._serve_gcs()
                    except Exception as e:  # noqa: BLE001 - no datagram may end the flight
                        self._log(f"GCS link error ({type(e).__name__}: {e})")
                if "wake" in kinds:
                    try:
                        self._wake_r.recv(64)
                    except OSError:
                        pass
                self.gcs.keepalive()
            return None
        finally:
            sel.close()

    def _serve_gcs(self) -> None:
        """GCS input within its budget: refilled at every HIL_SENSOR step and, when the
        simulator is slow or not stepping, every 4 ms of wall time; over it, dropped."""
        now = time.perf_counter_ns()
        if now - self._gcs_refill_ns >= 4_000_000:
            self._gcs_left = self.gcs_budget_per_step
            self._gcs_refill_ns = now
        if self._gcs_left > 0:
            self._gcs_left -= self.gcs.poll(self._gcs_left, drain_params=False)
        else:
            self.gcs.drop_waiting()

    def start_thread(self) -> threading.Thread:
        th = threading.Thread(target=self.run, name="tiltsil-autopilot", daemon=True)
        th.start()
        return th

    def _step_wall_us(self) -> dict | None:
        """Mean wall time per answered step: ``answer`` = from reading the simulator's bytes to
        the HIL_ACTUATOR_CONTROLS packed, ``send`` = the send() call, ``after`` = telemetry/trace
        work after it went out, and the lockstep rate between the first and the last HIL_SENSOR."""
        st = self.stats
        n = st.sensor_steps
        if not n or st.first_sensor_wall_ns is None:
            return None
        span = (st.last_sensor_wall_ns - st.first_sensor_wall_ns) * 1e-9
        return {"answer": round(st.answer_ns / n / 1e3, 2), "send": round(st.send_ns / n / 1e3, 2), "after": round(st.after_ns / n / 1e3, 2),
                "steps_per_s": round((n - 1) / span, 1) if span > 0 else None}

    def status(self) -> dict:
        st = self.stats
        est = self.estimator
        s = est.state
        d = {
            "instance": self.ports.instance,
            "sysid": self.sysid,
            "sim_port": self.ports.sim_port,
            "sim_connected": st.sim_connected,
            "sim_disconnected": st.sim_disconnected,
            "sensor_steps": st.sensor_steps,
            "answered_steps": st.answered,
            "unanswered_steps": st.sensor_steps - st.answered,
            "control_steps": st.control_steps,
            "max_step_wall_ms": round(st.max_step_wall_s * 1e3, 3),
            "max_step_at_s": us_to_s(st.max_step_at_us) if st.max_step_at_us is not None else None,
            "slow_steps": st.slow_steps,
            "step_wall_us": self._step_wall_us(),
            "gc_full_collections": st.gc_collections,
            "gc_full_max_ms": round(st.gc_max_ms, 3),
            "non_monotonic_sensor_times": st.non_monotonic,
            "controller_failures": st.controller_failures,
            "stage_failures": dict(st.stage_failures),
            "emergency_steps": st.emergency_steps,
            "gcs_handled": self.gcs.handled,
            "gcs_dropped": self.gcs.dropped,
            "sim_reconnects": st.sim_reconnects,
            "rejected_sim_messages": dict(est.rejected),
            "gcs_rx_errors": self.gcs.rx_errors,
            "sim_time_s": us_to_s(st.last_time_us) if st.last_time_us is not None else None,
            "position_ned_m": [round(float(x), 4) for x in s.position_ned] if est.have_state else None,
            "commands_received": {str(k): v for k, v in sorted(self.gcs.commands_rx.items())},
        }
        d.update(self.commander.status())
        a, ms = self.commander.auto, self.gcs.missions
        d["mission"] = {"items": [[it.command, it.frame] for it in ms.mission], "fence_items": ms.count(1),
                        "rally_items": ms.count(2), "current_seq": ms.current_seq,
                        "finished": bool(a is not None and a.finished), "reached_sent": list(self.gcs.streams.reached_log)}
        log = self.commander.offboard_setpoint_log
        d["offboard_position_setpoints"] = len(log)
        d["offboard_position_setpoint_changes"] = [
            {"time_us": t, "position_ned": [round(x, 4) for x in p]} for t, p in log[:5000]]
        return d
