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
   ACTUATOR_OUTPUT_STATUS at 10 Hz; ATTITUDE and GLOBAL_POSITION_INT, which this run does not
   read, at 5 Hz (the autopilot packs every stream inside the lockstep step).
6. **Health** (MAVSDK ``Telemetry.health``: armable, home and local position ok), **arm** (a
   refusal shows the autopilot's STATUSTEXT reasons), then fly:
   * ``via="offboard"``: one executor update per telemetry sample; waypoints as offboard
     position setpoints, the attitude reference as SET_ATTITUDE_TARGET alongside (full pose
     only; to stock PX4 only the position and the reference's yaw go).
   * ``via="mission"``: the take-off, goto, hold and land steps become a MAVLink mission
     (MAVSDK Mission plugin: NAV_TAKEOFF, waypoints with loiter time and acceptance radius,
     NAV_LAND) flown in AUTO.MISSION; the executor runs alongside as the observer that gives
     the same setpoints, windows and step events the verdict needs.
7. **Record and show**: per sample a row of :data:`logs.flight_data.FIELDS` (the autopilot's
   own setpoints, ATTITUDE_TARGET and POSITION_TARGET_LOCAL_NED requested at 10 Hz, in the
   ``ap_*`` columns; the actuator
   columns from SERVO_OUTPUT_RAW mapped back through the airframe's output functions --
   Motor1..4 on outputs 1-4, PWM 1000..2000 -> u in [0, 1], thrust F_max u^2; Servo1..4 on
   outputs 5-8, PWM 1500 +- 500 -> u in [-1, 1], tilt u alpha_max -- or from ``tiltsil
   autopilot``'s ACTUATOR_OUTPUT_STATUS: thrust [N] in 0-3, tilt [rad] in 4-7); the MCAP in
   ``tiltsil fly``'s layout (:mod:`logs.recorder`); the envelope margin at 10 Hz while
   airborne; the live display (:mod:`missions.live_display`).
8. **Plots and summary**: ``tiltsil fly``'s PNGs in the same output directory (with the
   autopilot's setpoints drawn beside the vehicle's and the mission's), ``tiltsil fly``'s keys
   (:class:`logs.flight_data.Summary`, the same verdict incl. the independence figures) plus
   ``plots``, ``autopilot_setpoints`` (which target messages were recorded), ``backend``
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
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tiltsil.clock import s_to_us
from tiltsil.errors import TiltsilError

from tiltsil.logs.flight_data import SLICES, FlightData, Summary, flight_figures
from .verdict import decide
from .precheck import preflight_check
from .capabilities import Capabilities, MissionRefused, attitude_steps, discover, envelope_refusal
from .stacks import LocalStack, SitlHelper, backend_of_url
from .actuator_decode import ActuatorMap
from .mission_items import mission_items
from .mission_observer import MissionObserver
from .mavlink_recording import MavlinkRecording

BACKENDS = ("px4-sitl", "tiltsil-autopilot", "serial")
MSG_LOCAL_POSITION_NED, MSG_ATTITUDE_QUATERNION, MSG_SERVO_OUTPUT_RAW, MSG_ACTUATOR_OUTPUT_STATUS = 32, 31, 36, 375
MSG_ATTITUDE_TARGET, MSG_POSITION_TARGET_LOCAL_NED = 83, 85  # the autopilot's own setpoints, for the plots
#: streams this run does not read (MAVSDK's Telemetry plugin decodes them): down to 5 Hz, as a
#: ground station asks for what it shows (each one costs the lockstep step that packs it)
MSG_ATTITUDE, MSG_GLOBAL_POSITION_INT = 30, 33
TAIL_S = 1.0  # as tiltsil fly: keep recording this long after the last step
#: tiltsil fly's exit codes plus these
EXIT_LINK_LOST = 1
EXIT_INTERRUPTED = 130


@dataclass
class RunResult:
    summary: dict
    status: str
    exit_code: int
    mcap_path: Path | None = None
    helpers: dict = field(default_factory=dict)
    data: FlightData | None = None
    events: list = field(default_factory=list)


async def arun(mission, *, connect: str | None = None, px4: str | None = None, instance: int | None = None,
               speed_factor: float = 1.0, via: str = "offboard", allow_infeasible: bool = False, full_pose: str = "auto",
               out_dir: str | Path | None = None, connect_timeout_s: float = 30.0, link_timeout_s: float = 10.0,
               display=None, stop_event: asyncio.Event | None = None, record: bool = True, on_helpers=None,
               ready_timeout_s: float = 60.0, plots: bool = True) -> RunResult:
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
                        (MSG_ACTUATOR_OUTPUT_STATUS, 10), (MSG_ATTITUDE_TARGET, 10), (MSG_POSITION_TARGET_LOCAL_NED, 10),
                        (MSG_ATTITUDE, 5), (MSG_GLOBAL_POSITION_INT, 5)):
            await link.set_message_interval(mid, hz)
        res = await _fly(link, mission, pre, caps, via, out, display, stop_event, link_timeout_s, record, backend,
                         ready_timeout_s, plots)
    finally:
        await link.close()
        if helpers is not None:
            helper_status = await asyncio.to_thread(helpers.stop)
    res.helpers = helper_status
    res.summary["helpers"] = helper_status
    res.summary["output_functions"] = {"source": caps.output_functions_source, "functions": caps.output_functions}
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
               ready_timeout_s: float = 60.0, plots: bool = True) -> RunResult:
    from mavsdk.asyncio.plugins.action import ActionError

    from .executor import MissionExecutor
    from .runner import _segments_of, effective_settle_s

    cfg = mission.vehicle
    settle_us = s_to_us(effective_settle_s(mission))
    limit_us = s_to_us(mission.duration_limit_s)
    amap = ActuatorMap(cfg, caps.output_functions)  # PX4's own output functions when read (a fork's may differ)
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
    rec = MavlinkRecording(mission, out, pre, record)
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
    link.watch_targets()  # the autopilot's own setpoints, for the plots (after the start: see watch_targets)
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
                            try:
                                await link.action.land()
                            except ActionError as e:  # e.g. PX4 in a failsafe: reported; the land step then times out
                                display.event(t, f"Land refused ({getattr(e, 'result', e)}); the autopilot says: "
                                              + ("; ".join(dict.fromkeys(x for _, x in link.status_texts[-6:])) or "no STATUSTEXT"))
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
            r = rec.row(tel, info, act, airborne, att_w, pos_w, link.targets)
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
    fig = flight_figures(data, dt, *_segments_of(mission, data), settle_s=settle_us * 1e-6, attitude_commanded=caps.full_pose)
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
    ap = {k: bool(np.isfinite(data[c]).any()) if data.n else False
          for k, c in (("ATTITUDE_TARGET", "ap_euler_sp"), ("POSITION_TARGET_LOCAL_NED", "ap_pos_sp"))}
    summary["autopilot_setpoints"] = [k for k, v in ap.items() if v]  # recorded beside the vehicle (plots)
    plot_paths = []
    if plots and out is not None and data.n:
        from tiltsil.logs.plots import make_plots

        plot_paths = make_plots(data, out, mission.name, title=f"{mission.name} ({cfg.name}) over MAVLink ({backend})",
                                limit=cfg.rotor.max_thrust_to_weight, segments=_segments_of(mission, data)[0],
                                attitude_commanded=caps.full_pose)
    summary["plots"] = [str(p) for p in plot_paths]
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
