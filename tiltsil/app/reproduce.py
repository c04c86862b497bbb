"""``tiltsil reproduce``: the paper end to end -- the envelope report of every shipped vehicle and
every shipped paper flight -- as one Markdown index with plots, MCAP logs and a JSON summary.

This is the README's main job. Each part is the ordinary command's own code
(:func:`allocator.report.build_report`, :func:`missions.runner.fly`); this module only runs
them in turn, shows progress on stderr and writes ``index.md`` (atomically) beside their outputs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from tiltsil.atomic_io import atomic_write_text
from tiltsil.errors import TiltsilError
from tiltsil.paths import check_out_dir

from .headline import PAPER_FLIGHTS as _PAPER
from .headline import headline_markdown, headline_rows

CONFIGS = ("paper_pil", "paper_min_thrust", "inhouse_hw")
MISSIONS = ("pil_beta61", "pil_beta63", "min_thrust_beta90", "hw_exp1_pos40", "hw_exp2_neg40")

#: What the paper reports for each flight (§IV, §V), for the flight table.
PAPER_FLIGHTS = {name: f"{note} ({where})" for name, (_t, where, note) in _PAPER.items()}


def _say(quiet: bool, text: str) -> None:
    if not quiet:
        print(text, file=sys.stderr, flush=True)


def run(out: Path, configs=CONFIGS, missions=MISSIONS, *, quiet: bool = False) -> dict:
    """Run the envelope reports and flights; return the combined summary (also written)."""
    import numpy as np

    from tiltsil.allocator.report import build_report
    from tiltsil.compile_notice import compile_seconds
    from tiltsil.config import load_vehicle
    from tiltsil.missions.runner import fly
    from tiltsil.missions.schema import load_mission

    from tiltsil import signals

    stop_event = signals.active().use_event()  # a flight stops at a tick; elsewhere the deadline
    out.mkdir(parents=True, exist_ok=True)
    result: dict = {"envelope": {}, "flights": {}}
    t0 = time.perf_counter()
    for i, name in enumerate(configs, 1):
        _say(quiet, f"[{i}/{len(configs)}] envelope report: {name}")
        cfg = load_vehicle(name)
        summary, _files = build_report(cfg, out / "envelope" / name)
        result["envelope"][name] = summary
    for i, name in enumerate(missions, 1):
        _say(quiet, f"[{i}/{len(missions)}] flight: {name}")
        mission = load_mission(name)
        res = fly(mission, out / "flights" / name, stop_event=stop_event)
        s = res.summary.to_dict()
        s["mcap"] = str(res.mcap_path.relative_to(out)) if res.mcap_path else None
        s["plots"] = [str(Path(p).relative_to(out)) for p in res.plot_paths]
        # the peak during transients: every sample of the flight, not only the settled windows
        err = res.data["att_err"]
        err = err[np.isfinite(err)]
        s["peak_attitude_error_deg"] = float(err.max()) if err.size else None
        result["flights"][name] = s
    result["wall_time_s"] = time.perf_counter() - t0
    result["compile_s"] = compile_seconds()  # included in wall_time_s; 0 on a warm numba cache
    result["headline"] = headline_rows(result)
    atomic_write_text(out / "summary.json", json.dumps(result, indent=2, default=str))
    atomic_write_text(out / "index.md", _index(result))
    return result


def _num(x, nd=3):
    return "—" if x is None else (f"{x:.{nd}f}" if isinstance(x, float) else str(x))


def _signed(x) -> str:
    if x in ("inf", "-inf"):  # JSON's form of an unbounded margin (chi = inf: no tilt holds the attitude)
        return "−∞" if x == "-inf" else "+∞"
    return "—" if not isinstance(x, (int, float)) else f"{x:+.4f}".replace("-", "−")


def _margins(s: dict) -> str:
    """Pre-flight and in-flight envelope margin, each signed, with where the flight left the envelope."""
    pre, fl = s.get("preflight_margin_min"), s.get("envelope_margin_min")
    txt = f"{_signed(pre)} / {_signed(fl)}"
    if isinstance(fl, (int, float)) and fl < 0:
        txt += " (left the envelope in flight)"
    elif fl == "-inf":
        txt += " (an attitude no tilt can hold)"
    return txt


def _index(r: dict) -> str:
    L = ["# tiltsil: the paper reproduced\n",
         "Seshasayanan, Chaturvedi, Sahoo, *Analysis of Independent Control in Tilt-Rotor Quadrotors*, "
         "IEEE T-ASE (DOI 10.1109/TASE.2025.3644498). Made by `tiltsil reproduce`.\n",
         "## Paper vs tiltsil\n",
         "The paper's printed values beside this run's: what differs and by how much (tiltsil − paper), and whether the "
         "difference is within the acceptance rule of the row.\n",
         headline_markdown(r),
         "## Envelope (§III, §V)\n"]
    for name in r["envelope"]:
        L.append(f"- [`{name}`](envelope/{name}/report.md)")
    if r["flights"]:
        settle = {s.get("attitude_settle_s") for s in r["flights"].values()} - {None}
        settle_txt = ", ".join(f"{x:.1f} s" for x in sorted(settle)) or "its settling time"
        L.append("\n## Flights (§IV, §V)\n")
        L.append("*Attitude error (settled)* is counted only once the attitude reference has been constant for the "
                 f"attitude loop's settling time ({settle_txt}, from Table II's gains); *peak attitude error* is the "
                 "largest error over the whole flight, transients included (at an attitude step it is the "
                 "step itself, during a ramp the lag behind it). "
                 "Position error (settled) is counted after each waypoint is reached.\n")
        L.append("*Independence* (the paper's claim; `logs/transit_figures.py`): in a *held-attitude move* (a goto flown "
                 "while the attitude reference stays as it was) the altitude and cross-track deviation from the straight "
                 "path between the waypoints, and the attitude error; while an *attitude step or ramp* is flown (until "
                 "the settling time after it) the position's distance from its path. A *tracked* verdict needs the "
                 "held-move altitude and cross-track within the mission's bounds (default 0.3 m). *Envelope margin* is "
                 "F_max/(m g) − χ(roll, pitch): pre-flight over the commanded attitudes, in flight over the attitudes flown "
                 "(negative: outside the envelope).\n")
        L.append("| mission | verdict | held-attitude move: altitude / cross-track off path [m] | attitude error in the move "
                 "[deg] | position off path during attitude step/ramp [m] | overshoot [% (m)] | settling [s] | attitude "
                 "error, settled / peak [deg] | position error, settled [m] | envelope margin, pre-flight / in flight | "
                 "peak thrust / limit | time at limit [s] | paper |")
        L.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for name, s in r["flights"].items():
            L.append(
                f"| [{name}](flights/{name}/) | **{s.get('verdict')}** | "
                f"{_num(s.get('held_move_altitude_dev_max_m'), 2)} / {_num(s.get('held_move_cross_track_max_m'), 2)} | "
                f"{_num(s.get('held_move_attitude_dev_max_deg'), 2)} | {_num(s.get('attitude_manoeuvre_position_dev_max_m'), 2)} | "
                f"{_num(s.get('overshoot_max_pct'), 1)} ({_num(s.get('overshoot_max_m'), 2)}) | {_num(s.get('settling_time_max_s'), 1)} | "
                f"{_num(s.get('max_attitude_error_deg'), 2)} / {_num(s.get('peak_attitude_error_deg'), 2)} | "
                f"{_num(s.get('max_position_error_m'), 3)} | {_margins(s)} | {_num(s.get('max_thrust_ratio'), 3)} | "
                f"{_num(s.get('saturated_s'), 2)} | {PAPER_FLIGHTS.get(name, '')} |"
            )
        L.append("\nPlots (attitude, tilt and attitude error, position, rotor thrust-to-weight and tilt) and the MCAP "
                 "log of each flight are in its folder; open the `.mcap` in Foxglove.\n")
    L.append(f"Wall time {r['wall_time_s']:.0f} s"
             + (f", of which {r['compile_s']:.0f} s compiling kernels (first run only)" if r.get("compile_s") else "")
             + ".\n")
    return "\n".join(L) + "\n"


def _cmd(args) -> int:
    configs = tuple(args.configs.split(",")) if args.configs else CONFIGS
    missions = () if args.no_flights else (tuple(args.missions.split(",")) if args.missions else MISSIONS)
    from tiltsil.resources import shipped_names

    for flag, kind, names in (("--configs", "vehicle config", configs), ("--missions", "mission", missions)):
        known = shipped_names(kind)
        for n in names:
            if n not in known:
                raise TiltsilError(f"{flag}: {n!r} is not a shipped {kind} (shipped: {', '.join(known)})")
    out = check_out_dir(args.out)
    r = run(out, configs, missions, quiet=args.json)
    if args.json:
        print(json.dumps(r, default=str))
    else:
        extra = f", {r['compile_s']:.0f} s of it compiling kernels" if r.get("compile_s") else ""
        print(f"wrote {out / 'index.md'} ({r['wall_time_s']:.0f} s{extra})")
        for name, s in r["flights"].items():
            print(f"  {name:20s} {s.get('verdict'):12s} attitude error {_num(s.get('max_attitude_error_deg'), 2)} deg, "
                  f"held-move altitude {_num(s.get('held_move_altitude_dev_max_m'), 2)} m, "
                  f"overshoot {_num(s.get('overshoot_max_pct'), 0)} %, peak thrust {_num(s.get('max_thrust_ratio'), 3)}")
    return 0


def register(subparsers) -> None:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "reproduce",
        help="the paper end to end: envelope reports and paper flights, one index",
        description="Run `tiltsil envelope report` for every shipped vehicle and `tiltsil fly` for every "
        "paper mission; write OUT/index.md, OUT/summary.json, the reports, plots and MCAP logs.",
    )
    p.add_argument("--out", default="tiltsil-runs/paper", help="output folder (default: %(default)s)")
    p.add_argument("--configs", help=f"comma-separated subset of {','.join(CONFIGS)}")
    p.add_argument("--missions", help=f"comma-separated subset of {','.join(MISSIONS)}")
    p.add_argument("--no-flights", action="store_true", help="envelope reports only")
    p.add_argument("--json", action="store_true", help="print one JSON object (the summary) on stdout")
    p.set_defaults(func=_cmd)
