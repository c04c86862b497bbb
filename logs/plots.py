"""PNG plots of a flight, like the paper's Figs. 7-9 (and 11-13 with quaternions).

* ``<name>_attitude.png``: roll/pitch/yaw vs the reference (Fig. 7/10; ZYX Euler angles fold
  at |pitch| = 90°, where roll and yaw jump through ±180°), and beside them two curves that stay
  continuous there: the *tilt angle* (between the body z axis and the vertical, acos(c_φ c_θ))
  and the quaternion vs its reference (Fig. 11; sign kept continuous, q and -q being one
  attitude), with the attitude error.
  When |pitch| reaches 80°, the tilt angle and quaternion come first and Euler last.
* Over MAVLink (``tiltsil mission run``) the autopilot's own setpoints -- PX4's ATTITUDE_TARGET
  and POSITION_TARGET_LOCAL_NED -- are drawn beside the vehicle's and the mission's.
* ``<name>_position.png``: x/y/z vs the setpoint (Fig. 8/12; each setpoint its own dash
  pattern, so x and y of a diagonal move are both visible), the position error and, with the
  mission's segments, the altitude and cross-track deviation from the straight path between
  waypoints (held-attitude moves shaded).
* ``<name>_inputs.png``: per-rotor thrust-to-weight F_i/F_max and tilt angles (Fig. 9/13;
  unwrapped, a tilt past ±180° is drawn continuous), plus the envelope margin of the current
  attitude (outside shaded; χ = ∞, no tilt can hold the attitude, marked at the bottom edge
  as margin −∞).

Made from :class:`logs.flight_data.FlightData`, so ``tiltsil replay`` draws the same plots from
the log's ``/telemetry`` channel. Files are written atomically (:mod:`tiltsil.atomic_io`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tiltsil.atomic_io import save_png


def _quat_from_euler_rows(e: np.ndarray) -> np.ndarray:
    """Quaternions [w, x, y, z] of ZYX Euler rows, each sign chosen continuous with the previous
    row (q and -q are the same attitude; without this the curve jumps where Euler angles fold)."""
    from tiltsil.frames import euler_to_quat

    if not len(e):
        return np.zeros((0, 4))
    q = np.array([euler_to_quat(float(r[0]), float(r[1]), float(r[2])) for r in e])
    for k in range(1, len(q)):
        if np.dot(q[k], q[k - 1]) < 0.0:
            q[k] = -q[k]
    return q


def tilt_angle_deg(euler_rad: np.ndarray) -> np.ndarray:
    """Angle [deg] between the body z axis and the NED vertical, acos(cos(roll) cos(pitch)): the
    (3, 3) element of eq. (2)'s rotation matrix. Continuous through |pitch| = 90 deg."""
    e = np.asarray(euler_rad, dtype=float)
    return np.degrees(np.arccos(np.clip(np.cos(e[..., 0]) * np.cos(e[..., 1]), -1.0, 1.0)))


#: from this |pitch| [deg] on, the attitude plot leads with the tilt angle and the quaternion
EULER_FOLD_DEG = 80.0


def unwrap_deg(a: np.ndarray) -> np.ndarray:
    """Angles [deg] per column made continuous (steps of more than 180 deg unwrapped by 360);
    NaN rows (no actuator telemetry yet) stay NaN and do not break the unwrap."""
    a = np.array(a, dtype=float)
    cols = a if a.ndim == 2 else a[:, None]
    for j in range(cols.shape[1]):
        ok = np.isfinite(cols[:, j])
        if ok.sum() > 1:
            cols[ok, j] = np.degrees(np.unwrap(np.radians(cols[ok, j])))
    return a


def _path_panel(ax, data, segments, attitude_commanded: bool = True) -> None:
    """Deviation from the straight path between waypoints (logs.transit_figures): altitude and
    cross-track, per position step, with the held-attitude moves shaded."""
    from .transit_figures import path_geometry, reference_changes

    t, pos, step = data["t"], data["pos"], data["step"]
    chg = reference_changes(data["euler_ref"])
    last = np.maximum.accumulate(np.where(chg, np.arange(len(t)), -1))
    first = True
    move = None  # the waypoint a hold keeps (as logs.transit_figures: arriving along it is no departure)
    for seg in segments:
        if seg.kind in ("takeoff", "goto"):
            move = seg
        elif not (seg.kind == "hold" and move is not None and tuple(seg.end_ned) == tuple(move.end_ned)):
            move = None
        rows = np.flatnonzero(step == seg.step)
        if not len(rows):
            continue
        path = move if seg.kind == "hold" and move is not None else seg
        g = path_geometry(pos[rows], path.start_ned, path.end_ned)
        ax.plot(t[rows], g["altitude"], color="C2", lw=1.2, label="altitude off the path" if first else None)
        ax.plot(t[rows], g["cross_track"], color="C1", lw=1.2, label="cross-track off the path" if first else None)
        if seg.kind == "goto" and attitude_commanded:
            held = last[rows] < rows[0]
            if held.any():
                ax.fill_between(t[rows], 0, 1, where=held, transform=ax.get_xaxis_transform(), color="C0", alpha=0.1, lw=0,
                                label="held-attitude move" if first else None)
        first = False
    ax.set_ylabel("off the straight path [m]")
    ax.legend(fontsize=8)


def make_plots(data, out_dir: Path, name: str, *, title: str = "", limit: float | None = None, segments=None,
               attitude_commanded: bool = True) -> list[Path]:
    """The three PNGs of the module docstring; ``segments`` (the mission's
    :class:`logs.transit_figures.PathSegment` list) adds the straight-path deviation panel
    (held-attitude moves shaded unless ``attitude_commanded`` is False: no full pose)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t = data["t"]
    paths: list[Path] = []
    if len(t) == 0:
        return paths
    eul = np.degrees(data["euler"])
    ref = np.degrees(data["euler_ref"])

    # ---- attitude: Euler angles first, unless the flight goes near |pitch| = 90 deg where they
    # fold (then the tilt angle and the quaternion are the main view and Euler comes last)
    pitch_max = float(np.nanmax(np.abs(np.concatenate([eul[:, 1], ref[:, 1]])))) if len(t) else 0.0
    folds = pitch_max >= EULER_FOLD_DEG
    fig, axs = plt.subplots(4, 1, figsize=(9, 11), sharex=True)
    order = (3, 0, 1, 2) if folds else (0, 1, 2, 3)  # panel index of: Euler, tilt, quaternion, error
    ax = [axs[order[i]] for i in range(4)]
    for i, lab in enumerate(("roll", "pitch", "yaw")):
        ax[0].plot(t, eul[:, i], label=f"{lab}", color=f"C{i}")
        ax[0].plot(t, ref[:, i], "--", color=f"C{i}", label=f"{lab} ref")
    ax[0].set_ylabel("Euler ZYX [deg]")
    ax[0].set_title(f"Euler angles, for reference only: |pitch| reaches {pitch_max:.0f}°, where ZYX Euler angles fold "
                    "(roll and yaw jump through ±180°; the attitude does not)" if folds else
                    "Euler angles (fold at |pitch| = 90°: roll and yaw jump there; tilt angle and quaternion do not)", fontsize=8)
    ax[0].legend(ncol=3, fontsize=8)
    ax[1].plot(t, tilt_angle_deg(data["euler"]), color="C0", label="tilt angle")
    ax[1].plot(t, tilt_angle_deg(data["euler_ref"]), "--", color="C0", label="tilt angle ref")
    ap_att = data["ap_euler_sp"]
    if np.isfinite(ap_att).any():  # the autopilot's own attitude setpoint (MAVLink ATTITUDE_TARGET)
        ax[1].plot(t, tilt_angle_deg(ap_att), ":", color="k", lw=1.2, label="autopilot's setpoint (ATTITUDE_TARGET)")
        apd = np.degrees(ap_att)
        for i in range(3):
            ax[0].plot(t, apd[:, i], ":", color=f"C{i}", lw=1.2, label="autopilot's setpoint (ATTITUDE_TARGET)" if i == 0 else None)
    ax[1].set_ylabel("tilt from vertical [deg]")
    if folds:
        ax[1].set_title("tilt angle acos(cos φ cos θ) and quaternion: continuous through |pitch| = 90°", fontsize=8)
    ax[1].legend(ncol=2, fontsize=8)
    step = max(1, len(t) // 4000)
    tq = t[::step]
    q = _quat_from_euler_rows(data["euler"][::step])
    qr = _quat_from_euler_rows(data["euler_ref"][::step])
    for i, lab in enumerate(("w", "x", "y", "z")):
        ax[2].plot(tq, q[:, i], color=f"C{i}", label=f"q{lab}")
        ax[2].plot(tq, qr[:, i], "--", color=f"C{i}")
    ax[2].set_ylabel("quaternion (-- ref)")
    ax[2].legend(ncol=4, fontsize=8)
    ax[3].plot(t, data["att_err"], color="k", label="attitude error (rotation angle to the reference)")
    w = data["att_window"] > 0.5
    if w.any():
        ax[3].plot(t[w], data["att_err"][w], ".", ms=1, color="C3", label="evaluated (reference settled)")
    ax[3].set_ylabel("error [deg]")
    ax[3].legend(fontsize=8)
    axs[-1].set_xlabel("sim time [s]")
    fig.suptitle(f"{title}: attitude tracking")
    fig.tight_layout()
    paths.append(save_png(fig, out_dir / f"{name}_attitude.png", dpi=110))

    # ---- position
    pos, sp = data["pos"], data["pos_sp"]
    n_pan = 3 if segments else 2
    fig, ax = plt.subplots(n_pan, 1, figsize=(9, 3.5 * n_pan), sharex=True)
    # setpoints: each its own dash pattern and width, so equal setpoints (x = y in a diagonal move) stay visible
    sp_style = ({"ls": (0, (7, 3)), "lw": 3.0, "alpha": 0.55}, {"ls": (0, (2, 2)), "lw": 1.4, "alpha": 1.0}, {"ls": "--", "lw": 1.2, "alpha": 1.0})
    for i, lab in enumerate(("x (N)", "y (E)", "z (D)")):
        ax[0].plot(t, pos[:, i], color=f"C{i}", label=lab)
    for i, lab in enumerate(("x", "y", "z")):
        ax[0].plot(t, sp[:, i], color=f"C{i}", label=f"{lab} setpoint", **sp_style[i])
    ap_pos = data["ap_pos_sp"]
    if np.isfinite(ap_pos).any():  # the autopilot's own position setpoint (MAVLink POSITION_TARGET_LOCAL_NED)
        for i in range(3):
            ax[0].plot(t, ap_pos[:, i], "-", color="k", lw=0.8, alpha=0.8,
                       label="autopilot's setpoint (POSITION_TARGET_LOCAL_NED)" if i == 0 else None)
    ax[0].set_ylabel("position [m]")
    ax[0].legend(ncol=4, fontsize=7)
    ax[1].plot(t, data["pos_err"], color="k", label="|p_sp - p|")
    w = data["pos_window"] > 0.5
    if w.any():
        ax[1].plot(t[w], data["pos_err"][w], ".", ms=1, color="C3", label="evaluated (waypoint reached)")
    ax[1].set_ylabel("error [m]")
    ax[1].legend(fontsize=8)
    if segments:
        _path_panel(ax[2], data, segments, attitude_commanded)
    ax[-1].set_xlabel("sim time [s]")
    fig.suptitle(f"{title}: position tracking")
    fig.tight_layout()
    paths.append(save_png(fig, out_dir / f"{name}_position.png", dpi=110))

    # ---- control inputs
    fig, ax = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    thr = data["thrust_ratio"]
    for i in range(4):
        ax[0].plot(t, thr[:, i], color=f"C{i}", label=f"F{i + 1}/F_max")
    ax[0].axhline(1.0, color="k", lw=0.8, ls=":")
    ax[0].set_ylabel("thrust / limit")
    ax[0].legend(ncol=4, fontsize=8)
    til = unwrap_deg(data["tilt"])  # a tilt past +-180 deg is the same rotor angle: drawn continuous
    for i in range(4):
        ax[1].plot(t, til[:, i], color=f"C{i}", label=f"alpha{i + 1}")
    ax[1].set_ylabel("tilt [deg] (unwrapped)")
    ax[1].legend(ncol=4, fontsize=8)
    m = data["margin"]
    ok = np.isfinite(m)
    ax[2].plot(t[ok], m[ok], ".", ms=2, color="C4", label="envelope margin F_max/mg - chi")
    infeasible = np.isneginf(m)
    ax[2].axhline(0.0, color="k", lw=0.8, ls=":")
    if ok.any():
        lo, hi = float(np.min(m[ok])), float(np.max(m[ok]))
        pad = 0.08 * max(hi - lo, 1e-3)
        ax[2].set_ylim(min(lo, 0.0) - pad, max(hi, 0.0) + pad)
    else:
        ax[2].set_ylim(-1.0, 0.5)
        if not infeasible.any():
            ax[2].text(0.5, 0.75, "no envelope margin samples in this record", transform=ax[2].transAxes, ha="center", fontsize=8)
    ax[2].axhspan(-1e9, 0.0, color="C3", alpha=0.08, lw=0, label="outside the envelope (margin < 0)")
    ax[2].set_ylim(*ax[2].get_ylim())
    if infeasible.any():  # chi = inf: no tilt can realise the envelope's wrenches: outside, margin -inf (bottom edge)
        ax[2].plot(t[infeasible], np.full(int(infeasible.sum()), 0.02), "v", ms=4, color="C3",
                   transform=ax[2].get_xaxis_transform(), clip_on=False,
                   label="outside, margin −∞ (no tilt holds this attitude: χ = ∞)")
    sat = data["saturated"] > 0.5
    if sat.any():
        ax[2].fill_between(t, 0, 1, where=sat, transform=ax[2].get_xaxis_transform(), color="C3", alpha=0.2, label="rotor at limit")
    ax[2].set_ylabel("margin")
    ax[2].set_xlabel("sim time [s]")
    ax[2].legend(fontsize=8)
    fig.suptitle(f"{title}: control inputs" + (f" (F_max = {limit:g} m g)" if limit else ""))
    fig.tight_layout()
    paths.append(save_png(fig, out_dir / f"{name}_inputs.png", dpi=110))
    return paths

