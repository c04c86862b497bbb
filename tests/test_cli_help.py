"""Every subcommand's --help: a description, and "(required)" on every option it cannot run without."""

import argparse

import pytest

from tiltsil.app.cli import build_parser


def _subcommands(parser, prefix=()):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                yield prefix + (name,), child
                yield from _subcommands(child, prefix + (name,))


SUBCOMMANDS = list(_subcommands(build_parser()))


@pytest.mark.parametrize("path,parser", SUBCOMMANDS, ids=[" ".join(p) for p, _ in SUBCOMMANDS])
def test_help_has_a_description_and_marks_required_options(path, parser):
    assert parser.description, f"tiltsil {' '.join(path)} has no description"
    for a in parser._actions:
        if a.required and a.option_strings:
            assert (a.help or "").startswith("(required)"), (path, a.option_strings)


def test_envelope_options_checked_at_run_time_are_marked():
    """--config (and check's --phi/--theta) are validated by the command, with a one-line error,
    rather than by argparse; their help still says they are required."""
    helps = {tuple(p): c.format_help() for p, c in SUBCOMMANDS}
    assert "(required) vehicle TOML" in helps[("envelope", "grid")]
    assert "(required) roll" in helps[("envelope", "check")] and "(required) pitch" in helps[("envelope", "check")]
    assert "(required) vehicle config" in helps[("bridge",)]
    assert "(required) vehicle config" in helps[("bridge",)]


def test_command_table_names_what_each_module_registers():
    """tiltsil.app.cli imports only the module of the command named (start-up); its table must say
    exactly which commands each module registers, or a command would vanish."""
    import importlib

    from tiltsil.app.cli import _COMMAND_MODULES, _modules_for

    for mod, names in _COMMAND_MODULES.items():
        p = argparse.ArgumentParser()
        sub = p.add_subparsers()
        importlib.import_module(mod).register(sub)
        assert tuple(sub.choices) == names, mod
        for n in names:
            assert _modules_for([n, "--help"]) == [mod]
    assert _modules_for(["--help"]) == _modules_for([]) == _modules_for(["nonsense"]) == list(_COMMAND_MODULES)
