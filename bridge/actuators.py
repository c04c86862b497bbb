"""Decoding PX4's ``HIL_ACTUATOR_CONTROLS`` into simulator commands, rejecting bad data.

* armed = ``mode & 128`` (MAV_MODE_FLAG_SAFETY_ARMED; SITL sends 129/1, HITL a wider mask).
* ``controls[i]`` is output ``i + 1``; the airframe files put Motor1..4 on outputs 1-4 (values
  in [0, 1]) and Servo1..4 (the tilts of rotors 1-4) on outputs 5-8 ([-1, 1]); the mapping to
  rotor speed and tilt angle is :mod:`vehicle_model.actuator_map`.
* disarmed -> motors 0 and tilts 0 (PX4 sends zeros then anyway).
* a message with a NaN/inf in a driven channel, or a value outside its range by more than
  :data:`RANGE_TOLERANCE`, is rejected as a whole (:class:`BadControls`): the caller keeps the
  previous good command. Values within the tolerance are clipped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from tiltsil.config import VehicleConfig
from tiltsil.vehicle_model.actuator_map import (MOTOR_CHANNELS, SERVO_CHANNELS, motor_speed_from_control, tilt_from_control,
                                                 tilt_max_rad)

ARMED_FLAG = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
LOCKSTEP_FLAG = mavlink2.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP  # SITL only; HITL reuses 'flags'

RANGE_TOLERANCE = 1e-3


class BadControls(ValueError):
    def __init__(self, kind: str, detail: str):
        super().__init__(detail)
        self.kind = kind
        self.detail = detail


@dataclass(frozen=True)
class ActuatorCommand:
    motor_speed_rad_s: np.ndarray  # (4,)
    tilt_rad: np.ndarray  # (4,)
    armed: bool


def decode_controls(cfg: VehicleConfig, controls, mode: int) -> ActuatorCommand:
    """Command from a ``HIL_ACTUATOR_CONTROLS``' ``controls`` (16 floats) and ``mode``."""
    c = list(controls)
    if len(c) < 8:
        raise BadControls("bad_controls", f"{len(c)} controls, need 8")
    lo, hi = -RANGE_TOLERANCE, 1.0 + RANGE_TOLERANCE
    m0, m1, m2, m3, s0, s1, s2, s3 = c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]
    if (type(m0) is type(m1) is type(m2) is type(m3) is type(s0) is type(s1) is type(s2) is type(s3) is float
            and lo <= m0 <= hi and lo <= m1 <= hi and lo <= m2 <= hi and lo <= m3 <= hi
            and -hi <= s0 <= hi and -hi <= s1 <= hi and -hi <= s2 <= hi and -hi <= s3 <= hi):
        # the common case, all eight finite and in range (NaN fails every comparison): the
        # checks below would all pass; anything else takes them for the exact fault
        if not int(mode) & ARMED_FLAG:
            return ActuatorCommand(np.zeros(4), np.zeros(4), False)
        # motor_speed_from_control / tilt_from_control in Python floats: np.clip is
        # ``lo if x < lo else hi if x > hi else x`` (it keeps -0.0) and the product is the same
        # IEEE multiply, so the arrays are bit for bit theirs (tests/test_bridge_session.py)
        w = cfg.rotor.max_speed_rad_s
        a = tilt_max_rad(cfg)
        return ActuatorCommand(
            np.array([(0.0 if m0 < 0.0 else 1.0 if m0 > 1.0 else m0) * w, (0.0 if m1 < 0.0 else 1.0 if m1 > 1.0 else m1) * w,
                      (0.0 if m2 < 0.0 else 1.0 if m2 > 1.0 else m2) * w, (0.0 if m3 < 0.0 else 1.0 if m3 > 1.0 else m3) * w]),
            np.array([(-1.0 if s0 < -1.0 else 1.0 if s0 > 1.0 else s0) * a, (-1.0 if s1 < -1.0 else 1.0 if s1 > 1.0 else s1) * a,
                      (-1.0 if s2 < -1.0 else 1.0 if s2 > 1.0 else s2) * a, (-1.0 if s3 < -1.0 else 1.0 if s3 > 1.0 else s3) * a]),
            True)
    for i in MOTOR_CHANNELS + SERVO_CHANNELS:
        v = c[i]
        if not isinstance(v, (int, float)) or not math.isfinite(v):
            raise BadControls("nonfinite_controls", f"output {i + 1} = {v!r}")
    for i in MOTOR_CHANNELS:
        if not (-RANGE_TOLERANCE <= c[i] <= 1.0 + RANGE_TOLERANCE):
            raise BadControls("controls_out_of_range", f"motor output {i + 1} = {c[i]!r} outside [0, 1]")
    for i in SERVO_CHANNELS:
        if not (-1.0 - RANGE_TOLERANCE <= c[i] <= 1.0 + RANGE_TOLERANCE):
            raise BadControls("controls_out_of_range", f"servo output {i + 1} = {c[i]!r} outside [-1, 1]")
    armed = bool(int(mode) & ARMED_FLAG)
    if not armed:
        return ActuatorCommand(np.zeros(4), np.zeros(4), False)
    motors = motor_speed_from_control(cfg, np.array([c[i] for i in MOTOR_CHANNELS]))
    tilts = tilt_from_control(cfg, np.array([c[i] for i in SERVO_CHANNELS]))
    return ActuatorCommand(motors, tilts, True)


def idle_command() -> ActuatorCommand:
    return ActuatorCommand(np.zeros(4), np.zeros(4), False)
