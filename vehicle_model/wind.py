"""Wind models: the air velocity [m/s] in NED at a sim time and position.

A wind model is any object with ``velocity_ned(time_us: int, position_ned) -> (3,) array``;
the simulator samples it at the start of each wind-hold interval (4 ms by default) and holds
it over the physics steps in between (zero-order hold; gusts and turbulence here are far
slower than 250 Hz). The force it causes is computed by the physics from the air-relative
velocity (eq. (4) and the drag model of §III-C), not here.

Direction convention: meteorological "from". ``ConstantWind.from_direction(5, 0)`` is a 5 m/s
wind blowing FROM the north, i.e. the air moves south: velocity_ned = [-5, 0, 0].
"""

from __future__ import annotations

import math

import numpy as np


class ConstantWind:
    """Steady uniform wind."""

    def __init__(self, velocity_ned=(0.0, 0.0, 0.0)):
        v = np.array(velocity_ned, dtype=float).reshape(3)
        if not np.all(np.isfinite(v)):
            raise ValueError(f"wind velocity must be finite, got {v}")
        self._v = v

    @classmethod
    def from_direction(cls, speed_m_s: float, from_deg: float, down_m_s: float = 0.0) -> "ConstantWind":
        """Horizontal wind of ``speed_m_s`` blowing FROM ``from_deg`` (0 = north, 90 = east)."""
        a = math.radians(from_deg)
        return cls((-speed_m_s * math.cos(a), -speed_m_s * math.sin(a), down_m_s))

    def velocity_ned(self, time_us: int, position_ned=None) -> np.ndarray:
        return self._v.copy()


class GustWind:
    """A steady wind plus one '1 - cos' discrete gust (MIL-F-8785C shape) of peak
    ``gust_ned`` [m/s] starting at ``start_us`` and lasting ``duration_us``."""

    def __init__(self, mean_ned=(0.0, 0.0, 0.0), gust_ned=(0.0, 0.0, 0.0), start_us: int = 0, duration_us: int = 1_000_000):
        self._mean = np.array(mean_ned, dtype=float).reshape(3)
        self._gust = np.array(gust_ned, dtype=float).reshape(3)
        if duration_us <= 0:
            raise ValueError("gust duration must be > 0")
        self._t0, self._dur = int(start_us), int(duration_us)

    def velocity_ned(self, time_us: int, position_ned=None) -> np.ndarray:
        s = (time_us - self._t0) / self._dur
        if 0.0 <= s <= 1.0:
            return self._mean + 0.5 * (1.0 - math.cos(2.0 * math.pi * s)) * self._gust
        return self._mean.copy()


class TurbulentWind:
    """Mean wind plus first-order Gauss-Markov turbulence per axis (a simple Dryden-like
    low-pass of white noise), std ``sigma_m_s`` and correlation time ``tau_s``.

    The turbulence is advanced on its own fixed grid of ``period_us`` from the injected
    generator only, so the same seed and the same query times give the same wind."""

    def __init__(self, rng: np.random.Generator, mean_ned=(0.0, 0.0, 0.0), sigma_m_s=(1.0, 1.0, 0.5), tau_s: float = 2.0, period_us: int = 4000):
        self._rng = rng
        self._mean = np.array(mean_ned, dtype=float).reshape(3)
        self._sigma = np.array(sigma_m_s, dtype=float).reshape(3)
        if tau_s <= 0 or period_us <= 0:
            raise ValueError("tau_s and period_us must be > 0")
        self._phi = math.exp(-period_us * 1e-6 / tau_s)
        self._period = int(period_us)
        self._t = 0
        self._g = self._sigma * rng.standard_normal(3)  # start stationary

    def velocity_ned(self, time_us: int, position_ned=None) -> np.ndarray:
        while self._t + self._period <= time_us:
            self._g = self._phi * self._g + self._sigma * math.sqrt(1.0 - self._phi**2) * self._rng.standard_normal(3)
            self._t += self._period
        return self._mean + self._g


def as_wind(wind):
    """None -> no wind, a 3-vector -> :class:`ConstantWind`, a model -> itself."""
    if wind is None:
        return None
    if hasattr(wind, "velocity_ned"):
        return wind
    return ConstantWind(wind)
