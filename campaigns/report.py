"""Campaign outputs beside the Parquet table: ``summary.md`` and the PNG plots.

* ``heatmap.png``: over the campaign's two heat-map axes (``[plots] heatmap``), per cell the
  success rate (share of ``verdict == "tracked"``, value ``tracked``) or the mean of a numeric
  result column (e.g. ``max_attitude_deg`` of envelope cases); other axes are pooled. A grid
  design draws cells; a random or Latin-hypercube design (points scattered, no two on one
  grid line) draws a scatter of its cases coloured by the value, and summary.md bins each
  numeric axis into at most :data:`BINS` intervals with rounded edges.
* ``summary.md``: counts, the fraction tracked (with its 95 % Wilson interval) and the spreads:
  n, mean, std and the 5/25/50/75/95th percentiles (linear interpolation: an even count's
  median is the mean of the middle two) of every figure, and every failed case with its error.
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
#: the spreads summary.md reports (flights): figures above plus the RMS errors when present
SPREAD_FIGURES = ("max_attitude_error_deg", "rms_attitude_error_deg", "max_position_error_m", "rms_position_error_m", "max_thrust_ratio",
                  "envelope_margin_min", "saturated_s", "held_move_altitude_dev_max_m", "held_move_cross_track_max_m", "overshoot_max_pct")
PERCENTILES = (5, 25, 50, 75, 95)
BINS = 8
ENVELOPE_FIGURES = ("max_attitude_deg", "chi1", "disturbance_bound_n")


def _num(v) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return math.nan
    return x


def percentile(xs: list[float], q: float) -> float:
    """The q-th percentile (0..100) of ``xs`` by linear interpolation between order statistics
    (numpy's default, Hyndman-Fan type 7): the median of an even count is the mean of the two
    middle values."""
    x = sorted(xs)
    if not x:
        return math.nan
    h = (len(x) - 1) * q / 100.0
    lo = math.floor(h)
    hi = min(lo + 1, len(x) - 1)
    return x[lo] + (h - lo) * (x[hi] - x[lo])


def spread(xs: list[float]) -> dict:
    """{n, mean, std, min, p5, p25, p50, p75, p95, max} of the finite values."""
    x = [v for v in xs if math.isfinite(v)]
    if not x:
        return {"n": 0}
    m = sum(x) / len(x)
    sd = math.sqrt(sum((v - m) ** 2 for v in x) / (len(x) - 1)) if len(x) > 1 else 0.0
    return {"n": len(x), "mean": m, "std": sd, "min": min(x), **{f"p{q}": percentile(x, q) for q in PERCENTILES}, "max": max(x)}


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a proportion k/n."""
    if n == 0:
        return math.nan, math.nan
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def label(v) -> str:
    """An axis value for a tick or table header: numbers to 4 significant digits."""
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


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
    ax.set_xticks(range(len(a1)), [label(v) for v in a1], rotation=90 if len(a1) > 12 else 0, fontsize=7)
    ax.set_yticks(range(len(a2)), [label(v) for v in a2], fontsize=7)
    ax.set_xlabel(ax1)
    ax.set_ylabel(ax2)
    fig.colorbar(im, ax=ax, label="success rate (tracked)" if value == "tracked" else value)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return save_png(fig, path)


def _numeric(vals) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals if v is not None)


def _cell_value(r: dict, value: str) -> float:
    return (1.0 if r.get("verdict") == "tracked" else 0.0) if value == "tracked" else _num(r.get(value))


def scatter(rows, ax1, ax2, value, path: Path, title: str) -> Path:
    """A non-grid design's cases at their (ax1, ax2) coordinates, coloured by the value (tracked:
    green dots / red crosses); failed cases grey. Matplotlib's own tick locator rounds the labels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    ok = [r for r in rows if r.get("status") == "ok"]
    bad = [r for r in rows if r.get("status") != "ok"]

    def xy(rs):
        return [r.get(f"axis.{ax1}") for r in rs], [r.get(f"axis.{ax2}") for r in rs]

    if value == "tracked":
        for want, kw in ((1.0, dict(c="tab:green", marker="o", label="tracked")), (0.0, dict(c="tab:red", marker="x", label="not tracked"))):
            x, y = xy([r for r in ok if _cell_value(r, value) == want])
            ax.scatter(x, y, s=18, **kw)
    else:
        x, y = xy(ok)
        sc = ax.scatter(x, y, c=[_cell_value(r, value) for r in ok], s=18, cmap="viridis")
        fig.colorbar(sc, ax=ax, label=value)
    if bad:
        x, y = xy(bad)
        ax.scatter(x, y, s=18, c="0.6", marker="s", label="error / timeout")
    if value == "tracked" or bad:
        ax.legend(fontsize=7, loc="best")
    ax.set_xlabel(ax1)
    ax.set_ylabel(ax2)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return save_png(fig, path)


def _bin_labels(vals: list) -> tuple[list, callable]:
    """(labels, value -> label) binning numeric axis values into at most BINS equal intervals."""
    lo, hi = min(vals), max(vals)
    if hi == lo or len(set(vals)) <= BINS:
        u = sorted(set(vals), key=_key)
        return [label(v) for v in u], label
    w = (hi - lo) / BINS
    edges = [lo + i * w for i in range(BINS + 1)]
    labs = [f"[{edges[i]:.3g}, {edges[i + 1]:.3g}{']' if i == BINS - 1 else ')'}" for i in range(BINS)]
    return labs, lambda v: labs[min(BINS - 1, int((v - lo) / w))]


def binned_table(rows, ax1, ax2, value) -> tuple[list, list, list[list[float]]]:
    """(ax1 labels, ax2 labels, mean per bin) of a non-grid design (numeric axes binned)."""
    out = []
    for a in (ax1, ax2):
        vals = [r.get(f"axis.{a}") for r in rows]
        if _numeric(vals) and vals:
            out.append(_bin_labels([v for v in vals if v is not None]))
        else:
            out.append(([label(v) for v in sorted(set(vals), key=_key)], label))
    (l1, f1), (l2, f2) = out
    s = {(a, b): [0.0, 0] for a in l1 for b in l2}
    for r in rows:
        if r.get("status") != "ok":
            continue
        x = _cell_value(r, value)
        if not math.isfinite(x):
            continue
        k = (f1(r.get(f"axis.{ax1}")), f2(r.get(f"axis.{ax2}")))
        s[k][0] += x
        s[k][1] += 1
    return l1, l2, [[s[(a, b)][0] / s[(a, b)][1] if s[(a, b)][1] else math.nan for a in l1] for b in l2]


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
    """summary.md and the plots; returns {"summary": path, "plots": [paths], "by_status": {...},
    "tracked": {k, n, fraction, ci95} (flights), "spreads": {figure: spread}}."""
    out = Path(out)
    by_status: dict[str, int] = {}
    for r in rows:
        by_status[r.get("status", "?")] = by_status.get(r.get("status", "?"), 0) + 1
    figs = FLIGHT_FIGURES if campaign.kind == "flight" else ENVELOPE_FIGURES
    lines = [f"# Campaign {campaign.name}", "", campaign.description, "", f"- file: `{campaign.source}`", f"- kind: {campaign.kind}, "
             f"design: {campaign.design}, cases: {len(rows)} of {len(campaign.cases)}",
             "- status: " + ", ".join(f"{k} {v}" for k, v in sorted(by_status.items())),
             f"- this run: {stats.done} cases in {stats.wall_s:.1f} s on {stats.workers} workers ({stats.skipped} already finished)", ""]
    extra: dict = {}
    ok = [r for r in rows if r.get("status") == "ok"]
    if campaign.kind == "flight":
        vt = {}
        for r in ok:
            vt[r.get("verdict")] = vt.get(r.get("verdict"), 0) + 1
        k = sum(1 for r in ok if r.get("verdict") == "tracked")
        lo, hi = wilson(k, len(rows))
        extra["tracked"] = {"k": k, "n": len(rows), "fraction": k / len(rows) if rows else math.nan, "ci95": [lo, hi]}
        lines += ["- verdicts: " + ", ".join(f"{k} {v}" for k, v in sorted(vt.items(), key=lambda kv: str(kv[0]))),
                  f"- **fraction tracked: {k}/{len(rows)} = {extra['tracked']['fraction']:.3f}** (95 % Wilson interval "
                  f"[{lo:.3f}, {hi:.3f}]; a failed case counts as not tracked)", ""]
    paths = []
    if campaign.heatmap:
        a1, a2 = campaign.heatmap
        if campaign.design == "grid":
            v1, v2, mean, n = cell_table(rows, a1, a2, campaign.value)
            h1, h2 = [label(v) for v in v1], [label(v) for v in v2]
        else:
            h1, h2, mean = binned_table(rows, a1, a2, campaign.value)
        lines += [f"## {campaign.value} over {a1} x {a2}" + ("" if campaign.design == "grid" else " (binned)"), "",
                  "| " + a2 + " \\ " + a1 + " | " + " | ".join(h1) + " |", "|---" * (len(h1) + 1) + "|"]
        for j, b in enumerate(h2):
            lines.append(f"| {b} | " + " | ".join("" if math.isnan(mean[j][i]) else f"{mean[j][i]:.2f}" for i in range(len(h1))) + " |")
        lines.append("")
        if plots:
            title = f"{campaign.name}: {campaign.value}"
            paths.append(heatmap(rows, a1, a2, campaign.value, out / "heatmap.png", title) if campaign.design == "grid"
                         else scatter(rows, a1, a2, campaign.value, out / "heatmap.png", title + f" ({campaign.design} design)"))
    spread_figs = [f for f in (SPREAD_FIGURES if campaign.kind == "flight" else ENVELOPE_FIGURES) if any(f in r for r in ok)]
    sp = {f: spread([_num(r.get(f)) for r in ok]) for f in spread_figs}
    extra["spreads"] = sp
    lines += ["## Spreads over the finished cases", "", "| figure | n | mean | std | min | p5 | p25 | median | p75 | p95 | max |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for f, d in sp.items():
        if d["n"]:
            lines.append(f"| {f} | {d['n']} | " + " | ".join(f"{d[k]:.4g}" for k in ("mean", "std", "min", "p5", "p25", "p50", "p75", "p95",
                                                                                      "max")) + " |")
    true_keys = sorted({k for r in ok for k in r if k.startswith("true.")})
    if true_keys:
        lines += ["", "## True vehicle parameters drawn (per case in results.parquet)", "", "| parameter | min | median | max |",
                  "|---|---|---|---|"]
        for k in true_keys:
            x = [_num(r.get(k)) for r in ok]
            x = [v for v in x if math.isfinite(v)]
            if x:
                lines.append(f"| {k} | {min(x):.5g} | {percentile(x, 50):.5g} | {max(x):.5g} |")
    errs = [r for r in rows if r.get("status") != "ok"]
    if errs:
        lines += ["", f"## Failed cases ({len(errs)})", "", "| case | status | error |", "|---|---|---|"]
        for r in errs[:50]:
            e = " ".join(str(r.get("error") or "(no error text)").split()).replace("|", "\\|")
            lines.append(f"| {r.get('case')} | {r.get('status')} | {e[:300]} |")
    if plots:
        paths.append(distributions(rows, figs, out / "distributions.png", f"{campaign.name}: distributions"))
    p = atomic_write_text(out / "summary.md", "\n".join(lines) + "\n")
    return {"summary": str(p), "plots": [str(x) for x in paths], "by_status": by_status, **extra}
