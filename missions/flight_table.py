"""The flight table that ``tiltsil fly`` and ``tiltsil mission run`` print (rich, to stdout): the
verdict, the settled-state figures, the independence figures (the paper's claim,
:mod:`logs.transit_figures`) and one row per waypoint (transit and settled state)."""

from __future__ import annotations

import math

#: (summary key, label with unit); "" as key: a section heading
FLIGHT_ROWS = (
    ("verdict", "verdict"),
    ("", "settled state"),
    ("max_attitude_error_deg", "attitude error after the reference settled [deg]"),
    ("max_position_error_m", "position error after reaching a waypoint [m]"),
    ("", "independence (the paper's claim)"),
    ("held_move_altitude_dev_max_m", "held-attitude move: altitude off the path [m]"),
    ("held_move_cross_track_max_m", "held-attitude move: cross-track off the path [m]"),
    ("held_move_attitude_dev_max_deg", "held-attitude move: attitude error [deg]"),
    ("held_move_s", "held-attitude moves: time [s]"),
    ("attitude_manoeuvre_position_dev_max_m", "attitude step/ramp: position off the path [m]"),
    ("attitude_manoeuvre_s", "attitude steps/ramps + settle time: time [s]"),
    ("", "transit (worst waypoint)"),
    ("overshoot_max_m", "overshoot [m]"),
    ("overshoot_max_pct", "overshoot [% of the move]"),
    ("settling_time_max_s", "settling time into the waypoint tolerance [s]"),
    ("path_deviation_max_m", "deviation from the straight path in transit [m]"),
    ("", "actuators and envelope"),
    ("max_thrust_ratio", "peak rotor thrust / F_max"),
    ("max_demand_ratio", "peak allocator demand / F_max"),
    ("saturated_s", "time at the thrust limit [s]"),
    ("envelope_margin_min", "in-flight envelope margin F_max/mg - chi, min"),
    ("preflight_margin_min", "pre-flight envelope margin, min"),
    ("preflight_margin_wind_min", "pre-flight envelope margin in the design wind, min"),
    ("", "flight"),
    ("flight_time_s", "flight time [s]"),
    ("realtime_factor", "real-time factor"),
    ("steps_completed", "steps completed"),
)

WAYPOINT_COLUMNS = (
    ("step", "step"), ("kind", "kind"), ("distance_m", "move m"), ("overshoot_m", "over- shoot m"), ("overshoot_pct", "%"),
    ("settling_time_s", "settle s"), ("transit_path_deviation_max_m", "off path m"), ("transit_altitude_dev_max_m", "alti- tude m"),
    ("transit_cross_track_max_m", "cross- track m"), ("settled_error_max_m", "settled error m"),
)


def fmt(v, digits: int = 4) -> str:
    """A figure as the table shows it (None: no such rows in this flight)."""
    if v is None:
        return "—"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, float):
        return f"{v:.{digits}g}" if math.isfinite(v) else ("—" if math.isnan(v) else str(v))
    return str(v)


def print_flight_table(summary: dict, title: str, extra: tuple = ()) -> None:
    """The table of :data:`FLIGHT_ROWS` (plus ``extra`` (key, label) rows first), the waypoint
    table and the verdict's reasons, on stdout."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    c = Console()
    t = Table(title=title)
    t.add_column("figure")
    t.add_column("value", justify="right")
    for k, label in tuple(extra) + FLIGHT_ROWS:
        if not k:
            t.add_row(f"[bold]{escape(label)}[/]", "")
        else:
            t.add_row(escape(label), fmt(summary.get(k)))
    c.print(t)
    wps = summary.get("waypoints") or []
    if wps:
        w = Table(title="waypoints: transit (move, overshoot, settling, off the straight path), then settled")
        for _, label in WAYPOINT_COLUMNS:
            w.add_column(label, justify="right")
        for wp in wps:
            w.add_row(*(fmt(wp.get(k), 3) for k, _ in WAYPOINT_COLUMNS))
        c.print(w)
    for r in summary.get("verdict_reasons") or []:
        c.print(f"  not tracked: {r}")
