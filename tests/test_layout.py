"""The package layers of docs/ARCHITECTURE.md, checked on the source: every import of every module
(module level and inside functions, read from the AST) goes down or sideways, never up.

    core ``tiltsil`` (config, frames, clock, errors, atomic_io, resources, ...)  floor 0
    ``tiltsil.vehicle_model``                                                   floor 1
    ``tiltsil.allocator``, ``tiltsil.bridge`` (not each other)                  floor 2
    ``tiltsil.autopilot``                                                       floor 3
    ``tiltsil.logs`` (MCAP/ULog reading and writing, replay's checks)           floor 4
    ``tiltsil.missions``, ``tiltsil.campaigns`` (campaigns may use missions)    floor 5
    ``tiltsil.app`` (and ``python -m tiltsil``)                                 floor 6

The folder of each package is read from ``pyproject.toml``'s ``[tool.setuptools.package-dir]``,
so a new package is walked as soon as it is declared there.
"""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FLOOR = {
    "core": 0,
    "configs": 0,
    "vehicle_model": 1,
    "allocator": 2,
    "bridge": 2,
    "autopilot": 3,
    "logs": 4,
    "missions": 5,
    "campaigns": 5,
    "app": 6,
    "__main__": 6,
}
#: Same-floor edges that are not allowed (the rest of a floor may use each other).
FORBIDDEN_SIDEWAYS = {("allocator", "bridge"), ("bridge", "allocator"), ("missions", "campaigns")}
#: The folder names that were once top-level import packages; never imported bare any more.
OLD_ROOTS = {"allocator", "bridge", "missions", "logs", "autopilot", "vehicle_model", "campaigns", "configs"}


def _package_dirs() -> dict[str, Path]:
    pp = tomllib.loads((ROOT / "pyproject.toml").read_text())
    dirs = pp["tool"]["setuptools"]["package-dir"]
    return {pkg: ROOT / folder for pkg, folder in dirs.items()}


def _modules():
    """(dotted module name, path, is_package_init) for every .py file of the distribution."""
    dirs = _package_dirs()
    seen = set()
    for pkg, folder in sorted(dirs.items(), key=lambda kv: -len(kv[0])):
        for f in sorted(folder.rglob("*.py")):
            if f in seen or ".venv" in f.parts:
                continue
            seen.add(f)
            parts = f.relative_to(folder).with_suffix("").parts
            if parts[-1] == "__init__":
                yield ".".join((pkg,) + parts[:-1]), f, True
            else:
                yield ".".join((pkg,) + parts), f, False


def _layer(mod: str) -> str:
    parts = mod.split(".")
    if len(parts) == 1:
        return "core"
    sub = parts[1]
    return sub if sub in FLOOR else "core"


def _imports(mod: str, path: Path, is_init: bool):
    """(target module, line) for each import statement anywhere in the file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = mod if is_init else mod.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
                if node.module is None:  # from . import plots -> each name may be a module
                    for a in node.names:
                        yield f"{target}.{a.name}", node.lineno
                    continue
                yield target, node.lineno
            else:
                yield node.module, node.lineno


MODULES = list(_modules())


def test_walks_every_package():
    layers = {_layer(m) for m, _, _ in MODULES}
    assert {"core", "vehicle_model", "allocator", "bridge", "autopilot", "logs", "missions", "app"} <= layers
    assert len(MODULES) > 40


@pytest.mark.parametrize("mod,path,is_init", MODULES, ids=[m for m, _, _ in MODULES])
def test_imports_run_down_or_sideways(mod, path, is_init):
    here = _layer(mod)
    bad = []
    for target, line in _imports(mod, path, is_init):
        top = target.split(".")[0]
        if top in OLD_ROOTS:
            bad.append(f"{path.relative_to(ROOT)}:{line}: bare import of {target!r} (use tiltsil.{target})")
            continue
        if top != "tiltsil":
            continue
        there = _layer(target)
        if there == here:
            continue
        if FLOOR[there] > FLOOR[here] or (here, there) in FORBIDDEN_SIDEWAYS:
            bad.append(f"{path.relative_to(ROOT)}:{line}: {here} (floor {FLOOR[here]}) imports {target} "
                       f"({there}, floor {FLOOR[there]})")
    assert not bad, "upward imports:\n" + "\n".join(bad)


def test_core_imports_nothing_above_itself():
    """The core modules (tiltsil/*.py) import only the standard library, third-party packages
    and each other -- checked separately so the rule reads plainly."""
    for mod, path, is_init in MODULES:
        if _layer(mod) != "core":
            continue
        for target, line in _imports(mod, path, is_init):
            if target.startswith("tiltsil."):
                assert _layer(target) in ("core", "configs"), f"{path.relative_to(ROOT)}:{line} imports {target}"


#: Known cycles, each made of function-level imports, to be broken by the package's owner (an edge
#: (a, b) listed here is ignored); docs/ARCHITECTURE.md lists them. Keep this empty.
KNOWN_CYCLE_EDGES: set[tuple[str, str]] = set()


def test_modules_form_no_cycle():
    """Inside one package imports form a DAG (the feasibility <-> feasibility_cvx cycle is gone)."""
    graph: dict[str, set[str]] = {}
    names = {m for m, _, _ in MODULES}
    for mod, path, is_init in MODULES:
        graph[mod] = {t for t, _ in _imports(mod, path, is_init)
                      if t in names and t != mod and (mod, t) not in KNOWN_CYCLE_EDGES}
    state: dict[str, int] = {}

    def visit(n, stack):
        state[n] = 1
        for m in graph[n]:
            if state.get(m) == 1:
                cyc = stack[stack.index(m):] + [m] if m in stack else [n, m]
                raise AssertionError("import cycle: " + " -> ".join(cyc))
            if m not in state:
                visit(m, stack + [m])
        state[n] = 2

    for n in graph:
        if n not in state:
            visit(n, [n])
