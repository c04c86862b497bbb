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

A campaign may carry an ``[uncertainty]`` table (the mission schema's, see
:mod:`vehicle_model.uncertainty`): it replaces the base mission's, so every seed flies its own
drawn TRUE vehicle while the controller keeps the nominal one.

Bounds (issue 16 §4): every number is checked before anything runs (``samples``, ``seed``,
``timeout_s``, axis ``start/stop/step/low/high``; each axis's extreme values are applied to the
base mission and vehicle and checked by their schemas, :func:`check_axes`). A campaign has at
most :data:`MAX_CASES` cases unless ``max_cases`` is raised (``campaign run --max-cases``); its
cases are a lazy sequence (:class:`CaseList`: a case is built when it is read, never all in memory).

Each case is keyed by a hash of its full inputs (the mission and vehicle tables after the
overrides, the kind, the policy and the tiltsil version), so a re-run skips finished cases.
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tiltsil.bounds import MAX_NAME, MAX_PATH, MAX_TEXT, SEED, Bound, check_text, clip, positive, show
from tiltsil.config import read_toml
from tiltsil.errors import ConfigError

from .overrides import apply_point

KINDS = ("flight", "envelope")
DESIGNS = ("grid", "random", "lhs")
NAMED_AXES = ("seed", "wind_mean_m_s", "wind_gust_m_s", "beta_deg", "mass_kg", "arm_length_m", "km_over_kf_m", "tilt_range_deg",
              "force_margin_n", "moment_margin_nm", "thrust_limit", "policy")
_TOP = {"name", "description", "kind", "mission", "vehicle", "design", "samples", "seed", "timeout_s", "axes", "plots", "uncertainty"}
#: the largest campaign run without ``--max-cases`` (docs/campaigns.md)
MAX_CASES = 100_000
#: the largest campaign at all (a resume reads every case key; LHS holds its n x d design)
HARD_MAX_CASES = 100_000_000
#: declared ranges of the campaign file's own numbers
SAMPLES = Bound(1, HARD_MAX_CASES, integer=True, hint=f"at most {MAX_CASES} cases without --max-cases")
TIMEOUT_S = positive(86_400.0, "s", "a case's wall-clock timeout is at most a day (milliseconds?)")
#: axis numbers (start/stop/step/low/high): finite and at most a 64-bit seed in size; the values
#: then meet the mission/vehicle schemas' own ranges (check_axes)
AXIS_NUMBER = Bound(-float(2**64), float(2**64), hint="larger than any key accepts (the largest is a 64-bit seed)")


class ValueRange:
    """The values ``start + i step`` (i < n) of a start/stop/step axis, as a lazy sequence."""

    def __init__(self, start, step, n: int, ints: bool):
        self.start, self.step, self.n, self.ints = start, step, int(n), ints

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(self.n))]
        if i < 0:
            i += self.n
        if not 0 <= i < self.n:
            raise IndexError(i)
        return (self.start + i * self.step) if self.ints else round(self.start + i * self.step, 12)

    def __iter__(self):
        return (self[i] for i in range(self.n))

    def __eq__(self, other):
        return list(self) == list(other) if len(self) == len(other) else False

    def __repr__(self) -> str:
        return f"ValueRange(start={self.start!r}, step={self.step!r}, n={self.n})"


@dataclass(frozen=True)
class Axis:
    name: str
    values: tuple | ValueRange | None = None  # grid / random / lhs over a list (a ValueRange: start/stop/step)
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
    uncertainty: dict | None = None  # replaces the base mission's [uncertainty] table
    max_cases: int = MAX_CASES
    cases: Any = field(default=None, compare=False)  # CaseList


def _err(src, key, value, why) -> ConfigError:
    return ConfigError(f"{src}: {clip(key, 80)} = {show(value)}: {why}")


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
        if len(v) > HARD_MAX_CASES:
            raise _err(src, f"axes.{name}.values", f"<{len(v)} values>", f"at most {HARD_MAX_CASES} values")
        for i, x in enumerate(v):
            for j, e in enumerate(x if isinstance(x, list) and len(x) <= 16 else [x]):  # a value may be a short list (a vector key)
                w = f"{src}: axes.{name}.values[{i}]" + (f"[{j}]" if isinstance(x, list) else "")
                if isinstance(e, (int, float)) and not isinstance(e, bool):
                    AXIS_NUMBER.check(w, e)
                elif isinstance(e, str):
                    check_text(w, e, MAX_PATH)
                else:
                    raise ConfigError(f"{w} = {show(e)}: expected a number, a string or a short list of them")
        return Axis(name, values=tuple(v))
    if "start" in t:
        a, b, s = t.get("start"), t.get("stop"), t.get("step", 1)
        for k, x in (("start", a), ("stop", b), ("step", s)):
            AXIS_NUMBER.check(f"{src}: axes.{name}.{k}", x)
        if s <= 0 or b < a:
            raise _err(src, f"axes.{name}", t, "expected stop >= start and step > 0")
        nf = math.floor((b - a) / s + 1e-9) + 1  # a float: (1e19 - 0) / 1e-300 is inf, never an int overflow
        if not nf <= 1e15:  # a ValueRange is lazy: the case count below states and refuses what is too many
            raise _err(src, f"axes.{name}", t, f"{nf:.3g} values, more than any campaign can run (at most {HARD_MAX_CASES:,} cases)")
        ints = all(isinstance(x, int) for x in (a, b, s))
        return Axis(name, values=ValueRange(a, s, int(nf), ints))
    if "low" in t and "high" in t:
        lo, hi = t["low"], t["high"]
        for k, x in (("low", lo), ("high", hi)):
            AXIS_NUMBER.check(f"{src}: axes.{name}.{k}", x)
        if hi < lo:
            raise _err(src, f"axes.{name}", t, "expected low <= high")
        return Axis(name, low=float(lo), high=float(hi), integer=bool(t.get("integer", False)))
    raise _err(src, f"axes.{name}", t, "give values = [...], start/stop/step, or low/high")


def _load_table(name: str, kind: str, base: Path | None) -> tuple[dict, str]:
    from tiltsil.resources import resolve

    p = Path(name)
    if base is not None and not p.is_absolute() and (base / p).exists():
        p = base / p
    path = resolve(p, kind)
    return read_toml(path, kind), str(path)


def load_campaign(path: str | Path, max_cases: int = MAX_CASES, vehicle: str | None = None) -> Campaign:
    """Read and validate a campaign TOML file (a path, or a shipped campaign named as in the
    repository, ``campaigns/paper/beta_sweep.toml``, or bare, ``beta_sweep``). A campaign of
    more than ``max_cases`` cases is refused (one ConfigError line stating the count).
    ``vehicle`` (``--vehicle``: a file or name from the current directory) replaces its vehicle."""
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
    samples = SAMPLES.check(f"{src}: samples", data.get("samples", 16))
    seed = SEED.check(f"{src}: seed", data.get("seed", 0))
    timeout = TIMEOUT_S.check(f"{src}: timeout_s", data.get("timeout_s", 900.0))
    cname = check_text(f"{src}: name", data.get("name", p.stem), MAX_NAME, empty=False)
    desc = check_text(f"{src}: description", data.get("description", ""), MAX_TEXT)
    unc = data.get("uncertainty")
    if unc is not None:
        from tiltsil.vehicle_model.uncertainty import parse_uncertainty

        parse_uncertainty(f"{src}: uncertainty", unc)  # checked here; applied to every case's mission
        if kind != "flight":
            raise _err(src, "uncertainty", unc, "only a flight campaign flies a drawn vehicle")
    mission = mission_base = None
    if kind == "flight":
        if "mission" not in data:
            raise _err(src, "mission", None, "a flight campaign names its base mission")
        mission, msrc = _load_table(check_text(f"{src}: mission", data["mission"], MAX_PATH, empty=False), "mission", p.parent)
        if unc is not None:
            mission = {**mission, "uncertainty": unc}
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
    if not isinstance(plots, dict):
        raise _err(src, "plots", plots, "expected a table")
    hm = plots.get("heatmap")
    if hm is not None:
        if not (isinstance(hm, list) and len(hm) == 2 and all(h in axes_t for h in hm)):
            raise _err(src, "plots.heatmap", hm, "expected two of the campaign's axes")
        hm = (hm[0], hm[1])
    else:  # the first two axes that vary and are not the seed (a seed axis is a sample, not a coordinate)
        var = [a.name for a in axes if a.name != "seed" and (a.values is None or len(a.values) > 1)]
        hm = (var[0], var[1]) if len(var) >= 2 else None
    value = check_text(f"{src}: plots.value", plots.get("value", "tracked" if kind == "flight" else "max_attitude_deg"), MAX_NAME)
    c = Campaign(
        name=cname, kind=kind, source=src, mission=mission, mission_base=mission_base, vehicle=vehicle,
        vehicle_source=vsrc, design=design, samples=samples, seed=seed, timeout_s=float(timeout), axes=axes, heatmap=hm,
        value=value, description=desc, uncertainty=unc, max_cases=int(max_cases),
    )
    n = case_count(c)
    if n > max_cases:
        more = (f"campaign run --max-cases N allows up to {HARD_MAX_CASES:,}" if max_cases < HARD_MAX_CASES else "the hard maximum")
        raise ConfigError(f"{src}: {n:,} cases, more than the maximum of {max_cases:,} ({more})")
    object.__setattr__(c, "cases", CaseList(c))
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
def case_count(c: Campaign) -> int:
    """How many cases the design has (without building any)."""
    if c.design == "grid":
        return math.prod(len(a.values) for a in c.axes)
    return c.samples


def _unit_rows(c: Campaign, i: int, n: int):
    """Rows i..i+n of the design's unit-cube samples (random: the seed's PCG64 stream advanced to
    row i, the same numbers as one ``default_rng(seed).random((samples, d))``; lhs: scipy's
    LatinHypercube, built once for the whole design: 8 d bytes per case)."""
    import numpy as np

    d = len(c.axes)
    if c.design == "random":
        bg = np.random.PCG64(np.random.SeedSequence(c.seed))
        bg.advance(i * d)  # one 64-bit draw per double
        return np.random.Generator(bg).random((n, d))
    u = _LHS.get(id(c))
    if u is None or u[0] is not c:
        from scipy.stats import qmc

        _LHS.clear()
        u = _LHS[id(c)] = (c, qmc.LatinHypercube(d=d, seed=np.random.default_rng(c.seed)).random(c.samples))
    return u[1][i: i + n]


_LHS: dict = {}


def design_point(c: Campaign, i: int) -> dict:
    """Point ``i`` of the design: {axis name: value} (grid: the last axis varies fastest, as
    ``itertools.product``)."""
    if c.design == "grid":
        pt = {}
        for a in reversed(c.axes):
            i, j = divmod(i, len(a.values))
            pt[a.name] = a.values[j]
        return {a.name: pt[a.name] for a in c.axes}
    row = _unit_rows(c, i, 1)[0]
    return _from_unit(c, row)


def _from_unit(c: Campaign, row) -> dict:
    pt = {}
    for a, x in zip(c.axes, row):
        if a.values is not None:
            pt[a.name] = a.values[min(len(a.values) - 1, int(x * len(a.values)))]
        else:
            v = a.low + float(x) * (a.high - a.low)
            pt[a.name] = int(round(v)) if a.integer else v
    return pt


def design_points(c: Campaign):
    """The campaign's points: {axis name: value}, in a stable order (a generator)."""
    if c.design == "grid":
        names = [a.name for a in c.axes]
        for combo in itertools.product(*(a.values for a in c.axes)):
            yield dict(zip(names, combo))
        return
    block = 4096
    for i in range(0, c.samples, block):
        for row in _unit_rows(c, i, min(block, c.samples - i)):
            yield _from_unit(c, row)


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


@functools.lru_cache(maxsize=1)
def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("tiltsil")
    except PackageNotFoundError:  # pragma: no cover
        return "0"


def case_key(kind: str, mission: dict | None, vehicle: dict, policy: str, beta: float) -> str:
    """Hash of the case's full inputs (and the tiltsil version): equal inputs, equal key."""
    ver = _version()
    blob = json.dumps({"kind": kind, "mission": mission, "vehicle": vehicle, "policy": policy, "beta": beta, "tiltsil": ver}, sort_keys=True,
                      default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def make_case(c: Campaign, i: int, pt: dict) -> Case:
    m, v, pol, beta = apply_point(c.kind, c.mission, c.vehicle, pt)
    return Case(i, pt, c.kind, c.mission, c.mission_base, c.vehicle, c.timeout_s, case_key(c.kind, m, v, pol, beta))


class CaseList:
    """The campaign's cases as a lazy sequence: ``len``, iteration (streamed in design order),
    ``cases[i]`` and slices build :class:`Case` objects when read; nothing holds them all."""

    def __init__(self, c: Campaign):
        self._c = c
        self._n = case_count(c)

    def __len__(self) -> int:
        return self._n

    def __iter__(self):
        for i, pt in enumerate(design_points(self._c)):
            yield make_case(self._c, i, pt)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(self._n))]
        if i < 0:
            i += self._n
        if not 0 <= i < self._n:
            raise IndexError(i)
        return make_case(self._c, i, design_point(self._c, i))


def expand(c: Campaign) -> list[Case]:
    """Every case as a list (small campaigns and tests; the engine streams :class:`CaseList`)."""
    return list(CaseList(c))


def check_axes(c: Campaign, build) -> None:
    """Apply each axis's extreme values (first, last, smallest, largest; every value of a short
    list) to the first point and check the result with ``build(case)`` (the schemas: one
    ConfigError line, before anything runs)."""
    first = design_point(c, 0)
    seen = set()
    for a in c.axes:
        if a.values is not None:
            vals = list(a.values) if len(a.values) <= 64 else [a.values[0], a.values[-1]]
            nums = [v for v in vals if isinstance(v, (int, float)) and not isinstance(v, bool)]
            cand = vals if len(a.values) <= 64 else vals + ([min(nums), max(nums)] if nums else [])
        else:
            cand = [a.low, a.high] if not a.integer else [int(round(a.low)), int(round(a.high))]
        for v in cand:
            k = (a.name, repr(v))
            if k in seen:
                continue
            seen.add(k)
            pt = {**first, a.name: v}
            try:
                build(make_case(c, 0, pt))
            except ConfigError as e:
                raise ConfigError(f"{c.source}: axes.{a.name} = {show(v)}: {e}") from None
