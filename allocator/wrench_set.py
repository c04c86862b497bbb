"""The wrenches an attitude must be able to produce: eqs. (12), (17)-(23) and (59).

A wrench is u = [F_B; M_B] (6,), body FRD, N and N m, with F_B the *control* force
(so hovering needs F_B = -W_B, eq. (12)).

Two vertex sets are offered:

* ``"paper"`` (default) -- the paper's test: the 4 roll/pitch configurations of eq. (22)
  r1..r4 = (phi, theta), (-phi, theta), (phi, -theta), (-phi, -theta), each with the force of
  eq. (19)/(20), F_bj = -W_bj - eps sign(W_bj), and the 8 moment vertices N_1..N_8 of
  eq. (18): 32 wrenches. With upward-only thrust (§V) the second family of eq. (59),
  F_b3 = -W_b3 + eps sign(W_b3), is added: 64 wrenches. As Lemma 1 argues, feasibility of
  these (and of their negatives, by the symmetry of the thrust cone) implies feasibility of
  the box |F_bj| <= |W_bj| + eps, |M_bj| <= gamma -- a box centred on zero force, which
  contains the box of eq. (14) centred on -W_B. The test is therefore *sufficient* (and
  symmetric in the signs of phi and theta, which is what makes Fig. 1 symmetric).
* ``"tight"`` -- the 64 corners of eq. (14)/(17) themselves at the attitude (phi, theta):
  F_bj = -W_bj +- eps, M_bj = +- gamma. This is the necessary-and-sufficient condition for
  eq. (14) at that one attitude. In practice it gives the same limits as the paper's set for
  all shipped vehicles: the hardest wrench of the paper's set is its outer corner
  F_bj = -W_bj - eps sign(W_bj), which is also a corner of the tight box.

``sign`` is the paper's non-zero sign (sign(0) = +1, §I-B).
"""

from __future__ import annotations

import itertools

import numpy as np

from tiltsil.config import VehicleConfig

#: N_1..N_8 of eq. (18), in the paper's order, as unit vectors (multiply by gamma).
MOMENT_VERTICES = np.array(
    [
        [1, -1, -1],
        [1, 1, -1],
        [-1, -1, -1],
        [-1, 1, -1],
        [-1, 1, 1],
        [-1, -1, 1],
        [1, 1, 1],
        [1, -1, 1],
    ],
    dtype=float,
)
MOMENT_VERTICES.setflags(write=False)

#: Sign patterns (phi, theta) of the configurations r1..r4 of eq. (22).
CONFIG_SIGNS = np.array([[1, 1], [-1, 1], [1, -1], [-1, -1]], dtype=float)
CONFIG_SIGNS.setflags(write=False)

VERTEX_SETS = ("paper", "tight")


def psign(x: np.ndarray) -> np.ndarray:
    """The paper's sign: +1 for x >= 0, -1 otherwise (§I-B)."""
    return np.where(np.asarray(x) >= 0.0, 1.0, -1.0)


def weight_body(cfg: VehicleConfig, phi: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """W_B of eq. (12), (..., 3) [N], for roll phi and pitch theta [rad] (any broadcastable shape)."""
    phi, theta = np.broadcast_arrays(np.asarray(phi, float), np.asarray(theta, float))
    mg = cfg.weight_n
    return np.stack([-mg * np.sin(theta), mg * np.cos(theta) * np.sin(phi), mg * np.cos(theta) * np.cos(phi)], -1)


def wrench_labels(cfg: VehicleConfig, vertices: str = "paper") -> list[str]:
    """Human-readable names of the wrenches returned by :func:`attitude_wrenches`, in order."""
    if vertices == "paper":
        fams = ("u1", "u2") if cfg.upward_only else ("u1",)
        return [f"{c}:r{q + 1}:N{j + 1}" for c in fams for q in range(4) for j in range(8)]
    return [f"F{''.join('+' if s > 0 else '-' for s in fs)}:M{''.join('+' if s > 0 else '-' for s in ms)}"
            for fs, ms in _TIGHT_SIGNS]


_TIGHT_SIGNS = [(np.array(fs), np.array(ms)) for fs in itertools.product((1, -1), repeat=3)
                for ms in itertools.product((1, -1), repeat=3)]


def attitude_wrenches(
    cfg: VehicleConfig,
    phi: np.ndarray,
    theta: np.ndarray,
    eps: float | np.ndarray | None = None,
    gamma: float | np.ndarray | None = None,
    vertices: str = "paper",
) -> np.ndarray:
    """All wrenches attitude(s) (phi, theta) [rad] must produce, shape (..., K, 6).

    ``eps``/``gamma`` default to the config's margins (eq. (14)); they may be arrays
    broadcastable with phi (used by the disturbance bound, eq. (54): eps + D, gamma + D).
    """
    if vertices not in VERTEX_SETS:
        raise ValueError(f"vertices must be one of {VERTEX_SETS}, not {vertices!r}")
    eps = cfg.envelope.force_margin_n if eps is None else eps
    gamma = cfg.envelope.moment_margin_nm if gamma is None else gamma
    phi, theta, eps, gamma = np.broadcast_arrays(*(np.asarray(x, float) for x in (phi, theta, eps, gamma)))
    eps = eps[..., None]
    gamma = gamma[..., None]
    out = []
    if vertices == "paper":
        families = (1.0, -1.0) if cfg.upward_only else (1.0,)
        for fam in families:  # fam = -1: eq. (59)'s flipped z margin
            for sp, st in CONFIG_SIGNS:
                w = weight_body(cfg, sp * phi, st * theta)
                s = psign(w)
                force = -w - eps * s
                force[..., 2] = -w[..., 2] - fam * eps[..., 0] * s[..., 2]
                for nj in MOMENT_VERTICES:
                    out.append(np.concatenate([force, gamma * nj], axis=-1))
    else:
        w = weight_body(cfg, phi, theta)
        for fs, ms in _TIGHT_SIGNS:
            out.append(np.concatenate([-w + eps * fs, gamma * ms], axis=-1))
    return np.stack(out, axis=-2)
