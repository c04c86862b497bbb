"""``tiltsil autopilot``: the built-in controller behind PX4's simulator and MAVLink faces."""

from __future__ import annotations

import argparse
import json
import math
import signal
import socket
import sys
from pathlib import Path

from tiltsil import argtypes
from tiltsil.errors import TiltsilError

_DEFAULT_VEHICLE = Path(__file__).resolve().parent.parent / "configs" / "paper_pil.toml"


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "autopilot",
        help="PX4 stand-in: the paper's controller behind PX4's simulator link and MAVLink/MAVSDK face",
        description=(
            "Connects to a simulator (tiltsil bridge) on TCP 4560+i as PX4 SITL does, answers every "
            "HIL_SENSOR with one HIL_ACTUATOR_CONTROLS (lockstep), and serves MAVSDK on UDP 14540+i and "
            "QGroundControl on UDP 14550 in PX4's dialect (PX4 modes, COMMAND_ACK, params, offboard "
            "position + attitude setpoints). Runs until Ctrl-C / SIGTERM or until the simulator closes "
            "the link."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--config", "--vehicle", "-c", dest="vehicle", metavar="VEHICLE.toml", default=str(_DEFAULT_VEHICLE),
                   help="vehicle config TOML (the bridge's --config)")
    p.add_argument("--instance", "-i", type=argtypes.integer("--instance", 0, 249), default=0, help="PX4 instance i: sysid i+1, ports 4560+i, 14540+i, 14580+i, 18570+i")
    p.add_argument("--sim-host", default="127.0.0.1", help="simulator (bridge) host")
    p.add_argument("--sim-port", type=argtypes.port("--sim-port"), default=None, help="simulator TCP port [4560+i]")
    p.add_argument("--bind", default="127.0.0.1", help="address the UDP endpoints bind to")
    p.add_argument("--target", default="127.0.0.1", help="address telemetry is sent to until a peer talks to us")
    p.add_argument("--mavsdk-port", type=argtypes.port("--mavsdk-port"), default=None, help="remote UDP port of the API link [14540+i]")
    p.add_argument("--mavsdk-local-port", type=argtypes.port("--mavsdk-local-port"), default=None, help="local UDP port of the API link [14580+i]")
    p.add_argument("--qgc-port", type=argtypes.port("--qgc-port", allow_zero=True), default=14550, help="remote UDP port of the GCS link (0: no GCS link)")
    p.add_argument("--qgc-local-port", type=argtypes.port("--qgc-local-port"), default=None, help="local UDP port of the GCS link [18570+i]")
    p.add_argument("--speed-factor", type=float, default=1.0,
                   help="expected sim speed / real time; scales COM_OF_LOSS_T like PX4_SIM_SPEED_FACTOR")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", help="set a parameter at start (repeatable)")
    p.add_argument("--trace", default=None, metavar="FILE", help="write the estimate trajectory (JSON lines, 50 Hz of sim time) at exit")
    p.add_argument("--json", action="store_true", help="print the status at exit as JSON on stdout")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress messages on stderr")
    p.set_defaults(func=run)


def run(args) -> int:
    from tiltsil.config import load_vehicle

    from .runner import Autopilot, Ports

    cfg = load_vehicle(args.vehicle)
    if not (math.isfinite(args.speed_factor) and 0 < args.speed_factor <= 1000):
        raise TiltsilError(f"--speed-factor {args.speed_factor}: expected a number in (0, 1000]")
    if args.trace:
        from tiltsil.paths import check_out_dir

        check_out_dir(Path(args.trace).expanduser().absolute().parent, flag=f"--trace {args.trace}: its folder")
        if Path(args.trace).is_dir():
            raise TiltsilError(f"--trace {args.trace}: is a directory")
    for flag, host in (("--sim-host", args.sim_host), ("--bind", args.bind), ("--target", args.target)):
        try:
            socket.getaddrinfo(host, None, socket.AF_INET)
        except (OSError, UnicodeError) as e:
            raise TiltsilError(f"{flag} {host!r}: not an IPv4 host ({getattr(e, 'strerror', None) or e})") from None
    ports = Ports(instance=args.instance, sim_host=args.sim_host, sim_port=args.sim_port, bind_host=args.bind,
                  target_host=args.target, mavsdk_port=args.mavsdk_port, mavsdk_local_port=args.mavsdk_local_port,
                  qgc_port=args.qgc_port, qgc_local_port=args.qgc_local_port)
    from .params import ParamStore

    params, check = [], ParamStore(cfg)  # checked before any socket is opened
    for item in args.param:
        name, sep, value = item.partition("=")
        if not sep or name not in check:
            raise TiltsilError(f"--param {item!r}: expected NAME=VALUE with a known parameter name")
        why = check.refusal(name, value)
        if why is not None:
            raise TiltsilError(f"--param {item!r}: {why}")
        params.append((name, value))
    log = (lambda s: None) if args.quiet else (lambda s: print(f"tiltsil autopilot: {s}", file=sys.stderr, flush=True))
    try:
        ap = Autopilot(cfg, ports, speed_factor=args.speed_factor, trace_every=5 if args.trace else 0, log=log)
        ap.observer = getattr(args, "live_observer", None)  # (--foxglove: the live view)
    except OSError as e:
        raise TiltsilError(f"cannot open the MAVLink UDP endpoints: {e}") from None
    for name, value in params:
        ap.params.set(name, float(value))

    from tiltsil import signals

    stop = signals.active()
    stop.on_stop(ap.stop)
    log(f"sysid {ap.sysid}; MAVSDK link udp {ports.bind_host}:{ap.ports.mavsdk_local_port} -> "
        f"{ports.target_host}:{ap.ports.mavsdk_port}"
        + (f"; GCS link {ap.ports.qgc_local_port} -> {ap.ports.qgc_port}" if ap.ports.qgc_port else ""))
    ap.run()
    got = [stop.signum] if stop.signum is not None else []
    if args.trace:
        from tiltsil.atomic_io import atomic_write_text

        atomic_write_text(args.trace, "".join(
            json.dumps({"time_us": tp.time_us, "position_ned": [float(x) for x in tp.position_ned],
                        "velocity_ned": [float(x) for x in tp.velocity_ned],
                        "quat": [float(x) for x in tp.quat], "mode": tp.mode, "armed": tp.armed}) + "\n"
            for tp in ap.trace))
    status = ap.status()
    status["exit"] = (signal.Signals(got[0]).name if got else
                      ("simulator closed" if status["sim_disconnected"] else "stopped"))
    if args.json:
        print(json.dumps(status, indent=2))
    else:
        log(f"exit ({status['exit']}): {status['sensor_steps']} sensor steps, {status['answered_steps']} answered, "
            f"sim time {status['sim_time_s']} s, mode {status['mode']}, armed {status['armed']}")
    return 130 if got and got[0] == signal.SIGINT else 0
