"""Campaign files: a base mission (or vehicle), axes and a design -> a list of cases.

A campaign TOML::

    name = "beta_sweep"
    kind = "flight"                 # "flight" (fly the mission) or "envelope" (vehicle only)
    mission = "pil_beta61"          # flight: a mission file or shipped name
    # vehicle = "inhouse_hw"        # envelope (or, for a flight, replaces the mission's vehicle)
    design = "grid"                 # "grid" (every combination), "random" or "lhs"
    samples = 64                    # random / lhs: number of cases
    seed = 0                        # random / lhs: the design's seed
    timeout_s = 600                 # per case, wall clock (a flight stops cleanly; status "timeout")

    [axes]                          # each axis: values = [...], or start/stop/step (inclusive),
    beta_deg = { start = 55, stop = 85, step = 1 }      # or low/high (random / lhs only)
    seed = { start = 1, stop = 20, step = 1 }
    policy = { values = ["prioritized"] }
    "vehicle.rotor.time_constant_s" = { values = [0.02, 0.04] }   # any key by dotted name

    [plots]
    heatmap = ["beta_deg", "policy"]   # two axes; value: the success rate (verdict tracked)
    value = "tracked"                  # or a numeric result column (its mean per cell)

Named axes (all map onto the mission / vehicle TOML tables the case is built from):

* ``seed``: the mission seed and the gust seed (``seed``, ``wind.seed``);
* ``wind_mean_m_s``: a mean wind of that speed blowing towards north, ``wind.velocity_ned_m_s
  = [v, 0, 0]``; ``wind_gust_m_s``: ``wind.gust_std_m_s``;
* ``beta_deg``: every ``attitude_ramp``'s ``beta_deg`` and every ``attitude_step``'s roll and
  pitch; for envelope cases the attitude (roll = pitch) at which chi and the disturbance bound
  are evaluated;
* ``mass_kg`` (``airframe.mass_kg``), ``arm_length_m`` (``airframe.arm_length_m``),
  ``km_over_kf_m`` (``rotor.km_over_kf_m``), ``tilt_range_deg`` (``tilt.range_deg``),
  ``force_margin_n`` / ``moment_margin_nm`` (``envelope.*``, eps and gamma of eq. (14));
* ``thrust_limit``: the per-rotor thrust limit F_max / (m g) (``rotor.max_thrust_to_weight``,
  eq. (11)), with ``rotor.max_speed_rad_s`` scaled by sqrt(new / old) so that k_f (the
  propeller) stays the same;
* ``policy``: the allocation policy (``allocator.runtime.POLICIES``; the vehicle's
  ``[controller] allocation``, left unset for the default ``prioritized``);
* ``mission.KEY.SUB`` / ``vehicle.SECTION.KEY``: any mission or vehicle key by dotted name.

Each case is keyed by a hash of its full inputs (the mission and vehicle tables after the
overrides, the kind, the policy and the tiltsil version), so a re-run skips finished cases.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tiltsil.config import read_toml
from tiltsil.errors import ConfigError

from .overrides import apply_point

KINDS = ("flight", "envelope")
DESIGNS = ("grid", "random", "lhs")
NAMED_AXES = ("seed", "wind_mean_m_s", "wind_gust_m_s", "beta_deg", "mass_kg", "arm_length_m", "km_over_kf_m", "tilt_range_deg",
              "force_margin_n", "moment_margin_nm", "thrust_limit", "policy")
_TOP = {"name", "description", "kind", "mission", "vehicle", "design", "samples", "seed", "timeout_s", "axes", "plots"}


@dataclass(frozen=True)
class Axis:
    name: str
    values: tuple | None = None  # grid / random / lhs over a list
    low: float | None = None  # random / lhs over a range
    high: float | None = None
    integer: bool = False


@dataclass(frozen=True)
class Campaign:
    name: str
    kind: str
    source: str
    mission: dict | None  # the base mission's TOML table (flight)
    mission_base: str | None  # the folder the mission's relative paths are taken from
    vehicle: dict  # the base vehicle's TOML table
    vehicle_source: str
    design: str
    samples: int
    seed: int
    timeout_s: float
    axes: tuple[Axis, ...]
    heatmap: tuple[str, str] | None = None
    value: str = "tracked"
    description: str = ""
    cases: list = field(default_factory=list, compare=False)


def _err(src, key, value, why) -> ConfigError:
    return ConfigError(f"{src}: {key} = {value!r}: {why}")


def _axis(src: str, name: str, t: Any) -> Axis:
    if name not in NAMED_AXES and not (name.startswith("mission.") or name.startswith("vehicle.")):
        raise _err(src, f"axes.{name}", t, f"unknown axis (named: {', '.join(NAMED_AXES)}; or mission.KEY / vehicle.SECTION.KEY)")
    if not isinstance(t, dict):
        t = {"values": t if isinstance(t, list) else [t]}
    known = {"values", "start", "stop", "step", "low", "high", "integer"}
    for k in t:
        if k not in known:
            raise _err(src, f"axes.{name}.{k}", t[k], f"unknown key (known: {', '.join(sorted(known))})")
    if "values" in t:
        v = t["values"]
        if not isinstance(v, list) or not v:
            raise _err(src, f"axes.{name}.values", v, "expected a non-empty list")
        return Axis(name, values=tuple(v))
    if "start" in t:
        a, b, s = t.get("start"), t.get("stop"), t.get("step", 1)
        for k, x in (("start", a), ("stop", b), ("step", s)):
            if not isinstance(x, (int, float)) or isinstance(x, bool) or not math.isfinite(x):
                raise _err(src, f"axes.{name}.{k}", x, "expected a finite number")
        if s <= 0 or b < a:
            raise _err(src, f"axes.{name}", t, "expected stop >= start and step > 0")
        n = int(math.floor((b - a) / s + 1e-9)) + 1
        ints = all(isinstance(x, int) for x in (a, b, s))
        return Axis(name, values=tuple((a + i * s) if ints else round(a + i * s, 12) for i in range(n)))
    if "low" in t and "high" in t:
        lo, hi = t["low"], t["high"]
        if not all(isinstance(x, (int, float)) and math.isfinite(x) for x in (lo, hi)) or hi < lo:
            raise _err(src, f"axes.{name}", t, "expected finite low <= high")
        return Axis(name, low=float(lo), high=float(hi), integer=bool(t.get("integer", False)))
    raise _err(src, f"axes.{name}", t, "give values = [...], start/stop/step, or low/high")


def _load_table(name: str, kind: str, base: Path | None) -> tuple[dict, str]:
    from tiltsil.resources import resolve

    p = Path(name)
    if base is not None and not p.is_absolute() and (base / p).exists():
        p = base / p
    path = resolve(p, kind)
    return read_toml(path, kind), str(path)


def load_campaign(path: str | Path, vehicle: str | None = None) -> Campaign:
    """Read and validate a campaign TOML file (a path, or a shipped campaign named as in the
    repository, ``campaigns/paper/beta_sweep.toml``, or bare, ``beta_sweep``); ``vehicle``
    (``--vehicle``: a file or name from the current directory) replaces its vehicle."""
    p = _resolve_campaign(path)
    src = str(p)
    data = read_toml(p, "campaign")
    for k in data:
        if k not in _TOP:
            raise _err(src, k, data[k], f"unknown key (known: {', '.join(sorted(_TOP))})")
    kind = data.get("kind", "flight")
    if kind not in KINDS:
        raise _err(src, "kind", kind, f"expected one of {', '.join(KINDS)}")
    design = data.get("design", "grid")
    if design not in DESIGNS:
        raise _err(src, "design", design, f"expected one of {', '.join(DESIGNS)}")
    samples = data.get("samples", 16)
    if not isinstance(samples, int) or isinstance(samples, bool) or samples < 1:
        raise _err(src, "samples", samples, "expected an integer >= 1")
    seed = data.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise _err(src, "seed", seed, "expected an integer >= 0")
    timeout = data.get("timeout_s", 900.0)
    if not isinstance(timeout, (int, float)) or isinstance(timeout, bool) or not timeout > 0:
        raise _err(src, "timeout_s", timeout, "expected a number > 0")
    mission = mission_base = None
    if kind == "flight":
        if "mission" not in data:
            raise _err(src, "mission", None, "a flight campaign names its base mission")
        mission, msrc = _load_table(str(data["mission"]), "mission", p.parent)
        mission_base = str(Path(msrc).parent)
        vname = data.get("vehicle", mission.get("vehicle"))
        vbase = p.parent if "vehicle" in data else Path(msrc).parent
    else:
        if "vehicle" not in data:
            raise _err(src, "vehicle", None, "an envelope campaign names its vehicle")
        vname, vbase = data["vehicle"], p.parent
    if vehicle is not None:  # --vehicle
        vname, vbase = str(vehicle), None
    if not isinstance(vname, str):
        raise _err(src, "vehicle", vname, "expected a vehicle config path or shipped name")
    from tiltsil.missions.schema import find_vehicle  # NAME, NAME.toml as a mission finds them

    try:
        vehicle, vsrc = _load_table(str(find_vehicle(vname, vbase)), "vehicle config", None)
    except ConfigError as e:
        raise ConfigError(f"{src}: vehicle = {vname!r}: {e}" if vbase is not None else f"--vehicle {vname!r}: {e}") from None
    axes_t = data.get("axes", {})
    if not isinstance(axes_t, dict) or not axes_t:
        raise _err(src, "axes", axes_t, "expected a table of at least one axis")
    axes = tuple(_axis(src, k, v) for k, v in axes_t.items())
    if design == "grid":
        for a in axes:
            if a.values is None:
                raise _err(src, f"axes.{a.name}", {"low": a.low, "high": a.high}, "a grid needs values or start/stop/step")
    plots = data.get("plots", {})
    hm = plots.get("heatmap")
    if hm is not None:
        if not (isinstance(hm, list) and len(hm) == 2 and all(h in axes_t for h in hm)):
            raise _err(src, "plots.heatmap", hm, "expected two of the campaign's axes")
        hm = (hm[0], hm[1])
    elif len(axes) >= 2:
        hm = (axes[0].name, axes[1].name)
    c = Campaign(
        name=str(data.get("name", p.stem)), kind=kind, source=src, mission=mission, mission_base=mission_base, vehicle=vehicle,
        vehicle_source=vsrc, design=design, samples=samples, seed=seed, timeout_s=float(timeout), axes=axes, heatmap=hm,
        value=str(plots.get("value", "tracked" if kind == "flight" else "max_attitude_deg")), description=str(data.get("description", "")),
    )
    c.cases.extend(expand(c))
    return c


def _resolve_campaign(path) -> Path:
    from tiltsil.resources import resolve

    p = Path(path)
    if p.is_dir():  # e.g. a results folder named like the campaign: the shipped file is meant
        from tiltsil.resources import shipped_dir

        cand = shipped_dir("campaign") / f"{p.name}.toml"
        if cand.is_file():
            return cand
        raise ConfigError(f"{path}: is a directory, expected a campaign file")
    return resolve(path, "campaign")


# ------------------------------------------------------------------------------ designs
def design_points(c: Campaign) -> list[dict]:
    """The campaign's points: {axis name: value}, in a stable order."""
    if c.design == "grid":
        names = [a.name for a in c.axes]
        return [dict(zip(names, combo)) for combo in itertools.product(*(a.values for a in c.axes))]
    import numpy as np

    n, d = c.samples, len(c.axes)
    if c.design == "random":
        u = np.random.default_rng(c.seed).random((n, d))
    else:
        from scipy.stats import qmc

        u = qmc.LatinHypercube(d=d, seed=np.random.default_rng(c.seed)).random(n)
    pts = []
    for row in u:
        pt = {}
        for a, x in zip(c.axes, row):
            if a.values is not None:
                pt[a.name] = a.values[min(len(a.values) - 1, int(x * len(a.values)))]
            else:
                v = a.low + float(x) * (a.high - a.low)
                pt[a.name] = int(round(v)) if a.integer else v
        pts.append(pt)
    return pts


@dataclass(frozen=True)
class Case:
    index: int
    point: dict  # {axis: value}
    kind: str
    mission: dict | None
    mission_base: str | None
    vehicle: dict
    timeout_s: float
    key: str

    def payload(self) -> dict:
        """What a worker needs (plain data: no files, no objects)."""
        return {"index": self.index, "point": self.point, "kind": self.kind, "mission": self.mission, "mission_base": self.mission_base,
                "vehicle": self.vehicle, "timeout_s": self.timeout_s, "key": self.key}


def case_key(kind: str, mission: dict | None, vehicle: dict, policy: str, beta: float) -> str:
    """Hash of the case's full inputs (and the tiltsil version): equal inputs, equal key."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        ver = version("tiltsil")
    except PackageNotFoundError:  # pragma: no cover
        ver = "0"
    blob = json.dumps({"kind": kind, "mission": mission, "vehicle": vehicle, "policy": policy, "beta": beta, "tiltsil": ver}, sort_keys=True,
                      default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def expand(c: Campaign) -> list[Case]:
    out = []
    for i, pt in enumerate(design_points(c)):
        m, v, pol, beta = apply_point(c.kind, c.mission, c.vehicle, pt)
        out.append(Case(i, pt, c.kind, c.mission, c.mission_base, c.vehicle, c.timeout_s, case_key(c.kind, m, v, pol, beta)))
    return out
