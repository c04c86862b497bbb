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

CONFIGS = ("paper_pil", "paper_min_thrust", "inhouse_hw")
MISSIONS = ("pil_beta61", "pil_beta63", "min_thrust_beta90", "hw_exp1_pos40", "hw_exp2_neg40")

#: What the paper reports for each flight (§IV, §V).
PAPER_FLIGHTS = {
    "pil_beta61": "tracked (Figs. 7-9; F3, F4 reach the limit during the move)",
    "pil_beta63": "not tracked (Fig. 10)",
    "min_thrust_beta90": "tracked (Figs. 11-13)",
    "hw_exp1_pos40": "tracked on hardware at +40 deg in ~1 m/s wind (Figs. 17-19)",
    "hw_exp2_neg40": "tracked on hardware at -40 deg in ~1 m/s wind (Figs. 20-22)",
}


def _say(quiet: bool, text: str) -> None:
    if not quiet:
        print(text, file=sys.stderr, flush=True)


def run(out: Path, configs=CONFIGS, missions=MISSIONS, *, quiet: bool = False) -> dict:
    """Run the envelope reports and flights; return the combined summary (also written)."""
    from tiltsil.allocator.report import build_report
    from tiltsil.missions.runner import fly
    from tiltsil.missions.schema import load_mission

    from tiltsil.config import load_vehicle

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
        s["preflight_feasible"] = res.preflight.to_dict().get("feasible")
        s["mcap"] = str(res.mcap_path.relative_to(out)) if res.mcap_path else None
        s["plots"] = [str(Path(p).relative_to(out)) for p in res.plot_paths]
        result["flights"][name] = s
    result["wall_time_s"] = time.perf_counter() - t0
    atomic_write_text(out / "summary.json", json.dumps(result, indent=2, default=str))
    atomic_write_text(out / "index.md", _index(result))
    return result


def _num(x, nd=3):
    return "—" if x is None else (f"{x:.{nd}f}" if isinstance(x, float) else str(x))


def _index(r: dict) -> str:
    L = ["# tiltsil: the paper reproduced\n",
         "Seshasayanan, Chaturvedi, Sahoo, *Analysis of Independent Control in Tilt-Rotor Quadrotors*, "
         "IEEE T-ASE (DOI 10.1109/TASE.2025.3644498). Made by `tiltsil reproduce`.\n",
         "## Envelope (§III, §V)\n"]
    for name, s in r["envelope"].items():
        L.append(f"- [`{name}`](envelope/{name}/report.md)")
    L.append("\n## Flights (§IV, §V)\n")
    L.append("| mission | pre-flight in envelope | verdict | max attitude error [deg] | max position error [m] "
             "| peak thrust / limit | time at limit [s] | paper |")
    L.append("|---|---|---|---|---|---|---|---|")
    for name, s in r["flights"].items():
        L.append(
            f"| [{name}](flights/{name}/) | {s.get('preflight_feasible')} | **{s.get('verdict')}** | "
            f"{_num(s.get('max_attitude_error_deg'), 2)} | {_num(s.get('max_position_error_m'), 3)} | "
            f"{_num(s.get('max_thrust_ratio'), 3)} | {_num(s.get('saturated_s'), 2)} | {PAPER_FLIGHTS.get(name, '')} |"
        )
    L.append("\nPlots (attitude, position, rotor thrust-to-weight and tilt) and the MCAP log of each flight are in "
             "its folder; open the `.mcap` in Foxglove. Where a figure differs from the paper, the README's "
             "*Paper vs tiltsil* section gives the reason.\n")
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
        print(f"wrote {out / 'index.md'} ({r['wall_time_s']:.0f} s)")
        for name, s in r["flights"].items():
            print(f"  {name:20s} {s.get('verdict'):12s} attitude error {_num(s.get('max_attitude_error_deg'), 2)} deg, "
                  f"peak thrust {_num(s.get('max_thrust_ratio'), 3)}")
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
