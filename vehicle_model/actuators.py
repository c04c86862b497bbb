"""Actuator setpoints: limits and sanitising of commands before they reach the physics.

The actuator DYNAMICS (first-order motor lag with ``cfg.rotor.time_constant_s``; servo
first-order lag with ``cfg.tilt.time_constant_s`` plus a ``rate_limit_deg_s`` slew limit) are
integrated inside the physics RK4 step, as states of the same vector
(:func:`vehicle_model.dynamics.derivative`), so they share the fixed step exactly.

Non-finite commands never reach the state: :func:`sanitize_command` replaces every NaN/inf
entry by the previous (finite) setpoint of that channel -- holding a motor is safer in the air
than cutting it -- and reports how many it replaced, so the caller (bridge) can log it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from tiltsil.config import VehicleConfig

from .actuator_map import tilt_max_rad


@njit(cache=True)
def _wrap(a):
    return a - 2.0 * math.pi * math.ceil((a - math.pi) / (2.0 * math.pi))


@njit(cache=True)
def sanitize_into(out_m, out_t, m, t, wmax, amax, wrap):
    """Compiled core: writes limited setpoints into out_m/out_t (which hold the previous
    setpoints on entry); returns the number of non-finite entries kept at their previous value."""
    bad = 0
    for i in range(4):
        if math.isfinite(m[i]):
            out_m[i] = min(wmax, max(0.0, m[i]))
        else:
            bad += 1
        if math.isfinite(t[i]):
            out_t[i] = _wrap(t[i]) if wrap else min(amax, max(-amax, t[i]))
        else:
            bad += 1
    return bad


def wrap_pi(a: np.ndarray) -> np.ndarray:
    """Angles wrapped into (-pi, pi] [rad] (same formula as the compiled kernels)."""
    a = np.asarray(a, dtype=float)
    return a - 2.0 * math.pi * np.ceil((a - math.pi) / (2.0 * math.pi))


def sanitize_command(
    cfg: VehicleConfig, motor, tilt, prev_motor, prev_tilt
) -> tuple[np.ndarray, np.ndarray, int]:
    """(motor, tilt, n_replaced): rotor speeds clipped to [0, omega_max] [rad/s]; tilts clipped
    to +-range [rad] when limited, wrapped into (-pi, pi] when unlimited (range >= 180 deg);
    non-finite entries replaced by the previous setpoint. Shapes must be (4,), else ValueError."""
    m = np.asarray(motor, dtype=np.float64).reshape(-1)
    t = np.asarray(tilt, dtype=np.float64).reshape(-1)
    if m.shape != (4,) or t.shape != (4,):
        raise ValueError(f"command expects 4 motor speeds and 4 tilts, got {m.shape} and {t.shape}")
    om = np.array(prev_motor, dtype=np.float64)
    ot = np.array(prev_tilt, dtype=np.float64)
    bad = sanitize_into(om, ot, m, t, cfg.rotor.max_speed_rad_s, tilt_max_rad(cfg), not cfg.tilt_limited)
    return om, ot, int(bad)
