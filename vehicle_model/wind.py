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


FT = 0.3048  # m per ft
#: MIL-F-8785C's low-altitude model holds from 10 ft (below, the 10 ft values are used, as
#: MATLAB's Dryden block does) to 1000 ft
DRYDEN_H_MIN_M, DRYDEN_H_MAX_M = 10.0 * FT, 1000.0 * FT
#: W20 (wind speed at 20 ft) of MIL-F-8785C's light / moderate / severe turbulence [m/s] (15 / 30 / 45 kt)
DRYDEN_W20_M_S = {"light": 15 * 0.514444, "moderate": 30 * 0.514444, "severe": 45 * 0.514444}


def dryden_low_altitude(altitude_m: float, w20_m_s: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """MIL-F-8785C (MIL-HDBK-1797) low-altitude Dryden parameters at ``altitude_m`` above ground
    for a wind of ``w20_m_s`` at 20 ft: ((L_u, L_v, L_w) [m], (sigma_u, sigma_v, sigma_w) [m/s]).

    With h in ft (clamped to [10, 1000] ft): L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2;
    sigma_w = 0.1 W20, sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4."""
    h = min(DRYDEN_H_MAX_M, max(DRYDEN_H_MIN_M, float(altitude_m))) / FT
    d = 0.177 + 0.000823 * h
    lu = h / d**1.2 * FT
    sw = 0.1 * float(w20_m_s)
    su = sw / d**0.4
    return (lu, lu, h * FT), (su, su, sw)


def dryden_psd(omega_rad_s, sigma: float, scale_m: float, airspeed_m_s: float, axis: str):
    """The Dryden one-sided PSD [(m/s)^2 / (rad/s)] of ``axis`` ('u': longitudinal, 'v'/'w':
    lateral/vertical) over temporal frequency omega >= 0; it integrates to sigma^2:
    Phi_u = sigma^2 2L/(pi V) / (1 + (L w/V)^2), Phi_v,w = sigma^2 L/(pi V) (1 + 3 (L w/V)^2) / (1 + (L w/V)^2)^2."""
    x = np.asarray(omega_rad_s, dtype=float) * scale_m / airspeed_m_s
    if axis == "u":
        return sigma**2 * 2.0 * scale_m / (math.pi * airspeed_m_s) / (1.0 + x * x)
    return sigma**2 * scale_m / (math.pi * airspeed_m_s) * (1.0 + 3.0 * x * x) / (1.0 + x * x) ** 2


class _Dryden2:
    """Exact discretisation of the second-order Dryden filter H(s) ~ (1 + sqrt(3) T s)/(1 + T s)^2
    (T = L/V) driven by white noise: x' = A x + B n (companion form, double pole -1/T), so
    A_d = e^{-dt/T} (I + (A + I/T) dt); the stationary covariance P solves A P + P A^T + B B^T
    = 0 and the step's noise covariance is P - A_d P A_d^T; the output C x is scaled to sigma."""

    def __init__(self, sigma: float, t_s: float, dt_s: float):
        a = np.array([[0.0, 1.0], [-1.0 / t_s**2, -2.0 / t_s]])
        b = np.array([0.0, 1.0])
        self.c = np.array([1.0 / t_s**2, math.sqrt(3.0) / t_s])
        eye = np.eye(2)
        p = np.linalg.solve(np.kron(a, eye) + np.kron(eye, a), -np.outer(b, b).reshape(-1)).reshape(2, 2)
        self.p = 0.5 * (p + p.T)
        self.ad = math.exp(-dt_s / t_s) * (eye + (a + eye / t_s) * dt_s)
        q = self.p - self.ad @ self.p @ self.ad.T
        self.lq = np.linalg.cholesky(0.5 * (q + q.T))
        self.lp = np.linalg.cholesky(self.p)
        self.gain = sigma / math.sqrt(float(self.c @ self.p @ self.c))


class DrydenWind:
    """Mean wind plus Dryden turbulence (MIL-F-8785C / MIL-HDBK-1797, low-altitude model):
    longitudinal u (along the mean wind, north if calm), lateral v (90 deg to its right, horizontal)
    and vertical w (down) components with the scale lengths and intensities of
    :func:`dryden_low_altitude` at ``altitude_m``, carried past the vehicle at ``airspeed_m_s``
    (Taylor's frozen turbulence; default: the mean wind speed, at least 1 m/s -- a hovering
    vehicle's airspeed is the wind's). u is first-order (PSD 2L/(pi V) / (1 + (L w/V)^2)), v and
    w second-order (:class:`_Dryden2`); each is discretised exactly on its fixed grid of
    ``period_us`` and starts stationary. Only the injected generator draws: same seed and
    query times, same wind."""

    def __init__(self, rng: np.random.Generator, mean_ned=(0.0, 0.0, 0.0), w20_m_s: float = DRYDEN_W20_M_S["light"],
                 altitude_m: float = 5.0, airspeed_m_s: float | None = None, period_us: int = 4000):
        self._rng = rng
        self._mean = np.array(mean_ned, dtype=float).reshape(3)
        if not (np.all(np.isfinite(self._mean)) and math.isfinite(w20_m_s) and w20_m_s >= 0 and math.isfinite(altitude_m)):
            raise ValueError("Dryden wind: mean, w20_m_s and altitude_m must be finite, w20_m_s >= 0")
        if period_us <= 0:
            raise ValueError("period_us must be > 0")
        hs = math.hypot(self._mean[0], self._mean[1])
        self.airspeed_m_s = float(airspeed_m_s) if airspeed_m_s is not None else max(1.0, float(np.linalg.norm(self._mean)))
        if not self.airspeed_m_s > 0:
            raise ValueError("airspeed_m_s must be > 0")
        self.scale_m, self.sigma_m_s = dryden_low_altitude(altitude_m, w20_m_s)
        ux, uy = (self._mean[0] / hs, self._mean[1] / hs) if hs > 1e-9 else (1.0, 0.0)
        self._axes = np.array([[ux, uy, 0.0], [-uy, ux, 0.0], [0.0, 0.0, 1.0]])  # rows: u, v, w in NED
        dt = period_us * 1e-6
        lu, lv, lw = self.scale_m
        su, sv, sw = self.sigma_m_s
        v = self.airspeed_m_s
        self._phi = math.exp(-dt * v / lu)
        self._su = su
        self._f = (_Dryden2(sv, lv / v, dt), _Dryden2(sw, lw / v, dt))
        self._period = int(period_us)
        self._t = 0
        self._xu = su * rng.standard_normal()  # start stationary
        self._x = [f.lp @ rng.standard_normal(2) for f in self._f]

    def components(self) -> np.ndarray:
        """(u, v, w) turbulence [m/s] at the current grid time."""
        return np.array([self._xu, float(self._f[0].gain * (self._f[0].c @ self._x[0])), float(self._f[1].gain * (self._f[1].c @ self._x[1]))])

    def velocity_ned(self, time_us: int, position_ned=None) -> np.ndarray:
        sq = self._su * math.sqrt(1.0 - self._phi**2)
        while self._t + self._period <= time_us:
            n = self._rng.standard_normal(5)
            self._xu = self._phi * self._xu + sq * n[0]
            self._x[0] = self._f[0].ad @ self._x[0] + self._f[0].lq @ n[1:3]
            self._x[1] = self._f[1].ad @ self._x[1] + self._f[1].lq @ n[3:5]
            self._t += self._period
        return self._mean + self.components() @ self._axes


def as_wind(wind):
    """None -> no wind, a 3-vector -> :class:`ConstantWind`, a model -> itself."""
    if wind is None:
        return None
    if hasattr(wind, "velocity_ned"):
        return wind
    return ConstantWind(wind)
