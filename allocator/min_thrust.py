"""Minimum per-rotor thrust-to-weight chi_1 for independent control, eqs. (51)-(52), Fig. 3.

For theta = +phi (a = 1) and theta = -phi (a = 2), phi in [-90, 90] deg, and each moment vertex
N_j, eq. (51) is the SOCP ``min chi s.t. M f = u(phi, theta, eps, gamma, N_j), ||f_i|| <= chi m g``,
i.e. ``^j chi_1^a(phi) = T*(u) / (m g)`` with T* the exact min-max rotor thrust of
:mod:`allocator.minmax` (``method="fast"``) or the cvxpy/Clarabel reference (``method="cvxpy"``).
Eq. (52) takes the max over a and j; the number the paper quotes (0.57) is the max over phi too.

Only the attitude's own wrench (configuration r1 of eq. (22)) enters eq. (51); sweeping phi over
[-90, 90] on both lines theta = +-phi visits r2..r4 as well, so max over phi equals the max of
:func:`allocator.feasibility.required_chi` along the diagonals. For the §V vehicle both wrench
families of eq. (58) (eqs. (20) and (59)) are included; chi_1 = inf where f_v >= 0 alone is
impossible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tiltsil.config import VehicleConfig

from .feasibility import METHODS, min_max_thrust, model_for
from .wrench_set import attitude_wrenches

CURVES = ("theta=+phi", "theta=-phi")


def r1_wrench_index(cfg: VehicleConfig) -> np.ndarray:
    """Indices, in :func:`allocator.wrench_set.attitude_wrenches`' paper order, of configuration
    r1's 8 moment vertices (and eq. (59)'s 8 more for the §V vehicle)."""
    idx = list(range(8))
    if cfg.upward_only:
        idx += list(range(32, 40))
    return np.array(idx)


@dataclass(frozen=True)
class MinThrustCurves:
    phi_deg: np.ndarray  # (n,)
    chi_j: np.ndarray  # (2, K, n): a = theta=+phi / theta=-phi, K = 8 (16 for §V) vertices
    limit: float
    method: str

    @property
    def chi(self) -> np.ndarray:
        """(2, n): eq. (52)'s max over j, per curve (Fig. 3)."""
        return self.chi_j.max(axis=1)

    @property
    def chi1_max(self) -> float:
        return float(self.chi.max())

    @property
    def chi1_at_deg(self) -> float:
        """|phi| (= |theta|) of the largest requirement (the smallest such |phi| if tied)."""
        c = self.chi.max(axis=0)
        k = np.flatnonzero(c >= c.max() - 1e-12)
        return float(np.min(np.abs(self.phi_deg[k])))

    def to_dict(self) -> dict:
        c = self.chi
        return {
            "chi1_max": self.chi1_max,
            "chi1_at_deg": self.chi1_at_deg,
            "chi1_hover": float(c[0, np.argmin(np.abs(self.phi_deg))]),
            "limit": self.limit,
            "all_feasible": bool(np.all(c <= self.limit)),
            "method": self.method,
        }


def min_thrust_curves(
    cfg: VehicleConfig, phi_deg: np.ndarray | None = None, *, method: str = "fast", eps=None, gamma=None,
    progress=None,
) -> MinThrustCurves:
    """Fig. 3: chi_1 along theta = +-phi (default phi = -90..90 deg in 0.5 deg steps)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, not {method!r}")
    phi_deg = np.arange(-90.0, 90.0 + 1e-9, 0.5) if phi_deg is None else np.asarray(phi_deg, float)
    phi = np.radians(phi_deg)
    idx = r1_wrench_index(cfg)
    out = np.empty((2, len(idx), len(phi)))
    for a, sgn in enumerate((1.0, -1.0)):
        u = attitude_wrenches(cfg, phi, sgn * phi, eps, gamma)[:, idx, :]  # (n, K, 6)
        if method == "fast":
            t, _, _ = min_max_thrust(model_for(cfg), u)
        else:
            from .feasibility_cvx import min_max_thrust_cvx

            t = np.empty(u.shape[:2])
            for m in range(len(phi)):
                t[m] = min_max_thrust_cvx(cfg, u[m])
                if progress:
                    progress(a * len(phi) + m + 1, 2 * len(phi))
        out[a] = (t / cfg.weight_n).T
        if progress and method == "fast":
            progress(a + 1, 2)
    return MinThrustCurves(phi_deg=phi_deg, chi_j=out, limit=cfg.rotor.max_thrust_to_weight, method=method)
