"""Pre-flight envelope check: every commanded attitude against the vehicle's feasible set.

For each attitude a mission commands (``attitude_step`` angles; for ``attitude_ramp`` the whole
path roll = pitch = 0 .. beta), two questions, both answered by the allocator's envelope
(:func:`allocator.feasibility.required_chi`, eq. (51) at one attitude):

1. thrust limit (no wind): ``chi(phi, theta; eps, gamma) <= F_max/(m g)`` with the config's
   margins eps, gamma (eq. (14));
2. disturbance: the wind's drag force ``D = 1/2 rho A C_d v^2`` (§III-C, ``v`` = mean wind speed
   + 2 gust sigma, the mission's ``wind.design_speed_m_s``) taken as the bound ``D`` of eq. (53)
   on both ``||d_f||_inf`` and ``||d_m||_inf``: the attitude must stay feasible with the margins
   raised to ``eps + D``, ``gamma + D`` -- exactly the constraint of eq. (54) at that D.

Note on eq. (56): inverting ``v_m = sqrt(2 D / (3 rho A C_d))`` gives ``D = 1.5 rho A C_d v^2``
(0.059 N at 1 m/s for Table I), while the paper quotes D = 0.034 at ~1 m/s for §V; tiltsil
uses the drag force itself (0.0196 N at 1 m/s, an upper bound of its infinity-norm; the
allocator's "axis" reading, see :mod:`allocator.disturbance`) and prints D so the reader can
compare. Each check also reports the largest D the attitude rejects (eq. (54),
``allocator.disturbance.d_bound_fast``) and its wind speed (eq. (56)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .schema import AttitudeRamp, AttitudeStep, Mission


@dataclass
class AttitudeVerdict:
    step_index: int
    kind: str
    phi_deg: float
    theta_deg: float
    chi: float
    chi_wind: float
    limit: float
    d_max: float = float("nan")  # eq. (54): largest D this attitude rejects (0: infeasible)
    v_max_m_s: float = float("nan")  # eq. (56): the wind speed of d_max

    @property
    def margin(self) -> float:
        return self.limit - self.chi

    @property
    def margin_wind(self) -> float:
        return self.limit - self.chi_wind

    def to_dict(self) -> dict:
        return _json_safe({
            "step_index": self.step_index,
            "kind": self.kind,
            "phi_deg": self.phi_deg,
            "theta_deg": self.theta_deg,
            "chi": self.chi,
            "chi_wind": self.chi_wind,
            "limit": self.limit,
            "margin": self.margin,
            "margin_wind": self.margin_wind,
            "d_max_n": self.d_max,
            "wind_max_m_s": self.v_max_m_s,
            "feasible": bool(self.margin >= 0),
            "feasible_in_wind": bool(self.margin_wind >= 0),
        })


@dataclass
class PreflightResult:
    vehicle: str
    limit: float
    wind_speed_m_s: float
    disturbance_n: float
    checks: list[AttitudeVerdict] = field(default_factory=list)

    @property
    def feasible(self) -> bool:
        return all(c.margin >= 0 for c in self.checks)

    @property
    def feasible_in_wind(self) -> bool:
        return all(c.margin_wind >= 0 for c in self.checks)

    @property
    def margin_min(self) -> float:
        return min((c.margin for c in self.checks), default=float("nan"))

    @property
    def margin_wind_min(self) -> float:
        return min((c.margin_wind for c in self.checks), default=float("nan"))

    def to_dict(self) -> dict:
        return _json_safe({
            "vehicle": self.vehicle,
            "limit": self.limit,
            "wind_design_speed_m_s": self.wind_speed_m_s,
            "disturbance_bound_n": self.disturbance_n,
            "feasible": self.feasible,
            "feasible_in_wind": self.feasible_in_wind,
            "margin_min": self.margin_min,
            "margin_wind_min": self.margin_wind_min,
            "checks": [c.to_dict() for c in self.checks],
        })

    def lines(self) -> list[str]:
        out = [
            f"pre-flight envelope check ({self.vehicle}, F_max/(m g) = {self.limit:.3g}; wind {self.wind_speed_m_s:.2f} m/s -> D = {self.disturbance_n:.4f} N)"
        ]
        for c in self.checks:
            flag = "ok" if c.margin >= 0 else "OUTSIDE ENVELOPE"
            wflag = "ok" if c.margin_wind >= 0 else "OUTSIDE in wind"
            out.append(
                f"  steps[{c.step_index}] {c.kind}: roll {c.phi_deg:+.1f} pitch {c.theta_deg:+.1f} deg: chi = {c.chi:.4f} "
                f"(margin {c.margin:+.4f}) {flag}; with D: chi = {c.chi_wind:.4f} (margin {c.margin_wind:+.4f}) {wflag}; "
                f"rejects D <= {c.d_max:.4f} N (wind <= {c.v_max_m_s:.2f} m/s)"
            )
        if not self.checks:
            out.append("  (no attitude commanded: level flight only)")
        return out


def _json_safe(d: dict) -> dict:
    """nan -> None, +-inf -> "inf"/"-inf" (JSON has neither)."""
    out = {}
    for k, v in d.items():
        if isinstance(v, float) and not math.isfinite(v):
            v = None if math.isnan(v) else ("inf" if v > 0 else "-inf")
        out[k] = v
    return out


def wind_disturbance_n(mission: Mission) -> float:
    """D = 1/2 rho A C_d v^2 for the mission's design wind speed [N]
    (:func:`allocator.disturbance.wind_to_d`, its default "axis" reading)."""
    from tiltsil.allocator.disturbance import wind_to_d

    return float(wind_to_d(mission.vehicle, mission.wind.design_speed_m_s))


def commanded_attitudes(mission: Mission) -> list[tuple[int, str, float, float]]:
    """(step index, kind, phi [deg], theta [deg]) of the worst point of each attitude step
    (for a ramp: its end, beta, is checked with the path's worst point)."""
    out = []
    for i, st in enumerate(mission.steps):
        if isinstance(st, AttitudeStep):
            out.append((i, st.kind, st.roll_deg, st.pitch_deg))
        elif isinstance(st, AttitudeRamp):
            out.append((i, st.kind, st.beta_deg, st.beta_deg))
    return out


def preflight_check(mission: Mission) -> PreflightResult:
    from tiltsil.allocator.disturbance import d_bound_fast, d_to_wind
    from tiltsil.allocator.feasibility import required_chi

    cfg = mission.vehicle
    eps, gamma = cfg.envelope.force_margin_n, cfg.envelope.moment_margin_nm
    d = wind_disturbance_n(mission)
    res = PreflightResult(vehicle=cfg.name, limit=cfg.rotor.max_thrust_to_weight, wind_speed_m_s=mission.wind.design_speed_m_s, disturbance_n=d)
    for i, kind, phi, theta in commanded_attitudes(mission):
        st = mission.steps[i]
        if isinstance(st, AttitudeRamp):  # whole path 0..beta (chi is not always monotone)
            n = max(2, int(math.ceil(abs(st.beta_deg))) + 1)
            path = np.radians(np.linspace(0.0, st.beta_deg, n))
            chis = required_chi(cfg, path, path, eps=eps, gamma=gamma)
            chiw = required_chi(cfg, path, path, eps=eps + d, gamma=gamma + d)
            k = int(np.argmax(chiw))
            phi = theta = float(np.degrees(path[int(np.argmax(chis))]))
            chi, chi_w = float(np.max(chis)), float(chiw[k])
        else:
            chi = float(required_chi(cfg, math.radians(phi), math.radians(theta), eps=eps, gamma=gamma))
            chi_w = float(required_chi(cfg, math.radians(phi), math.radians(theta), eps=eps + d, gamma=gamma + d))
        dmax = float(d_bound_fast(cfg, math.radians(phi), math.radians(theta), wrenches="paper", tol=1e-6))
        v = float(d_to_wind(cfg, dmax))
        res.checks.append(AttitudeVerdict(i, kind, float(phi), float(theta), chi, chi_w, res.limit, dmax, v))
    return res
