"""The one vehicle configuration: TOML -> frozen, typed, validated objects.

Every part of tiltsil (allocator, simulator, bridge, autopilot, missions) reads the same
:class:`VehicleConfig`. Units are SI and in the field names; frames are NED world / FRD body.

Validation happens at load: a missing or unknown key, a wrong type, a non-positive mass,
length or limit, or a per-rotor thrust that cannot lift the vehicle raises
:class:`~tiltsil.errors.ConfigError` with one line naming the file, the key and the value.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_type_hints

from .bounds import MAX_DEPTH, MAX_FILE_BYTES, MAX_NAME, MAX_TEXT, Bound, check_depth, check_text, clip, show
from .errors import ConfigError

_POS = "positive"  # value > 0
_NONNEG = "nonneg"  # value >= 0


def _f(unit: str = "", check: str | None = _POS, default: Any = dataclasses.MISSING, doc: str = "",
       bounds: tuple | Bound | None = None):
    """A config field: ``unit`` for messages, ``check`` in {positive, nonneg, None}, ``bounds``
    the declared range ``(lo, hi)`` or ``(lo, hi, hint)`` (hint: the likely mistake of a value
    outside, e.g. a unit slip) or a :class:`~tiltsil.bounds.Bound`. Every numeric key declares
    one (``tests/test_bounds_fuzz.py`` feeds each NaN, inf, 1e308 and huge integers)."""
    b = bounds
    if isinstance(b, tuple):
        lo, hi, hint = (*b, "") if len(b) == 2 else b
        b = Bound(float(lo), float(hi), lo_open=(check == _POS and lo == 0), unit=unit, hint=hint)
    meta = {"unit": unit, "check": check, "doc": doc, "bound": b}
    if default is dataclasses.MISSING:
        return field(metadata=meta)
    if isinstance(default, (list, tuple)):
        return field(default_factory=lambda d=tuple(default): d, metadata=meta)
    return field(default=default, metadata=meta)


_HZ = (1.0, 1e5, "expected Hz (a period in s?)")
_GAIN = (0.0, 1e4, "a Table II gain is O(0.1..10)")


@dataclass(frozen=True)
class Environment:
    gravity_m_s2: float = _f("m/s^2", default=9.8, doc="g of Table I", bounds=(0.5, 30.0, "expected m/s^2 (Earth: 9.8)"))
    air_density_kg_m3: float = _f("kg/m^3", default=1.225, doc="rho of Table I", bounds=(0.01, 5.0, "expected kg/m^3 (sea level: 1.225)"))
    home_lat_deg: float = _f("deg", check=None, default=47.397742, doc="home latitude (PX4 SITL default)",
                             bounds=(-90.0, 90.0, "a latitude is within +-90 deg"))
    home_lon_deg: float = _f("deg", check=None, default=8.545594, doc="home longitude (PX4 SITL default)",
                             bounds=(-180.0, 180.0, "a longitude is within +-180 deg"))
    home_alt_m: float = _f("m", check=None, default=488.0, doc="home altitude above MSL",
                           bounds=(-500.0, 9000.0, "metres above MSL (feet? millimetres?)"))


@dataclass(frozen=True)
class Airframe:
    mass_kg: float = _f("kg", doc="m of Table I", bounds=(0.005, 500.0, "expected kg (grams?)"))
    inertia_kg_m2: tuple[float, float, float] = _f("kg m^2", doc="diagonal of J in FRD body axes",
                                                   bounds=(1e-7, 1000.0, "expected kg m^2 (g cm^2? g mm^2?)"))
    arm_length_m: float = _f("m", doc="l: centre of gravity to each rotor hub", bounds=(0.005, 10.0, "expected m (millimetres? centimetres?)"))
    reference_area_m2: float = _f("m^2", doc="A of eq. (56): cross-section facing the wind", bounds=(1e-5, 50.0, "expected m^2 (cm^2? mm^2?)"))
    aero_drag_coefficient: float = _f("", doc="C_d of eq. (56)", bounds=(0.0, 10.0, "a drag coefficient is O(1)"))
    linear_drag_kg_s: float = _f("kg/s", check=_NONNEG, doc="D_b of eq. (4)", bounds=(0.0, 100.0, "expected kg/s"))
    max_speed_m_s: float = _f("m/s", doc="largest vehicle speed (Table I), used for eq. (13)", bounds=(0.01, 300.0, "expected m/s (km/h? mm/s?)"))
    max_body_rate_rad_s: float = _f("rad/s", doc="largest body rate (Table I), used for eq. (13)",
                                    bounds=(0.01, 100.0, "expected rad/s (deg/s?)"))
    cog_offset_m: tuple[float, float, float] = _f(
        "m", check=None, default=(0.0, 0.0, 0.0), bounds=(-1.0, 1.0, "expected m, well inside the arms"),
        doc="centre of gravity relative to the rotor hubs' centre, FRD: the hubs sit at (+-l, 0, 0), (0, +-l, 0) minus this")
    layout: str = _f(check=None, default="plus", doc="rotor layout; 'plus' = the paper's eq. (10)")


@dataclass(frozen=True)
class Rotor:
    km_over_kf_m: float = _f("m", doc="k_m/k_f of eq. (1)", bounds=(1e-6, 1.0, "expected m (a moment arm of the drag torque, ~0.01)"))
    max_speed_rad_s: float = _f("rad/s", doc="omega_max", bounds=(1.0, 1e5, "expected rad/s (RPM?)"))
    max_thrust_to_weight: float = _f("", doc="per-rotor F_max / (m g), eq. (11)",
                                     bounds=(0.0, 100.0, "a per-rotor thrust-to-weight ratio is O(1) (grams-force? newtons?)"))
    inertia_kg_m2: float = _f("kg m^2", check=_NONNEG, doc="I_r of eq. (5)", bounds=(0.0, 1.0, "expected kg m^2 (g cm^2?)"))
    time_constant_s: float = _f("s", default=0.02, doc="first-order motor speed lag", bounds=(1e-5, 10.0, "expected s (milliseconds?)"))


@dataclass(frozen=True)
class Tilt:
    range_deg: float = _f("deg", doc="|alpha_i| <= range; >= 180 is unlimited, 90 is upward thrust only",
                          bounds=(0.0, 180.0, "180 deg already means unlimited (radians?)"))
    rate_limit_deg_s: float = _f("deg/s", default=600.0, doc="servo slew-rate limit", bounds=(0.01, 1e5, "expected deg/s (rad/s?)"))
    time_constant_s: float = _f("s", default=0.03, doc="servo first-order lag", bounds=(1e-5, 10.0, "expected s (milliseconds?)"))
    bias_deg: tuple[float, float, float, float] = _f(
        "deg", check=None, default=(0.0, 0.0, 0.0, 0.0), bounds=(-30.0, 30.0, "a servo trim error is a few degrees"),
        doc="servo bias per rotor: the servo settles at gain * command + bias (a mis-trimmed servo)")
    gain: float = _f("", default=1.0, bounds=(0.5, 2.0, "a servo scale error is a few percent"),
                     doc="servo gain: the servo settles at gain * command + bias")


@dataclass(frozen=True)
class Envelope:
    force_margin_n: float = _f("N", check=_NONNEG, default=1.0, doc="epsilon of eq. (14)", bounds=(0.0, 1e4, "expected N"))
    moment_margin_nm: float = _f("N m", check=_NONNEG, default=1.0, doc="gamma of eq. (14)", bounds=(0.0, 1e4, "expected N m"))


@dataclass(frozen=True)
class Controller:
    """Gains of the paper's two-loop controller (Table II); the rate loop's gains are in
    N m per rad/s (body torque), the velocity loop's in m/s^2 per m/s (scaled by mass)."""

    rate_kp: tuple[float, float, float] = _f("N m s/rad", default=(0.2, 0.2, 0.4), bounds=_GAIN)
    rate_ki: tuple[float, float, float] = _f("N m/rad", check=_NONNEG, default=(0.2, 0.2, 0.4), bounds=_GAIN)
    rate_kd: tuple[float, float, float] = _f("N m s^2/rad", check=_NONNEG, default=(0.2, 0.2, 0.4), bounds=_GAIN)
    attitude_kp: tuple[float, float, float] = _f("1/s", default=(1.0, 1.0, 1.0), bounds=_GAIN)
    velocity_kp: tuple[float, float, float] = _f("1/s", default=(1.0, 1.0, 1.0), bounds=_GAIN)
    velocity_ki: tuple[float, float, float] = _f("1/s^2", check=_NONNEG, default=(0.4, 0.4, 0.4), bounds=_GAIN)
    velocity_kd: tuple[float, float, float] = _f("", check=_NONNEG, default=(0.1, 0.1, 0.1), bounds=_GAIN)
    position_kp: tuple[float, float, float] = _f("1/s", default=(1.0, 1.0, 1.0), bounds=_GAIN)
    observer_tau_s: float = _f("s", default=1.0, doc="tau_d of the disturbance observers", bounds=(1e-4, 1000.0, "expected s (milliseconds?)"))
    rate_hz: float = _f("Hz", default=250.0, doc="control loop rate", bounds=_HZ)
    allocation: str = _f(check=None, default="prioritized",
                         doc="allocation policy: 'prioritized' (null space, keep moment and gravity "
                             "compensation), 'clip' (pseudo-inverse, per-rotor clipping, PX4 CA_METHOD 0) or "
                             "'desaturate' (pseudo-inverse, PX4's sequential desaturation, CA_METHOD 1 = what "
                             "CA_METHOD 2 picks for a multirotor); docs/flying.md")
    force_limit: str = _f(check=None, default="px4",
                          doc="limit of the manoeuvring force before allocation: 'px4' (world frame, direction "
                              "kept, vertical first then horizontal within MPC_THR_XY_MARG, as PX4's "
                              "mc_pos_control), 'envelope_box' (eq. (14)'s per-body-axis +-eps/+-gamma clip) "
                              "or 'none'; docs/flying.md")


@dataclass(frozen=True)
class PositionControl:
    """PX4 v1.15's position-control and AUTO-shaping parameters (names and defaults of
    ``multicopter_*_params.c``; ../shared/reference/px4-flight-stack.md §1-2). The thrust
    limits are fractions of the collective thrust 4 F_max (so the hover thrust, PX4's
    ``MPC_THR_HOVER``, is m g / (4 F_max): 0.5 for the paper's PIL vehicle)."""

    MPC_XY_CRUISE: float = _f("m/s", default=5.0, doc="AUTO horizontal cruise speed", bounds=(0.01, 50.0, "expected m/s (PX4: 3..20)"))
    MPC_XY_VEL_MAX: float = _f("m/s", default=12.0, doc="horizontal velocity-setpoint limit (all modes)", bounds=(0.01, 50.0, "expected m/s (PX4: 0..20)"))
    MPC_ACC_HOR: float = _f("m/s^2", default=3.0, doc="AUTO horizontal acceleration limit", bounds=(0.01, 50.0, "expected m/s^2 (PX4: 2..15)"))
    MPC_JERK_AUTO: float = _f("m/s^3", default=4.0, doc="AUTO jerk limit", bounds=(0.01, 200.0, "expected m/s^3 (PX4: 1..80)"))
    MPC_Z_V_AUTO_UP: float = _f("m/s", default=3.0, doc="AUTO climb speed", bounds=(0.01, 20.0, "expected m/s (PX4: 0.5..8)"))
    MPC_Z_V_AUTO_DN: float = _f("m/s", default=1.5, doc="AUTO descent speed", bounds=(0.01, 20.0, "expected m/s (PX4: 0.5..4)"))
    MPC_Z_VEL_MAX_UP: float = _f("m/s", default=3.0, doc="climb velocity-setpoint limit (offboard)", bounds=(0.01, 20.0, "expected m/s (PX4: 0.5..8)"))
    MPC_Z_VEL_MAX_DN: float = _f("m/s", default=1.5, doc="descent velocity-setpoint limit (offboard)", bounds=(0.01, 20.0, "expected m/s (PX4: 0.5..4)"))
    MPC_ACC_UP_MAX: float = _f("m/s^2", default=4.0, doc="AUTO upward acceleration limit", bounds=(0.01, 50.0, "expected m/s^2 (PX4: 1..15)"))
    MPC_ACC_DOWN_MAX: float = _f("m/s^2", default=3.0, doc="AUTO downward acceleration limit", bounds=(0.01, 50.0, "expected m/s^2 (PX4: 1..15)"))
    MPC_TKO_SPEED: float = _f("m/s", default=1.5, doc="AUTO take-off climb speed", bounds=(0.01, 20.0, "expected m/s (PX4: 1..5)"))
    MPC_TKO_RAMP_T: float = _f("s", default=3.0, doc="take-off ramp time (take-off acceleration <= MPC_TKO_SPEED / MPC_TKO_RAMP_T)", bounds=(0.01, 100.0, "expected s (PX4: 0.1..10)"))
    MPC_XY_ERR_MAX: float = _f("m", default=2.0, doc="AUTO trajectory time stretch: the trajectory stops when the vehicle lags it by this much", bounds=(0.01, 100.0, "expected m (PX4: 0.1..10)"))
    MPC_THR_MAX: float = _f("", default=1.0, doc="largest collective thrust, fraction of 4 F_max", bounds=(0.0, 1.0, "a fraction of the collective thrust 4 F_max (PX4: 0..1)"))
    MPC_THR_MIN: float = _f("", check=_NONNEG, default=0.12, doc="smallest upward thrust, fraction of 4 F_max", bounds=(0.0, 1.0, "a fraction of the collective thrust 4 F_max (PX4: 0.05..1)"))
    MPC_THR_XY_MARG: float = _f("", check=_NONNEG, default=0.3, doc="horizontal thrust margin kept when the vertical thrust is limited, fraction of 4 F_max", bounds=(0.0, 1.0, "a fraction of the collective thrust 4 F_max (PX4: 0..0.5)"))


@dataclass(frozen=True)
class Sensors:
    """Sensor models in PX4's HIL units; noise defaults are Gazebo-classic's (see docstrings in
    vehicle_model.sensors)."""

    imu_rate_hz: float = _f("Hz", default=250.0, bounds=_HZ)
    gyro_noise_density: float = _f("rad/s/sqrt(Hz)", check=_NONNEG, default=8.7266e-4, bounds=(0.0, 1.0, "expected rad/s/sqrt(Hz) (deg?)"))
    gyro_bias_sigma: float = _f("rad/s", check=_NONNEG, default=0.0, bounds=(0.0, 1.0, "expected rad/s (deg/s?)"))
    gyro_bias_corr_s: float = _f("s", default=1000.0, bounds=(1e-3, 1e7, "expected s"))
    accel_noise_density: float = _f("m/s^2/sqrt(Hz)", check=_NONNEG, default=6.37e-3, bounds=(0.0, 10.0, "expected m/s^2/sqrt(Hz) (mg?)"))
    accel_bias_sigma: float = _f("m/s^2", check=_NONNEG, default=0.0, bounds=(0.0, 10.0, "expected m/s^2 (mg?)"))
    accel_bias_corr_s: float = _f("s", default=300.0, bounds=(1e-3, 1e7, "expected s"))
    mag_rate_hz: float = _f("Hz", default=100.0, bounds=(0.1, 1e5, "expected Hz (a period in s?)"))
    mag_noise_density: float = _f("gauss/sqrt(Hz)", check=_NONNEG, default=4e-4, bounds=(0.0, 1.0, "expected gauss/sqrt(Hz) (milligauss? nT?)"))
    baro_rate_hz: float = _f("Hz", default=50.0, bounds=(0.1, 1e5, "expected Hz (a period in s?)"))
    baro_noise_pa: float = _f("Pa", default=1.0, doc="must be > 0: PX4 rejects a noise-free baro", bounds=(0.0, 1e4, "expected Pa (hPa? mbar?)"))
    gps_rate_hz: float = _f("Hz", default=10.0, bounds=(0.1, 1e4, "expected Hz (a period in s?)"))
    gps_delay_s: float = _f("s", check=_NONNEG, default=0.1, bounds=(0.0, 10.0, "expected s (milliseconds?)"))
    gps_horizontal_sigma_m: float = _f("m", check=_NONNEG, default=0.3, bounds=(0.0, 100.0, "expected m (cm? mm?)"))
    gps_vertical_sigma_m: float = _f("m", check=_NONNEG, default=0.5, bounds=(0.0, 100.0, "expected m (cm? mm?)"))
    gps_velocity_sigma_m_s: float = _f("m/s", check=_NONNEG, default=0.05, bounds=(0.0, 10.0, "expected m/s (cm/s? mm/s?)"))


@dataclass(frozen=True)
class VehicleConfig:
    name: str
    source: str  # file it was read from (for messages)
    environment: Environment
    airframe: Airframe
    rotor: Rotor
    tilt: Tilt
    envelope: Envelope
    controller: Controller
    sensors: Sensors
    description: str = ""
    position_control: PositionControl = field(default_factory=lambda: PositionControl())

    # ---- derived quantities (never stored twice) ----
    @property
    def weight_n(self) -> float:
        """m g [N]."""
        return self.airframe.mass_kg * self.environment.gravity_m_s2

    @property
    def max_thrust_n(self) -> float:
        """Per-rotor thrust limit F_max [N], eq. (11)/(16)."""
        return self.rotor.max_thrust_to_weight * self.weight_n

    @property
    def kf(self) -> float:
        """k_f of eq. (1) [N s^2/rad^2], from F_max = k_f omega_max^2."""
        return self.max_thrust_n / self.rotor.max_speed_rad_s**2

    @property
    def km(self) -> float:
        """k_m of eq. (1) [N m s^2/rad^2]."""
        return self.kf * self.rotor.km_over_kf_m

    @property
    def tilt_limited(self) -> bool:
        """True when the servo range restricts the thrust direction (range < 180 deg)."""
        return self.tilt.range_deg < 180.0

    @property
    def upward_only(self) -> bool:
        """True when f_v >= 0 is imposed (|alpha| <= 90 deg), the §V variant."""
        return self.tilt.range_deg <= 90.0

    def with_thrust_to_weight(self, ratio: float) -> "VehicleConfig":
        """The same vehicle with another per-rotor thrust-to-weight (k_f kept, omega_max scaled
        by sqrt(ratio/old) as in §IV-2)."""
        scale = math.sqrt(ratio / self.rotor.max_thrust_to_weight)
        rotor = dataclasses.replace(
            self.rotor, max_thrust_to_weight=ratio, max_speed_rad_s=self.rotor.max_speed_rad_s * scale
        )
        return dataclasses.replace(self, rotor=rotor)

    def with_margins(self, force_margin_n: float, moment_margin_nm: float) -> "VehicleConfig":
        env = Envelope(force_margin_n=force_margin_n, moment_margin_nm=moment_margin_nm)
        return dataclasses.replace(self, envelope=env)


_SECTIONS: dict[str, type] = {
    "environment": Environment,
    "airframe": Airframe,
    "rotor": Rotor,
    "tilt": Tilt,
    "envelope": Envelope,
    "controller": Controller,
    "sensors": Sensors,
    "position_control": PositionControl,
}
_REQUIRED_SECTIONS = ("airframe", "rotor", "tilt")
_LAYOUTS = ("plus",)
#: run-time allocation policies (allocator.runtime.POLICIES; docs/flying.md)
ALLOCATION_POLICIES = ("prioritized", "clip", "desaturate")
#: manoeuvring-force limiters (autopilot.controller; docs/flying.md)
FORCE_LIMITS = ("px4", "envelope_box", "none")


def _coerce(src: str, key: str, value: Any, typ: Any, meta: dict) -> Any:
    where = f"{src}: {key}"
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} = {show(value)}: expected a number ({meta['unit'] or 'dimensionless'})")
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{where} = {value!r}: must be finite")
        if meta["check"] == _POS and value <= 0:
            raise ConfigError(f"{where} = {show(value)}: must be > 0 ({meta['unit'] or 'dimensionless'})")
        if meta["check"] == _NONNEG and value < 0:
            raise ConfigError(f"{where} = {show(value)}: must be >= 0 ({meta['unit'] or 'dimensionless'})")
        b = meta.get("bound")
        if b is not None:  # compared as the raw number: a 400-digit integer is refused, never an OverflowError
            return b.check(where, value, word="implausible, outside")
        try:
            return float(value)
        except OverflowError:
            raise ConfigError(f"{where} = {show(value)}: out of range") from None
    if typ is str:
        return check_text(where, value, MAX_NAME if key.endswith(("layout", "allocation")) else MAX_TEXT)
    # tuple[float, ...]
    n = len(typing.get_args(typ)) or 3
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise ConfigError(f"{where} = {show(value)}: expected a list of {n} numbers ({meta['unit']})")
    return tuple(_coerce(src, f"{key}[{i}]", v, float, meta) for i, v in enumerate(value))


def _section(src: str, name: str, cls: type, table: Any) -> Any:
    if not isinstance(table, dict):
        raise ConfigError(f"{src}: [{name}] = {show(table)}: expected a table")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in table:
        if key not in fields:
            raise ConfigError(f"{src}: {name}.{clip(key)} = {show(table[key])}: unknown key (known: {', '.join(fields)})")
    kwargs = {}
    for fname, f in fields.items():
        if fname in table:
            kwargs[fname] = _coerce(src, f"{name}.{fname}", table[fname], hints[fname], f.metadata)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{src}: {name}.{fname} is missing ({f.metadata.get('doc') or f.metadata['unit']})")
    return cls(**kwargs)


def vehicle_from_dict(data: dict, source: str = "<dict>") -> VehicleConfig:
    """Build and validate a :class:`VehicleConfig` from a parsed TOML table."""
    src = source
    known = set(_SECTIONS) | {"name", "description"}
    for key in data:
        if key not in known:
            raise ConfigError(f"{src}: {clip(key)} = {show(data[key])}: unknown key (known: {', '.join(sorted(known))})")
    for name in _REQUIRED_SECTIONS:
        if name not in data:
            raise ConfigError(f"{src}: [{name}] is missing")
    name = check_text(f"{src}: name", data.get("name", Path(source).stem), MAX_NAME, empty=False)
    from .paths import safe_name

    try:
        safe_name(name)  # names become file names (reports, logs)
    except Exception as e:  # noqa: BLE001 - re-raised as a config error naming the file
        raise ConfigError(f"{src}: {e}") from None
    desc = check_text(f"{src}: description", data.get("description", ""))
    parts = {sec: _section(src, sec, cls, data.get(sec, {})) for sec, cls in _SECTIONS.items()}
    cfg = VehicleConfig(name=name, source=src, description=desc, **parts)
    _cross_check(cfg)
    return cfg


def bounds_of(cls: type) -> dict[str, Bound | None]:
    """{field name: its declared range} of a config section dataclass (docs and the fuzz test)."""
    return {f.name: f.metadata.get("bound") for f in dataclasses.fields(cls)}


def _cross_check(cfg: VehicleConfig) -> None:
    src = cfg.source
    if cfg.airframe.layout not in _LAYOUTS:
        raise ConfigError(f"{src}: airframe.layout = {show(cfg.airframe.layout)}: supported: {', '.join(_LAYOUTS)}")
    if 4 * cfg.rotor.max_thrust_to_weight <= 1.0:
        raise ConfigError(
            f"{src}: rotor.max_thrust_to_weight = {cfg.rotor.max_thrust_to_weight!r}: four rotors give "
            f"{4 * cfg.rotor.max_thrust_to_weight:.3g} x weight, cannot lift the vehicle (need > 0.25)"
        )
    if cfg.controller.allocation not in ALLOCATION_POLICIES:
        raise ConfigError(f"{src}: controller.allocation = {show(cfg.controller.allocation)}: "
                          f"expected one of {', '.join(ALLOCATION_POLICIES)}")
    if cfg.controller.force_limit not in FORCE_LIMITS:
        raise ConfigError(f"{src}: controller.force_limit = {cfg.controller.force_limit!r}: "
                          f"expected one of {', '.join(FORCE_LIMITS)}")
    pc = cfg.position_control
    if pc.MPC_XY_CRUISE > pc.MPC_XY_VEL_MAX:
        raise ConfigError(f"{src}: position_control.MPC_XY_CRUISE = {pc.MPC_XY_CRUISE!r}: above MPC_XY_VEL_MAX = {pc.MPC_XY_VEL_MAX!r}")
    if pc.MPC_THR_MIN >= pc.MPC_THR_MAX:
        raise ConfigError(f"{src}: position_control.MPC_THR_MIN = {pc.MPC_THR_MIN!r}: must be below MPC_THR_MAX = {pc.MPC_THR_MAX!r}")
    r = cfg.tilt.range_deg
    if not (r <= 90.0 or r >= 180.0):
        raise ConfigError(
            f"{src}: tilt.range_deg = {r!r}: ranges in (90, 180) make the thrust set non-convex; "
            "use <= 90 (upward thrust only) or >= 180 (unlimited)"
        )
    for key, val in (("sensors.baro_noise_pa", cfg.sensors.baro_noise_pa),):
        if val <= 0:
            raise ConfigError(f"{src}: {key} = {val!r}: must be > 0 (PX4 rejects a noise-free baro)")


def read_toml(path: str | Path, what: str) -> dict:
    """Parse a TOML file; any failure is one :class:`ConfigError` line naming the file.
    ``what`` names the kind of file in messages ("vehicle config", "mission"). Files over
    :data:`~tiltsil.bounds.MAX_FILE_BYTES` and tables nested deeper than
    :data:`~tiltsil.bounds.MAX_DEPTH` are refused."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)
        if len(raw) > MAX_FILE_BYTES:
            raise ConfigError(f"{p}: larger than {MAX_FILE_BYTES} bytes, not a {what} file")
        text = raw.decode("utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such {what} file") from None
    except IsADirectoryError:
        raise ConfigError(f"{p}: is a directory, expected a {what} file") from None
    except OSError as e:
        raise ConfigError(f"{p}: cannot read ({e.strerror})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: not a text file (expected TOML)") from None
    return parse_toml(text, str(p))


def parse_toml(text: str, source: str) -> dict:
    """``tomllib.loads`` with every failure one :class:`ConfigError` line naming ``source``:
    invalid TOML, nesting deeper than :data:`~tiltsil.bounds.MAX_DEPTH` (tomllib itself
    recurses: 100,000 nested arrays would be a RecursionError), an integer literal over
    Python's 4300-digit conversion limit."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML ({e})") from None
    except RecursionError:
        raise ConfigError(f"{source}: nested deeper than {MAX_DEPTH} tables/arrays") from None
    except ValueError as e:  # "Exceeds the limit (4300 digits) for integer string conversion"
        raise ConfigError(f"{source}: not valid TOML ({str(e)[:80]})") from None
    check_depth(data, source)
    return data


def vehicle_from_bytes(data: bytes, source: str) -> VehicleConfig:
    """A vehicle config from TOML bytes (e.g. a log's ``vehicle.toml`` attachment); any failure is
    one :class:`ConfigError` line naming ``source``."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML ({e})") from None
    return vehicle_from_dict(parse_toml(text, source), source=source)


def load_vehicle(path: str | Path) -> VehicleConfig:
    """Read and validate a vehicle TOML file (see docs/configuration.md).

    ``path`` is a file, or a shipped config named as in the repository (``configs/paper_pil.toml``)
    or bare (``paper_pil``); an existing file wins (:func:`tiltsil.resources.resolve`).
    """
    from tiltsil.resources import resolve

    p = resolve(path, "vehicle config")
    return vehicle_from_dict(read_toml(p, "vehicle config"), source=str(Path(path)))
