"""Figures 1-4 (and 15-16 for the §V vehicle) and the CSV outputs, all written crash-safely
(:mod:`tiltsil.atomic_io`)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from tiltsil.atomic_io import save_png  # noqa: E402

from .tables import write_csv  # noqa: E402,F401  (re-exported: plots.write_csv was its old home)

#: Fig. 1's colour for attitudes the tilt limits alone rule out (chi = inf), distinct from the
#: chi colour map (whose low end is a light yellow, not blank) and from the red largest square.
TILT_INFEASIBLE_COLOUR = "#6e6e6e"


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    """PNG at ``dpi``; a figure laid out by hand (``fig.tiltsil_fixed_layout``) is drawn once,
    the others with ``bbox_inches="tight"`` (a second draw)."""
    kw = {} if getattr(fig, "tiltsil_fixed_layout", False) else {"bbox_inches": "tight"}
    return save_png(fig, path, dpi=dpi, **kw)


# ---------------------------------------------------------------- figures
def fig_envelope(summary, title: str = ""):
    """Fig. 1 / 15: chi map (an image: one cell per grid attitude, colours exactly the colour
    bar's), the vehicle's limit marked on the colour bar and drawn as the feasible set's
    boundary, Algorithm 1's boundary points and the largest square as an outline."""
    g = summary.grid
    a = np.asarray(g.angles_deg, dtype=float)
    fig = plt.figure(figsize=(6.6, 5.6))
    fig.tiltsil_fixed_layout = True  # drawn once (save_figure): Fig. 1 is on the envelope grid command's clock
    ax = fig.add_axes((0.10, 0.09, 0.66, 0.82))
    cax = fig.add_axes((0.80, 0.09, 0.035, 0.82))
    finite = np.isfinite(g.chi)
    chi = np.where(finite, g.chi, np.nan)
    half = 0.5 * (a[1] - a[0]) if len(a) > 1 else 0.5
    ext = (a[0] - half, a[-1] + half, a[0] - half, a[-1] + half)
    cmap = plt.get_cmap("YlGnBu").with_extremes(bad=TILT_INFEASIBLE_COLOUR)  # chi = inf: the tilt limits alone rule it out
    im = ax.imshow(np.ma.masked_invalid(chi.T), origin="lower", extent=ext, cmap=cmap, interpolation="nearest", aspect="equal")
    cb = fig.colorbar(im, cax=cax, label="required χ = max rotor thrust / mg")
    lo, hi = im.get_clim()
    if not lo <= g.limit <= hi:  # the colour bar always reaches the limit (every finite chi may be below it)
        lo, hi = min(lo, g.limit), max(hi, g.limit * 1.02)
        im.set_clim(lo, hi)
    handles = []
    if lo <= g.limit <= hi:  # the vehicle's limit on the colour bar: a red line and its own tick
        cb.ax.axhline(g.limit, color="tab:red", lw=2.0)
        ticks = [float(x) for x in cb.get_ticks() if lo <= x <= hi]
        step = (ticks[1] - ticks[0]) if len(ticks) > 1 else (hi - lo)
        ticks = sorted([x for x in ticks if abs(x - g.limit) > 0.45 * step] + [float(g.limit)])
        cb.set_ticks(ticks)
        cb.set_ticklabels([f"limit {x:g}" if x == g.limit else f"{x:.3g}" for x in ticks])
        for lab in cb.ax.get_yticklabels():
            if lab.get_text().startswith("limit"):
                lab.set_color("tab:red")
                lab.set_fontweight("bold")
    if not finite.all():
        handles.append(Patch(color=TILT_INFEASIBLE_COLOUR, label="tilt-infeasible (χ = ∞)"))
    if g.feasible.any() and not g.feasible.all():
        ax.contour(a, a, g.margin.T if np.all(np.isfinite(g.chi)) else np.where(g.feasible, 1.0, -1.0).T,
                   levels=[0.0], colors="tab:red", linewidths=1.2, linestyles="--")
        handles.append(Line2D([], [], color="tab:red", lw=1.2, ls="--", label=f"boundary of S (inside: χ ≤ {g.limit:g})"))
    b = summary.boundary
    if len(b):
        ax.plot(b[:, 0], b[:, 1], ".", ms=2.0, color="k", label=f"Algorithm 1 boundary points ({len(b)})")
    s = summary.max_square_exact_deg
    if np.isfinite(s) and s > 0:
        ax.plot([-s, s, s, -s, -s], [-s, -s, s, s, -s], color="tab:orange", lw=2.0,
                label=f"largest square |φ|, |θ| ≤ {s:.4f}°")
    ax.set_xlabel("roll φ [deg]")
    ax.set_ylabel("pitch θ [deg]")
    ax.set_xlim(-90, 90)
    ax.set_ylim(-90, 90)
    ax.set_title(title or f"Feasible set S ({g.vertices} vertices, limit {g.limit:g} mg)")
    h, _ = ax.get_legend_handles_labels()
    ax.legend(handles=h + handles, loc="lower left", fontsize=7, framealpha=0.9)
    return fig


#: a run whose converged theta is within this of the minimum is *binding* (Fig. 2) [deg]
BINDING_TOL_DEG = 1e-3


def fig_sca(result, bisection_deg: float | None = None, title: str = ""):
    """Fig. 2: theta_k of the SCA sequences. theta_max (eq. (30)) is the *minimum* over the runs'
    converged theta, so the runs that reach it (within :data:`BINDING_TOL_DEG`) are drawn one by
    one; the others as the band between their lowest and highest theta_k (a run that stopped
    early keeps its last value)."""
    fig, ax = plt.subplots(figsize=(6.8, 4.4))
    runs = list(result.runs)
    tmax = result.theta_max_deg
    binding = [r for r in runs if r.theta_max_deg <= tmax + BINDING_TOL_DEG]
    rest = [r for r in runs if r.theta_max_deg > tmax + BINDING_TOL_DEG]
    if rest:
        n = max(len(r.theta_deg) for r in rest)
        m = np.array([list(r.theta_deg) + [r.theta_deg[-1]] * (n - len(r.theta_deg)) for r in rest])
        ax.fill_between(range(n), m.min(axis=0), m.max(axis=0), color="0.75", alpha=0.6, lw=0,
                        label=f"the other {len(rest)} runs (range of θ_k; converged: " + _range_text(m[:, -1]) + ")")
    cmap = plt.get_cmap("tab10")
    groups: dict[tuple, list] = {}  # binding runs with the same theta_k sequence: one curve
    for r in binding:
        groups.setdefault(tuple(np.round(r.theta_deg, 6)), []).append(r)
    for i, (seq, rs) in enumerate(list(groups.items())[:8]):
        names = ", ".join(r.label for r in rs[:4]) + (f" +{len(rs) - 4}" if len(rs) > 4 else "")
        ax.plot(range(len(seq)), seq, marker="o" if rs[0].family == 1 else "x", ms=3.5, lw=1.4, color=cmap(i % 10),
                label=f"binding: {names}")
    if len(groups) > 8:
        ax.plot([], [], " ", label=f"+ {len(groups) - 8} more binding sequences")
    ax.axhline(tmax, color="tab:red", lw=1.0, ls="--", label=f"θmax = min over the {len(runs)} runs = {tmax:.6f}°")
    if bisection_deg is not None:
        ax.axhline(bisection_deg, color="k", lw=0.8, ls=":", label=f"bisection {bisection_deg:.6f}°")
    ax.set_xlabel("SCA iteration k")
    ax.set_ylabel("θ_k [deg]")
    ax.set_title(title or f"SCA convergence: θmax = {tmax:.6f}° (min over runs)")
    ax.legend(fontsize=6.5, loc="lower right")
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
        ax.axhline(d_marker, color="tab:red", lw=0.8, ls=":",
                   label=f"D = {d_marker:.4f} (v_m = {float(d_to_wind(cfg, d_marker, curves.reading)):.2f} m/s)")
    ax.set_xlabel(r"$\phi$ [deg]")
    ax.set_ylabel("max disturbance bound D [N, N m]")
    # the wind axis is D's own axis read through eq. (56), v_m = sqrt(D / (k rho A C_d)): the same
    # heights are the same D, so a curve crosses the D line exactly where its wind is that D's
    def fwd(d):
        return d_to_wind(cfg, d, curves.reading)

    c = float(1.0 / d_to_wind(cfg, 1.0, curves.reading) ** 2)  # D per (m/s)^2

    def inv(v):
        return c * np.square(np.maximum(v, 0.0))

    ax.set_ylim(bottom=0.0)
    ax2 = ax.secondary_yaxis("right", functions=(fwd, inv))
    ax2.set_ylabel(f"wind speed v_m of that D [m/s] (eq. (56), '{curves.reading}')", color="tab:green")
    ax2.tick_params(axis="y", colors="tab:green")
    top = ax.get_ylim()[1]
    vmax = float(fwd(top))
    ticks, last = [0.0], 0.0  # round wind speeds, at least a tenth of the axis apart (v ~ sqrt D crowds near 0)
    step = max(0.25, float(np.round(vmax / 8.0 * 4.0) / 4.0))
    for v in np.arange(step, vmax + 1e-9, step / 2.0):
        if inv(v) - inv(last) >= top / 10.0:
            ticks.append(float(v))
            last = v
    ax2.set_yticks(ticks)
    ax.set_title(title or "Disturbance bound, eqs. (54)-(56)")
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(alpha=0.3)
    return fig


def _range_text(x) -> str:
    lo, hi = float(np.min(x)), float(np.max(x))
    return f"{lo:.2f}°" if round(lo, 2) == round(hi, 2) else f"{lo:.2f}–{hi:.2f}°"
