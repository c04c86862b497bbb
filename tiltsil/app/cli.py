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

# Packages whose ``cli`` module registers subcommands, in help order, with the commands each
# registers (tests/test_cli_help.py checks the names against what the modules register).
_COMMAND_MODULES = {
    "tiltsil.app.reproduce": ("reproduce",),
    "tiltsil.allocator.cli": ("envelope",),
    "tiltsil.missions.cli": ("fly", "replay", "mission"),
    "tiltsil.logs.cli": ("ulog2mcap",),
    "tiltsil.bridge.cli": ("bridge", "sitl"),
    "tiltsil.autopilot.cli": ("autopilot",),
    "tiltsil.campaigns.cli": ("campaign",),
}


def _modules_for(argv: list[str] | None) -> list[str]:
    """The command modules to import for ``argv``: only the one that registers the command named
    first (a command's own imports are all it pays for: an ``envelope check`` never imports the
    bridge), every module when no known command is named (``--help``, a typo: argparse lists all)."""
    first = argv[0] if argv else None  # the top level has no options but --help
    for mod, names in _COMMAND_MODULES.items():
        if first in names:
            return [mod]
    return list(_COMMAND_MODULES)


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The ``tiltsil`` parser; given ``argv``, with only the subcommand ``argv`` names registered."""
    parser = argparse.ArgumentParser(
        prog="tiltsil",
        description="Tilt-rotor quadrotor toolkit: feasibility envelope, simulator, PX4 bridge, autopilot, missions.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in (_modules_for(argv) if argv is not None else _COMMAND_MODULES):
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
        argv = sys.argv[1:] if argv is None else list(argv)
        parser = build_parser(argv)
        try:
            args = parser.parse_args(argv)  # checked types (tiltsil.argtypes) raise TiltsilError
            from tiltsil import kernel_load

            # the compile notice and the lean cache loader, installed when the command first imports
            # numba: ``--help`` and the commands that never compute (a taken ``sitl -i N``) never do
            kernel_load.install_on_import()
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
