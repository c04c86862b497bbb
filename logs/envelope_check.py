"""Any flight against a vehicle's envelope: margin, thrust ratios, tilts, saturation, over time.

Inputs are plain series (from a tiltsil MCAP or a PX4 ULog):

* attitude: times [s] and roll, pitch [rad] (ZYX Euler of body FRD in NED, eq. (2));
* rotor thrust ratios ``F_i / F_max`` [-] with their times (for a ULog: motor outputs u in
  [0, 1] through the vehicle's thrust model, :func:`thrust_ratio_from_motor_outputs`);
* optional tilt angles [deg] and saturation flags.

Figures (``duration_s``, ``envelope_margin_min``, ``outside_envelope_s``, ``saturated_s``,
``max_thrust_ratio``):

* the envelope margin ``F_max/(m g) - chi(phi, theta)`` of the attitude flown (eq. (20)'s
  chi, :func:`allocator.feasibility.required_chi`), sampled at ``margin_hz`` (10 Hz, as the
  flight itself samples it); ``outside_envelope_s`` adds the sample intervals with margin < 0
  (phases outside the envelope are listed as [start, end] intervals);
* ``saturated_s`` adds the intervals where any rotor's thrust ratio is at or above
  :data:`logs.flight_data.SAT_LEVEL` (or a given saturation flag is set).
"""

from __future__ import annotations

import numpy as np

from .flight_data import SAT_LEVEL

MARGIN_HZ = 10.0


def thrust_ratio_from_motor_outputs(cfg, u: np.ndarray) -> np.ndarray:
    """``F_i / F_max`` from motor outputs in [0, 1]: omega = u omega_max
    (:func:`vehicle_model.actuator_map.motor_speed_from_control`), F = k_f omega^2."""
    from tiltsil.vehicle_model.actuator_map import motor_speed_from_control

    w = motor_speed_from_control(cfg, u)
    return cfg.kf * w * w / cfg.max_thrust_n


def tilt_deg_from_servo_outputs(cfg, s: np.ndarray) -> np.ndarray:
    from tiltsil.vehicle_model.actuator_map import tilt_from_control

    return np.degrees(tilt_from_control(cfg, s))


def decimate(t_s: np.ndarray, rate_hz: float) -> np.ndarray:
    """Indices of the samples taken at most every 1/rate_hz seconds (first sample of each slot)."""
    if len(t_s) == 0:
        return np.zeros(0, dtype=int)
    slot = np.floor((t_s - t_s[0]) * rate_hz + 1e-9).astype(np.int64)
    return np.flatnonzero(np.r_[True, np.diff(slot) > 0])


def margins(cfg, roll: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    from tiltsil.allocator.feasibility import required_chi

    if len(roll) == 0:
        return np.zeros(0)
    chi = required_chi(cfg, np.asarray(roll, float), np.asarray(pitch, float))
    return cfg.rotor.max_thrust_to_weight - np.asarray(chi, dtype=float)


def _interval_time(t: np.ndarray, flag: np.ndarray) -> tuple[float, list]:
    """Time with ``flag`` set (each sample holds until the next) and the [start, end] phases."""
    if len(t) == 0:
        return 0.0, []
    dt = np.diff(t, append=t[-1] + (np.median(np.diff(t)) if len(t) > 1 else 0.0))
    total = float(np.sum(dt[flag]))
    phases = []
    on = None
    for i, f in enumerate(flag):
        if f and on is None:
            on = float(t[i])
        if not f and on is not None:
            phases.append([on, float(t[i])])
            on = None
    if on is not None:
        phases.append([on, float(t[-1] + dt[-1])])
    return total, phases


def check(cfg, att_t_s, roll, pitch, thr_t_s, thrust_ratio, *, tilt_t_s=None, tilt_deg=None, saturated=None,
          margin_t_s=None, margin=None) -> dict:
    """The figures and the time series behind them (see the module docstring). ``margin``
    given (with ``margin_t_s``): use it instead of solving chi (a tiltsil log's own /envelope)."""
    att_t_s = np.asarray(att_t_s, float)
    if margin is None:
        idx = decimate(att_t_s, MARGIN_HZ)
        margin_t_s = att_t_s[idx]
        margin = margins(cfg, np.asarray(roll)[idx], np.asarray(pitch)[idx])
    margin_t_s = np.asarray(margin_t_s, float)
    margin = np.asarray(margin, float)
    ok = ~np.isnan(margin)
    out_s, out_phases = _interval_time(margin_t_s[ok], margin[ok] < 0.0)
    thr_t_s = np.asarray(thr_t_s, float)
    thrust_ratio = np.asarray(thrust_ratio, float).reshape(len(thr_t_s), -1) if len(thr_t_s) else np.zeros((0, 4))
    sat = (thrust_ratio >= SAT_LEVEL).any(axis=1) if len(thrust_ratio) else np.zeros(0, bool)
    if saturated is not None:
        sat = sat | (np.asarray(saturated, float) > 0.5)
    sat_s, sat_phases = _interval_time(thr_t_s, sat)
    t_all = [x for x in (att_t_s, thr_t_s) if len(x)]
    t0 = min(float(x[0]) for x in t_all) if t_all else 0.0
    t1 = max(float(x[-1]) for x in t_all) if t_all else 0.0
    finite_thr = thrust_ratio[~np.isnan(thrust_ratio)]
    return {
        "figures": {
            "duration_s": t1 - t0,
            "envelope_margin_min": float(np.min(margin[ok])) if ok.any() else float("nan"),
            "outside_envelope_s": out_s,
            "saturated_s": sat_s,
            "max_thrust_ratio": float(np.max(finite_thr)) if finite_thr.size else float("nan"),
            "outside_envelope_phases_s": out_phases,
            "saturated_phases_s": sat_phases,
            "max_tilt_deg": float(np.nanmax(np.abs(tilt_deg))) if tilt_deg is not None and np.size(tilt_deg) else None,
        },
        "series": {"margin_t_s": margin_t_s, "margin": margin, "thr_t_s": thr_t_s, "thrust_ratio": thrust_ratio, "tilt_t_s": tilt_t_s,
                   "tilt_deg": tilt_deg, "att_t_s": att_t_s, "roll": np.asarray(roll), "pitch": np.asarray(pitch)},
    }


def plot_check(res: dict, out_dir, name: str, limit: float, sources: dict) -> list:
    """One PNG: attitude, envelope margin, thrust ratios, tilts over time (sources in titles)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pathlib import Path

    from tiltsil.atomic_io import save_png

    s = res["series"]
    fig, ax = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    ax[0].plot(s["att_t_s"], np.degrees(s["roll"]), label="roll")
    ax[0].plot(s["att_t_s"], np.degrees(s["pitch"]), label="pitch")
    ax[0].set_ylabel("deg")
    ax[0].set_title(f"attitude ({sources.get('attitude')})")
    ax[0].legend(loc="upper right")
    m = np.where(np.isfinite(s["margin"]), s["margin"], np.nan)
    ax[1].plot(s["margin_t_s"], m, ".-")
    ax[1].axhline(0.0, color="r", lw=0.8)
    ax[1].set_ylabel("F_max/(m g) - chi")
    ax[1].set_title(f"envelope margin of the attitude flown ({sources.get('margin')})")
    if len(s["thr_t_s"]):
        for i in range(s["thrust_ratio"].shape[1]):
            ax[2].plot(s["thr_t_s"], s["thrust_ratio"][:, i], label=f"rotor {i + 1}")
        ax[2].legend(loc="upper right")
    ax[2].axhline(1.0, color="r", lw=0.8)
    ax[2].set_ylabel("F_i / F_max")
    ax[2].set_title(f"thrust ratios ({sources.get('thrust') or 'absent'})")
    if s["tilt_deg"] is not None and np.size(s["tilt_deg"]):
        for i in range(s["tilt_deg"].shape[1]):
            ax[3].plot(s["tilt_t_s"], s["tilt_deg"][:, i], label=f"rotor {i + 1}")
        ax[3].legend(loc="upper right")
    ax[3].set_ylabel("tilt deg")
    ax[3].set_title(f"tilt angles ({sources.get('tilt') or 'absent'})")
    ax[3].set_xlabel("time s")
    fig.tight_layout()
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    p = Path(out_dir) / f"{name}_envelope.png"
    save_png(fig, p)
    plt.close(fig)
    return [p]
