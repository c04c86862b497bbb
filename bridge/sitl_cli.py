"""``tiltsil sitl``: real PX4 SITL and ``tiltsil bridge`` in one command (:mod:`bridge.px4_sitl`)."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from tiltsil import argtypes, signals
from tiltsil.errors import TiltsilError

#: deadline after Ctrl-C/SIGTERM [s]: PX4's stop timeout (20 s) + the bridge's (5 s)
STOP_GRACE_S = 25.0

EPILOG = """\
PATH is a PX4 SITL build: build/px4_sitl_default of a PX4-Autopilot checkout (a fork with your own
firmware too), or a folder laid out like it (bin/px4, etc/init.d-posix/). It is only read: PX4 runs
from a private copy with the vehicle's airframe installed, as px4 -d -i N -w RUN/rootfs RUN/px4/etc
in a fresh private run directory (fresh parameters; nothing is written into PATH or PX4's
compile-time build tree).

instances: without -i, the first N whose /tmp/px4_lock-N no PX4 holds (the lock files are shared
by every network namespace on the machine); -i N taken -> exit 2 naming the holder's pid.

endpoints of instance N (all 127.0.0.1):
  simulator   tcp 4560+N   (the bridge listens, PX4 connects)
  MAVSDK      udpin://0.0.0.0:14540+N   (PX4's API/offboard link sends there; 14549 for N > 9)
  QGC         udp 14550    (PX4's GCS link, every instance, from local port 18570+N)

--hitl: PX4's HITL path on the host, the Pixhawk session rehearsed: PX4's non-lockstep build
(bin-nolockstep/px4 beside bin/, or build/px4_sitl_nolockstep) with SYS_HITL 1, sensors -h,
commander -h, pwm_out_sim -m hil and mavlink on one end of a software null-modem (two
pseudo-terminals); tiltsil bridge --link serial://<other end>:BAUD on the other, forwarding
MAVLink to UDP 14540+N (MAVSDK: udpin://0.0.0.0:14540+N) and 14550 (QGC). Real time only.

Ctrl-C / SIGTERM stops PX4 (SIGTERM to its process group) and the bridge; PX4's console
(px4-console.log), the bridge's log and PX4's ULogs (ulog/) stay in --out. --json prints the
instance, its ports, PX4's lock/socket files, the ULogs and what PX4 wrote in its run directory.
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sitl", help="real PX4 SITL behind tiltsil bridge, in one command",
        description="Start tiltsil bridge and PX4 SITL instance N with the vehicle's airframe; run until Ctrl-C.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--px4", metavar="PATH", default=None, help="PX4 SITL build (default: $TILTSIL_PX4)")
    p.add_argument("--config", required=True, metavar="VEHICLE.toml", help="vehicle config (or a shipped name)")
    p.add_argument("-i", "--instance", type=argtypes.integer("-i", 0, 255), default=None, metavar="N",
                   help="PX4 instance: ports 4560+N, 14540+N (default: the first free one)")
    p.add_argument("--hitl", action="store_true", help="PX4's HITL path over a null-modem and the serial bridge (see below)")
    p.add_argument("--baud", type=argtypes.integer("--baud", 9600, 3000000), default=921600,
                   help="--hitl: baud rate given to PX4 and the bridge (PX4 sends at most baud/20 B/s)")
    p.add_argument("--speed-factor", type=float, default=1.0, metavar="K", help="K x real time (PX4_SIM_SPEED_FACTOR and the bridge)")
    p.add_argument("--out", default=None, metavar="DIR", help="where the console and ULogs go (default: tiltsil-runs/sitl-N)")
    p.add_argument("--seed", type=int, default=0, help="seed of the bridge's sensor noise")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="set a PX4 parameter after the airframe's defaults (repeatable)")
    p.add_argument("--json", action="store_true", help="print one JSON object (endpoints, logs, exit) on stdout at exit")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.instance is not None:  # a taken instance is refused first, before anything heavy is imported
        from .px4_instances import ensure_free

        ensure_free(args.instance)
    from tiltsil.config import load_vehicle

    from .px4_sitl import Px4Sitl, resolve_build

    build = resolve_build(args.px4)
    cfg = load_vehicle(args.config)
    err = sys.stderr
    params = {}
    for item in args.param:
        name, sep, value = item.partition("=")
        try:
            float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise TiltsilError(f"--param {item!r}: expected NAME=VALUE with a number")
        params[name] = value
    sitl = Px4Sitl(build, cfg, instance=args.instance, speed_factor=args.speed_factor, out_dir=args.out, seed=args.seed, params=params,
                   log=lambda s: print(f"tiltsil sitl: {s}", file=err, flush=True), hitl=args.hitl, baud=args.baud)
    done = threading.Event()
    # Ctrl-C / SIGTERM through the one signal policy (tiltsil.signals): the first signal ends the
    # wait; stopping PX4 (SIGTERM to its process group, up to 20 s) and then the bridge (5 s) is
    # an orderly shutdown of child processes, so this command's deadline is their timeouts, not
    # the default 1.5 s (a second signal still ends it at once).
    stop = signals.active()
    stop.grace_s = max(stop.grace_s, STOP_GRACE_S)
    stop.on_stop(done.set)
    try:
        sitl.start()
        ep = sitl.endpoints
        link = (f"  serial     PX4 on {sitl.modem.a} <-> bridge on {sitl.modem.b} @ {args.baud} (null-modem)\n" if args.hitl
                else f"  simulator  tcp://127.0.0.1:{ep.sim_port}\n")
        print(f"tiltsil sitl: PX4 {'HITL ' if args.hitl else ''}instance {ep.instance} (sysid {1 if args.hitl else ep.sysid}), "
              f"airframe {sitl.airframe.name}\n" + link +
              f"  MAVSDK     {ep.mavsdk_url}\n"
              f"  QGC        udp://127.0.0.1:14550\n"
              f"  run dir    {sitl.tmp} (PX4 -w {sitl.rootfs}; removed at exit)\n"
              f"  logs       {sitl.out_dir}\n"
              "  Ctrl-C stops both", file=err, flush=True)
        threading.Thread(target=lambda: (sitl.px4.wait(), done.set()), daemon=True).start()
        done.wait()
        got = [stop.signum] if stop.signum is not None else []
        ended = "signal " + signal.Signals(got[0]).name if got else "PX4 exited"
    finally:
        st = sitl.stop()
    print(f"tiltsil sitl: stopped ({ended}); PX4 exit {st.px4_exit}, {len(st.ulogs)} ULog(s), console {st.console}",
          file=err, flush=True)
    if args.json:
        d = st.to_dict()
        d["ended"] = ended
        print(json.dumps(d), flush=True)
    if not got:
        raise TiltsilError(f"PX4 exited by itself (code {st.px4_exit}); see {st.console}")
    return 130 if got[0] == signal.SIGINT else 0


__all__ = ["register", "run"]
