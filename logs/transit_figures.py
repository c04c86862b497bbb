"""Transit and independence figures of a flight: what happens *between* waypoints.

The paper's claim (§I, §IV) is independent control: the vehicle holds an attitude while its
position moves, and moves its attitude while the position holds. The settled-state figures of
:func:`logs.flight_data.flight_figures` (attitude error after the reference settled, position
error after a waypoint was reached) cannot show that; these do.

Input: the flight's rows (:class:`logs.flight_data.FlightData`: ``t``, ``pos``, ``euler_ref``,
``att_err``, ``step``) and its position segments (:class:`PathSegment`, one per position step
of the mission, built by the mission layer, :func:`missions.verdict.path_segments`): the rows
of a segment are those whose ``step`` column is its step index.

Geometry of a row at position p [m, NED] in a segment from a to b (d = b - a, L = |d|,
u = d / L): along-track s = (p - a) . u, perpendicular deviation e = (p - a) - s u;
*altitude deviation* = |e_z| (the vertical part of e), *cross-track* = |(e_x, e_y)|,
*path deviation* = |e|. For a segment of zero length (a hold) e = p - b. *Distance to the
path* = |p - (a + clamp(s, 0, L) u)| (the closed segment; a hold: |p - b|).

Per waypoint (a ``takeoff`` or ``goto`` segment, its *transit*, plus the ``hold`` segments
after it at the same target, its *settled* state):

* ``overshoot_m`` = max(0, max s - L) over transit and settled rows; ``overshoot_pct`` =
  100 overshoot / L;
* ``settling_time_s``: from the step's start to the first row after which |p - b| stays
  within the step's ``tolerance_m`` up to the window's end (transit + settled + the next row);
  inf if it is outside at the end;
* ``transit_path_deviation_max_m``, ``transit_altitude_dev_max_m``,
  ``transit_cross_track_max_m``: the largest |e|, |e_z|, |e_xy| over the transit rows;
* ``settled_error_max_m``: the largest |p - b| over the settled rows (nan without a hold).

Independence figures (flight-wide; nan when no row qualifies, with the seconds that did):

* the *attitude reference* changes on a row when ``euler_ref`` differs from the previous row
  (on the first row: from level, 0/0/0); an *attitude manoeuvre* (a step or an eq. (57) ramp)
  lasts from a change until ``settle_s`` after the last change;
* a *held-attitude move*: the airborne transit rows of a ``goto`` on which the reference has
  not changed since the row before the goto started;
* ``held_move_altitude_dev_max_m``, ``held_move_cross_track_max_m``: the largest altitude and
  cross-track deviation on held-attitude move rows; ``held_move_attitude_dev_max_deg``: the
  largest attitude error (``att_err``: angle between the vehicle's and the reference attitude)
  on them; ``held_move_s``: their duration;
* ``attitude_manoeuvre_position_dev_max_m``: the largest distance to the path of the row's
  segment (any position step; a hold after a waypoint at its target: that waypoint's path, so
  that still arriving along it after it counted as reached is no departure) on
  attitude-manoeuvre rows; ``attitude_manoeuvre_s``: their duration.

Flight-wide waypoint figures: ``overshoot_max_m``/``overshoot_max_pct`` (over waypoints longer
than their tolerance), ``settling_time_max_s``, ``path_deviation_max_m`` (largest transit
path deviation of a waypoint).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: flight-wide keys this module adds to the summary, with their units in the names
KEYS = (
    "held_move_altitude_dev_max_m",
    "held_move_cross_track_max_m",
    "held_move_attitude_dev_max_deg",
    "held_move_s",
    "attitude_manoeuvre_position_dev_max_m",
    "attitude_manoeuvre_s",
    "overshoot_max_m",
    "overshoot_max_pct",
    "settling_time_max_s",
    "path_deviation_max_m",
)
MOVES = ("takeoff", "goto")


@dataclass(frozen=True)
class PathSegment:
    """One position step's straight path: rows with ``step == step`` fly from ``start_ned`` to
    ``end_ned`` [m, NED]; ``kind`` is the mission step kind (takeoff, goto, hold, land)."""

    step: int
    kind: str
    start_ned: tuple[float, float, float]
    end_ned: tuple[float, float, float]
    tolerance_m: float = 0.3

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.subtract(self.end_ned, self.start_ned)))


def path_geometry(pos: np.ndarray, start, end) -> dict[str, np.ndarray]:
    """Per row of ``pos`` (n, 3): along-track ``s`` [m], ``altitude`` |e_z|, ``cross_track``
    |e_xy|, ``deviation`` |e| and ``distance`` to the closed segment [m] (module docstring)."""
    a = np.asarray(start, float)
    b = np.asarray(end, float)
    d = b - a
    L = float(np.linalg.norm(d))
    if L > 1e-9:
        u = d / L
        rel = pos - a
        s = rel @ u
        e = rel - s[:, None] * u
        dist = np.linalg.norm(pos - (a + np.clip(s, 0.0, L)[:, None] * u), axis=1)
    else:
        s = np.zeros(len(pos))
        e = pos - b
        dist = np.linalg.norm(e, axis=1)
    return {"s": s, "altitude": np.abs(e[:, 2]), "cross_track": np.hypot(e[:, 0], e[:, 1]), "deviation": np.linalg.norm(e, axis=1),
            "distance": dist, "length": L}


def _max(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(x.max()) if x.size else float("nan")


def reference_changes(euler_ref: np.ndarray) -> np.ndarray:
    """Boolean per row: the attitude reference differs from the previous row's (row 0: from level)."""
    n = len(euler_ref)
    chg = np.zeros(n, dtype=bool)
    if n:
        chg[0] = bool(np.any(euler_ref[0] != 0.0))
        chg[1:] = np.any(euler_ref[1:] != euler_ref[:-1], axis=1)
    return chg


def transit_figures(data, segments, settle_s: float, period_s: float, attitude_commanded: bool = True) -> dict:
    """The figures of the module docstring: the flat :data:`KEYS` plus ``waypoints`` (a list of
    per-waypoint dicts). ``period_s``: the row period [s] (durations); ``attitude_commanded``
    False (an autopilot without full pose): no held-attitude move (those figures nan)."""
    t = data["t"]
    pos = data["pos"]
    step = data["step"]
    att = data["att_err"]
    air = data["airborne"]
    airborne = None if not np.isfinite(air).any() else air > 0.5
    n = len(t)
    chg = reference_changes(data["euler_ref"])
    idx = np.where(chg, np.arange(n), -1)
    last_change = np.maximum.accumulate(idx) if n else idx
    manoeuvre = np.zeros(n, dtype=bool)
    has = last_change >= 0
    manoeuvre[has] = t[has] - t[last_change[has]] < settle_s
    held_alt, held_xt, held_att, held_n = [], [], [], 0
    man_dist, man_n = [], 0
    waypoints: list[dict] = []
    open_wp = None  # (segment, transit rows, settled rows list)

    def close(wp):
        if wp is None:
            return
        seg, tr, settled = wp
        rows = np.concatenate([tr] + settled) if settled else tr
        if not len(rows):
            return
        g = path_geometry(pos[rows], seg.start_ned, seg.end_ned)
        L = g["length"]
        k = len(tr)
        over = max(0.0, float(np.nanmax(g["s"])) - L) if L > 1e-9 else 0.0
        nxt = rows[-1] + 1
        win = np.append(rows, nxt) if nxt < n else rows
        err = np.linalg.norm(pos[win] - np.asarray(seg.end_ned), axis=1)
        out = np.flatnonzero(~(err <= seg.tolerance_m))
        if not len(out):
            settle = 0.0
        elif out[-1] == len(win) - 1:
            settle = math.inf
        else:
            settle = float(t[win[out[-1] + 1]] - t[win[0]])
        srows = np.concatenate(settled) if settled else np.zeros(0, dtype=int)
        waypoints.append({
            "step": seg.step, "kind": seg.kind, "target_ned_m": [float(v) for v in seg.end_ned], "distance_m": L,
            "transit_s": float(k) * period_s,
            "overshoot_m": over, "overshoot_pct": 100.0 * over / L if L > 1e-9 else float("nan"),
            "settling_time_s": settle,
            "transit_path_deviation_max_m": _max(g["deviation"][:k]),
            "transit_altitude_dev_max_m": _max(g["altitude"][:k]),
            "transit_cross_track_max_m": _max(g["cross_track"][:k]),
            "settled_error_max_m": _max(np.linalg.norm(pos[srows] - np.asarray(seg.end_ned), axis=1)) if len(srows) else float("nan"),
        })

    for seg in segments:
        rows = np.flatnonzero(step == seg.step)
        if seg.kind in MOVES:
            close(open_wp)
            open_wp = (seg, rows, [])
        elif seg.kind == "hold" and open_wp is not None and tuple(seg.end_ned) == tuple(open_wp[0].end_ned):
            open_wp[2].append(rows)
        else:
            close(open_wp)
            open_wp = None
        if not len(rows):
            continue
        # a hold after a waypoint keeps that waypoint's path: lag still short of it along the path
        # (reached within tolerance, still arriving) is not a departure from it
        path = open_wp[0] if seg.kind == "hold" and open_wp is not None else seg
        g = path_geometry(pos[rows], path.start_ned, path.end_ned)
        m = manoeuvre[rows]
        if m.any():
            man_dist.append(g["distance"][m])
            man_n += int(m.sum())
        if seg.kind == "goto" and attitude_commanded:
            # (airborne: over MAVLink the step index follows the autopilot's progress messages,
            # which can lag a touchdown; a row on the ground is no move)
            held = (last_change[rows] < rows[0]) & (airborne[rows] if airborne is not None else True)
            if held.any():
                held_alt.append(g["altitude"][held])
                held_xt.append(g["cross_track"][held])
                held_att.append(att[rows][held])
                held_n += int(held.sum())
    close(open_wp)

    def cat_max(parts):
        return _max(np.concatenate(parts)) if parts else float("nan")

    moves = [w for w in waypoints if w["distance_m"] > 0]
    long_moves = [w for w in waypoints if w["distance_m"] > _tol_of(segments, w["step"])]
    fig = {
        "held_move_altitude_dev_max_m": cat_max(held_alt),
        "held_move_cross_track_max_m": cat_max(held_xt),
        "held_move_attitude_dev_max_deg": cat_max(held_att),
        "held_move_s": held_n * period_s,
        "attitude_manoeuvre_position_dev_max_m": cat_max(man_dist),
        "attitude_manoeuvre_s": man_n * period_s,
        "overshoot_max_m": max((w["overshoot_m"] for w in long_moves), default=float("nan")),
        "overshoot_max_pct": max((w["overshoot_pct"] for w in long_moves), default=float("nan")),
        "settling_time_max_s": max((w["settling_time_s"] for w in moves), default=float("nan")),
        "path_deviation_max_m": _max(np.array([w["transit_path_deviation_max_m"] for w in moves], float)) if moves else float("nan"),
        "waypoints": waypoints,
    }
    return fig


def _tol_of(segments, step: int) -> float:
    for s in segments:
        if s.step == step:
            return s.tolerance_m
    return 0.0


def empty_figures() -> dict:
    """The keys with no segments known (a log without its mission): nan, no waypoints."""
    d = {k: float("nan") for k in KEYS}
    d["waypoints"] = []
    return d
