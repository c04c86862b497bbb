"""The full-pose setpoint, the one type every layer names (missions, the MAVSDK link, the
autopilot's commander and controller) -- here in the core so that naming it imports no
controller (numba) and no MAVLink code."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PoseSetpoint:
    """Full-pose setpoint: position [m, NED] and attitude quaternion ``[w, x, y, z]`` (body FRD ->
    NED), independent of each other. Optional feed-forwards: ``velocity_ned`` [m/s],
    ``omega_frd`` [rad/s] and ``accel_ned`` [m/s^2] (a shaped AUTO trajectory's, PX4's
    ``trajectory_setpoint.acceleration``; offboard setpoints carry none)."""

    position_ned: np.ndarray
    quat: np.ndarray
    velocity_ned: np.ndarray | None = None
    omega_frd: np.ndarray | None = None
    accel_ned: np.ndarray | None = None


__all__ = ["PoseSetpoint"]
