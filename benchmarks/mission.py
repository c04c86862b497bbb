"""pil_beta61 over MAVLink with the built-in autopilot, as a real-time factor, with the per-step
split and real PX4 SITL in the same run, against ``tiltsil fly`` of the same mission.

    python benchmarks/mission.py [MISSION] [--speed-factor K ...] [--px4 auto|none|PATH] [--json]

1. **The flights.** For each speed factor K (the bridge's pacing; 0 = as fast as the autopilot
   answers: the free-running figure) ``tiltsil mission run`` in-process
   (:func:`missions.mavlink_runner.arun`: ``tiltsil bridge`` and ``tiltsil autopilot`` as
   subprocesses, MAVSDK native in this process): real-time factor (sim seconds of flight / wall
   seconds, arming to the end, as the summary gives it), verdict, the wall time of one lockstep
   step (1 / the lockstep rate), the split each helper measures for itself (bridge: answer read
   -> next frames packed, and its send; autopilot: frames read -> answer packed, its send, and
   the telemetry after it), and the CPU each of the three processes spends per step in the steady
   part of the flight (``/proc/<pid>/stat``, user + system): the bridge and the autopilot take
   turns (lockstep), the MAVSDK/GCS side runs beside them.
2. **The split of a step by stage** (``benchmarks/_lockstep_split.py``): the same two state
   machines back to back in one process with no sockets, a scripted ground station, every
   stage timed -- physics, sensors, MAVLink encode/decode on each side, the EKF, the commander,
   the controller + allocator, the answer, the GCS telemetry. What the flight's two processes
   spend per step beyond that is system calls and the cost of sharing two cores; what the wall
   step exceeds their sum by is scheduling (wake-ups, the other processes). Its digests (the
   bytes of both links, the GCS stream and the sensor record) are the same flight check of a
   change: same seed, same bytes.
3. **Real PX4 SITL** (``--px4``, default ``auto``: ``../shared/px4-sitl`` when present) behind
   ``tiltsil bridge`` (``mission run --px4``) flying ``--px4-mission`` (default
   tests/missions/waypoints_land.toml: stock PX4 refuses attitude steps) at
   ``--px4-speed-factor`` (PX4_SIM_SPEED_FACTOR; PX4 paces its own lockstep, so it is the bound),
   and the built-in autopilot free-running on the same mission for comparison. PX4 opens fixed
   ports: that part runs in a private network namespace (``unshare -rnm sh -c 'mount -t tmpfs
   none /tmp && ip link set lo up && ...'``, this script again with ``--px4-inner``); without
   the PX4 build or ``unshare`` it is skipped with the reason.
4. ``tiltsil fly`` (in-process, no recording, after a warm-up).

The machine line comes first (benchmarks/_machine.py).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from _machine import machine, machine_line  # noqa: E402

_HZ = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _cpu_s(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / _HZ
    except (OSError, IndexError, ValueError):
        return None


class _CpuSampler:
    """CPU seconds of the helpers and of this process, sampled every 0.25 s while a flight runs."""

    def __init__(self):
        self.pids: dict[str, int] = {}
        self.samples: dict[str, list[tuple[float, float]]] = {}
        self._stop = threading.Event()
        self._th: threading.Thread | None = None

    def on_helpers(self, helpers) -> None:
        if getattr(helpers, "bridge", None) is not None:  # LocalStack (PX4 runs are not split)
            self.pids = {"bridge": helpers.bridge.pid, "autopilot": helpers.autopilot.pid, "mavsdk_gcs": os.getpid()}
            self._th = threading.Thread(target=self._run, daemon=True)
            self._th.start()

    def _run(self):
        while not self._stop.is_set():
            now = time.perf_counter()
            for k, p in self.pids.items():
                c = _cpu_s(p)
                if c is not None:
                    self.samples.setdefault(k, []).append((now, c))
            self._stop.wait(0.25)

    def stop(self) -> float:
        self._stop.set()
        if self._th is not None:
            self._th.join(2)
        return time.perf_counter()

    def per_step_us(self, t_end: float, wall_s: float, steps_per_s: float | None) -> dict | None:
        """CPU us per lockstep step of each process over the flight's steady part (the flight's
        wall window without its first 2 s and last 1.5 s)."""
        if not steps_per_s or not self.samples:
            return None
        out = {}
        for k, v in self.samples.items():
            mid = [x for x in v if t_end - wall_s + 2.0 < x[0] < t_end - 1.5]
            if len(mid) < 2:
                return None
            (ta, ca), (tb, cb) = mid[0], mid[-1]
            out[k] = round((cb - ca) / (tb - ta) / steps_per_s * 1e6, 1)
        return out


def _flight_rows(runs, args) -> list[dict]:
    from tiltsil.missions.live_display import LiveDisplay
    from tiltsil.missions.mavlink_runner import arun

    rows = []
    for mm, px4, k in runs:
        cpu = _CpuSampler()
        with tempfile.TemporaryDirectory() as d:
            r = asyncio.run(arun(mm, speed_factor=k, out_dir=d, px4=px4, display=LiveDisplay(mm.name, quiet=True),
                                 on_helpers=cpu.on_helpers, plots=False))
        t_end = cpu.stop()
        s = r.summary
        who = "real PX4 SITL + tiltsil bridge" if px4 else "tiltsil autopilot"
        h = s.get("helpers") or {}
        bw, aw = h.get("bridge_step_wall_us") or {}, h.get("autopilot_step_wall_us") or {}
        sps = bw.get("steps_per_s") or aw.get("steps_per_s")
        rows.append({"run": f"mission run {mm.name} (MAVLink, {who}, speed factor {k:g})", "realtime_factor": s["realtime_factor"],
                     "flight_time_s": s["flight_time_s"], "wall_time_s": s["wall_time_s"], "verdict": s["verdict"],
                     "max_attitude_error_deg": s["max_attitude_error_deg"], "max_position_error_m": s["max_position_error_m"],
                     "bridge_step_wall_us": bw or None, "autopilot_step_wall_us": aw or None,
                     "step_wall_us": round(1e6 / sps, 1) if sps else None,
                     "cpu_us_per_step": cpu.per_step_us(t_end, s["wall_time_s"], sps), "load_avg": [round(x, 2) for x in os.getloadavg()]})
        if not args.json:
            _print_flight(rows[-1])
    return rows


def _print_flight(row: dict) -> None:
    print(f"{row['run']}: x{row['realtime_factor']:.2f} real time ({row['flight_time_s']:.1f} s in {row['wall_time_s']:.1f} s), "
          f"{row['verdict']} (load {'/'.join(f'{x:.1f}' for x in row['load_avg'])})")
    bw, aw, cpu = row.get("bridge_step_wall_us"), row.get("autopilot_step_wall_us"), row.get("cpu_us_per_step")
    if row.get("step_wall_us"):
        print(f"  one lockstep step: {row['step_wall_us']:.0f} us wall; bridge work {bw.get('work', 0):.0f} + send {bw.get('send', 0):.0f}; "
              f"autopilot answer {aw.get('answer', 0):.0f} + send {aw.get('send', 0):.0f} (+{aw.get('after', 0):.0f} telemetry after it)")
    if cpu:
        turn = cpu.get("bridge", 0) + cpu.get("autopilot", 0)
        print(f"  CPU per step: bridge {cpu.get('bridge', 0):.0f} us, autopilot {cpu.get('autopilot', 0):.0f} us (their turns: {turn:.0f}), "
              f"MAVSDK/GCS side {cpu.get('mavsdk_gcs', 0):.0f} us beside them; wall beyond the turns "
              f"(wake-ups, scheduling, other load): {max(0.0, row['step_wall_us'] - turn):.0f} us")


def _print_split(sp: dict, flight: dict | None) -> None:
    b, a = sp["bridge_us"], sp["autopilot_us"]
    order_b = ("physics", "sensors", "encode", "decode", "other")
    order_a = ("decode", "estimator", "commander", "controller", "answer", "gcs", "other")
    print(f"per-step split in one process, no sockets ({sp['steps']} steps of a scripted offboard flight, us per step):")
    print(f"  bridge    {sp['bridge_total_us']:6.1f}: " + ", ".join(f"{k} {b.get(k, 0):.1f}" for k in order_b))
    print(f"  autopilot {sp['autopilot_total_us']:6.1f}: " + ", ".join(f"{k} {a.get(k, 0):.1f}" for k in order_a))
    print(f"  = {sp['bridge_total_us'] + sp['autopilot_total_us']:.0f} us of Python a step (x{4000 / (sp['bridge_total_us'] + sp['autopilot_total_us']):.1f} "
          f"real time if sockets, wake-ups and the GCS side cost nothing); digests {sp['digests']}")
    cpu = (flight or {}).get("cpu_us_per_step")
    if cpu:
        extra = cpu.get("bridge", 0) + cpu.get("autopilot", 0) - sp["bridge_total_us"] - sp["autopilot_total_us"]
        print(f"  the free-running flight's two processes spend {extra:.0f} us a step more than that (system calls: select/recv/send, "
              "sendto to the GCS; caches and TLB shared with the other processes on two cores)")


def _find_px4(arg: str) -> tuple[str | None, str]:
    if arg == "none":
        return None, "--px4 none"
    if arg != "auto":
        return arg, ""
    for c in (os.environ.get("TILTSIL_PX4_SITL"), ROOT.parent / "shared" / "px4-sitl", ROOT.parent.parent / "shared" / "px4-sitl"):
        if c and (Path(c) / "bin" / "px4").is_file():
            return str(Path(c).resolve()), ""
    return None, "no PX4 SITL build found (../shared/px4-sitl, $TILTSIL_PX4_SITL)"


def _px4_in_namespace(args, px4: str) -> tuple[list[dict], str]:
    """This script with ``--px4-inner`` in a private network + mount namespace; its rows."""
    if shutil.which("unshare") is None:
        return [], "unshare(1) not installed: PX4's fixed ports need a private network namespace"
    inner = [sys.executable, str(Path(__file__).resolve()), "--px4-inner", px4, "--px4-mission", args.px4_mission,
             "--px4-speed-factor", str(args.px4_speed_factor), "--json"]
    cmd = ["unshare", "-rnm", "sh", "-c", "mount -t tmpfs none /tmp && ip link set lo up && exec " + shlex.join(inner)]
    try:
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    except subprocess.TimeoutExpired:
        return [], "the PX4 run did not finish within 900 s"
    if p.returncode != 0:
        tail = (p.stderr.strip().splitlines() or ["?"])[-1]
        return [], f"the PX4 run failed (exit {p.returncode}: {tail})"
    try:
        return json.loads(p.stdout.strip().splitlines()[-1])["runs"], ""
    except (ValueError, IndexError, KeyError):
        return [], "the PX4 run printed no result"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mission", nargs="?", default="pil_beta61")
    ap.add_argument("--speed-factor", type=float, nargs="+", default=[0.0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--px4", default="auto", metavar="auto|none|PATH", help="real PX4 SITL in the same run (a build folder)")
    ap.add_argument("--px4-mission", default=str(ROOT / "tests" / "missions" / "waypoints_land.toml"))
    ap.add_argument("--px4-speed-factor", type=float, default=10.0)
    ap.add_argument("--px4-inner", metavar="PATH", help=argparse.SUPPRESS)  # (inside the namespace)
    ap.add_argument("--split-steps", type=int, default=7500, help="lockstep steps of the in-process split (0: none)")
    args = ap.parse_args(argv)
    from tiltsil.missions.mavlink_runner import mavsdk_log_to
    from tiltsil.missions.schema import load_mission

    mavsdk_log_to(Path(tempfile.gettempdir()) / "tiltsil-benchmark-mavsdk.log")  # (not the terminal)
    if args.px4_inner:  # the PX4 part, in its namespace: the built-in autopilot and PX4 on one mission
        pm = load_mission(args.px4_mission)
        rows = _flight_rows([(pm, None, 0.0), (pm, args.px4_inner, args.px4_speed_factor)], args)
        print(json.dumps({"runs": rows}))
        return 0
    m = load_mission(args.mission)
    mach = machine()
    if not args.json:
        print(machine_line(mach))
    rows = _flight_rows([(m, None, k) for k in args.speed_factor], args)
    split = None
    if args.split_steps:
        from _lockstep_split import split as lockstep_split

        split = lockstep_split(m.vehicle, steps=max(args.split_steps, 600), warm=min(500, args.split_steps // 3))
        if not args.json:
            free = next((r for r in rows if r["run"].endswith("speed factor 0)")), None)
            _print_split(split, free)
    px4, why = _find_px4(args.px4)
    px4_rows = []
    if px4 is not None:
        px4_rows, why = _px4_in_namespace(args, px4)
        if not args.json:
            for r in px4_rows:
                _print_flight(r)
    if why and not args.json:
        print(f"real PX4 SITL: skipped ({why})")
    from tiltsil.missions.runner import fly

    fly(m, None, plots=False, record=False, stop_after_s=2.0)  # numba warm-up
    f = fly(m, None, plots=False, record=False).summary.to_dict()
    rows += px4_rows
    rows.append({"run": "tiltsil fly (in-process)", "realtime_factor": f["realtime_factor"], "flight_time_s": f["flight_time_s"],
                 "wall_time_s": f["wall_time_s"], "verdict": f["verdict"], "max_attitude_error_deg": f["max_attitude_error_deg"],
                 "max_position_error_m": f["max_position_error_m"]})
    if args.json:
        print(json.dumps({"machine": mach, "mission": m.name, "runs": rows, "split": split, "px4_skipped": why or None}))
    else:
        print(f"{rows[-1]['run']}: x{f['realtime_factor']:.1f} real time ({f['flight_time_s']:.1f} s in {f['wall_time_s']:.2f} s), {f['verdict']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
