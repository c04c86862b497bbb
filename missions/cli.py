"""``tiltsil fly``, ``tiltsil replay`` and ``tiltsil mission run``.

``replay`` is registered here, not in ``tiltsil.logs.cli``: its ``--resimulate`` flies the log
(``missions.resimulate``), and the logs wing never imports the flight code above it."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from tiltsil import argtypes, signals
from tiltsil.paths import check_out_dir


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fly",
        help="fly a mission file in-process (simulator + controller), faster than real time",
        description="Fly MISSION.toml with the built-in simulator and the paper's controller; "
        "writes <out>/<name>.mcap (Foxglove), PNG plots and prints a summary.",
    )
    p.add_argument("mission", nargs="?", default=None, help="mission TOML file (see missions/paper/*.toml)")
    p.add_argument("--from", dest="from_log", default=None, metavar="LOG.mcap",
                   help="re-fly the flight of a tiltsil log from the file alone (its attached mission and vehicle, its seed)")
    p.add_argument("--out", default=None, help="output directory (default: tiltsil-runs/<mission name>)")
    p.add_argument("--json", action="store_true", help="print one JSON object (summary) on stdout, nothing else")
    p.add_argument("--seed", type=argtypes.seed("--seed"), default=None, help="override the mission's seed")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--vehicle", default=None, metavar="VEHICLE.toml",
                   help="fly on this vehicle config instead of the mission's (a file, NAME for NAME.toml here, or a shipped name)")
    from tiltsil.config import ALLOCATION_POLICIES, FORCE_LIMITS

    p.add_argument("--allocation", choices=ALLOCATION_POLICIES, default=None,
                   help="override the vehicle's allocation policy (controller.allocation; docs/flying.md)")
    p.add_argument("--force-limit", choices=FORCE_LIMITS, default=None,
                   help="override the vehicle's manoeuvring-force limiter (controller.force_limit; docs/flying.md)")
    p.add_argument("--setpoints", choices=("auto", "offboard"), default=None,
                   help="override the mission's setpoint mode: PX4 AUTO shaping or offboard steps (docs/flying.md)")
    p.add_argument("--estimator", choices=("ekf", "truth"), default=None,
                   help="what the controller flies on: the EKF on the simulated sensors (the mission's default: ekf) or the true state "
                        "(docs/estimator.md)")
    p.set_defaults(func=_fly)

    r = subparsers.add_parser(
        "replay",
        help="check a flight log (tiltsil MCAP or PX4 ULog) against a vehicle's envelope, re-simulate it",
        description="Summarise LOG (a tiltsil .mcap, also a cut-off or .part one, or a PX4 .ulg): envelope margin of the attitude "
        "flown, thrust ratios, tilts, saturation and the phases outside the envelope; plots; --resimulate re-runs it.",
    )
    r.add_argument("log", help="<name>.mcap written by 'tiltsil fly', or a PX4 ULog (.ulg)")
    r.add_argument("--config", "--vehicle", dest="config", default=None, metavar="VEHICLE.toml",
                   help="vehicle to check against and to re-simulate on (required for a ULog; default for an MCAP: the vehicle "
                   "attached to the log)")
    r.add_argument("--resimulate", action="store_true", help="re-simulate open loop from the logged actuator commands and report the departure")
    r.add_argument("--closed-loop", action="store_true", help="with --resimulate: fly the logged setpoints through the controller instead")
    r.add_argument("--estimate", action="store_true",
                   help="report the estimation errors: a bridge --record-sensors .tlog runs tiltsil's EKF offline on the stream PX4 was "
                        "sent (with --ulog: PX4 EKF2 on the same flight too); a tiltsil .mcap: the in-flight estimate's errors")
    r.add_argument("--ulog", default=None, metavar="PX4.ulg", help="with --estimate on a .tlog: PX4's ULog of the same flight")
    r.add_argument("--thrust-model", action="store_true",
                   help="PX4 logs: also put PX4's motor commands through the --config vehicle's thrust model (tiltsil_thrust_ratio_max)")
    r.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    r.add_argument("--out", default=None, help="where to write the plots (default: next to the log)")
    r.add_argument("--no-plots", action="store_true")
    r.set_defaults(func=_replay)

    register_mission(subparsers)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    return str(v)


def _check_out_dir(path: Path, flag: str = "--out") -> None:
    """One-line error (exit 2) unless ``path`` is or can become a writable directory."""
    check_out_dir(path, flag)


def _load_vehicle_arg(name):
    """``--vehicle NAME``: the config it names (:func:`missions.schema.find_vehicle`), or None."""
    if name is None:
        return None
    from tiltsil.config import load_vehicle
    from tiltsil.errors import ConfigError

    from .schema import find_vehicle

    try:
        return load_vehicle(find_vehicle(str(name)))
    except ConfigError as e:
        raise ConfigError(f"--vehicle {name!r}: {e}") from None


def _mission_from_log(path: str, seed, extract_dir=None, vehicle=None):
    import dataclasses

    from tiltsil.logs.replay import read_log
    from .resimulate import mission_from_log

    m = mission_from_log(read_log(path), vehicle=vehicle, extract_dir=extract_dir)
    return dataclasses.replace(m, seed=int(seed)) if seed is not None else m


def _fly(args) -> int:
    from tiltsil.errors import TiltsilError

    from .runner import fly
    from .schema import load_mission

    if (args.mission is None) == (args.from_log is None):
        raise TiltsilError("fly: give a MISSION.toml or --from LOG.mcap (one of them)")
    if args.from_log is None:
        mission = load_mission(args.mission, seed=args.seed, vehicle=args.vehicle)
        out = Path(args.out) if args.out else Path("tiltsil-runs") / mission.name
        _check_out_dir(out)
    else:
        name = _mission_from_log(args.from_log, args.seed).name
        out = Path(args.out) if args.out else Path("tiltsil-runs") / name
        _check_out_dir(out)
        # the attached files, extracted beside the new log (which attaches them in turn)
        mission = _mission_from_log(args.from_log, args.seed, extract_dir=out / "from-log", vehicle=_load_vehicle_arg(args.vehicle))
    import dataclasses

    if getattr(args, "allocation", None):
        v = mission.vehicle
        v = dataclasses.replace(v, controller=dataclasses.replace(v.controller, allocation=args.allocation))
        mission = dataclasses.replace(mission, vehicle=v)
    if getattr(args, "force_limit", None):
        v = mission.vehicle
        v = dataclasses.replace(v, controller=dataclasses.replace(v.controller, force_limit=args.force_limit))
        mission = dataclasses.replace(mission, vehicle=v)
    if getattr(args, "setpoints", None):
        mission = dataclasses.replace(mission, setpoints=args.setpoints)
    if getattr(args, "estimator", None):
        mission = dataclasses.replace(mission, estimator=args.estimator)
    stop_event = signals.active().use_event()  # the loop stops at a tick; see tiltsil.signals
    err = sys.stderr
    from .precheck import preflight_check

    if not args.json:
        for line in preflight_check(mission).lines():
            print(line, file=err)
    progress_cb, finish = _progress(args.json)
    try:
        res = fly(mission, out, progress=progress_cb, plots=not args.no_plots, stop_event=stop_event)
    finally:
        finish()
    s = res.summary.to_dict()
    if args.json:
        s["preflight"] = res.preflight.to_dict()
        s["mcap"] = str(res.mcap_path) if res.mcap_path else None
        s["plots"] = [str(p) for p in res.plot_paths]
        print(json.dumps(s))
        return 0
    _table(s, res)
    return 0


def _progress(quiet: bool):
    if quiet or not sys.stderr.isatty():
        return None, lambda: None
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    prog = Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.fields[info]}"), TimeElapsedColumn(), transient=True)
    prog.start()
    task = prog.add_task("flying", total=1.0, info="")

    def cb(sim_s: float, limit_s: float, kind: str) -> None:
        prog.update(task, completed=min(1.0, sim_s / limit_s), info=f"t = {sim_s:6.1f} s  step: {kind}")

    return cb, prog.stop


def _table(s: dict, res) -> None:
    from .flight_table import print_flight_table

    print_flight_table(s, f"{s['mission']} ({s['vehicle']}, seed {s['seed']})")
    if res.mcap_path:
        print(f"log: {res.mcap_path}")
    for p in res.plot_paths:
        print(f"plot: {p}")


def _jsonable(o):
    """JSON-safe copy: non-finite floats as the log's strings ("nan", "inf", "-inf")."""
    from tiltsil.logs.recorder import clean

    return clean(o)


def _replay_estimate(args) -> int:
    from tiltsil.errors import TiltsilError
    from tiltsil.logs import estimate_check

    if args.log.endswith(".tlog"):
        if args.config is None:
            raise TiltsilError("replay --estimate LOG.tlog: give the vehicle with --config VEHICLE.toml (the filter's sensor models)")
        from tiltsil.config import load_vehicle

        res = estimate_check.check_tlog(args.log, load_vehicle(args.config), ulog=args.ulog)
    else:
        if args.ulog:
            raise TiltsilError("replay --estimate --ulog: only with a bridge --record-sensors .tlog")
        res = estimate_check.check_mcap(args.log)
    if args.json:
        print(json.dumps(_jsonable(res)))
        return 0
    print(f"{res['log']}: {res['estimator']}")
    for who in ("tiltsil", "px4_ekf2"):
        f = res.get(who)
        if not f:
            continue
        print(f"  {who}: " + ", ".join(f"{k} {_fmt(v)}" for k, v in f.items() if not isinstance(v, dict)))
        for k, v in f.items():
            if isinstance(v, dict):
                print(f"    {k}: " + ", ".join(f"{a} {_fmt(b)}" for a, b in v.items()))
    if res.get("ratio_tiltsil_to_px4"):
        print("  tiltsil / PX4 EKF2: " + ", ".join(f"{k} {_fmt(v)}" for k, v in res["ratio_tiltsil_to_px4"].items()))
    return 0


def _replay(args) -> int:
    from tiltsil.logs.replay import replay

    if getattr(args, "estimate", False):
        return _replay_estimate(args)
    if args.out is not None and not args.no_plots:
        _check_out_dir(Path(args.out))
    from . import resimulate as resimulator

    config = args.config
    if config is not None:
        from .schema import find_vehicle

        config = find_vehicle(str(config))  # NAME: NAME.toml here, as --vehicle of fly
    res = replay(args.log, out_dir=args.out, plots=not args.no_plots, config=config, resimulate=args.resimulate or args.closed_loop,
                 closed_loop=args.closed_loop, resimulator=resimulator, thrust_model=args.thrust_model)
    for line in res.get("warnings") or ():
        print(f"tiltsil replay: warning: {line}", file=sys.stderr)
    if args.json:
        res = dict(res)
        res.pop("events", None)
        print(json.dumps(_jsonable(res)))
        return 0
    if res["source"].startswith("px4-ulog"):
        return _print_ulog(res)
    from rich.console import Console

    c = Console()
    c.print(f"[bold]{res['mission']}[/] ({res['vehicle']}): log status {res['status']} {res['status_detail'] or ''}")
    if res.get("note"):
        c.print(f"[yellow]{res['note']}[/]")
    _print_check(c, res)
    pre = res["preflight"] or {}
    c.print(f"pre-flight: feasible {pre.get('feasible')}, in wind {pre.get('feasible_in_wind')}, margin min {pre.get('margin_min')}")
    for k, v in (res["summary"] or {}).items():
        if k not in ("failures", "verdict_reasons", "timestamp"):
            c.print(f"  {k}: {_fmt(v)}")
    for e in res["events"]:
        c.print(f"  t = {e['time_us'] * 1e-6:7.2f} s  steps[{e['step_index']}] {e['kind']}: {e['event']} {e['detail']}")
    for p in res["plots"]:
        c.print(f"plot: {p}")
    return 0


# ---------------------------------------------------------------------------- tiltsil mission
MISSION_EPILOG = """\
connections (one of):
  --connect URL    an autopilot that runs: udpin://0.0.0.0:14540 (PX4 SITL / tiltsil autopilot
                   instance 0), serial:///dev/ttyACM0:921600 (a Pixhawk), tcpout://HOST:PORT
  --px4 PATH       start PX4 SITL + tiltsil bridge (tiltsil sitl) for the mission; PATH may also
                   come from TILTSIL_PX4
  (neither)        start tiltsil bridge + tiltsil autopilot on free loopback ports

capabilities: full pose iff the autopilot has the INT32 parameter TS_FULL_POSE = 1 (tiltsil
autopilot); against stock PX4 a mission with attitude steps is refused before arming.
exit status: 0 flown (see the verdict), 1 link lost, 2 refused / bad input, 130 Ctrl-C.
"""


def register_mission(subparsers) -> None:
    import argparse

    m = subparsers.add_parser("mission", help="fly mission files over MAVLink (PX4 SITL, a Pixhawk, tiltsil autopilot)",
                              description="Missions over MAVLink with MAVSDK.")
    msub = m.add_subparsers(dest="mission_command", metavar="SUBCOMMAND")
    msub.required = True
    r = msub.add_parser("run", help="fly MISSION.toml over MAVLink (the same files as 'tiltsil fly')",
                        description="Fly MISSION.toml through MAVSDK: pre-flight envelope check, capability check, "
                        "health, arm, offboard full-pose setpoints (or an uploaded mission), live display, MCAP, summary.",
                        epilog=MISSION_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("mission", help="mission TOML file or a shipped mission name (e.g. pil_beta61)")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--connect", metavar="URL", help="MAVSDK URL of a running autopilot")
    g.add_argument("--px4", metavar="PATH", nargs="?", const="", default=None,
                   help="PX4 SITL build to start (default: $TILTSIL_PX4)")
    r.add_argument("-i", "--instance", type=int, default=None,
                   help="PX4 instance with --px4 (ports 4560+i, 14540+i; default: the first free one)")
    r.add_argument("--speed-factor", type=float, default=1.0, metavar="K",
                   help="simulation speed x real time for the helpers it starts (PX4_SIM_SPEED_FACTOR)")
    r.add_argument("--via", choices=("offboard", "mission"), default="offboard",
                   help="offboard setpoints (default), or upload the waypoints and fly AUTO.MISSION")
    r.add_argument("--allow-infeasible", action="store_true", help="fly even if the pre-flight envelope check fails")
    r.add_argument("--full-pose", choices=("auto", "yes", "no"), default="auto",
                   help="full-pose capability: discovered (auto, TS_FULL_POSE) or stated")
    r.add_argument("--connect-timeout", type=float, default=30.0, metavar="S", help="wait this long for an autopilot [s]")
    r.add_argument("--link-timeout", type=float, default=10.0, metavar="S",
                   help="no telemetry for this long (wall) = link lost [s]")
    r.add_argument("--out", default=None, help="output directory (default: tiltsil-runs/<mission name>)")
    r.add_argument("--seed", type=int, default=None, help="override the mission's seed")
    r.add_argument("--vehicle", default=None, metavar="VEHICLE.toml",
                   help="fly on this vehicle config instead of the mission's (as tiltsil fly --vehicle)")
    r.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    r.add_argument("--json", action="store_true", help="print one JSON object (summary) on stdout")
    r.set_defaults(func=_mission_run)


def _mission_run(args) -> int:
    from .live_display import LiveDisplay
    from .mavlink_runner import run
    from .schema import load_mission

    mission = load_mission(args.mission, seed=args.seed, vehicle=args.vehicle)
    px4 = args.px4
    if px4 == "":
        import os

        px4 = os.environ.get("TILTSIL_PX4") or None
        if px4 is None:
            from tiltsil.errors import TiltsilError

            raise TiltsilError("--px4 without PATH and no TILTSIL_PX4 set: name a PX4 SITL build (bin/px4 and etc/)")
    out = Path(args.out) if args.out else Path("tiltsil-runs") / mission.name
    from .mavlink_runner import mavsdk_log_to

    mavsdk_log_to(out / "mavsdk.log")
    with LiveDisplay(f"{mission.name} ({mission.vehicle.name})", quiet=False, live=None if not args.json else False) as disp:
        res = run(mission, connect=args.connect, px4=px4, instance=args.instance, speed_factor=args.speed_factor, via=args.via,
                  allow_infeasible=args.allow_infeasible, full_pose=args.full_pose, out_dir=out,
                  connect_timeout_s=args.connect_timeout, link_timeout_s=args.link_timeout, display=disp, plots=not args.no_plots)
    s = res.summary
    if args.json:
        print(json.dumps(s))
        return res.exit_code
    from .flight_table import print_flight_table

    print_flight_table(s, f"{s['mission']} over MAVLink ({s['backend']}: {s['autopilot_version']}, via {s['via']})",
                       extra=(("status", "status"), ("full_pose", "full pose commanded"), ("saturation_events", "saturation events")))
    if s.get("mcap"):
        print(f"log: {s['mcap']}")
    for p in s.get("plots") or []:
        print(f"plot: {p}")
    return res.exit_code


def _print_check(c, res: dict) -> None:
    c.print(f"envelope check ({res.get('config') or 'the log'}):")
    keys = ("duration_s", "envelope_margin_min", "outside_envelope_s", "saturated_s")
    keys += ("px4_motor_command_max", "tiltsil_thrust_ratio_max", "attitude_error_deg_max") if res["source"].startswith("px4") else ("max_thrust_ratio",)
    for k in keys:
        c.print(f"  {k}: {_fmt(res.get(k))}")
    for k, v in (res.get("topics_used") or {}).items():
        c.print(f"  {k} from: {v}")
    if res.get("topics_absent"):
        c.print(f"  absent: {', '.join(res['topics_absent'])}")
    r = res.get("resimulation")
    if r:
        c.print(f"re-simulation ({r['mode']}): max departure {_fmt(r.get('max_departure_m'))} m over {r.get('samples')} samples")


def _print_ulog(res: dict) -> int:
    from rich.console import Console

    c = Console()
    if res["source"] == "px4-ulog":
        c.print(f"[bold]{res['log']}[/] (PX4 ULog {(res.get('px4') or {}).get('ver_hw', '')}, airframe {res.get('airframe')}) vs {res['vehicle']}")
    else:
        c.print(f"[bold]{res['log']}[/] (ulog2mcap of {res.get('ulog')}: {res.get('vehicle_type') or 'vehicle type unknown'}; "
                f"mapping: {res.get('mapping') or 'not recorded'})")
    mp = res.get("mapping")
    if isinstance(mp, dict):
        c.print(f"  PX4 mapping ({mp['vehicle']}): {mp['source']}")
        for m in mp["motors"]:
            c.print(f"    Motor{m['number']} ({m['role']}): {', '.join(m['outputs']) or '-'}")
        for sv in mp["servos"]:
            c.print(f"    Servo{sv['number']} ({sv['role']}): {', '.join(sv['outputs']) or '-'}")
        for u in mp["unknown"]:
            c.print(f"    unknown: {u}")
    _print_check(c, res)
    for p in res["plots"]:
        c.print(f"plot: {p}")
    return 0
