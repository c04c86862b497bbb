"""The one force/moment model of a tilted rotor, shared by the allocator and the simulator.

Rotor i sits at ``position[i]`` (FRD, m) and tilts about its arm by ``alpha_i``. Its unit
thrust direction in the body frame is

    a_i(alpha_i) = sin(alpha_i) * tilt_dir[i] + cos(alpha_i) * (-e_z),

so ``f_h,i = F_i sin(alpha_i)`` is the component along ``tilt_dir[i]`` and
``f_v,i = F_i cos(alpha_i)`` the upward one (eq. (8)). Its wrench on the body is

    F_i a_i   and   position[i] x F_i a_i + kappa[i] F_i a_i,

where ``kappa[i] = -spin[i] * k_m/k_f`` is the rotor drag torque of eq. (1) acting along the
rotor axis, against the spin (``spin[i] = +1``: the rotor's angular velocity points along
``a_i``, i.e. counter-clockwise seen from above when untilted).

The paper's '+' layout (eqs. (6), (7), (10)):

| rotor | position   | tilt_dir (alpha > 0) | spin (seen from above) |
|-------|------------|----------------------|------------------------|
| 1     | (0, +l, 0) | -x                   | CCW (+1)               |
| 2     | (0, -l, 0) | -x                   | CCW (+1)               |
| 3     | (+l, 0, 0) | +y                   | CW  (-1)               |
| 4     | (-l, 0, 0) | +y                   | CW  (-1)               |

This reproduces every entry of eq. (10) and the roll/pitch rows and the force rows of
eqs. (6)-(7). The yaw row of eq. (6) (``m_2 = M1 c1 + M2 c2 - M3 c3 - M4 c4`` entering with a
minus sign) contradicts both eq. (10) and eq. (6)'s own roll/pitch rows: a drag torque is
parallel to its rotor axis, so if rotor 1's contributes ``+M1 s1`` to roll (eq. (6)) it must
contribute ``+M1 c1`` to yaw, as eq. (10) has it. tiltsil follows eq. (10).

Note also eq. (15)'s ``alpha_i = atan2(f_v, f_h)`` is a transposition: with
``f_h = F sin(alpha)`` and ``f_v = F cos(alpha)``, ``alpha = atan2(f_h, f_v)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tiltsil.config import VehicleConfig

E_Z = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class RotorGeometry:
    """Per-rotor geometry in the body frame (arrays are read-only)."""

    position: np.ndarray  # (4, 3) m, FRD
    tilt_dir: np.ndarray  # (4, 3) unit, direction of f_h (alpha > 0)
    spin: np.ndarray  # (4,) +1: spin along the thrust axis (CCW from above), -1: against
    km_over_kf: float  # m

    @property
    def kappa(self) -> np.ndarray:
        """Drag-torque lever kappa_i [m]: drag moment = kappa_i * (thrust vector), eq. (1)."""
        return -self.spin * self.km_over_kf

    @property
    def tilt_axis(self) -> np.ndarray:
        """(4, 3) unit axis about which alpha_i turns the thrust vector (right-hand rule):
        a_i(alpha) = R(axis, alpha) (-e_z). Used for the tilted rotor frames in logs."""
        return np.cross(-E_Z, self.tilt_dir)


def geometry_from_config(cfg: VehicleConfig) -> RotorGeometry:
    """The rotor geometry of ``cfg.airframe.layout`` (only 'plus', the paper's, for now).

    Positions are taken from the centre of gravity: the hubs of the '+' layout sit at
    (0, +-l, 0), (+-l, 0, 0) about the hubs' centre, and ``airframe.cog_offset_m`` (c, FRD) moves
    the CoG, so p_i = hub_i - c (zero for the paper's vehicle; a Monte Carlo case's true vehicle
    may draw one the controller does not know)."""
    l = cfg.airframe.arm_length_m
    if cfg.airframe.layout != "plus":  # validated at load; guard for programmatic configs
        raise ValueError(f"unsupported layout {cfg.airframe.layout!r}")
    pos = np.array([[0.0, l, 0.0], [0.0, -l, 0.0], [l, 0.0, 0.0], [-l, 0.0, 0.0]])
    cog = getattr(cfg.airframe, "cog_offset_m", (0.0, 0.0, 0.0))
    if any(c != 0.0 for c in cog):
        pos = pos - np.asarray(cog, dtype=float)
    tdir = np.array([[-1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    spin = np.array([1.0, 1.0, -1.0, -1.0])
    for a in (pos, tdir, spin):
        a.setflags(write=False)
    return RotorGeometry(position=pos, tilt_dir=tdir, spin=spin, km_over_kf=cfg.rotor.km_over_kf_m)


def thrust_directions(geom: RotorGeometry, alpha: np.ndarray) -> np.ndarray:
    """(4, 3) unit thrust directions a_i(alpha_i) in FRD."""
    alpha = np.asarray(alpha, dtype=float)
    return np.sin(alpha)[:, None] * geom.tilt_dir - np.cos(alpha)[:, None] * E_Z


def rotor_wrenches(geom: RotorGeometry, thrust: np.ndarray, alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-rotor force and moment on the body, each (4, 3), FRD, N and N m (eqs. (6), (7)).

    ``thrust`` F_i [N] (>= 0 physically, any sign accepted), ``alpha`` tilt [rad]."""
    fvec = np.asarray(thrust, dtype=float)[:, None] * thrust_directions(geom, alpha)
    mvec = np.cross(geom.position, fvec) + geom.kappa[:, None] * fvec
    return fvec, mvec


def body_wrench(geom: RotorGeometry, thrust: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Total control wrench [F_B; M_B] (6,), FRD, summed rotor by rotor."""
    f, m = rotor_wrenches(geom, thrust, alpha)
    return np.concatenate([f.sum(axis=0), m.sum(axis=0)])


def effectiveness_matrix(geom: RotorGeometry) -> np.ndarray:
    """The 6x8 matrix M of eq. (10), built from :func:`rotor_wrenches` itself.

    The per-rotor wrench is linear in (f_h, f_v) = F (sin alpha, cos alpha), so column
    ``2i`` is rotor i's wrench at F = 1, alpha = 90 deg and column ``2i+1`` at F = 1,
    alpha = 0 -- the same code the simulator integrates, so the two cannot drift apart.
    f is ordered as eq. (8): [f_h1, f_v1, f_h2, f_v2, f_h3, f_v3, f_h4, f_v4].
    """
    n = len(geom.spin)
    m = np.zeros((6, 2 * n))
    for i in range(n):
        for col, alpha in ((2 * i, np.pi / 2), (2 * i + 1, 0.0)):
            thrust = np.zeros(n)
            thrust[i] = 1.0
            alphas = np.zeros(n)
            alphas[i] = alpha
            w = body_wrench(geom, thrust, alphas)
            m[:, col] = np.where(np.abs(w) < 1e-15, 0.0, w)
    m.setflags(write=False)
    return m


def split_f(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(f_h, f_v), each (..., 4), from f (..., 8) ordered as eq. (8)."""
    f = np.asarray(f)
    return f[..., 0::2], f[..., 1::2]


def thrust_and_tilt(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (15): F_i = ||(f_h,i, f_v,i)||, alpha_i = atan2(f_h,i, f_v,i) (see module note)."""
    fh, fv = split_f(f)
    return np.hypot(fh, fv), np.arctan2(fh, fv)
