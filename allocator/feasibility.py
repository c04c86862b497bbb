"""Feasibility of attitudes: eqs. (16), (20)-(22) and §V's (58)-(59), as a margin.

The central quantity is ``chi`` -- the smallest per-rotor thrust-to-weight ratio with which an
attitude satisfies every wrench of its vertex set (eq. (51)/(52) at one attitude):

    chi(phi, theta) = max_k  min_f max_i ||f_i|| / (m g)   s.t.  M f = u_k(phi, theta), tilt limits.

The attitude is feasible (in the paper's set S) iff ``chi <= F_max / (m g)``; ``margin =
F_max/(m g) - chi`` is positive inside, zero on the boundary, and smooth enough to root-find.

Two independent solvers give ``chi``: ``method="fast"`` (exact, numba, :mod:`allocator.minmax`)
and ``method="cvxpy"`` (Clarabel SOCP, :mod:`allocator.feasibility_cvx`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tiltsil.config import VehicleConfig

from .minmax import solve_batch, solve_max_batch, solve_max_seq_serial
from .model import AllocationModel, model_for
from .wrench_set import attitude_wrenches, wrench_labels

METHODS = ("fast", "cvxpy")


def min_max_thrust(model: AllocationModel, wrenches: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact least largest-rotor thrust [N] for each wrench (..., 6).

    Returns (T, f, binding_rotor) with shapes (...), (..., 8), (...); T = inf where the tilt
    limits cannot be met at all."""
    u = np.asarray(wrenches, dtype=float)
    shape = u.shape[:-1]
    u2 = np.ascontiguousarray(u.reshape(-1, 6))
    f0 = u2 @ model.M_pinv.T
    P = np.ascontiguousarray(f0[:, 0::2])
    Q = np.ascontiguousarray(f0[:, 1::2])
    t, a, b, bind = solve_batch(P, Q, model.coeff_A, model.coeff_B, model.coeff_C, model.tilt_cone)
    f = f0 + a[:, None] * model.n_a + b[:, None] * model.n_b
    return t.reshape(shape), f.reshape(shape + (8,)), bind.reshape(shape)


@dataclass(frozen=True)
class AttitudeCheck:
    """Result of checking one attitude (angles in degrees for display)."""

    phi_deg: float
    theta_deg: float
    chi: float  # required per-rotor thrust-to-weight
    limit: float  # the vehicle's F_max / (m g)
    binding_wrench: str  # label of the hardest wrench, e.g. "u1:r3:N5"
    binding_rotor: int | None  # 1-based rotor that reaches chi at that wrench (None: tilt binds)
    rotor_thrust_ratio: tuple[float, ...] | None  # per-rotor F_i/(m g) at the hardest wrench
    rotor_tilt_deg: tuple[float, ...] | None
    method: str
    vertices: str

    @property
    def margin(self) -> float:
        return self.limit - self.chi

    @property
    def feasible(self) -> bool:
        return bool(self.chi <= self.limit)

    @property
    def binds(self) -> str:
        """"tilt" when the tilt limits alone rule the hardest wrench out (chi = inf), else
        "thrust" (rotor ``binding_rotor`` reaches chi)."""
        return "tilt" if not np.isfinite(self.chi) else "thrust"

    def to_dict(self) -> dict:
        return {
            "phi_deg": self.phi_deg,
            "theta_deg": self.theta_deg,
            "feasible": self.feasible,
            "chi": self.chi,
            "limit": self.limit,
            "margin": self.margin,
            "binds": self.binds,
            "binding_wrench": self.binding_wrench,
            "binding_rotor": self.binding_rotor,
            "rotor_thrust_ratio": None if self.rotor_thrust_ratio is None else list(self.rotor_thrust_ratio),
            "rotor_tilt_deg": None if self.rotor_tilt_deg is None else list(self.rotor_tilt_deg),
            "method": self.method,
            "vertices": self.vertices,
        }


def required_chi(
    cfg: VehicleConfig,
    phi: np.ndarray,
    theta: np.ndarray,
    *,
    eps=None,
    gamma=None,
    vertices: str = "paper",
    method: str = "fast",
    serial: bool = False,
) -> np.ndarray:
    """chi for every attitude (any broadcastable shapes, radians). ``serial``: solve on the
    calling thread only (:func:`allocator.minmax.solve_max_seq_serial`, which releases the
    GIL and seeds each attitude with the previous one's hardest wrench: for a worker thread
    beside a flight, attitudes in flight order); the same values."""
    u = attitude_wrenches(cfg, phi, theta, eps, gamma, vertices)
    if method == "fast":
        return max_thrust_over_wrenches(model_for(cfg), u, serial=serial) / cfg.weight_n
    if method == "cvxpy":
        from .feasibility_cvx import min_max_thrust_cvx

        return min_max_thrust_cvx(cfg, u).max(axis=-1) / cfg.weight_n
    raise ValueError(f"method must be one of {METHODS}, not {method!r}")


def max_thrust_over_wrenches(model: AllocationModel, wrenches: np.ndarray, coarse_iters: int = 10, serial: bool = False) -> np.ndarray:
    """max_k T*(u_k) [N] over the second-to-last axis of ``wrenches`` (..., K, 6), exact.

    Uses :func:`allocator.minmax.solve_max_batch`, which prunes wrenches that provably cannot be
    the hardest (convexity bounds) before solving the rest exactly."""
    u = np.asarray(wrenches, dtype=float)
    shape, k = u.shape[:-2], u.shape[-2]
    f0 = u.reshape(-1, k, 6) @ model.M_pinv.T
    P = np.ascontiguousarray(f0[..., 0::2])
    Q = np.ascontiguousarray(f0[..., 1::2])
    solve = solve_max_seq_serial if serial else solve_max_batch
    t, _, _, _, _ = solve(P, Q, model.coeff_A, model.coeff_B, model.coeff_C, model.tilt_cone, coarse_iters)
    return t.reshape(shape)


def attitude_margin(cfg: VehicleConfig, phi: float, theta: float, **kw) -> float:
    """Required per-rotor thrust-to-weight chi of one attitude [rad] (feasible iff <= limit)."""
    return float(required_chi(cfg, phi, theta, **kw))


def check_attitude(
    cfg: VehicleConfig, phi_deg: float, theta_deg: float, *, vertices: str = "paper", method: str = "fast"
) -> AttitudeCheck:
    """Full report for one attitude: chi, margin, which wrench vertex and which rotor bind."""
    phi, theta = np.radians(phi_deg), np.radians(theta_deg)
    u = attitude_wrenches(cfg, phi, theta, vertices=vertices)
    t, f, bind = min_max_thrust(model_for(cfg), u)
    if method == "cvxpy":
        from .feasibility_cvx import min_max_thrust_cvx

        t = min_max_thrust_cvx(cfg, u)
    elif method != "fast":
        raise ValueError(f"method must be one of {METHODS}, not {method!r}")
    k = int(np.argmax(t))
    fk = f[k]
    thrust = np.hypot(fk[0::2], fk[1::2])
    tilt = np.degrees(np.arctan2(fk[0::2], fk[1::2]))
    if not np.isfinite(t[k]):  # no allocation exists: there is no binding rotor or thrust to show
        return AttitudeCheck(
            phi_deg=float(phi_deg), theta_deg=float(theta_deg), chi=float("inf"),
            limit=cfg.rotor.max_thrust_to_weight, binding_wrench=wrench_labels(cfg, vertices)[k],
            binding_rotor=None, rotor_thrust_ratio=None, rotor_tilt_deg=None, method=method, vertices=vertices,
        )
    return AttitudeCheck(
        phi_deg=float(phi_deg),
        theta_deg=float(theta_deg),
        chi=float(t[k] / cfg.weight_n),
        limit=cfg.rotor.max_thrust_to_weight,
        binding_wrench=wrench_labels(cfg, vertices)[k],
        binding_rotor=int(bind[k]) + 1,
        rotor_thrust_ratio=tuple(float(x) for x in thrust / cfg.weight_n),
        rotor_tilt_deg=tuple(float(x) for x in tilt),
        method=method,
        vertices=vertices,
    )
