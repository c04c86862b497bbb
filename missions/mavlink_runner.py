"""``tiltsil mission run``: a mission file flown over MAVLink with MAVSDK (native, ``mavsdk >= 4``).

The same mission files as ``tiltsil fly`` and the same executor (:mod:`missions.executor`), but
the vehicle is a live autopilot: real PX4 SITL behind ``tiltsil bridge`` (:mod:`bridge.px4_sitl`),
``tiltsil autopilot`` behind the bridge, or a Pixhawk over serial.

Order of a run (:func:`arun`):

1. **Pre-flight envelope check** (:func:`missions.precheck.preflight_check`): every commanded
   attitude at the vehicle's thrust limit and the mission's design wind. Outside the envelope
   -> refused with a table of the offending steps and margins (:class:`MissionRefused`),
   unless ``allow_infeasible``. Nothing is started before this passes.
2. **Helpers**: with ``px4`` a :class:`~bridge.px4_sitl.Px4Sitl`; with neither ``px4`` nor
   ``connect`` ``tiltsil bridge`` + ``tiltsil autopilot`` on free loopback ports
   (:class:`LocalStack`); with ``connect`` nothing.
3. **Connect** (``Mavsdk``, ``add_any_connection``, ``first_autopilot``; no autopilot within
   ``connect_timeout_s`` -> a one-line error).
4. **Capabilities, discovered**: full pose iff the autopilot has the INT32 parameter
   ``TS_FULL_POSE`` = 1 (``tiltsil autopilot`` declares it; stock PX4 has no such parameter).
   Without full pose a mission with attitude steps is refused before arming, the
   reason naming the step and the autopilot; waypoint-only missions fly. The version string
   comes from AUTOPILOT_VERSION (``Info.get_version``).
5. **Telemetry rates** by SET_MESSAGE_INTERVAL: LOCAL_POSITION_NED and ATTITUDE_QUATERNION at
   50 Hz (the executor runs once per LOCAL_POSITION_NED sample), SERVO_OUTPUT_RAW and
   ACTUATOR_OUTPUT_STATUS at 10 Hz.
6. **Health** (MAVSDK ``Telemetry.health``: armable, home and local position ok), **arm** (a
   refusal shows the autopilot's STATUSTEXT reasons), then fly:
   * ``via="offboard"``: one executor update per telemetry sample; waypoints as offboard
     position setpoints, the attitude reference as SET_ATTITUDE_TARGET alongside (full pose
     only; to stock PX4 only the position and the reference's yaw go).
   * ``via="mission"``: the take-off, goto, hold and land steps become a MAVLink mission
     (MAVSDK Mission plugin: NAV_TAKEOFF, waypoints with loiter time and acceptance radius,
     NAV_LAND) flown in AUTO.MISSION; the executor runs alongside as the observer that gives
     the same setpoints, windows and step events the verdict needs.
7. **Record and show**: per sample a row of :data:`missions.metrics.FIELDS` (the actuator
   columns from SERVO_OUTPUT_RAW mapped back through the airframe's output functions --
   Motor1..4 on outputs 1-4, PWM 1000..2000 -> u in [0, 1], thrust F_max u^2; Servo1..4 on
   outputs 5-8, PWM 1500 +- 500 -> u in [-1, 1], tilt u alpha_max -- or from ``tiltsil
   autopilot``'s ACTUATOR_OUTPUT_STATUS: thrust [N] in 0-3, tilt [rad] in 4-7); the MCAP in
   ``tiltsil fly``'s layout (:mod:`missions.recorder`); the envelope margin at 10 Hz while
   airborne; the live display (:mod:`missions.live_display`).
8. **Summary**: ``tiltsil fly``'s keys (:class:`missions.metrics.Summary`) plus ``backend``
   (``px4-sitl``, ``tiltsil-autopilot``, ``serial``), ``autopilot_version``, ``via``,
   ``full_pose``, ``status`` and ``saturation_events``. Without full pose the attitude is not
   commanded, so the attitude criterion of the verdict is not applied (its window is empty).

Every wait is on telemetry time (``time_boot_ms`` of LOCAL_POSITION_NED: the vehicle's sim
time) with a sim-time timeout; wall-clock timeouts only detect a dead link
(``link_timeout_s``: no telemetry for that long -> ``link lost``: report, stop the helpers,
finish the MCAP, exit status 1; the same, status ``disarmed``, when the autopilot disarms
before the mission's end, e.g. PX4's failsafes, with its STATUSTEXTs). Ctrl-C: Land when airborne, Hold on the ground, then the
same (exit 130).
"""

from __future__ import annotations

import asyncio
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from tiltsil.clock import s_to_us
from tiltsil.errors import TiltsilError
from tiltsil.frames import quat_angle, quat_to_euler

from .metrics import SAT_LEVEL, SLICES, FlightData, Summary, decide, flight_figures
from .precheck import PreflightResult, preflight_check
from .schema import AttitudeRamp, AttitudeStep, Goto, Hold, Land, Takeoff

BACKENDS = ("px4-sitl", "tiltsil-autopilot", "serial")
FULL_POSE_PARAM = "TS_FULL_POSE"
MSG_LOCAL_POSITION_NED, MSG_ATTITUDE_QUATERNION, MSG_SERVO_OUTPUT_RAW, MSG_ACTUATOR_OUTPUT_STATUS = 32, 31, 36, 375
TAIL_S = 1.0  # as tiltsil fly: keep recording this long after the last step
#: tiltsil fly's exit codes plus these
EXIT_LINK_LOST = 1
EXIT_INTERRUPTED = 130


class MissionRefused(TiltsilError):
    """The mission is not flown (envelope, capabilities, arming); the message says why."""


# ---------------------------------------------------------------------------- pre-flight
def envelope_refusal(pre: PreflightResult) -> str | None:
    """None when every commanded attitude is inside the envelope (also with the design wind),
    else the refusal text with a table of the offending steps and their margins."""
    bad = [c for c in pre.checks if c.margin < 0 or c.margin_wind < 0]
    if not bad:
        return None
    rows = [f"{'step':<10}{'kind':<15}{'roll':>7}{'pitch':>7}{'chi':>9}{'limit':>8}{'margin':>9}{'in wind':>9}"]
    for c in bad:
        rows.append(f"{'steps[' + str(c.step_index) + ']':<10}{c.kind:<15}{c.phi_deg:>7.1f}{c.theta_deg:>7.1f}{c.chi:>9.4f}"
                    f"{c.limit:>8.3f}{c.margin:>+9.4f}{c.margin_wind:>+9.4f}")
    return (f"mission leaves the feasibility envelope of {pre.vehicle} (F_max/(m g) = {pre.limit:.3g}, "
            f"design wind {pre.wind_speed_m_s:.2f} m/s); refused (--allow-infeasible flies it anyway):\n  " + "\n  ".join(rows))


def attitude_steps(mission) -> list[tuple[int, str]]:
    return [(i, s.kind) for i, s in enumerate(mission.steps) if isinstance(s, (AttitudeStep, AttitudeRamp))]


@dataclass
class Capabilities:
    full_pose: bool
    source: str  # how it was found out
    autopilot_version: str
    tiltsil: bool = False  # the autopilot is tiltsil autopilot (it has the TS_FULL_POSE parameter)

    def refusal(self, mission, via: str = "offboard") -> str | None:
        att = attitude_steps(mission)
        if not att:
            return None
        i, kind = att[0]
        if via == "mission":
            return (f"steps[{i}] ({kind}): a MAVLink mission (--via mission) carries no attitude; "
                    "fly attitude steps with offboard setpoints (the default)")
        if self.full_pose:
            return None
        return (f"steps[{i}] ({kind}) commands an attitude, but the autopilot ({self.autopilot_version}) cannot hold "
                f"attitude and position independently ({self.source}): stock PX4's tilt-rotor allocation uses the tilts "
                "for yaw only. Fly waypoint-only missions on it, or use tiltsil autopilot")


async def discover(link, full_pose: str = "auto") -> Capabilities:
    """Full pose from ``TS_FULL_POSE`` (or ``full_pose`` "yes"/"no" stated by the user); its
    presence also says the autopilot is tiltsil autopilot."""
    version = await link.version_string()
    v = await link.param_int(FULL_POSE_PARAM)
    if full_pose in ("yes", "no"):
        return Capabilities(full_pose == "yes", f"--full-pose {full_pose}", version, tiltsil=v is not None)
    if v is not None:
        return Capabilities(v == 1, f"{FULL_POSE_PARAM} = {v}", version, tiltsil=True)
    return Capabilities(False, f"no {FULL_POSE_PARAM} parameter", version)


# ---------------------------------------------------------------------------- helpers
def _free_port(kind=socket.SOCK_DGRAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


class LocalStack:
    """``tiltsil bridge`` + ``tiltsil autopilot`` as subprocesses on free loopback ports.

    Both run in their own sessions, so a terminal's Ctrl-C reaches only the runner (which then
    lands the vehicle before it stops them). The bridge's lockstep bound is 10 s of wall time (a loaded machine stalls a process now and
    then; every timeout is still counted) and the autopilot's ``COM_OF_LOSS_T`` is 10 s of sim
    time (MAVSDK's own offboard stream is paced in wall time)."""

    backend = "tiltsil-autopilot"

    def __init__(self, mission, speed_factor: float = 1.0, out_dir: Path | None = None, seed: int = 0):
        self.dir = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="tiltsil-stack-"))
        self.dir.mkdir(parents=True, exist_ok=True)
        self.sim_port = _free_port(socket.SOCK_STREAM)
        self.api_port = _free_port()
        self.url = f"udpin://127.0.0.1:{self.api_port}"
        cfg = mission.vehicle
        src = Path(str(cfg.source))
        vehicle = str(src.resolve()) if src.is_file() else str(src)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        py = [sys.executable, "-m", "tiltsil"]
        from tiltsil.bridge.px4_sitl import _LineLog

        self.bridge = subprocess.Popen(
            py + ["bridge", "--config", vehicle, "--link", f"tcp://127.0.0.1:{self.sim_port}", "--speed-factor", f"{speed_factor:g}",
                  "--max-peers", "1", "--json", "--lockstep-timeout-ms", "10000", "--seed", str(seed)],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, start_new_session=True)
        self.autopilot = subprocess.Popen(
            py + ["autopilot", "--config", vehicle, "--speed-factor", f"{speed_factor or 1.0:g}", "--sim-port", str(self.sim_port),
                  "--mavsdk-port", str(self.api_port), "--mavsdk-local-port", str(_free_port()), "--qgc-port", "0",
                  "--param", "COM_OF_LOSS_T=10", "--json"],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, start_new_session=True)
        self._bridge_log = _LineLog(self.bridge.stderr, self.dir / "bridge.log", "bridge-log")
        self._ap_log = _LineLog(self.autopilot.stderr, self.dir / "autopilot.log", "autopilot-log")

    def wait_up(self, timeout_s: float = 600.0) -> None:
        """Until the autopilot has connected to the bridge (the bridge says ``peer 1
        connected``). Generous: a first run compiles the numba kernels (a minute or two)."""
        if self._bridge_log.wait_for("peer 1 connected", timeout_s) is None:
            tail = (self._bridge_log.tail(3) + " | " + self._ap_log.tail(3)).replace("\n", " | ")
            self.stop()
            raise TiltsilError(f"tiltsil bridge + autopilot did not come up within {timeout_s:g} s: {tail}")

    def alive(self) -> bool:
        return self.autopilot.poll() is None and self.bridge.poll() is None

    def stop(self) -> dict:
        import json

        out: dict = {}
        for name, p in (("autopilot", self.autopilot), ("bridge", self.bridge)):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            try:
                so, _ = p.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                so, _ = p.communicate()
            try:
                out[name] = json.loads(so) if so and so.strip() else {}
            except ValueError:
                out[name] = {}
        self._bridge_log.join(5)
        self._ap_log.join(5)
        return {"logs": str(self.dir), "autopilot_unanswered_steps": out["autopilot"].get("unanswered_steps"),
                "bridge_timeouts": out["bridge"].get("timeouts")}


class SitlHelper:
    """:class:`bridge.px4_sitl.Px4Sitl` as a mission-run helper."""

    backend = "px4-sitl"

    def __init__(self, px4, mission, instance: int, speed_factor: float, out_dir: Path):
        from tiltsil.bridge.px4_sitl import Px4Sitl, resolve_build

        self.sitl = Px4Sitl(resolve_build(px4), mission.vehicle, instance=instance, speed_factor=speed_factor or 1.0,
                            out_dir=out_dir, seed=mission.seed)
        self.sitl.start()
        self.url = self.sitl.endpoints.mavsdk_url

    def alive(self) -> bool:
        return self.sitl.alive()

    def stop(self) -> dict:
        st = self.sitl.stop().to_dict()
        return {"px4_console": st["console"], "ulogs": st["ulogs"], "bridge_timeouts": st["bridge"].get("timeouts")}


def backend_of_url(url: str) -> str | None:
    return "serial" if url.startswith("serial") else None


# ---------------------------------------------------------------------------- actuators
class ActuatorMap:
    """Actuator telemetry -> per-rotor thrust ratio F_i/F_max, tilt [rad] and speed [rad/s].

    SERVO_OUTPUT_RAW (PX4): output n's function from the airframe (``PWM_MAIN_FUNCn``,
    :func:`bridge.airframe.output_functions`): Motor k (101..) -> u = (pwm - 1000) / 1000 in [0, 1],
    thrust F_max u^2, speed u omega_max; Servo k (201..) -> u = (pwm - 1500) / 500 in [-1, 1],
    tilt u alpha_max (:mod:`vehicle_model.actuator_map`). ACTUATOR_OUTPUT_STATUS (tiltsil
    autopilot): thrust [N] in actuator[0:4], tilt [rad] in actuator[4:8]."""

    def __init__(self, cfg):
        from tiltsil.bridge.airframe import MOTOR_FUNCTION, SERVO_FUNCTION, output_functions
        from tiltsil.vehicle_model.actuator_map import tilt_max_rad

        self.cfg = cfg
        self.fmax = cfg.max_thrust_n
        self.wmax = cfg.rotor.max_speed_rad_s
        self.tmax = tilt_max_rad(cfg)
        self.outputs = []  # (output index 0.., "motor"|"servo", rotor index)
        for name, fn in output_functions("PWM_MAIN_FUNC").items():
            n = int(name.removeprefix("PWM_MAIN_FUNC")) - 1
            if MOTOR_FUNCTION <= fn < MOTOR_FUNCTION + 4:
                self.outputs.append((n, "motor", fn - MOTOR_FUNCTION))
            elif SERVO_FUNCTION <= fn < SERVO_FUNCTION + 4:
                self.outputs.append((n, "servo", fn - SERVO_FUNCTION))

    def pick(self, msgs: dict, tiltsil_layout: bool):
        """(name, fields) of the message to read: SERVO_OUTPUT_RAW when the autopilot streams it,
        else ACTUATOR_OUTPUT_STATUS only in tiltsil autopilot's layout (PX4's carries PWM values)."""
        if "SERVO_OUTPUT_RAW" in msgs:
            return "SERVO_OUTPUT_RAW", msgs["SERVO_OUTPUT_RAW"]
        if tiltsil_layout and "ACTUATOR_OUTPUT_STATUS" in msgs:
            return "ACTUATOR_OUTPUT_STATUS", msgs["ACTUATOR_OUTPUT_STATUS"]
        return None

    def decode(self, name: str, f: dict):
        """(thrust_ratio (4,), tilt_rad (4,), speed (4,)) or None."""
        thr = np.full(4, np.nan)
        tilt = np.full(4, np.nan)
        if name == "SERVO_OUTPUT_RAW":
            for n, kind, k in self.outputs:
                pwm = f.get(f"servo{n + 1}_raw")
                if pwm is None:
                    continue
                if kind == "motor":
                    u = min(1.0, max(0.0, (float(pwm) - 1000.0) / 1000.0))
                    thr[k] = u * u
                else:
                    u = min(1.0, max(-1.0, (float(pwm) - 1500.0) / 500.0))
                    tilt[k] = u * self.tmax
        elif name == "ACTUATOR_OUTPUT_STATUS":
            a = f.get("actuator") or []
            if len(a) < 8:
                return None
            thr[:] = np.asarray(a[0:4], float) / self.fmax
            tilt[:] = np.asarray(a[4:8], float)
        else:
            return None
        return thr, tilt, np.sqrt(np.clip(thr, 0.0, None)) * self.wmax


# ---------------------------------------------------------------------------- mission items
def mission_items(mission, home_lat_deg: float, home_lon_deg: float, start_ned):
    """The position steps as MAVSDK MissionItems. Goto targets are local NED (as offboard flies
    them); the vehicle is at home at ``start_ned``, so an item is ``target - start_ned`` about the
    home position (geodetic) with its altitude above home. A ``hold`` adds loiter time to the
    item before it. Returns (items, per item (step index, kind, local NED target))."""
    import pymap3d
    from mavsdk.plugins.mission import MissionItem

    items: list = []
    meta: list[tuple[int, str, np.ndarray]] = []  # per item: (step index, kind, target NED)
    start = np.asarray(start_ned, float)
    last = start.copy()
    for i, st in enumerate(mission.steps):
        if isinstance(st, (AttitudeStep, AttitudeRamp)):
            continue
        if isinstance(st, Hold):
            if not items:
                raise MissionRefused(f"steps[{i}] (hold): a MAVLink mission cannot start with a hold")
            items[-1].loiter_time_s = (0.0 if math.isnan(items[-1].loiter_time_s) else items[-1].loiter_time_s) + st.seconds
            continue
        if isinstance(st, Takeoff):
            last = start + np.array([0.0, 0.0, -st.altitude_m])
            action, acc = MissionItem.VehicleAction.TAKEOFF, st.tolerance_m
        elif isinstance(st, Goto):
            last = np.array(st.position_ned_m, float)
            action, acc = MissionItem.VehicleAction.NONE, st.tolerance_m
        elif isinstance(st, Land):
            action, acc = MissionItem.VehicleAction.LAND, 0.5
        else:
            continue
        d = last - start  # the vehicle starts at home: home's local position is the start's
        lat, lon, _ = pymap3d.ned2geodetic(float(d[0]), float(d[1]), 0.0, home_lat_deg, home_lon_deg, 0.0)
        rel_alt = 0.0 if action == MissionItem.VehicleAction.LAND else float(-d[2])
        speed = getattr(st, "speed_m_s", None)
        meta.append((i, st.kind, np.array([last[0], last[1], start[2] if action == MissionItem.VehicleAction.LAND else last[2]])))
        items.append(MissionItem(latitude_deg=float(lat), longitude_deg=float(lon), relative_altitude_m=rel_alt,
                                 speed_m_s=float(speed) if speed else float("nan"), is_fly_through=False,
                                 acceptance_radius_m=float(acc), yaw_deg=float("nan"), vehicle_action=action))
    return items, meta


class MissionObserver:
    """The executor's part for ``--via mission``: the autopilot flies the uploaded items; this
    follows its progress (MISSION_CURRENT, MAVSDK ``mission_progress``) and gives the setpoint
    of the current item (level attitude) and the step events, in the executor's shape. A step
    is done when the autopilot moves past its item; the land item when the vehicle is on the
    ground after the last item; a step fails when its item is not passed within its timeout
    (sim time)."""

    def __init__(self, mission, meta):
        from .executor import MissionEvent

        self._Ev = MissionEvent
        self.mission = mission
        self.meta = meta
        self.events: list = []
        self.failures: list[str] = []
        self.done = False
        self.current = 0  # set from the progress stream
        self._k = -1
        self._t_item = 0
        self._t0: int | None = None
        self._q = np.array([1.0, 0.0, 0.0, 0.0])

    @property
    def step_index(self) -> int:
        return self.meta[self._k][0] if 0 <= self._k < len(self.meta) else len(self.mission.steps)

    def update(self, tel):
        from .executor import SetpointInfo

        from tiltsil.setpoint import PoseSetpoint

        t = tel.time_us
        if self._t0 is None:
            self._t0 = t
        cur = min(self.current, len(self.meta))
        if self._k < 0:
            self._k = 0
            self._t_item = t
            self.events.append(self._Ev(t, self.meta[0][0], self.meta[0][1], "start"))
        while self._k < cur and not self.done:
            i, kind, _ = self.meta[self._k]
            self.events.append(self._Ev(t, i, kind, "done", f"item {self._k} passed"))
            self._k += 1
            self._t_item = t
            if self._k < len(self.meta):
                self.events.append(self._Ev(t, self.meta[self._k][0], self.meta[self._k][1], "start"))
        if not self.done and self._k >= len(self.meta) - 1:
            last_kind = self.meta[-1][1]
            if (last_kind != "land" and cur >= len(self.meta)) or (last_kind == "land" and cur >= len(self.meta) - 1
                                                                   and tel.on_ground and t > self._t_item):
                if self._k < len(self.meta):
                    i, kind, _ = self.meta[self._k]
                    self.events.append(self._Ev(t, i, kind, "done", "touchdown" if kind == "land" else "last item"))
                    self._k = len(self.meta)
                self.done = True
                self.events.append(self._Ev(t, len(self.mission.steps), "", "mission_done"))
        if not self.done and self._k < len(self.meta):
            st = self.mission.steps[self.meta[self._k][0]]
            tmo = getattr(st, "timeout_s", None)
            if tmo is not None and t - self._t_item > s_to_us(tmo) and not any(f.startswith(f"steps[{self.meta[self._k][0]}]") for f in self.failures):
                self.failures.append(f"steps[{self.meta[self._k][0]}] ({st.kind}): item {self._k} not passed within {tmo:g} s")
        k = min(self._k, len(self.meta) - 1)
        sp = PoseSetpoint(position_ned=self.meta[k][2].copy(), quat=self._q)
        return SetpointInfo(setpoint=sp, step_index=self.step_index, step_kind=self.meta[k][1] if not self.done else "done",
                            euler_ref_rad=np.zeros(3), attitude_constant_since_us=self._t0, waypoint_reached_since_us=None,
                            done=self.done)


# ---------------------------------------------------------------------------- the run
@dataclass
class RunResult:
    summary: dict
    status: str
    exit_code: int
    mcap_path: Path | None = None
    helpers: dict = field(default_factory=dict)
    data: FlightData | None = None
    events: list = field(default_factory=list)


class _Recorder:
    """Rows + MCAP in tiltsil fly's layout, written the way the in-process runner writes them:
    through ``missions.flight_log.FlightLog`` where the package has it, else through
    :class:`missions.recorder.McapRecorder` with the runner's own message builders."""

    def __init__(self, mission, out_dir: Path | None, pre, record: bool = True):
        from . import runner as R

        self.R = R
        self.mission = mission
        cfg = mission.vehicle
        self.data = FlightData(capacity=4096)
        self.fmax = cfg.max_thrust_n
        self.rec_period_us = s_to_us(1.0 / mission.rates.record_hz)
        self.next_rec = 0
        self.next_margin = 0
        self.log = None
        self.rec = None
        from tiltsil.vehicle_model.rotor_geometry import geometry_from_config

        geom = geometry_from_config(cfg)
        if record and out_dir is not None:
            path = Path(out_dir) / f"{mission.name}.mcap"
            try:
                from .flight_log import FlightLog
            except ImportError:
                FlightLog = None
            if FlightLog is not None:
                # the log's epoch: the wall clock at the start (the vehicle's time runs from its boot)
                self.log = FlightLog(path, mission, geom, epoch_us=int(time.time() * 1e6), control_period_us=self.rec_period_us,
                                     record_every=1)
                self.rec = self.log
            else:
                from .recorder import McapRecorder

                self.rec = McapRecorder(path)
                self.rec.write("/mission", 0, R._mission_msg(mission))
                self.frames = R._RotorFrames(geom)
            self.rec.write("/preflight", 0, pre.to_dict())
        self.margins = R._MarginBatch(cfg, self.data, self.rec)

    def row(self, tel, info, act, airborne: bool, att_window: bool, pos_window: bool) -> np.ndarray:
        S = SLICES
        r = self.data.row()
        sp = info.setpoint
        t = tel.time_us
        r[S["t"]] = t * 1e-6
        r[S["pos"]] = tel.position_ned
        r[S["pos_sp"]] = sp.position_ned
        r[S["vel"]] = tel.velocity_ned
        r[S["euler"]] = quat_to_euler(tel.quat)
        r[S["euler_ref"]] = info.euler_ref_rad
        r[S["att_err"]] = math.degrees(quat_angle(tel.quat, sp.quat))
        r[S["pos_err"]] = float(np.linalg.norm(np.asarray(sp.position_ned) - tel.position_ned))
        thr, tilt, speed = act if act is not None else (np.full(4, np.nan),) * 3
        r[S["thrust_ratio"]] = thr
        r[S["cmd_ratio"]] = thr
        r[S["tilt"]] = np.degrees(tilt)
        r[S["tilt_cmd"]] = np.degrees(tilt)
        r[S["speed"]] = speed
        r[S["saturated"]] = 1.0 if act is not None and np.nanmax(thr) >= SAT_LEVEL else 0.0
        r[S["att_window"]] = 1.0 if att_window else 0.0
        r[S["pos_window"]] = 1.0 if pos_window else 0.0
        r[S["airborne"]] = 1.0 if airborne else 0.0
        r[S["step"]] = info.step_index
        if airborne and t >= self.next_margin:
            self.next_margin = t + 100_000  # 10 Hz, as tiltsil fly
            self.margins.add(self.data.n - 1, t, float(r[S["euler"].start]), float(r[S["euler"].start + 1]))
        if self.log is not None and t >= self.next_rec:
            self.next_rec = t + self.rec_period_us
            tl = np.nan_to_num(tilt)
            self.log.command(t, speed, tl)
            self.log.tick(t, np.asarray(tel.position_ned, float), np.asarray(tel.quat, float), np.asarray(tel.velocity_ned, float), tl,
                          np.asarray(sp.quat, float), r, speed, info.step_kind)
        elif self.rec is not None and t >= self.next_rec:
            self.next_rec = t + self.rec_period_us
            st = SimpleNamespace(quat=np.asarray(tel.quat, float), position_ned=np.asarray(tel.position_ned, float),
                                 tilt_rad=np.nan_to_num(tilt))
            out = SimpleNamespace(motor_speed_rad_s=speed)
            self.R._record_tick(self.rec, t, st, info, out, None, r, self.frames, self.fmax)
        return r

    def event(self, ev) -> None:
        if self.log is not None:
            self.log.event(ev)
        elif self.rec is not None:
            self.rec.write("/mission/events", ev.time_us, ev.as_dict())

    def last_margin(self) -> float:
        col = self.data.raw[: self.data.n, SLICES["margin"]][:, 0]
        ok = col[~np.isnan(col)]
        return float(ok[-1]) if ok.size else float("nan")

    def finish(self, status: str, detail: str, summary: dict | None, t_us: int) -> Path | None:
        try:
            self.margins.flush()
        except Exception:  # the flight's result stands without the last margin batch
            pass
        if self.rec is None:
            return None
        if summary is not None:
            self.rec.write("/summary", t_us, summary)
        return self.rec.close(status, detail)


async def arun(mission, *, connect: str | None = None, px4: str | None = None, instance: int = 0,
               speed_factor: float = 1.0, via: str = "offboard", allow_infeasible: bool = False, full_pose: str = "auto",
               out_dir: str | Path | None = None, connect_timeout_s: float = 30.0, link_timeout_s: float = 10.0,
               display=None, stop_event: asyncio.Event | None = None, record: bool = True, on_helpers=None,
               ready_timeout_s: float = 60.0) -> RunResult:
    """Fly ``mission`` over MAVLink (see the module docstring). Raises :class:`MissionRefused`
    (pre-flight, capabilities, not ready to arm within ``ready_timeout_s`` of the vehicle's time,
    arming) or :class:`TiltsilError` (no autopilot); a lost link or an
    interrupt returns a result with ``status`` ``link_lost`` / ``interrupted``."""
    from .live_display import LiveDisplay
    from .mavsdk_link import MavsdkLink

    if via not in ("offboard", "mission"):
        raise TiltsilError(f"--via {via!r}: expected offboard or mission")
    if connect and px4:
        raise TiltsilError("--connect and --px4: give one (--px4 starts PX4 SITL, --connect flies one that runs)")
    pre = preflight_check(mission)
    why = envelope_refusal(pre)
    if why and not allow_infeasible:
        raise MissionRefused(why)
    if via == "mission" and attitude_steps(mission):
        raise MissionRefused(Capabilities(True, "", "").refusal(mission, via))
    display = display or LiveDisplay(mission.name, quiet=True)
    stop_event = stop_event or asyncio.Event()
    out = Path(out_dir) if out_dir else Path("tiltsil-runs") / mission.name
    out.mkdir(parents=True, exist_ok=True)

    helpers = None
    url = connect
    if px4 is not None:
        helpers = await asyncio.to_thread(SitlHelper, px4, mission, instance, speed_factor, out / "sitl")
        url = helpers.url
    elif connect is None:
        helpers = LocalStack(mission, speed_factor=speed_factor, out_dir=out / "stack", seed=mission.seed)
        url = helpers.url
    if on_helpers is not None:
        on_helpers(helpers)
    backend = helpers.backend if helpers is not None else backend_of_url(url)
    link = MavsdkLink(url)
    helper_status: dict = {}
    try:
        try:
            await link.connect(timeout_s=connect_timeout_s)
        except TimeoutError:
            raise TiltsilError(f"no autopilot answered on {url} within {connect_timeout_s:g} s (is it running, and is the URL "
                               "the port it sends to? PX4 SITL instance N: udpin://0.0.0.0:14540+N)") from None
        caps = await discover(link, full_pose)
        if backend is None:
            # over UDP/TCP: tiltsil autopilot if it has tiltsil's parameters, else PX4 (SITL)
            backend = "tiltsil-autopilot" if caps.tiltsil else "px4-sitl"
        display.event(link.latest.time_us if link.latest else 0, f"connected: {caps.autopilot_version} ({backend}); full pose: "
                      f"{'yes' if caps.full_pose else 'no'} ({caps.source})")
        why = caps.refusal(mission, via)
        if why:
            raise MissionRefused(why)
        for mid, hz in ((MSG_LOCAL_POSITION_NED, 50), (MSG_ATTITUDE_QUATERNION, 50), (MSG_SERVO_OUTPUT_RAW, 10),
                        (MSG_ACTUATOR_OUTPUT_STATUS, 10)):
            await link.set_message_interval(mid, hz)
        res = await _fly(link, mission, pre, caps, via, out, display, stop_event, link_timeout_s, record, backend,
                         ready_timeout_s)
    finally:
        await link.close()
        if helpers is not None:
            helper_status = await asyncio.to_thread(helpers.stop)
    res.helpers = helper_status
    res.summary["helpers"] = helper_status
    return res


async def _wait_ready(link, ready_sim_s: float, wall_timeout_s: float) -> None:
    """Until MAVSDK's health says armable with home and local position, within ``ready_sim_s``
    of the vehicle's time; else :class:`MissionRefused` with the failing health fields and the
    autopilot's STATUSTEXTs (its pre-arm reasons)."""
    health = {}

    async def healthy():
        async for h in link.telemetry.subscribe_health():
            health.update({k: getattr(h, k) for k in dir(h) if k.startswith("is_")})
            if h.is_armable and h.is_home_position_ok and h.is_local_position_ok:
                return True

    task = asyncio.create_task(healthy())
    try:
        first = None
        loop = asyncio.get_running_loop()
        end = loop.time() + wall_timeout_s
        while not task.done():
            try:
                tel = await link.next_sample(min(1.0, max(0.05, end - loop.time())))
            except (asyncio.TimeoutError, TimeoutError):
                tel = None
            if tel is not None:
                first = tel.time_us if first is None else first
            if (tel is not None and tel.time_us - first > ready_sim_s * 1e6) or loop.time() > end:
                bad = [k.removeprefix("is_") for k, v in health.items() if v is False]
                says = "; ".join(dict.fromkeys(t for _, t in link.status_texts[-20:])) or "(no STATUSTEXT)"
                raise MissionRefused(f"the autopilot is not ready to arm after {ready_sim_s:g} s (health not ok: "
                                     f"{', '.join(bad) or 'no health report'}); it says: {says}")
        await task
    finally:
        task.cancel()
    while link.latest is None:
        await link.next_sample(wall_timeout_s)


async def _fly(link, mission, pre, caps, via, out, display, stop_event, link_timeout_s, record, backend,
               ready_timeout_s: float = 60.0) -> RunResult:
    from mavsdk.asyncio.plugins.action import ActionError

    from .executor import MissionExecutor
    from .runner import effective_settle_s

    cfg = mission.vehicle
    settle_us = s_to_us(effective_settle_s(mission))
    limit_us = s_to_us(mission.duration_limit_s)
    amap = ActuatorMap(cfg)
    exe = MissionExecutor(mission.steps)
    wall0 = time.perf_counter()
    await _wait_ready(link, ready_sim_s=ready_timeout_s, wall_timeout_s=max(120.0, 6 * link_timeout_s))
    link.drain()
    tel = await link.next_sample(link_timeout_s)
    if via == "mission":
        from mavsdk.asyncio.plugins.mission import MissionAsync
        from mavsdk.plugins.mission import MissionPlan

        home = await link.telemetry.home()
        mis = MissionAsync(link.system)
        items, meta = mission_items(mission, home.latitude_deg, home.longitude_deg, tel.position_ned)
        exe = MissionObserver(mission, meta)

        async def _progress():
            async for pr in mis.subscribe_mission_progress():
                exe.current = int(pr.current)

        progress_task = asyncio.create_task(_progress())
        await mis.set_return_to_launch_after_mission(False)
        try:
            await mis.upload_mission(MissionPlan(items))
        except Exception as e:  # MissionError: no answer to MISSION_COUNT, or a MISSION_ACK error
            progress_task.cancel()
            from mavsdk.plugins.mission import MissionResult

            r = getattr(e, "result", None)
            try:
                r = MissionResult(int(r)).name
            except (TypeError, ValueError):
                r = str(r if r is not None else e)
            hint = ("MAVSDK uploads only with MISSION_ITEM_INT, and the autopilot's AUTOPILOT_VERSION does not declare "
                    "MAV_PROTOCOL_CAPABILITY_MISSION_INT" if r == "INT_MESSAGES_NOT_SUPPORTED"
                    else "it may not implement the MAVLink mission protocol")
            raise MissionRefused(f"the autopilot ({caps.autopilot_version}) did not accept the mission upload ({r}): {hint}") from None
        display.event(tel.time_us, f"uploaded {len(items)} mission items (MAVSDK Mission plugin)")
    n_text = len(link.status_texts)
    if stop_event.is_set():  # Ctrl-C before arming: nothing to land; the helpers stop in arun
        raise KeyboardInterrupt
    try:
        await link.action.arm()
    except ActionError as e:
        reasons = [t for _, t in link.status_texts[n_text:]] or [t for _, t in link.status_texts[-5:]]
        raise MissionRefused(f"the autopilot refused to arm ({getattr(e, 'result', e)}); it says: "
                             + ("; ".join(reasons) if reasons else "(no STATUSTEXT)")) from None
    await link.wait_until(lambda s: s.armed, sim_timeout_s=10.0, wall_timeout_s=link_timeout_s * 3)
    rec = _Recorder(mission, out, pre, record)
    tel = await link.next_sample(link_timeout_s)
    t0 = tel.time_us
    info = exe.update(tel)
    full = caps.full_pose
    tiltsil_layout = backend == "tiltsil-autopilot"
    px4_land = not full  # stock PX4 lands in its own Land mode (its land detector; see the land step below)
    if via == "offboard":
        await link.start_offboard(info.setpoint, tel.time_us, attitude=full)
    else:
        await mis.start_mission()
    link.drain()
    phase, crashed, n_events, done_at = "pre", False, 0, None
    status, detail, exit_code = "finished", "", 0
    was_sat = False
    try:
        while True:
            if stop_event.is_set():
                status, detail, exit_code = "interrupted", "Ctrl-C", EXIT_INTERRUPTED
                try:
                    if link.on_ground:
                        await link.action.hold()
                        display.event(tel.time_us, "interrupted: Hold (on the ground)")
                    else:
                        await link.action.land()
                        display.event(tel.time_us, "interrupted: Land commanded")
                except Exception as e:  # noqa: BLE001 - the report matters more than the command's error
                    display.event(tel.time_us, f"interrupted: Land/Hold not acknowledged ({e})")
                break
            try:
                tel = await link.next_sample(link_timeout_s)
            except (asyncio.TimeoutError, TimeoutError):
                status, exit_code = "link_lost", EXIT_LINK_LOST
                detail = f"no telemetry for {link_timeout_s:g} s (wall) at sim t = {tel.time_us * 1e-6:.2f} s"
                display.event(tel.time_us, f"link lost: {detail}")
                break
            t = tel.time_us
            if not tel.armed and not exe.done and phase != "landing":
                says = "; ".join(dict.fromkeys(x for _, x in link.status_texts[-8:])) or "no STATUSTEXT"
                status, exit_code, detail = "disarmed", EXIT_LINK_LOST, f"the autopilot disarmed at sim t = {t * 1e-6:.2f} s ({says})"
                display.event(t, detail)
                break
            info = exe.update(tel)
            if via == "offboard" and phase != "landing" or (via == "offboard" and not px4_land):
                await link.send_pose(info.setpoint, t, attitude=full)
            if len(exe.events) > n_events:
                for ev in exe.events[n_events:]:
                    if ev.event == "done" and ev.kind == "takeoff" and phase == "pre":
                        phase = "air"
                    if ev.event == "start" and ev.kind == "land":
                        phase = "landing"
                        if px4_land and via == "offboard":
                            # stock PX4 in offboard does not declare a landing while the setpoint
                            # descends into the ground (observed: 30 s on the ground, never
                            # landed); its Land mode does, and auto-disarms
                            await link.action.land()
                    rec.event(ev)
                    display.event(ev.time_us, f"steps[{ev.step_index}] {ev.kind}: {ev.event} {ev.detail}".rstrip())
                n_events = len(exe.events)
            on_ground = link.on_ground
            if phase == "air" and on_ground:
                crashed = True
            airborne = phase != "pre" and not on_ground
            since = info.attitude_constant_since_us
            att_w = full and airborne and since is not None and t >= since + settle_us
            pos_w = airborne and info.waypoint_reached_since_us is not None
            picked = amap.pick(link.actuator_msgs, tiltsil_layout)
            act = amap.decode(*picked) if picked is not None else None
            r = rec.row(tel, info, act, airborne, att_w, pos_w)
            sat = bool(r[SLICES["saturated"]][0] > 0.5)
            if sat and not was_sat:
                display.saturation_events += 1
                display.event(t, "saturation: a rotor at >= 99.5 % of F_max")
            was_sat = sat
            display.update(phase=phase, step=f"{info.step_index} {info.step_kind}", t_s=t * 1e-6,
                           att_err_deg=float(r[SLICES["att_err"]][0]), pos_err_m=float(r[SLICES["pos_err"]][0]),
                           thrust_ratio=None if act is None else act[0].tolist(),
                           tilt_deg=None if act is None else np.degrees(act[1]).tolist(),
                           actuator_source=picked[0] if picked else "no actuator telemetry yet",
                           margin=rec.last_margin())
            if done_at is None and exe.done:
                done_at = t
            if done_at is not None and t >= done_at + s_to_us(TAIL_S):
                break
            if t - t0 > limit_us:
                break
        if status == "finished":
            try:  # after landing the autopilot disarms by itself; else disarm on the ground
                await link.wait_until(lambda s: not s.armed, sim_timeout_s=10.0, wall_timeout_s=link_timeout_s * 3)
            except (TimeoutError, asyncio.TimeoutError):
                if link.on_ground:
                    try:
                        await link.action.disarm()
                    except ActionError:
                        pass
    except BaseException as e:
        rec.finish("error", f"{type(e).__name__}: {e}", None, tel.time_us)
        raise
    finally:
        if via == "mission":
            progress_task.cancel()
    wall = time.perf_counter() - wall0
    data = rec.data
    try:
        rec.margins.flush()
    except Exception:
        pass
    n = max(1, data.n)
    dt = (data["t"][-1] - data["t"][0]) / (n - 1) if data.n > 1 else 0.0
    fig = flight_figures(data, dt)
    failures = list(exe.failures)
    if status in ("link_lost", "disarmed"):
        failures.append(f"link lost: {detail}" if status == "link_lost" else detail)
    elif status == "interrupted":
        failures.append("interrupted")
    elif not exe.done:
        failures.append(f"mission not finished within {mission.duration_limit_s:g} s (at steps[{exe.step_index}])")
    verdict, reasons = decide(fig, mission.verdict, failures, crashed)
    flight_s = (tel.time_us - t0) * 1e-6
    summary = Summary(
        mission=mission.name, vehicle=cfg.name, seed=mission.seed, verdict=verdict, verdict_reasons=reasons,
        preflight_feasible=pre.feasible, preflight_feasible_in_wind=pre.feasible_in_wind, preflight_margin_min=pre.margin_min,
        preflight_margin_wind_min=pre.margin_wind_min, flight_time_s=flight_s, wall_time_s=wall,
        realtime_factor=flight_s / wall if wall > 0 else float("inf"),
        steps_completed=sum(1 for e in exe.events if e.event == "done"), steps_total=len(mission.steps), failures=failures,
        attitude_settle_s=settle_us * 1e-6, **fig,
    ).to_dict()
    summary.update(backend=backend, autopilot_version=caps.autopilot_version, via=via, full_pose=caps.full_pose,
                   full_pose_source=caps.source, status=status, saturation_events=display.saturation_events,
                   telemetry_samples=data.n, statustexts=[f"{k}: {t}" for k, t in link.status_texts[-30:]])
    mcap = rec.finish(status, detail, summary, tel.time_us)
    summary["mcap"] = str(mcap) if mcap else None
    return RunResult(summary=summary, status=status, exit_code=exit_code, mcap_path=mcap, data=data, events=list(exe.events))


def mavsdk_log_to(path: Path) -> None:
    """MAVSDK's own log lines (its C++ core's retries, warnings) into ``path`` instead of the
    terminal, where they would tear the live display."""
    import threading

    from mavsdk import log_subscribe

    path.parent.mkdir(parents=True, exist_ok=True)
    f = open(path, "a", encoding="utf-8")
    lock = threading.Lock()

    def handler(level, message, file, line):
        with lock:
            f.write(f"[{level.name}] {message}" + (f" ({file}:{line})" if file else "") + "\n")
            f.flush()
        return True

    log_subscribe(handler)


def run(mission, **kw) -> RunResult:
    """:func:`arun` in its own event loop, with SIGINT/SIGTERM -> the interrupt path."""

    async def main():
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for s in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(s, stop.set)
            except (NotImplementedError, RuntimeError):
                pass
        return await arun(mission, stop_event=stop, **kw)

    return asyncio.run(main())
