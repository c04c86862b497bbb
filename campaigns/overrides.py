"""A campaign point applied to the base mission and vehicle tables (the named axes of
:mod:`campaigns.spec`, mapped onto TOML keys)."""

from __future__ import annotations

import copy
import math

from tiltsil.bounds import show
from tiltsil.errors import ConfigError


def apply_point(kind: str, mission: dict | None, vehicle: dict, point: dict) -> tuple[dict | None, dict, str, float]:
    """The mission and vehicle tables with the point's overrides, the allocation policy and
    the envelope attitude beta [deg] (see the module docstring)."""
    m = copy.deepcopy(mission) if mission is not None else None
    v = copy.deepcopy(vehicle)
    policy, beta = "prioritized", 0.0
    for name, val in point.items():
        try:
            policy, beta = _apply(name, val, m, v, policy, beta)
        except (TypeError, ValueError, OverflowError, IndexError, AttributeError) as e:  # a value the named axis cannot take
            raise ConfigError(f"axes.{name} = {show(val)}: cannot apply ({type(e).__name__}: {e})") from None
    return m, v, policy, beta


def _num(name: str, val) -> float:
    if isinstance(val, bool) or not isinstance(val, (int, float)):
        raise ConfigError(f"axes.{name} = {show(val)}: expected a number")
    return float(val)


def _apply(name, val, m, v, policy, beta):
    if name == "policy":  # the vehicle's [controller] allocation (default: prioritized)
        policy = str(val)
        if policy != "prioritized":
            v.setdefault("controller", {})["allocation"] = policy
    elif name == "seed":
        _need_mission(m, name)
        if isinstance(val, bool) or not isinstance(val, int):
            raise ConfigError(f"axes.seed = {show(val)}: expected an integer")
        m["seed"] = val
        m.setdefault("wind", {})["seed"] = val
    elif name == "wind_mean_m_s":
        _need_mission(m, name)
        m.setdefault("wind", {})["velocity_ned_m_s"] = [_num(name, val), 0.0, 0.0]
    elif name == "wind_gust_m_s":
        _need_mission(m, name)
        m.setdefault("wind", {})["gust_std_m_s"] = _num(name, val)
    elif name == "beta_deg":
        beta = _num(name, val)
        if m is not None:
            for st in m.get("steps", []):
                if st.get("kind") == "attitude_ramp":
                    st["beta_deg"] = float(val)
                elif st.get("kind") == "attitude_step":
                    st["roll_deg"] = st["pitch_deg"] = float(val)
    elif name == "thrust_limit":
        r = v.setdefault("rotor", {})
        old = r.get("max_thrust_to_weight")
        new = _num(name, val)
        if isinstance(old, (int, float)) and old > 0 and new > 0 and "max_speed_rad_s" in r:  # else the schema refuses it
            r["max_speed_rad_s"] = float(r["max_speed_rad_s"]) * math.sqrt(new / float(old))
        r["max_thrust_to_weight"] = new
    elif name in _VEHICLE_KEYS:
        sec, key = _VEHICLE_KEYS[name]
        v.setdefault(sec, {})[key] = val
    elif name.startswith("vehicle."):
        _set_dotted(v, name.split(".")[1:], val, name)
    elif name.startswith("mission."):
        _need_mission(m, name)
        _set_dotted(m, name.split(".")[1:], val, name)
    return policy, beta


_VEHICLE_KEYS = {"mass_kg": ("airframe", "mass_kg"), "arm_length_m": ("airframe", "arm_length_m"), "km_over_kf_m": ("rotor", "km_over_kf_m"),
                 "tilt_range_deg": ("tilt", "range_deg"), "force_margin_n": ("envelope", "force_margin_n"),
                 "moment_margin_nm": ("envelope", "moment_margin_nm")}


def _need_mission(m, name):
    if m is None:
        raise ConfigError(f"axes.{name}: an envelope campaign has no mission to apply it to")


def _set_dotted(t: dict, keys: list[str], val, name: str) -> None:
    if not keys or not all(keys):
        raise ConfigError(f"axes.{name}: expected mission.KEY[.SUB] or vehicle.SECTION.KEY")
    for k in keys[:-1]:
        if k.isdigit() and isinstance(t, list):
            t = t[int(k)]
            continue
        t = t.setdefault(k, {})
        if not isinstance(t, (dict, list)):
            raise ConfigError(f"axes.{name}: {k} is not a table")
    if isinstance(t, list):
        t[int(keys[-1])] = val
    else:
        t[keys[-1]] = val


