"""Reference solver: the per-wrench min-max thrust as a cvxpy SOCP (Clarabel), built once (DPP).

For K wrenches u_k (the columns of the parameter U) it solves the separable problem

    minimise sum_k t_k   s.t.  M f_k = u_k,  ||(f_h,i,k, f_v,i,k)||_2 <= t_k  (eq. (16)),
                               f_v,i,k >= 0            (upward thrust only, eq. (58)),
                               |f_h,i,k| <= tan(range) f_v,i,k   (tilt range < 90 deg),

whose optimum has every t_k at its own minimum T*(u_k) (the objective is separable). The
problem is compiled once per (vehicle, K) with ``U`` a ``cp.Parameter``; re-solving only
updates the parameter (DPP), which is how the paper's CVX loop over a grid is meant to run.
"""

from __future__ import annotations

import functools
import math
import warnings

import cvxpy as cp
import numpy as np

from tiltsil.config import VehicleConfig

from .model import model_for


class MinMaxThrustProblem:
    """A compiled DPP problem for K wrenches of one vehicle."""

    def __init__(self, cfg: VehicleConfig, k: int):
        model = model_for(cfg)
        self.cfg = cfg
        self.k = k
        self.U = cp.Parameter((6, k), name="U")
        self.F = cp.Variable((8, k), name="f")
        self.t = cp.Variable(k, name="t")
        cons = [model.M @ self.F == self.U]
        for i in range(4):
            cons.append(cp.norm(self.F[2 * i : 2 * i + 2, :], 2, axis=0) <= self.t)
        if cfg.upward_only:
            cons.append(self.F[1::2, :] >= 0)
            if math.isfinite(model.tilt_cone):
                cons.append(cp.abs(self.F[0::2, :]) <= model.tilt_cone * self.F[1::2, :])
        self.problem = cp.Problem(cp.Minimize(cp.sum(self.t)), cons)
        assert self.problem.is_dcp(dpp=True)

    def solve(self, wrenches: np.ndarray) -> np.ndarray:
        """T*(u_k) [N] for wrenches (k, 6); inf where infeasible."""
        self.U.value = np.asarray(wrenches, float).T
        self.problem.solve(solver=cp.CLARABEL)
        if self.problem.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
            # some wrench cannot be met: solve them one by one to find which
            return np.array([_single(self, w) for w in wrenches])
        if self.problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            raise RuntimeError(f"cvxpy/Clarabel status {self.problem.status}")
        return np.asarray(self.t.value, float).copy()


def _single(big: MinMaxThrustProblem, w: np.ndarray) -> float:
    p = _problem(big.cfg, 1)
    p.U.value = np.asarray(w, float).reshape(6, 1)
    with warnings.catch_warnings():  # an infeasible wrench is an answer here, not a warning
        warnings.simplefilter("ignore", UserWarning)
        p.problem.solve(solver=cp.CLARABEL)
    if p.problem.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
        return math.inf
    return float(p.t.value[0])


@functools.lru_cache(maxsize=16)
def _problem(cfg: VehicleConfig, k: int) -> MinMaxThrustProblem:
    return MinMaxThrustProblem(cfg, k)


def min_max_thrust_cvx(cfg: VehicleConfig, wrenches: np.ndarray) -> np.ndarray:
    """cvxpy counterpart of :func:`allocator.feasibility.min_max_thrust` (T only), shape (...)."""
    u = np.asarray(wrenches, float)
    shape = u.shape[:-1]
    if u.ndim == 1:
        u = u[None]
    k = u.shape[-2]
    flat = u.reshape(-1, k, 6)
    p = _problem(cfg, k)
    out = np.array([p.solve(block) for block in flat])
    return out.reshape(shape)
