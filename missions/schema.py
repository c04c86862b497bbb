"""Mission files (TOML): schema, parser and one-line errors.

A mission names its vehicle config, the wind, the seed, the rates, and a list of steps::

    name = "pil_beta61"
    vehicle = "../../configs/paper_pil.toml"    # relative to the mission file ("myquad": myquad.toml there
                                                 # or in the current directory; else a shipped name)
    seed = 1
    duration_limit_s = 120                       # optional sim-time cap of the whole flight
    estimator = "ekf"                            # optional: fly on the EKF's estimate (default) or "truth"

    [rates]                                      # optional
    physics_hz = 1000
    control_hz = 250
    record_hz = 50                               # MCAP telemetry decimation
    sensor_hz = 50                               # IMU recording rate (sensors are sampled at their own rates)

    [wind]                                       # optional
    velocity_ned_m_s = [0.0, 1.0, 0.0]           # mean air velocity (NED, "towards")
    gust_std_m_s = 0.2                           # Gauss-Markov turbulence std per axis
    gust_tau_s = 2.0
    seed = 7

    [verdict]                                    # optional; see missions.verdict
    attitude_tol_deg = 5.0
    position_tol_m = 0.5
    settle_s = 9.1                               # default: the attitude loop's settling time
    held_move_altitude_tol_m = 0.3               # independence: altitude off the straight path
    held_move_cross_track_tol_m = 0.3            #   and horizontal distance off it, in a held-attitude move

    [[steps]]
    kind = "attitude_ramp"                       # eq. (57)
    beta_deg = 61

    [[steps]]
    kind = "takeoff"
    altitude_m = 5

Step kinds and their fields (defaults in brackets):

* ``takeoff``: ``altitude_m`` (above the start point), ``tolerance_m`` [0.3],
  ``speed_tolerance_m_s`` [0.3], ``timeout_s`` [30].
* ``goto``: ``position_ned_m`` [x, y, z], ``tolerance_m`` [0.3], ``speed_tolerance_m_s`` [0.3],
  ``timeout_s`` [60],
  ``speed_m_s`` [none: a step setpoint, the paper's; else the setpoint moves at this speed].
* ``attitude_step``: ``roll_deg``, ``pitch_deg``, ``yaw_deg`` [0 each]; non-blocking.
* ``attitude_ramp``: eq. (57): roll = pitch = 0 until z <= ``trigger_z_m`` [-2], then ramp to
  ``beta_deg`` over ``duration_s`` [5], then hold; ``yaw_deg`` [0]; non-blocking.
* ``hold``: ``seconds``.
* ``land``: ``descent_speed_m_s`` [0.5], ``timeout_s`` [60]; completes on ground contact.

A waypoint (take-off altitude or goto target) is *reached* when the vehicle is within
``tolerance_m`` of it and slower than ``speed_tolerance_m_s`` (passing through the tolerance
sphere on an overshoot does not count).

Attitude steps change the attitude reference and return at once (position and attitude are
independent); position steps block until reached or timed out (sim time).

Errors are :class:`tiltsil.errors.ConfigError` with one line naming the file, the step index and
kind, the field and the value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tiltsil.bounds import MAX_NAME, MAX_PATH, SEED, Bound, check_text, clip, nonneg, positive, show, symmetric
from tiltsil.config import VehicleConfig, load_vehicle, read_toml
from tiltsil.errors import ConfigError, TiltsilError
from tiltsil.vehicle_model.uncertainty import Distribution, draw_true_vehicle, parse_uncertainty
from tiltsil.vehicle_model.wind import DRYDEN_H_MAX_M, DRYDEN_W20_M_S
from tiltsil.paths import safe_name


@dataclass(frozen=True)
class Takeoff:
    altitude_m: float
    tolerance_m: float = 0.3
    speed_tolerance_m_s: float = 0.3
    timeout_s: float = 30.0
    kind: str = "takeoff"


@dataclass(frozen=True)
class Goto:
    position_ned_m: tuple[float, float, float]
    tolerance_m: float = 0.3
    speed_tolerance_m_s: float = 0.3
    timeout_s: float = 60.0
    speed_m_s: float | None = None
    kind: str = "goto"


@dataclass(frozen=True)
class AttitudeStep:
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0
    kind: str = "attitude_step"


@dataclass(frozen=True)
class AttitudeRamp:
    beta_deg: float
    trigger_z_m: float = -2.0
    duration_s: float = 5.0
    yaw_deg: float = 0.0
    kind: str = "attitude_ramp"


@dataclass(frozen=True)
class Hold:
    seconds: float
    kind: str = "hold"


@dataclass(frozen=True)
class Land:
    descent_speed_m_s: float = 0.5
    timeout_s: float = 60.0
    kind: str = "land"


Step = Takeoff | Goto | AttitudeStep | AttitudeRamp | Hold | Land


@dataclass(frozen=True)
class Wind:
    velocity_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std_m_s: float = 0.0
    gust_tau_s: float = 2.0
    seed: int = 0
    turbulence: str = "gauss_markov"  # or "dryden" (vehicle_model.wind.DrydenWind)
    dryden_w20_m_s: float = DRYDEN_W20_M_S["light"]  # wind at 20 ft: MIL-F-8785C's light turbulence (15 kt)
    dryden_altitude_m: float = 5.0  # where the scale lengths and intensities are evaluated (the paper's hover)
    dryden_airspeed_m_s: float | None = None  # None: the mean wind speed, at least 1 m/s

    @property
    def mean_speed_m_s(self) -> float:
        return math.sqrt(sum(v * v for v in self.velocity_ned_m_s))

    @property
    def turbulence_std_m_s(self) -> float:
        """The largest per-axis turbulence std [m/s] (Gauss-Markov's gust_std_m_s, or Dryden's sigma_u)."""
        if self.turbulence == "dryden":
            from tiltsil.vehicle_model.wind import dryden_low_altitude

            return max(dryden_low_altitude(self.dryden_altitude_m, self.dryden_w20_m_s)[1])
        return self.gust_std_m_s

    @property
    def design_speed_m_s(self) -> float:
        """Speed used by the pre-flight disturbance check: |mean| + 2 sigma (~97.7 % of gusts)."""
        return self.mean_speed_m_s + 2.0 * self.turbulence_std_m_s


@dataclass(frozen=True)
class Rates:
    physics_hz: float = 1000.0
    control_hz: float = 250.0
    record_hz: float = 50.0
    sensor_hz: float = 50.0


@dataclass(frozen=True)
class VerdictRule:
    attitude_tol_deg: float = 5.0
    position_tol_m: float = 0.5
    settle_s: float | None = None  # None: autopilot.controller.attitude_settling_time_s(vehicle)
    held_move_altitude_tol_m: float = 0.3  # independence: altitude off the straight path in a held-attitude move
    held_move_cross_track_tol_m: float = 0.3  # independence: horizontal distance off it


@dataclass(frozen=True)
class Mission:
    name: str
    source: str
    vehicle_path: str
    vehicle: VehicleConfig
    steps: tuple[Step, ...]
    seed: int = 0
    wind: Wind = field(default_factory=Wind)
    rates: Rates = field(default_factory=Rates)
    verdict: VerdictRule = field(default_factory=VerdictRule)
    duration_limit_s: float = 600.0
    description: str = ""
    estimator: str = "ekf"  # what the controller flies on: "ekf" (autopilot.ekf on the sensors) or "truth"
    setpoints: str = "auto"  # "auto" (PX4 AUTO shaping) or "offboard" (targets as they are)
    uncertainty: dict[str, Distribution] = field(default_factory=dict)  # vehicle_model.uncertainty

    def true_vehicle(self) -> tuple[VehicleConfig, dict]:
        """(the vehicle the simulator flies, {``true.*``: drawn value}): ``vehicle`` itself without
        an ``[uncertainty]`` table, else one draw from the seed's parameter stream
        (:data:`PARAMETER_STREAM`; the controller keeps ``vehicle``)."""
        if not self.uncertainty:
            return self.vehicle, {}
        import numpy as np

        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(PARAMETER_STREAM,)))
        return draw_true_vehicle(self.vehicle, self.uncertainty, rng)


#: spawn key of the seed's parameter stream (the flight's own streams are SeedSequence(seed).spawn(n),
#: keys 0, 1, ...: this one never collides with them)
PARAMETER_STREAM = 0x7A11


ESTIMATORS = ("ekf", "truth")

# ---------------------------------------------------------------------------------------------

_STEP_TYPES: dict[str, type] = {
    "takeoff": Takeoff,
    "goto": Goto,
    "attitude_step": AttitudeStep,
    "attitude_ramp": AttitudeRamp,
    "hold": Hold,
    "land": Land,
}

# field -> (type, bound, required): type one of "num", "vec3", "int", "str"; bound the declared
# range (tiltsil.bounds.Bound; a vec3 may give one per axis), None for strings. Every numeric key
# has one (tests/test_bounds_fuzz.py feeds each NaN, inf, 1e308 and huge integers).
#: the longest flight, and so every duration and timeout [s]: a day of sim time (FlightData grows
#: with the flight flown, ~450 MB an hour at 250 Hz, not with the limit)
MAX_FLIGHT_S = 86_400.0
#: the stated bound of every position (no geofence in a mission file): within 10 km of the start
#: horizontally, at most 1 km above it and never below the ground plane (NED z <= 0) [m]
MAX_HORIZONTAL_M, MAX_ALTITUDE_M = 10_000.0, 1_000.0
RATE_HZ_RANGE = (1.0, 1e5)  # loop/record rates [Hz]
TAU_MAX_S = 1e4  # time constants [s]
_DUR = positive(MAX_FLIGHT_S, "s", "at most a day of sim time (milliseconds?)")
_DUR0 = nonneg(MAX_FLIGHT_S, "s", "at most a day of sim time (milliseconds?)")
_TOL = positive(100.0, "m", "expected m (centimetres? millimetres?)")
_SPEED_TOL = positive(50.0, "m/s", "expected m/s")
_ANGLE = symmetric(180.0, "deg", "radians?")
_BETA = Bound(-90.0, 90.0, unit="deg", hint="the diagonal attitude roll = pitch = beta must be within [-90, 90] deg (radians?)")
_Z = Bound(-MAX_ALTITUDE_M, 0.0, unit="m", hint=f"NED z: at most {MAX_ALTITUDE_M:g} m above the start, not below the ground")
_NE = symmetric(MAX_HORIZONTAL_M, "m", f"within {MAX_HORIZONTAL_M:g} m of the start (kilometres? millimetres?)")
_RATE = Bound(*RATE_HZ_RANGE, unit="Hz", hint="a period in s?")
_TAU = Bound(0.0, TAU_MAX_S, lo_open=True, unit="s", hint="implausible time constant (milliseconds?)")
_WIND = symmetric(50.0, "m/s", "a wind over 50 m/s (a hurricane is 33) flies nothing (km/h? knots?)")

_FIELDS: dict[str, dict[str, tuple[str, Any, bool]]] = {
    "takeoff": {
        "altitude_m": ("num", positive(MAX_ALTITUDE_M, "m", "at most 1 km above the start (millimetres? feet?)"), True),
        "tolerance_m": ("num", _TOL, False),
        "speed_tolerance_m_s": ("num", _SPEED_TOL, False),
        "timeout_s": ("num", _DUR, False),
    },
    "goto": {
        "position_ned_m": ("vec3", (_NE, _NE, _Z), True),
        "tolerance_m": ("num", _TOL, False),
        "speed_tolerance_m_s": ("num", _SPEED_TOL, False),
        "timeout_s": ("num", _DUR, False),
        "speed_m_s": ("num", positive(100.0, "m/s", "expected m/s (km/h?)"), False),
    },
    "attitude_step": {"roll_deg": ("num", _ANGLE, False), "pitch_deg": ("num", _ANGLE, False), "yaw_deg": ("num", _ANGLE, False)},
    "attitude_ramp": {
        "beta_deg": ("num", _BETA, True),
        "trigger_z_m": ("num", _Z, False),
        "duration_s": ("num", _DUR, False),
        "yaw_deg": ("num", _ANGLE, False),
    },
    "hold": {"seconds": ("num", _DUR0, True)},
    "land": {"descent_speed_m_s": ("num", positive(20.0, "m/s", "expected m/s"), False), "timeout_s": ("num", _DUR, False)},
}

_SECTION_FIELDS: dict[str, dict[str, tuple[str, Any, bool]]] = {
    "wind": {
        "velocity_ned_m_s": ("vec3", _WIND, False),
        "gust_std_m_s": ("num", nonneg(30.0, "m/s", "a gust std over 30 m/s is not turbulence (km/h? knots?)"), False),
        "gust_tau_s": ("num", _TAU, False),
        "seed": ("int", SEED, False),
        "turbulence": ("str", None, False),
        "dryden_w20_m_s": ("num", nonneg(50.0, "m/s", "MIL-F-8785C's severe turbulence is W20 = 23 m/s (45 kt; knots?)"), False),
        "dryden_altitude_m": ("num", nonneg(DRYDEN_H_MAX_M, "m", "the low-altitude Dryden model holds below 1000 ft (feet?)"), False),
        "dryden_airspeed_m_s": ("num", positive(100.0, "m/s", "expected m/s (km/h?)"), False),
    },
    "rates": {"physics_hz": ("num", _RATE, False), "control_hz": ("num", _RATE, False), "record_hz": ("num", _RATE, False),
              "sensor_hz": ("num", _RATE, False)},
    "verdict": {"attitude_tol_deg": ("num", positive(180.0, "deg", "radians?"), False),
                "position_tol_m": ("num", positive(MAX_HORIZONTAL_M, "m"), False), "settle_s": ("num", _DUR0, False),
                "held_move_altitude_tol_m": ("num", positive(MAX_HORIZONTAL_M, "m"), False),
                "held_move_cross_track_tol_m": ("num", positive(MAX_HORIZONTAL_M, "m"), False)},
}
_SECTION_TYPES = {"wind": Wind, "rates": Rates, "verdict": VerdictRule}
#: the top-level numeric keys: (type, bound, default)
_TOP_FIELDS: dict[str, tuple[str, Any, Any]] = {"seed": ("int", SEED, 0), "duration_limit_s": ("num", _DUR, 600.0)}
TURBULENCE = ("gauss_markov", "dryden")
_TOP = {"name", "description", "vehicle", "seed", "duration_limit_s", "wind", "rates", "verdict", "uncertainty", "steps", "setpoints",
        "position_control", "estimator"}
#: mission ``setpoints`` values (missions.executor.SETPOINT_MODES)
SETPOINT_MODES = ("auto", "offboard")
_CHOICES = {"wind.turbulence": TURBULENCE, "setpoints": SETPOINT_MODES}
#: at most this many steps in a mission
MAX_STEPS = 10_000


def _value(where: str, key: str, value: Any, typ: str, bound: Any) -> Any:
    if typ == "str":
        limit = MAX_PATH if key == "vehicle" else MAX_NAME
        v = check_text(f"{where}{key}", value, limit, empty=False)
        choices = _CHOICES.get(f"{where.split(': ')[-1]}{key}")
        if choices is not None and v not in choices:
            raise ConfigError(f"{where}{key} = {show(v)}: expected one of {', '.join(choices)}")
        return v
    if typ == "vec3":
        if not isinstance(value, list) or len(value) != 3:
            raise ConfigError(f"{where}{key} = {show(value)}: expected a list of 3 numbers")
        bs = bound if isinstance(bound, tuple) else (bound,) * 3
        return tuple(_value(where, f"{key}[{i}]", v, "num", b) for i, (v, b) in enumerate(zip(value, bs)))
    return bound.check(f"{where}{key}", value)


def _table(where: str, table: Any, spec: dict[str, tuple[str, str | None, bool]], ignore: tuple[str, ...] = ()) -> dict:
    if not isinstance(table, dict):
        raise ConfigError(f"{where.rstrip(': ')}: expected a table, got {show(table)}")
    out = {}
    for key, val in table.items():
        if key in ignore:
            continue
        if key not in spec:
            raise ConfigError(f"{where}{clip(key)} = {show(val)}: unknown field (known: {', '.join(spec)})")
        typ, bound, _ = spec[key]
        out[key] = _value(where, key, val, typ, bound)
    for key, (_, _, required) in spec.items():
        if required and key not in table:
            raise ConfigError(f"{where}{key} is missing")
    return out


def _step(src: str, i: int, raw: Any) -> Step:
    if not isinstance(raw, dict):
        raise ConfigError(f"{src}: steps[{i}]: expected a table ([[steps]]), got {show(raw)}")
    kind = raw.get("kind")
    if kind is None:
        raise ConfigError(f"{src}: steps[{i}]: kind is missing (one of {', '.join(_STEP_TYPES)})")
    if not isinstance(kind, str) or kind not in _STEP_TYPES:  # a list or table is not hashable: never a TypeError
        raise ConfigError(f"{src}: steps[{i}]: kind = {show(kind)}: unknown step kind (one of {', '.join(_STEP_TYPES)})")
    where = f"{src}: steps[{i}] ({kind}): "
    kw = _table(where, raw, _FIELDS[kind], ignore=("kind",))
    return _STEP_TYPES[kind](**kw)


def find_vehicle(name: str, base_dir: Path | None = None) -> Path | str:
    """The vehicle file a mission's ``vehicle = NAME`` (or ``--vehicle NAME``) means: NAME, then
    NAME.toml, relative to the mission's directory ``base_dir``; then the same in the current
    directory (not for a shipped mission or campaign: it flies its shipped vehicle unless
    ``--vehicle`` says otherwise); else NAME itself, which :func:`tiltsil.config.load_vehicle` resolves as a
    shipped config's name (``paper_pil``) or reports as missing."""
    from tiltsil.resources import shipped_dir

    p = Path(name)
    if p.is_absolute():
        return p
    names = [p] if p.suffix == ".toml" else [p, p.with_name(p.name + ".toml")]
    dirs = [base_dir] if base_dir is not None else []
    try:
        shipped = base_dir is not None and Path(base_dir).resolve() in {shipped_dir(k).resolve() for k in ("mission", "campaign", "vehicle config")}
    except (OSError, ConfigError):
        shipped = False
    if not shipped:
        dirs.append(Path("."))
    for d in dirs:
        for n in names:
            if (Path(d) / n).is_file():
                return Path(d) / n
    return name


def mission_from_dict(data: dict, source: str = "<dict>", base_dir: Path | None = None, vehicle: VehicleConfig | None = None) -> Mission:
    """Build and validate a :class:`Mission` from a parsed TOML table."""
    src = source
    for key in data:
        if key not in _TOP:
            raise ConfigError(f"{src}: {clip(key)} = {show(data[key])}: unknown key (known: {', '.join(sorted(_TOP))})")
    name = _value(f"{src}: ", "name", data.get("name", Path(src).stem), "str", None)
    try:
        safe_name(name)  # the log and plots are <out>/<name>.*: never outside --out
    except TiltsilError as e:
        raise ConfigError(f"{src}: {e}") from None
    desc = check_text(f"{src}: description", data.get("description", ""))
    if "vehicle" not in data:
        raise ConfigError(f"{src}: vehicle is missing (path of a vehicle config, relative to the mission file)")
    vpath = _value(f"{src}: ", "vehicle", data["vehicle"], "str", None)
    if vehicle is None:
        try:
            vehicle = load_vehicle(find_vehicle(vpath, base_dir))
        except ConfigError as e:
            raise ConfigError(f"{src}: vehicle = {show(vpath)}: {e}") from None
    seed = _value(f"{src}: ", "seed", data.get("seed", 0), "int", SEED)
    dur = _value(f"{src}: ", "duration_limit_s", data.get("duration_limit_s", 600.0), "num", _DUR)
    estimator = _value(f"{src}: ", "estimator", data.get("estimator", "ekf"), "str", None)
    if estimator not in ESTIMATORS:
        raise ConfigError(f"{src}: estimator = {show(estimator)}: expected one of {', '.join(ESTIMATORS)}")
    sections = {}
    for sec, cls in _SECTION_TYPES.items():
        if sec in data:
            kw = _table(f"{src}: {sec}.", data[sec], _SECTION_FIELDS[sec])
            sections[sec] = cls(**kw)
        else:
            sections[sec] = cls()
    rates: Rates = sections["rates"]
    for key in ("physics_hz", "control_hz", "record_hz", "sensor_hz"):
        r = getattr(rates, key)
        period = 1e6 / r
        if abs(period - round(period)) > 1e-6 * period:
            raise ConfigError(f"{src}: rates.{key} = {r!r}: not a whole number of microseconds")
    pp, cp, rp = (round(1e6 / rates.physics_hz), round(1e6 / rates.control_hz), round(1e6 / rates.record_hz))
    if cp % pp:
        raise ConfigError(f"{src}: rates.control_hz = {rates.control_hz!r}: the control period must be a multiple of the physics period ({pp} us)")
    if rp % cp:
        raise ConfigError(f"{src}: rates.record_hz = {rates.record_hz!r}: the record period must be a multiple of the control period ({cp} us)")
    if round(1e6 / rates.sensor_hz) % cp:
        raise ConfigError(f"{src}: rates.sensor_hz = {rates.sensor_hz!r}: the sensor period must be a multiple of the control period ({cp} us)")
    raw_steps = data.get("steps")
    if raw_steps is None:
        raise ConfigError(f"{src}: steps is missing (a list of [[steps]] tables)")
    if not isinstance(raw_steps, list) or not raw_steps:
        raise ConfigError(f"{src}: steps = {show(raw_steps)}: expected a non-empty list of [[steps]] tables")
    if len(raw_steps) > MAX_STEPS:
        raise ConfigError(f"{src}: steps: {len(raw_steps)} steps, at most {MAX_STEPS}")
    steps = tuple(_step(src, i, s) for i, s in enumerate(raw_steps))
    wind: Wind = sections["wind"]
    if wind.turbulence == "dryden" and wind.gust_std_m_s > 0:
        raise ConfigError(f"{src}: wind.gust_std_m_s = {wind.gust_std_m_s!r}: a Dryden wind takes its intensities from "
                          "wind.dryden_w20_m_s (MIL-F-8785C); leave gust_std_m_s out")
    unc = parse_uncertainty(f"{src}: uncertainty", data["uncertainty"]) if "uncertainty" in data else {}
    setpoints = _value(f"{src}: ", "setpoints", data.get("setpoints", "auto"), "str", None)
    if setpoints not in SETPOINT_MODES:
        raise ConfigError(f"{src}: setpoints = {setpoints!r}: expected one of {', '.join(SETPOINT_MODES)}")
    if "position_control" in data:  # the mission's overrides of the vehicle's PX4 limits
        vehicle = _override_position_control(src, vehicle, data["position_control"])
    return Mission(
        name=name,
        source=src,
        vehicle_path=vpath,
        vehicle=vehicle,
        steps=steps,
        seed=seed,
        wind=sections["wind"],
        rates=rates,
        verdict=sections["verdict"],
        duration_limit_s=dur,
        description=desc,
        estimator=estimator,
        uncertainty=unc,
        setpoints=setpoints,
    )


def _override_position_control(src: str, vehicle: VehicleConfig, table: Any) -> VehicleConfig:
    """``vehicle`` with the mission's ``[position_control]`` keys (PX4 names, e.g.
    ``MPC_XY_CRUISE``) replacing its own, validated as the vehicle config validates them."""
    import dataclasses

    from tiltsil.config import vehicle_from_dict

    if not isinstance(table, dict):
        raise ConfigError(f"{src}: position_control = {table!r}: expected a table")
    merged = {**dataclasses.asdict(vehicle.position_control), **table}
    probe = {"airframe": dataclasses.asdict(vehicle.airframe), "rotor": dataclasses.asdict(vehicle.rotor),
             "tilt": dataclasses.asdict(vehicle.tilt), "position_control": merged, "name": vehicle.name}
    for k, v in probe["airframe"].items():
        if isinstance(v, tuple):
            probe["airframe"][k] = list(v)
    try:
        pc = vehicle_from_dict(probe, source=src).position_control
    except ConfigError as e:
        raise ConfigError(str(e).replace(f"{src}: position_control.", f"{src}: position_control.", 1)) from None
    return dataclasses.replace(vehicle, position_control=pc)


def load_mission(path: str | Path, seed: int | None = None, vehicle: str | Path | None = None) -> Mission:
    """Read and validate a mission TOML file; ``seed`` overrides the file's; ``vehicle`` (a
    vehicle config file or name, found by :func:`find_vehicle` from the current directory)
    replaces the mission's own ``vehicle`` (``tiltsil fly MISSION --vehicle myquad.toml``).

    ``path`` is a file, or a shipped mission named as in the repository
    (``missions/paper/pil_beta61.toml``) or bare (``pil_beta61``); an existing file wins.
    """
    from tiltsil.resources import resolve

    p = resolve(path, "mission")
    data = read_toml(p, "mission")
    cfg = None
    if vehicle is not None:
        try:
            cfg = load_vehicle(find_vehicle(str(vehicle)))
        except ConfigError as e:
            raise ConfigError(f"--vehicle {str(vehicle)!r}: {e}") from None
        data = dict(data, vehicle=str(vehicle))
    m = mission_from_dict(data, source=str(p), base_dir=p.parent, vehicle=cfg)
    if seed is not None:
        import dataclasses

        m = dataclasses.replace(m, seed=SEED.check("--seed", seed))
    return m
