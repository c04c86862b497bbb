"""Shipped files (package data) and how user-given names resolve to them.

The vehicle configs live in ``configs/`` (import name ``tiltsil.configs``), the paper's
missions in ``missions/paper/`` (``tiltsil.missions``, folder ``paper``), the generated PX4
airframes in ``bridge/airframes/`` (``tiltsil.bridge``). They are found through
the import system (:func:`importlib.util.find_spec`, the same lookup :mod:`importlib.resources`
makes, without importing the package), so they work from a plain wheel install with no source tree.

A user names a shipped file as in the repository -- ``configs/paper_pil.toml`` -- or by its bare
name -- ``paper_pil``; a path that exists on disk always wins (the user's own file first).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

from tiltsil.errors import ConfigError

#: kind -> (package, folder inside it, prefixes a user may write in front of the name)
_SHIPPED = {
    "vehicle config": ("tiltsil.configs", "", ("configs/",)),
    "mission": ("tiltsil.missions", "paper", ("missions/paper/", "paper/", "missions/")),
    "campaign": ("tiltsil.campaigns", "paper", ("campaigns/paper/", "paper/", "campaigns/")),
}


def _package_dir(pkg: str) -> Path:
    spec = importlib.util.find_spec(pkg)
    if spec is None or not spec.submodule_search_locations:
        raise ConfigError(f"{pkg}: package data not found (is tiltsil installed?)")
    return Path(list(spec.submodule_search_locations)[0])


def shipped_dir(kind: str) -> Path:
    """The folder of the shipped files of ``kind`` ("vehicle config" or "mission")."""
    pkg, sub, _ = _SHIPPED[kind]
    root = _package_dir(pkg)
    return root / sub if sub else root


def shipped_names(kind: str) -> list[str]:
    """Bare names (no ``.toml``) of the shipped files of ``kind``, sorted."""
    return sorted(p.stem for p in shipped_dir(kind).glob("*.toml"))


def shipped_airframes_dir() -> Path:
    """The folder of the generated PX4 airframe files (``bridge/airframes``)."""
    return _package_dir("tiltsil.bridge") / "airframes"


def resolve(name: str | Path, kind: str) -> Path:
    """The file a user means by ``name``: an existing path as given, else a shipped file.

    ``configs/paper_pil.toml``, ``paper_pil.toml`` and ``paper_pil`` all name the shipped
    ``paper_pil`` config when no such path exists relative to the working directory. A name
    that is neither gives one :class:`ConfigError` line listing what is shipped.
    """
    p = Path(name)
    if p.exists():
        return p
    text = str(name).replace("\\", "/")
    _, _, prefixes = _SHIPPED[kind]
    for pre in prefixes:
        if text.startswith(pre):
            text = text[len(pre):]
            break
    if text.endswith(".toml"):
        text = text[:-5]
    if text and "/" not in text and text not in (".", ".."):
        cand = shipped_dir(kind) / f"{text}.toml"
        if cand.is_file():
            return cand
    if p.suffix == ".toml" or "/" in str(name):
        raise ConfigError(f"{name}: no such {kind} file (shipped: {', '.join(shipped_names(kind))})")
    raise ConfigError(f"{name!s}: no such {kind} file or shipped name (shipped: {', '.join(shipped_names(kind))})")
