"""Cost of each compiled part of one 250 Hz control tick, in isolation, on inputs of a real flight.

    python benchmarks/tick_kernel.py [MISSION] [--at S] [--repeat N] [--smoke]

Default mission: pil_beta61 (1 kHz physics, 250 Hz control). It flies the mission once with the
EKF (``estimator = "ekf"``) and records the arguments of the :func:`missions.fast_loop.run_ticks`
call that covers sim time ``--at`` (default 20 s: airborne, at the 61 deg attitude); from there
it steps copies of that state one tick at a time to collect each part's exact inputs (a tick on
which only the IMU is sampled, ticks with a magnetometer, barometer and GPS fusion). Then it
prints, after the machine line, the best-of-rounds cost per call [us] of

* ``simulate``: the tick's RK4 physics (``RP_STEPS_PER_TICK`` steps in one call);
* ``_control_step``: the controller and allocator;
* ``auto_setpoint``: the AUTO trajectory's step (PX4 setpoint shaping; an AUTO goto's input);
* ``fill_row``: the tick's FlightData row;
* ``sense_and_estimate`` with the EKF at a propagate-only tick and at fusion ticks, and its
  pieces (``sample_into``, ``ekf.predict``), and with ``estimator = "truth"``;

each timed inside a compiled loop that restores the part's state before every call (the
restore alone is timed too and subtracted), so no Python call overhead is counted. Finally the
whole :func:`run_ticks` per tick in a full flight with recording off (time inside run_ticks /
ticks it ran, and the flight's wall time per tick), with ``estimator`` ekf and truth, and the
same flight one compiled tick per call (``runner.STRETCH_TICKS = 1``; each call's cost less
that of an empty call on the same arguments), split into the ticks whose allocation saturated
(the ``saturated`` column: :func:`allocator.minmax._saturate`'s 40-step bisection of
feasibility tests) and the rest: where the compiled loop's time goes.

Times are CPU time of the benchmark's thread (``time.thread_time``; the least of many short
rounds), which other processes on a shared machine inflate far less than wall time; the whole
flight's figures are wall time.

``--smoke`` (CI): a short flight and few calls -- the script runs, its figures mean nothing.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import inspect
import math
import sys
import time
from pathlib import Path

import numpy as np
from numba import njit

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import machine_line  # noqa: E402

from tiltsil.autopilot import ekf as K  # noqa: E402
from tiltsil.autopilot.controller import _control_step  # noqa: E402
from tiltsil.autopilot.setpoint_shaping import NTRAJ, auto_setpoint, limits_vector, traj_reset  # noqa: E402
from tiltsil.missions import fast_loop as fl  # noqa: E402
from tiltsil.missions import runner  # noqa: E402
from tiltsil.missions.schema import load_mission  # noqa: E402
from tiltsil.missions.sense_estimate import sense_and_estimate  # noqa: E402
from tiltsil.vehicle_model.dynamics import simulate  # noqa: E402
from tiltsil.vehicle_model.sensor_sampling import SO_HAS_BARO, SO_HAS_GPS, SO_HAS_IMU, SO_HAS_MAG, sample_into  # noqa: E402
from tiltsil.vehicle_model.state import I_OMEGA, I_POS, I_QUAT, I_VEL  # noqa: E402

NAMES = list(inspect.signature(fl.run_ticks.py_func).parameters)


# ---------------------------------------------------------------- compiled timing loops
@njit  # not cached: a cached loop keeps the compiled parts it was built with (numba checks only this file)
def _copy(dst, src):
    for i in range(src.size):
        dst.flat[i] = src.flat[i]


@njit  # not cached: a cached loop keeps the compiled parts it was built with (numba checks only this file)
def _loop_physics(n, x, x0, u, prm, dt, m, ground, grounded, work):
    acc = 0.0
    for _ in range(n):
        _copy(x, x0)
        if work:
            o = simulate(x, u, prm, dt, m, ground, grounded)
            acc += o[1]
    return acc


@njit  # not cached: a cached loop keeps the compiled parts it was built with (numba checks only this file)
def _loop_control(n, out, cp, cs, cs0, dt, pos, vel, q, om, pos_sp, q_sp, vff, wff, hold, aff, policy, m_pinv, n_a, n_b, A, B, C, cone,
                  afmax, M, weights, lipschitz, kf, work):
    acc = 0.0
    for _ in range(n):
        _copy(cs, cs0)
        if work:
            mode, demand, _, _ = _control_step(out, cp, cs, dt, pos, vel, q, om, pos_sp, q_sp, vff, wff, False, hold, aff, policy, m_pinv,
                                               n_a, n_b, A, B, C, cone, afmax, M, weights, lipschitz, kf)
            acc += demand
    return acc


@njit  # not cached: a cached loop keeps the compiled parts it was built with (numba checks only this file)
def _loop_auto(n, traj, traj0, lim, target, pos, t, shaped, work):
    acc = 0.0
    for _ in range(n):
        _copy(traj, traj0)
        if work:
            auto_setpoint(traj, lim, target, pos, t, False, shaped)
            acc += shaped[0]
    return acc


@njit  # not cached: a cached loop keeps the compiled parts it was built with (numba checks only this file)
def _loop_fill(n, r, o, t_s, pos, pos_sp, vel, q, q_sp, eul_ref, speed, kf, thr, fmax, tilt, tilt_cmd, wrench, ach, d_f, d_m, sat_level,
               demand):
    acc = 0.0
    for _ in range(n):
        fl.fill_row(r, o, t_s, pos, pos_sp, vel, q, q_sp, eul_ref, speed, kf, thr, fmax, tilt, tilt_cmd, wrench, ach, d_f, d_m, sat_level,
                    demand, False, True, False, True, 3)
        acc += r[5]
    return acc


@njit  # not cached: a cached loop keeps the compiled parts it was built with (numba checks only this file)
def _loop_sense(n, t, x, sf, sp, si, si0, sb, sb0, hist, hist0, rng, so, use_ekf, xn, xn0, P, P0, es, es0, ep, eh, eh0, xe, er, eacc,
                eacc0, work):
    acc = 0.0
    for _ in range(n):
        _copy(si, si0)
        _copy(sb, sb0)
        _copy(hist, hist0)
        _copy(xn, xn0)
        _copy(P, P0)
        _copy(es, es0)
        _copy(eh, eh0)
        _copy(eacc, eacc0)
        if work:
            sense_and_estimate(t, x, sf, sp, si, sb, hist, rng, so, use_ekf, xn, P, es, ep, eh, xe, er, eacc)
            acc += xe[0]
    return acc


@njit  # not cached: a cached loop keeps the compiled parts it was built with (numba checks only this file)
def _loop_sample(n, t, x, sf, sp, si, si0, sb, sb0, hist, hist0, rng, so, work):
    acc = 0.0
    for _ in range(n):
        _copy(si, si0)
        _copy(sb, sb0)
        _copy(hist, hist0)
        if work:
            sample_into(so, t, x[I_POS:I_POS + 3], x[I_VEL:I_VEL + 3], x[I_QUAT:I_QUAT + 4], x[I_OMEGA:I_OMEGA + 3], sf, sp, si, sb, hist, rng)
            acc += so[5]
    return acc


@njit  # not cached: a cached loop keeps the compiled parts it was built with (numba checks only this file)
def _loop_predict(n, xn, xn0, P, P0, es, ep, gyro, acc_, dt, work):
    acc = 0.0
    for _ in range(n):
        _copy(xn, xn0)
        _copy(P, P0)
        if work:
            K.predict(xn, P, es, ep, gyro, acc_, dt)
            acc += P[0, 0]
    return acc


def _best(fn, rounds: int) -> float:
    """Least CPU time of this thread [s] over ``rounds`` calls of ``fn`` (CPU time, not wall
    time: on a shared machine the other processes' share of the cores does not count)."""
    best = math.inf
    for _ in range(rounds):
        t0 = time.thread_time()
        fn()
        best = min(best, time.thread_time() - t0)
    return best


def _per_call(loop, args_before, n: int, rounds: int) -> float:
    """us per call of the work in ``loop`` (restore-only loop subtracted), interleaved rounds."""
    loop(1, *args_before, True)
    loop(1, *args_before, False)
    best_w = best_r = math.inf
    for _ in range(rounds):
        best_w = min(best_w, _best(lambda: loop(n, *args_before, True), 1))
        best_r = min(best_r, _best(lambda: loop(n, *args_before, False), 1))
    return max(best_w - best_r, 0.0) / n * 1e6


# ---------------------------------------------------------------- the flight and its snapshot
class _RunTicksPatch:
    """Stands in for fast_loop.run_ticks inside a ``with`` block (subclasses define the call)."""

    _orig = None

    def __enter__(self):
        self._orig = fl.run_ticks
        fl.run_ticks = self
        return self

    def __exit__(self, *exc):
        fl.run_ticks = self._orig


class _Capture(_RunTicksPatch):
    """Wraps fast_loop.run_ticks: times it, and keeps a deep copy of the arguments of the call
    that covers sim time ``at_us``."""

    def __init__(self, *at_us: int):
        self.at_us = list(at_us)
        self.snapshots = {}
        self.seconds = 0.0
        self.ticks = 0

    def __call__(self, *args):
        a = dict(zip(NAMES, args))
        for at in self.at_us:
            if at not in self.snapshots and a["t0"] + a["n"] * a["rp"][fl.RP_CTRL_US] > at >= a["t0"]:
                self.snapshots[at] = copy.deepcopy(a)
        t0 = time.thread_time()
        r = self._orig(*args)
        self.seconds += time.thread_time() - t0
        self.ticks += int(a["res"][fl.R_TICKS])
        return r


class _PerTick(_RunTicksPatch):
    """Wraps fast_loop.run_ticks for a flight run one tick per call: the thread CPU time of each
    call less that of an empty call (``n = 0``) on the same arguments, by the call's ``t0``."""

    def __init__(self):
        self.cost = {}

    def __call__(self, *args):
        t = time.thread_time()
        self._orig(0, *args[1:])  # dispatch only (the result vector is overwritten next)
        d0 = time.thread_time() - t
        t = time.thread_time()
        r = self._orig(*args)
        self.cost[int(args[1])] = time.thread_time() - t - d0
        return r


def _by_saturation(mission, smoke: bool) -> None:
    """The compiled loop's cost per tick, saturated ticks apart (see the module docstring)."""
    keep = runner.STRETCH_TICKS
    runner.STRETCH_TICKS = 1
    try:
        with _PerTick() as pt:
            r = runner.fly(mission, None, plots=False, record=False, stop_after_s=3.0 if smoke else None)
    finally:
        runner.STRETCH_TICKS = keep
    d = r.data
    t_us = np.rint(d["t"] * 1e6).astype(np.int64)
    sat = d["saturated"] > 0.5
    cost = np.array([pt.cost.get(int(t), np.nan) for t in t_us]) * 1e6
    ok = np.isfinite(cost)
    total = cost[ok].sum()
    print("  the compiled loop tick by tick (recording off; cost of each call less an empty call's):")
    for name, sel in (("ticks with a saturated allocation", ok & sat), ("all other ticks", ok & ~sat)):
        n = int(sel.sum())
        if n:
            print(f"    {name:<34}: {n:5d} ticks, {np.median(cost[sel]):7.1f} us median, {cost[sel].mean():7.1f} us mean, "
                  f"{100 * cost[sel].sum() / total:5.1f} % of the loop's time")


def _one_tick(a: dict) -> tuple[dict, dict] | None:
    """Run one tick of the state ``a`` (a deep copy); returns (state before, state after) or None
    if the tick was an event (not run)."""
    before = copy.deepcopy(a)
    after = copy.deepcopy(a)
    after["n"] = 1
    after["row0"] = 0
    fl.run_ticks(*[after[k] for k in NAMES])
    if after["res"][fl.R_TICKS] != 1:
        return None
    ctrl = a["rp"][fl.RP_CTRL_US]
    after["t0"] = a["t0"] + ctrl
    return before, after


def main(mission_name: str, at_s: float, sat_at_s: float, repeat: int, smoke: bool) -> None:
    print(machine_line())
    mission = load_mission(mission_name)
    n = 200 if smoke else 4000
    rounds = 2 if smoke else repeat
    at = min(at_s, 2.0) if smoke else at_s
    runner.fly(mission, None, plots=False, record=False, stop_after_s=1.0)  # warm-up (numba cache)
    sat_at = min(sat_at_s, 2.0) if smoke else sat_at_s
    with _Capture(int(at * 1e6), int(sat_at * 1e6)) as cap:
        runner.fly(dataclasses.replace(mission, estimator="ekf"), None, plots=False, record=False, stop_after_s=max(at, sat_at) + 2.0)
    for s_, name in ((at, "--at"), (sat_at, "--sat-at")):
        if int(s_ * 1e6) not in cap.snapshots:
            raise SystemExit(f"{name} {s_}: no compiled stretch covers that sim time")
    snap = cap.snapshots[int(at * 1e6)]
    # ---- step copies forward tick by tick: each tick's (before, after)
    ticks = []
    a = snap
    for _ in range(40):
        ba = _one_tick(a)
        if ba is None:
            break
        ticks.append(ba)
        a = ba[1]
    if not ticks:
        raise SystemExit("the captured stretch ends at once (an event): try another --at")

    def due(after, k):
        return after["srows"][0][k] != 0.0

    kinds = {}
    for b, af in ticks:
        key = ("imu" if due(af, SO_HAS_IMU) else "") + ("+mag" if due(af, SO_HAS_MAG) else "") + ("+baro" if due(af, SO_HAS_BARO) else "") + \
              ("+gps" if due(af, SO_HAS_GPS) else "")
        kinds[key or "none"] = (b, af)  # the last tick of each kind (the first follows the capture)
    b, af = ticks[0]
    ctrl_us = int(b["rp"][fl.RP_CTRL_US])
    spt = int(b["rp"][fl.RP_STEPS_PER_TICK])
    t = int(b["t0"])
    print(f"mission {mission.name}: {ctrl_us} us control tick, {spt} physics steps per tick; inputs of the tick at t = {t * 1e-6:.3f} s"
          f" (best of {rounds} rounds of {n} calls, restore cost subtracted)")
    res = {}
    # ---- physics
    x0 = b["x"].copy()
    res["simulate (one tick's RK4 physics)"] = _per_call(_loop_physics, (x0.copy(), x0, af["u"], b["prm"], b["dt_phys"], spt,
                                                                          b["rp"][fl.RP_GROUND] != 0, bool(b["grounded"])), n, rounds)
    # ---- controller + allocator, on this tick's inputs (and on the --sat-at tick's)
    z3 = np.zeros(3)
    out = np.empty(51)

    def control_args(bt, at_):
        tt = int(bt["t0"])
        xe_ = bt["xe"]
        row_ = at_["rows"][0]
        aux_ = at_["aux"][0]
        last_ = bt["last_us"]
        dt_ = (tt - last_) * 1e-6 if last_ is not None and tt > last_ else 1e-6 * ctrl_us
        al = tuple(bt[k] for k in ("policy", "m_pinv", "n_a", "n_b", "A", "B", "C", "cone", "afmax", "M", "weights", "lipschitz", "kf"))
        return (out, bt["cp"], bt["cs"].copy(), bt["cs"], dt_, xe_[I_POS:I_POS + 3].copy(), xe_[I_VEL:I_VEL + 3].copy(),
                xe_[I_QUAT:I_QUAT + 4].copy(), xe_[I_OMEGA:I_OMEGA + 3].copy(), row_[o[fl.C_POS_SP]:o[fl.C_POS_SP] + 3].copy(),
                aux_[fl.AUX_QSP:fl.AUX_QSP + 4].copy(), z3, z3, False, z3, *al)

    def control_mode(ca):
        return _control_step(ca[0], ca[1], ca[2].copy(), *ca[4:13], False, False, z3, *ca[15:])[0]

    o = fl.ROW_OFFSETS
    row = af["rows"][0]
    aux = af["aux"][0]
    pos_sp = row[o[fl.C_POS_SP]:o[fl.C_POS_SP] + 3].copy()
    q_sp = aux[fl.AUX_QSP:fl.AUX_QSP + 4].copy()
    cargs = control_args(b, af)
    mode = control_mode(cargs)
    res[f"_control_step (controller + allocator), mode {mode}"] = _per_call(_loop_control, cargs, n, rounds)
    sat_ticks = []
    a = cap.snapshots[int(sat_at * 1e6)]
    for _ in range(40):
        ba = _one_tick(a)
        if ba is None:
            break
        sat_ticks.append(ba)
        a = ba[1]
    seen = {mode}
    for bt, at_ in sat_ticks:
        ca = control_args(bt, at_)
        md = control_mode(ca)
        if md not in seen:
            seen.add(md)
            res[f"_control_step at t = {bt['t0'] * 1e-6:.3f} s, mode {md}"] = _per_call(_loop_control, ca, max(n // 50, 20), rounds)
    # ---- AUTO setpoint: a trajectory toward a target 10 m away, 50 ticks after its start
    xe = b["xe"]
    lim = limits_vector(mission.vehicle.position_control)
    traj = np.zeros(NTRAJ)
    pos = xe[I_POS:I_POS + 3].copy()
    traj_reset(traj, pos, xe[I_VEL:I_VEL + 3].copy(), z3)
    target = pos + np.array([7.0, 7.0, -1.0])
    shaped = np.zeros(9)
    for k in range(50):
        auto_setpoint(traj, lim, target, pos, t + k * ctrl_us, False, shaped)
    res["auto_setpoint (AUTO trajectory step)"] = _per_call(_loop_auto, (traj.copy(), traj.copy(), lim, target, pos, t + 50 * ctrl_us,
                                                                         shaped), n, rounds)
    # ---- fill_row
    r = np.zeros(af["rows"].shape[1])
    fargs = (r, o, t * 1e-6, x0[I_POS:I_POS + 3].copy(), pos_sp, x0[I_VEL:I_VEL + 3].copy(), x0[I_QUAT:I_QUAT + 4].copy(), q_sp,
             row[o[fl.C_EUL_REF]:o[fl.C_EUL_REF] + 3].copy(), x0[16:20].copy(), b["kf"], out[8:12].copy(), b["fmax"], x0[20:24].copy(),
             out[12:16].copy(), out[30:36].copy(), out[20:26].copy(), out[45:48].copy(), out[48:51].copy(), b["sat_level"], 0.5)
    _loop_fill(1, *fargs)
    res["fill_row"] = min(_best(lambda: _loop_fill(n, *fargs), 1) for _ in range(rounds)) / n * 1e6

    # ---- sensing and estimation, per kind of tick
    def sense_args(bb, aa, use_ekf):
        tt = int(bb["t0"]) + ctrl_us
        return (tt, aa["x"], aa["sf_out"], bb["sens_p"], bb["sens_i"].copy(), bb["sens_i"], bb["sens_b"].copy(), bb["sens_b"],
                bb["sens_h"].copy(), bb["sens_h"], copy.deepcopy(bb["rng"]), bb["so"].copy(), use_ekf, bb["xn"].copy(), bb["xn"],
                bb["P"].copy(), bb["P"], bb["es"].copy(), bb["es"], bb["ep"], bb["eh"].copy(), bb["eh"], bb["xe"].copy(), bb["er"].copy(),
                bb["eacc"].copy(), bb["eacc"])

    for key in sorted(kinds, key=lambda k: (len(k), k)):
        bb, aa = kinds[key]
        res[f"sense_and_estimate, EKF, {key} tick"] = _per_call(_loop_sense, sense_args(bb, aa, True), n, rounds)
    bb, aa = kinds.get("imu", ticks[0])
    res["sense_and_estimate, truth (sensors only), imu tick"] = _per_call(_loop_sense, sense_args(bb, aa, False), n, rounds)
    sa = sense_args(bb, aa, True)
    res["  sample_into, imu tick"] = _per_call(_loop_sample, sa[:12], n, rounds)
    so = aa["srows"][0]
    from tiltsil.vehicle_model.sensor_sampling import SO_ACC, SO_GYRO
    dt_imu = (int(bb["t0"]) + ctrl_us - bb["es"][K.ES_T_IMU]) * 1e-6
    res["  ekf.predict (16-state propagation)"] = _per_call(_loop_predict, (bb["xn"].copy(), bb["xn"], bb["P"].copy(), bb["P"],
                                                                            bb["es"].copy(), bb["ep"], so[SO_GYRO:SO_GYRO + 3].copy(),
                                                                            so[SO_ACC:SO_ACC + 3].copy(), dt_imu), n, rounds)
    w = max(len(k) for k in res)
    for k, v in res.items():
        print(f"  {k:<{w}} : {v:7.2f} us/call")
    print("  (allocator modes: 0 = minimum norm, 1 = null-space redistribution, 2/3 = saturated)")
    # ---- the whole compiled loop, recording off
    limit = 3.0 if smoke else None
    for est in ("ekf", "truth"):
        m = dataclasses.replace(mission, estimator=est)
        best = None
        for _ in range(1 if smoke else min(3, repeat)):
            with _Capture() as cap:
                w0 = time.perf_counter()
                r = runner.fly(m, None, plots=False, record=False, stop_after_s=limit)
                wall = time.perf_counter() - w0
            per = cap.seconds / max(cap.ticks, 1) * 1e6
            if best is None or per < best[0]:
                best = (per, cap.ticks, wall, r.summary.realtime_factor, r.data.n)
        per, nt, wall, rtf, rows = best
        print(f"  run_ticks, estimator {est:<5}: {per:6.2f} us per tick ({nt} compiled ticks); whole flight (record off) "
              f"{wall / max(rows, 1) * 1e6:6.2f} us per tick, {rtf:.0f}x real time")
    _by_saturation(mission, smoke)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mission", nargs="?", default="pil_beta61", help="mission (path or shipped name)")
    ap.add_argument("--at", type=float, default=28.0, help="sim time [s] whose tick gives the inputs")
    ap.add_argument("--sat-at", type=float, default=16.0, help="sim time [s] of a second tick for the controller (saturated there)")
    ap.add_argument("--repeat", type=int, default=25, help="rounds per figure (best is kept; many short rounds resist a shared machine)")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes: check that the script runs (CI)")
    a = ap.parse_args()
    main(a.mission, a.at, a.sat_at, a.repeat, a.smoke)
