"""Declared vehicle parameter uncertainty: the TRUE vehicle a Monte Carlo case flies.

A mission's (or campaign's) ``[uncertainty]`` table declares, per parameter, a distribution;
:func:`draw_true_vehicle` draws one value of each from an injected ``numpy.random.Generator``
(the mission seed's parameter stream) and returns the vehicle the *simulator* flies. The
controller and allocator keep the nominal config: the same force/moment model
(:mod:`vehicle_model.rotor_geometry`, :mod:`vehicle_model.dynamics`) with other parameters.

    [uncertainty]
    mass_rel = { dist = "normal", std = 0.03 }                 # true m = m (1 + x), x ~ N(0, 0.03) in [-0.09, 0.09]
    inertia_rel = { dist = "uniform", low = -0.1, high = 0.1 }  # each axis of J independently
    kf_rel = { dist = "normal", std = 0.03, low = -0.05, high = 0.05 }
    km_rel = { dist = "normal", std = 0.05 }
    rotor_time_constant_rel = { dist = "uniform", low = -0.2, high = 0.5 }
    tilt_gain_rel = { dist = "normal", std = 0.02 }             # true servo gain 1 + x
    cog_offset_m = { dist = "normal", std = 0.005 }             # each FRD axis, added to airframe.cog_offset_m [m]
    tilt_bias_deg = { dist = "normal", std = 0.5 }              # each servo, added to tilt.bias_deg [deg]

Keys ending in ``_rel`` are relative deviations (true = nominal x (1 + x)); the others are
offsets in the key's unit (true = nominal + x). ``normal``: ``mean`` [0], ``std``, truncated to
[``low``, ``high``] (default mean +- 3 std) by redrawing; ``uniform``: ``low``, ``high``. Every
number is bounded (:data:`LIMITS`).

What changes in the true vehicle: m; J; k_f (``rotor.max_thrust_to_weight`` re-derived so that
F_max = k_f omega_max^2 with the true m, omega_max unchanged: the motor is the same, its
propeller's coefficient is not); k_m (``rotor.km_over_kf_m`` = k_m / k_f); the motor lag;
the servo gain and biases (``tilt.gain``, ``tilt.bias_deg``, :mod:`vehicle_model.dynamics`);
the CoG (``airframe.cog_offset_m``, :func:`vehicle_model.rotor_geometry.geometry_from_config`).
The drawn values are returned as a flat dict (``true.*`` keys) for the results row and the log.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from tiltsil.bounds import Bound, show
from tiltsil.config import VehicleConfig
from tiltsil.errors import ConfigError

DISTS = ("normal", "uniform")
#: parameter -> (how many values, bound of low/high/mean, bound of std, meaning)
LIMITS: dict[str, tuple[int, Bound, Bound, str]] = {
    "mass_rel": (1, Bound(-0.5, 1.0), Bound(0.0, 0.5), "mass m, relative (true = m (1 + x))"),
    "inertia_rel": (3, Bound(-0.5, 1.0), Bound(0.0, 0.5), "each diagonal entry of J, relative"),
    "kf_rel": (1, Bound(-0.5, 1.0), Bound(0.0, 0.5), "rotor thrust coefficient k_f of eq. (1), relative"),
    "km_rel": (1, Bound(-0.5, 1.0), Bound(0.0, 0.5), "rotor drag-torque coefficient k_m of eq. (1), relative"),
    "rotor_time_constant_rel": (1, Bound(-0.9, 4.0), Bound(0.0, 2.0), "motor lag rotor.time_constant_s, relative"),
    "tilt_gain_rel": (1, Bound(-0.5, 1.0), Bound(0.0, 0.5), "servo gain tilt.gain, relative"),
    "cog_offset_m": (3, Bound(-0.5, 0.5, unit="m"), Bound(0.0, 0.2, unit="m"), "CoG offset per FRD axis [m], added"),
    "tilt_bias_deg": (4, Bound(-30.0, 30.0, unit="deg"), Bound(0.0, 10.0, unit="deg"), "servo bias per rotor [deg], added"),
}
#: how many redraws a truncated normal gets before the value is clipped to its bounds
_REDRAWS = 64


@dataclass(frozen=True)
class Distribution:
    dist: str
    low: float
    high: float
    mean: float = 0.0
    std: float = 0.0

    def draw(self, rng: np.random.Generator, n: int) -> np.ndarray:
        if self.dist == "uniform":
            return self.low + (self.high - self.low) * rng.random(n)
        out = np.empty(n)
        for i in range(n):
            for _ in range(_REDRAWS):
                v = self.mean + self.std * rng.standard_normal()
                if self.low <= v <= self.high:
                    break
            out[i] = min(self.high, max(self.low, v))
        return out


def parse_uncertainty(where: str, table: Any) -> dict[str, Distribution]:
    """The ``[uncertainty]`` table -> {parameter: Distribution}; one ConfigError line naming the
    key and value otherwise. ``where`` prefixes messages ("mission.toml: uncertainty")."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where} = {show(table)}: expected a table")
    out = {}
    for key, t in table.items():
        if key not in LIMITS:
            raise ConfigError(f"{where}.{key} = {show(t)}: unknown parameter (known: {', '.join(LIMITS)})")
        _, vb, sb, _ = LIMITS[key]
        w = f"{where}.{key}"
        if not isinstance(t, dict):
            raise ConfigError(f"{w} = {show(t)}: expected a table such as {{ dist = \"normal\", std = 0.05 }}")
        known = {"dist", "low", "high", "mean", "std"}
        for k in t:
            if k not in known:
                raise ConfigError(f"{w}.{k} = {show(t[k])}: unknown key (known: {', '.join(sorted(known))})")
        dist = t.get("dist")
        if not isinstance(dist, str) or dist not in DISTS:
            raise ConfigError(f"{w}.dist = {show(dist)}: expected one of {', '.join(DISTS)}")
        if dist == "uniform":
            if "low" not in t or "high" not in t:
                raise ConfigError(f"{w}: a uniform distribution needs low and high")
            if "std" in t or "mean" in t:
                raise ConfigError(f"{w}: a uniform distribution takes low and high only")
            lo, hi = vb.check(f"{w}.low", t["low"]), vb.check(f"{w}.high", t["high"])
            mean, std = 0.5 * (lo + hi), 0.0
        else:
            if "std" not in t:
                raise ConfigError(f"{w}: a normal distribution needs std")
            std = sb.check(f"{w}.std", t["std"])
            mean = vb.check(f"{w}.mean", t.get("mean", 0.0))
            lo = vb.check(f"{w}.low", t["low"]) if "low" in t else max(vb.lo, mean - 3.0 * std)
            hi = vb.check(f"{w}.high", t["high"]) if "high" in t else min(vb.hi, mean + 3.0 * std)
            if not lo <= mean <= hi:
                raise ConfigError(f"{w}.mean = {mean!r}: outside [low, high] = [{lo:g}, {hi:g}]")
        if hi < lo:
            raise ConfigError(f"{w}: high = {hi!r} < low = {lo!r}")
        out[key] = Distribution(dist, lo, hi, mean, std)
    return out


def draw_true_vehicle(cfg: VehicleConfig, spec: dict[str, Distribution], rng: np.random.Generator) -> tuple[VehicleConfig, dict]:
    """(the true vehicle, {``true.<name>``: value}) drawn from ``rng`` (parameters in
    :data:`LIMITS` order, so adding one keeps the others' draws only if it comes later)."""
    if not spec:
        return cfg, {}
    x = {k: spec[k].draw(rng, LIMITS[k][0]) for k in LIMITS if k in spec}

    def rel(k):
        return 1.0 + x[k] if k in x else np.ones(LIMITS[k][0])

    a, r, t = cfg.airframe, cfg.rotor, cfg.tilt
    g = cfg.environment.gravity_m_s2
    mass = a.mass_kg * float(rel("mass_rel")[0])
    inertia = tuple(float(j * s) for j, s in zip(a.inertia_kg_m2, rel("inertia_rel")))
    kf = cfg.kf * float(rel("kf_rel")[0])
    km = cfg.km * float(rel("km_rel")[0])
    cog = tuple(float(c + d) for c, d in zip(a.cog_offset_m, x.get("cog_offset_m", np.zeros(3))))
    bias = tuple(float(b + d) for b, d in zip(t.bias_deg, x.get("tilt_bias_deg", np.zeros(4))))
    airframe = dataclasses.replace(a, mass_kg=mass, inertia_kg_m2=inertia, cog_offset_m=cog)
    rotor = dataclasses.replace(r, max_thrust_to_weight=kf * r.max_speed_rad_s**2 / (mass * g), km_over_kf_m=km / kf,
                                time_constant_s=r.time_constant_s * float(rel("rotor_time_constant_rel")[0]))
    tilt = dataclasses.replace(t, gain=t.gain * float(rel("tilt_gain_rel")[0]), bias_deg=bias)
    true = dataclasses.replace(cfg, airframe=airframe, rotor=rotor, tilt=tilt)
    drawn = {"true.mass_kg": mass, "true.inertia_kg_m2": list(inertia), "true.kf": kf, "true.km": km, "true.cog_offset_m": list(cog),
             "true.tilt_bias_deg": list(bias), "true.tilt_gain": tilt.gain, "true.rotor_time_constant_s": rotor.time_constant_s}
    for k, v in drawn.items():
        if not all(math.isfinite(e) for e in (v if isinstance(v, list) else [v])):  # bounded inputs: cannot happen
            raise ConfigError(f"uncertainty: drew a non-finite {k} = {v!r}")
    return true, drawn


def spec_to_dict(spec: dict[str, Distribution]) -> dict:
    """The parsed spec as plain data (the log's /mission message)."""
    return {k: dataclasses.asdict(d) for k, d in spec.items()}
