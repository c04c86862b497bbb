"""In-process flight speed: real-time factor of ``tiltsil fly`` against RotorPy in the same run.

    python benchmarks/sim.py [MISSION.toml] [--seconds S] [--repeat N] [--no-rotorpy] [--smoke] [--json]

Default mission: missions/paper/pil_beta61.toml (1 kHz physics, 250 Hz control, MCAP at
50 Hz). After a numba warm-up flight it prints the machine line, then

* the real-time factor and the wall time per 250 Hz control tick of a full in-process flight
  with the compiled loop (``fly(..., fast=True)``, the default: :mod:`missions.fast_loop`),
  MCAP recording on and off (plots excluded), on the EKF and on the true state, wall and
  flight-thread CPU time, and where the recording's time goes (goals: 300x with recording,
  500x without, recording <= 3 us per tick);
* the same for the per-tick Python path (``fast=False``; bit-identical flights) and the
  speed-up between the two;
* RotorPy (``pip install '.[bench]'``) flying its Hummingbird with SE3Control on a circular
  trajectory at 250 Hz for the same sim time, in the same run, and tiltsil's real-time factor
  as a multiple of RotorPy's (goal >= 150x);
* the cost per tick of each part of the per-tick path in one instrumented flight (the physics,
  controller incl. allocator, executor, sensors, logging, the rest) and the parts in isolation.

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
sys.path.insert(0, str(ROOT / "benchmarks"))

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
    """Per-tick cost [s] of each part in one instrumented flight on the per-tick path
    (``fast=False``, recording on); returns (parts, ticks, FlightResult)."""
    from tiltsil.autopilot.controller import FullPoseController
    from tiltsil.missions import runner
    from tiltsil.missions.executor import MissionExecutor
    from tiltsil.logs.recorder import McapRecorder
    from tiltsil.vehicle_model.sensors import SensorSuite
    from tiltsil.vehicle_model.simulator import Simulator

    tm = _Timers()
    tm.wrap(Simulator, "state", "physics (state, command, advance)", prop=True)
    tm.wrap(Simulator, "command", "physics (state, command, advance)")
    tm.wrap(Simulator, "advance", "physics (state, command, advance)")
    tm.wrap(FullPoseController, "update", "controller incl. allocator")
    tm.wrap(MissionExecutor, "update", "mission executor")
    tm.wrap(SensorSuite, "sample", "sensors (50 Hz)")
    tm.wrap(runner._Flight, "_sense", "sensors + estimator (every tick)")
    from tiltsil.logs.flight_log import FlightLog

    for f in ("tick", "sensors", "command", "event"):
        tm.wrap(FlightLog, f, "logging (build + JSON + MCAP)")
    tm.wrap(McapRecorder, "write", "logging (build + JSON + MCAP)")
    tm.wrap(runner._MarginBatch, "flush", "envelope margin (10 Hz, batched)")
    try:
        r = runner.fly(mission, out_dir, plots=False, record=True, stop_after_s=seconds, fast=False)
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
    from tiltsil.logs.flight_data import SLICES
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


def rotorpy_rtf(seconds: float, repeat: int) -> dict:
    """RotorPy's real-time factor at 250 Hz (Hummingbird, SE3Control, circular trajectory),
    best of ``repeat``; {"error": ...} if RotorPy is not installed."""
    try:
        from rotorpy.controllers.quadrotor_control import SE3Control
        from rotorpy.environments import Environment
        from rotorpy.trajectories.circular_traj import ThreeDCircularTraj
        from rotorpy.vehicles.hummingbird_params import quad_params
        from rotorpy.vehicles.multirotor import Multirotor
    except ImportError as e:
        return {"error": f"RotorPy not installed ({e.name}); pip install '.[bench]'"}
    best = math.inf
    for _ in range(repeat):
        env = Environment(vehicle=Multirotor(quad_params), controller=SE3Control(quad_params), trajectory=ThreeDCircularTraj(),
                          sim_rate=250)
        t0 = time.perf_counter()
        env.run(t_final=seconds, plot=False, animate_bool=False, verbose=False)
        best = min(best, time.perf_counter() - t0)
    from importlib.metadata import version

    return {"version": version("rotorpy"), "sim_s": seconds, "wall_s": best, "rtf": seconds / best,
            "us_per_tick": best / (seconds * 250) * 1e6}


def _interleaved(m, d, ctrl_us, seconds, repeat, rotorpy_s) -> tuple[dict, dict, dict, object]:
    """Best of ``repeat`` rounds; each round flies compiled/per-tick x recording on/off and
    RotorPy one after another, so a burst of other load on a shared machine hits all alike."""
    best: dict = {}
    rp: dict = {"skipped": True}
    for _ in range(repeat):
        for fast in (True, False):
            for rec in (True, False):
                r = fly(m, d, plots=False, record=rec, stop_after_s=seconds, fast=fast)
                k = (fast, rec)
                if k not in best or r.summary.realtime_factor > best[k].summary.realtime_factor:
                    best[k] = r
        if rotorpy_s:
            one = rotorpy_rtf(rotorpy_s, 1)
            if "rtf" not in one or "rtf" not in rp or one["rtf"] > rp["rtf"]:
                rp = one
    figs = []
    for fast in (True, False):
        out: dict = {}
        for rec in (True, False):
            b = best[(fast, rec)].summary
            key = "recording" if rec else "no_recording"
            out[f"rtf_{key}"] = b.realtime_factor
            out[f"wall_s_{key}"] = b.wall_time_s
            out["flight_s"] = b.flight_time_s
            out[f"us_per_tick_{key}"] = b.wall_time_s / (b.flight_time_s * 1e6 / ctrl_us) * 1e6
        figs.append(out)
    return figs[0], figs[1], rp, best[(True, True)].data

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
    try:
        o_rec = importlib.import_module(old.__name__ + ".recorder")
    except ModuleNotFoundError:
        raise SystemExit(f"sim.py: --before {rev}: that revision has no missions/recorder.py; --before compares with the per-message "
                         "recorder of the revisions before logs/flight_log.py (e.g. git log -- missions/recorder.py)") from None
    from tiltsil.logs import flight_log, recorder
    from tiltsil.missions import runner, schema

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


def compiled_figures(mission, d, seconds, repeat) -> dict:
    """The compiled loop on both estimators, recording on and off: best-of-``repeat`` wall and
    flight-thread CPU time per control tick (the CPU figure counts less of other processes on a
    shared machine; the MCAP chunk compression and the envelope margins run on other threads),
    interleaved so that a burst of load hits all alike."""
    import dataclasses

    from tiltsil.missions import runner

    best: dict = {}
    run = runner._Flight.run
    cpu_run = [0.0]

    def timed_run(self, *a, **k):  # the flight loop only, as summary.wall_time_s
        c0 = time.thread_time()
        try:
            return run(self, *a, **k)
        finally:
            cpu_run[0] = time.thread_time() - c0

    runner._Flight.run = timed_run
    try:
        for _ in range(repeat):
            for est in ("ekf", "truth"):
                m = dataclasses.replace(mission, estimator=est)
                for rec in (True, False):
                    r = fly(m, d, plots=False, record=rec, stop_after_s=seconds)
                    _keep(best, (est, rec), r, cpu_run[0], mission.rates.control_hz)
    finally:
        runner._Flight.run = run
    tick_us = 1e6 / mission.rates.control_hz
    out = {}
    for est in ("ekf", "truth"):
        on, off = best[(est, True)], best[(est, False)]
        out[est] = {"us_per_tick_recording": on[0], "us_per_tick_no_recording": off[0], "rtf_recording": tick_us / on[0],
                    "rtf_no_recording": tick_us / off[0], "cpu_us_per_tick_recording": on[1], "cpu_us_per_tick_no_recording": off[1],
                    "recording_us_per_tick": on[0] - off[0], "recording_cpu_us_per_tick": on[1] - off[1]}
    return out


def _keep(best: dict, key, r, cpu: float, control_hz: float) -> None:
    ticks = r.summary.flight_time_s * control_hz
    w, c = r.summary.wall_time_s / ticks * 1e6, cpu / ticks * 1e6
    b = best.setdefault(key, [math.inf, math.inf])
    b[0], b[1] = min(b[0], w), min(b[1], c)


def recording_profile(mission, d, seconds) -> dict:
    """Where the compiled path's recording time goes: flight-thread CPU time [us per control
    tick] of each stage in one recorded flight (outermost calls)."""
    from tiltsil.logs import flight_log, flight_messages, json_templates, recorder
    from tiltsil.missions import runner

    stages = [(flight_messages, "stretch_values", "values kernel (numbers of every message)"),
              (json_templates, "float_text", "orjson: the numbers' text"),
              (json_templates, "assemble", "assemble kernel (JSON + MCAP records)"),
              (flight_log.FlightLog, "stretch", "FlightLog.stretch (all of the above + Python)"),
              (flight_log.StretchBlock, "run", "block writes + Python-built messages"),
              (recorder._FastMessages, "_rotate", "  of which chunk hand-over (1 MiB)"),
              (flight_log.FlightLog, "_write_commands", "  of which /actuators (5 Hz)"),
              (flight_log.FlightLog, "_put_all", "  of which /gps (10 Hz)"),
              (runner._Flight, "_gps_of", "  of which GPS sample (10 Hz)"),
              (flight_log.StretchBlock, "_write_until", "  of which block segment writes"),
              (recorder.McapRecorder, "close", "close (summary, indexes)")]
    tot: dict = {}
    undo = []
    tt = time.thread_time
    for owner, name, label in stages:
        orig = owner.__dict__[name]

        def timed(*a, _f=orig, _l=label, **k):
            t0 = tt()
            try:
                return _f(*a, **k)
            finally:
                tot[_l] = tot.get(_l, 0.0) + tt() - t0

        setattr(owner, name, staticmethod(timed) if isinstance(orig, staticmethod) else timed)
        undo.append((owner, name, orig))
    try:
        r = fly(mission, d, plots=False, record=True, stop_after_s=seconds)
    finally:
        for owner, name, orig in reversed(undo):
            setattr(owner, name, orig)
    ticks = r.summary.flight_time_s * mission.rates.control_hz
    return {label: tot.get(label, 0.0) / ticks * 1e6 for _, _, label in stages}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mission", nargs="?", default=str(ROOT / "missions" / "paper" / "pil_beta61.toml"))
    ap.add_argument("--seconds", type=float, default=None, help="fly only this much sim time")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--rotorpy-seconds", type=float, default=5.0, help="sim seconds RotorPy flies (default 5)")
    ap.add_argument("--no-rotorpy", action="store_true")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes (CI): 2 s flights, one repeat, 0.5 s of RotorPy")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--before", metavar="REV", default=None,
                    help="also time the recording of the runner+recorder at git revision REV against today's, in this run")
    ap.add_argument("--only-before-after", action="store_true", help="with --before: print only that comparison")
    ap.add_argument("--estimator", choices=("ekf", "truth"), default=None,
                    help="fly the mission on this estimator (default: the mission's, ekf)")
    args = ap.parse_args(argv)
    if args.smoke:
        args.seconds, args.repeat, args.rotorpy_seconds = 2.0, 1, 0.5
    from _machine import machine, machine_line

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
    from tiltsil.missions.schema import load_mission
    from tiltsil.vehicle_model.sensors import SensorSuite
    from tiltsil.vehicle_model.simulator import Simulator

    global fly
    from tiltsil.missions.runner import fly

    m = load_mission(args.mission)
    if args.estimator:
        import dataclasses

        m = dataclasses.replace(m, estimator=args.estimator)
    if not args.json:
        print(f"estimator: {m.estimator}")
    ctrl_us = round(1e6 / m.rates.control_hz)
    out: dict = {"machine": machine(), "mission": m.name, "physics_hz": m.rates.physics_hz, "control_hz": m.rates.control_hz,
                 "record_hz": m.rates.record_hz}
    with tempfile.TemporaryDirectory() as d:
        fly(m, d, plots=False, stop_after_s=1.0)  # JIT warm-up (numba caches, first calls)
        fly(m, d, plots=False, stop_after_s=1.0, fast=False)
        fast_fig, slow_fig, rp, data = _interleaved(m, d, ctrl_us, args.seconds, args.repeat, None if args.no_rotorpy else args.rotorpy_seconds)
        out.update(fast_fig)
        out["per_tick_path"] = slow_fig
        out["speedup_recording"] = slow_fig["us_per_tick_recording"] / fast_fig["us_per_tick_recording"]
        flight_parts, _, inst = in_flight_costs(m, d, args.seconds)
        out["compiled"] = compiled_figures(m, d, args.seconds, args.repeat)
        out["recording_profile_cpu_us_per_tick"] = recording_profile(m, d, args.seconds)
    out["rotorpy"] = rp
    if "rtf" in out["rotorpy"]:
        out["rtf_vs_rotorpy"] = out["rtf_recording"] / out["rotorpy"]["rtf"]
    alloc_s, modes = allocator_share(m, data, args.repeat)
    out["in_flight_us_per_tick"] = {k: v * 1e6 for k, v in flight_parts.items()}
    out["in_flight_instrumented_us_per_tick"] = inst.summary.wall_time_s / (inst.summary.flight_time_s * 1e6 / ctrl_us) * 1e6
    out["allocator_in_flight_us_per_tick"] = alloc_s * 1e6
    out["allocator_modes"] = modes

    # ---- parts in isolation, on states of the flight
    cfg = m.vehicle
    rows = data.array
    idx = np.linspace(0, len(rows) - 1, 200).astype(int)
    from tiltsil.logs.flight_data import SLICES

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
    sp = PoseSetpoint(np.array([0.2, 0.2, -5.0]), euler_to_quat(0.2, 0.2, 0.0))  # a feasible (unsaturated) demand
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
    print("  compiled loop (fly, the default):")
    print(f"    real-time factor, MCAP recording on : {out['rtf_recording']:7.1f} x  ({out['us_per_tick_recording']:6.1f} us per control tick; goal 300 x)")
    print(f"    real-time factor, recording off     : {out['rtf_no_recording']:7.1f} x  ({out['us_per_tick_no_recording']:6.1f} us per control tick; goal 500 x)")
    print("    by estimator (best of the interleaved rounds; wall and flight-thread CPU per control tick):")
    print("      estimator  recording   real-time   wall us   CPU us   | recording alone: wall us  CPU us (goal <= 3)")
    for est, f in out["compiled"].items():
        print(f"      {est:9s}  on          {f['rtf_recording']:7.1f} x  {f['us_per_tick_recording']:7.1f}  {f['cpu_us_per_tick_recording']:7.1f}"
              f"   |                  {f['recording_us_per_tick']:7.1f}  {f['recording_cpu_us_per_tick']:6.1f}")
        print(f"      {'':9s}  off         {f['rtf_no_recording']:7.1f} x  {f['us_per_tick_no_recording']:7.1f}  {f['cpu_us_per_tick_no_recording']:7.1f}")
    print("    where the recording's CPU time goes (us per control tick, one flight):")
    for k, v in out["recording_profile_cpu_us_per_tick"].items():
        print(f"      {k:48s} {v:6.2f}")
    sl = out["per_tick_path"]
    print("  per-tick Python path (fast=False, the same flight bit for bit):")
    print(f"    real-time factor, MCAP recording on : {sl['rtf_recording']:7.1f} x  ({sl['us_per_tick_recording']:6.1f} us per control tick)")
    print(f"    real-time factor, recording off     : {sl['rtf_no_recording']:7.1f} x  ({sl['us_per_tick_no_recording']:6.1f} us per control tick)")
    print(f"    compiled loop speed-up (recording on): {out['speedup_recording']:.2f} x")
    rp = out["rotorpy"]
    if "rtf" in rp:
        print(f"  RotorPy {rp['version']} (Hummingbird, SE3Control, circle, 250 Hz, {rp['sim_s']:g} s): {rp['rtf']:.2f} x real time "
              f"({rp['us_per_tick']:.0f} us per tick); tiltsil with recording = {out['rtf_vs_rotorpy']:.0f} x RotorPy (goal >= 150)")
    else:
        print(f"  RotorPy: {rp.get('error', 'skipped')}")
    print(f"  cost per control tick on the per-tick path (recording on, instrumented: {out['in_flight_instrumented_us_per_tick']:.0f} us per tick):")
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
