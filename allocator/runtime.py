"""Run-time control allocation: body wrench -> rotor thrusts, tilt angles and speeds.

Called by the controller every control step. For a wrench w = [F_B; M_B] (body FRD, N, N m):

1. f = M^+ w, the minimum-norm rotor force vector (eq. (9)), then (F_i, alpha_i) by eq. (15)
   and rotor speeds omega_i = sqrt(F_i / k_f) by eq. (1). If every F_i <= F_max and every tilt
   is within range, that is the answer (``mode == "min_norm"``).
2. Otherwise the null space of M is used (the vehicle is over-actuated: 8 inputs, 6 outputs):
   the exact min-max-thrust solution of :mod:`allocator.minmax` gives T*(w), the least
   achievable largest rotor thrust. If T*(w) <= F_max, f moves from the minimum-norm solution
   towards the min-max one just far enough to meet every limit (``mode == "redistributed"``;
   the wrench is produced exactly).
3. If T*(w) > F_max no allocation can produce w: the wrench is *saturated* (``mode ==
   "saturated"``). Priority (documented, configurable per call): the ``keep`` wrench (default
   [0, 0, 0, M_B]: keep the moment, give up force) is kept and the rest is scaled,
   w' = keep + s (w - keep) with the largest s in [0, 1] that is feasible (T* is convex in s,
   so bisection is exact). If ``keep`` itself is infeasible (e.g. a pure moment with
   upward-only thrust), the first of keep, w, [F_B; 0] that is feasible at some scale is scaled
   from zero (``scale`` is then reported as 0). The controller passes keep = [gravity compensation; M_B] so the vehicle gives up lateral
   manoeuvre before it gives up attitude or altitude. ``demand_ratio = T*(w) / F_max`` says by
   how much the request exceeded the vehicle (> 1 when saturated).

Cost (``benchmarks/envelope.py`` prints the figures with its machine line): ~5 us per call
unsaturated or redistributed near hover (one numba kernel call plus the result record), ~20 us
when the null space is needed, ~60-120 us saturated (the scaling bisection).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tiltsil.config import VehicleConfig
from tiltsil.records import fast_instance
from tiltsil.vehicle_model.rotor_geometry import body_wrench

from .feasibility import model_for
from .minmax import OUT_N, allocate_into

MODES = ("min_norm", "redistributed", "saturated", "least_squares")

#: Weights of the least-squares fallback on [F_B (1/N); M_B (1/(N m))]: a moment error of
#: 0.1 N m costs as much as a force error of 1 N (moment first, as the scaling priority).
LSQ_WEIGHTS = np.array([1.0, 1.0, 1.0, 10.0, 10.0, 10.0])


@dataclass(frozen=True)
class Allocation:
    """One allocation; arrays are (4,) per rotor unless stated."""

    f: np.ndarray  # (8,) eq. (8) ordering, N
    thrust_n: np.ndarray  # F_i
    tilt_rad: np.ndarray  # alpha_i in (-pi, pi]
    rotor_speed_rad_s: np.ndarray  # omega_i = sqrt(F_i / k_f)
    requested_wrench: np.ndarray  # (6,)
    achieved_wrench: np.ndarray  # (6,) = M f
    mode: str  # one of MODES
    demand_ratio: float  # T*(requested) / F_max (min-norm peak / F_max when mode == min_norm)
    scale: float  # s of the saturation priority (1 unless saturated)
    thrust_ratio: np.ndarray  # F_i / F_max

    @property
    def saturated(self) -> bool:
        return self.mode in ("saturated", "least_squares")

    @classmethod
    def _make(cls, fields: dict) -> "Allocation":
        """``cls(**fields)`` through :func:`tiltsil.records.fast_instance` (the frozen
        ``__init__`` would be ~3 us of the ~5 us an unsaturated allocation costs)."""
        return fast_instance(cls, fields)


_NO_KEEP = np.zeros(6)


class Allocator:
    """Run-time allocator of one vehicle (state-free; safe to share)."""

    def __init__(self, cfg: VehicleConfig):
        self.cfg = cfg
        self.model = model_for(cfg)
        m = self.model
        wm = LSQ_WEIGHTS[:, None] * m.M
        lipschitz = float(np.linalg.eigvalsh(wm.T @ wm).max())
        self._args = (m.M_pinv, m.n_a, m.n_b, m.coeff_A, m.coeff_B, m.coeff_C, m.tilt_cone, m.max_thrust_n,
                      np.ascontiguousarray(m.M), LSQ_WEIGHTS, lipschitz)
        self._kf = cfg.kf
        self._fmax = m.max_thrust_n

    def allocate(self, wrench_frd: np.ndarray, keep: np.ndarray | None = None) -> Allocation:
        """Allocate body wrench [F_B (N); M_B (N m)] (6,), FRD. ``keep``: the part of the wrench
        to preserve when saturated (default: the moment)."""
        w = np.asarray(wrench_frd, dtype=float)
        if w.shape != (6,):
            raise ValueError(f"wrench must be 6 finite numbers, got {w!r}")
        if keep is None:
            keep, has_keep = _NO_KEEP, False
        else:
            keep, has_keep = np.asarray(keep, dtype=float), True
        # one compiled call: finiteness check, allocation, thrust/tilt/speed, M f (bit-equal
        # to the former numpy post-processing: same libm hypot/atan2/sqrt, M f summed in order)
        out = np.empty(OUT_N)
        mode, demand, scale = allocate_into(out, w, keep, has_keep, *self._args, self._kf)
        if mode < 0:
            raise ValueError(f"wrench must be 6 finite numbers, got {w!r}")
        return Allocation._make(
            {
                "f": out[0:8],
                "thrust_n": out[8:12],
                "tilt_rad": out[12:16],
                "rotor_speed_rad_s": out[16:20],
                "requested_wrench": w,
                "achieved_wrench": out[20:26],
                "mode": MODES[mode],
                "demand_ratio": float(demand),
                "scale": float(scale),
                "thrust_ratio": out[26:30],
            }
        )

    def wrench_of(self, thrust_n: np.ndarray, tilt_rad: np.ndarray) -> np.ndarray:
        """Wrench produced by given thrusts and tilts (the simulator's model)."""
        return body_wrench(self.model.geom, thrust_n, tilt_rad)
