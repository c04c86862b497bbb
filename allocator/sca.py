"""Successive convex approximation of eqs. (24)-(30): the largest |phi| = |theta| of the set S.

For each roll/pitch configuration q of eq. (27) (v_q(theta) = u(s_phi theta, s_theta theta, ...),
(s_phi, s_theta) in {(+,+), (-,+), (+,-), (-,-)}) and each moment vertex N_j of eq. (18), the
non-convex problem (24) ``max theta s.t. M f = v_q(theta), ||f_i|| <= F_max`` is replaced at
iteration k by the convex problem (25)-(26) with the wrench linearised at theta_k:

    max theta   s.t.  M f = v_q(theta_k) + v_q'(theta_k) (theta - theta_k),
                      ||(f_h,i, f_v,i)||_2 <= F_max   (eq. (25), written as a second-order cone),
                      theta <= pi/2,
                      [f_v,i >= 0, |f_h,i| <= tan(range) f_v,i   for the §V vehicle, eq. (58)].

It is compiled once per vehicle as a cvxpy DPP problem whose Parameters are the affine wrench
(``v0 = v_q(theta_k) - v_q'(theta_k) theta_k`` and ``dv = v_q'(theta_k)``) and F_max, solved with
Clarabel; every iteration only updates the Parameters. Lemma 2 makes the linearised wrench at
least as large, component by component, as the true one, so every iterate is feasible for (24)
and the sequence theta_k is non-decreasing (Theorem 1) -- both are recorded and tested. Caveats
(tested): the u_3 part of Lemma 2 needs cos^2 concave, true only for |theta| <= 45 deg, not on all
of [-pi/2, pi/2] as the paper states; and with f_v >= 0 (§V) a larger vertical wrench *relaxes*
the tilt constraint, so §V sequences can overshoot before converging (``SCARun.monotone``).

The sign of eq. (20). ``sign(W_bj)`` is piecewise constant on (0, pi/2]; at the start point
theta_0 = 0 (eq. (29)) the paper's convention sign(0) = +1 would give the linearisation at the
*other* side of the kink of |W_bj|, so tiltsil uses the one-sided sign of the limit theta -> 0+,
i.e. sign(W(s_phi theta, s_theta theta)) = (-s_theta, s_phi, +1), for every theta_k in [0, pi/2].
Then v_q is smooth on [0, pi/2] and v_q' is its exact derivative.

Convergence. The paper stops when ||[f, theta]_{k+1} - [f, theta]_k||_2 <= 1e-6 (f in N, theta in
rad). The iterate f is not unique in general (the thrust cone leaves a face of minimisers), so the
f part of that norm can stall at the solver's accuracy; tiltsil therefore also stops when
|theta_{k+1} - theta_k| <= ``dtheta_tol`` (1e-10 rad) and reports which criterion fired.
Eq. (30) is then min over (q, j) of the converged theta. For the §V vehicle the second wrench
family of eq. (59) is included (c in {1, 2}), doubling the runs to 64.
"""

from __future__ import annotations

import functools
import math
import time
import warnings
from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np

from tiltsil.config import VehicleConfig

from .model import model_for
from .wrench_set import CONFIG_SIGNS, MOMENT_VERTICES

PAPER_TOL = 1e-6  # the paper's ||[f, theta]_{k+1} - [f, theta]_k|| <= 1e-6
DTHETA_TOL = 1e-10  # rad
CLARABEL_OPTS = dict(tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10, tol_ktratio=1e-8)


def wrench_and_slope(
    cfg: VehicleConfig, theta: float, q: int, j: int, family: int = 1, eps: float | None = None,
    gamma: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """v_q(theta) of eq. (27) for moment vertex N_j (0-based q, j) and its exact derivative d/dtheta,
    with the one-sided sign of theta -> 0+ (module note). ``family = -1`` is eq. (59)'s wrench."""
    eps = cfg.envelope.force_margin_n if eps is None else eps
    gamma = cfg.envelope.moment_margin_nm if gamma is None else gamma
    sp, st = CONFIG_SIGNS[q]
    mg = cfg.weight_n
    c, s = math.cos(theta), math.sin(theta)
    # W_B(sp theta, st theta), eq. (12), and its derivative
    w = np.array([-mg * st * s, mg * sp * c * s, mg * c * c])
    dw = np.array([-mg * st * c, mg * sp * (c * c - s * s), -2.0 * mg * c * s])
    sgn = np.array([-st, sp, 1.0])  # one-sided sign on (0, pi/2]
    force = -w - eps * sgn
    force[2] = -w[2] - family * eps * sgn[2]
    u = np.concatenate([force, gamma * MOMENT_VERTICES[j]])
    du = np.concatenate([-dw, np.zeros(3)])
    return u, du


class SCAProblem:
    """The convex subproblem (25) of one vehicle, compiled once (DPP)."""

    def __init__(self, cfg: VehicleConfig):
        model = model_for(cfg)
        self.cfg = cfg
        self.M = model.M
        self.f = cp.Variable(8, name="f")
        self.theta = cp.Variable(name="theta")
        self.v0 = cp.Parameter(6, name="v0")
        self.dv = cp.Parameter(6, name="dv")
        self.fmax = cp.Parameter(nonneg=True, name="fmax")
        cons = [model.M @ self.f == self.v0 + self.dv * self.theta, self.theta <= math.pi / 2]
        for i in range(4):
            cons.append(cp.norm(self.f[2 * i : 2 * i + 2], 2) <= self.fmax)
        if cfg.upward_only:
            cons.append(self.f[1::2] >= 0)
            if math.isfinite(model.tilt_cone):
                cons.append(cp.abs(self.f[0::2]) <= model.tilt_cone * self.f[1::2])
        self.problem = cp.Problem(cp.Maximize(self.theta), cons)
        assert self.problem.is_dcp(dpp=True)
        self.fmax.value = cfg.max_thrust_n

    def solve(self, u: np.ndarray, du: np.ndarray, theta_k: float) -> tuple[np.ndarray, float, str]:
        self.v0.value = u - du * theta_k
        self.dv.value = du
        with warnings.catch_warnings():  # OPTIMAL_INACCURATE is reported through the status
            warnings.simplefilter("ignore", UserWarning)
            self.problem.solve(solver=cp.CLARABEL, **CLARABEL_OPTS)
        st = self.problem.status
        if st not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            return np.full(8, np.nan), math.nan, st
        return np.asarray(self.f.value, float).copy(), float(self.theta.value), st


@functools.lru_cache(maxsize=8)
def _problem(cfg: VehicleConfig) -> SCAProblem:
    return SCAProblem(cfg)


@dataclass
class SCARun:
    """One (c, q, j) sequence: theta_k [deg] for k = 0.. and the step sizes."""

    family: int  # 1 = eq. (20), -1 = eq. (59)
    q: int  # 1..4, eq. (27)
    j: int  # 1..8, eq. (18)
    theta_deg: list[float] = field(default_factory=list)
    step_norm: list[float] = field(default_factory=list)  # ||[f, theta]_{k+1} - [f, theta]_k||_2
    dtheta_rad: list[float] = field(default_factory=list)
    stop: str = ""  # "paper" | "dtheta" | "max_iter" | solver status
    seconds: float = 0.0

    @property
    def label(self) -> str:
        fam = "u1" if self.family == 1 else "u2"
        return f"{fam}:q{self.q}:N{self.j}"

    @property
    def iterations(self) -> int:
        return len(self.theta_deg) - 1

    @property
    def theta_max_deg(self) -> float:
        return self.theta_deg[-1]

    @property
    def converged(self) -> bool:
        return self.stop in ("paper", "dtheta")

    @property
    def monotone(self) -> bool:
        t = np.asarray(self.theta_deg)
        return bool(np.all(np.diff(t) >= -1e-7))


@dataclass
class SCAResult:
    runs: list[SCARun]
    seconds: float

    @property
    def binding(self) -> SCARun:
        return min(self.runs, key=lambda r: r.theta_max_deg)

    @property
    def theta_max_deg(self) -> float:
        """Eq. (30): min over (q, j) (and c) of the converged theta."""
        return self.binding.theta_max_deg

    @property
    def all_converged(self) -> bool:
        return all(r.converged for r in self.runs)

    @property
    def all_monotone(self) -> bool:
        return all(r.monotone for r in self.runs)

    @property
    def total_iterations(self) -> int:
        return sum(r.iterations for r in self.runs)

    def to_dict(self) -> dict:
        b = self.binding
        return {
            "phi_max_deg": self.theta_max_deg,
            "theta_max_deg": self.theta_max_deg,
            "sca_iterations": b.iterations,
            "sca_iterations_max": max(r.iterations for r in self.runs),
            "sca_iterations_total": self.total_iterations,
            "sca_runs": len(self.runs),
            "sca_binding": b.label,
            "sca_converged": self.all_converged,
            "sca_monotone": self.all_monotone,
            "sca_stop_paper_criterion": sum(r.stop == "paper" for r in self.runs),
            "sca_stop_dtheta": sum(r.stop == "dtheta" for r in self.runs),
            "sca_seconds": self.seconds,
        }


def run_one(
    cfg: VehicleConfig, q: int, j: int, family: int = 1, *, max_iter: int = 100, tol: float = PAPER_TOL,
    dtheta_tol: float = DTHETA_TOL,
) -> SCARun:
    """The SCA sequence of eqs. (25)-(29) for configuration q and vertex N_j (1-based)."""
    t0 = time.perf_counter()
    prob = _problem(cfg)
    run = SCARun(family=family, q=q, j=j)
    theta = 0.0
    u, du = wrench_and_slope(cfg, theta, q - 1, j - 1, family)
    f = prob.M.T @ np.linalg.solve(prob.M @ prob.M.T, u)  # eq. (29)
    run.theta_deg.append(0.0)
    for _ in range(max_iter):
        f_new, th_new, status = prob.solve(u, du, theta)
        if not math.isfinite(th_new):
            run.stop = status
            break
        step = float(np.linalg.norm(np.append(f_new - f, th_new - theta)))
        dth = abs(th_new - theta)
        run.theta_deg.append(math.degrees(th_new))
        run.step_norm.append(step)
        run.dtheta_rad.append(dth)
        f, theta = f_new, th_new
        if step <= tol:
            run.stop = "paper"
            break
        if dth <= dtheta_tol:
            run.stop = "dtheta"
            break
        u, du = wrench_and_slope(cfg, theta, q - 1, j - 1, family)
    else:
        run.stop = "max_iter"
    run.seconds = time.perf_counter() - t0
    return run


def run_sca(cfg: VehicleConfig, *, progress=None, **kw) -> SCAResult:
    """All (c, q, j) runs and eq. (30)."""
    t0 = time.perf_counter()
    fams = (1, -1) if cfg.upward_only else (1,)
    jobs = [(c, q, j) for c in fams for q in range(1, 5) for j in range(1, 9)]
    runs = []
    for n, (c, q, j) in enumerate(jobs, 1):
        runs.append(run_one(cfg, q, j, c, **kw))
        if progress:
            progress(n, len(jobs))
    return SCAResult(runs=runs, seconds=time.perf_counter() - t0)
