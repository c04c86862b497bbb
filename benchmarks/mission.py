"""pil_beta61 over MAVLink with the built-in autopilot, as a real-time factor, against
``tiltsil fly`` of the same mission in the same run.

    python benchmarks/mission.py [MISSION] [--speed-factor K ...] [--json]

For each speed factor K (the bridge's pacing; 0 = as fast as the autopilot answers) it runs
``tiltsil mission run`` in-process (:func:`missions.mavlink_runner.arun`: ``tiltsil bridge`` and
``tiltsil autopilot`` as subprocesses, MAVSDK native in this process) and reports its
real-time factor (sim seconds of flight / wall seconds, from arming to the end, as the summary
gives it), verdict and the per-lockstep-step wall split each helper measures for itself (bridge:
answer read -> next frames packed, and its send; autopilot: frames read -> answer packed, its
send, and the telemetry after it); then one ``tiltsil fly`` (in-process, no recording, after a
warm-up).

``--px4 PATH`` adds real PX4 SITL behind ``tiltsil bridge`` (``mission run --px4``) flying
``--px4-mission`` (default tests/missions/waypoints_land.toml: stock PX4 refuses attitude steps)
at ``--px4-speed-factor`` (PX4_SIM_SPEED_FACTOR; PX4 paces its own lockstep, so it is the bound),
and the built-in autopilot free-running on the same mission for comparison. PX4 opens fixed
ports: run it in a private namespace (``unshare -rnm sh -c 'mount -t tmpfs none /tmp && ip link
set lo up && ...'``). The machine line comes first (benchmarks/_machine.py).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from _machine import machine, machine_line  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mission", nargs="?", default="pil_beta61")
    ap.add_argument("--speed-factor", type=float, nargs="+", default=[3.0, 0.0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--px4", metavar="PATH", help="also fly real PX4 SITL (a build folder, e.g. ../shared/px4-sitl)")
    ap.add_argument("--px4-mission", default=str(ROOT / "tests" / "missions" / "waypoints_land.toml"))
    ap.add_argument("--px4-speed-factor", type=float, default=10.0)
    args = ap.parse_args(argv)
    from tiltsil.missions.live_display import LiveDisplay
    from tiltsil.missions.mavlink_runner import arun, mavsdk_log_to
    from tiltsil.missions.runner import fly
    from tiltsil.missions.schema import load_mission

    m = load_mission(args.mission)
    mavsdk_log_to(Path(tempfile.gettempdir()) / "tiltsil-benchmark-mavsdk.log")  # (not the terminal)
    mach = machine()
    if not args.json:
        print(machine_line(mach))
    rows = []
    runs = [(m, None, k) for k in args.speed_factor]
    if args.px4:
        pm = load_mission(args.px4_mission)
        runs += [(pm, None, 0.0), (pm, args.px4, args.px4_speed_factor)]
    for mm, px4, k in runs:
        with tempfile.TemporaryDirectory() as d:
            r = asyncio.run(arun(mm, speed_factor=k, out_dir=d, px4=px4, display=LiveDisplay(mm.name, quiet=True)))
        s = r.summary
        who = "real PX4 SITL + tiltsil bridge" if px4 else "tiltsil autopilot"
        rows.append({"run": f"mission run {mm.name} (MAVLink, {who}, speed factor {k:g})", "realtime_factor": s["realtime_factor"],
                     "flight_time_s": s["flight_time_s"], "wall_time_s": s["wall_time_s"], "verdict": s["verdict"],
                     "max_attitude_error_deg": s["max_attitude_error_deg"], "max_position_error_m": s["max_position_error_m"]})
        h = s.get("helpers") or {}
        rows[-1]["bridge_step_wall_us"] = h.get("bridge_step_wall_us")
        rows[-1]["autopilot_step_wall_us"] = h.get("autopilot_step_wall_us")
        if not args.json:
            print(f"{rows[-1]['run']}: x{s['realtime_factor']:.2f} real time ({s['flight_time_s']:.1f} s in {s['wall_time_s']:.1f} s), {s['verdict']}")
            print(f"  per lockstep step [wall us]: bridge {h.get('bridge_step_wall_us')}; autopilot {h.get('autopilot_step_wall_us')}")
    fly(m, None, plots=False, record=False, stop_after_s=2.0)  # numba warm-up
    f = fly(m, None, plots=False, record=False).summary.to_dict()
    rows.append({"run": "tiltsil fly (in-process)", "realtime_factor": f["realtime_factor"], "flight_time_s": f["flight_time_s"],
                 "wall_time_s": f["wall_time_s"], "verdict": f["verdict"], "max_attitude_error_deg": f["max_attitude_error_deg"],
                 "max_position_error_m": f["max_position_error_m"]})
    if args.json:
        print(json.dumps({"machine": mach, "mission": m.name, "runs": rows}))
    else:
        print(f"{rows[-1]['run']}: x{f['realtime_factor']:.1f} real time ({f['flight_time_s']:.1f} s in {f['wall_time_s']:.2f} s), {f['verdict']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
