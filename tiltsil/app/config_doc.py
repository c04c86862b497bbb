"""docs/configuration.md, generated from the schemas themselves so it cannot drift.

    python -m tiltsil.app.config_doc            # print it
    python -m tiltsil.app.config_doc --write    # (re)write docs/configuration.md in this checkout

Vehicle-config keys come from the dataclasses of :mod:`tiltsil.config` (type, unit, range check,
default and the field's own ``doc``); mission keys from :mod:`tiltsil.missions.schema`'s field
tables and dataclass defaults. What the schemas do not say -- where a key comes from in the paper
and, for missions, what it means -- is in :data:`VEHICLE_SOURCES` / :data:`MISSION_NOTES` below;
``tests/test_configuration_doc.py`` fails when a key has neither, or when the file is stale.
"""

from __future__ import annotations

import dataclasses
import sys
import typing
from pathlib import Path

#: Paper source of vehicle keys whose field ``doc`` does not cite one ("section.key").
VEHICLE_SOURCES = {
    "environment.home_lat_deg": "not in the paper (PX4 SITL's default home)",
    "environment.home_lon_deg": "not in the paper (PX4 SITL's default home)",
    "environment.home_alt_m": "not in the paper (PX4 SITL's default home)",
    "airframe.inertia_kg_m2": "Table I",
    "airframe.arm_length_m": "Table I",
    "airframe.layout": "eq. (10) ('+' layout, §II)",
    "rotor.max_speed_rad_s": "§II (omega_max; F_max = k_f omega_max^2, eq. (1))",
    "rotor.time_constant_s": "not in the paper (simulator motor lag)",
    "tilt.range_deg": "§II (±180°, PIL) and §V (±90°, eq. (58))",
    "tilt.rate_limit_deg_s": "not in the paper (simulator servo model)",
    "tilt.time_constant_s": "not in the paper (simulator servo model)",
    "tilt.bias_deg": "not in the paper (simulator servo model; Monte Carlo parameter uncertainty)",
    "tilt.gain": "not in the paper (simulator servo model; Monte Carlo parameter uncertainty)",
    "airframe.cog_offset_m": "not in the paper (0 there: rotors symmetric about the CoG, eq. (10))",
    "controller.*": "Table II (the paper's two-loop controller)",
    "controller.allocation": "not in the paper (tiltsil's saturation priority; 'clip' and 'desaturate' as PX4's CA_METHOD 0 / 1)",
    "controller.force_limit": "not in the paper (§IV ran PX4: 'px4' is its mc_pos_control; eq. (14)'s box is the analysis' wrench set)",
    "position_control.*": "not in the paper (§IV's PIL flights ran PX4 v1.15: its parameter, name and default)",
    "controller.observer_tau_s": "Table II / §IV (disturbance observer)",
    "controller.rate_hz": "§IV (PIL loop rate)",
    "sensors.*": "not in the paper (Gazebo-classic noise defaults, PX4 HIL units)",
}

#: Mission keys: (meaning, paper source). Keys are "key" (top level), "section.key" or "step.kind.key".
MISSION_NOTES = {
    "name": ("mission name (output file names)", "—"),
    "description": ("free text", "—"),
    "vehicle": ("vehicle config: a path relative to the mission file, or a shipped name (`paper_pil`)", "—"),
    "seed": ("seed of the flight's numpy Generators: sensor noise and the TRUE vehicle drawn from `[uncertainty]`", "—"),
    "duration_limit_s": ("sim-time cap of the whole flight", "—"),
    "setpoints": ("`auto`: take-off/goto targets become PX4's jerk-limited AUTO trajectory (FlightTaskAuto); `offboard`: "
                  "targets go to the controller as they are (a step, or the goto's speed_m_s ramp), as PX4 offboard", "§IV (PX4 missions)"),
    "estimator": ("what the controller flies on: `ekf` (the error-state EKF of autopilot.ekf on the simulated sensors, "
                  "as PX4's EKF2 in the paper's PIL flights) or `truth` (the simulator's state); `tiltsil fly --estimator` overrides it",
                  "§IV (PX4's EKF in the PIL loop)"),
    "position_control.*": ("overrides of the vehicle's `[position_control]` PX4 keys for this mission (e.g. MPC_XY_CRUISE)", "—"),
    "rates.physics_hz": ("physics (RK4) rate", "—"),
    "rates.control_hz": ("controller rate (a multiple of the physics period)", "§IV (250 Hz PIL loop)"),
    "rates.record_hz": ("MCAP telemetry rate (a multiple of the control period)", "—"),
    "rates.sensor_hz": ("sensor-suite sample rate (log only; a multiple of the control period)", "—"),
    "wind.velocity_ned_m_s": ("mean air velocity, NED, 'towards'", "§V (~1 m/s in the hardware runs)"),
    "wind.gust_std_m_s": ("Gauss-Markov turbulence std per axis", "—"),
    "wind.gust_tau_s": ("turbulence correlation time", "—"),
    "wind.seed": ("seed of the turbulence", "—"),
    "wind.turbulence": ("`gauss_markov` (first-order, gust_std_m_s / gust_tau_s) or `dryden` (MIL-F-8785C low-altitude "
                        "Dryden spectra, `vehicle_model.wind.DrydenWind`)", "—"),
    "wind.dryden_w20_m_s": ("Dryden: wind speed at 20 ft; sigma_w = 0.1 W20 (light 7.7, moderate 15.4, severe 23.2 m/s)",
                            "MIL-F-8785C / MIL-HDBK-1797"),
    "wind.dryden_altitude_m": ("Dryden: altitude where the scale lengths and intensities are evaluated (clamped to >= 10 ft)",
                               "MIL-F-8785C / MIL-HDBK-1797"),
    "wind.dryden_airspeed_m_s": ("Dryden: speed the frozen turbulence passes the vehicle at (default: the mean wind, >= 1 m/s)", "—"),
    "verdict.attitude_tol_deg": ("largest attitude error of a 'tracked' flight, counted after settle_s", "—"),
    "verdict.position_tol_m": ("largest position error after a waypoint is reached", "—"),
    "verdict.settle_s": ("how long a reference is constant before its error counts (default: the attitude "
                         "loop's settling time from the gains)", "Table II (gains)"),
    "verdict.held_move_altitude_tol_m": ("independence: largest altitude deviation from the straight path while the "
                                         "attitude is held and the position moves (goto transit)", "§I, §IV (independent control)"),
    "verdict.held_move_cross_track_tol_m": ("independence: largest horizontal (cross-track) deviation from the straight "
                                            "path in a held-attitude move", "§I, §IV (independent control)"),
    "step.takeoff.altitude_m": ("climb to this height above the start point", "§IV (5 m)"),
    "step.takeoff.tolerance_m": ("reached within this distance ...", "—"),
    "step.takeoff.speed_tolerance_m_s": ("... and slower than this", "—"),
    "step.takeoff.timeout_s": ("fail the step after this sim time", "—"),
    "step.goto.position_ned_m": ("target position, NED", "§IV (p_d = [10, 10, -5] m)"),
    "step.goto.tolerance_m": ("reached within this distance ...", "—"),
    "step.goto.speed_tolerance_m_s": ("... and slower than this", "—"),
    "step.goto.timeout_s": ("fail the step after this sim time", "—"),
    "step.goto.speed_m_s": ("auto: the cruise speed of this leg (PX4's DO_CHANGE_SPEED; absent: MPC_XY_CRUISE); offboard: move "
                            "the setpoint at this speed (absent: a step setpoint)", "—"),
    "step.attitude_step.roll_deg": ("roll reference (non-blocking)", "§V (±40°)"),
    "step.attitude_step.pitch_deg": ("pitch reference", "§V (±40°)"),
    "step.attitude_step.yaw_deg": ("yaw reference", "—"),
    "step.attitude_ramp.beta_deg": ("roll = pitch = beta at the end of the ramp", "eq. (57), §IV (61°, 63°, 90°)"),
    "step.attitude_ramp.trigger_z_m": ("start the ramp once z <= this (NED, m)", "eq. (57)"),
    "step.attitude_ramp.duration_s": ("ramp time", "eq. (57)"),
    "step.attitude_ramp.yaw_deg": ("yaw reference", "—"),
    "step.hold.seconds": ("hold the current setpoints this long", "—"),
    "step.land.descent_speed_m_s": ("descent speed", "—"),
    "step.land.timeout_s": ("fail the step after this sim time", "—"),
}

_VEHICLE_RANGE = {"positive": "> 0", "nonneg": "≥ 0", None: "any"}
_MISSION_RANGE = {"pos": "> 0", "nonneg": "≥ 0", "angle": "[-180, 180]", "beta": "[-90, 90]",
                  "rate": "[1, 1e5] Hz", "tau": "(0, 1e4] s", None: "any"}
_MISSION_TYPE = {"num": "number", "vec3": "[x, y, z] numbers", "int": "integer", "str": "string"}


def _unit_of(key: str) -> str:
    for suffix, unit in (("_m_s", "m/s"), ("_deg", "deg"), ("_hz", "Hz"), ("_s", "s"), ("_m", "m")):
        if key.endswith(suffix):
            return unit
    return "—" if key not in ("seconds",) else "s"


def _type_name(t) -> str:
    if t is float:
        return "number"
    if t is str:
        return "string"
    if t is int:
        return "integer"
    if typing.get_origin(t) is tuple:
        return f"[{len(typing.get_args(t))} numbers]"
    return str(t)


def _fmt_default(f: dataclasses.Field) -> str:
    if f.default is not dataclasses.MISSING:
        v = f.default
    elif f.default_factory is not dataclasses.MISSING:
        v = f.default_factory()
    else:
        return "**required**"
    if isinstance(v, tuple):
        return "[" + ", ".join(f"{x:g}" if isinstance(x, float) else str(x) for x in v) + "]"
    if isinstance(v, float):
        return f"{v:g}"
    if v is None:
        return "none"
    return f"`{v!r}`" if isinstance(v, str) else str(v)


def vehicle_rows() -> list[tuple[str, ...]]:
    """(key, type, unit, range, default, meaning / paper source) for every vehicle-config key."""
    from tiltsil import config

    rows = [("name", "string", "—", "any", "the file name", "config name"),
            ("description", "string", "—", "any", '""', "free text")]
    for sec, cls in config._SECTIONS.items():
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            key = f"{sec}.{f.name}"
            doc = f.metadata.get("doc", "")
            src = VEHICLE_SOURCES.get(key) or VEHICLE_SOURCES.get(f"{sec}.*", "")
            text = "; ".join(x for x in (doc, src) if x)
            chk = f.metadata.get("check")
            b = f.metadata.get("bound")
            rng = b.interval() if b is not None else _VEHICLE_RANGE.get(chk, str(chk))
            if hints[f.name] is str:
                choices = _choices(key)
                rng = " | ".join(f"`{c}`" for c in choices) if choices else "see meaning"
            rows.append((key, _type_name(hints[f.name]), f.metadata.get("unit") or "—", rng, _fmt_default(f), text))
    return rows


def _choices(key: str) -> tuple:
    """The allowed values of a string key, from the constants the loader checks against."""
    from tiltsil import config

    names = {"airframe.layout": "_LAYOUTS", "controller.allocation": "ALLOCATION_POLICIES", "controller.force_limit": "FORCE_LIMITS"}
    return tuple(getattr(config, names[key], ())) if key in names else ()


def _range(bound, key: str = "") -> str:
    """The declared range of a key (a Bound, or one per axis of a vec3)."""
    from tiltsil.bounds import MAX_NAME, MAX_PATH, MAX_TEXT

    if bound is None:
        choices = _mission_choices(key)
        if choices:
            return " \\| ".join(f"`{c}`" for c in choices)
        return f"≤ {MAX_PATH if key == 'vehicle' else MAX_TEXT if key == 'description' else MAX_NAME} characters"
    if isinstance(bound, tuple):
        return "; ".join(f"{ax}: {b.interval()}" for ax, b in zip("NED", bound))
    return bound.interval()


def _mission_choices(key: str) -> tuple:
    from tiltsil.missions import schema

    return schema._CHOICES.get(key, ())


def mission_rows() -> list[tuple[str, ...]]:
    """(key, type, unit, range, default, meaning, paper source) for every mission key."""
    from tiltsil.missions import schema
    from tiltsil.vehicle_model.uncertainty import LIMITS

    rows = []
    top = {"name": ("str", None, False, "the file name"), "description": ("str", None, False, '""'),
           "vehicle": ("str", None, True, "**required**"), "setpoints": ("str", None, False, "`'auto'`"),
           "estimator": ("str", None, False, "`'ekf'`"),
           **{k: (typ, b, False, _fmt_value(dflt)) for k, (typ, b, dflt) in schema._TOP_FIELDS.items()}}
    for key in sorted(schema._TOP - {"wind", "rates", "verdict", "steps", "uncertainty", "position_control"}):
        typ, b, _req, dflt = top[key]
        rows.append((key, _MISSION_TYPE[typ], _unit_of(key), _range(b, key), dflt, *_note(key)))
    rows.append(("position_control.*", "table", "—", "as the vehicle's", "the vehicle's",
                 *_note("position_control.*")))
    for sec, spec in schema._SECTION_FIELDS.items():
        defaults = {f.name: f for f in dataclasses.fields(schema._SECTION_TYPES[sec])}
        for key, (typ, b, req) in spec.items():
            d = "**required**" if req else _fmt_default(defaults[key])
            rows.append((f"{sec}.{key}", _MISSION_TYPE[typ], _unit_of(key), _range(b, f"{sec}.{key}"), d,
                         *_note(f"{sec}.{key}")))
    for name, (n, vb, sb, meaning) in LIMITS.items():
        rows.append((f"uncertainty.{name}", "`{ dist = \"normal\", std, [mean, low, high] }` or `{ dist = \"uniform\", low, high }`",
                     vb.unit or "relative", f"low/high/mean {vb.interval()}; std {sb.interval()}", "none (nominal)",
                     f"the TRUE vehicle the simulator flies ({n} draw{'s' if n > 1 else ''}): {meaning}; the controller keeps "
                     "the nominal config", "—"))
    for kind, spec in schema._FIELDS.items():
        defaults = {f.name: f for f in dataclasses.fields(schema._STEP_TYPES[kind])}
        for key, (typ, b, req) in spec.items():
            d = "**required**" if req else _fmt_default(defaults[key])
            rows.append((f"[[steps]] kind = \"{kind}\": {key}", _MISSION_TYPE[typ], _unit_of(key),
                         _range(b, key), d, *_note(f"step.{kind}.{key}")))
    return rows


def _fmt_value(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def campaign_rows() -> list[tuple[str, ...]]:
    """(key, type, range, default, meaning) of the campaign file's own numbers and strings."""
    from tiltsil.bounds import MAX_NAME, MAX_TEXT, SEED
    from tiltsil.campaigns import spec

    return [
        ("name", "string", f"≤ {MAX_NAME} characters", "the file name", "campaign name (output folder)"),
        ("description", "string", f"≤ {MAX_TEXT} characters", '""', "free text"),
        ("kind", "string", " \\| ".join(f"`{k}`" for k in spec.KINDS), "`'flight'`", "fly the mission, or solve the envelope"),
        ("design", "string", " \\| ".join(f"`{k}`" for k in spec.DESIGNS), "`'grid'`", "every combination, or sampled"),
        ("samples", "integer", spec.SAMPLES.interval(), "16", f"random / lhs cases (more than {spec.MAX_CASES:,} need `--max-cases`)"),
        ("seed", "integer", SEED.interval(), "0", "seed of the random / lhs design"),
        ("timeout_s", "number", spec.TIMEOUT_S.interval() + " s", "900", "per case, wall clock"),
        ("axes.NAME.start / stop / step / low / high", "number", spec.AXIS_NUMBER.interval(), "—",
         "then every axis's extreme values go through the mission / vehicle ranges above before anything runs"),
        ("(cases)", "—", f"≤ {spec.MAX_CASES:,} (`--max-cases N` up to {spec.HARD_MAX_CASES:,})", "—",
         "the design's case count, stated before the run; cases are built lazily"),
        ("[uncertainty]", "table", "as the mission's", "—", "replaces the base mission's `[uncertainty]`"),
    ]


def _note(key: str) -> tuple[str, str]:
    return MISSION_NOTES.get(key, ("", ""))


def undocumented() -> list[str]:
    """Keys with no meaning or paper source (the test lists them)."""
    out = [r[0] for r in vehicle_rows() if not r[5]]
    out += [r[0] for r in mission_rows() if not r[5]]
    return out


def _table(header: tuple[str, ...], rows) -> str:
    L = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        L.append("| " + " | ".join(str(c).replace("|", "\\|") for c in r) + " |")
    return "\n".join(L)


def render() -> str:
    head = ("<!-- generated by `python -m tiltsil.app.config_doc --write`; tests/test_configuration_doc.py "
            "fails when it is stale. Edit tiltsil/config.py, missions/schema.py or tiltsil/app/config_doc.py. -->\n\n"
            "# Configuration keys\n\n"
            "Every key of a vehicle config (`configs/*.toml`, read by `tiltsil.config.load_vehicle`) and of a "
            "mission file (`missions/paper/*.toml`, read by `tiltsil.missions.schema.load_mission`): type, unit, "
            "the range the loader enforces (anything else is a one-line error naming the key and the value), "
            "default, and where it comes from in the paper. Units are SI unless the key says otherwise; frames "
            "are NED world / FRD body. An unknown key is an error, not ignored.\n")
    veh = _table(("key", "type", "unit", "range", "default", "meaning; paper source"), vehicle_rows())
    mis = _table(("key", "type", "unit", "range", "default", "meaning", "paper source"), mission_rows())
    cam = _table(("key", "type", "range", "default", "meaning"), campaign_rows())
    return (f"{head}\n## Vehicle config\n\nSections `[airframe]`, `[rotor]` and `[tilt]` are required; the others "
            f"may be left out (every key of theirs has a default).\n\n{veh}\n\n## Mission file\n\n"
            f"`[rates]`, `[wind]`, `[verdict]`, `[position_control]`, `[uncertainty]` are optional tables; `[[steps]]` is a non-empty list, each with a "
            f"`kind`.\n\n{mis}\n\n## Campaign file\n\nThe campaign file's own keys (`campaigns/spec.py`; the axes and "
            f"their named overrides are described in docs/campaigns.md).\n\n{cam}\n\n## Limits of every file\n\n"
            f"{_limits()}\n")


def _limits() -> str:
    from tiltsil import bounds

    return (f"Every TOML file (vehicle, mission, campaign) is at most {bounds.MAX_FILE_BYTES:,} bytes and nested at most "
            f"{bounds.MAX_DEPTH} tables/arrays deep; a free-text string (a description) is at most {bounds.MAX_TEXT:,} "
            f"characters, a name {bounds.MAX_NAME}, a path {bounds.MAX_PATH}. Seeds are integers 0 .. 2^63 − 1. A value "
            "outside its range is one line naming the file, the key and the value (exit 2), checked before anything runs; "
            "`tests/test_bounds_fuzz.py` feeds every numeric key NaN, ±inf, ±1e308 and ±2^64 / ±10^400, generated from "
            "these schemas. A new key declares its range where it is defined: `_f(..., bounds=(lo, hi, hint))` in "
            "`tiltsil/config.py`, a `tiltsil.bounds.Bound` in the field tables of `missions/schema.py`.")


def doc_path() -> Path:
    return Path(__file__).resolve().parents[2] / "docs" / "configuration.md"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    text = render()
    if "--write" in argv:
        doc_path().write_text(text, encoding="utf-8")
        print(f"wrote {doc_path()}")
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
