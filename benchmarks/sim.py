"""In-process flight speed: real-time factor of ``tiltsil fly`` and the cost of each part.

    python benchmarks/sim.py [MISSION.toml] [--seconds S] [--repeat N] [--json]

Default mission: missions/paper/pil_beta61.toml (1 kHz physics, 250 Hz control). After a
numba warm-up flight it prints

* the real-time factor of a full in-process flight (sim seconds per wall second), with the
  MCAP recording on and off (plots excluded);
* the cost per control tick (4 ms of sim time) of each part *in the flight* (recording on):
  one instrumented flight times every call of the physics (``Simulator.state``, ``command``,
  ``advance``), the controller (``FullPoseController.update``, which includes the allocator),
  the mission executor, the sensor suite and the logging (message building, JSON, MCAP), and
  reports the rest of the tick loop as "runner loop"; the allocator share is measured by
  replaying the flight's wrenches (with the controller's keep wrench) through
  ``Allocator.allocate``; the timers add ~0.3 us per timed call;
* the same parts in isolation (best of ``--repeat``) on a hover state.

Timings are the best of ``--repeat`` runs (the machine may be shared).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402


def _best(fn, n: int, repeat: int) -> float:
    """Best-of-``repeat`` mean seconds per call of ``fn`` over ``n`` calls."""
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best


class _Timers:
    """Wraps methods/functions with perf_counter timers (outermost call only, so a timed call
    inside another timed part is not counted twice); ``restore()`` undoes it."""

    def __init__(self):
        self.total: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self._undo: list = []
        self._depth = 0

    def wrap(self, owner, name: str, part: str, prop: bool = False) -> None:
        orig = owner.__dict__[name] if isinstance(owner, type) else getattr(owner, name)
        fn = orig.fget if prop else orig
        pc = time.perf_counter
        self.total.setdefault(part, 0.0)
        self.calls.setdefault(part, 0)

        def timed(*a, **k):
            if self._depth:
                return fn(*a, **k)
            self._depth += 1
            t0 = pc()
            try:
                return fn(*a, **k)
            finally:
                self.total[part] += pc() - t0
                self.calls[part] += 1
                self._depth -= 1

        setattr(owner, name, property(timed) if prop else timed)
        self._undo.append((owner, name, orig))

    def restore(self) -> None:
        for owner, name, orig in reversed(self._undo):
            setattr(owner, name, orig)
        self._undo.clear()


def in_flight_costs(mission, out_dir, seconds=None) -> tuple[dict, float, object]:
    """Per-tick cost [s] of each part in one instrumented flight (recording on); returns
    (parts, ticks, FlightResult)."""
    from tiltsil.autopilot.controller import FullPoseController
    from tiltsil.missions import runner
    from tiltsil.missions.executor import MissionExecutor
    from tiltsil.missions.recorder import McapRecorder
    from tiltsil.vehicle_model.sensors import SensorSuite
    from tiltsil.vehicle_model.simulator import Simulator

    tm = _Timers()
    tm.wrap(Simulator, "state", "physics (state, command, advance)", prop=True)
    tm.wrap(Simulator, "command", "physics (state, command, advance)")
    tm.wrap(Simulator, "advance", "physics (state, command, advance)")
    tm.wrap(FullPoseController, "update", "controller incl. allocator")
    tm.wrap(MissionExecutor, "update", "mission executor")
    tm.wrap(SensorSuite, "sample", "sensors (50 Hz)")
    from tiltsil.missions.flight_log import FlightLog

    for f in ("tick", "sensors", "command", "event"):
        tm.wrap(FlightLog, f, "logging (build + JSON + MCAP)")
    tm.wrap(McapRecorder, "write", "logging (build + JSON + MCAP)")
    tm.wrap(runner._MarginBatch, "flush", "envelope margin (10 Hz, batched)")
    try:
        r = runner.fly(mission, out_dir, plots=False, record=True, stop_after_s=seconds)
    finally:
        tm.restore()
    ticks = r.summary.flight_time_s * mission.rates.control_hz
    parts = {k: v / ticks for k, v in tm.total.items()}
    parts["runner loop (the rest)"] = max(0.0, r.summary.wall_time_s / ticks - sum(parts.values()))
    return parts, ticks, r


def allocator_share(mission, data, repeat: int) -> tuple[float, dict]:
    """Mean seconds per tick of Allocator.allocate over the flight's requested wrenches, with
    the controller's keep wrench [-m g R^T e_z; M_B] (R from the row's Euler angles), and the
    count of ticks per mode."""
    from tiltsil.allocator.runtime import Allocator
    from tiltsil.missions.metrics import SLICES
    from tiltsil.frames import euler_to_quat, quat_to_dcm

    cfg = mission.vehicle
    al = Allocator(cfg)
    rows = data.array
    mg = cfg.airframe.mass_kg * cfg.environment.gravity_m_s2
    jobs = []
    for row in rows:
        w = row[SLICES["wrench"]].copy()
        e = row[SLICES["euler"]]
        keep = np.empty(6)
        keep[0:3] = -mg * quat_to_dcm(euler_to_quat(e[0], e[1], e[2]))[2, :]
        keep[3:6] = w[3:6]
        jobs.append((w, keep))
    modes: dict = {}
    for w, keep in jobs:
        md = al.allocate(w, keep=keep).mode
        modes[md] = modes.get(md, 0) + 1
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for w, keep in jobs:
            al.allocate(w, keep=keep)
        best = min(best, (time.perf_counter() - t0) / len(jobs))
    return best, modes


def _missions_at(rev: str):
    """The ``missions`` package as it was at git revision ``rev``, importable beside today's
    (as ``tiltsil_missions_<rev>``; its absolute ``tiltsil.*`` imports are today's)."""
    import importlib
    import importlib.util
    import subprocess
    import tempfile

    name = "tiltsil_missions_" + "".join(c for c in rev if c.isalnum())
    if name in sys.modules:
        return sys.modules[name]
    files = subprocess.run(["git", "-C", str(ROOT), "ls-tree", "--name-only", rev, "missions/"], capture_output=True, text=True, check=True).stdout.split()
    d = Path(tempfile.mkdtemp(prefix="tiltsil-before-")) / name
    d.mkdir()
    for f in files:
        if f.endswith(".py"):
            src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{f}"], capture_output=True, text=True, check=True).stdout
            (d / Path(f).name).write_text(src)
    spec = importlib.util.spec_from_file_location(name, d / "__init__.py", submodule_search_locations=[str(d)])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def _cpu_timers(targets) -> tuple[dict, list]:
    """Wrap ``(owner, name)`` callables with a CPU-time (this thread) accumulator, outermost
    call only; returns (totals, undo list)."""
    tot = {"cpu_s": 0.0, "calls": 0, "depth": 0}
    undo = []
    tt = time.thread_time
    for owner, name in targets:
        orig = owner.__dict__[name] if isinstance(owner, type) else getattr(owner, name)

        def timed(*a, _f=orig, **k):
            if tot["depth"]:
                return _f(*a, **k)
            tot["depth"] += 1
            t0 = tt()
            try:
                return _f(*a, **k)
            finally:
                tot["cpu_s"] += tt() - t0
                tot["calls"] += 1
                tot["depth"] -= 1

        setattr(owner, name, timed)
        undo.append((owner, name, orig))
    return tot, undo


def recording_before_after(rev: str, mission_path: str, seconds: float | None, repeat: int) -> dict:
    """Recording cost per control tick [us] of the runner+recorder at ``rev`` and of today's, in
    this run: the CPU time (of the flight's thread, so other processes on a shared machine count
    less) spent in every recording call of an instrumented flight -- message building, JSON,
    MCAP -- over the flight's control ticks; best of ``repeat`` flights each. (Today's log has
    more channels and the control-rate actuator commands; the timer overhead, ~0.3 us a call,
    counts against today's, which makes one more call per tick.)"""
    import importlib
    import tempfile

    out = {}
    old = _missions_at(rev)
    o_run = importlib.import_module(old.__name__ + ".runner")
    o_rec = importlib.import_module(old.__name__ + ".recorder")
    from tiltsil.missions import flight_log, recorder, runner, schema

    impls = {
        f"before ({rev})": (o_run, importlib.import_module(old.__name__ + ".schema"),
                            [(o_run, "_record_tick"), (o_run, "_record_sensors"), (o_rec.McapRecorder, "write"), (o_rec.McapRecorder, "close")]),
        "after (this tree)": (runner, schema, [(flight_log.FlightLog, f) for f in ("tick", "sensors", "command", "event", "close")]
                              + [(recorder.McapRecorder, "write")]),
    }
    with tempfile.TemporaryDirectory() as d:
        for label, (run, sch, targets) in impls.items():
            m = sch.load_mission(mission_path)
            ctrl_us = round(1e6 / m.rates.control_hz)
            run.fly(m, d, plots=False, stop_after_s=1.0)  # warm-up
            best = None
            for _ in range(repeat):
                tot, undo = _cpu_timers(targets)
                try:
                    r = run.fly(m, d, plots=False, record=True, stop_after_s=seconds)
                finally:
                    for owner, name, orig in reversed(undo):
                        setattr(owner, name, orig)
                ticks = r.summary.flight_time_s * 1e6 / ctrl_us
                c = tot["cpu_s"] / ticks * 1e6
                if best is None or c < best[0]:
                    best = (c, tot["calls"] / ticks, r.summary.flight_time_s)
            out[label] = {"recording_cpu_us_per_tick": best[0], "recording_calls_per_tick": best[1], "flight_s": best[2]}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mission", nargs="?", default=str(ROOT / "missions" / "paper" / "pil_beta61.toml"))
    ap.add_argument("--seconds", type=float, default=None, help="fly only this much sim time")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--before", metavar="REV", default=None,
                    help="also time the recording of the runner+recorder at git revision REV against today's, in this run")
    ap.add_argument("--only-before-after", action="store_true", help="with --before: print only that comparison")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from _machine import machine_line

    if not args.json:
        print(machine_line())
    if args.before:
        ba = recording_before_after(args.before, args.mission, args.seconds, args.repeat)
        if args.json and args.only_before_after:
            print(json.dumps(ba))
            return 0
        if not args.json:
            print("recording cost per control tick (CPU time in the recording calls, best flight of each), same run:")
            for k, v in ba.items():
                print(f"  {k:28s} {v['recording_cpu_us_per_tick']:6.2f} us  ({v['recording_calls_per_tick']:.2f} timed calls per tick, {v['flight_s']:.1f} s flights)")
        if args.only_before_after:
            return 0

    import tempfile

    from tiltsil.autopilot.controller import FullPoseController
    from tiltsil.allocator.runtime import Allocator
    from tiltsil.missions.executor import MissionExecutor
    from tiltsil.missions.runner import fly
    from tiltsil.missions.schema import load_mission
    from tiltsil.vehicle_model.sensors import SensorSuite
    from tiltsil.vehicle_model.simulator import Simulator

    m = load_mission(args.mission)
    ctrl_us = round(1e6 / m.rates.control_hz)
    out: dict = {"mission": m.name, "physics_hz": m.rates.physics_hz, "control_hz": m.rates.control_hz, "record_hz": m.rates.record_hz}
    with tempfile.TemporaryDirectory() as d:
        fly(m, d, plots=False, stop_after_s=1.0)  # JIT warm-up (numba caches, first calls)
        for rec in (True, False):
            best = None
            for _ in range(args.repeat):
                r = fly(m, d, plots=False, record=rec, stop_after_s=args.seconds)
                if best is None or r.summary.realtime_factor > best.summary.realtime_factor:
                    best = r
            key = "recording" if rec else "no_recording"
            out[f"rtf_{key}"] = best.summary.realtime_factor
            out[f"wall_s_{key}"] = best.summary.wall_time_s
            out["flight_s"] = best.summary.flight_time_s
            out[f"us_per_tick_{key}"] = best.summary.wall_time_s / (best.summary.flight_time_s * 1e6 / ctrl_us) * 1e6
            if rec:
                data = best.data
        flight_parts, _, inst = in_flight_costs(m, d, args.seconds)
    alloc_s, modes = allocator_share(m, data, args.repeat)
    out["in_flight_us_per_tick"] = {k: v * 1e6 for k, v in flight_parts.items()}
    out["in_flight_instrumented_us_per_tick"] = inst.summary.wall_time_s / (inst.summary.flight_time_s * 1e6 / ctrl_us) * 1e6
    out["allocator_in_flight_us_per_tick"] = alloc_s * 1e6
    out["allocator_modes"] = modes

    # ---- parts in isolation, on states of the flight
    cfg = m.vehicle
    rows = data.array
    idx = np.linspace(0, len(rows) - 1, 200).astype(int)
    from tiltsil.missions.metrics import SLICES

    sim = Simulator(cfg, rng=np.random.default_rng(0), physics_rate_hz=m.rates.physics_hz)
    w_h = math.sqrt(cfg.weight_n / 4 / cfg.kf)
    sim.reset(position_ned=(0, 0, -5), rotor_speed_rad_s=(w_h,) * 4)
    sim.command(np.full(4, w_h), np.zeros(4))

    def phys():
        sim.advance(ctrl_us)
        return sim.state

    n = 500
    parts = {"physics_advance_and_state": _best(phys, n, args.repeat)}
    alloc = Allocator(cfg)
    wrenches = [rows[i, SLICES["wrench"]].copy() for i in idx]
    it = iter(range(10**9))
    parts["allocator"] = _best(lambda: alloc.allocate(wrenches[next(it) % len(wrenches)]), n, args.repeat)
    ctrl = FullPoseController(cfg)
    from tiltsil.autopilot.controller import PoseSetpoint
    from tiltsil.frames import euler_to_quat

    st = sim.state
    sp = PoseSetpoint(np.array([1.0, 1.0, -5.0]), euler_to_quat(0.5, 0.5, 0.0))
    tk = iter(range(1, 10**9))
    parts["controller_incl_allocator"] = _best(lambda: ctrl.update(next(tk) * ctrl_us, st, sp), n, args.repeat)
    exe = MissionExecutor(m.steps)
    exe.update(st)
    parts["mission_executor"] = _best(lambda: exe.update(st), n, args.repeat)
    sens = SensorSuite(cfg, np.random.default_rng(0))
    ts = iter(range(1, 10**9))
    from dataclasses import replace

    parts["sensor_suite_sample_250hz"] = _best(lambda: sens.sample(replace(st, time_us=next(ts) * ctrl_us)), 250, args.repeat)
    parts["recording_per_tick_avg"] = max(0.0, (out["us_per_tick_recording"] - out["us_per_tick_no_recording"]) * 1e-6)
    out["cost_per_tick_us"] = {k: v * 1e6 for k, v in parts.items()}
    out["tick_sim_us"] = ctrl_us
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"mission {m.name}: physics {m.rates.physics_hz:g} Hz, control {m.rates.control_hz:g} Hz, record {m.rates.record_hz:g} Hz, {out['flight_s']:.1f} s of flight")
    print(f"  real-time factor, MCAP recording on : {out['rtf_recording']:7.1f} x  ({out['us_per_tick_recording']:6.0f} us per control tick)")
    print(f"  real-time factor, recording off     : {out['rtf_no_recording']:7.1f} x  ({out['us_per_tick_no_recording']:6.0f} us per control tick)")
    print(f"  budget for 50 x: {ctrl_us / 50:.0f} us per control tick")
    print(f"  cost per control tick in the flight (recording on, instrumented: {out['in_flight_instrumented_us_per_tick']:.0f} us per tick):")
    for k, v in out["in_flight_us_per_tick"].items():
        print(f"    {k:36s} {v:8.1f} us")
        if k.startswith("controller"):
            mm = ", ".join(f"{c} {md}" for md, c in sorted(modes.items(), key=lambda x: -x[1]))
            print(f"      of which allocator (replayed)      {alloc_s * 1e6:8.1f} us   ({mm})")
    print("  cost per control tick (4 ms of sim time), parts in isolation:")
    for k, v in out["cost_per_tick_us"].items():
        print(f"    {k:36s} {v:8.1f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
