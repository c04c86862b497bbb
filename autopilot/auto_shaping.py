"""PX4's per-mode setpoint handling in ``tiltsil autopilot``: the hook between the commander's
setpoint and the controller (``autopilot.runner``).

PX4 v1.15 (``../shared/reference/px4-flight-stack.md`` §1-2) runs ``FlightTaskAuto`` in every
AUTO mode -- take-off, mission, hold (loiter), RTL -- so the position controller gets a
jerk-limited trajectory toward the mode's *target*; in OFFBOARD no flight task runs and the
setpoint goes to the controller as received (limited only by the controller's velocity, tilt
and thrust limits). :class:`AutoShaper` does that: for an AUTO mode it replaces the commander's
setpoint by :func:`autopilot.setpoint_shaping.auto_setpoint` toward the mode's target (the same
compiled function the in-process flights use); for OFFBOARD and for landing (PX4 lands on a
velocity setpoint, ``MPC_LAND_SPEED``) it passes the setpoint through and forgets its
trajectory, which restarts from the vehicle's state when an AUTO mode takes over again (as
PX4's task activation does).

Targets per mode (the commander's and ``AutoMission``'s own state): AUTO.TAKEOFF the take-off
point at the take-off altitude (climb limits ``MPC_TKO_SPEED`` and ``MPC_TKO_SPEED /
MPC_TKO_RAMP_T``); AUTO.MISSION the current item's point (take-off items as take-off); Hold,
a mission's hold/loiter phases and anything else the commander's own position setpoint.
Limits: the vehicle config's ``[position_control]``, with the autopilot parameters of the same
PX4 names (``MPC_XY_CRUISE``, ``MPC_ACC_HOR``, ``MPC_TKO_SPEED``, ``MPC_XY_VEL_MAX``, ...)
taking precedence where the parameter store has them (read when an AUTO mode starts).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from . import setpoint_shaping as shp

_ZERO3 = np.zeros(3)


class AutoShaper:
    """The AUTO/OFFBOARD setpoint hook of one autopilot (state: the trajectory)."""

    def __init__(self, cfg, params=None):
        self.cfg = cfg
        self.params = params
        self._traj = np.zeros(shp.NTRAJ)
        self._out = np.zeros(9)
        self._lim = np.zeros(shp.NLIM)
        self.active = False

    def _limits(self) -> np.ndarray:
        pc = self.cfg.position_control
        if self.params is not None:
            names = {f.name for f in dataclasses.fields(pc)}
            over = {}
            for n in names:
                try:
                    if n in self.params:
                        over[n] = float(self.params[n])
                except Exception:  # noqa: BLE001 - a store without the name: the config's value
                    pass
            pc = dataclasses.replace(pc, **over) if over else pc
        return shp.limits_vector(pc)

    def reset(self) -> None:
        self.active = False

    def apply(self, t: int, commander, est, sp):
        """The setpoint the controller gets at sim time ``t`` [us] for the commander's ``sp``
        (a ``PoseSetpoint`` or None) in the commander's current mode."""
        from .commander import MAIN_AUTO, MAIN_OFFBOARD, SUB_LAND, SUB_MISSION, SUB_RTL, SUB_TAKEOFF

        if sp is None or commander.main == MAIN_OFFBOARD:
            self.active = False
            return sp
        target, takeoff = np.asarray(sp.position_ned, dtype=float), False
        if commander.main == MAIN_AUTO and (commander.sub == SUB_LAND or (
                commander.sub == SUB_RTL and getattr(getattr(commander, "rtl", None), "state", "") == "land")):
            self.active = False  # PX4 lands on a velocity setpoint (RTL's last phase too)
            return sp
        if commander.main == MAIN_AUTO and commander.sub == SUB_TAKEOFF:
            target = np.array([commander._tko_xy[0], commander._tko_xy[1], commander._tko_target_z], dtype=float)
            takeoff = True
        elif commander.main == MAIN_AUTO and commander.sub == SUB_MISSION and commander.auto is not None:
            phase = getattr(commander.auto, "_phase", "")
            if phase == "land":
                self.active = False
                return sp
            if phase in ("takeoff", "implicit_takeoff", "move") and getattr(commander.auto, "_target", None) is not None:
                target = np.asarray(commander.auto._target, dtype=float)
                takeoff = phase != "move"
        if not np.all(np.isfinite(target)):
            target = np.asarray(sp.position_ned, dtype=float)
        pos = np.asarray(est.position_ned, dtype=float)
        if not self.active:  # PX4: the task starts from the vehicle's state (limits read then)
            shp.traj_reset(self._traj, pos, np.asarray(est.velocity_ned, dtype=float), _ZERO3)
            self._lim = self._limits()
            self.active = True
        o = self._out
        shp.auto_setpoint(self._traj, self._lim, target, pos, int(t), takeoff, o)
        return dataclasses.replace(sp, position_ned=o[0:3].copy(), velocity_ned=o[3:6].copy(), accel_ned=o[6:9].copy())
