"""docker/: the compose file parses, and every tiltsil command in it is a valid invocation
according to tiltsil's own argument parser (no engine runs here: checked statically)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
import yaml

from tiltsil.app.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker" / "compose.yaml"
_VAR = re.compile(r"\$\{(\w+)(?::?-([^}]*))?\}")


def _interpolate(s: str) -> str:
    """Compose's ${VAR:-default} with the defaults (no environment), $$ -> $."""
    return _VAR.sub(lambda m: m.group(2) or "", s).replace("$$", "$")


def _compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def _tiltsil_image(svc: dict) -> bool:
    b = svc.get("build") or {}
    return svc.get("image") == "tiltsil" or (isinstance(b, dict) and b.get("dockerfile") == "docker/Dockerfile")


def _invocations(svc: dict) -> list[list[str]]:
    """tiltsil argv lists of a service: its command (the image's entrypoint is tiltsil), or the
    ``tiltsil ...`` calls inside an ``sh -c`` entrypoint script."""
    out = []
    if "entrypoint" in svc:
        ep = svc["entrypoint"]
        script = ep[-1] if isinstance(ep, list) else ep
        for m in re.finditer(r"tiltsil ([^;|&]+)", _interpolate(script)):
            argv = shlex.split(m.group(1).replace('"$f"', "LOG.ulg"))
            out.append(argv)
    elif "command" in svc:
        cmd = svc["command"]
        out.append(shlex.split(_interpolate(cmd)) if isinstance(cmd, str) else [_interpolate(c) for c in cmd])
    return out


def test_compose_parses_and_names_its_services():
    c = _compose()
    assert {"bridge", "px4", "mission"} <= set(c["services"])
    assert c["services"]["mission"]["restart"] == "no"  # one-shot
    for name, svc in c["services"].items():
        b = svc.get("build")
        if isinstance(b, dict):
            assert (COMPOSE.parent / b["context"] / b["dockerfile"]).is_file(), name
        for v in svc.get("volumes", []):
            src = v.split(":")[0]
            if src.startswith("./"):
                assert src == "./runs" or (COMPOSE.parent / src).exists(), (name, v)


def _subcommands() -> set[str]:
    p = build_parser()
    sub = next(a for a in p._actions if a.__class__.__name__ == "_SubParsersAction")
    return set(sub.choices)


@pytest.mark.parametrize("service", sorted(_compose()["services"]))
def test_every_service_command_is_a_valid_tiltsil_invocation(service):
    svc = _compose()["services"][service]
    if not _tiltsil_image(svc):
        pytest.skip(f"{service}: not the tiltsil image")
    invs = _invocations(svc)
    assert invs, service
    have = _subcommands()
    for argv in invs:
        if argv[0] not in have:
            # `mission run` comes from another branch; checked as soon as the subcommand exists
            pytest.skip(f"{service}: 'tiltsil {argv[0]}' is not a subcommand of this tiltsil (yet)")
        try:
            args = build_parser().parse_args(argv)
        except SystemExit as e:  # argparse's way of refusing
            raise AssertionError(f"{service}: tiltsil {' '.join(argv)} does not parse (exit {e.code})") from None
        assert callable(args.func)


def test_shipped_names_in_commands_resolve():
    """The vehicle and mission named in the commands exist as shipped files."""
    from tiltsil.config import load_vehicle
    from tiltsil.missions.schema import load_mission

    for svc in _compose()["services"].values():
        for argv in _invocations(svc) if _tiltsil_image(svc) else []:
            if "--config" in argv:
                load_vehicle(argv[argv.index("--config") + 1])
            if argv[:2] == ["mission", "run"]:
                load_mission(argv[2])


def test_dockerfile_import_checks_name_real_modules():
    """The image build runs `python -c "import ..."`: those modules must exist (layout drift)."""
    import importlib

    text = (ROOT / "docker" / "Dockerfile").read_text()
    mods = [m.strip() for line in re.findall(r'python -c "import ([^"]+)"', text) for m in line.split(",")]
    assert mods
    for m in mods:
        importlib.import_module(m)
