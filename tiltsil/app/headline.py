"""The headline table of ``tiltsil reproduce``: the paper's printed results beside this run's.

The paper's values are constants (with where they are printed); tiltsil's come from the run's own
results, and each row's agrees/differs is decided by the tolerance stated in the row. Where a row
differs, its one-line reason is the one docs/envelope.md and README's *Paper vs tiltsil* argue for
(the reasons are hypotheses about the paper, not outputs of the run; a row that agrees shows none).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable


@dataclass(frozen=True)
class EnvelopeClaim:
    """One printed envelope number and how to read this run's counterpart."""

    label: str
    paper: float
    paper_text: str
    config: str
    unit: str
    value: Callable[[dict], float]  # from the config's envelope summary
    agrees: Callable[[float, float], bool]  # (paper, tiltsil) -> agrees
    tolerance: str
    reason: str  # when it differs


def _within(tol: float) -> Callable[[float, float], bool]:
    return lambda p, t: math.isfinite(t) and abs(t - p) <= tol


def _rounds_up_to(p: float, t: float) -> bool:
    """The paper prints 2 decimals; 0.5615 'rounded up' to the next 0.01 is 0.57."""
    return math.isfinite(t) and math.isclose(math.ceil(t * 100 - 1e-9) / 100, p)


ENVELOPE_CLAIMS = (
    EnvelopeClaim(
        "φmax = θmax, Table I vehicle, F_max = mg/2", 61.1321, "61.1321° (eq. (50))", "paper_pil", "°",
        lambda s: s["grid"]["diagonal_limit_deg"], _within(0.1), "difference within ±0.1°",
        "χ at 61.1321° is 0.49979: most likely where the paper's SCA iteration stopped"),
    EnvelopeClaim(
        "minimum thrust-to-weight for every attitude χ1", 0.57, "0.57 (§III-B, Fig. 3)", "paper_pil", "",
        lambda s: s["min_thrust"]["chi1_max"], _rounds_up_to, "tiltsil's value rounded up to 2 decimals = the printed value",
        "the paper's χ1 is not the rounded-up exact value"),
    EnvelopeClaim(
        "in-house vehicle (0.51 mg, tilt ±90°): largest roll = pitch", 41.0, "41° (Fig. 15)", "inhouse_hw", "°",
        lambda s: s["grid"]["diagonal_limit_deg"], _within(1.0), "difference within ±1°",
        "the tilt limit f_v ≥ 0 (eq. (59)) binds, not thrust; Fig. 15 likely did not enforce it"),
    EnvelopeClaim(
        "D for a 1 m/s wind (√3/2 reading of eq. (56))", 0.034, "0.034 (§V)", "paper_pil", "",
        lambda s: s["disturbance"]["d_of_1ms_wind"]["paper"], _within(0.0005), "difference within ±0.0005",
        "eq. (56) as printed has 3 where √3 gives the paper's 0.034"),
)

#: What the paper reports for each flight (§IV, §V): (tracked?, where, note).
PAPER_FLIGHTS = {
    "pil_beta61": (True, "Figs. 7-9", "tracked; F3, F4 reach the limit during the move"),
    "pil_beta63": (False, "Fig. 10", "attitude lost"),
    "min_thrust_beta90": (True, "Figs. 11-13", "tracked"),
    "hw_exp1_pos40": (True, "Figs. 17-19", "tracked on hardware at +40° in ~1 m/s wind"),
    "hw_exp2_neg40": (True, "Figs. 20-22", "tracked on hardware at −40° in ~1 m/s wind"),
}

#: Why a flight's verdict differs from the paper's (shown only when it does).
FLIGHT_REASONS = {
    "pil_beta63": "holding 63° needs χ = 0.452 < 0.5 (the envelope is a design reserve); when the move drives F1/F2 "
                  "to F_max the default prioritized allocator keeps the moment, while PX4's clip allocation loses 63° "
                  "(docs/flying.md, Figs. 7-10 matrix)",
}


def _fmt(x: float, unit: str) -> str:
    if x is None or not math.isfinite(x):
        return "—"
    nd = 2 if unit == "°" else 4
    return f"{x:.{nd}f}{unit}"


def _difference(p: float, t: float, unit: str) -> str:
    """What differs and by how much: tiltsil minus the paper, with the direction in words."""
    if t is None or not math.isfinite(t):
        return "no value"
    d = t - p
    nd = 2 if unit == "°" else 4
    if round(d, nd) == 0:
        return f"{d:+.{nd}f}{unit}"
    return f"{d:+.{nd}f}{unit} (tiltsil {'higher' if d > 0 else 'lower'})".replace("-", "−")


def _num(v):
    if v is None or isinstance(v, str):
        return float("inf") if v == "inf" else float("nan")
    return float(v)


def flight_figures_text(s: dict) -> str:
    """The independence and transit figures of a flight, in words (``logs.transit_figures``)."""
    parts = []
    alt, xt = _num(s.get("held_move_altitude_dev_max_m")), _num(s.get("held_move_cross_track_max_m"))
    if math.isfinite(alt):
        parts.append(f"held-attitude move: altitude {alt:.2f} m, cross-track {xt:.2f} m off the straight path")
    ov = _num(s.get("overshoot_max_pct"))
    if math.isfinite(ov):
        parts.append(f"overshoot {ov:.1f} % ({_num(s.get('overshoot_max_m')):.2f} m)")
    thr = _num(s.get("max_thrust_ratio"))
    if math.isfinite(thr):
        parts.append(f"peak thrust {thr:.3f} of F_max, {_num(s.get('saturated_s')):.1f} s at the limit")
    return "; ".join(parts)


def headline_rows(result: dict) -> list[dict]:
    """Rows (quantity, paper, tiltsil, difference, rule, agrees, reason) from a ``reproduce``
    result; a claim whose config (or flight) was not run is left out."""
    rows = []
    for c in ENVELOPE_CLAIMS:
        s = result.get("envelope", {}).get(c.config)
        if s is None:
            continue
        t = c.value(s)
        t = float("nan") if t is None else float(t)
        ok = c.agrees(c.paper, t)
        rows.append({"quantity": f"{c.label} (`{c.config}`)", "paper": c.paper_text, "tiltsil": _fmt(t, c.unit),
                     "difference": _difference(c.paper, t, c.unit), "agrees": ok, "rule": c.tolerance,
                     "reason": "" if ok else c.reason})
    for name, (tracked, where, note) in PAPER_FLIGHTS.items():
        s = result.get("flights", {}).get(name)
        if s is None:
            continue
        verdict = s.get("verdict")
        ok = (verdict == "tracked") == tracked
        figs = flight_figures_text(s)
        paper_verdict = "tracked" if tracked else "not tracked"
        diff = "none" if ok else f"paper {paper_verdict}, tiltsil {str(verdict).replace('_', ' ')}"
        why = ""
        if not ok:
            own = "; ".join(s.get("verdict_reasons") or [])
            why = " ".join(x for x in (f"tiltsil: {own}." if own else "", FLIGHT_REASONS.get(name, "See README, Paper vs tiltsil.")) if x)
        rows.append({"quantity": f"flight `{name}` ({where})", "paper": note,
                     "tiltsil": f"{verdict}" + (f" ({figs})" if figs else ""), "tiltsil_verdict": str(verdict),
                     "difference": diff, "agrees": ok, "rule": "the same verdict (tracked / not tracked)", "reason": why})
    return rows


def headline_markdown(result: dict) -> str:
    rows = headline_rows(result)
    L = ["| quantity | paper | tiltsil (this run) | difference (tiltsil − paper) | acceptance rule | result | "
         "reason where it differs |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        L.append(f"| {r['quantity']} | {r['paper']} | **{r['tiltsil']}** | {r['difference']} | {r['rule']} | "
                 f"{'agrees' if r['agrees'] else '**differs**'} | {r['reason']} |")
    return "\n".join(L) + "\n"
