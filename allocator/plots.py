"""Figures 1-4 (and 15-16 for the §V vehicle) and the CSV outputs, all written crash-safely
(:mod:`tiltsil.atomic_io`)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from tiltsil.atomic_io import save_png  # noqa: E402

from .tables import write_csv  # noqa: E402,F401  (re-exported: plots.write_csv was its old home)

#: Fig. 1's colour for attitudes the tilt limits alone rule out (chi = inf), distinct from the
#: chi colour map (whose low end is a light yellow, not blank) and from the red largest square.
TILT_INFEASIBLE_COLOUR = "#6e6e6e"


def save_figure(fig, path: str | Path, dpi: int = 130) -> Path:
    return save_png(fig, path, dpi=dpi, bbox_inches="tight")


# ---------------------------------------------------------------- figures
def fig_envelope(summary, title: str = ""):
    """Fig. 1 / 15: chi map, the feasible set's boundary (Algorithm 1) and the largest square."""
    g = summary.grid
    a = g.angles_deg
    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    finite = np.isfinite(g.chi)
    chi = np.where(finite, g.chi, np.nan)
    im = ax.pcolormesh(a, a, chi.T, shading="nearest", cmap="YlGnBu", alpha=0.75)
    fig.colorbar(im, ax=ax, label=r"required $\chi$ = max rotor thrust / $mg$")
    handles = []
    if not finite.all():  # tilt-infeasible cells in their own colour, never confused with low chi
        mask = np.where(~finite, 1.0, np.nan)
        ax.pcolormesh(a, a, mask.T, shading="nearest", cmap=ListedColormap([TILT_INFEASIBLE_COLOUR]), alpha=0.45)
        handles.append(Patch(color=TILT_INFEASIBLE_COLOUR, alpha=0.45, label=r"tilt-infeasible ($\chi = \infty$)"))
    if g.feasible.any() and not g.feasible.all():
        ax.contour(a, a, g.margin.T if np.all(np.isfinite(g.chi)) else np.where(g.feasible, 1.0, -1.0).T,
                   levels=[0.0], colors="tab:blue", linewidths=1.8)
    b = summary.boundary
    if len(b):
        ax.plot(b[:, 0], b[:, 1], ".", ms=2.5, color="tab:blue", label=f"Algorithm 1 boundary points ({len(b)})")
    s = summary.max_square_exact_deg
    if np.isfinite(s) and s > 0:
        ax.fill([-s, s, s, -s], [-s, -s, s, s], color="tab:red", alpha=0.3,
                label=rf"largest square $|\phi|,|\theta| \leq$ {s:.4f}°")
    ax.set_xlabel(r"roll $\phi$ [deg]")
    ax.set_ylabel(r"pitch $\theta$ [deg]")
    ax.set_xlim(-90, 90)
    ax.set_ylim(-90, 90)
    ax.set_aspect("equal")
    ax.set_title(title or f"Feasible set S ({g.vertices} vertices, limit {g.limit:g} mg)")
    h, _ = ax.get_legend_handles_labels()
    ax.legend(handles=h + handles, loc="lower left", fontsize=7)
    return fig


def fig_sca(result, bisection_deg: float | None = None, title: str = ""):
    """Fig. 2: theta_k of every (q, j) SCA sequence."""
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    cmap = plt.get_cmap("tab10")
    styles = {1: "-", 2: "--", 3: "-.", 4: ":"}
    for r in result.runs:
        ax.plot(range(len(r.theta_deg)), r.theta_deg, marker="o" if r.family == 1 else "x", ms=3, lw=1.0,
                color=cmap((r.j - 1) % 10), alpha=0.85, ls=styles[r.q])
    for j in range(1, 9):
        ax.plot([], [], color=cmap(j - 1), label=f"N{j}")
    for q in range(1, 5):
        ax.plot([], [], color="k", ls=styles[q], label=f"q = {q}")
    if any(r.family == -1 for r in result.runs):
        ax.plot([], [], "kx", label="eq. (59) family")
    if bisection_deg is not None:
        ax.axhline(bisection_deg, color="k", lw=0.8, ls=":", label=f"bisection {bisection_deg:.6f}°")
    ax.set_xlabel("SCA iteration k")
    ax.set_ylabel(r"$\theta_k$ [deg]")
    ax.set_title(title or rf"SCA convergence, min over (q, j): $\theta^{{max}}$ = {result.theta_max_deg:.6f}°")
    ax.legend(fontsize=6, ncol=3)
    ax.grid(alpha=0.3)
    return fig


def fig_min_thrust(curves, title: str = ""):
    """Fig. 3: chi_1 along theta = +phi and theta = -phi."""
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for a, (lab, st) in enumerate((("θ = φ", "-"), ("θ = −φ", "--"))):
        ax.plot(curves.phi_deg, curves.chi[a], st, label=lab)
    ax.axhline(curves.limit, color="tab:red", lw=0.8, ls=":", label=f"vehicle limit {curves.limit:g}")
    if np.isfinite(curves.chi1_max):
        ax.axhline(curves.chi1_max, color="k", lw=0.8, ls=":", label=rf"max $\chi_1$ = {curves.chi1_max:.4f}")
    ax.set_xlabel(r"$\phi$ [deg]")
    ax.set_ylabel(r"$\chi_1$ (per-rotor thrust / $mg$)")
    ax.set_xlim(-90, 90)
    ax.set_title(title or "Minimum thrust-to-weight, eqs. (51)-(52)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def fig_disturbance(curves, cfg, d_marker: float | None = None, title: str = ""):
    """Fig. 4 / 16: D(phi) (eq. (55)) and the wind speed of eq. (56) under the chosen reading."""
    from .disturbance import d_to_wind

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.plot(curves.phi_deg, curves.d[0], "-", label="θ = φ")
    ax.plot(curves.phi_deg, curves.d[1], "--", label="θ = −φ")
    if d_marker is not None:
        ax.axhline(d_marker, color="tab:red", lw=0.8, ls=":", label=f"D = {d_marker:.4f}")
    ax.set_xlabel(r"$\phi$ [deg]")
    ax.set_ylabel("max disturbance bound D [N, N m]")
    ax2 = ax.twinx()
    ax2.plot(curves.phi_deg, d_to_wind(cfg, curves.d_min, curves.reading), color="tab:green", lw=0.9)
    ax2.set_ylabel(f"wind speed $v_m$ [m/s] (reading '{curves.reading}')", color="tab:green")
    ax.set_title(title or "Disturbance bound, eqs. (54)-(56)")
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(alpha=0.3)
    return fig
