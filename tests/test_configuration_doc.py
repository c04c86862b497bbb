"""docs/configuration.md is generated from the schemas and lists every key the shipped files use."""

import tomllib
from pathlib import Path

from tiltsil.app.config_doc import doc_path, mission_rows, render, undocumented, vehicle_rows

ROOT = Path(__file__).resolve().parents[1]


def test_configuration_doc_is_current():
    assert doc_path() == ROOT / "docs" / "configuration.md"
    assert doc_path().read_text(encoding="utf-8") == render(), \
        "docs/configuration.md is stale: run `python -m tiltsil.app.config_doc --write`"


def test_every_key_has_a_meaning_or_source():
    assert undocumented() == []


def _keys(table: dict, prefix: str = "") -> set[str]:
    out = set()
    for k, v in table.items():
        if isinstance(v, dict):
            out |= _keys(v, f"{prefix}{k}.")
        else:
            out.add(prefix + k)
    return out


def test_every_key_of_the_shipped_files_is_listed():
    vkeys = {r[0] for r in vehicle_rows()}
    for f in sorted((ROOT / "configs").glob("*.toml")):
        used = _keys(tomllib.loads(f.read_text()))
        assert used <= vkeys, (f.name, used - vkeys)
    mkeys = {r[0] for r in mission_rows()}
    for f in sorted((ROOT / "missions" / "paper").glob("*.toml")):
        data = tomllib.loads(f.read_text())
        steps = data.pop("steps")
        assert _keys(data) <= mkeys, (f.name, _keys(data) - mkeys)
        for st in steps:
            kind = st.pop("kind")
            for k in st:
                assert f'[[steps]] kind = "{kind}": {k}' in mkeys, (f.name, kind, k)
