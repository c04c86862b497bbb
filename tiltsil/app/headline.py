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
        lambda s: s["grid"]["diagonal_limit_deg"], _within(0.1), "within 0.1°",
        "χ at 61.1321° is 0.49979: most likely where the paper's SCA iteration stopped"),
    EnvelopeClaim(
        "minimum thrust-to-weight for every attitude χ1", 0.57, "0.57 (§III-B, Fig. 3)", "paper_pil", "",
        lambda s: s["min_thrust"]["chi1_max"], _rounds_up_to, "rounds up to the printed 2 decimals",
        "the paper's χ1 is not the rounded-up exact value"),
    EnvelopeClaim(
        "in-house vehicle (0.51 mg, tilt ±90°): largest roll = pitch", 41.0, "41° (Fig. 15)", "inhouse_hw", "°",
        lambda s: s["grid"]["diagonal_limit_deg"], _within(1.0), "within 1°",
        "the tilt limit f_v ≥ 0 (eq. (59)) binds, not thrust; Fig. 15 likely did not enforce it"),
    EnvelopeClaim(
        "D for a 1 m/s wind (√3/2 reading of eq. (56))", 0.034, "0.034 (§V)", "paper_pil", "",
        lambda s: s["disturbance"]["d_of_1ms_wind"]["paper"], _within(0.0005), "within 0.0005",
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


def headline_rows(result: dict) -> list[dict]:
    """Rows (quantity, paper, tiltsil, agrees, reason) from a ``reproduce`` result; a claim whose
    config (or flight) was not run is left out."""
    rows = []
    for c in ENVELOPE_CLAIMS:
        s = result.get("envelope", {}).get(c.config)
        if s is None:
            continue
        t = c.value(s)
        t = float("nan") if t is None else float(t)
        ok = c.agrees(c.paper, t)
        rows.append({"quantity": f"{c.label} (`{c.config}`)", "paper": c.paper_text, "tiltsil": _fmt(t, c.unit),
                     "agrees": ok, "rule": c.tolerance, "reason": "" if ok else c.reason})
    for name, (tracked, where, note) in PAPER_FLIGHTS.items():
        s = result.get("flights", {}).get(name)
        if s is None:
            continue
        verdict = s.get("verdict")
        ok = (verdict == "tracked") == tracked
        rows.append({"quantity": f"flight `{name}` ({where})", "paper": note, "tiltsil": str(verdict),
                     "agrees": ok, "rule": "same verdict",
                     "reason": "" if ok else FLIGHT_REASONS.get(name, "see README, Paper vs tiltsil")})
    return rows


def headline_markdown(result: dict) -> str:
    rows = headline_rows(result)
    L = ["| quantity | paper | tiltsil (this run) | agrees? | reason where it differs |", "|---|---|---|---|---|"]
    for r in rows:
        L.append(f"| {r['quantity']} | {r['paper']} | **{r['tiltsil']}** | "
                 f"{'agrees' if r['agrees'] else 'differs'} ({r['rule']}) | {r['reason']} |")
    return "\n".join(L) + "\n"
