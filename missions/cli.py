"""``tiltsil fly`` and ``tiltsil replay``."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from tiltsil import argtypes, signals
from tiltsil.paths import check_out_dir


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fly",
        help="fly a mission file in-process (simulator + controller), faster than real time",
        description="Fly MISSION.toml with the built-in simulator and the paper's controller; "
        "writes <out>/<name>.mcap (Foxglove), PNG plots and prints a summary.",
    )
    p.add_argument("mission", help="mission TOML file (see missions/paper/*.toml)")
    p.add_argument("--out", default=None, help="output directory (default: tiltsil-runs/<mission name>)")
    p.add_argument("--json", action="store_true", help="print one JSON object (summary) on stdout, nothing else")
    p.add_argument("--seed", type=argtypes.seed("--seed"), default=None, help="override the mission's seed")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--allocation", choices=("prioritized", "clip"), default=None,
                   help="override the vehicle's allocation policy (controller.allocation; docs/flying.md)")
    p.set_defaults(func=_fly)

    r = subparsers.add_parser("replay", help="summarise a flight log (MCAP) and re-make its plots")
    r.add_argument("log", help="<name>.mcap written by 'tiltsil fly'")
    r.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    r.add_argument("--out", default=None, help="where to write the plots (default: next to the log)")
    r.add_argument("--no-plots", action="store_true")
    r.set_defaults(func=_replay)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    return str(v)


def _fly(args) -> int:
    from .runner import fly
    from .schema import load_mission

    mission = load_mission(args.mission, seed=args.seed)
    if getattr(args, "allocation", None):
        import dataclasses

        v = mission.vehicle
        v = dataclasses.replace(v, controller=dataclasses.replace(v.controller, allocation=args.allocation))
        mission = dataclasses.replace(mission, vehicle=v)
    out = Path(args.out) if args.out else Path("tiltsil-runs") / mission.name
    check_out_dir(out)
    stop_event = signals.active().use_event()  # the loop stops at a tick; see tiltsil.signals
    err = sys.stderr
    from .precheck import preflight_check

    if not args.json:
        for line in preflight_check(mission).lines():
            print(line, file=err)
    progress_cb, finish = _progress(args.json)
    try:
        res = fly(mission, out, progress=progress_cb, plots=not args.no_plots, stop_event=stop_event)
    finally:
        finish()
    s = res.summary.to_dict()
    if args.json:
        s["preflight"] = res.preflight.to_dict()
        s["mcap"] = str(res.mcap_path) if res.mcap_path else None
        s["plots"] = [str(p) for p in res.plot_paths]
        print(json.dumps(s))
        return 0
    _table(s, res)
    return 0


def _progress(quiet: bool):
    if quiet or not sys.stderr.isatty():
        return None, lambda: None
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    prog = Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.fields[info]}"), TimeElapsedColumn(), transient=True)
    prog.start()
    task = prog.add_task("flying", total=1.0, info="")

    def cb(sim_s: float, limit_s: float, kind: str) -> None:
        prog.update(task, completed=min(1.0, sim_s / limit_s), info=f"t = {sim_s:6.1f} s  step: {kind}")

    return cb, prog.stop


def _table(s: dict, res) -> None:
    from rich.console import Console
    from rich.table import Table

    c = Console()
    t = Table(title=f"{s['mission']} ({s['vehicle']}, seed {s['seed']})")
    t.add_column("figure")
    t.add_column("value", justify="right")
    keys = (
        "verdict",
        "max_attitude_error_deg",
        "max_position_error_m",
        "max_thrust_ratio",
        "max_demand_ratio",
        "saturated_s",
        "envelope_margin_min",
        "preflight_feasible",
        "preflight_feasible_in_wind",
        "preflight_margin_min",
        "preflight_margin_wind_min",
        "flight_time_s",
        "realtime_factor",
        "steps_completed",
    )
    for k in keys:
        t.add_row(k, _fmt(s.get(k)))
    c.print(t)
    for r in s.get("verdict_reasons") or []:
        c.print(f"  not tracked: {r}")
    if res.mcap_path:
        c.print(f"log: {res.mcap_path}")
    for p in res.plot_paths:
        c.print(f"plot: {p}")


def _replay(args) -> int:
    from .replay import replay

    res = replay(args.log, out_dir=args.out, plots=not args.no_plots)
    if args.json:
        res = dict(res)
        res.pop("events", None)
        print(json.dumps(res))
        return 0
    from rich.console import Console

    c = Console()
    c.print(f"[bold]{res['mission']}[/] ({res['vehicle']}): log status {res['status']} {res['status_detail'] or ''}")
    pre = res["preflight"] or {}
    c.print(f"pre-flight: feasible {pre.get('feasible')}, in wind {pre.get('feasible_in_wind')}, margin min {pre.get('margin_min')}")
    for k, v in (res["summary"] or {}).items():
        if k not in ("failures", "verdict_reasons", "timestamp"):
            c.print(f"  {k}: {_fmt(v)}")
    for e in res["events"]:
        c.print(f"  t = {e['time_us'] * 1e-6:7.2f} s  steps[{e['step_index']}] {e['kind']}: {e['event']} {e['detail']}")
    for p in res["plots"]:
        c.print(f"plot: {p}")
    return 0
