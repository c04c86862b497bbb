"""Analytic trajectories for the EKF tests: closed-form attitude, position, velocity and
specific force, fed through the real sensor models (vehicle_model.sensors) into the filter."""

from __future__ import annotations

import math

import numpy as np

from tiltsil.autopilot.ekf_setup import Ekf
from tiltsil.clock import rate_to_period_us
from tiltsil.frames import quat_multiply, quat_to_dcm
from tiltsil.vehicle_model.sensors import SensorSuite
from tiltsil.vehicle_model.state import VehicleState


def _exp(r):
    a = float(np.linalg.norm(r))
    if a < 1e-15:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return np.concatenate([[math.cos(a / 2)], math.sin(a / 2) * np.asarray(r) / a])


def att_error_rad(q_est, q_true) -> np.ndarray:
    """Body-frame rotation error dtheta with q_true = q_est (x) Exp(dtheta)."""
    qe = quat_multiply(np.array([q_est[0], -q_est[1], -q_est[2], -q_est[3]]), q_true)
    if qe[0] < 0:
        qe = -qe
    v = qe[1:]
    s = float(np.linalg.norm(v))
    if s < 1e-15:
        return np.zeros(3)
    return 2.0 * math.atan2(s, qe[0]) * v / s


class Trajectory:
    """Static at ``q0`` until ``t_move`` [s], then (tau = t - t_move) constant body rate
    ``omega`` and ``p = amp (1 - cos w tau, (1 - cos 2 w tau)/2, -(1 - cos w tau)/2)`` (closed
    forms; velocity continuous at tau = 0), ``g`` down."""

    def __init__(self, q0, t_move=2.0, omega=(0.0, 0.0, 0.0), amp=0.0, w=0.5, g=9.81):
        self.q0 = np.asarray(q0, dtype=float)
        self.t_move, self.omega, self.amp, self.w, self.g = t_move, np.asarray(omega, dtype=float), amp, w, g

    def __call__(self, t_s):
        tau = max(0.0, t_s - self.t_move)
        q = quat_multiply(self.q0, _exp(self.omega * tau)) if tau > 0 else self.q0.copy()
        A, w = self.amp, self.w
        s, c = math.sin(w * tau), math.cos(w * tau)
        s2, c2 = math.sin(2 * w * tau), math.cos(2 * w * tau)
        p = A * np.array([1 - c, (1 - c2) / 2, -(1 - c) / 2])
        v = A * w * np.array([s, s2, -s / 2])
        a = A * w * w * np.array([c, 2 * c2, -c / 2])
        if tau <= 0:
            v = np.zeros(3)
            a = np.zeros(3)
        om = self.omega.copy() if tau > 0 else np.zeros(3)
        R = quat_to_dcm(q)
        sf = R.T @ (a - np.array([0.0, 0.0, self.g]))
        return q, p, v, om, sf


def run(cfg, traj, seconds, seed=0, ekf=None, hook=None, rate_us=None):
    """Fly ``traj`` through the sensors into the filter; returns (ekf, records) where records
    has rows (t_s, att_err (3), vel_err (3), pos_err (3), P diag (15), nees9, ready)."""
    rate_us = rate_us or rate_to_period_us(cfg.sensors.imu_rate_hz)
    rng = np.random.default_rng(seed)
    suite = SensorSuite(cfg, rng)
    f = ekf or Ekf.for_vehicle(cfg, suite.mag_field_ned_gauss)
    traj.g = cfg.environment.gravity_m_s2
    rows = []
    import tiltsil.autopilot.ekf as K
    for k in range(int(seconds * 1e6 / rate_us) + 1):
        t = k * rate_us
        q, p, v, om, sf = traj(t * 1e-6)
        st = VehicleState(t, p, v, q, om, np.zeros(4), np.zeros(4), False, sf)
        suite.sample(st)
        so = suite.out.copy()
        if hook is not None:
            hook(t, so, suite)
        K.ekf_step_so(f.xn, f.P, f.es, f.ep, f.eh, t, so)
        e = np.concatenate([att_error_rad(f.quat, q), v - f.velocity_ned, p - f.position_ned])
        P9 = f.P[:9, :9]
        nees = float(e @ np.linalg.solve(P9, e)) if f.aligned else float("nan")
        rows.append(np.concatenate([[t * 1e-6], e, np.diag(f.P), [nees, float(f.ready)]]))
    return f, np.array(rows)
