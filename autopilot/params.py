"""The autopilot's parameters, by PX4 name, as the MAVLink PARAM protocol carries them.

PX4 names are used where PX4 has the parameter (``MIS_TAKEOFF_ALT``, ``COM_OF_LOSS_T``,
``MPC_TKO_SPEED``, ``MPC_LAND_SPEED``, ``SYS_HITL``, ``CAL_*_ID``, ...) with PX4's defaults;
the Table II gains of the paper's controller have no PX4 counterpart and are ``TS_*``
(tiltsil) parameters whose defaults are the vehicle config's ``[controller]`` table.

Types are PX4's: ``INT32`` (MAV_PARAM_TYPE 6) or ``REAL32`` (9). Like PX4, integer values travel
*bytewise* in PARAM_VALUE.param_value (the int32 bit pattern reinterpreted as a float), which is
what MAVSDK and QGroundControl expect from an autopilot that reports MAV_AUTOPILOT_PX4.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from dataclasses import dataclass
from typing import Callable

from tiltsil.config import ALLOCATION_POLICIES as ALLOC_POLICIES
from tiltsil.config import VehicleConfig

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9

_AXES = ("X", "Y", "Z")
#: parameters a PARAM_SET cannot change (the capability contract, docs/autopilot.md)
READ_ONLY = frozenset({"TS_FULL_POSE"})
# TS_* gain parameters: name prefix -> cfg.controller field (3-vectors, one param per axis)
GAIN_VECTORS = {
    "TS_RATE_KP": "rate_kp",
    "TS_RATE_KI": "rate_ki",
    "TS_RATE_KD": "rate_kd",
    "TS_ATT_KP": "attitude_kp",
    "TS_VEL_KP": "velocity_kp",
    "TS_VEL_KI": "velocity_ki",
    "TS_VEL_KD": "velocity_kd",
    "TS_POS_KP": "position_kp",
}
GAIN_SCALARS = {"TS_OBS_TAU": "observer_tau_s"}

# PX4 SITL's simulated sensor device ids (DRV_IMU_DEVTYPE_SIM / DRV_MAG_DEVTYPE_MAGSIM on the
# "simulation" bus); any non-zero id tells a ground station the sensor is calibrated.
_SIM_IMU_ID = 1310988
_SIM_MAG_ID = 197388
_SIM_BARO_ID = 6620172


def float_bits_of_int(value: int) -> float:
    """An int32 reinterpreted as an IEEE float (PX4's bytewise PARAM_VALUE encoding)."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def int_of_float_bits(value: float) -> int:
    """Inverse of :func:`float_bits_of_int`."""
    return struct.unpack("<i", struct.pack("<f", float(value)))[0]


@dataclass
class Param:
    name: str
    type: int  # MAV_PARAM_TYPE_INT32 or MAV_PARAM_TYPE_REAL32
    value: float | int
    doc: str = ""


class ParamStore:
    """Ordered name -> :class:`Param` table; ``on_change(name, value)`` callbacks fire on set."""

    def __init__(self, cfg: VehicleConfig):
        self._params: dict[str, Param] = {}
        self._order: list[str] = []
        self._listeners: list[Callable[[str, float | int], None]] = []
        i, f = MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32
        add = self._add
        add("MIS_TAKEOFF_ALT", f, 2.5, "take-off altitude above home [m] (PX4 default 2.5)")
        add("MPC_TKO_SPEED", f, 1.5, "take-off climb rate [m/s]")
        add("MPC_LAND_SPEED", f, 0.7, "landing descent rate [m/s]")
        add("COM_OF_LOSS_T", f, 1.0, "offboard setpoint loss timeout [s of sim time]")
        add("COM_DISARM_LAND", f, 2.0, "auto-disarm after landing [s], < 0 disables")
        add("NAV_ACC_RAD", f, 0.3, "acceptance radius used to finish a take-off [m]")
        add("SYS_HITL", i, 0, "HITL mode (0: SITL)")
        add("SYS_AUTOSTART", i, 10016, "airframe (none_iris class: external simulator)")
        add("MAV_SYS_ID", i, 1, "MAVLink system id")
        add("MAV_TYPE", i, 2, "MAV_TYPE_QUADROTOR")
        add("CAL_GYRO0_ID", i, _SIM_IMU_ID, "gyro 0 device id (non-zero: calibrated)")
        add("CAL_ACC0_ID", i, _SIM_IMU_ID, "accel 0 device id (non-zero: calibrated)")
        add("CAL_MAG0_ID", i, _SIM_MAG_ID, "mag 0 device id (non-zero: calibrated)")
        add("CAL_BARO0_ID", i, _SIM_BARO_ID, "baro 0 device id")
        add("SENS_BOARD_ROT", i, 0, "board rotation")
        add("COM_RC_IN_MODE", i, 4, "RC input disabled (stick input not required)")
        add("CBRK_SUPPLY_CHK", i, 894281, "power supply check disabled (simulated battery)")
        c = cfg.controller
        for prefix, fld in GAIN_VECTORS.items():
            vec = getattr(c, fld)
            for k, ax in enumerate(_AXES):
                add(f"{prefix}_{ax}", f, float(vec[k]), f"Table II {fld}[{k}]")
        for name, fld in GAIN_SCALARS.items():
            add(name, f, float(getattr(c, fld)), f"Table II {fld}")

        # AUTO.MISSION (autopilot.auto_mission); NAV_ACC_RAD is also the default acceptance radius
        add("MPC_XY_CRUISE", f, 5.0, "AUTO.MISSION speed between waypoints [m/s] (PX4 default 5)")
        # PX4's default is 3 m/s^2; the controller's envelope box gives at most eps / m of manoeuvre
        # per body axis (autopilot.controller), so the mission setpoints accelerate at half of that
        add("MPC_ACC_HOR", f, round(0.5 * cfg.envelope.force_margin_n / cfg.airframe.mass_kg, 4),
            "AUTO.MISSION setpoint acceleration [m/s^2] (default eps / (2 m), envelope box)")
        # capability contract (docs/autopilot.md): attitude and position are held independently
        add("TS_FULL_POSE", i, 1, "1: full-pose offboard (SET_ATTITUDE_TARGET with position); read-only")
        add("TS_ALLOC", i, ALLOC_POLICIES.index(c.allocation),
            "allocation policy: 0 prioritized, 1 clip (controller.allocation; next engagement)")

    def _add(self, name: str, typ: int, value, doc: str) -> None:
        if len(name) > 16:
            raise ValueError(f"parameter name {name!r} longer than 16 characters")
        self._params[name] = Param(name, typ, int(value) if typ == MAV_PARAM_TYPE_INT32 else float(value), doc)
        self._order.append(name)

    def __len__(self) -> int:
        return len(self._order)

    def __contains__(self, name: str) -> bool:
        return name in self._params

    def names(self) -> list[str]:
        return list(self._order)

    def index(self, name: str) -> int:
        return self._order.index(name)

    def by_index(self, idx: int) -> Param | None:
        if 0 <= idx < len(self._order):
            return self._params[self._order[idx]]
        return None

    def get_param(self, name: str) -> Param | None:
        return self._params.get(name)

    def __getitem__(self, name: str) -> float | int:
        return self._params[name].value

    def set(self, name: str, value: float | int) -> Param | None:
        """Set by name; returns the updated Param, or None if unknown or not a finite number."""
        p = self._params.get(name)
        if p is None:
            return None
        if name in READ_ONLY:  # refused: the face answers with the unchanged value, as PX4
            return p
        if p.type == MAV_PARAM_TYPE_INT32:
            new = int(value)
        else:
            new = float(value)
            if not math.isfinite(new):
                return None
        if new != p.value:
            p.value = new
            for cb in list(self._listeners):
                cb(name, new)
        return p

    def subscribe(self, cb: Callable[[str, float | int], None]) -> None:
        self._listeners.append(cb)

    # ---- the MAVLink wire form ----
    def wire_value(self, p: Param) -> float:
        return float_bits_of_int(p.value) if p.type == MAV_PARAM_TYPE_INT32 else float(p.value)

    def from_wire(self, p: Param, wire: float, wire_type: int) -> float | int:
        """Decode a PARAM_SET value for parameter ``p`` (bytewise for INT32, like PX4)."""
        if p.type == MAV_PARAM_TYPE_INT32:
            if wire_type == MAV_PARAM_TYPE_REAL32:  # a client that casts instead of copying bits
                return int(round(wire))
            return int_of_float_bits(wire)
        return float(wire)

    def controller_config(self, cfg: VehicleConfig) -> VehicleConfig:
        """``cfg`` with the Table II gains replaced by the current ``TS_*`` values."""
        kw = {}
        for prefix, fld in GAIN_VECTORS.items():
            kw[fld] = tuple(float(self[f"{prefix}_{ax}"]) for ax in _AXES)
        for name, fld in GAIN_SCALARS.items():
            kw[fld] = float(self[name])
        a = int(self["TS_ALLOC"])
        kw["allocation"] = ALLOC_POLICIES[a] if 0 <= a < len(ALLOC_POLICIES) else cfg.controller.allocation
        return dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, **kw))

    def is_gain(self, name: str) -> bool:
        return name.startswith("TS_")
