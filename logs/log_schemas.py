"""The JSON Schemas of tiltsil's own MCAP channels: every field declared, with its type and unit.

Every custom schema is an object with ``additionalProperties: false`` and a ``description``
on each field that names its unit (or says it has none). Numbers are :data:`NUMBER`: a JSON
number, or for a non-finite value one of ``"nan"``, ``"inf"``, ``"-inf"`` (JSON has none).

Records that mirror a dataclass (the mission's steps, wind, rates and verdict rule; the flight
summary) get their schema from the dataclass's own fields (:func:`dataclass_schema`), so a field
added to the dataclass is declared in the log the day it is added. Units come from the field
name's suffix (``_s`` s, ``_m`` m, ``_m_s`` m/s, ``_deg`` deg, ``_hz`` Hz, ...; :func:`unit`).
"""

from __future__ import annotations

import dataclasses
import typing

#: a number in a tiltsil channel: finite JSON number, or "nan" / "inf" / "-inf"
NUMBER = {"anyOf": [{"type": "number"}, {"enum": ["nan", "inf", "-inf"]}]}
_INT = {"type": "integer"}
_STR = {"type": "string"}
_BOOL = {"type": "boolean"}
#: Foxglove's ``time``: the log time of the message (UTC epoch + sim time)
TIME = {
    "type": "object",
    "title": "time",
    "description": "log time: UTC seconds and nanoseconds (epoch + sim time)",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
    "required": ["sec", "nsec"],
    "additionalProperties": False,
}

#: field-name suffix -> unit (longest suffix first)
_UNITS = (("_m_s2", "m/s^2"), ("_rad_s", "rad/s"), ("_m_s", "m/s"), ("_deg_e7", "deg x 1e7"), ("_deg", "deg"), ("_rad", "rad"),
          ("_us", "us"), ("_ms", "ms"), ("_hz", "Hz"), ("_hpa", "hPa"), ("_gauss", "gauss"), ("_nm", "N m"), ("_n", "N"), ("_kg", "kg"),
          ("_m", "m"), ("_s", "s"), ("_c", "degC"))


def unit(name: str) -> str:
    """The unit a field name states by its suffix ("" when it states none)."""
    n = name.lower()
    for suf, u in _UNITS:
        if n.endswith(suf):
            return u
    return ""


def field(schema: dict, description: str) -> dict:
    return {**schema, "description": description}


def num(description: str) -> dict:
    return field(NUMBER, description)


def nums(description: str, n: int | None = None) -> dict:
    s = {"type": "array", "items": NUMBER, "description": description}
    if n is not None:
        s["minItems"] = s["maxItems"] = n
    return s


def vec3(description: str) -> dict:
    return {"type": "object", "description": description, "properties": {k: NUMBER for k in "xyz"}, "required": ["x", "y", "z"],
            "additionalProperties": False}


def obj(title: str, description: str, required: tuple = (), *, timestamp: bool = True, **props) -> dict:
    """A channel's schema: an object with exactly ``props`` (+ ``timestamp``)."""
    p = {"timestamp": TIME, **props} if timestamp else dict(props)
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": p,
        "required": (["timestamp"] if timestamp else []) + list(required),
        "additionalProperties": False,
    }


def _described(s: dict, name: str) -> dict:
    u = unit(name)
    return {**s, "description": f"{name} [{u}]" if u else name}


def type_schema(tp) -> dict:
    """JSON Schema of a Python type annotation (numbers as :data:`NUMBER`)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is type(None):
        return {"type": "null"}
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        return {"anyOf": [type_schema(a) for a in args]}
    if tp is bool:
        return dict(_BOOL)
    if tp is int:
        return dict(_INT)
    if tp is float:
        return dict(NUMBER)
    if tp is str:
        return dict(_STR)
    if origin in (tuple, list) or tp in (tuple, list):
        items = [a for a in args if a is not Ellipsis]
        if items and all(a == items[0] for a in items):
            return {"type": "array", "items": type_schema(items[0])}
        return {"type": "array"}
    if origin is dict or tp is dict:
        return {"type": "object"}
    if dataclasses.is_dataclass(tp):
        return dataclass_schema(tp)
    return {}


def dataclass_schema(cls, title: str | None = None, description: str | None = None, extra: dict | None = None,
                     required: tuple | None = None) -> dict:
    """The JSON Schema of a dataclass's ``__dict__``: every field, typed from its annotation,
    with its unit; ``extra`` adds properties the message carries beside the fields."""
    cls = cls if isinstance(cls, type) else type(cls)
    try:
        hints = typing.get_type_hints(cls)
    except Exception:  # noqa: BLE001 - an annotation that does not resolve: declared without a type
        hints = {}
    props = {}
    for f in dataclasses.fields(cls):
        props[f.name] = _described(type_schema(hints.get(f.name, typing.Any)), f.name)
    props.update(extra or {})
    s = {"type": "object", "title": title or cls.__name__, "properties": props, "additionalProperties": False,
         "required": list(required) if required is not None else [f.name for f in dataclasses.fields(cls)]}
    if description:
        s["description"] = description
    return s


NUMBER_OR_NULL = {"anyOf": [*NUMBER["anyOf"], {"type": "null"}]}


def _nullable_numbers(s: dict) -> dict:
    """``s`` with every :data:`NUMBER` also allowing ``null`` (records whose ``to_dict`` writes NaN as null)."""
    if s.get("anyOf") == NUMBER["anyOf"]:
        return {**s, "anyOf": NUMBER_OR_NULL["anyOf"]}
    out = dict(s)
    if "properties" in s:
        out["properties"] = {k: _nullable_numbers(v) for k, v in s["properties"].items()}
    if isinstance(s.get("items"), dict):
        out["items"] = _nullable_numbers(s["items"])
    if "anyOf" in s:
        out["anyOf"] = [_nullable_numbers(x) for x in s["anyOf"]]
    return out


_PREFLIGHT_CHECK = {
    "type": "object", "additionalProperties": False, "description": "the envelope check of one step",
    "properties": {"step_index": field(_INT, "index of the step in the mission"), "kind": field(_STR, "step kind"),
                   "phi_deg": num("roll asked for [deg]"), "theta_deg": num("pitch asked for [deg]"),
                   "chi": num("required thrust-to-weight chi(phi, theta) [-]"), "chi_wind": num("chi with the design wind [-]"),
                   "limit": num("F_max/(m g) [-]"), "margin": num("limit - chi [-]"), "margin_wind": num("limit - chi_wind [-]"),
                   "d_max_n": num("disturbance bound of the design wind [N]"), "wind_max_m_s": num("largest wind speed held [m/s]"),
                   "feasible": field(_BOOL, "margin >= 0"), "feasible_in_wind": field(_BOOL, "margin_wind >= 0")},
}
_PREFLIGHT_CHECK = _nullable_numbers(_PREFLIGHT_CHECK)

#: tiltsil's own channels with a fixed layout: topic -> JSON Schema
STATIC = {
    "/attitude": obj(
        "tiltsil.Attitude",
        "Attitude: ZYX Euler angles of body FRD in world NED, the angle of the body z axis from the vertical, the rotation angle "
        "to the reference (setpoint) attitude, and the reference's Euler angles; all in degrees",
        ("roll_deg", "pitch_deg", "yaw_deg", "tilt_from_vertical_deg", "attitude_error_deg"),
        roll_deg=num("roll [deg]"), pitch_deg=num("pitch [deg]"), yaw_deg=num("yaw [deg]"),
        tilt_from_vertical_deg=num("angle of body z from the world's vertical [deg]"),
        attitude_error_deg=num("rotation angle from the attitude to the setpoint attitude [deg]; nan: no setpoint"),
        roll_ref_deg=num("setpoint roll [deg]"), pitch_ref_deg=num("setpoint pitch [deg]"), yaw_ref_deg=num("setpoint yaw [deg]"),
    ),
    "/velocity": obj("tiltsil.Velocity", "Velocity of the centre of gravity, world NED", ("ned",), ned=vec3("velocity NED [m/s]")),
    "/rotors": obj(
        "tiltsil.Rotors",
        "Per rotor (1..n): thrust, thrust ratios through the vehicle's thrust model, speeds, tilts, saturation, demand ratio",
        (), thrust_n=nums("thrust F_i [N]"), thrust_ratio=nums("F_i / F_max, the vehicle's thrust model [-]"),
        thrust_cmd_ratio=nums("commanded F_i / F_max [-]"), speed_rad_s=nums("rotor speed [rad/s]"),
        speed_cmd_rad_s=nums("commanded rotor speed [rad/s]"), tilt_deg=nums("tilt alpha_i [deg]"), tilt_cmd_deg=nums("commanded tilt [deg]"),
        saturated=nums("1: commanded thrust at or above the saturation level, else 0 [-]"),
        demand_ratio=num("T*(w)/F_max: least achievable largest thrust over F_max; > 1 infeasible [-]"),
    ),
    "/actuators": obj(
        "tiltsil.ActuatorCommands",
        "The actuator commands of every control tick since the previous message: tick k at sim time t0_us + k dt_us; "
        "motor speed commands and tilt commands, 4 per tick (the simulator's command() inputs)",
        ("t0_us", "dt_us", "motor_speed_rad_s", "tilt_rad"), t0_us=field(_INT, "sim time of the first tick [us]"),
        dt_us=field(_INT, "control period [us]"), motor_speed_rad_s={"type": "array", "items": nums(""), "description": "per tick [rad/s]"},
        tilt_rad={"type": "array", "items": nums(""), "description": "per tick [rad]"},
    ),
    "/wrench": obj("tiltsil.Wrench", "Wrenches [Fx, Fy, Fz, Mx, My, Mz] and the disturbance", (),
                   requested_frd=nums("requested body wrench FRD [N, N m]", 6), achieved_frd=nums("achieved body wrench FRD [N, N m]", 6),
                   force_disturbance_ned=nums("force disturbance NED [N]", 3), moment_disturbance_frd=nums("moment disturbance FRD [N m]", 3)),
    "/envelope": obj("tiltsil.EnvelopeMargin", "Envelope margin F_max/(m g) - chi(roll, pitch) at the flown attitude; -inf: not holdable",
                     ("margin",), roll_deg=num("roll [deg]"), pitch_deg=num("pitch [deg]"), chi=num("required thrust-to-weight [-]"),
                     limit=num("F_max/(m g) [-]"), margin=num("limit - chi [-]")),
    "/telemetry": obj("tiltsil.TelemetryRow", "One control-rate row of the flight record at the record rate; columns (first message and "
                      "/mission telemetry_fields) name the entries of row (units as in FlightData: t s, positions m, angles rad, tilts deg)",
                      ("row",), sim_time_us=field(_INT, "sim time [us]"), columns={"type": "array", "items": _STR, "description": "column names"},
                      row=nums("the row's values")),
    "/sensors/imu": obj("tiltsil.Imu", "IMU sample", (), accel_m_s2=nums("specific force FRD [m/s^2]", 3), gyro_rad_s=nums("angular rate FRD [rad/s]", 3)),
    "/sensors/mag": obj("tiltsil.Mag", "Magnetometer sample", (), mag_gauss=nums("magnetic field FRD [gauss]", 3)),
    "/sensors/baro": obj("tiltsil.Baro", "Barometer sample", (), abs_pressure_hpa=num("absolute pressure [hPa]"),
                         pressure_alt_m=num("pressure altitude [m]"), temperature_c=num("temperature [degC]")),
    "/preflight": obj("tiltsil.Preflight", "Pre-flight envelope check of the mission", (),
                      **_nullable_numbers({"properties": {
                          "vehicle": field(_STR, "vehicle name"), "limit": num("F_max/(m g) [-]"),
                          "wind_design_speed_m_s": num("design wind speed [m/s]"), "disturbance_bound_n": num("disturbance bound D [N]"),
                          "feasible": field(_BOOL, "every step inside the envelope"), "feasible_in_wind": field(_BOOL, "also with the design wind"),
                          "margin_min": num("least margin [-]"), "margin_wind_min": num("least margin in wind [-]"),
                          "checks": {"type": "array", "items": _PREFLIGHT_CHECK, "description": "one per step"}}})["properties"]),
    "/mission/events": obj("tiltsil.MissionEvent", "A mission step event", ("event",), time_us=field(_INT, "sim time [us]"),
                           step_index=field(_INT, "index of the step"), kind=field(_STR, "step kind"),
                           event=field(_STR, "start / done / timeout / ramp_start / ramp_done / mission_done / ..."),
                           detail=field(_STR, "free text")),
    "/mission/status": obj("tiltsil.MissionStatus", "How the log ended", ("status",),
                           status=field(_STR, "finished / interrupted / error / ..."), detail=field(_STR, "free text")),
}

#: ``/px4/actuators`` (``ulog2mcap`` only): a PX4 flight's actuators by PX4's own mapping
PX4_ACTUATORS = obj(
    "tiltsil.Px4Actuators",
    "A PX4 flight's actuator commands by PX4's own mapping (output functions, control allocation): the normalised motor "
    "command of each motor and the command of each servo, as PX4 logged them",
    ("motor_command",), motor_command=nums("PX4's normalised motor command per motor, actuator_motors.control or the "
                                            "normalised PWM output (mixer era), in [0, 1]; 0: stopped [-]"),
    servo_command=nums("PX4's servo command per servo (actuator_servos.control) in [-1, 1] [-]"),
)


#: what a MAVLink flight's summary (``tiltsil mission run``) carries beside :class:`logs.flight_data.Summary`
RUN_SUMMARY_EXTRA = {
    "backend": field(_STR, "mavsdk / pymavlink"), "autopilot_version": {"description": "the autopilot's AUTOPILOT_VERSION, as read"},
    "via": {"description": "how the full pose was sent"}, "full_pose": field(_BOOL, "the autopilot takes full-pose setpoints"),
    "full_pose_source": {"description": "how full_pose was found out"}, "status": field(_STR, "how the run ended"),
    "saturation_events": field(_INT, "saturation events seen"), "telemetry_samples": field(_INT, "telemetry rows"),
    "statustexts": {"type": "array", "items": _STR, "description": "the autopilot's last STATUSTEXTs"},
    "mcap": {"anyOf": [_STR, {"type": "null"}], "description": "path of the log"},
    "helpers": {"description": "helper processes' status"},
    "output_functions": {"description": "the autopilot's output functions as read back from its parameters, and where they came from"},
    "autopilot_setpoints": {"type": "array", "items": _STR,
                            "description": "the autopilot's own setpoint messages recorded beside the vehicle (ATTITUDE_TARGET, POSITION_TARGET_LOCAL_NED)"},
    "plots": {"type": "array", "items": _STR, "description": "paths of the PNG plots written"},
}


def summary_schema(summary_cls) -> dict:
    """``/summary``: the fields of the Summary dataclass (``logs.flight_data.Summary``) plus the
    MAVLink run's extra keys (:data:`RUN_SUMMARY_EXTRA`); NaN figures may be null."""
    s = dataclass_schema(summary_cls, "tiltsil.Summary", "The flight's summary figures and verdict", required=("mission", "verdict"))
    s = _nullable_numbers(s)
    s["properties"] = {"timestamp": TIME, **s["properties"], **RUN_SUMMARY_EXTRA}
    s["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return s


def mission_schema(mission=None) -> dict:
    """``/mission``: the mission flown. Given the mission object, its wind, rates, verdict rule
    and every step kind it holds are declared field by field from their dataclasses."""
    def dc(x, what):
        return dataclass_schema(x, description=what) if x is not None and dataclasses.is_dataclass(x) else {"type": "object", "description": what}

    steps: dict = {"type": "array", "description": "the steps, in order"}
    if mission is not None:
        kinds = {}
        for st in getattr(mission, "steps", ()):
            if dataclasses.is_dataclass(st):
                kinds.setdefault(type(st), dataclass_schema(st))
        if kinds:
            steps["items"] = {"anyOf": list(kinds.values())}
    w = getattr(mission, "wind", None)
    r = getattr(mission, "rates", None)
    v = getattr(mission, "verdict", None)
    return obj("tiltsil.Mission", "The mission flown (parsed), its rates and the telemetry columns", ("name",),
               name=field(_STR, "mission name"), source=field(_STR, "mission file"), vehicle=field(_STR, "vehicle name"),
               vehicle_path=field(_STR, "vehicle file as the mission names it"), seed=field(_INT, "seed of the flight's random generators"),
               wind=dc(w, "wind"), rates=dc(r, "loop rates"), verdict_rule=dc(v, "the verdict's tolerances"), steps=steps,
               telemetry_fields={"type": "object", "additionalProperties": _INT, "description": "FlightData field -> columns in /telemetry row"},
               max_thrust_to_weight=num("F_max/(m g) of the vehicle [-]"), duration_limit_s=num("duration limit [s]"))


def custom_schemas(mission=None, summary_cls=None) -> dict:
    """Every tiltsil channel's schema: :data:`STATIC`, ``/mission`` and ``/summary``."""
    if summary_cls is None:
        from .flight_data import Summary as summary_cls
    from .estimate_channels import schemas as estimate_schemas  # the estimator's channels (ekf15)

    return {**STATIC, **estimate_schemas(obj), "/mission": mission_schema(mission), "/summary": summary_schema(summary_cls)}
