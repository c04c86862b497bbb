"""Campaign throughput on Dask: flights per hour per core, envelope cases per second, the
speed-up from 1 to 2 workers and the per-case scheduling overhead.

    python benchmarks/campaign.py [--flights N] [--flight-seconds S] [--envelope N] [--smoke] [--json]

Each figure runs a real campaign (``campaigns.engine.run_cases``) on an embedded
LocalCluster of single-threaded worker processes; the cluster start and the per-worker
warm-up (imports, kernel cache load) happen before the clock starts, as in a long campaign.

* flights per hour per core: ``--flights`` pil_beta61 cases (seeds 1..N, ``--flight-seconds``
  of sim time each, default the whole mission) on 1 worker; printed beside issue 18's reference
  (9,911 whole flights per hour per core, before its recording and compiled-loop work) and the
  ratio, which compares like with like only for whole flights;
* envelope cases per second: ``--envelope`` inhouse_hw cases (thrust limit axis) on 2 workers
  (each case: the diagonal limit by bisection, chi and the disturbance bound at 0 deg);
* speed-up 1 -> 2 workers: the same flight campaign's wall time on 1 and on 2 workers (goal
  >= 1.8x on a 2-core machine; other load on the machine lowers it);
* scheduling overhead: per case, ``(wall x workers - sum of the cases' own wall time) / cases``,
  as a share of the mean case time (goal < 5 %): what Dask, the transfers and the result
  writing add around the flight.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: Issue 18's figure for whole pil_beta61 flights, 1 worker, on the project's machine kind
#: (probe ~9 us) -- a reference printed for comparison, never used in a computation.
REFERENCE_FLIGHTS_PER_HOUR_PER_CORE = 9911
sys.path.insert(0, str(ROOT / "benchmarks"))


def _campaign(d: Path, text: str):
    from tiltsil.campaigns.spec import load_campaign

    p = d / "c.toml"
    p.write_text(text)
    return load_campaign(p)


def _run(c, workers: int, out: Path) -> dict:
    from tiltsil.campaigns.engine import finished_rows, open_client, run_cases

    client, cluster = open_client(None, workers)
    try:
        st = run_cases(c.cases, out, client=client)
    finally:
        client.close()
        cluster.close()
    rows = finished_rows(out)
    case_s = sum(r["wall_s"] for r in rows)
    n = len(rows)
    over = (st.wall_s * workers - case_s) / n
    return {"workers": workers, "cases": n, "failed": st.failed, "wall_s": st.wall_s, "mean_case_s": case_s / n, "overhead_s_per_case": over,
            "overhead_share": over / (case_s / n)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=int, default=8)
    ap.add_argument("--flight-seconds", type=float, default=None, help="sim seconds per flight (default: the whole mission)")
    ap.add_argument("--envelope", type=int, default=16)
    ap.add_argument("--smoke", action="store_true", help="tiny sizes (CI): 2 flights of 2 s, 2 envelope cases")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.smoke:
        args.flights, args.flight_seconds, args.envelope = 2, 2.0, 2
    from _machine import machine, machine_line

    out: dict = {"machine": machine()}
    lim = f'"mission.duration_limit_s" = {{ values = [{args.flight_seconds}] }}\n' if args.flight_seconds else ""
    flights = (f'name = "bench"\nkind = "flight"\nmission = "pil_beta61"\n[axes]\nseed = {{ start = 1, stop = {args.flights}, step = 1 }}\n'
               + lim)
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        c = _campaign(d, flights)
        one = _run(c, 1, d / "f1")
        two = _run(c, 2, d / "f2")
        env = _campaign(d, 'name = "env"\nkind = "envelope"\nvehicle = "inhouse_hw"\n[axes]\n'
                        f'thrust_limit = {{ values = [{", ".join(str(round(0.40 + 0.3 * i / max(1, args.envelope - 1), 6)) for i in range(args.envelope))}] }}\n')
        e2 = _run(env, 2, d / "e2")
    out["flights_1_worker"] = one
    out["flights_2_workers"] = two
    out["envelope_2_workers"] = e2
    out["flights_per_hour_per_core"] = 3600.0 / (one["wall_s"] / one["cases"])
    out["reference_flights_per_hour_per_core"] = REFERENCE_FLIGHTS_PER_HOUR_PER_CORE
    out["ratio_to_reference"] = out["flights_per_hour_per_core"] / REFERENCE_FLIGHTS_PER_HOUR_PER_CORE
    out["sim_s_per_flight"] = args.flight_seconds
    out["speedup_1_to_2"] = one["wall_s"] / two["wall_s"]
    out["envelope_cases_per_s"] = e2["cases"] / e2["wall_s"]
    out["overhead_share_1_worker"] = one["overhead_share"]
    out["overhead_share_2_workers"] = two["overhead_share"]
    if args.json:
        print(json.dumps(out))
        return 0
    print(machine_line(out["machine"]))
    fl = f"{args.flight_seconds:g} s" if args.flight_seconds else "whole (55.9 s)"
    print(f"flight campaign: {one['cases']} x pil_beta61 ({fl} of sim time each)")
    print(f"  flights per hour per core (1 worker)  : {out['flights_per_hour_per_core']:8.0f}   ({one['mean_case_s']:.3f} s per case)")
    like = "whole flights: like for like" if not args.flight_seconds else f"not comparable: {args.flight_seconds:g} s flights"
    print(f"  issue 18's reference (before §1-2)    : {REFERENCE_FLIGHTS_PER_HOUR_PER_CORE:8,d}   "
          f"-> {out['ratio_to_reference']:.2f} x that ({like}; its machine's probe ~9 us)")
    print(f"  speed-up 1 -> 2 workers               : {out['speedup_1_to_2']:8.2f} x (goal >= 1.8; {one['wall_s']:.2f} s -> {two['wall_s']:.2f} s)")
    print(f"  scheduling overhead per case, 1 worker : {one['overhead_s_per_case'] * 1e3:7.1f} ms = {100 * one['overhead_share']:.1f} % of a case (goal < 5 %)")
    print(f"  scheduling overhead per case, 2 workers: {two['overhead_s_per_case'] * 1e3:7.1f} ms = {100 * two['overhead_share']:.1f} % of a case")
    print(f"envelope campaign: {e2['cases']} x inhouse_hw, 2 workers: {out['envelope_cases_per_s']:.2f} cases per second "
          f"({e2['mean_case_s']:.3f} s per case)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
