"""Normalised actuator values <-> physical commands, as PX4's ``HIL_ACTUATOR_CONTROLS`` carries them.

Channel layout of the tilt-rotor airframe (see ``bridge/airframes``): outputs 1-4 are the motors
(function Motor1..4, values in [0, 1]), outputs 5-8 the tilt servos of rotors 1-4 (Servo1..4,
values in [-1, 1]); ``controls[i]`` is output ``i + 1``.

* Motor: rotor speed omega = u * omega_max (Gazebo-classic's motor model); thrust is then
  k_f omega^2 = F_max u^2, which is what PX4's ``THR_MDL_FAC = 1`` assumes.
* Servo: alpha = u * alpha_max with alpha_max = min(tilt range, 180 deg) [rad]
  (linear, as PX4's CA_SV_TL*_MINA/MAXA describe).

Both the bridge (decoding PX4's outputs) and the built-in autopilot (encoding its own) use these
functions, so the two sides of the link agree by construction.
"""

from __future__ import annotations

import math

import numpy as np

from tiltsil.config import VehicleConfig

N_MOTORS = 4
N_SERVOS = 4
MOTOR_CHANNELS = (0, 1, 2, 3)
SERVO_CHANNELS = (4, 5, 6, 7)


def tilt_max_rad(cfg: VehicleConfig) -> float:
    """Largest tilt |alpha| [rad] the servo reaches (pi for an unlimited tilt)."""
    return math.radians(min(cfg.tilt.range_deg, 180.0))


def motor_speed_from_control(cfg: VehicleConfig, u: np.ndarray) -> np.ndarray:
    """Rotor speed command [rad/s] from motor outputs in [0, 1] (clipped)."""
    return np.clip(np.asarray(u, dtype=float), 0.0, 1.0) * cfg.rotor.max_speed_rad_s


def control_from_motor_speed(cfg: VehicleConfig, omega: np.ndarray) -> np.ndarray:
    """Motor outputs in [0, 1] for rotor speeds [rad/s] (clipped)."""
    return np.clip(np.asarray(omega, dtype=float) / cfg.rotor.max_speed_rad_s, 0.0, 1.0)


def tilt_from_control(cfg: VehicleConfig, u: np.ndarray) -> np.ndarray:
    """Tilt angle command [rad] from servo outputs in [-1, 1] (clipped)."""
    return np.clip(np.asarray(u, dtype=float), -1.0, 1.0) * tilt_max_rad(cfg)


def control_from_tilt(cfg: VehicleConfig, alpha: np.ndarray) -> np.ndarray:
    """Servo outputs in [-1, 1] for tilt angles [rad] (wrapped to (-pi, pi], then clipped)."""
    a = np.asarray(alpha, dtype=float)
    a = np.arctan2(np.sin(a), np.cos(a))
    return np.clip(a / tilt_max_rad(cfg), -1.0, 1.0)
