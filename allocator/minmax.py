"""Exact fast solver: the least achievable largest rotor thrust for a wrench (eq. (51)'s inner problem).

For one wrench u it solves

    T*(u) = min_f max_i ||(f_h,i, f_v,i)||_2   s.t.  M f = u,  tilt constraints,

the quantity whose comparison with F_max is the feasibility test of eqs. (16)/(21) (and, divided
by m g, eq. (51)'s chi_1). With the structured null-space basis of :mod:`allocator.model`,
f = f0 + a n_a + b n_b and, for a fixed b, rotor i's squared thrust is the parabola

    g_i(a) = A_i^2 (a - c_i(b))^2 + rho_i(b),   rho_i(b) = f_v,i(b)^2.

* Inner problem (a, b fixed): the minimiser of max_i g_i over an interval is either some c_i,
  a crossing of two parabolas (closed form), or an interval end. Evaluating all candidates
  and keeping the best is exact.
* Outer problem: G(b) = min_a max_i g_i is convex in b (partial minimisation of a jointly
  convex function over a convex set), minimised by golden-section search to ~1e-12 of the
  bracket, which is exact to double precision for practical purposes.
* Tilt constraints: unlimited tilt (range >= 180 deg) -- none; range 90 deg (§V, eq. (58):
  f_v >= 0) -- an interval of b, since f_v depends on b only; range < 90 deg -- the cones
  |f_h| <= tan(range) f_v, an interval of a for each b plus an interval of b.

Everything is compiled with numba and vectorised over wrenches (``prange``); the cvxpy
formulation in :mod:`allocator.feasibility_cvx` is the independent reference it is tested
against (tests/test_feasibility.py).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

_INVPHI = (math.sqrt(5.0) - 1.0) / 2.0


@njit(cache=True)
def _inner(b, P, Q, A, B, C, cone, cc, a2, rho, cand):
    """min over a of max_i g_i(a, b); returns (value, a*, index of the largest rotor).

    ``cc, a2, rho, cand`` are caller-owned scratch arrays (no allocation in the hot loop)."""
    n = P.shape[0]
    alo = -np.inf
    ahi = np.inf
    for i in range(n):
        h0 = P[i] + b * B[i]
        v = Q[i] + b * C[i]
        cc[i] = -h0 / A[i]
        a2[i] = A[i] * A[i]
        rho[i] = v * v
        if math.isfinite(cone):
            # |h0 + a A_i| <= cone * v
            e1 = (-cone * v - h0) / A[i]
            e2 = (cone * v - h0) / A[i]
            lo = min(e1, e2)
            hi = max(e1, e2)
            if lo > alo:
                alo = lo
            if hi < ahi:
                ahi = hi
    if alo > ahi:  # only by rounding inside the feasible b-interval
        mid = 0.5 * (alo + ahi)
        alo = mid
        ahi = mid
    best = np.inf
    best_a = 0.0
    # candidate list: centres, pairwise crossings (up to 2 each), interval ends; cand[o + m]
    # holds candidate m's "owner" rotor (whose parabola it lies on; -1 for interval ends)
    o = cand.shape[0] // 2
    k = 0
    for i in range(n):
        cand[k] = cc[i]
        cand[o + k] = i
        k += 1
    for i in range(n):
        for j in range(i + 1, n):
            da = a2[i] - a2[j]
            lin = -2.0 * (a2[i] * cc[i] - a2[j] * cc[j])
            const = a2[i] * cc[i] * cc[i] - a2[j] * cc[j] * cc[j] + rho[i] - rho[j]
            if abs(da) <= 1e-12 * (a2[i] + a2[j]):
                if lin != 0.0:
                    cand[k] = -const / lin
                    cand[o + k] = i
                    k += 1
            else:
                disc = lin * lin - 4.0 * da * const
                if disc >= 0.0:
                    sq = math.sqrt(disc)
                    cand[k] = (-lin + sq) / (2.0 * da)
                    cand[o + k] = i
                    k += 1
                    cand[k] = (-lin - sq) / (2.0 * da)
                    cand[o + k] = i
                    k += 1
    if math.isfinite(alo):
        cand[k] = alo
        cand[o + k] = -1
        k += 1
    if math.isfinite(ahi):
        cand[k] = ahi
        cand[o + k] = -1
        k += 1
    best_i = 0
    for m in range(k):
        a = min(max(cand[m], alo), ahi)
        own = int(cand[o + m])
        if own >= 0 and best < np.inf:
            # max_i g_i(a) >= g_own(a): if that is already no better than the best, this
            # candidate cannot win (exactly: the test below would fail) -- skip it
            d = a - cc[own]
            if a2[own] * d * d + rho[own] >= best:
                continue
        worst = -1.0
        wi = 0
        for i in range(n):
            d = a - cc[i]
            g = a2[i] * d * d + rho[i]
            if g > worst:
                worst = g
                wi = i
                if worst >= best:  # this candidate cannot win (exactly: the test below fails)
                    break
        if worst < best:
            best = worst
            best_a = a
            best_i = wi
    return best, best_a, best_i


@njit(cache=True)
def _b_interval(P, Q, A, B, C, cone):
    """Feasible interval of b (and whether it is non-empty)."""
    n = P.shape[0]
    lo = -np.inf
    hi = np.inf
    if math.isnan(cone):
        # unlimited tilt: bracket from the value at the min-norm point (a = b = 0)
        f0 = 0.0
        for i in range(n):
            g = P[i] * P[i] + Q[i] * Q[i]
            if g > f0:
                f0 = g
        r = math.sqrt(f0) * (1.0 + 1e-9) + 1e-12
        for i in range(n):
            if C[i] != 0.0:
                e1 = (-Q[i] - r) / C[i]
                e2 = (-Q[i] + r) / C[i]
                lo = max(lo, min(e1, e2))
                hi = min(hi, max(e1, e2))
        return lo, hi, True
    # f_v,i = Q_i + b C_i >= 0
    for i in range(n):
        if C[i] > 0.0:
            lo = max(lo, -Q[i] / C[i])
        elif C[i] < 0.0:
            hi = min(hi, -Q[i] / C[i])
        elif Q[i] < 0.0:
            return lo, hi, False
    if math.isfinite(cone):
        # lo_i(b) <= hi_j(b) for all pairs: a-intervals of all rotors intersect
        l0 = np.empty(n)
        l1 = np.empty(n)
        h0 = np.empty(n)
        h1 = np.empty(n)
        for i in range(n):
            # endpoints (-cone*v - h)/A and (cone*v - h)/A, v = Q + bC, h = P + bB
            e10 = (-cone * Q[i] - P[i]) / A[i]
            e11 = (-cone * C[i] - B[i]) / A[i]
            e20 = (cone * Q[i] - P[i]) / A[i]
            e21 = (cone * C[i] - B[i]) / A[i]
            if A[i] > 0.0:
                l0[i], l1[i], h0[i], h1[i] = e10, e11, e20, e21
            else:
                l0[i], l1[i], h0[i], h1[i] = e20, e21, e10, e11
        for i in range(n):
            for j in range(n):
                coef = l1[i] - h1[j]
                rhs = h0[j] - l0[i]
                if coef > 0.0:
                    hi = min(hi, rhs / coef)
                elif coef < 0.0:
                    lo = max(lo, rhs / coef)
                elif rhs < 0.0:
                    return lo, hi, False
    tol = 1e-12 * (1.0 + abs(lo) + abs(hi))
    if lo > hi + tol:
        return lo, hi, False
    if lo > hi:
        lo = hi
    return lo, hi, True


@njit(cache=True)
def solve_one(P, Q, A, B, C, cone):
    """(T*, a*, b*, binding rotor) for one wrench; T* = inf when the tilt constraints cannot be met."""
    lo, hi, ok = _b_interval(P, Q, A, B, C, cone)
    if not ok:
        return np.inf, 0.0, 0.0, -1
    n = P.shape[0]
    cc = np.empty(n)
    a2 = np.empty(n)
    rho = np.empty(n)
    cand = np.empty(2 * (n + n * (n - 1) + 2))  # candidates, then their owner rotors
    x1 = hi - _INVPHI * (hi - lo)
    x2 = lo + _INVPHI * (hi - lo)
    f1, _, _ = _inner(x1, P, Q, A, B, C, cone, cc, a2, rho, cand)
    f2, _, _ = _inner(x2, P, Q, A, B, C, cone, cc, a2, rho, cand)
    for _ in range(200):
        if hi - lo <= 1e-11 * (1.0 + abs(lo) + abs(hi)):
            break
        if f1 <= f2:
            hi = x2
            x2 = x1
            f2 = f1
            x1 = hi - _INVPHI * (hi - lo)
            f1, _, _ = _inner(x1, P, Q, A, B, C, cone, cc, a2, rho, cand)
        else:
            lo = x1
            x1 = x2
            f1 = f2
            x2 = lo + _INVPHI * (hi - lo)
            f2, _, _ = _inner(x2, P, Q, A, B, C, cone, cc, a2, rho, cand)
    bstar = x1 if f1 <= f2 else x2
    g, astar, bind = _inner(bstar, P, Q, A, B, C, cone, cc, a2, rho, cand)
    # the bracket ends can be better when the optimum sits on a constraint boundary
    for bb in (lo, hi):
        gg, aa, ii = _inner(bb, P, Q, A, B, C, cone, cc, a2, rho, cand)
        if gg < g:
            g, astar, bstar, bind = gg, aa, bb, ii
    return math.sqrt(g), astar, bstar, bind


@njit(cache=True, parallel=True)
def solve_batch(P, Q, A, B, C, cone):
    """Vectorised :func:`solve_one` over K wrenches: P, Q are (K, 4)."""
    k = P.shape[0]
    t = np.empty(k)
    a = np.empty(k)
    b = np.empty(k)
    bind = np.empty(k, dtype=np.int64)
    for m in prange(k):
        t[m], a[m], b[m], bind[m] = solve_one(P[m], Q[m], A, B, C, cone)
    return t, a, b, bind


@njit(cache=True)
def _line_min(x0, f0, x1, f1, a, b):
    """Minimum over [a, b] of the line through (x0, f0), (x1, f1) (a lower bound of a convex
    function outside [x0, x1])."""
    if x1 == x0:
        return min(f0, f1)
    s = (f1 - f0) / (x1 - x0)
    return min(f0 + s * (a - x0), f0 + s * (b - x0))


@njit(cache=True)
def _two_line_min(xa, fa, xb, fb, xc, fc, xd, fd, lo, hi):
    """min over [lo, hi] of max(line(a, b) extended right, line(c, d) extended left)."""
    s1 = (fb - fa) / (xb - xa) if xb != xa else 0.0
    s2 = (fd - fc) / (xd - xc) if xd != xc else 0.0
    best = min(max(fa + s1 * (lo - xa), fc + s2 * (lo - xc)), max(fa + s1 * (hi - xa), fc + s2 * (hi - xc)))
    if s1 != s2:
        x = (fc - s2 * xc - fa + s1 * xa) / (s1 - s2)
        if lo < x < hi:
            best = min(best, fa + s1 * (x - xa))
    return best


@njit(cache=True)
def _convex_lower_bound(lo, flo, x1, f1, x2, f2, hi, fhi):
    """A rigorous lower bound of a convex function on [lo, hi] from four samples."""
    b1 = _line_min(x1, f1, x2, f2, lo, x1)
    b2 = _two_line_min(lo, flo, x1, f1, x2, f2, hi, fhi, x1, x2)
    b3 = _line_min(x1, f1, x2, f2, x2, hi)
    return min(b1, b2, b3)


@njit(cache=True)
def _golden_max(P, Q, A, B, C, cone, coarse_iters, seed=-1):
    """max over K wrenches of T*(u_k) for one attitude, pruning wrenches that cannot be the max.

    All K wrenches are bracketed for ``coarse_iters`` golden steps; convexity of G(b) gives a
    lower and an upper bound of each T*^2. Wrenches whose upper bound is below the largest
    lower bound cannot attain the maximum and are dropped; the rest are solved exactly.

    ``seed`` >= 0: wrench ``seed`` (a likely hardest one, e.g. the previous attitude's) is solved
    exactly first, and its T*^2 (less 1e-9 of it, far above the solver's rounding) is a floor
    from the start: a wrench is dropped as soon as one of its samples of G lies below it (G's
    minimum is no larger than any sample), mostly after its first four samples. That only drops
    wrenches that cannot be the hardest, so T_max is the same number as without a seed.
    Returns (T_max, index of the hardest wrench, a*, b*, binding rotor)."""
    k = P.shape[0]
    n = P.shape[1]
    cc = np.empty(n)
    a2 = np.empty(n)
    rho = np.empty(n)
    cand = np.empty(2 * (n + n * (n - 1) + 2))  # candidates, then their owner rotors
    lb = np.empty(k)
    ub = np.empty(k)
    floor0 = -np.inf
    best_t = -1.0
    best_m = 0
    best_a = 0.0
    best_b = 0.0
    best_i = 0
    if seed >= 0:
        t, a, b, i = solve_one(P[seed], Q[seed], A, B, C, cone)
        if t == np.inf:
            return np.inf, seed, 0.0, 0.0, -1
        best_t, best_m, best_a, best_b, best_i = t, seed, a, b, i
        floor0 = t * t * (1.0 - 1e-9)
    for m in range(k):
        if m == seed:
            ub[m] = -np.inf  # solved already
            lb[m] = -np.inf
            continue
        lo, hi, ok = _b_interval(P[m], Q[m], A, B, C, cone)
        if not ok:
            return np.inf, m, 0.0, 0.0, -1
        flo, _, _ = _inner(lo, P[m], Q[m], A, B, C, cone, cc, a2, rho, cand)
        fhi, _, _ = _inner(hi, P[m], Q[m], A, B, C, cone, cc, a2, rho, cand)
        x1 = hi - _INVPHI * (hi - lo)
        x2 = lo + _INVPHI * (hi - lo)
        f1, _, _ = _inner(x1, P[m], Q[m], A, B, C, cone, cc, a2, rho, cand)
        f2, _, _ = _inner(x2, P[m], Q[m], A, B, C, cone, cc, a2, rho, cand)
        u = min(min(flo, fhi), min(f1, f2))
        if u < floor0:  # seeded: cannot be the hardest
            ub[m] = u
            lb[m] = -np.inf
            continue
        for _ in range(coarse_iters):
            if f1 <= f2:
                hi, fhi = x2, f2
                x2, f2 = x1, f1
                x1 = hi - _INVPHI * (hi - lo)
                f1, _, _ = _inner(x1, P[m], Q[m], A, B, C, cone, cc, a2, rho, cand)
                if f1 < floor0:
                    break
            else:
                lo, flo = x1, f1
                x1, f1 = x2, f2
                x2 = lo + _INVPHI * (hi - lo)
                f2, _, _ = _inner(x2, P[m], Q[m], A, B, C, cone, cc, a2, rho, cand)
                if f2 < floor0:
                    break
        ub[m] = min(min(flo, fhi), min(f1, f2))
        lb[m] = _convex_lower_bound(lo, flo, x1, f1, x2, f2, hi, fhi) if ub[m] >= floor0 else -np.inf
    floor = max(lb.max(), floor0)
    for m in range(k):
        if m == seed or ub[m] < floor:
            continue
        t, a, b, i = solve_one(P[m], Q[m], A, B, C, cone)
        if t > best_t:
            best_t, best_m, best_a, best_b, best_i = t, m, a, b, i
    return best_t, best_m, best_a, best_b, best_i


@njit(cache=True, parallel=True)
def solve_max_batch(P, Q, A, B, C, cone, coarse_iters=10):
    """Vectorised :func:`_golden_max` over S attitudes: P, Q are (S, K, 4)."""
    s = P.shape[0]
    t = np.empty(s)
    km = np.empty(s, dtype=np.int64)
    a = np.empty(s)
    b = np.empty(s)
    bind = np.empty(s, dtype=np.int64)
    for m in prange(s):
        t[m], km[m], a[m], b[m], bind[m] = _golden_max(P[m], Q[m], A, B, C, cone, coarse_iters)
    return t, km, a, b, bind


@njit(cache=True, nogil=True)
def _max_serial(P, Q, A, B, C, cone, coarse_iters, seeded):
    """:func:`_golden_max` per attitude on the calling thread (no GIL); ``seeded``: each
    attitude seeded with the previous one's hardest wrench."""
    s = P.shape[0]
    t = np.empty(s)
    km = np.empty(s, dtype=np.int64)
    a = np.empty(s)
    b = np.empty(s)
    bind = np.empty(s, dtype=np.int64)
    seed = -1
    for m in range(s):
        t[m], km[m], a[m], b[m], bind[m] = _golden_max(P[m], Q[m], A, B, C, cone, coarse_iters, seed)
        if seeded:
            seed = km[m] if t[m] < np.inf else -1
    return t, km, a, b, bind


@njit(cache=True, nogil=True)
def solve_max_batch_serial(P, Q, A, B, C, cone, coarse_iters=10):
    """:func:`solve_max_batch` on the calling thread only and without the GIL (for a worker
    thread next to a running flight): the same :func:`_golden_max` per attitude, so the same
    values."""
    return _max_serial(P, Q, A, B, C, cone, coarse_iters, False)


@njit(cache=True, nogil=True)
def solve_max_seq_serial(P, Q, A, B, C, cone, coarse_iters=10):
    """:func:`solve_max_batch_serial` for a *sequence* of nearby attitudes (a flight's samples):
    each attitude is seeded with the previous one's hardest wrench (:func:`_golden_max`'s
    ``seed``), which prunes most wrenches after four samples each. The same T_max values."""
    return _max_serial(P, Q, A, B, C, cone, coarse_iters, True)


@njit(cache=True)
def _pq(wrench, m_pinv):
    f0 = m_pinv @ wrench
    return f0, f0[0::2].copy(), f0[1::2].copy()


@njit(cache=True)
def _f_ok(f, fmax, cone):
    """Does f meet the thrust limit and the tilt limits (with a 1e-9 relative slack)?"""
    tol = 1e-9 * fmax
    for i in range(f.shape[0] // 2):
        fh = f[2 * i]
        fv = f[2 * i + 1]
        if math.sqrt(fh * fh + fv * fv) > fmax + tol:
            return False
        if not math.isnan(cone):
            if fv < -tol:
                return False
            if math.isfinite(cone) and abs(fh) > cone * fv + tol:
                return False
    return True


@njit(cache=True)
def _t_of(wrench, m_pinv, A, B, C, cone):
    _, P, Q = _pq(wrench, m_pinv)
    t, _, _, _ = solve_one(P, Q, A, B, C, cone)
    return t


#: relative margin (on T*^2) by which the convexity lower bound must exceed F_max^2 before
#: :func:`solve_le` answers "infeasible" early (rounding in G is ~1e-15 relative)
_LB_MARGIN = 1e-9


@njit(cache=True)
def solve_le(P, Q, A, B, C, cone, fmax):
    """``solve_one(P, Q, A, B, C, cone)[0] <= fmax``, decided with fewer golden steps.

    The golden-section iterates of :func:`solve_one` are followed exactly; it stops as soon as
    the answer is known:

    * some iterate has sqrt(G) <= fmax: solve_one's final value is <= every iterate's (the
      retained point's value never increases and the final ends can only lower it), so its
      answer is "feasible" too -- exactly, no tolerance;
    * the convexity lower bound of G on the bracket (:func:`_convex_lower_bound`, from the
      bracket ends and the two interior points) exceeds fmax^2 by the relative margin
      ``_LB_MARGIN``: "infeasible" (differs from solve_one only if G were non-convex by more
      than that margin through rounding, ~1e6 times its size).

    Otherwise it finishes as solve_one does and compares its result."""
    n = P.shape[0]
    cc = np.empty(n)
    a2 = np.empty(n)
    rho = np.empty(n)
    cand = np.empty(2 * (n + n * (n - 1) + 2))  # candidates, then their owner rotors
    return _solve_le_s(P, Q, A, B, C, cone, fmax, cc, a2, rho, cand)


@njit(cache=True)
def _solve_le_s(P, Q, A, B, C, cone, fmax, cc, a2, rho, cand):
    """:func:`solve_le` with caller-owned scratch arrays (those of :func:`_inner`)."""
    lo, hi, ok = _b_interval(P, Q, A, B, C, cone)
    if not ok:
        return False
    lim = fmax * (1.0 + _LB_MARGIN)
    lim2 = lim * lim
    x1 = hi - _INVPHI * (hi - lo)
    x2 = lo + _INVPHI * (hi - lo)
    f1, _, _ = _inner(x1, P, Q, A, B, C, cone, cc, a2, rho, cand)
    if math.sqrt(f1) <= fmax:
        return True
    f2, _, _ = _inner(x2, P, Q, A, B, C, cone, cc, a2, rho, cand)
    if math.sqrt(f2) <= fmax:
        return True
    bounded = math.isfinite(lo) and math.isfinite(hi)
    flo = fhi = 0.0
    if bounded:
        flo, _, _ = _inner(lo, P, Q, A, B, C, cone, cc, a2, rho, cand)
        fhi, _, _ = _inner(hi, P, Q, A, B, C, cone, cc, a2, rho, cand)
    for _ in range(200):
        if hi - lo <= 1e-11 * (1.0 + abs(lo) + abs(hi)):
            break
        if bounded and _convex_lower_bound(lo, flo, x1, f1, x2, f2, hi, fhi) > lim2:
            return False
        if f1 <= f2:
            hi, fhi = x2, f2
            x2 = x1
            f2 = f1
            x1 = hi - _INVPHI * (hi - lo)
            f1, _, _ = _inner(x1, P, Q, A, B, C, cone, cc, a2, rho, cand)
            if math.sqrt(f1) <= fmax:
                return True
        else:
            lo, flo = x1, f1
            x1 = x2
            f1 = f2
            x2 = lo + _INVPHI * (hi - lo)
            f2, _, _ = _inner(x2, P, Q, A, B, C, cone, cc, a2, rho, cand)
            if math.sqrt(f2) <= fmax:
                return True
    bstar = x1 if f1 <= f2 else x2
    g, _, _ = _inner(bstar, P, Q, A, B, C, cone, cc, a2, rho, cand)
    for bb in (lo, hi):
        gg, _, _ = _inner(bb, P, Q, A, B, C, cone, cc, a2, rho, cand)
        if gg < g:
            g = gg
    return math.sqrt(g) <= fmax


@njit(cache=True)
def _t_le(wrench, m_pinv, A, B, C, cone, fmax):
    """``_t_of(wrench, ...) <= fmax`` (see :func:`solve_le`)."""
    _, P, Q = _pq(wrench, m_pinv)
    return solve_le(P, Q, A, B, C, cone, fmax)


@njit(cache=True)
def _t_le_s(wrench, m_pinv, A, B, C, cone, fmax, f0, P, Q, cc, a2, rho, cand):
    """:func:`_t_le` on caller-owned scratch (``f0`` (8,), ``P``, ``Q`` (4,), :func:`_inner`'s):
    the same BLAS product M^+ w (``np.dot`` into ``f0``), the same search."""
    np.dot(m_pinv, wrench, f0)
    for i in range(P.shape[0]):
        P[i] = f0[2 * i]
        Q[i] = f0[2 * i + 1]
    return _solve_le_s(P, Q, A, B, C, cone, fmax, cc, a2, rho, cand)


@njit(cache=True)
def _largest_scale(base, target, m_pinv, A, B, C, cone, fmax):
    """Largest s in [0, 1] with base + s (target - base) feasible (base assumed feasible).
    T* is convex along the segment, so its sub-level set is an interval: bisection is exact.
    (The 40 feasibility tests share one set of scratch arrays.)"""
    nw = base.shape[0]
    nf = m_pinv.shape[0]
    n = nf // 2
    w = np.empty(nw)
    f0 = np.empty(nf)
    P = np.empty(n)
    Q = np.empty(n)
    cc = np.empty(n)
    a2 = np.empty(n)
    rho = np.empty(n)
    cand = np.empty(2 * (n + n * (n - 1) + 2))
    lo, hi = 0.0, 1.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        for i in range(nw):  # base + mid * (target - base), element by element
            w[i] = base[i] + mid * (target[i] - base[i])
        if _t_le_s(w, m_pinv, A, B, C, cone, fmax, f0, P, Q, cc, a2, rho, cand):
            lo = mid
        else:
            hi = mid
    return lo


@njit(cache=True)
def _saturate(wrench, keep, m_pinv, A, B, C, cone, fmax):
    """The feasible wrench of the saturation priority chain and its scale s (see runtime)."""
    if _t_le(keep, m_pinv, A, B, C, cone, fmax):
        s = _largest_scale(keep, wrench, m_pinv, A, B, C, cone, fmax)
        return keep + s * (wrench - keep), s
    zero = np.zeros(6)
    force_only = wrench.copy()
    force_only[3:] = 0.0
    for target in (keep, wrench, force_only):
        s = _largest_scale(zero, target, m_pinv, A, B, C, cone, fmax)
        if s > 1e-6:  # (tiny s pass only through the feasibility tolerance)
            return s * target, 0.0
    return zero, -1.0  # signal: no scaled wrench is feasible, use least squares


@njit(cache=True)
def _project_rotor(fh, fv, fmax, cone):
    """Euclidean projection of one rotor's (f_h, f_v) onto its feasible set: the disc of radius
    F_max, intersected with f_v >= 0 (cone = inf) or with the sector |f_h| <= cone f_v."""
    if not math.isnan(cone):
        if math.isinf(cone):
            if fv < 0.0:
                return min(max(fh, -fmax), fmax), 0.0
        else:
            if abs(fh) > cone * fv:  # outside the sector: project on the nearer edge ray
                nrm = math.sqrt(1.0 + cone * cone)
                eh = (cone / nrm) if fh >= 0.0 else (-cone / nrm)
                ev = 1.0 / nrm
                t = max(0.0, fh * eh + fv * ev)
                t = min(t, fmax)
                return t * eh, t * ev
    r = math.sqrt(fh * fh + fv * fv)
    if r > fmax:
        return fh * fmax / r, fv * fmax / r
    return fh, fv


@njit(cache=True)
def least_squares_allocation(wrench, weights, m, lipschitz, fmax, cone, f_init, iters):
    """argmin_f ||diag(weights) (M f - wrench)||^2 over the per-rotor feasible sets, by
    accelerated projected gradient (FISTA) with a fixed iteration count from ``f_init``.
    The last-resort allocation when no scaled version of the wrench is feasible."""
    w2 = weights * weights
    x = f_init.copy()
    for i in range(4):
        x[2 * i], x[2 * i + 1] = _project_rotor(x[2 * i], x[2 * i + 1], fmax, cone)
    y = x.copy()
    tk = 1.0
    step = 1.0 / lipschitz
    for _ in range(iters):
        r = (m @ y - wrench) * w2
        g = m.T @ r
        xn = y - step * g
        for i in range(4):
            xn[2 * i], xn[2 * i + 1] = _project_rotor(xn[2 * i], xn[2 * i + 1], fmax, cone)
        tn = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * tk * tk))
        y = xn + ((tk - 1.0) / tn) * (xn - x)
        x = xn
        tk = tn
    return x


@njit(cache=True)
def allocate_kernel(wrench, keep, m_pinv, n_a, n_b, A, B, C, cone, fmax, m, weights, lipschitz):
    """Run-time allocation of one wrench (see :mod:`allocator.runtime`).

    Returns (f, mode, demand, scale): mode 0 = minimum-norm solution, 1 = redistributed in the
    null space (min-max thrust direction) to meet the limits, 2 = saturated (the wrench was
    reduced towards ``keep`` by ``scale``), 3 = saturated and no scaled wrench is feasible
    (weighted least squares); demand = T*(wrench) / F_max."""
    f0 = m_pinv @ wrench
    if _f_ok(f0, fmax, cone):
        # demand only matters when saturated; report the min-norm peak ratio here
        peak = 0.0
        for i in range(4):
            peak = max(peak, math.hypot(f0[2 * i], f0[2 * i + 1]))
        return f0, 0, peak / fmax, 1.0
    P = f0[0::2].copy()
    Q = f0[1::2].copy()
    t, a, b, _ = solve_one(P, Q, A, B, C, cone)
    demand = t / fmax
    scale = 1.0
    mode = 1
    w = wrench.copy()
    if t > fmax:
        mode = 2
        w, scale = _saturate(wrench, keep, m_pinv, A, B, C, cone, fmax)
        if scale < 0.0:
            f = least_squares_allocation(wrench, weights, m, lipschitz, fmax, cone, f0, 300)
            return f, 3, demand, 0.0
        f0, P, Q = _pq(w, m_pinv)
        if _f_ok(f0, fmax, cone):
            return f0, mode, demand, scale
        t, a, b, _ = solve_one(P, Q, A, B, C, cone)
    fmm = f0 + a * n_a + b * n_b
    # move from the min-norm solution towards the min-max one only as far as needed
    lo, hi = 0.0, 1.0
    fc = np.empty(f0.shape[0])  # f0 + mid (fmm - f0), element by element, in one buffer
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        for i in range(fc.shape[0]):
            fc[i] = f0[i] + mid * (fmm[i] - f0[i])
        if _f_ok(fc, fmax, cone):
            hi = mid
        else:
            lo = mid
    return f0 + hi * (fmm - f0), mode, demand, scale


#: layout of the output vector of :func:`allocate_into` (per-rotor arrays are (4,))
OUT_F, OUT_THRUST, OUT_TILT, OUT_SPEED, OUT_ACHIEVED, OUT_RATIO = 0, 8, 12, 16, 20, 26
OUT_N = 30


@njit(cache=True)
def write_outputs(out, f, m, fmax, kf):
    """Fill ``out`` (``OUT_N`` long) from the rotor forces ``f`` (8,) of eq. (8): f, thrust F_i (N),
    tilt alpha_i = atan2(f_h, f_v) (rad; eq. (15) corrected), rotor speed sqrt(F_i / k_f) (rad/s),
    achieved wrench M f (FRD, N and N m) and F_i / F_max. Shared by every allocation policy."""
    for j in range(8):
        out[OUT_F + j] = f[j]
    for i in range(4):
        fh = f[2 * i]
        fv = f[2 * i + 1]
        t = math.hypot(fh, fv)
        out[OUT_THRUST + i] = t
        out[OUT_TILT + i] = math.atan2(fh, fv)
        out[OUT_SPEED + i] = math.sqrt(t / kf)
        out[OUT_RATIO + i] = t / fmax
    for r in range(6):
        acc = 0.0
        for j in range(8):
            acc += m[r, j] * f[j]
        out[OUT_ACHIEVED + r] = acc


@njit(cache=True)
def allocate_into(out, wrench, keep, has_keep, m_pinv, n_a, n_b, A, B, C, cone, fmax, m, weights, lipschitz, kf):
    """:func:`allocate_kernel` plus the per-rotor post-processing of
    :meth:`allocator.runtime.Allocator.allocate`, in one compiled call.

    Writes into ``out`` (``OUT_N``,): f (8), thrust F_i = hypot(f_h, f_v), tilt
    atan2(f_h, f_v), speed sqrt(F_i / k_f), achieved wrench M f (6), thrust ratio F_i / F_max.
    ``keep`` is used only when ``has_keep``; otherwise the default [0, 0, 0, M_B] is kept.
    Returns (mode, demand, scale); mode -1 means the wrench was not 6 finite numbers (nothing
    else is computed)."""
    for i in range(6):
        if not math.isfinite(wrench[i]):
            return -1, 0.0, 0.0
    if has_keep:
        kp = keep
    else:
        kp = np.empty(6)
        for i in range(6):
            kp[i] = wrench[i] if i >= 3 else 0.0
    f, mode, demand, scale = allocate_kernel(wrench, kp, m_pinv, n_a, n_b, A, B, C, cone, fmax, m, weights, lipschitz)
    write_outputs(out, f, m, fmax, kf)
    return mode, demand, scale
