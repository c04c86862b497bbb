"""The computations behind each ``tiltsil envelope`` command, their CSV/PNG outputs, and the Markdown
report that strings them together (``tiltsil envelope report``).

Each ``run_*`` function returns ``(result_dict, written_paths)``; ``result_dict`` is exactly what
``--json`` prints. Files are written only when ``out`` is given, always atomically
(:mod:`allocator.plots`).
"""

from __future__ import annotations

import datetime as _dt
import math
import sys
from pathlib import Path

import numpy as np

from tiltsil.atomic_io import atomic_write_text, ensure_dir
from tiltsil.config import VehicleConfig

from .disturbance import (
    DEFAULT_READING, WIND_READINGS, angle_at_d, d_bound_cvx, disturbance_curves, wind_to_d,
)
from .envelope import diagonal_limit_deg, summarize
from .feasibility import check_attitude
from .min_thrust import min_thrust_curves
from .tables import write_csv

# matplotlib (``.plots``) and cvxpy (``.sca``, ``d_bound_cvx``) are imported inside the functions
# that use them, so ``tiltsil envelope check`` starts without them (docs/ARCHITECTURE.md, start-up).

#: The paper's numbers, by config name (for the report's comparison column).
PAPER_VALUES = {
    "paper_pil": {
        "diagonal": ("61.1321° (eq. (50))", 61.1321),
        "chi1": ("0.57 (§III-B)", 0.57),
        "d_1ms": ("0.034 (§V, eq. (56))", 0.034),
    },
    "paper_min_thrust": {"all_feasible": ("every attitude (§III-B)", None)},
    "inhouse_hw": {
        "diagonal": ("41° (Fig. 15)", 41.0),
        "angle_at_d": ("40° at ~1 m/s wind (Fig. 16)", 40.0),
        "d_1ms": ("0.034 (§V)", 0.034),
    },
}


def json_safe(obj):
    """Non-finite floats -> None (strict JSON has no inf/nan); numpy scalars -> Python."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


def _out(out) -> Path | None:
    return ensure_dir(out) if out is not None else None


def _figure(name: str, path: Path, *args) -> Path:
    """Draw ``plots.<name>(*args)`` and save it atomically (matplotlib is imported only here)."""
    if __package__ + ".plots" not in sys.modules:
        from tiltsil.kernel_load import gc_paused

        with gc_paused():  # matplotlib's import: no garbage, and not walked by later collections
            from . import plots
    from . import plots

    return plots.save_figure(getattr(plots, name)(*args), path)


# ---------------------------------------------------------------- grid (Fig. 1)
def run_grid(cfg: VehicleConfig, *, out=None, vertices="paper", method="fast", progress=None, figures=True):
    s = summarize(cfg, vertices=vertices, method=method, progress=progress)
    res = s.to_dict()
    files = []
    if (o := _out(out)) is not None:
        g = s.grid
        P, T = np.meshgrid(g.angles_deg, g.angles_deg, indexing="ij")
        files.append(write_csv(
            o / "envelope_grid.csv", ["phi_deg", "theta_deg", "chi", "margin", "feasible"],
            zip(P.ravel().tolist(), T.ravel().tolist(), g.chi.ravel().tolist(), g.margin.ravel().tolist(),
                g.feasible.ravel().astype(int).tolist()),
        ))
        files.append(write_csv(o / "envelope_boundary.csv", ["phi_deg", "theta_deg"], s.boundary.tolist()))
        if figures:
            files.append(_figure("fig_envelope", o / "fig1_envelope.png", s, f"{cfg.name}: feasible set S (Fig. 1)"))
    return res, files, s


def binding_at_limit(cfg: VehicleConfig, limit_deg: float, vertices: str = "paper") -> dict:
    """What stops the diagonal at ``limit_deg``: checked 1e-4 deg beyond it. ``kind`` is "thrust"
    (a rotor would exceed F_max) or "tilt" (the tilt limits alone cannot produce some wrench)."""
    if not math.isfinite(limit_deg) or limit_deg >= 90.0:
        return {"kind": "none", "wrench": None, "rotor": None, "chi_at_limit": None}
    at = check_attitude(cfg, limit_deg, limit_deg, vertices=vertices)
    past = check_attitude(cfg, limit_deg + 1e-4, limit_deg + 1e-4, vertices=vertices)
    tilt = not math.isfinite(past.chi)
    return {
        "kind": "tilt" if tilt else "thrust",
        "wrench": past.binding_wrench,
        "rotor": None if tilt else past.binding_rotor,
        "chi_at_limit": at.chi,
    }


# ---------------------------------------------------------------- max attitude (Fig. 2)
def run_max_attitude(cfg: VehicleConfig, *, out=None, vertices="paper", method="fast", progress=None, figures=True):
    from .sca import run_sca

    sca = run_sca(cfg, progress=progress)
    bis = min(diagonal_limit_deg(cfg, s, vertices=vertices, method=method) for s in (1, -1))
    res = sca.to_dict()
    res["bisection_deg"] = bis
    res["sca_minus_bisection_deg"] = sca.theta_max_deg - bis
    res["bisection_method"] = method
    res["bisection_vertices"] = vertices
    res["binds"] = binding_at_limit(cfg, bis, vertices)
    files = []
    if (o := _out(out)) is not None:
        rows = []
        for r in sca.runs:
            for k, th in enumerate(r.theta_deg):
                rows.append([r.label, r.family, r.q, r.j, k, th,
                             r.step_norm[k - 1] if k else math.nan, r.dtheta_rad[k - 1] if k else math.nan, r.stop])
        files.append(write_csv(
            o / "sca_history.csv",
            ["run", "family", "q", "j", "k", "theta_deg", "step_norm", "dtheta_rad", "stop"], rows))
        if figures:
            files.append(_figure("fig_sca", o / "fig2_sca.png", sca, bis,
                                 f"{cfg.name}: SCA (Fig. 2), θmax = {sca.theta_max_deg:.6f}°"))
    return res, files, sca


# ---------------------------------------------------------------- min thrust (Fig. 3)
def run_min_thrust(cfg: VehicleConfig, *, out=None, method="fast", progress=None, figures=True):
    c = min_thrust_curves(cfg, method=method, progress=progress)
    res = c.to_dict()
    ch = c.chi
    fin = ch[np.isfinite(ch)]
    res["chi1_max_finite"] = float(fin.max()) if fin.size else math.nan
    if not np.all(np.isfinite(ch)):
        res["tilt_infeasible_from_deg"] = float(np.min(np.abs(c.phi_deg[np.any(~np.isfinite(ch), axis=0)])))
    files = []
    if (o := _out(out)) is not None:
        rows = [[p, ch[0, m], ch[1, m]] + list(c.chi_j[0, :, m]) + list(c.chi_j[1, :, m])
                for m, p in enumerate(c.phi_deg)]
        k = c.chi_j.shape[1]
        hdr = ["phi_deg", "chi1_theta_eq_phi", "chi1_theta_eq_minus_phi"]
        hdr += [f"a1_w{j + 1}" for j in range(k)] + [f"a2_w{j + 1}" for j in range(k)]
        files.append(write_csv(o / "min_thrust.csv", hdr, rows))
        if figures:
            files.append(_figure("fig_min_thrust", o / "fig3_min_thrust.png", c,
                                 f"{cfg.name}: minimum thrust-to-weight (Fig. 3)"))
    return res, files, c


# ---------------------------------------------------------------- disturbance (Figs. 4, 16)
def run_disturbance(cfg: VehicleConfig, *, out=None, vertices="paper", method="fast", d=None,
                    reading=DEFAULT_READING, wind_m_s=1.0, progress=None, figures=True):
    c = disturbance_curves(cfg, method=method, reading=reading, progress=progress)
    d_used = float(wind_to_d(cfg, wind_m_s, reading)) if d is None else float(d)
    ang = angle_at_d(cfg, d_used, vertices=vertices)
    res = {
        "d_max": c.d_max,
        "angle_deg_at_d": ang,
        "d": d_used,
        "d_source": "--d" if d is not None else f"{wind_m_s:g} m/s wind, reading '{reading}'",
        "angle_deg_at_d0": angle_at_d(cfg, 0.0, vertices=vertices),
        "wind_reading": reading,
        "d_of_1ms_wind": {r: float(wind_to_d(cfg, 1.0, r)) for r in WIND_READINGS},
        "angle_deg_at_1ms_wind": {r: angle_at_d(cfg, float(wind_to_d(cfg, 1.0, r)), vertices=vertices)
                                  for r in WIND_READINGS},
        "method": method,
    }
    # cross-check eq. (54) as one SOCP on a few attitudes
    if method == "fast":
        k = np.linspace(0, len(c.phi_deg) - 1, 7).round().astype(int)
        worst = 0.0
        for m in k:
            p = math.radians(c.phi_deg[m])
            for a, s in enumerate((1.0, -1.0)):
                v = d_bound_cvx(cfg, p, s * p)
                v = 0.0 if not math.isfinite(v) else v
                worst = max(worst, abs(v - c.d[a, m]))
        res["cvxpy_check_max_abs_diff"] = worst
    files = []
    if (o := _out(out)) is not None:
        from .disturbance import d_to_wind

        rows = [[p, c.d[0, m], c.d[1, m], c.d_min[m], float(d_to_wind(cfg, c.d_min[m], reading)),
                 int(c.feasible[0, m]), int(c.feasible[1, m])] for m, p in enumerate(c.phi_deg)]
        files.append(write_csv(
            o / "disturbance.csv",
            ["phi_deg", "d_theta_eq_phi", "d_theta_eq_minus_phi", "d_min", f"wind_m_s_{reading}",
             "feasible_at_d0_plus", "feasible_at_d0_minus"], rows))
        if figures:
            files.append(_figure("fig_disturbance", o / "fig4_disturbance.png", c, cfg, d_used,
                                 f"{cfg.name}: disturbance bound (Fig. 4 / 16)"))
    return res, files, c


def run_check(cfg: VehicleConfig, phi_deg: float, theta_deg: float, *, vertices="paper", method="fast"):
    """The AttitudeCheck dict plus ``binds``: "thrust" (the hardest wrench is limited by rotor
    ``binding_rotor``'s thrust; feasible iff its margin >= 0) or "tilt". Where the tilt limits make
    a wrench impossible (chi = inf) there is no binding rotor and no meaningful per-rotor solution,
    so those fields are null rather than the solver's placeholder values."""
    d = check_attitude(cfg, phi_deg, theta_deg, vertices=vertices, method=method).to_dict()
    if not math.isfinite(d["chi"]):
        d["binds"] = "tilt"
        d["binding_rotor"] = None
        d["rotor_thrust_ratio"] = None
        d["rotor_tilt_deg"] = None
    else:
        d["binds"] = "thrust"
    return d


# ---------------------------------------------------------------- report
def _f(x, nd=4):
    if x is None:
        return "—"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        if not math.isfinite(x):
            return "∞" if x > 0 else ("−∞" if x < 0 else "nan")
        return f"{x:.{nd}f}"
    return str(x)


def build_report(cfg: VehicleConfig, out, *, vertices="paper", method="fast", d=None,
                 reading=DEFAULT_READING, progress=None) -> tuple[dict, list[Path]]:
    """Run every command for one config and write ``report.md`` + figures + CSVs into ``out``."""
    o = ensure_dir(out)
    g, f1, _ = run_grid(cfg, out=o, vertices=vertices, method=method, progress=progress)
    m, f2, sca = run_max_attitude(cfg, out=o, vertices=vertices, progress=progress)
    t, f3, _ = run_min_thrust(cfg, out=o, progress=progress)
    dd, f4, _ = run_disturbance(cfg, out=o, vertices=vertices, d=d, reading=reading, progress=progress)
    hover = run_check(cfg, 0.0, 0.0, vertices=vertices)
    diag = g["diagonal_limit_deg"]
    pv = PAPER_VALUES.get(cfg.name, {})

    def paper(key):
        return pv.get(key, ("—", None))[0]

    e = cfg.envelope
    L = []
    L.append(f"# Feasibility envelope report: `{cfg.name}`\n")
    L.append(f"{cfg.description}\n")
    L.append(f"Config `{cfg.source}`; generated {_dt.datetime.now(_dt.timezone.utc):%Y-%m-%d %H:%M UTC} by "
             "`tiltsil envelope report`.\n")
    L.append("| parameter | value |\n|---|---|")
    L.append(f"| mass m, weight mg | {cfg.airframe.mass_kg:g} kg, {cfg.weight_n:.4g} N |")
    L.append(f"| per-rotor limit F_max/(mg) | {cfg.rotor.max_thrust_to_weight:g} |")
    L.append(f"| arm l, k_m/k_f | {cfg.airframe.arm_length_m:g} m, {cfg.rotor.km_over_kf_m:g} m |")
    L.append(f"| tilt range | ±{cfg.tilt.range_deg:g}°{' (f_v ≥ 0, eq. (58))' if cfg.upward_only else ''} |")
    L.append(f"| margins ε, γ (eq. (14)) | {e.force_margin_n:g} N, {e.moment_margin_nm:g} N m |")
    L.append(f"| vertex set / grid method | {vertices} / {method} |\n")

    L.append("## Summary\n")
    L.append("| quantity | tiltsil | paper |\n|---|---|---|")
    L.append(f"| diagonal limit φmax = θmax (bisection, 1e-7°) | {_f(diag, 6)}° | {paper('diagonal')} |")
    L.append(f"| SCA, eq. (30) | {_f(m['theta_max_deg'], 6)}° ({m['sca_runs']} runs, binding {m['sca_binding']}) | "
             f"{paper('diagonal')} |")
    L.append(f"| largest square (1° grid / exact edge bisection) | {_f(g['max_square_deg'], 0)}° / "
             f"{_f(g['max_square_exact_deg'], 6)}° | — |")
    L.append(f"| max θ at φ = 0 / max φ at θ = 0 | {_f(g['max_theta_deg_at_phi0'], 6)}° / "
             f"{_f(g['max_phi_deg_at_theta0'], 6)}° | — |")
    L.append(f"| feasible fraction of the 1° grid | {_f(g['feasible_fraction'])} | — |")
    L.append(f"| χ1 max (eqs. (51)-(52)) | {_f(t['chi1_max'])} at {_f(t['chi1_at_deg'], 1)}° | {paper('chi1')} |")
    L.append(f"| every attitude feasible at this F_max | {_f(t['all_feasible'])} | {paper('all_feasible')} |")
    L.append(f"| D max (hover) | {_f(dd['d_max'])} | — |")
    L.append(f"| D of 1 m/s wind ({reading} reading) | {_f(dd['d_of_1ms_wind'][reading])} | {paper('d_1ms')} |")
    L.append(f"| diagonal limit at D = {_f(dd['d'])} | {_f(dd['angle_deg_at_d'], 4)}° | {paper('angle_at_d')} |\n")

    L.append("## Feasible set (Fig. 1, Algorithm 1)\n")
    L.append("![Fig. 1](fig1_envelope.png)\n")
    L.append("Grid: `envelope_grid.csv` (181 × 181 attitudes, exact margin = limit − χ), "
             f"boundary points `envelope_boundary.csv`. Grid time {g['grid_seconds']:.2f} s ({method}). "
             f"Largest χ on the grid: {_f(g['chi_max_on_grid'])}.\n")
    b = m["binds"]
    if b["kind"] == "tilt":
        L.append(f"What binds at the diagonal limit: the **tilt limits** (f_v ≥ 0, eq. (58)) -- just beyond it wrench "
                 f"`{b['wrench']}` cannot be produced at any thrust; the thrust needed at the limit is only "
                 f"χ = {_f(b['chi_at_limit'])} (limit {cfg.rotor.max_thrust_to_weight:g}).\n")
    elif b["kind"] == "thrust":
        L.append(f"What binds at the diagonal limit: **rotor thrust** -- wrench `{b['wrench']}`, rotor {b['rotor']} "
                 f"reaches F_max (χ = {_f(b['chi_at_limit'], 6)} at the limit).\n")
    else:
        L.append("Nothing binds on the diagonal: every |φ| = |θ| up to 90° is feasible.\n")

    L.append("## Largest attitude by SCA (Fig. 2, eqs. (25)-(30))\n")
    L.append("![Fig. 2](fig2_sca.png)\n")
    L.append(f"min over (q, j) = **{m['theta_max_deg']:.6f}°**; bisection on the exact margin {m['bisection_deg']:.6f}° "
             f"(difference {m['sca_minus_bisection_deg']:.2e}°). Iterations: binding run {m['sca_iterations']}, "
             f"max {m['sca_iterations_max']}, total {m['sca_iterations_total']}; all converged: "
             f"{_f(m['sca_converged'])}; all sequences non-decreasing: {_f(m['sca_monotone'])}. Stopped by the paper's "
             f"criterion ‖Δ[f, θ]‖ ≤ 1e-6: {m['sca_stop_paper_criterion']} runs, by |Δθ| ≤ 1e-10 rad: "
             f"{m['sca_stop_dtheta']}. History: `sca_history.csv`.\n")
    if not m["sca_monotone"]:
        L.append("Non-monotone sequences occur with f_v ≥ 0 (§V): Lemma 2 makes the linearised wrench larger, which "
                 "is conservative for the thrust limit but *relaxes* f_v ≥ 0 (more vertical thrust to share), so "
                 "Theorem 1's monotonicity does not carry over; the sequences still converge to the bisection value.\n")

    L.append("## Minimum thrust-to-weight (Fig. 3, eqs. (51)-(52))\n")
    L.append("![Fig. 3](fig3_min_thrust.png)\n")
    L.append(f"χ1 = {_f(t['chi1_max'])} (largest finite {_f(t['chi1_max_finite'])}), at |φ| = {_f(t['chi1_at_deg'], 1)}°; "
             f"hover {_f(t['chi1_hover'])}. Data: `min_thrust.csv`.\n")

    L.append("## Disturbance bound (Figs. 4 / 16, eqs. (54)-(56))\n")
    L.append("![Fig. 4](fig4_disturbance.png)\n")
    L.append("| wind reading of eq. (56) | D(1 m/s) | diagonal limit at that D |\n|---|---|---|")
    for r in WIND_READINGS:
        L.append(f"| {r}{' (default)' if r == DEFAULT_READING else ''} | {_f(dd['d_of_1ms_wind'][r])} | "
                 f"{_f(dd['angle_deg_at_1ms_wind'][r], 4)}° |")
    L.append("")
    if "cvxpy_check_max_abs_diff" in dd:
        L.append(f"Fast bisection vs eq. (54) as one SOCP (cvxpy/Clarabel) on 14 attitudes: max |ΔD| = "
                 f"{dd['cvxpy_check_max_abs_diff']:.2e}. Data: `disturbance.csv`.\n")
    L.append("## Hover check\n")
    L.append(f"χ(0, 0) = {_f(hover['chi'])}, binding `{hover['binding_wrench']}`, rotor {hover['binding_rotor']}.\n")
    md = "\n".join(L) + "\n"
    path = atomic_write_text(o / "report.md", md)
    results = {"grid": g, "max_attitude": m, "min_thrust": t, "disturbance": dd, "hover": hover}
    return json_safe(results), f1 + f2 + f3 + f4 + [path]
