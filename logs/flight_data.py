"""Flight data (arrays at the control rate), the per-flight figures and the summary record: the
vocabulary shared by the flight loop (``tiltsil.missions``) and the log readers (``tiltsil.logs``).

The verdict rule that reads these figures is ``tiltsil.missions.verdict``.

Other figures: ``max_thrust_ratio`` = max over time and rotors of the actual rotor thrust
(from the simulated rotor speed) over F_max; ``max_demand_ratio`` = the same for the
allocator's unconstrained demand; ``saturated_s`` = time during which any rotor's commanded
thrust was at >= 99.5 % of F_max or the allocator reported saturation;
``envelope_margin_min`` = min over the flight of ``F_max/(m g) - chi(phi, theta)`` at the
vehicle's current roll and pitch (sampled at 10 Hz while airborne).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

SAT_LEVEL = 0.995

# columns of the control-rate record
FIELDS = {
    "t": 1,
    "pos": 3,
    "pos_sp": 3,
    "vel": 3,
    "euler": 3,
    "euler_ref": 3,
    "att_err": 1,  # deg
    "pos_err": 1,  # m
    "thrust_ratio": 4,  # actual F_i / F_max
    "cmd_ratio": 4,  # commanded F_i / F_max
    "tilt": 4,  # actual tilt deg
    "tilt_cmd": 4,  # deg
    "speed": 4,  # rad/s actual
    "demand": 1,
    "saturated": 1,
    "margin": 1,  # nan where not sampled
    "att_window": 1,
    "pos_window": 1,
    "airborne": 1,
    "step": 1,
    "wrench": 6,
    "achieved": 6,
    "d_force": 3,
    "d_moment": 3,
    # the autopilot's own setpoints as it reports them over MAVLink (nan in-process / when not
    # sent): POSITION_TARGET_LOCAL_NED x, y, z [m, NED]; ATTITUDE_TARGET q as ZYX Euler [rad]
    "ap_pos_sp": 3,
    "ap_euler_sp": 3,
}


def _slices() -> dict[str, slice]:
    out, k = {}, 0
    for name, n in FIELDS.items():
        out[name] = slice(k, k + n)
        k += n
    return out


SLICES = _slices()
WIDTH = sum(FIELDS.values())


class FlightData:
    """Growable 2-D float array, one row per control tick; columns named by :data:`FIELDS`."""

    def __init__(self, capacity: int = 1024):
        self._a = np.full((max(16, capacity), WIDTH), np.nan)
        self.n = 0

    def row(self) -> np.ndarray:
        if self.n == len(self._a):
            self._a = np.concatenate([self._a, np.full_like(self._a, np.nan)])
        r = self._a[self.n]
        self.n += 1
        return r

    def reserve(self, n: int) -> int:
        """Room for ``n`` more rows (the buffer doubles as needed); returns the index of the
        first. Rows are taken by setting :attr:`n` (compiled loops write :attr:`raw`)."""
        while self.n + n > len(self._a):
            self._a = np.concatenate([self._a, np.full_like(self._a, np.nan)])
        return self.n

    def __getitem__(self, name: str) -> np.ndarray:
        a = self._a[: self.n, SLICES[name]]
        return a[:, 0] if FIELDS[name] == 1 else a

    @property
    def array(self) -> np.ndarray:
        return self._a[: self.n]

    @property
    def raw(self) -> np.ndarray:
        """The whole buffer (rows >= n are unused)."""
        return self._a

    @classmethod
    def from_array(cls, a: np.ndarray) -> "FlightData":
        d = cls(len(a))
        d._a[: len(a)] = a
        d.n = len(a)
        return d


@dataclass
class Summary:
    mission: str
    vehicle: str
    seed: int
    verdict: str
    verdict_reasons: list
    max_attitude_error_deg: float
    max_position_error_m: float
    max_thrust_ratio: float
    max_demand_ratio: float
    saturated_s: float
    envelope_margin_min: float
    preflight_feasible: bool
    preflight_feasible_in_wind: bool
    preflight_margin_min: float
    preflight_margin_wind_min: float
    flight_time_s: float
    wall_time_s: float
    realtime_factor: float
    steps_completed: int
    steps_total: int
    failures: list
    attitude_settle_s: float = float("nan")  # how long a reference was constant before its error counted
    # ---- estimation (ekf15): what the controller flew on; with "ekf", the estimate's errors
    # against the truth once the filter was ready (deg, m, m/s) and its fusion/rejection counts
    estimator: str = ""  # "" where the flight path does not know (a MAVLink flight of another autopilot)
    est_attitude_rms_deg: float = float("nan")
    est_attitude_max_deg: float = float("nan")
    est_position_rms_m: float = float("nan")
    est_position_max_m: float = float("nan")
    est_velocity_rms_m_s: float = float("nan")
    est_velocity_max_m_s: float = float("nan")
    ekf_counts: dict = field(default_factory=dict)
    ekf_ready: bool = False
    # transit and independence figures (logs.transit_figures; nan: no such rows / mission unknown)
    held_move_altitude_dev_max_m: float = float("nan")
    held_move_cross_track_max_m: float = float("nan")
    held_move_attitude_dev_max_deg: float = float("nan")
    held_move_s: float = 0.0
    attitude_manoeuvre_position_dev_max_m: float = float("nan")
    attitude_manoeuvre_s: float = 0.0
    overshoot_max_m: float = float("nan")
    overshoot_max_pct: float = float("nan")
    settling_time_max_s: float = float("nan")
    path_deviation_max_m: float = float("nan")
    waypoints: list = field(default_factory=list)  # per waypoint: logs.transit_figures

    def to_dict(self) -> dict:
        return _json_safe(dict(self.__dict__))


def _json_safe(v):
    """nan -> None, +-inf -> "inf"/"-inf" (JSON has no nan/inf), through lists and dicts."""
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    return v


def _nanmax(x: np.ndarray) -> float:
    x = x[~np.isnan(x)]  # +inf (an unbounded demand) counts
    return float(x.max()) if x.size else float("nan")


def _nanmin(x: np.ndarray) -> float:
    x = x[~np.isnan(x)]  # -inf (an attitude the tilt limits cannot hold at all) counts
    return float(x.min()) if x.size else float("nan")


def flight_figures(data: FlightData, control_period_s: float, segments=None, settle_s: float = float("nan"),
                   attitude_commanded: bool = True) -> dict:
    """The per-flight numbers the verdict needs, from the recorded arrays; with the mission's
    position ``segments`` (:class:`logs.transit_figures.PathSegment`) also the transit and
    independence figures of :func:`logs.transit_figures.transit_figures` (``settle_s``: how
    long after its last change the attitude reference counts as manoeuvring [s])."""
    from .transit_figures import empty_figures, transit_figures

    att_w = data["att_window"] > 0.5
    pos_w = data["pos_window"] > 0.5
    att = data["att_err"]
    pe = data["pos_err"]
    sat = data["saturated"] > 0.5
    fig = {
        "max_attitude_error_deg": _nanmax(att[att_w]) if att_w.any() else float("nan"),
        "max_position_error_m": _nanmax(pe[pos_w]) if pos_w.any() else float("nan"),
        "max_thrust_ratio": _nanmax(data["thrust_ratio"].ravel()),
        "max_demand_ratio": _nanmax(data["demand"]),
        "saturated_s": float(sat.sum()) * control_period_s,
        "envelope_margin_min": _nanmin(data["margin"]),
    }
    if segments is None:
        fig.update(empty_figures())
    else:
        fig.update(transit_figures(data, segments, settle_s, control_period_s, attitude_commanded))
    return fig
