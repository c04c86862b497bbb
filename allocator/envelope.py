"""The feasible attitude set S of §III-A: Algorithm 1's 1-degree grid, its boundary, the largest
independent roll/pitch square (Fig. 1's red region) and the exact diagonal limit (eq. (50)).

Everything here is built on :func:`allocator.feasibility.required_chi` -- ``chi(phi, theta)``, the
least per-rotor thrust-to-weight an attitude needs for every wrench of its vertex set. An attitude
is in S iff ``chi <= F_max/(m g)``; ``margin = F_max/(m g) - chi`` is the *exact* margin (not a
yes/no from a solver status), which is what makes bisection to 1e-7 degrees meaningful.

Symmetry. With the paper's vertex set (eq. (22): r1..r4 = (+-phi, +-theta)) the 32 (or 64, §V)
wrenches of (phi, theta) and of (+-phi, +-theta) are the *same set* in another order, so chi is
exactly even in phi and in theta (Lemma 1). The grid is then computed on the [0, 90]^2 quadrant
(91 x 91 attitudes) and mirrored -- not an approximation. The ``"tight"`` set (eq. (17)'s corners
at the attitude itself) has no such identity (the rotor drag torque breaks the mirror symmetry),
so it is computed on the full 181 x 181 grid.

Algorithm 1 as printed records, for each phi, only the *first* violation met while sweeping theta
upwards and then ``break``s; since theta = -90 deg is always infeasible (no spare body-x force,
§III-A), the literal pseudo-code would record (phi - q, -90) for every phi and nothing else. The
text describes the intent: "the last feasible point just before the violation (theta - q or
phi - q) is recorded". tiltsil implements that intent: a boundary point is a feasible grid point
whose next grid neighbour in theta (either side) or in phi (either side) is infeasible. The literal
reading is available as :func:`algorithm1_literal` for comparison.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from tiltsil.config import VehicleConfig
from tiltsil.errors import TiltsilError

from .feasibility import METHODS, max_thrust_over_wrenches, model_for, required_chi
from .wrench_set import VERTEX_SETS, attitude_wrenches

#: Tolerance of the bisections on angles, degrees (the brief asks for 1e-6 or better).
ANGLE_TOL_DEG = 1e-7

#: Golden-section steps of allocator.minmax's pruning pre-pass used for grids (default there: 10).
GRID_COARSE_ITERS = 4

Progress = Callable[[int, int], None]  # progress(done, total)


def _check_opts(vertices: str, method: str) -> None:
    if vertices not in VERTEX_SETS:
        raise TiltsilError(f"--vertices {vertices!r}: expected one of {', '.join(VERTEX_SETS)}")
    if method not in METHODS:
        raise TiltsilError(f"--method {method!r}: expected one of {', '.join(METHODS)}")


@dataclass(frozen=True)
class EnvelopeGrid:
    """chi on the Algorithm-1 grid. ``chi[i, j]`` is at (phi = angles_deg[i], theta = angles_deg[j])."""

    angles_deg: np.ndarray  # (n,) -90 .. 90
    chi: np.ndarray  # (n, n); inf where the tilt limits alone make the attitude impossible
    limit: float  # F_max / (m g)
    eps: float
    gamma: float
    vertices: str
    method: str
    elapsed_s: float = 0.0
    evaluated: int = 0  # attitudes actually solved (a quarter with the paper set's symmetry)

    @property
    def step_deg(self) -> float:
        return float(self.angles_deg[1] - self.angles_deg[0])

    @property
    def feasible(self) -> np.ndarray:
        return self.chi <= self.limit

    @property
    def margin(self) -> np.ndarray:
        return self.limit - self.chi

    @property
    def feasible_fraction(self) -> float:
        return float(self.feasible.mean())

    def index(self, deg: float) -> int:
        i = int(round((deg - self.angles_deg[0]) / self.step_deg))
        if not (0 <= i < len(self.angles_deg)) or abs(self.angles_deg[i] - deg) > 1e-9:
            raise ValueError(f"{deg} deg is not a grid angle")
        return i


def compute_grid(
    cfg: VehicleConfig,
    *,
    step_deg: float = 1.0,
    vertices: str = "paper",
    method: str = "fast",
    eps: float | None = None,
    gamma: float | None = None,
    progress: Progress | None = None,
    chunk: int | None = None,
) -> EnvelopeGrid:
    """Algorithm 1's grid over [-90, 90]^2 with exact margins (see the module note on symmetry)."""
    import time

    _check_opts(vertices, method)
    n_half = int(round(90.0 / step_deg))
    if n_half < 1 or abs(n_half * step_deg - 90.0) > 1e-9:
        raise TiltsilError(f"grid step {step_deg!r} deg must divide 90")
    eps = cfg.envelope.force_margin_n if eps is None else float(eps)
    gamma = cfg.envelope.moment_margin_nm if gamma is None else float(gamma)
    angles = np.linspace(-90.0, 90.0, 2 * n_half + 1)
    symmetric = vertices == "paper"
    rows = angles[n_half:] if symmetric else angles
    cols = rows
    chunk = chunk or (len(rows) if method == "fast" else 1)
    if method == "fast":
        # warm up on one attitude first: loading (or, on a cold cache, compiling) the kernels is
        # never counted in grid_seconds
        P0 = np.zeros((1, 1))
        max_thrust_over_wrenches(model_for(cfg), attitude_wrenches(cfg, P0, P0, eps, gamma, vertices),
                                 GRID_COARSE_ITERS)
    t0 = time.perf_counter()
    block = np.empty((len(rows), len(cols)))
    for r0 in range(0, len(rows), chunk):
        r1 = min(r0 + chunk, len(rows))
        P, T = np.meshgrid(np.radians(rows[r0:r1]), np.radians(cols), indexing="ij")
        if method == "fast":
            # same exact solver as required_chi, with a shorter pruning pre-pass (results are
            # bit-identical -- the pruning is rigorous for any pre-pass length -- and ~15 % cheaper)
            u = attitude_wrenches(cfg, P, T, eps, gamma, vertices)
            block[r0:r1] = max_thrust_over_wrenches(model_for(cfg), u, GRID_COARSE_ITERS) / cfg.weight_n
        else:
            block[r0:r1] = required_chi(cfg, P, T, eps=eps, gamma=gamma, vertices=vertices, method=method)
        if progress:
            progress(r1, len(rows))
    elapsed = time.perf_counter() - t0
    if symmetric:
        full = np.empty((len(angles), len(angles)))
        q = block  # phi >= 0, theta >= 0
        full[n_half:, n_half:] = q
        full[: n_half + 1, n_half:] = q[::-1, :]
        full[n_half:, : n_half + 1] = q[:, ::-1]
        full[: n_half + 1, : n_half + 1] = q[::-1, ::-1]
    else:
        full = block
    full.setflags(write=False)
    return EnvelopeGrid(
        angles_deg=angles, chi=full, limit=cfg.rotor.max_thrust_to_weight, eps=eps, gamma=gamma,
        vertices=vertices, method=method, elapsed_s=elapsed, evaluated=block.size,
    )


def boundary_points(grid: EnvelopeGrid) -> np.ndarray:
    """Algorithm 1's boundary (intended reading, see module note): (k, 2) [phi_deg, theta_deg] of the
    feasible grid points with an infeasible neighbour one step away in theta or in phi."""
    ok = grid.feasible
    bad = ~ok
    nb = np.zeros_like(ok)
    nb[:, 1:] |= bad[:, :-1]  # theta - q infeasible
    nb[:, :-1] |= bad[:, 1:]  # theta + q infeasible
    nb[1:, :] |= bad[:-1, :]  # phi - q infeasible
    nb[:-1, :] |= bad[1:, :]  # phi + q infeasible
    i, j = np.nonzero(ok & nb)
    return np.column_stack([grid.angles_deg[i], grid.angles_deg[j]])


def algorithm1_literal(grid: EnvelopeGrid) -> np.ndarray:
    """Algorithm 1 exactly as printed (first violation per phi row, then ``break``), for comparison."""
    a = grid.angles_deg
    q = grid.step_deg
    out = []
    for i, v in enumerate(a):
        for j, w in enumerate(a):
            if not grid.feasible[i, j]:
                if w > a[0]:
                    out.append((v, w - q))
                elif v > a[0]:
                    out.append((v - q, w))
                break
    return np.array(out, dtype=float).reshape(-1, 2)


def largest_square_deg(grid: EnvelopeGrid) -> float:
    """Largest grid half-width s such that every grid attitude with |phi|, |theta| <= s is feasible
    (Fig. 1's red square at the grid's resolution); -1 if even hover is infeasible."""
    a = grid.angles_deg
    ok = grid.feasible
    c = len(a) // 2
    best = -1.0
    for k in range(c + 1):
        if ok[c - k : c + k + 1, c - k : c + k + 1].all():
            best = float(a[c + k])
        else:
            break
    return best


def _bisect_feasible(test: Callable[[float], bool], lo: float, hi: float, tol: float) -> float:
    """Largest x in [lo, hi] with test(x) True, assuming test(lo) and not test(hi) (monotone)."""
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if test(mid):
            lo = mid
        else:
            hi = mid
    return lo


def ray_limit_deg(
    cfg: VehicleConfig,
    direction: tuple[float, float],
    *,
    vertices: str = "paper",
    method: str = "fast",
    eps: float | None = None,
    gamma: float | None = None,
    tol_deg: float = ANGLE_TOL_DEG,
    scan_step_deg: float = 0.25,
) -> float:
    """Largest s in [0, 90] with (phi, theta) = s * direction feasible all along the ray from hover.

    The ray is scanned at ``scan_step_deg`` for the first infeasible attitude, then bisected on the
    exact margin to ``tol_deg``. Returns 90.0 when the whole ray is feasible and -inf when even
    hover is infeasible."""
    _check_opts(vertices, method)
    dp, dt = direction
    lim = cfg.rotor.max_thrust_to_weight

    def chis(s_deg):
        s = np.radians(np.atleast_1d(s_deg))
        return required_chi(cfg, dp * s, dt * s, eps=eps, gamma=gamma, vertices=vertices, method=method)

    scan = np.append(np.arange(0.0, 90.0, scan_step_deg), 90.0)
    ok = chis(scan) <= lim
    if not ok[0]:
        return -math.inf
    if ok.all():
        return 90.0
    k = int(np.argmin(ok))
    return _bisect_feasible(lambda s: bool(chis(s)[0] <= lim), float(scan[k - 1]), float(scan[k]), tol_deg)


def diagonal_limit_deg(cfg: VehicleConfig, sign: int = 1, **kw) -> float:
    """Largest |phi| = |theta| (theta = sign * phi) on the diagonal: eq. (50) by bisection."""
    return ray_limit_deg(cfg, (1.0, float(sign)), **kw)


def square_limit_deg(
    cfg: VehicleConfig, *, vertices: str = "paper", method: str = "fast", eps=None, gamma=None,
    edge_samples: int = 121, tol_deg: float = 1e-6, lo_deg: float | None = None, hi_deg: float | None = None,
) -> float:
    """Largest s such that the square |phi|, |theta| <= s is feasible, checking the square's edge
    (sampled with ``edge_samples`` points per half-edge) by bisection on s in [lo_deg, hi_deg]
    (normally the grid's square and one step more). Assumes the feasible squares are nested (true
    for every config tiltsil ships: their grids are star-shaped about hover)."""
    lim = cfg.rotor.max_thrust_to_weight
    sym = vertices == "paper"

    def edge_ok(s_deg: float) -> bool:
        s = math.radians(s_deg)
        t = np.linspace(0.0 if sym else -s, s, edge_samples)
        ph = np.concatenate([np.full_like(t, s), t] + ([] if sym else [np.full_like(t, -s), t]))
        th = np.concatenate([t, np.full_like(t, s)] + ([] if sym else [t, np.full_like(t, -s)]))
        c = required_chi(cfg, ph, th, eps=eps, gamma=gamma, vertices=vertices, method=method)
        return bool(np.all(c <= lim))

    if not edge_ok(0.0):
        return -math.inf
    hi = 90.0 if hi_deg is None else min(90.0, hi_deg)
    if edge_ok(hi):
        return hi
    lo = 0.0 if lo_deg is None else max(0.0, lo_deg)
    if lo > 0.0 and not edge_ok(lo):
        lo = 0.0
    if lo == 0.0:
        # coarse scan so a non-monotone edge cannot fool the bisection badly
        for s in np.arange(0.5, hi, 0.5):
            if not edge_ok(float(s)):
                hi = float(s)
                break
            lo = float(s)
    return _bisect_feasible(edge_ok, lo, hi, tol_deg)


@dataclass
class EnvelopeSummary:
    """The numbers of ``tiltsil envelope grid`` (angles in degrees)."""

    grid: EnvelopeGrid
    boundary: np.ndarray
    max_theta_deg_at_phi0: float
    max_phi_deg_at_theta0: float
    max_square_deg: float  # grid (1 deg) resolution, Fig. 1's red square
    max_square_exact_deg: float  # bisection on the square's edge
    diagonal_deg: float  # theta = phi, bisection
    antidiagonal_deg: float  # theta = -phi, bisection
    extra: dict = field(default_factory=dict)

    @property
    def feasible_fraction(self) -> float:
        return self.grid.feasible_fraction

    def to_dict(self) -> dict:
        return {
            "max_theta_deg_at_phi0": self.max_theta_deg_at_phi0,
            "max_phi_deg_at_theta0": self.max_phi_deg_at_theta0,
            "max_square_deg": self.max_square_deg,
            "feasible_fraction": self.feasible_fraction,
            "max_square_exact_deg": self.max_square_exact_deg,
            "diagonal_limit_deg": self.diagonal_deg,
            "antidiagonal_limit_deg": self.antidiagonal_deg,
            "grid_step_deg": self.grid.step_deg,
            "limit": self.grid.limit,
            "chi_max_on_grid": _finite_max(self.grid.chi),
            "vertices": self.grid.vertices,
            "method": self.grid.method,
            "grid_seconds": self.grid.elapsed_s,
        }


def _finite_max(a: np.ndarray) -> float:
    a = np.asarray(a)
    return float(np.max(a)) if np.all(np.isfinite(a)) else math.inf


def summarize(
    cfg: VehicleConfig, *, vertices: str = "paper", method: str = "fast", progress: Progress | None = None,
    grid: EnvelopeGrid | None = None,
) -> EnvelopeSummary:
    """Grid + boundary + square + the exact axis and diagonal limits. The bisections always use the
    fast exact solver (they are refinements of the grid's margins; the cvxpy method only changes
    how the grid itself is solved)."""
    grid = grid or compute_grid(cfg, vertices=vertices, method=method, progress=progress)
    kw = dict(vertices=vertices, method="fast")
    rkw = dict(kw, scan_step_deg=grid.step_deg)  # scan the rays at the grid's step, then bisect
    # axis limits in the positive direction; with the paper set the negative side is identical.
    th0 = ray_limit_deg(cfg, (0.0, 1.0), **rkw)
    ph0 = ray_limit_deg(cfg, (1.0, 0.0), **rkw)
    if vertices != "paper":
        th0 = min(th0, ray_limit_deg(cfg, (0.0, -1.0), **rkw))
        ph0 = min(ph0, ray_limit_deg(cfg, (-1.0, 0.0), **rkw))
    sq = largest_square_deg(grid)
    return EnvelopeSummary(
        grid=grid,
        boundary=boundary_points(grid),
        max_theta_deg_at_phi0=th0,
        max_phi_deg_at_theta0=ph0,
        max_square_deg=sq,
        max_square_exact_deg=square_limit_deg(cfg, lo_deg=sq, hi_deg=sq + grid.step_deg, **kw) if sq >= 0 else -math.inf,
        diagonal_deg=diagonal_limit_deg(cfg, 1, **rkw),
        antidiagonal_deg=diagonal_limit_deg(cfg, -1, **rkw),
    )
