"""Actuator outputs read back from MAVLink (SERVO_OUTPUT_RAW through the airframe's output
functions, or ``tiltsil autopilot``'s ACTUATOR_OUTPUT_STATUS) as rotor thrust [N] and tilt [rad].
"""

from __future__ import annotations


import numpy as np




class ActuatorMap:
    """Actuator telemetry -> per-rotor thrust ratio F_i/F_max, tilt [rad] and speed [rad/s].

    SERVO_OUTPUT_RAW (PX4): output n's function from the airframe (``PWM_MAIN_FUNCn``,
    :func:`bridge.airframe.output_functions`): Motor k (101..) -> u = (pwm - 1000) / 1000 in [0, 1],
    thrust F_max u^2, speed u omega_max; Servo k (201..) -> u = (pwm - 1500) / 500 in [-1, 1],
    tilt u alpha_max (:mod:`vehicle_model.actuator_map`). ACTUATOR_OUTPUT_STATUS (tiltsil
    autopilot): thrust [N] in actuator[0:4], tilt [rad] in actuator[4:8]."""

    def __init__(self, cfg):
        from tiltsil.bridge.airframe import MOTOR_FUNCTION, SERVO_FUNCTION, output_functions
        from tiltsil.vehicle_model.actuator_map import tilt_max_rad

        self.cfg = cfg
        self.fmax = cfg.max_thrust_n
        self.wmax = cfg.rotor.max_speed_rad_s
        self.tmax = tilt_max_rad(cfg)
        self.outputs = []  # (output index 0.., "motor"|"servo", rotor index)
        for name, fn in output_functions("PWM_MAIN_FUNC").items():
            n = int(name.removeprefix("PWM_MAIN_FUNC")) - 1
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
