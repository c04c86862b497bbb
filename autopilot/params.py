"""The autopilot's parameters, by PX4 name, as the MAVLink PARAM protocol carries them.

PX4 names are used where PX4 has the parameter (``MIS_TAKEOFF_ALT``, ``COM_OF_LOSS_T``,
``MPC_TKO_SPEED``, ``MPC_LAND_SPEED``, ``SYS_HITL``, ``CAL_*_ID``, ...) with PX4's defaults;
the Table II gains of the paper's controller have no PX4 counterpart and are ``TS_*``
(tiltsil) parameters whose defaults are the vehicle config's ``[controller]`` table.

Every parameter has a declared range ``[lo, hi]`` (PX4's ``@min``/``@max`` where PX4 declares
one). A value that is not finite, not an integer for an ``INT32``, or outside the range is
refused: :meth:`ParamStore.set` returns ``None``, the value is unchanged, and the MAVLink face
answers PARAM_SET with the *current* value, as PX4 does.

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

from pymavlink.dialects.v20 import common as _mavlink

from tiltsil.config import ALLOCATION_POLICIES as ALLOC_POLICIES
from tiltsil.config import VehicleConfig

MAV_PARAM_TYPE_INT32 = _mavlink.MAV_PARAM_TYPE_INT32
MAV_PARAM_TYPE_REAL32 = _mavlink.MAV_PARAM_TYPE_REAL32
_I32 = (-(2 ** 31), 2 ** 31 - 1)
GAIN_MAX = 1.0e4  # Table II gains are O(0.1..10); above this is a typo, not a tuning

#: Declared ranges of parameters added without one in the ``add`` call (PX4's @min/@max).
RANGES: dict[str, tuple[float, float]] = {
    "MPC_XY_CRUISE": (0.1, 20.0),
    "MPC_ACC_HOR": (0.01, 15.0),
    "TS_FULL_POSE": (1, 1),
    "TS_ALLOC": (0, len(ALLOC_POLICIES) - 1),
}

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
    lo: float = -math.inf  # declared range, both ends included
    hi: float = math.inf

    def refusal(self, value) -> str | None:
        """Why ``value`` cannot be this parameter's value (None: it can)."""
        try:
            x = float(value)
        except (TypeError, ValueError, OverflowError):
            return f"{self.name}: {value!r} is not a number"
        if not math.isfinite(x):
            return f"{self.name}: {x} is not a finite number"
        if self.type == MAV_PARAM_TYPE_INT32 and x != int(x):
            return f"{self.name}: {x:g} is not an integer"
        if not (self.lo <= x <= self.hi):
            return f"{self.name}: {x:g} outside [{self.lo:g}, {self.hi:g}]"
        return None


class ParamStore:
    """Ordered name -> :class:`Param` table; ``on_change(name, value)`` callbacks fire on set."""

    def __init__(self, cfg: VehicleConfig):
        self._params: dict[str, Param] = {}
        self._order: list[str] = []
        self._listeners: list[Callable[[str, float | int], None]] = []
        i, f = MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32
        add = self._add
        add("MIS_TAKEOFF_ALT", f, 2.5, "take-off altitude above home [m] (PX4 default 2.5)", 0.0, 80.0)
        add("MPC_TKO_SPEED", f, 1.5, "take-off climb rate [m/s]", 0.1, 5.0)
        add("MPC_LAND_SPEED", f, 0.7, "landing descent rate [m/s]", 0.1, 5.0)
        add("COM_OF_LOSS_T", f, 1.0, "offboard setpoint loss timeout [s of sim time]", 0.0, 3600.0)
        add("COM_DISARM_LAND", f, 2.0, "auto-disarm after landing [s], < 0 disables", -1.0, 20.0)
        add("NAV_ACC_RAD", f, 0.3, "acceptance radius used to finish a take-off [m]", 0.05, 200.0)
        add("GF_MAX_HOR_DIST", f, 1000.0, "geofence: offboard targets farther from home are refused [m]", 1.0, 1.0e5)
        add("GF_MAX_VER_DIST", f, 500.0, "geofence: offboard targets higher above home are refused [m]", 1.0, 1.0e4)
        add("GF_ACTION", i, 2, "geofence breach action: 0 none, 1 warn, 2 Hold, 3 RTL, 4 terminate, 5 Land", 0, 5)
        # mission feasibility (autopilot.mission_feasibility), PX4 v1.15.2 defaults
        add("MIS_DIST_1WP", f, 900.0, "first mission waypoint at most this far from the vehicle [m], 0 off", 0.0, 1.0e4)
        add("MIS_TKO_LAND_REQ", i, 0, "mission takeoff/land requirement (0 none .. 5, PX4's)", 0, 5)
        # RTL (autopilot.rtl), PX4's multicopter defaults (rc.mc_defaults)
        add("RTL_RETURN_ALT", f, 30.0, "RTL: return altitude above the destination [m]", 0.0, 1.0e4)
        add("RTL_DESCEND_ALT", f, 10.0, "RTL: loiter altitude above the destination before landing [m]", 0.0, 1.0e4)
        add("RTL_LAND_DELAY", f, 0.0, "RTL: wait at RTL_DESCEND_ALT [s]; -1 loiter for ever, no landing", -1.0, 300.0)
        add("RTL_MIN_DIST", f, 10.0, "RTL: inside this horizontal radius the cone rule applies [m]", 0.0, 100.0)
        add("RTL_CONE_ANG", i, 45, "RTL: cone half-angle [deg], 0 = always RTL_RETURN_ALT", 0, 90)
        add("RTL_TYPE", i, 0, "RTL: 0 = closest of home and rally points, direct (the one type modelled)", 0, 0)
        add("MPC_XY_VEL_MAX", f, 12.0, "offboard horizontal velocity targets clamped to this [m/s]", 0.1, 50.0)
        add("MPC_Z_VEL_MAX_UP", f, 3.0, "offboard climb velocity targets clamped to this [m/s]", 0.1, 20.0)
        add("MPC_Z_VEL_MAX_DN", f, 1.5, "offboard descent velocity targets clamped to this [m/s]", 0.1, 20.0)
        add("SYS_HITL", i, 0, "HITL mode (0: SITL)", -1, 2)
        add("SYS_AUTOSTART", i, 10016, "airframe (none_iris class: external simulator)", 0, 9_999_999)
        add("MAV_SYS_ID", i, 1, "MAVLink system id", 1, 250)
        add("MAV_TYPE", i, 2, "MAV_TYPE_QUADROTOR", 0, 50)
        add("CAL_GYRO0_ID", i, _SIM_IMU_ID, "gyro 0 device id (non-zero: calibrated)", *_I32)
        add("CAL_ACC0_ID", i, _SIM_IMU_ID, "accel 0 device id (non-zero: calibrated)", *_I32)
        add("CAL_MAG0_ID", i, _SIM_MAG_ID, "mag 0 device id (non-zero: calibrated)", *_I32)
        add("CAL_BARO0_ID", i, _SIM_BARO_ID, "baro 0 device id", *_I32)
        add("SENS_BOARD_ROT", i, 0, "board rotation", -1, 40)
        add("COM_RC_IN_MODE", i, 4, "RC input disabled (stick input not required)", 0, 4)
        add("CBRK_SUPPLY_CHK", i, 894281, "power supply check disabled (simulated battery)", 0, 894281)
        c = cfg.controller
        for prefix, fld in GAIN_VECTORS.items():
            vec = getattr(c, fld)
            for k, ax in enumerate(_AXES):
                add(f"{prefix}_{ax}", f, float(vec[k]), f"Table II {fld}[{k}]", 0.0, GAIN_MAX)
        for name, fld in GAIN_SCALARS.items():
            add(name, f, float(getattr(c, fld)), f"Table II {fld} [s]", 1e-3, 100.0)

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

    def _add(self, name: str, typ: int, value, doc: str, lo: float | None = None, hi: float | None = None) -> None:
        if lo is None or hi is None:  # declared in RANGES (tests/test_autopilot_commander.py: all finite)
            lo, hi = RANGES.get(name, (-math.inf, math.inf))
        if len(name) > 16:
            raise ValueError(f"parameter name {name!r} longer than 16 characters")
        p = Param(name, typ, int(value) if typ == MAV_PARAM_TYPE_INT32 else float(value), doc, lo, hi)
        if p.refusal(p.value) is not None:  # a config default outside the range: widen, never refuse a config
            p.lo, p.hi = min(lo, p.value), max(hi, p.value)
        self._params[name] = p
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

    def refusal(self, name: str, value) -> str | None:
        """Why ``value`` cannot be set for ``name`` (None: it can)."""
        p = self._params.get(name)
        if p is None:
            return f"{name}: no such parameter"
        return p.refusal(value)

    def set(self, name: str, value: float | int) -> Param | None:
        """Set by name; returns the updated Param, or None (value unchanged) if the name is
        unknown or the value is refused (not finite, not an integer for INT32, out of range)."""
        p = self._params.get(name)
        if p is None or p.refusal(value) is not None:
            return None
        if name in READ_ONLY:  # refused: the face answers with the unchanged value, as PX4
            return p
        new = int(float(value)) if p.type == MAV_PARAM_TYPE_INT32 else float(value)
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
        """Decode a PARAM_SET value for parameter ``p`` (bytewise for INT32, like PX4). A value
        that cannot be decoded (a cast NaN/inf) comes back as a float NaN, which :meth:`set`
        refuses."""
        if p.type == MAV_PARAM_TYPE_INT32:
            if wire_type == MAV_PARAM_TYPE_REAL32:  # a client that casts instead of copying bits
                w = float(wire)
                return int(round(w)) if math.isfinite(w) and abs(w) < 2 ** 31 else math.nan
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
