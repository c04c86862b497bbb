"""``tiltsil bridge``: stand in for Gazebo as PX4's simulator (SITL over TCP, HITL over serial)."""

from __future__ import annotations

import argparse
import json
import signal
import sys
from urllib.parse import urlparse

from tiltsil import argtypes
from tiltsil.errors import TiltsilError

from .px4_instances import SIM_PORT_BASE as DEFAULT_PORT  # (light: numpy and the session load on use)

EPILOG = """\
links:
  tcp://HOST:PORT            SITL: TCP server PX4's simulator_mavlink connects to
                             (default tcp://127.0.0.1:4560+INSTANCE; 0.0.0.0 to accept other hosts)
  serial://DEVICE[:BAUD]     HITL: Pixhawk with SYS_HITL 1 (default baud 921600), e.g.
                             serial:///dev/ttyACM0:921600; MAVLink forwarded to UDP 14550/14540

lockstep (SITL): free-run until PX4's first HIL_ACTUATOR_CONTROLS with the lockstep flag, then
one 4000 us interval per answer; no answer within --lockstep-timeout-ms -> counted, the last
HIL_SENSOR re-sent, sim time held. A new PX4 gets a fresh simulation (sim time from 0).

airframes: --print-airframe sitl|hitl prints the PX4 airframe file for --config
(SITL: copy to build/px4_sitl_default/etc/init.d-posix/airframes/ and run PX4 with
PX4_SIM_MODEL=tiltsil_<name>).
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "bridge",
        help="PX4 simulator bridge (SITL lockstep over TCP, HITL over serial)",
        description="Simulate the tilt-rotor for PX4 over the simulator-MAVLink protocol (replaces Gazebo).",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--config", required=True, metavar="VEHICLE.toml", help="vehicle config")
    p.add_argument("--link", metavar="URL", help="tcp://HOST:PORT (SITL) or serial://DEVICE[:BAUD] (HITL)")
    p.add_argument("--instance", type=argtypes.integer("--instance", 0, 60000), default=0, metavar="I", help="PX4 instance: default port 4560+I")
    p.add_argument(
        "--speed-factor", type=float, default=1.0, metavar="K",
        help="SITL pacing: K x real time (1 = real time, 0 = as fast as PX4 answers); HITL is always 1",
    )
    p.add_argument("--lockstep-timeout-ms", type=float, default=100.0, metavar="MS", help="bounded lockstep wait (wall)")
    p.add_argument("--seed", type=argtypes.seed("--seed"), default=0, help="seed of the sensor-noise generator")
    p.add_argument("--max-peers", type=argtypes.integer("--max-peers", 1, 2 ** 31), default=None, metavar="N", help="exit after N PX4 sessions have ended")
    p.add_argument("--gcs-port", type=argtypes.port("--gcs-port"), default=14550, help="HITL: QGroundControl UDP port on 127.0.0.1")
    p.add_argument("--api-port", type=argtypes.port("--api-port", allow_zero=True), default=14540, help="HITL: MAVSDK/offboard UDP port on 127.0.0.1 (0 = off)")
    p.add_argument("--udp-host", default="127.0.0.1", help="HITL: host of the UDP ground-station ports")
    p.add_argument("--idle-timeout-s", type=float, default=20.0, metavar="S",
                   help="drop a peer that sends no valid MAVLink frame within S s of connecting")
    p.add_argument("--print-airframe", choices=("sitl", "hitl"), help="print the PX4 airframe file and exit")
    p.add_argument("--json", action="store_true", help="print one JSON status object on stdout at exit")
    p.add_argument("--quiet", action="store_true", help="only faults and errors on stderr")
    p.add_argument("--record-actuators", metavar="FILE.csv", default=None,
                   help="append every accepted HIL_ACTUATOR_CONTROLS (time, armed, controls, thrust ratios) to this CSV")
    p.set_defaults(func=run)

    from .sitl_cli import register as register_sitl

    register_sitl(subparsers)


def parse_link(link: str | None, instance: int) -> tuple[str, dict]:
    if instance < 0:
        raise TiltsilError(f"--instance {instance}: must be >= 0")
    if link is None:
        return "tcp", {"host": "127.0.0.1", "port": DEFAULT_PORT + instance}
    u = urlparse(link)
    if u.scheme == "tcp":
        if instance:
            raise TiltsilError("--link tcp://... and --instance: give one (the port is in the link)")
        try:
            port = u.port if u.port is not None else DEFAULT_PORT
        except ValueError:
            raise TiltsilError(f"--link {link!r}: bad port") from None
        return "tcp", {"host": u.hostname or "127.0.0.1", "port": port}
    if u.scheme == "serial":
        path = (u.netloc + u.path) if u.netloc else u.path
        baud = 921600
        head, sep, tail = path.rpartition(":")
        if sep and tail.isdigit():
            path, baud = head, int(tail)
        if not path:
            raise TiltsilError(f"--link {link!r}: expected serial:///dev/ttyACM0[:BAUD]")
        return "serial", {"device": path, "baud": baud}
    raise TiltsilError(f"--link {link!r}: expected tcp://HOST:PORT or serial://DEVICE[:BAUD]")


def _positive(flag: str, x: float) -> float:
    if not (x > 0 and x < 1e9):
        raise TiltsilError(f"{flag} {x}: expected a positive number of seconds")
    return x


def physics_factory(cfg, seed: int):
    """make_physics(peer_index) -> (Simulator, SensorSuite), fresh for each peer."""
    try:
        from tiltsil.vehicle_model.sensors import SensorSuite
        from tiltsil.vehicle_model.simulator import Simulator
    except ImportError as e:  # a checkout without the simulator
        raise TiltsilError(f"the simulator is not available ({e})") from None

    import numpy as np

    def make(peer_index: int):
        ss = np.random.SeedSequence([seed, peer_index])
        sim_seed, sens_seed = ss.spawn(2)
        sim = Simulator(cfg, rng=np.random.default_rng(sim_seed))
        suite = SensorSuite(cfg, np.random.default_rng(sens_seed))
        return sim, suite

    return make


def run(args) -> int:
    from tiltsil.config import load_vehicle

    from .airframe import airframe_text
    from .session import SessionOptions

    cfg = load_vehicle(args.config)
    if args.print_airframe:
        sys.stdout.write(airframe_text(cfg, args.print_airframe))
        return 0
    kind, where = parse_link(args.link, args.instance)
    try:
        opts = SessionOptions(
            hitl=kind == "serial",
            speed_factor=1.0 if kind == "serial" else args.speed_factor,
            timeout_s=args.lockstep_timeout_ms / 1000.0,
            record_actuators=args.record_actuators,
            observer=getattr(args, "live_observer", None),
        )
    except ValueError as e:
        raise TiltsilError(str(e)) from None
    if kind == "serial" and args.speed_factor != 1.0:
        print("tiltsil bridge: HITL runs in real time; --speed-factor ignored", file=sys.stderr)
    make = physics_factory(cfg, args.seed)

    def log(line: str) -> None:
        if not args.quiet or "fault" in line or "lost" in line or "cannot" in line:
            print(line, file=sys.stderr, flush=True)

    if kind == "tcp":
        from .sitl import SitlServer

        server = SitlServer(cfg, make, host=where["host"], port=where["port"], options=opts, log=log, max_peers=args.max_peers,
                            idle_timeout_s=_positive("--idle-timeout-s", args.idle_timeout_s))
        try:
            server.bind()
        except OSError as e:
            raise TiltsilError(f"cannot listen on tcp://{where['host']}:{where['port']} ({e.strerror})") from None
    else:
        from .hitl import HitlBridge

        server = HitlBridge(
            cfg, make, where["device"], where["baud"], log=log, options=opts,
            gcs_addr=(args.udp_host, args.gcs_port),
            api_addr=(args.udp_host, args.api_port) if args.api_port else None,
        )

    from tiltsil import signals

    stop = signals.active()
    stop.on_stop(server.stop)
    try:
        server.serve()
    finally:
        status = server.status()
        status["vehicle"] = cfg.name
        if args.json:
            print(json.dumps(status, default=_jsonable), flush=True)
        if not args.quiet:
            print(
                f"tiltsil bridge: stopped: {status['peers']} peers, {status['steps']} steps, "
                f"{status['timeouts']} timeouts, faults {status['faults'] or 'none'}",
                file=sys.stderr,
                flush=True,
            )
    return 130 if stop.signum == signal.SIGINT else 0


def _jsonable(o):
    import numpy as np

    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    return str(o)
