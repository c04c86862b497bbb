"""``--foxglove [HOST:PORT]`` on ``fly``, ``mission run``, ``bridge`` and ``autopilot``.

Added to those commands' parsers by the ``tiltsil`` entry point (:func:`add_live_flags`, called
once every package has registered its commands): each command's function is wrapped so that the
live view (:mod:`logs.live_view`) serves for the command's lifetime. ``fly`` and ``mission run``
record through :class:`logs.recorder.McapRecorder`, which hands every message to the active view;
``bridge`` and ``autopilot`` write no MCAP and get an observer instead (``args.live_observer``,
:mod:`logs.live_state`) that their loops call each step.
"""

from __future__ import annotations

import functools
import sys

HELP = ("serve the flight's channels live to Foxglove (open 'Foxglove WebSocket' at ws://HOST:PORT; "
        "default 127.0.0.1:8765, port 0: any free port)")


def add_argument(parser) -> None:
    parser.add_argument("--foxglove", nargs="?", const="", default=None, metavar="HOST:PORT", help=HELP)


def add_live_flags(subparsers) -> None:
    """Add ``--foxglove`` to fly, mission run, bridge and autopilot (those that exist)."""
    import argparse

    ch = subparsers.choices
    targets = [(ch[n], n) for n in ("fly", "bridge", "autopilot") if n in ch]
    if "mission" in ch:
        for a in ch["mission"]._actions:
            if isinstance(a, argparse._SubParsersAction) and "run" in a.choices:
                targets.append((a.choices["run"], "mission run"))
    for parser, name in targets:
        if any("--foxglove" in a.option_strings for a in parser._actions):
            continue
        add_argument(parser)
        func = parser.get_default("func")
        if func is not None:
            parser.set_defaults(func=_wrapped(func, name))


def _wrapped(func, name: str):
    @functools.wraps(func)
    def run(args):
        if getattr(args, "foxglove", None) is None:
            return func(args)
        from . import live_view

        view = live_view.start(args.foxglove, name=f"tiltsil {name}")
        print(f"tiltsil {name}: live Foxglove view on {view.url} (Foxglove: Open connection -> Foxglove WebSocket)", file=sys.stderr, flush=True)
        try:
            if name in ("bridge", "autopilot"):
                args.live_observer = observer(name, args, view)
            return func(args)
        finally:
            live_view.stop()

    return run


def observer(kind: str, args, view):
    """The per-step callback of ``bridge`` (``(time_us, VehicleState, ActuatorCommand)``) or
    ``autopilot`` (``(time_us, estimate, setpoint, outputs)``)."""
    from tiltsil.config import load_vehicle
    from tiltsil.vehicle_model.sensors import DEFAULT_UTC_EPOCH_US

    from .live_state import StatePublisher

    cfg = load_vehicle(args.config if kind == "bridge" else args.vehicle)
    pub = StatePublisher(view, cfg, epoch_ns=DEFAULT_UTC_EPOCH_US * 1000)
    if kind == "bridge":
        def on_step(t_us, state, cmd=None):
            pub.vehicle(t_us, state.position_ned, state.quat, state.velocity_ned, rotor_speed_rad_s=state.rotor_speed_rad_s, tilt_rad=state.tilt_rad)
    else:
        def on_step(t_us, est, sp=None, outputs=None):
            pub.vehicle(t_us, est.position_ned, est.quat, est.velocity_ned, tilt_rad=getattr(outputs, "tilt_rad", None),
                        thrust_n=getattr(outputs, "thrust_n", None), setpoint_position_ned=getattr(sp, "position_ned", None),
                        setpoint_quat=getattr(sp, "quat", None))
    on_step.publisher = pub
    return on_step
