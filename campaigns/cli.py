"""``tiltsil campaign run CAMPAIGN.toml``: Monte Carlo missions and design sweeps on Dask."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser("campaign", help="many flights or envelope solves on Dask (Monte Carlo, design sweeps)",
                              description="Campaigns: a base mission or vehicle, axes and a design; run on Dask distributed.")
    sub = p.add_subparsers(dest="campaign_command", metavar="SUBCOMMAND")
    sub.required = True
    r = sub.add_parser("run", help="run (or resume) a campaign file",
                       description="Run CAMPAIGN.toml (see campaigns/paper/*.toml): one row per case in <out>/results.parquet, "
                       "summary.md and PNG plots. A re-run skips finished cases; Ctrl-C keeps them.")
    r.add_argument("campaign", help="campaign TOML file, or a shipped name (beta_sweep, wind_61, hw_design)")
    r.add_argument("--out", default=None, help="output directory (default: tiltsil-campaigns/<name>)")
    r.add_argument("--scheduler", default=None, help="address of an existing Dask scheduler, e.g. tcp://HOST:8786 "
                   "(default: an embedded local cluster)")
    r.add_argument("--workers", type=int, default=None, help="local cluster: worker processes (default: one per core)")
    r.add_argument("--retry-failed", action="store_true", help="re-run cases recorded as error/timeout")
    r.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    r.add_argument("--vehicle", default=None, metavar="VEHICLE.toml",
                   help="fly (or solve) every case on this vehicle config instead of the campaign's / mission's")
    r.add_argument("--json", action="store_true", help="print one JSON object on stdout, nothing else")
    r.set_defaults(func=_run)


def _progress(enabled: bool, total: int, skipped: int):
    if not enabled:
        return (lambda row, st: None), (lambda: None)
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    prog = Progress(TextColumn("[bold]cases"), BarColumn(), MofNCompleteColumn(), TextColumn("failed {task.fields[failed]}"),
                    TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                    console=Console(stderr=True), transient=False)
    prog.start()
    task = prog.add_task("cases", total=total, completed=skipped, failed=0, rate="")
    t0 = time.perf_counter()

    def cb(row, st) -> None:
        dt = time.perf_counter() - t0
        prog.update(task, completed=st.skipped + st.done, failed=st.failed, rate=f"{st.done / dt:.2f}/s" if dt > 0 else "")

    return cb, prog.stop


def _run(args) -> int:
    from tiltsil.errors import TiltsilError

    from .engine import finished_rows, merge_results, open_client, run_cases
    from .report import write_outputs
    from .spec import load_campaign

    from .cases import build_inputs

    c = load_campaign(args.campaign, vehicle=args.vehicle)
    for case in c.cases[:1]:  # fail early (exit 2) on an override the schemas reject
        build_inputs(case)
    if args.workers is not None and args.workers < 1:
        raise TiltsilError(f"--workers = {args.workers}: expected >= 1")
    out = Path(args.out) if args.out else Path("tiltsil-campaigns") / c.name
    err = sys.stderr
    if not args.json:
        print(f"campaign {c.name}: {len(c.cases)} {c.kind} cases ({c.design}) -> {out}", file=err)
    try:
        client, cluster = open_client(args.scheduler, args.workers)
    except OSError as e:
        raise TiltsilError(f"--scheduler {args.scheduler}: cannot connect ({e})") from None
    cb, stop = _progress(not args.json and err.isatty(), len(c.cases), 0)

    # SIGINT / SIGTERM: tiltsil.signals raises KeyboardInterrupt here (finished cases are kept:
    # run_cases writes them); the exit code names the signal (130 / 143)
    try:
        stats = run_cases(c.cases, out, client=client, retry_failed=args.retry_failed, on_row=cb)
    finally:
        stop()
        client.close()
        if cluster is not None:
            cluster.close()
    merged = merge_results(out)
    rows = finished_rows(out)
    keys = {x.key for x in c.cases}
    rows = [r for r in rows if r["key"] in keys]
    rep = write_outputs(c, rows, out, stats, plots=not args.no_plots)
    res = {"campaign": c.name, "source": c.source, "kind": c.kind, "cases": len(c.cases), "finished": len(rows), "ran": stats.done,
           "skipped": stats.skipped, "failed": stats.failed, "wall_s": stats.wall_s, "workers": stats.workers, "interrupted": stats.interrupted,
           "results": str(merged), **rep}
    if args.json:
        print(json.dumps(res))
    else:
        print(f"{stats.done} cases run ({stats.failed} failed), {stats.skipped} skipped, in {stats.wall_s:.1f} s on {stats.workers} workers",
              file=err)
        print(f"results: {merged}\nsummary: {rep['summary']}", file=err)
    if stats.interrupted:
        from tiltsil import signals

        return signals.active().exit_code or 130
    return 0
