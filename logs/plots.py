"""PNG plots of a flight, like the paper's Figs. 7-9 (and 11-13 with quaternions).

* ``<name>_attitude.png``: roll/pitch/yaw vs the reference (Fig. 7/10; ZYX Euler angles fold
  at |pitch| = 90°, where roll and yaw jump through ±180°), and beside them two curves that stay
  continuous there: the *tilt angle* (between the body z axis and the vertical, acos(c_φ c_θ))
  and the quaternion vs its reference (Fig. 11; sign kept continuous, q and -q being one
  attitude), with the attitude error.
* ``<name>_position.png``: x/y/z vs the setpoint (Fig. 8/12).
* ``<name>_inputs.png``: per-rotor thrust-to-weight F_i/F_max and tilt angles (Fig. 9/13), plus
  the envelope margin of the current attitude.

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


def make_plots(data, out_dir: Path, name: str, *, title: str = "", limit: float | None = None) -> list[Path]:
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

    # ---- attitude
    fig, ax = plt.subplots(4, 1, figsize=(9, 11), sharex=True)
    for i, lab in enumerate(("roll", "pitch", "yaw")):
        ax[0].plot(t, eul[:, i], label=f"{lab}", color=f"C{i}")
        ax[0].plot(t, ref[:, i], "--", color=f"C{i}", label=f"{lab} ref")
    ax[0].set_ylabel("Euler ZYX [deg]")
    ax[0].set_title("Euler angles (fold at |pitch| = 90°: roll and yaw jump there; the panels below do not)",
                    fontsize=8)
    ax[0].legend(ncol=3, fontsize=8)
    ax[1].plot(t, tilt_angle_deg(data["euler"]), color="C0", label="tilt angle")
    ax[1].plot(t, tilt_angle_deg(data["euler_ref"]), "--", color="C0", label="tilt angle ref")
    ax[1].set_ylabel("tilt from vertical [deg]")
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
    ax[3].set_xlabel("sim time [s]")
    ax[3].legend(fontsize=8)
    fig.suptitle(f"{title}: attitude tracking")
    fig.tight_layout()
    paths.append(save_png(fig, out_dir / f"{name}_attitude.png", dpi=110))

    # ---- position
    pos, sp = data["pos"], data["pos_sp"]
    fig, ax = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for i, lab in enumerate(("x (N)", "y (E)", "z (D)")):
        ax[0].plot(t, pos[:, i], color=f"C{i}", label=lab)
        ax[0].plot(t, sp[:, i], "--", color=f"C{i}")
    ax[0].set_ylabel("position [m] (-- setpoint)")
    ax[0].legend(ncol=3, fontsize=8)
    ax[1].plot(t, data["pos_err"], color="k", label="|p_sp - p|")
    w = data["pos_window"] > 0.5
    if w.any():
        ax[1].plot(t[w], data["pos_err"][w], ".", ms=1, color="C3", label="evaluated (waypoint reached)")
    ax[1].set_ylabel("error [m]")
    ax[1].set_xlabel("sim time [s]")
    ax[1].legend(fontsize=8)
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
    til = data["tilt"]
    for i in range(4):
        ax[1].plot(t, til[:, i], color=f"C{i}", label=f"alpha{i + 1}")
    ax[1].set_ylabel("tilt [deg]")
    ax[1].legend(ncol=4, fontsize=8)
    m = data["margin"]
    ok = np.isfinite(m)
    ax[2].plot(t[ok], m[ok], ".", ms=2, color="C4", label="envelope margin F_max/mg - chi")
    infeasible = np.isneginf(m)
    if infeasible.any():  # chi = inf: the tilt limits cannot realise the envelope's wrenches at all
        ax[2].plot(t[infeasible], np.zeros(int(infeasible.sum())), "x", ms=3, color="C3", label="outside (tilt limit: chi = inf)")
    ax[2].axhline(0.0, color="k", lw=0.8, ls=":")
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

