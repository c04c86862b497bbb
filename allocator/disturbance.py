"""Largest disturbance bound an attitude can reject, eqs. (53)-(56), Figs. 4 and 16.

Eq. (54), for theta = +-phi and moment vertex N_j: ``max D s.t. M f = u(phi, theta, eps + D,
gamma + D, N_j), ||f_i|| <= F_max, D >= 0`` (plus f_v >= 0 and eq. (59)'s family for §V).
Eq. (55) takes the min over j and both lines. The wrench is affine in D,

    u(eps + D, gamma + D) = u(eps, gamma) + D * du,   du = [-sign(W_B) (family-flipped z); N_j],

so (54) is a single SOCP; and because the box of eq. (14) only grows with D, the exact required
thrust-to-weight chi(phi, theta; eps + D, gamma + D) is non-decreasing in D. tiltsil therefore
computes D(phi) two ways:

* ``method="fast"`` -- vectorised bisection on D of the exact margin ``limit - chi`` (all phi at
  once, to ``tol`` N), with :mod:`allocator.minmax`;
* ``method="cvxpy"`` -- eq. (54) literally: one SOCP maximising D over all of the attitude's
  (r1) wrenches at once (DPP, Clarabel), the cross-check.

D(phi) = 0 with ``feasible = False`` marks attitudes infeasible even without disturbance (eq. (54)
has no solution there).

Eq. (56) -- wind speed. The paper states ||d_f||_2 = 1/2 rho A C_d ||v_w||^2 and prints
v_m = sqrt(2 D / (3 rho A C_d)), yet quotes D = 0.034 for v_m = 1 m/s. Three readings
(:data:`WIND_READINGS`, D = k rho A C_d v^2):

* ``"axis"`` (default, k = 1/2): wind of speed v along a body axis. For a wind of speed v in any
  direction, ||d_f||_inf <= ||d_f||_2 = 1/2 rho A C_d v^2 with equality along an axis, so this is
  the exact worst case of eq. (53)'s infinity-norm bound for a wind of speed v. D(1 m/s) = 0.0196.
* ``"paper"`` (k = sqrt(3)/2): wind with all three body components equal to v (speed sqrt(3) v);
  its drag has ||d_f||_inf = (sqrt(3)/2) rho A C_d v^2. This reproduces the paper's D(1 m/s) =
  0.034 and is eq. (56) with sqrt(3) in place of 3.
* ``"printed"`` (k = 3/2): eq. (56) exactly as printed, = ||d_f||_2 of that diagonal wind.
  D(1 m/s) = 0.0588, which is not what the paper quotes.
"""

from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass

import numpy as np

from tiltsil.config import VehicleConfig
from tiltsil.errors import TiltsilError

from .feasibility import max_thrust_over_wrenches, model_for
from .min_thrust import r1_wrench_index
from .wrench_set import attitude_wrenches

WIND_READINGS = {"axis": 0.5, "paper": math.sqrt(3.0) / 2.0, "printed": 1.5}
DEFAULT_READING = "axis"


def _reading(reading: str) -> float:
    if reading not in WIND_READINGS:
        raise TiltsilError(f"wind reading {reading!r}: expected one of {', '.join(WIND_READINGS)}")
    return WIND_READINGS[reading]


def wind_to_d(cfg: VehicleConfig, v_m_s, reading: str = DEFAULT_READING):
    """D [N] (and N m, eq. (53)) of a wind of v [m/s] under ``reading`` (eq. (56) inverted)."""
    k = _reading(reading)
    a = cfg.airframe
    return k * cfg.environment.air_density_kg_m3 * a.reference_area_m2 * a.aero_drag_coefficient * np.square(v_m_s)


def d_to_wind(cfg: VehicleConfig, d, reading: str = DEFAULT_READING):
    """Eq. (56): the largest wind speed v_m [m/s] whose D is <= d."""
    k = _reading(reading)
    a = cfg.airframe
    return np.sqrt(np.maximum(d, 0.0) / (k * cfg.environment.air_density_kg_m3 * a.reference_area_m2 * a.aero_drag_coefficient))


def _r1_wrenches(cfg, phi, theta, eps, gamma):
    return attitude_wrenches(cfg, phi, theta, eps, gamma)[..., r1_wrench_index(cfg), :]


def d_bound_fast(
    cfg: VehicleConfig, phi: np.ndarray, theta: np.ndarray, *, eps=None, gamma=None, tol: float = 1e-10,
    wrenches: str = "r1",
) -> np.ndarray:
    """Largest D >= 0 with chi(phi, theta; eps + D, gamma + D) <= limit, vectorised over attitudes
    [rad]; 0 where infeasible at D = 0 (see :func:`feasible_at_zero`). ``wrenches="r1"`` uses the
    attitude's own wrenches (eq. (54)); ``"paper"`` the full eq. (22) set (all of r1..r4)."""
    eps = cfg.envelope.force_margin_n if eps is None else eps
    gamma = cfg.envelope.moment_margin_nm if gamma is None else gamma
    phi, theta = np.broadcast_arrays(np.asarray(phi, float), np.asarray(theta, float))
    shape = phi.shape
    phi, theta = phi.ravel(), theta.ravel()
    lim = cfg.rotor.max_thrust_to_weight
    model = model_for(cfg)

    def chi(d):
        e, g = eps + d, gamma + d
        u = _r1_wrenches(cfg, phi, theta, e, g) if wrenches == "r1" else attitude_wrenches(cfg, phi, theta, e, g)
        return max_thrust_over_wrenches(model, u) / cfg.weight_n

    lo = np.zeros_like(phi)
    ok0 = chi(lo) <= lim
    hi = np.full_like(phi, 1.0)
    for _ in range(60):  # bracket: grow hi until infeasible everywhere it matters
        bad = ok0 & (chi(hi) <= lim)
        if not bad.any():
            break
        hi = np.where(bad, 2.0 * hi, hi)
    lo = np.where(ok0, lo, 0.0)
    hi = np.where(ok0, hi, 0.0)
    while np.max(hi - lo) > tol:
        mid = 0.5 * (lo + hi)
        ok = chi(mid) <= lim
        lo = np.where(ok, mid, lo)
        hi = np.where(ok, hi, mid)
    return lo.reshape(shape)


def feasible_at_zero(cfg: VehicleConfig, phi, theta) -> np.ndarray:
    u = _r1_wrenches(cfg, np.asarray(phi, float), np.asarray(theta, float), None, None)
    return max_thrust_over_wrenches(model_for(cfg), u) / cfg.weight_n <= cfg.rotor.max_thrust_to_weight


class DMaxProblem:
    """Eq. (54) over all K wrenches of one attitude at once, compiled once (DPP)."""

    def __init__(self, cfg: VehicleConfig, k: int):
        import cvxpy as cp

        model = model_for(cfg)
        self.cp = cp
        self.U0 = cp.Parameter((6, k), name="U0")
        self.dU = cp.Parameter((6, k), name="dU")
        self.F = cp.Variable((8, k), name="f")
        self.D = cp.Variable(name="D")
        cons = [model.M @ self.F == self.U0 + self.dU * self.D, self.D >= 0]
        for i in range(4):
            cons.append(cp.norm(self.F[2 * i : 2 * i + 2, :], 2, axis=0) <= cfg.max_thrust_n)
        if cfg.upward_only:
            cons.append(self.F[1::2, :] >= 0)
            if math.isfinite(model.tilt_cone):
                cons.append(cp.abs(self.F[0::2, :]) <= model.tilt_cone * self.F[1::2, :])
        self.problem = cp.Problem(cp.Maximize(self.D), cons)
        assert self.problem.is_dcp(dpp=True)

    def solve(self, u0: np.ndarray, du: np.ndarray) -> float:
        cp = self.cp
        self.U0.value = u0.T
        self.dU.value = du.T
        with warnings.catch_warnings():  # OPTIMAL_INACCURATE is accepted below (tested to 1e-8 N)
            warnings.simplefilter("ignore", UserWarning)
            self.problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
        if self.problem.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
            return math.nan
        if self.problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            raise RuntimeError(f"cvxpy/Clarabel status {self.problem.status}")
        return float(self.D.value)


@functools.lru_cache(maxsize=8)
def _dmax_problem(cfg: VehicleConfig, k: int) -> DMaxProblem:
    return DMaxProblem(cfg, k)


def d_bound_cvx(cfg: VehicleConfig, phi: float, theta: float, *, eps=None, gamma=None) -> float:
    """Eq. (54) as one SOCP at one attitude [rad]; nan where infeasible even at D = 0."""
    eps = cfg.envelope.force_margin_n if eps is None else eps
    gamma = cfg.envelope.moment_margin_nm if gamma is None else gamma
    u0 = _r1_wrenches(cfg, phi, theta, eps, gamma)
    u1 = _r1_wrenches(cfg, phi, theta, eps + 1.0, gamma + 1.0)
    return _dmax_problem(cfg, u0.shape[0]).solve(u0, u1 - u0)


@dataclass(frozen=True)
class DisturbanceCurves:
    phi_deg: np.ndarray  # (n,)
    d: np.ndarray  # (2, n): theta = +phi, theta = -phi
    feasible: np.ndarray  # (2, n) bool: feasible at D = 0
    reading: str
    method: str

    @property
    def d_min(self) -> np.ndarray:
        """Eq. (55): min over the two lines (and, inside, over j)."""
        return self.d.min(axis=0)

    @property
    def d_max(self) -> float:
        """The largest bound along the diagonals (at hover for every config tiltsil ships)."""
        return float(self.d_min.max())

    def wind(self, cfg: VehicleConfig) -> np.ndarray:
        return d_to_wind(cfg, self.d_min, self.reading)


def disturbance_curves(
    cfg: VehicleConfig, phi_deg: np.ndarray | None = None, *, method: str = "fast",
    reading: str = DEFAULT_READING, progress=None,
) -> DisturbanceCurves:
    """Fig. 4 / 16: eq. (55)'s D along theta = +-phi (default phi = -90..90 deg, 0.5 deg steps)."""
    _reading(reading)
    phi_deg = np.arange(-90.0, 90.0 + 1e-9, 0.5) if phi_deg is None else np.asarray(phi_deg, float)
    phi = np.radians(phi_deg)
    d = np.empty((2, len(phi)))
    feas = np.empty((2, len(phi)), bool)
    for a, s in enumerate((1.0, -1.0)):
        feas[a] = feasible_at_zero(cfg, phi, s * phi)
        if method == "fast":
            d[a] = d_bound_fast(cfg, phi, s * phi)
            if progress:
                progress(a + 1, 2)
        elif method == "cvxpy":
            for m in range(len(phi)):
                v = d_bound_cvx(cfg, phi[m], s * phi[m])
                d[a, m] = 0.0 if not math.isfinite(v) else v
                if progress:
                    progress(a * len(phi) + m + 1, 2 * len(phi))
        else:
            raise TiltsilError(f"--method {method!r}: expected fast or cvxpy")
    return DisturbanceCurves(phi_deg=phi_deg, d=d, feasible=feas, reading=reading, method=method)


def angle_at_d(cfg: VehicleConfig, d: float, *, vertices: str = "paper", tol_deg: float = 1e-7) -> float:
    """The largest diagonal angle |phi| = |theta| whose disturbance bound is >= d: the diagonal limit
    of eq. (50) with margins eps + d, gamma + d (both diagonals; -inf if even hover fails)."""
    from .envelope import diagonal_limit_deg

    if not (math.isfinite(d) and d >= 0):
        raise TiltsilError(f"--d {d!r}: expected a finite disturbance bound >= 0 (N, N m)")
    e = cfg.envelope.force_margin_n + d
    g = cfg.envelope.moment_margin_nm + d
    return min(
        diagonal_limit_deg(cfg, s, vertices=vertices, eps=e, gamma=g, tol_deg=tol_deg) for s in (1, -1)
    )
