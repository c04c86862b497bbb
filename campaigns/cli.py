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
    r.add_argument("--max-cases", type=_max_cases, default=None, metavar="N",
                   help="allow a campaign of up to N cases (default: refuse more than 100,000; see docs/campaigns.md)")
    r.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    r.add_argument("--vehicle", default=None, metavar="VEHICLE.toml",
                   help="fly (or solve) every case on this vehicle config instead of the campaign's / mission's")
    r.add_argument("--json", action="store_true", help="print one JSON object on stdout, nothing else")
    r.set_defaults(func=_run)


def _max_cases(text: str) -> int:
    import argparse

    from .spec import HARD_MAX_CASES

    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--max-cases = {text!r}: expected an integer") from None
    if not 1 <= n <= HARD_MAX_CASES:
        raise argparse.ArgumentTypeError(f"--max-cases = {text}: expected 1..{HARD_MAX_CASES}")
    return n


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

    from .cases import build_inputs
    from .engine import RunStats, finished_rows, merge_results, open_client, run_cases, todo_count
    from .report import write_outputs
    from .spec import MAX_CASES, check_axes, load_campaign

    c = load_campaign(args.campaign, max_cases=args.max_cases or MAX_CASES, vehicle=args.vehicle)  # refuses beyond the maximum, stating the count
    check_axes(c, build_inputs)  # every axis's extreme values through the schemas: exit 2 before anything runs
    if args.workers is not None and args.workers < 1:
        raise TiltsilError(f"--workers = {args.workers}: expected >= 1")
    out = Path(args.out) if args.out else Path("tiltsil-campaigns") / c.name
    err = sys.stderr
    have = finished_rows(out)
    keys = {x.key for x in c.cases}  # one pass over the (lazy) cases
    todo, done_before = todo_count(keys, out, args.retry_failed, have)
    if not args.json:
        print(f"campaign {c.name}: {len(c.cases):,} {c.kind} cases ({c.design}), {todo:,} to run, {done_before:,} finished -> {out}",
              file=err)
    if todo == 0:  # a resume with nothing left: no cluster at all
        stats = RunStats(total=len(c.cases), skipped=len(c.cases))
    else:
        stats = _run_on_cluster(args, c, out, err, done_before, run_cases, open_client)
    if todo:
        have = finished_rows(out)
    merged = merge_results(out, have)
    rows = [r for r in have if r["key"] in keys]
    plots = [] if args.no_plots or todo else _fresh_plots(out, merged, c.source, bool(c.heatmap))
    rep = write_outputs(c, rows, out, stats, plots=not args.no_plots and not plots)
    if plots:  # a resume with nothing run: the PNGs are newer than the results and the file, keep them
        rep["plots"] = plots
    failed = [r for r in rows if r.get("status") != "ok"]
    res = {"campaign": c.name, "source": c.source, "kind": c.kind, "cases": len(c.cases), "finished": len(rows), "ran": stats.done,
           "skipped": stats.skipped, "failed": stats.failed, "failed_total": len(failed), "wall_s": stats.wall_s, "workers": stats.workers,
           "interrupted": stats.interrupted, "results": str(merged), "errors": [_err_line(r) for r in failed[:20]], **rep}
    if args.json:
        print(json.dumps(res))
    else:
        print(f"{stats.done} cases run ({stats.failed} failed), {stats.skipped} skipped, in {stats.wall_s:.1f} s on {stats.workers} workers",
              file=err)
        for r in failed[:5]:
            print(f"failed: {_err_line(r)}", file=err)
        if len(failed) > 5:
            print(f"... {len(failed) - 5} more failed cases in {rep['summary']}", file=err)
        print(f"results: {merged}\nsummary: {rep['summary']}", file=err)
    if stats.interrupted:
        from tiltsil import signals

        return signals.active().exit_code or 130  # 130 for SIGINT, 143 for SIGTERM
    return 1 if failed else 0  # a case that failed is the campaign's failure: exit 1 (docs/campaigns.md)


def _fresh_plots(out: Path, results: Path, source: str, heatmap: bool) -> list[str]:
    """The campaign's PNGs if they all exist and are newer than its results and its file (else [])."""
    pngs = ([out / "heatmap.png"] if heatmap else []) + [out / "distributions.png"]
    if not all(p.is_file() for p in pngs):
        return []
    newest_input = max(Path(x).stat().st_mtime_ns for x in (results, source) if Path(x).is_file())
    return [str(p) for p in pngs] if all(p.stat().st_mtime_ns >= newest_input for p in pngs) else []


def _err_line(r: dict) -> str:
    e = " ".join(str(r.get("error") or "(no error text)").split())
    return f"case {r.get('case')} ({r.get('status')}): {e[:300]}"


def _run_on_cluster(args, c, out, err, done_before, run_cases, open_client):
    from tiltsil.errors import TiltsilError

    try:
        client, cluster = open_client(args.scheduler, args.workers)
    except OSError as e:
        raise TiltsilError(f"--scheduler {args.scheduler}: cannot connect ({e})") from None
    cb, stop = _progress(not args.json and err.isatty(), len(c.cases), done_before)

    # SIGINT / SIGTERM: tiltsil.signals raises KeyboardInterrupt here (finished cases are kept:
    # run_cases writes them); the exit code names the signal (130 / 143)
    try:
        return run_cases(c.cases, out, client=client, retry_failed=args.retry_failed, on_row=cb)
    finally:
        stop()
        client.close()
        if cluster is not None:
            cluster.close()
