"""Actuator outputs read back from MAVLink (SERVO_OUTPUT_RAW through the airframe's output
functions, or ``tiltsil autopilot``'s ACTUATOR_OUTPUT_STATUS) as rotor thrust [N] and tilt [rad].
"""

from __future__ import annotations


import numpy as np




class ActuatorMap:
    """Actuator telemetry -> per-rotor thrust ratio F_i/F_max, tilt [rad] and speed [rad/s].

    SERVO_OUTPUT_RAW (PX4): output n's function as the autopilot's parameters say
    (:func:`read_output_functions`: ``PWM_MAIN_FUNCn`` / ``HIL_ACT_FUNCn`` / ...), or the
    generated airframe's (:func:`bridge.airframe.output_functions`) when not read: Motor k (101..) -> u = (pwm - 1000) / 1000 in [0, 1],
    thrust F_max u^2, speed u omega_max; Servo k (201..) -> u = (pwm - 1500) / 500 in [-1, 1],
    tilt u alpha_max (:mod:`vehicle_model.actuator_map`). ACTUATOR_OUTPUT_STATUS (tiltsil
    autopilot): thrust [N] in actuator[0:4], tilt [rad] in actuator[4:8]."""

    def __init__(self, cfg, functions: dict[int, int] | None = None):
        """``functions``: output number (1..) -> PX4 output function (101 Motor1, 201 Servo1, ...)
        as read from the autopilot (:func:`read_output_functions`); None: the generated
        airframe's (Motor1..4 on 1-4, Servo1..4 on 5-8)."""
        from tiltsil.bridge.airframe import MOTOR_FUNCTION, SERVO_FUNCTION, output_functions
        from tiltsil.vehicle_model.actuator_map import tilt_max_rad

        self.cfg = cfg
        self.fmax = cfg.max_thrust_n
        self.wmax = cfg.rotor.max_speed_rad_s
        self.tmax = tilt_max_rad(cfg)
        if functions is None:
            functions = {int(k.removeprefix("PWM_MAIN_FUNC")): v for k, v in output_functions("PWM_MAIN_FUNC").items()}
        self.functions = dict(sorted(functions.items()))
        self.outputs = []  # (output index 0.., "motor"|"servo", rotor index)
        for out_n, fn in self.functions.items():
            n = int(out_n) - 1
            if MOTOR_FUNCTION <= fn < MOTOR_FUNCTION + 4:
                self.outputs.append((n, "motor", fn - MOTOR_FUNCTION))
            elif SERVO_FUNCTION <= fn < SERVO_FUNCTION + 4:
                self.outputs.append((n, "servo", fn - SERVO_FUNCTION))

    def pick(self, msgs: dict, tiltsil_layout: bool):
        """(name, fields) of the message to read: SERVO_OUTPUT_RAW when the autopilot streams it,
        else ACTUATOR_OUTPUT_STATUS only in tiltsil autopilot's layout (PX4's carries PWM values)."""
        if "SERVO_OUTPUT_RAW" in msgs:
            return "SERVO_OUTPUT_RAW", msgs["SERVO_OUTPUT_RAW"]
        if tiltsil_layout and "ACTUATOR_OUTPUT_STATUS" in msgs:
            return "ACTUATOR_OUTPUT_STATUS", msgs["ACTUATOR_OUTPUT_STATUS"]
        return None

    def decode(self, name: str, f: dict):
        """(thrust_ratio (4,), tilt_rad (4,), speed (4,)) or None."""
        thr = np.full(4, np.nan)
        tilt = np.full(4, np.nan)
        if name == "SERVO_OUTPUT_RAW":
            for n, kind, k in self.outputs:
                pwm = f.get(f"servo{n + 1}_raw")
                if pwm is None:
                    continue
                if kind == "motor":
                    u = min(1.0, max(0.0, (float(pwm) - 1000.0) / 1000.0))
                    thr[k] = u * u
                else:
                    u = min(1.0, max(-1.0, (float(pwm) - 1500.0) / 500.0))
                    tilt[k] = u * self.tmax
        elif name == "ACTUATOR_OUTPUT_STATUS":
            a = f.get("actuator") or []
            if len(a) < 8:
                return None
            thr[:] = np.asarray(a[0:4], float) / self.fmax
            tilt[:] = np.asarray(a[4:8], float)
        else:
            return None
        return thr, tilt, np.sqrt(np.clip(thr, 0.0, None)) * self.wmax


#: where PX4 v1.15 keeps output n's function: the SITL board's pwm_out_sim and FMU/IO boards
#: (PWM_MAIN_FUNCn), pwm_out_sim on a NuttX board in HITL (HIL_ACT_FUNCn), Gazebo (SIM_GZ_EC_FUNCn),
#: FMU outputs behind an IO board (PWM_AUX_FUNCn)
FUNCTION_PREFIXES = ("PWM_MAIN_FUNC", "HIL_ACT_FUNC", "SIM_GZ_EC_FUNC", "PWM_AUX_FUNC")
MAX_OUTPUTS = 8  # SERVO_OUTPUT_RAW port 0


async def read_output_functions(link, n_outputs: int = MAX_OUTPUTS) -> tuple[str, dict[int, int]] | None:
    """(parameter prefix, {output n: function}) read from the autopilot's parameters
    (``link.param_int``: MAVSDK's Param plugin, PARAM_REQUEST_READ), or None when it has none of
    :data:`FUNCTION_PREFIXES`. With ``SYS_HITL`` > 0 ``HIL_ACT_FUNC`` is asked first (a NuttX
    board in HITL drives its HIL outputs by it; the POSIX board has only ``PWM_MAIN_FUNC``)."""
    order = list(FUNCTION_PREFIXES)
    hitl = await link.param_int("SYS_HITL")
    if hitl is not None and hitl > 0:
        order.remove("HIL_ACT_FUNC")
        order.insert(0, "HIL_ACT_FUNC")
    for prefix in order:
        first = await link.param_int(f"{prefix}1")
        if first is None:
            continue
        funcs = {1: first}
        for n in range(2, n_outputs + 1):
            v = await link.param_int(f"{prefix}{n}")
            if v is None:
                break
            funcs[n] = v
        return prefix, funcs
    return None
