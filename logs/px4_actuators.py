"""PX4's own description of a flight's actuators, read from the ULog's parameters.

PX4 states which physical output drives what (PX4 v1.13+, *src/lib/mixer_module*):

* **output functions**: ``<GROUP>_FUNC<n>`` = the function of output n of an output driver
  (``PWM_MAIN``, ``PWM_AUX``, ``HIL_ACT``, ``SIM_GZ_EC`` / ``SIM_GZ_SV``, ``UAVCAN_EC`` /
  ``UAVCAN_SV``, ...): 101..112 = Motor1..12, 201..208 = Servo1..8, others
  (:data:`FUNCTIONS`);
* **control allocation**: ``CA_AIRFRAME`` (the effectiveness model: multirotor, fixed wing,
  standard / tiltrotor / tailsitter VTOL, multirotor with tilt, ...), ``CA_ROTOR_COUNT`` and
  each rotor's axis ``CA_ROTORn_AX/AY/AZ`` (default 0, 0, -1: up), the control surfaces
  ``CA_SV_CS_COUNT`` / ``CA_SV_CSn_TYPE`` and tilt servos ``CA_SV_TL_COUNT``,
  ``CA_ROTORn_TILT`` (the tilt servo, 1-based, that turns rotor n);
* **the allocator's outputs**: ``actuator_motors.control[i]`` = Motor(i+1)'s normalised thrust
  command in [0, 1] (NaN: stopped/disarmed), ``actuator_servos.control[i]`` = Servo(i+1) in
  [-1, 1]; in allocation order: rotors; then (VTOL, fixed wing) control surfaces; then tilts.

Older PX4 (mixer files, before v1.13) logs none of that: the mixer file is not in the log. What
the log does say is used, and only that: ``MAV_TYPE`` 2/13/14/15 (quad/hexa/octo/tri) means PX4's
multicopter mixer convention (motors 1..n on the first output group, MAIN); for VTOLs
``VT_MOT_ID`` lists the MAIN channels of the multicopter motors. Everything else (a fixed wing's
throttle channel, a VTOL's pusher) is **unknown** and reported so, never guessed.

:func:`actuator_mapping` is a pure function of (parameters, topics in the log); the result's
``unknown`` says what could not be told and why.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass, field

#: PX4 v1.15 output functions (src/lib/mixer_module/output_functions.yaml)
FUNCTIONS = {0: "Disabled", 1: "Constant_Min", 2: "Constant_Max", 400: "Landing_Gear", 401: "Parachute", 402: "RC_Roll", 403: "RC_Pitch",
             404: "RC_Throttle", 405: "RC_Yaw", 406: "RC_Flaps", 420: "Gimbal_Roll", 421: "Gimbal_Pitch", 422: "Gimbal_Yaw", 430: "Gripper",
             440: "Landing_Gear_Wheel", 2000: "Camera_Trigger", 2032: "Camera_Capture", 2064: "PPS_Input", 2070: "RPM_Input"}
FUNCTIONS.update({100 + i: f"Motor{i}" for i in range(1, 13)})
FUNCTIONS.update({200 + i: f"Servo{i}" for i in range(1, 9)})
FUNCTIONS.update({300 + i: f"Offboard_Actuator_Set{i}" for i in range(1, 7)})
FUNCTIONS.update({406 + i: f"RC_AUX{i}" for i in range(1, 7)})
#: output groups whose ``<GROUP>_FUNC<n>`` parameters are output functions
OUTPUT_GROUPS = ("PWM_MAIN", "PWM_AUX", "PWM_EXTRA", "HIL_ACT", "SIM_GZ_EC", "SIM_GZ_SV", "SIM_GZ_WH", "UAVCAN_EC", "UAVCAN_SV", "PCA9685",
                 "TAP_ESC", "DSHOT", "VOXL2_IO", "MODAL_IO", "ZENOH")
_FUNC = re.compile(r"^([A-Z0-9_]+?)_FUNC(\d+)$")
#: CA_AIRFRAME (src/modules/control_allocator/module.yaml)
CA_AIRFRAMES = {0: "multirotor", 1: "fixed_wing", 2: "vtol_standard", 3: "vtol_tiltrotor", 4: "vtol_tailsitter", 5: "rover_ackermann",
                6: "rover_differential", 7: "motors_6dof", 8: "multirotor_with_tilt", 9: "custom", 10: "helicopter_tail_esc",
                11: "helicopter_tail_servo", 12: "helicopter_coaxial"}
#: CA_SV_CSn_TYPE
SURFACE_TYPES = {0: "none", 1: "left_aileron", 2: "right_aileron", 3: "elevator", 4: "rudder", 5: "left_elevon", 6: "right_elevon",
                 7: "left_v_tail", 8: "right_v_tail", 9: "left_flap", 10: "right_flap", 11: "airbrake", 12: "custom", 13: "left_a_tail",
                 14: "right_a_tail", 15: "single_channel_aileron", 16: "steering_wheel", 17: "left_spoiler", 18: "right_spoiler"}
#: MAV_TYPE (MAVLink) -> vehicle kind; multicopter motor counts of PX4's mixer convention
MAV_TYPES = {1: "fixed_wing", 2: "multirotor", 3: "coaxial", 4: "helicopter", 13: "multirotor", 14: "multirotor", 15: "multirotor",
             19: "vtol_tailsitter", 20: "vtol_tailsitter", 21: "vtol_tiltrotor", 22: "vtol_standard", 23: "vtol_tailsitter"}
MIXER_MOTORS = {2: 4, 13: 6, 14: 8, 15: 3}
#: VT_TYPE (mixer-era VTOL type)
VT_TYPES = {0: "vtol_tailsitter", 1: "vtol_tiltrotor", 2: "vtol_standard"}


def function_name(f: int) -> str:
    return FUNCTIONS.get(int(f), f"function {int(f)}")


@dataclass
class Motor:
    """Motor ``number`` (PX4's Motor<number>; ``actuator_motors.control[number-1]``)."""

    number: int
    role: str  # "hover" (lift, multicopter flight), "forward" (pusher/puller), "hover+forward" (tiltrotor/tailsitter), "unknown"
    outputs: list = field(default_factory=list)  # ["PWM_MAIN5", ...] outputs whose function is this motor
    axis: list | None = None  # CA_ROTORn_AX/AY/AZ (body FRD), when control allocation is in use
    tilt_servo: int | None = None  # CA_ROTORn_TILT: the tilt servo (1-based) that turns it


@dataclass
class Servo:
    """Servo ``number`` (PX4's Servo<number>; ``actuator_servos.control[number-1]``)."""

    number: int
    role: str  # "tilt<k>" / a control surface type / "unknown"
    outputs: list = field(default_factory=list)


@dataclass
class ActuatorMapping:
    vehicle: str  # CA_AIRFRAMES / MAV_TYPES value, or "unknown"
    source: str  # where the mapping comes from (parameters named)
    airframe_id: int | None  # SYS_AUTOSTART
    mav_type: int | None
    ca_airframe: int | None
    motors: list = field(default_factory=list)  # [Motor]
    servos: list = field(default_factory=list)  # [Servo]
    outputs: dict = field(default_factory=dict)  # "PWM_MAIN1" -> function name (every output with a function)
    motor_topic: str | None = None  # "actuator_motors" or "actuator_outputs[<instance>]" (mixer era)
    servo_topic: str | None = None
    #: mixer era: motor number -> 0-based channel of ``actuator_outputs`` instance 0 (MAIN)
    mixer_channels: dict = field(default_factory=dict)
    unknown: list = field(default_factory=list)  # what could not be told, and why

    @property
    def hover_motors(self) -> list[int]:
        """Motor numbers that lift in multicopter flight (hover, or hover+forward)."""
        return [m.number for m in self.motors if m.role.startswith("hover")]

    @property
    def tilt_servos(self) -> list[int]:
        """Servo numbers of the tilt servos, in tilt order (tilt1, tilt2, ...)."""
        tl = [(int(s.role[4:]), s.number) for s in self.servos if s.role.startswith("tilt")]
        return [n for _, n in sorted(tl)]

    def as_dict(self) -> dict:
        d = asdict(self)
        d["hover_motors"] = self.hover_motors
        d["tilt_servos"] = self.tilt_servos
        d["mixer_channels"] = {str(k): v for k, v in self.mixer_channels.items()}
        return d


def _int(params: dict, key: str) -> int | None:
    v = params.get(key)
    if v is None:
        return None
    try:
        return int(v)
    except (TypeError, ValueError):
        return None


def output_functions(params: dict) -> dict[str, int]:
    """{"PWM_MAIN1": 101, ...}: every output of a known output group whose function is set."""
    out = {}
    for k, v in params.items():
        m = _FUNC.match(k)
        if m is None or not (m.group(1) in OUTPUT_GROUPS or m.group(1).startswith("SIM_")):
            continue
        try:
            f = int(v)
        except (TypeError, ValueError):
            continue
        if f != 0:
            out[f"{m.group(1)}{int(m.group(2))}"] = f
    return dict(sorted(out.items(), key=lambda kv: (kv[0].rstrip("0123456789"), int(re.sub(r"^\D*?(\d+)$", r"\1", kv[0]) or 0))))


def actuator_mapping(params: dict, topics: set | frozenset = frozenset()) -> ActuatorMapping:
    """PX4's actuator mapping of a flight from its parameters and the topics its log holds."""
    ca = _int(params, "CA_AIRFRAME")
    mav = _int(params, "MAV_TYPE")
    funcs = output_functions(params)
    mp = ActuatorMapping(vehicle="unknown", source="", airframe_id=_int(params, "SYS_AUTOSTART"), mav_type=mav, ca_airframe=ca,
                         outputs={k: function_name(f) for k, f in funcs.items()})
    if funcs or "actuator_motors" in topics or "actuator_servos" in topics:
        _from_control_allocation(mp, params, funcs, topics)
    else:
        _from_mixer_era(mp, params, topics)
    return mp


def _from_control_allocation(mp: ActuatorMapping, params: dict, funcs: dict, topics) -> None:
    ca = mp.ca_airframe
    mp.vehicle = CA_AIRFRAMES.get(ca, "unknown") if ca is not None else MAV_TYPES.get(mp.mav_type, "unknown")
    src = ["output functions (" + ", ".join(sorted({k.rstrip("0123456789") + "_FUNCn" for k in funcs})) + ")"] if funcs else []
    src.append(f"CA_AIRFRAME {ca}" if ca is not None else "no CA_AIRFRAME")
    n_ca = _int(params, "CA_ROTOR_COUNT")
    motor_outputs: dict[int, list] = {}
    servo_outputs: dict[int, list] = {}
    for out, f in funcs.items():
        if 101 <= f <= 112:
            motor_outputs.setdefault(f - 100, []).append(out)
        elif 201 <= f <= 208:
            servo_outputs.setdefault(f - 200, []).append(out)
    n_motor = max([n_ca or 0, *motor_outputs])
    if n_ca is not None and motor_outputs and max(motor_outputs) > n_ca:
        mp.unknown.append(f"outputs assign Motor{max(motor_outputs)} but CA_ROTOR_COUNT is {n_ca} (motors above it get no allocation)")
    if n_ca is None and n_motor:
        src.append("motor count from the output functions (no CA_ROTOR_COUNT in the log)")
    vehicle = mp.vehicle
    for i in range(1, n_motor + 1):
        axis = [float(params.get(f"CA_ROTOR{i - 1}_A{c}", d)) for c, d in (("X", 0.0), ("Y", 0.0), ("Z", -1.0))]
        tilt = _int(params, f"CA_ROTOR{i - 1}_TILT") or None
        if vehicle in ("multirotor", "multirotor_with_tilt", "motors_6dof", "helicopter_tail_esc", "helicopter_tail_servo", "helicopter_coaxial"):
            role = "hover"
        elif vehicle == "vtol_standard":
            role = "hover" if abs(axis[2]) >= 0.5 else "forward"
        elif vehicle in ("vtol_tiltrotor", "vtol_tailsitter"):
            role = "hover+forward"
        elif vehicle in ("fixed_wing", "rover_ackermann", "rover_differential"):
            role = "forward"
        else:
            role = "unknown"
        mp.motors.append(Motor(i, role, motor_outputs.get(i, []), axis if ca is not None else None, tilt))
    if mp.motors and any(m.role == "unknown" for m in mp.motors):
        mp.unknown.append(f"motor roles: CA_AIRFRAME {ca} ({vehicle}) does not say which motors lift")
    n_cs = _int(params, "CA_SV_CS_COUNT") or 0
    n_tl = _int(params, "CA_SV_TL_COUNT") or 0
    roles: list[str] = []
    if vehicle in ("fixed_wing", "vtol_standard", "vtol_tiltrotor", "vtol_tailsitter"):
        roles += [SURFACE_TYPES.get(_int(params, f"CA_SV_CS{k}_TYPE") or 0, "unknown") for k in range(n_cs)]
    if vehicle in ("vtol_tiltrotor", "multirotor_with_tilt"):
        roles += [f"tilt{k + 1}" for k in range(n_tl)]
    if vehicle in ("helicopter_tail_servo",):
        roles += ["swash/tail"] * 4
    n_servo = max([len(roles), *servo_outputs])
    for j in range(1, n_servo + 1):
        mp.servos.append(Servo(j, roles[j - 1] if j <= len(roles) else "unknown", servo_outputs.get(j, [])))
    if any(s.role == "unknown" for s in mp.servos):
        mp.unknown.append("servo roles: outputs assign servos beyond the allocation's control surfaces and tilts")
    mp.motor_topic = "actuator_motors" if "actuator_motors" in topics else None
    mp.servo_topic = "actuator_servos" if "actuator_servos" in topics else None
    if mp.motors and mp.motor_topic is None:
        mp.unknown.append("motor commands: the log has no actuator_motors topic")
    mp.source = "; ".join(src)


def _from_mixer_era(mp: ActuatorMapping, params: dict, topics) -> None:
    mav = mp.mav_type
    vt = _int(params, "VT_TYPE")
    vehicle = MAV_TYPES.get(mav, "unknown")
    if vehicle.startswith("vtol") and vt in VT_TYPES:
        vehicle = VT_TYPES[vt]  # (VT_TYPE is what PX4's VTOL code acts on)
    mp.vehicle = vehicle
    mp.motor_topic = "actuator_outputs[0]" if "actuator_outputs" in topics else None
    if vehicle == "multirotor" and mav in MIXER_MOTORS:
        n = MIXER_MOTORS[mav]
        mp.source = f"mixer era (no output functions): MAV_TYPE {mav} -> PX4's multicopter mixer, motors 1..{n} on MAIN 1..{n}"
        for i in range(1, n + 1):
            mp.motors.append(Motor(i, "hover", [f"MAIN{i}"]))
            mp.mixer_channels[i] = i - 1
    elif vehicle.startswith("vtol") and _int(params, "VT_MOT_ID"):
        digits = [int(c) for c in str(_int(params, "VT_MOT_ID")) if c.isdigit() and c != "0"]
        role = "hover" if vehicle == "vtol_standard" else "hover+forward"
        mp.source = f"mixer era (no output functions): VT_MOT_ID {_int(params, 'VT_MOT_ID')} -> the multicopter motors on MAIN " + ", ".join(map(str, digits))
        for i, ch in enumerate(digits, start=1):
            mp.motors.append(Motor(i, role, [f"MAIN{ch}"]))
            mp.mixer_channels[i] = ch - 1
        if vehicle == "vtol_standard":
            mp.unknown.append("the forward (pusher) motor and the control surfaces: set by the mixer file, which the log does not hold")
    else:
        mp.source = f"mixer era (no output functions), MAV_TYPE {mav}"
        mp.unknown.append(f"motors: MAV_TYPE {mav} ({vehicle}): the mixer file assigns them and the log does not hold it")
    if mp.motors and mp.motor_topic is None:
        mp.unknown.append("motor commands: the log has no actuator_outputs topic")
    mp.unknown.append("servos: mixer-era logs do not say which outputs are servos")
