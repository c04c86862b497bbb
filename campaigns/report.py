"""Campaign outputs beside the Parquet table: ``summary.md`` and the PNG plots.

* ``heatmap.png``: over the campaign's two heat-map axes (``[plots] heatmap``), per cell the
  success rate (share of ``verdict == "tracked"``, value ``tracked``) or the mean of a numeric
  result column (e.g. ``max_attitude_deg`` of envelope cases); other axes are pooled.
* ``distributions.png``: histograms of the error figures of the finished cases
  (``max_attitude_error_deg``, ``max_position_error_m``, ``envelope_margin_min``,
  ``max_thrust_ratio``, and the independence figures ``held_move_altitude_dev_max_m``,
  ``held_move_cross_track_max_m``, ``overshoot_max_pct`` for flights; ``max_attitude_deg``, ``chi1``, ``disturbance_bound_n``
  for envelope cases).

All files are written atomically (:mod:`tiltsil.atomic_io`).
"""

from __future__ import annotations

import math
from pathlib import Path

from tiltsil.atomic_io import atomic_write_text, save_png

FLIGHT_FIGURES = ("max_attitude_error_deg", "max_position_error_m", "envelope_margin_min", "max_thrust_ratio",
                  "held_move_altitude_dev_max_m", "held_move_cross_track_max_m", "overshoot_max_pct")  # the last 3: logs.transit_figures
ENVELOPE_FIGURES = ("max_attitude_deg", "chi1", "disturbance_bound_n")


def _num(v) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return math.nan
    return x


def _key(v):
    return (0, float(v), "") if isinstance(v, (int, float)) and not isinstance(v, bool) else (1, 0.0, str(v))


def cell_table(rows: list[dict], ax1: str, ax2: str, value: str) -> tuple[list, list, list[list[float]], list[list[int]]]:
    """(values of ax1, values of ax2, mean value per cell (NaN if empty), case count per cell)."""
    a1 = sorted({r.get(f"axis.{ax1}") for r in rows}, key=_key)
    a2 = sorted({r.get(f"axis.{ax2}") for r in rows}, key=_key)
    i1 = {v: i for i, v in enumerate(a1)}
    i2 = {v: i for i, v in enumerate(a2)}
    s = [[0.0] * len(a1) for _ in a2]
    n = [[0] * len(a1) for _ in a2]
    for r in rows:
        if r.get("status") != "ok":
            continue
        x = (1.0 if r.get("verdict") == "tracked" else 0.0) if value == "tracked" else _num(r.get(value))
        if not math.isfinite(x):
            continue
        j, i = i2[r.get(f"axis.{ax2}")], i1[r.get(f"axis.{ax1}")]
        s[j][i] += x
        n[j][i] += 1
    mean = [[s[j][i] / n[j][i] if n[j][i] else math.nan for i in range(len(a1))] for j in range(len(a2))]
    return a1, a2, mean, n


def heatmap(rows, ax1, ax2, value, path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    a1, a2, mean, _ = cell_table(rows, ax1, ax2, value)
    fig, ax = plt.subplots(figsize=(min(12, max(6, 0.28 * len(a1) + 2)), min(6, max(2.5, 0.3 * len(a2) + 1.5))))
    m = np.array(mean, dtype=float)
    im = ax.imshow(m, aspect="auto", origin="lower", cmap="viridis", vmin=0.0 if value == "tracked" else None,
                   vmax=1.0 if value == "tracked" else None)
    ax.set_xticks(range(len(a1)), [str(v) for v in a1], rotation=90 if len(a1) > 12 else 0, fontsize=7)
    ax.set_yticks(range(len(a2)), [str(v) for v in a2], fontsize=7)
    ax.set_xlabel(ax1)
    ax.set_ylabel(ax2)
    fig.colorbar(im, ax=ax, label="success rate (tracked)" if value == "tracked" else value)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return save_png(fig, path)


def distributions(rows, figures, path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, len(figures), figsize=(3.2 * len(figures), 2.8))
    for ax, f in zip(axs if len(figures) > 1 else [axs], figures):
        x = [v for v in (_num(r.get(f)) for r in rows if r.get("status") == "ok") if math.isfinite(v)]
        if x:
            ax.hist(x, bins=min(40, max(5, len(x) // 5)), color="tab:blue", alpha=0.8)
        ax.set_xlabel(f, fontsize=8)
        ax.set_ylabel("cases", fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return save_png(fig, path)


def write_outputs(campaign, rows: list[dict], out: Path, stats, plots: bool = True) -> dict:
    """summary.md and the plots; returns {"summary": path, "plots": [paths], "by_status": {...}}."""
    out = Path(out)
    by_status: dict[str, int] = {}
    for r in rows:
        by_status[r.get("status", "?")] = by_status.get(r.get("status", "?"), 0) + 1
    figs = FLIGHT_FIGURES if campaign.kind == "flight" else ENVELOPE_FIGURES
    lines = [f"# Campaign {campaign.name}", "", campaign.description, "", f"- file: `{campaign.source}`", f"- kind: {campaign.kind}, "
             f"design: {campaign.design}, cases: {len(rows)} of {len(campaign.cases)}",
             "- status: " + ", ".join(f"{k} {v}" for k, v in sorted(by_status.items())),
             f"- this run: {stats.done} cases in {stats.wall_s:.1f} s on {stats.workers} workers ({stats.skipped} already finished)", ""]
    if campaign.kind == "flight":
        ok = [r for r in rows if r.get("status") == "ok"]
        vt = {}
        for r in ok:
            vt[r.get("verdict")] = vt.get(r.get("verdict"), 0) + 1
        lines += ["- verdicts: " + ", ".join(f"{k} {v}" for k, v in sorted(vt.items(), key=lambda kv: str(kv[0]))), ""]
    paths = []
    if campaign.heatmap:
        a1, a2 = campaign.heatmap
        v1, v2, mean, n = cell_table(rows, a1, a2, campaign.value)
        lines += [f"## {campaign.value} over {a1} x {a2}", "", "| " + a2 + " \\ " + a1 + " | " + " | ".join(str(v) for v in v1) + " |",
                  "|---" * (len(v1) + 1) + "|"]
        for j, b in enumerate(v2):
            lines.append(f"| {b} | " + " | ".join("" if math.isnan(mean[j][i]) else f"{mean[j][i]:.2f}" for i in range(len(v1))) + " |")
        lines.append("")
        if plots:
            paths.append(heatmap(rows, a1, a2, campaign.value, out / "heatmap.png", f"{campaign.name}: {campaign.value}"))
    lines += ["## Figures over the finished cases", "", "| figure | min | median | max |", "|---|---|---|---|"]
    for f in figs:
        x = sorted(v for v in (_num(r.get(f)) for r in rows if r.get("status") == "ok") if math.isfinite(v))
        if x:
            lines.append(f"| {f} | {x[0]:.4g} | {x[len(x) // 2]:.4g} | {x[-1]:.4g} |")
    errs = [r for r in rows if r.get("status") != "ok"]
    if errs:
        lines += ["", "## Failed cases", "", "| case | status | error |", "|---|---|---|"]
        lines += [f"| {r.get('case')} | {r.get('status')} | {str(r.get('error', ''))[:160]} |" for r in errs[:50]]
    if plots:
        paths.append(distributions(rows, figs, out / "distributions.png", f"{campaign.name}: distributions"))
    p = atomic_write_text(out / "summary.md", "\n".join(lines) + "\n")
    return {"summary": str(p), "plots": [str(x) for x in paths], "by_status": by_status}
