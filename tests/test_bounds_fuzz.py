"""Numeric overflow in every file key (issue 16 §4-5), generated from the schemas themselves.

Every numeric key of the vehicle config (``tiltsil.config``'s dataclass fields), of the mission
file (``missions.schema``'s field tables: top level, sections, every step kind, the
``[uncertainty]`` distributions) and of the campaign file (``campaigns.spec``) is fed NaN,
+-inf, +-1e308 and huge integers; each must be refused with one ConfigError line naming the key
(never an OverflowError / TypeError / a silent accept). A key added to a schema is covered here
without editing this file; a numeric key without a declared range fails
``test_every_numeric_key_declares_a_range``.
"""

from __future__ import annotations

import copy
import dataclasses
import tomllib
import typing
from pathlib import Path

import pytest

from tiltsil import config
from tiltsil.errors import ConfigError
from tiltsil.missions import schema
from tiltsil.vehicle_model import uncertainty

ROOT = Path(__file__).resolve().parents[1]
BASE_VEHICLE = tomllib.loads((ROOT / "configs" / "paper_pil.toml").read_text())
HOSTILE = [float("nan"), float("inf"), float("-inf"), 1e308, -1e308, 10**400, -(10**400), 2**64, -(2**64)]
HOSTILE_IDS = ["nan", "inf", "-inf", "1e308", "-1e308", "1e400", "-1e400", "2^64", "-2^64"]


def _numeric(t) -> int:
    """0: not numeric; else how many numbers the type holds."""
    if t is float or t is int:
        return 1
    if typing.get_origin(t) is tuple:
        return len(typing.get_args(t))
    args = [a for a in typing.get_args(t) if a is not type(None)]
    return _numeric(args[0]) if len(args) == 1 else 0


def vehicle_keys() -> list[tuple[str, str, int]]:
    out = []
    for sec, cls in config._SECTIONS.items():
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            n = _numeric(hints[f.name])
            if n:
                out.append((sec, f.name, n))
    return out


def _one_line(e: ConfigError, *needles: str) -> None:
    msg = str(e)
    assert "\n" not in msg and len(msg) < 400, msg
    for n in needles:
        assert n in msg, (n, msg)


def test_every_numeric_key_declares_a_range():
    missing = [f"{s}.{k}" for s, k, _ in vehicle_keys() if config.bounds_of(config._SECTIONS[s])[k] is None]
    for where, spec in [*((f"steps.{k}", v) for k, v in schema._FIELDS.items()), *schema._SECTION_FIELDS.items()]:
        missing += [f"{where}.{k}" for k, (typ, b, _) in spec.items() if typ != "str" and b is None]
    missing += [k for k, (typ, b, _) in schema._TOP_FIELDS.items() if b is None]
    assert missing == [], f"numeric keys without a declared range (give them bounds=...): {missing}"


@pytest.mark.parametrize("value", HOSTILE, ids=HOSTILE_IDS)
@pytest.mark.parametrize("sec, key, n", vehicle_keys(), ids=[f"{s}.{k}" for s, k, _ in vehicle_keys()])
def test_vehicle_key_refuses_hostile_numbers(sec, key, n, value):
    d = copy.deepcopy(BASE_VEHICLE)
    d.setdefault(sec, {})[key] = value if n == 1 else [value] * n
    with pytest.raises(ConfigError) as ei:
        config.vehicle_from_dict(d, source="v.toml")
    _one_line(ei.value, "v.toml", f"{sec}.{key}")


# ------------------------------------------------------------------------------ missions
_VEHICLE = config.vehicle_from_dict(copy.deepcopy(BASE_VEHICLE), source="paper_pil.toml")
_STEP = {"takeoff": {"altitude_m": 5.0}, "goto": {"position_ned_m": [1.0, 1.0, -5.0]}, "attitude_step": {}, "attitude_ramp": {"beta_deg": 30.0},
         "hold": {"seconds": 1.0}, "land": {}}


def _mission(**over) -> dict:
    return {"name": "m", "vehicle": "paper_pil", "steps": [{"kind": k, **copy.deepcopy(v)} for k, v in _STEP.items()], **over}


def test_the_base_mission_is_valid():
    assert set(_STEP) == set(schema._FIELDS)  # a new step kind needs a valid example here
    schema.mission_from_dict(_mission(), source="m.toml", vehicle=_VEHICLE)


def mission_keys() -> list[tuple[str, str, str, str]]:
    """(where, key, type, id): every numeric key of a mission file."""
    out = [("top", k, typ, k) for k, (typ, _, _) in schema._TOP_FIELDS.items()]
    out += [(sec, k, typ, f"{sec}.{k}") for sec, spec in schema._SECTION_FIELDS.items() for k, (typ, _, _) in spec.items() if typ != "str"]
    out += [(f"step:{kind}", k, typ, f"{kind}.{k}") for kind, spec in schema._FIELDS.items() for k, (typ, _, _) in spec.items() if typ != "str"]
    return out


@pytest.mark.parametrize("value", HOSTILE, ids=HOSTILE_IDS)
@pytest.mark.parametrize("where, key, typ, _id", mission_keys(), ids=[m[3] for m in mission_keys()])
def test_mission_key_refuses_hostile_numbers(where, key, typ, _id, value):
    v = [value] * 3 if typ == "vec3" else value
    if typ == "int" and isinstance(value, float):
        v = value  # an integer key: a float is refused as such
    d = _mission()
    if where == "top":
        d[key] = v
    elif where.startswith("step:"):
        kind = where.split(":", 1)[1]
        next(s for s in d["steps"] if s["kind"] == kind)[key] = v
    else:
        d[where] = {key: v}
    with pytest.raises(ConfigError) as ei:
        schema.mission_from_dict(d, source="m.toml", vehicle=_VEHICLE)
    _one_line(ei.value, "m.toml", key)


@pytest.mark.parametrize("value", HOSTILE, ids=HOSTILE_IDS)
@pytest.mark.parametrize("param", list(uncertainty.LIMITS))
@pytest.mark.parametrize("field", ["std", "low", "high", "mean"])
def test_uncertainty_numbers_refuse_hostile_numbers(param, field, value):
    t = {"dist": "normal", "std": 0.01}
    t[field] = value
    with pytest.raises(ConfigError) as ei:
        schema.mission_from_dict(_mission(uncertainty={param: t}), source="m.toml", vehicle=_VEHICLE)
    _one_line(ei.value, "m.toml", f"uncertainty.{param}")


# ------------------------------------------------------------------------------ campaigns
def _campaign(tmp_path: Path, top: str = "", axes: str = 'seed = { values = [1, 2] }') -> Path:
    p = tmp_path / "c.toml"
    p.write_text(f'name = "c"\nkind = "flight"\nmission = "pil_beta61"\n{top}\n[axes]\n{axes}\n')
    return p


def _toml(v) -> str:
    if isinstance(v, float):
        return "nan" if v != v else ("inf" if v == float("inf") else "-inf" if v == float("-inf") else repr(v))
    return str(v)


def _check(path: Path):
    from tiltsil.campaigns.cases import build_inputs
    from tiltsil.campaigns.spec import check_axes, load_campaign

    check_axes(load_campaign(path), build_inputs)


@pytest.mark.parametrize("value", HOSTILE, ids=HOSTILE_IDS)
@pytest.mark.parametrize("key", ["samples", "seed", "timeout_s"])
def test_campaign_numbers_refuse_hostile_numbers(tmp_path, key, value):
    with pytest.raises(ConfigError) as ei:
        _check(_campaign(tmp_path, f"design = \"random\"\n{key} = {_toml(value)}", "seed = { low = 1, high = 5, integer = true }"))
    _one_line(ei.value, key)


_AXES = ["seed", "wind_mean_m_s", "wind_gust_m_s", "beta_deg", "mass_kg", "thrust_limit", "mission.duration_limit_s",
         "mission.wind.gust_tau_s", "vehicle.sensors.gyro_noise_density"]


@pytest.mark.parametrize("value", HOSTILE, ids=HOSTILE_IDS)
@pytest.mark.parametrize("axis", _AXES)
def test_campaign_axis_values_refuse_hostile_numbers(tmp_path, axis, value):
    """An axis value outside the schema's range is refused before anything runs, whether it is a
    list value or the end of a start/stop/step range."""
    for axes in (f'"{axis}" = {{ values = [{_toml(value)}] }}', f'"{axis}" = {{ start = 0, stop = {_toml(value)}, step = 1 }}'):
        with pytest.raises(ConfigError) as ei:
            _check(_campaign(tmp_path, axes=axes))
        _one_line(ei.value, axis)


def _pc_keys() -> list[str]:
    cls = config._SECTIONS.get("position_control")
    if cls is None:
        return []
    hints = typing.get_type_hints(cls)
    return [f.name for f in dataclasses.fields(cls) if _numeric(hints[f.name])]


@pytest.mark.parametrize("value", HOSTILE, ids=HOSTILE_IDS)
@pytest.mark.parametrize("key", _pc_keys())
def test_mission_position_control_override_refuses_hostile_numbers(key, value):
    """A mission's ``[position_control]`` overrides go through the vehicle's declared ranges."""
    with pytest.raises(ConfigError) as ei:
        schema.mission_from_dict(_mission(position_control={key: value}), source="m.toml", vehicle=_VEHICLE)
    _one_line(ei.value, "m.toml", key)
