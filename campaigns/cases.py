"""One campaign case, run on a worker: a payload (plain data) in, a flat result row out.

* ``flight``: the mission with the case's overrides flown in-process
  (:func:`missions.runner.fly`, no log, no plots); the row carries every key of the flight's
  summary (the keys ``tiltsil fly --json`` prints; lists as JSON text) and, when the mission
  declares ``[uncertainty]``, the TRUE vehicle drawn for the case (``true.mass_kg``,
  ``true.inertia_kg_m2[0]``, ..., :mod:`vehicle_model.uncertainty`).
* ``envelope``: for the case's vehicle, ``max_attitude_deg`` (the largest roll = pitch on the
  diagonal, eq. (50), :func:`allocator.envelope.diagonal_limit_deg`), ``chi1`` (the required
  per-rotor thrust-to-weight chi at roll = pitch = ``beta_deg``, eqs. (20)-(22); 0 deg if the
  campaign has no beta axis), ``chi_limit`` (F_max / (m g)) and ``disturbance_bound_n`` (the
  largest extra margin D [N, N m] at that attitude, eq. (54)).

Nothing raises out of :func:`run_case`: a failing case returns ``status = "error"`` with the
error text, a flight stopped by the wall-clock timeout ``status = "timeout"``.
"""

from __future__ import annotations

import json
import math
import os
import socket
import threading
import time
import traceback

from .overrides import apply_point

STATUSES = ("ok", "error", "timeout")


def _preflight_key(m: dict, v: dict) -> str:
    """What the pre-flight check depends on: the mission without its seeds, and the vehicle."""
    mm = {k: val for k, val in m.items() if k != "seed"}
    if isinstance(mm.get("wind"), dict):
        mm["wind"] = {k: val for k, val in mm["wind"].items() if k != "seed"}
    return json.dumps([mm, v], sort_keys=True, default=str)


_PREFLIGHT: dict[str, object] = {}  # per worker process: the check is the same for every seed


def build_inputs(payload) -> tuple:
    """(mission or None, vehicle config, policy, beta_deg) of a case payload (or Case)."""
    from tiltsil.config import vehicle_from_dict

    p = payload.payload() if hasattr(payload, "payload") else payload
    m, v, policy, beta = apply_point(p["kind"], p["mission"], p["vehicle"], p["point"])
    cfg = vehicle_from_dict(v, source=f"case {p['key']} vehicle")
    mission = None
    if m is not None:
        from pathlib import Path

        from tiltsil.missions.schema import mission_from_dict

        base = Path(p["mission_base"]) if p.get("mission_base") else None
        mission = mission_from_dict(m, source=f"case {p['key']} mission", base_dir=base, vehicle=cfg)
    from tiltsil.config import ALLOCATION_POLICIES as policies  # (allocator.runtime's POLICIES, without numba)

    if policy not in policies:
        from tiltsil.errors import ConfigError

        raise ConfigError(f"axes.policy = {policy!r}: unknown allocation policy (known: {', '.join(policies)})")
    return mission, cfg, policy, beta


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().name)
    except Exception:
        return f"{socket.gethostname()}:{os.getpid()}"


def _flat(v):
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v)
    if isinstance(v, float) and not math.isfinite(v):
        return float(v)
    return v


def run_case(payload: dict) -> dict:
    """Run one case; never raises. Returns the row (key, index, the point's axes, status,
    error, wall_s, worker, and the kind's result keys)."""
    t0 = time.perf_counter()
    row = {"key": payload["key"], "case": payload["index"], **{f"axis.{k}": v for k, v in payload["point"].items()}}
    try:
        mission, cfg, policy, beta = build_inputs(payload)
        if payload.get("crash"):  # tests: a case that fails inside the worker
            raise RuntimeError(str(payload["crash"]))
        if payload["kind"] == "flight":
            m, v, _, _ = apply_point(payload["kind"], payload["mission"], payload["vehicle"], payload["point"])
            status, res = _flight(mission, cfg, policy, payload["timeout_s"], _preflight_key(m, v))
        else:
            status, res = "ok", _envelope(cfg, beta)
        row.update({"status": status, "error": "" if status == "ok" else res.pop("_error", "")})
        row.update({k: _flat(v) for k, v in res.items()})
    except BaseException as e:  # recorded, not fatal (KeyboardInterrupt on a worker included)
        row.update({"status": "error", "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(limit=5)})
        if isinstance(e, (SystemExit,)):
            raise
    row["wall_s"] = time.perf_counter() - t0
    row["worker"] = _worker_name()
    return row


def _flight(mission, cfg, policy: str, timeout_s: float, pre_key: str) -> tuple[str, dict]:
    from tiltsil.missions.precheck import preflight_check
    from tiltsil.missions.runner import fly

    pre = _PREFLIGHT.get(pre_key)
    if pre is None:
        if len(_PREFLIGHT) > 256:
            _PREFLIGHT.clear()
        pre = _PREFLIGHT[pre_key] = preflight_check(mission)

    stop = threading.Event()
    timer = threading.Timer(timeout_s, stop.set)
    timer.daemon = True
    timer.start()
    try:
        res = fly(mission, None, plots=False, record=False, stop_event=stop, preflight=pre)  # the config's allocation policy
    except KeyboardInterrupt:
        if stop.is_set():
            return "timeout", {"_error": f"flight not finished within timeout_s = {timeout_s:g} s of wall time"}
        raise
    finally:
        timer.cancel()
    # a results row is no JSON: an infinite figure (a waypoint never settled, an attitude no tilt can
    # hold) stays a float, so the column keeps its numeric type (to_dict writes JSON's "inf" strings)
    s = {k: float(v) if v in ("inf", "-inf") else v for k, v in res.summary.to_dict().items()}
    s["tracked"] = 1.0 if s["verdict"] == "tracked" else 0.0
    for k, v in getattr(res, "true_vehicle", {}).items():  # the drawn TRUE vehicle, one column per number
        if isinstance(v, (list, tuple)):
            s.update({f"{k}[{i}]": float(x) for i, x in enumerate(v)})
        else:
            s[k] = float(v)
    return "ok", s


def _envelope(cfg, beta_deg: float) -> dict:
    import numpy as np

    from tiltsil.allocator.disturbance import d_bound_fast
    from tiltsil.allocator.envelope import diagonal_limit_deg
    from tiltsil.allocator.feasibility import required_chi

    b = math.radians(beta_deg)
    return {
        "vehicle": cfg.name,
        "max_attitude_deg": float(diagonal_limit_deg(cfg)),
        "chi1": float(np.asarray(required_chi(cfg, np.array([b]), np.array([b])))[0]),
        "chi_limit": float(cfg.rotor.max_thrust_to_weight),
        "disturbance_bound_n": float(np.asarray(d_bound_fast(cfg, np.array([b]), np.array([b])))[0]),
    }


def warm_up() -> float:
    """Import tiltsil and load/compile its flight and envelope kernels in this process (a
    worker's start-up, once per process); returns the seconds it took."""
    t0 = time.perf_counter()
    from tiltsil import kernel_load

    kernel_load.install_on_import()  # the lean cache loader and compile notice, as the tiltsil command has them
    from tiltsil.config import load_vehicle
    from tiltsil.missions.runner import fly
    from tiltsil.missions.schema import load_mission

    m = load_mission("pil_beta61")
    fly(m, None, plots=False, record=False, stop_after_s=0.2)
    _envelope(load_vehicle("paper_pil"), 0.0)
    return time.perf_counter() - t0
