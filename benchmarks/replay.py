"""Replay speed: flight-seconds per wall second of ``tiltsil replay`` against a plain read.

    python benchmarks/replay.py [MISSION.toml] [--repeat N] [--json]

Flies MISSION (default missions/paper/pil_beta61.toml) in-process once to get its MCAP log,
then times, on the same file in the same run (best of ``--repeat``):

* ``replay``: :func:`logs.replay.replay` without plots (read up to any damage, decode the
  tiltsil channels, rebuild the rows, envelope check from the log's own margins);
* ``plain read``: ``mcap.reader.make_reader(f).iter_messages()`` over every message, nothing
  decoded -- the floor any MCAP reader of this file pays.

Goal (issue 10): replay >= 200x real time and within 3x of the plain read.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from _machine import machine, machine_line  # noqa: E402


def _best(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mission", nargs="?", default=str(ROOT / "missions" / "paper" / "pil_beta61.toml"))
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    from mcap.reader import make_reader

    from tiltsil.logs.replay import replay
    from tiltsil.missions.runner import fly
    from tiltsil.missions.schema import load_mission

    m = machine()
    with tempfile.TemporaryDirectory() as d:
        res = fly(load_mission(args.mission), d, plots=False)
        path = res.mcap_path
        flight_s = res.summary.flight_time_s

        def plain():
            n = 0
            with open(path, "rb") as f:
                for _ in make_reader(f).iter_messages():
                    n += 1
            return n

        n_msgs = plain()
        replay(path, plots=False)  # warm (imports)
        t_replay = _best(lambda: replay(path, plots=False), args.repeat)
        t_plain = _best(plain, args.repeat)
        size = path.stat().st_size
    out = {
        "machine": m,
        "mission": res.mission.name,
        "flight_s": flight_s,
        "log_bytes": size,
        "messages": n_msgs,
        "replay_wall_s": t_replay,
        "plain_read_wall_s": t_plain,
        "replay_x_realtime": flight_s / t_replay,
        "plain_read_x_realtime": flight_s / t_plain,
        "replay_over_plain": t_replay / t_plain,
        "goal_met": flight_s / t_replay >= 200 and t_replay / t_plain <= 3.0,
    }
    if args.json:
        print(json.dumps(out))
        return 0
    print(machine_line(m))
    print(f"{out['mission']}: {flight_s:.1f} s flight, {size / 1e6:.2f} MB, {n_msgs} messages")
    print(f"  tiltsil replay : {t_replay * 1e3:8.1f} ms  = {out['replay_x_realtime']:7.0f}x real time")
    print(f"  plain mcap read: {t_plain * 1e3:8.1f} ms  = {out['plain_read_x_realtime']:7.0f}x real time")
    print(f"  replay / plain read = {out['replay_over_plain']:.2f} (goal <= 3), goal {'met' if out['goal_met'] else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
