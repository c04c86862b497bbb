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

Allocation policies (``[controller] allocation`` of the vehicle config, :data:`POLICIES`):

* ``"prioritized"`` (default): steps 1-3 above.
* ``"desaturate"``: PX4's sequential desaturation (``CA_METHOD`` 1; what ``CA_METHOD`` 2 "auto"
  picks for a multirotor, tilt-rotor included): pseudo-inverse, then the thrust cut along body
  z (never raised), roll and pitch desaturated, yaw added and desaturated with 15 % headroom,
  thrust cut again, and the rotors clipped (:func:`desaturate_allocation`); ``"desaturated"``
  when part of the wrench was given up.
* ``"clip"``: what simple firmware (PX4's ``CA_METHOD`` 0) does -- step 1 only, then each rotor is clipped on its own:
  thrust F_i to [0, F_max] and tilt alpha_i to the servo range, keeping the other of the two
  (:func:`clip_allocate_into`). No null-space use, no priority: when the wrench is beyond the
  vehicle the produced wrench is whatever the clipped rotors give (moment included), reported as
  ``mode == "clipped"``.

Cost (``benchmarks/envelope.py`` prints the figures with its machine line): ~5 us per call
unsaturated or redistributed near hover (one numba kernel call plus the result record), ~20 us
when the null space is needed, ~60-120 us saturated (the scaling bisection). The saturation
bisection's feasibility tests share one set of scratch arrays (allocator.minmax._largest_scale);
in a flight at the thrust limit (pil_beta61) it is still the costliest part of a tick
(``benchmarks/tick_kernel.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from tiltsil.config import ALLOCATION_POLICIES, VehicleConfig
from tiltsil.records import fast_instance
from tiltsil.vehicle_model.rotor_geometry import body_wrench

from .feasibility import model_for
from .minmax import OUT_ACHIEVED, OUT_F, OUT_N, OUT_RATIO, OUT_SPEED, OUT_THRUST, OUT_TILT, allocate_into, write_outputs

MODES = ("min_norm", "redistributed", "saturated", "least_squares", "clipped", "desaturated")
#: mode index of a clip-policy allocation in which some rotor was clipped
MODE_CLIPPED = 4
#: mode index of a desaturate-policy allocation that gave up part of the wrench
MODE_DESATURATED = 5

#: allocation policies, by config name; the index is the policy code of :func:`allocate_policy_into`
POLICIES = ALLOCATION_POLICIES
POLICY_PRIORITIZED, POLICY_CLIP, POLICY_DESATURATE = 0, 1, 2
#: PX4's sequential desaturation: actuators whose normalised sensitivity to the control axis
#: is below this are ignored (ControlAllocationSequentialDesaturation::computeDesaturationGain)
DESAT_MIN_SENSITIVITY = 0.2
#: headroom above the actuator maximum while yaw is desaturated (15 % of the range, mixYaw)
DESAT_YAW_HEADROOM = 0.15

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
        return self.mode in ("saturated", "least_squares", "clipped", "desaturated")

    @classmethod
    def _make(cls, fields: dict) -> "Allocation":
        """``cls(**fields)`` through :func:`tiltsil.records.fast_instance` (the frozen
        ``__init__`` would be ~3 us of the ~5 us an unsaturated allocation costs)."""
        return fast_instance(cls, fields)

    @classmethod
    def from_outputs(cls, out: np.ndarray, wrench: np.ndarray, mode: int, demand: float, scale: float) -> "Allocation":
        """The allocation held in a compiled kernel's ``out`` vector (``minmax.OUT_*`` layout)."""
        return cls._make(
            {
                "f": out[OUT_F:OUT_F + 8],
                "thrust_n": out[OUT_THRUST:OUT_THRUST + 4],
                "tilt_rad": out[OUT_TILT:OUT_TILT + 4],
                "rotor_speed_rad_s": out[OUT_SPEED:OUT_SPEED + 4],
                "requested_wrench": wrench,
                "achieved_wrench": out[OUT_ACHIEVED:OUT_ACHIEVED + 6],
                "mode": MODES[mode],
                "demand_ratio": float(demand),
                "scale": float(scale),
                "thrust_ratio": out[OUT_RATIO:OUT_RATIO + 4],
            }
        )


_NO_KEEP = np.zeros(6)


class Allocator:
    """Run-time allocator of one vehicle (state-free; safe to share); the ``prioritized`` policy."""

    policy = "prioritized"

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

    @property
    def kernel_args(self) -> tuple:
        """The arguments of the compiled :func:`allocator.minmax.allocate_into` after
        ``(out, wrench, keep, has_keep)``: ``(M_pinv, n_a, n_b, A, B, C, cone, F_max, M,
        weights, lipschitz, k_f)``, for compiled loops that allocate in-kernel (the controller's
        fused step)."""
        return (*self._args, self._kf)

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
        return Allocation.from_outputs(out, w, mode, demand, scale)

    def wrench_of(self, thrust_n: np.ndarray, tilt_rad: np.ndarray) -> np.ndarray:
        """Wrench produced by given thrusts and tilts (the simulator's model)."""
        return body_wrench(self.model.geom, thrust_n, tilt_rad)


# ---------------------------------------------------------------------------------------------
# The clip policy (pure, compiled; the in-process kernel may call it directly)
# ---------------------------------------------------------------------------------------------


@njit(cache=True)
def clip_allocation(wrench, m_pinv, fmax, cone):
    """Pseudo-inverse, then per-rotor clipping (the ``clip`` policy).

    ``f = M^+ w`` (eq. (9)); per rotor i, with (f_h, f_v) = f[2i], f[2i+1]: thrust
    F_i = hypot(f_h, f_v) clipped to [0, ``fmax``] and tilt alpha_i = atan2(f_h, f_v) clipped to
    the servo range (``cone`` as :class:`allocator.model.AllocationModel.tilt_cone`: nan =
    unlimited, inf = |alpha| <= 90 deg, finite = |alpha| <= atan(cone)); the rotor then gives
    (F_i sin alpha_i, F_i cos alpha_i). Returns (f (8,), clipped: bool, peak F_i / fmax before
    clipping)."""
    return clip_allocation_of(m_pinv @ wrench, fmax, cone)


@njit(cache=True)
def clip_allocation_of(f, fmax, cone):
    """The per-rotor clipping of :func:`clip_allocation` applied to rotor forces ``f`` (8,), in
    place. Returns (f, clipped, peak F_i / fmax before clipping)."""
    tol = 1e-9 * fmax
    amax = math.pi if math.isnan(cone) else math.atan(cone)
    clipped = False
    peak = 0.0
    for i in range(f.shape[0] // 2):
        fh = f[2 * i]
        fv = f[2 * i + 1]
        t = math.hypot(fh, fv)
        peak = max(peak, t)
        a = math.atan2(fh, fv)
        changed = False
        if t > fmax + tol:
            t = fmax
            changed = True
        if a > amax:
            a = amax
            changed = True
        elif a < -amax:
            a = -amax
            changed = True
        if changed:
            clipped = True
            f[2 * i] = t * math.sin(a)
            f[2 * i + 1] = t * math.cos(a)
    return f, clipped, peak / fmax


@njit(cache=True)
def clip_allocate_into(out, wrench, m_pinv, fmax, cone, m, kf):
    """:func:`clip_allocation` with the per-rotor outputs of :func:`allocator.minmax.allocate_into`
    (same ``out`` layout, ``OUT_N`` long). Returns (mode, demand, scale): mode 0 (``min_norm``)
    when nothing was clipped, ``MODE_CLIPPED`` when some rotor was, -1 when the wrench was not 6
    finite numbers; demand = the min-norm peak F_i / F_max; scale 1."""
    for i in range(6):
        if not math.isfinite(wrench[i]):
            return -1, 0.0, 0.0
    f, clipped, demand = clip_allocation(wrench, m_pinv, fmax, cone)
    write_outputs(out, f, m, fmax, kf)
    return (MODE_CLIPPED if clipped else 0), demand, 1.0


@njit(cache=True)
def allocate_policy_into(policy, out, wrench, keep, has_keep, m_pinv, n_a, n_b, A, B, C, cone, fmax, m, weights,
                         lipschitz, kf):
    """The one selection point: ``policy`` (:data:`POLICY_PRIORITIZED` / :data:`POLICY_CLIP`)
    -> :func:`allocator.minmax.allocate_into` / :func:`clip_allocate_into` (``keep`` and the
    null-space arguments are unused by the clip policy). Same ``out`` layout and returns."""
    if policy == POLICY_CLIP:
        return clip_allocate_into(out, wrench, m_pinv, fmax, cone, m, kf)
    if policy == POLICY_DESATURATE:
        return desaturate_allocate_into(out, wrench, m_pinv, fmax, cone, m, kf)
    return allocate_into(out, wrench, keep, has_keep, m_pinv, n_a, n_b, A, B, C, cone, fmax, m, weights, lipschitz, kf)


@njit(cache=True)
def _rotor_thrusts(f, fmax):
    """Normalised rotor thrusts |(f_h, f_v)_i| / F_max (4,)."""
    n = f.shape[0] // 2
    t = np.empty(n)
    for i in range(n):
        t[i] = math.hypot(f[2 * i], f[2 * i + 1]) / fmax
    return t


@njit(cache=True)
def _desaturation_gain(f, d, fmax, upper):
    """PX4's ``computeDesaturationGain`` on the rotor thrusts: for every rotor whose normalised
    thrust sensitivity along ``d`` (``s_i = (f_i . d_i) / (F_i F_max)``, linearised) is at least
    :data:`DESAT_MIN_SENSITIVITY` and whose thrust is above ``upper`` (normalised), the gain
    ``k_i = (upper - t_i) / s_i`` that brings it back; returns ``k_min + k_max`` over them (each
    starts at 0), so saturation on both sides of the direction is balanced as in PX4."""
    kmin = 0.0
    kmax = 0.0
    n = f.shape[0] // 2
    for i in range(n):
        fh, fv = f[2 * i], f[2 * i + 1]
        t = math.hypot(fh, fv)
        if t <= 0.0:
            continue
        sens = (fh * d[2 * i] + fv * d[2 * i + 1]) / (t * fmax)
        if abs(sens) < DESAT_MIN_SENSITIVITY:
            continue
        tn = t / fmax
        if tn > upper:
            k = (upper - tn) / sens
            kmin = min(kmin, k)
            kmax = max(kmax, k)
    return kmin + kmax


@njit(cache=True)
def _desaturate(f, d, fmax, upper, increase_only, k_cap):
    """PX4's ``desaturateActuators``: add ``k d`` with the gain of :func:`_desaturation_gain`,
    then half of a recomputed gain once more (``increase_only``: negative gains are dropped;
    the total gain is at most ``k_cap``). Returns (``f`` changed, the total gain)."""
    changed = False
    total = 0.0
    for it in range(2):
        k = _desaturation_gain(f, d, fmax, upper)
        if increase_only and k < 0.0:
            k = 0.0
        if it == 1:
            k *= 0.5
        if total + k > k_cap:
            k = k_cap - total
        total += k
        if k != 0.0:
            changed = True
            for j in range(f.shape[0]):
                f[j] += k * d[j]
    return changed, total


@njit(cache=True)
def _axis_direction(m_pinv, axis, fmax):
    """Column ``axis`` of M^+ scaled so that the largest normalised rotor-thrust sensitivity
    it can have (``|d_i| / F_max``) is 1 -- the unit scale PX4's normalised mixer columns have,
    on which :data:`DESAT_MIN_SENSITIVITY` is defined. Returns (d, the scale)."""
    n = m_pinv.shape[0]
    d = np.empty(n)
    big = 0.0
    for i in range(n // 2):
        big = max(big, math.hypot(m_pinv[2 * i, axis], m_pinv[2 * i + 1, axis]))
    sc = fmax / big if big > 0.0 else 0.0
    for j in range(n):
        d[j] = m_pinv[j, axis] * sc
    return d, sc


@njit(cache=True)
def desaturate_allocation(wrench, m_pinv, fmax, cone):
    """PX4's sequential desaturation (``CA_METHOD`` 1, ``MC_AIRMODE`` 0, *mixAirmodeDisabled*;
    ``CA_METHOD`` 2 picks it for multirotors, tilt-rotor multirotors included), on this
    vehicle's rotor forces ``f`` (8,) with the rotor thrusts |f_i| <= F_max as the actuator
    limits:

    1. ``f = M^+ [F_B; M_x; M_y; 0]`` (no yaw);
    2. desaturate along the body-z thrust column of M^+ (increase F_z only, i.e. *reduce* the
       upward thrust, never add to it, and at most to zero: PX4's motors cannot reverse);
    3. desaturate along roll (M_x), then along pitch (M_y);
    4. add yaw ``M^+ [0; 0; 0; 0; 0; M_z]`` and desaturate along yaw with the upper limit
       raised by 15 % of the range; then reduce thrust again along body z;
    5. clip each rotor as :func:`clip_allocation` does (thrust to [0, F_max], tilt to range).

    Net priority (PX4's): thrust is cut first, roll/pitch before yaw, yaw sacrificed first; the
    body x/y force columns are never desaturated (they are cut only by the final clip). The
    desaturation gains are linearised in the thrust magnitudes |f_i| (PX4's actuators are
    linear; ours are 2-D force vectors). Returns (f, changed: the wrench was not produced
    as requested, peak min-norm F_i / F_max)."""
    n = m_pinv.shape[0]
    f = np.zeros(n)  # M^+ [F_B; M_x; M_y; 0] and its yaw column, summed in a fixed order
    f_yaw = np.zeros(n)
    for j in range(n):
        acc = 0.0
        for r in range(5):
            acc += m_pinv[j, r] * wrench[r]
        f[j] = acc
        f_yaw[j] = m_pinv[j, 5] * wrench[5]
    peak = 0.0
    for i in range(n // 2):
        peak = max(peak, math.hypot(f[2 * i] + f_yaw[2 * i], f[2 * i + 1] + f_yaw[2 * i + 1]))
    d_thr, sc_thr = _axis_direction(m_pinv, 2, fmax)
    d_roll, _ = _axis_direction(m_pinv, 3, fmax)
    d_pitch, _ = _axis_direction(m_pinv, 4, fmax)
    d_yaw, _ = _axis_direction(m_pinv, 5, fmax)
    # the thrust is cut at most to zero, never reversed (PX4's motors stop at their minimum;
    # these rotors could tilt past it): M d_thr = sc_z e_z, so the body-z force after a cut k is
    # F_z + k sc_z, and k <= -F_z / sc_z over both cuts
    cap = max(-wrench[2] / sc_thr, 0.0) if sc_thr > 0.0 else 0.0
    c1, k1 = _desaturate(f, d_thr, fmax, 1.0, True, cap)
    c2, _ = _desaturate(f, d_roll, fmax, 1.0, False, math.inf)
    c3, _ = _desaturate(f, d_pitch, fmax, 1.0, False, math.inf)
    for j in range(f.shape[0]):
        f[j] += f_yaw[j]
    c4, _ = _desaturate(f, d_yaw, fmax, 1.0 + DESAT_YAW_HEADROOM, False, math.inf)
    c5, _ = _desaturate(f, d_thr, fmax, 1.0, True, max(cap - k1, 0.0))
    fc, clipped, _ = clip_allocation_of(f, fmax, cone)
    return fc, c1 or c2 or c3 or c4 or c5 or clipped, peak / fmax


@njit(cache=True)
def desaturate_allocate_into(out, wrench, m_pinv, fmax, cone, m, kf):
    """:func:`desaturate_allocation` with the outputs of :func:`clip_allocate_into` (same layout);
    mode 0 (``min_norm``) when the wrench was produced as asked, ``MODE_DESATURATED`` when part of
    it was given up; demand = the min-norm peak F_i / F_max."""
    for i in range(6):
        if not math.isfinite(wrench[i]):
            return -1, 0.0, 0.0
    f, changed, demand = desaturate_allocation(wrench, m_pinv, fmax, cone)
    write_outputs(out, f, m, fmax, kf)
    return (MODE_DESATURATED if changed else 0), demand, 1.0


def policy_code(name: str) -> int:
    """Index of a policy name in :data:`POLICIES` (ValueError naming the value otherwise)."""
    try:
        return POLICIES.index(name)
    except ValueError:
        raise ValueError(f"allocation = {name!r}: expected one of {', '.join(POLICIES)}") from None


class _KernelPolicyAllocator(Allocator):
    """A policy whose compiled kernel fixes its own priorities, with :class:`Allocator`'s
    interface (``keep`` is accepted and ignored). Subclasses name the policy and its kernel
    (``kernel(out, w, M, W, M_pinv, ..., kf) -> (mode, demand, scale)``)."""

    policy = ""
    kernel = None

    def allocate(self, wrench_frd: np.ndarray, keep: np.ndarray | None = None) -> Allocation:
        w = np.asarray(wrench_frd, dtype=float)
        if w.shape != (6,):
            raise ValueError(f"wrench must be 6 finite numbers, got {w!r}")
        out = np.empty(OUT_N)
        a = self._args
        mode, demand, scale = type(self).kernel(out, w, a[0], a[7], a[6], a[8], self._kf)
        if mode < 0:
            raise ValueError(f"wrench must be 6 finite numbers, got {w!r}")
        return Allocation.from_outputs(out, w, mode, demand, scale)


class ClipAllocator(_KernelPolicyAllocator):
    """The ``clip`` policy (PX4's ``CA_METHOD`` 0: pseudo-inverse, then per-output clipping;
    simple firmware has no saturation priority)."""

    policy = "clip"
    kernel = staticmethod(clip_allocate_into)


class DesaturateAllocator(_KernelPolicyAllocator):
    """The ``desaturate`` policy (PX4's sequential desaturation, ``CA_METHOD`` 1 and what
    ``CA_METHOD`` 2 picks for a multirotor: :func:`desaturate_allocation`)."""

    policy = "desaturate"
    kernel = staticmethod(desaturate_allocate_into)


def allocator_for(cfg: VehicleConfig) -> Allocator:
    """The run-time allocator of the config's policy (``cfg.controller.allocation``)."""
    name = getattr(cfg.controller, "allocation", "prioritized")
    code = policy_code(name)
    if code == POLICY_CLIP:
        return ClipAllocator(cfg)
    if code == POLICY_DESATURATE:
        return DesaturateAllocator(cfg)
    return Allocator(cfg)
