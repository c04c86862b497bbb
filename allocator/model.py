"""The allocation model: eq. (10)'s matrix, its pseudo-inverse and a structured null-space basis.

M is evaluated from the simulator's compiled force/moment kernel
(:func:`vehicle_model.dynamics.effectiveness_from_kernel`), so allocation and physics are one
model; it equals eq. (10) as printed (tests/test_feasibility.py).

M (6x8) has full row rank (det(M M^T) = 256 l^4 (k_m^2/k_f^2 + l^2), §III), so every wrench u
has the 2-parameter family of rotor force vectors (eq. (8) ordering)

    f(a, b) = f0 + a n_a + b n_b,     f0 = M^+ u,

with {n_a, n_b} an orthonormal basis of null(M). tiltsil picks the basis so that ``n_a`` has
no vertical components (f_v of every rotor is independent of a). For the paper's '+' layout
null(M) is spanned by [a, b, -a, b, -a - 2kb/l, -b, a + 2kb/l, -b] (k = k_m/k_f), so such a
basis exists; it makes each rotor's squared thrust, for fixed b, a parabola in a
(``A_i^2 (a - c_i(b))^2 + rho_i(b)``) and the upward-thrust constraint f_v >= 0 of §V an
interval in b -- the structure the exact fast solver (:mod:`allocator.minmax`) exploits.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from tiltsil.config import VehicleConfig
from tiltsil.vehicle_model.dynamics import effectiveness_from_kernel
from tiltsil.vehicle_model.rotor_geometry import RotorGeometry, geometry_from_config


@dataclass(frozen=True)
class AllocationModel:
    """Everything the feasibility tests and the run-time allocation need, computed once."""

    cfg: VehicleConfig
    geom: RotorGeometry
    M: np.ndarray  # (6, 8) eq. (10)
    M_pinv: np.ndarray  # (8, 6) Moore-Penrose pseudo-inverse
    n_a: np.ndarray  # (8,) null-space direction with zero f_v entries
    n_b: np.ndarray  # (8,) the other null-space direction (orthogonal to n_a)
    max_thrust_n: float  # F_max per rotor
    tilt_cone: float  # tan(range) for range < 90 deg; inf for exactly 90 (f_v >= 0); nan = unlimited

    @property
    def upward_only(self) -> bool:
        return not math.isnan(self.tilt_cone)

    # Per-rotor coefficients of the parametrisation: f_h,i = P_h f0 + a A_i + b B_i,
    # f_v,i = P_v f0 + b C_i (the "p, q" of a wrench are M_pinv rows applied to u).
    @property
    def coeff_A(self) -> np.ndarray:
        return self.n_a[0::2]

    @property
    def coeff_B(self) -> np.ndarray:
        return self.n_b[0::2]

    @property
    def coeff_C(self) -> np.ndarray:
        return self.n_b[1::2]


def _null_space(M: np.ndarray) -> np.ndarray:
    """Orthonormal basis of ker M from the SVD (what ``scipy.linalg.null_space`` computes, without
    importing scipy.linalg at start-up)."""
    _, s, vh = np.linalg.svd(M, full_matrices=True)
    tol = np.finfo(float).eps * max(M.shape) * (s.max() if s.size else 0.0)
    rank = int(np.sum(s > tol))
    return vh[rank:].T.copy()


def build_model(cfg: VehicleConfig) -> AllocationModel:
    """Build the :class:`AllocationModel` of a vehicle (cheap; cache it per config)."""
    geom = geometry_from_config(cfg)
    M = effectiveness_from_kernel(cfg, geom)  # the simulator's own force/moment code
    M.setflags(write=False)
    M_pinv = np.linalg.pinv(M)
    N = _null_space(M)  # (8, 2), orthonormal
    if N.shape[1] != 2:
        raise ValueError(f"effectiveness matrix has a {N.shape[1]}-D null space, expected 2")
    V = N[1::2, :]  # f_v rows (4, 2)
    _, s, wt = np.linalg.svd(V)
    if s[1] > 1e-9 * max(s[0], 1e-300):
        raise ValueError("layout unsupported by the fast solver: f_v depends on both null-space directions")
    W = wt.T  # rotate the basis: V @ W = U S, second column ~ 0
    Nr = N @ W
    n_b, n_a = Nr[:, 0].copy(), Nr[:, 1].copy()
    n_a[1::2] = 0.0  # exact zeros (they are ~1e-17)
    if np.any(np.abs(n_a[0::2]) < 1e-12):
        raise ValueError("layout unsupported by the fast solver: a rotor's f_h is independent of n_a")
    rng = cfg.tilt.range_deg
    if rng >= 180.0:
        cone = math.nan
    elif rng >= 90.0:
        cone = math.inf
    else:
        cone = math.tan(math.radians(rng))
    for a in (M_pinv, n_a, n_b):
        a.setflags(write=False)
    return AllocationModel(
        cfg=cfg, geom=geom, M=M, M_pinv=M_pinv, n_a=n_a, n_b=n_b, max_thrust_n=cfg.max_thrust_n, tilt_cone=cone
    )


@functools.lru_cache(maxsize=32)
def model_for(cfg: VehicleConfig) -> AllocationModel:
    """Cached :class:`AllocationModel` per (frozen, hashable) config (both solvers share it)."""
    return build_model(cfg)
