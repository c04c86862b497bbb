"""The ``tiltsil`` command: one entry point, subcommands registered by each package.

Each package that offers commands has a ``cli`` module with ``register(subparsers)``; it adds
its sub-parser(s) and sets ``func`` (called with the parsed args, returning an exit code).
User errors (:class:`~tiltsil.errors.TiltsilError`) print one line, exit code 2; Ctrl-C exits
130 (SIGTERM 143, named) after the command's own clean-up has run.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from tiltsil.errors import TiltsilError

# Packages whose ``cli`` module registers subcommands, in help order.
_COMMAND_MODULES = ("tiltsil.app.reproduce", "tiltsil.allocator.cli", "tiltsil.missions.cli", "tiltsil.logs.cli", "tiltsil.bridge.cli", "tiltsil.autopilot.cli", "tiltsil.campaigns.cli")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tiltsil",
        description="Tilt-rotor quadrotor toolkit: feasibility envelope, simulator, PX4 bridge, autopilot, missions.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in _COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as e:  # a package without commands yet
            if e.name == name:
                continue
            raise
        mod.register(sub)
    from tiltsil.logs.live_cli import add_live_flags

    add_live_flags(sub)  # --foxglove on fly, mission run, bridge, autopilot (the live view, docs/logs.md)
    _mark_required(parser)
    return parser


def _mark_required(parser: argparse.ArgumentParser) -> None:
    """Prefix the help of every required option, in every subcommand, with "(required)"."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in set(action.choices.values()):
                _mark_required(child)
        elif action.required and action.option_strings and not (action.help or "").startswith("(required)"):
            action.help = "(required)" + (f" {action.help}" if action.help else "")


def main(argv: list[str] | None = None) -> int:
    from tiltsil.signals import StopSignals

    # SIGINT/SIGTERM honoured at any moment, even inside a numba compile (tiltsil.signals)
    with StopSignals("tiltsil"):
        parser = build_parser()
        try:
            args = parser.parse_args(argv)  # checked types (tiltsil.argtypes) raise TiltsilError
            from tiltsil import compile_notice

            compile_notice.install()  # after parsing: ``--help`` never imports numba
            return int(args.func(args) or 0)
        except TiltsilError as e:
            print(f"tiltsil: error: {e}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            from tiltsil import signals

            signum = signals.active().signum
            name = signals.signal_name(signum) if signum is not None else "SIGINT"
            print(f"tiltsil: {name}: interrupted", file=sys.stderr)
            return signals.exit_code(signum) if signum is not None else 130
        except BrokenPipeError:
            return 0


if __name__ == "__main__":
    sys.exit(main())
