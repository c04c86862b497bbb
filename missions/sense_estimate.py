"""One instant's sensing and estimation, the one compiled kernel both flight paths call.

:func:`sense_and_estimate` samples the sensors due at ``t`` from the true state
(:func:`vehicle_model.sensor_sampling.sample_into`), feeds them to the EKF
(:func:`autopilot.ekf.ekf_step_so`) when the flight flies on the estimate, and writes

* ``xe``: the state the executor and controller see, in the simulator's state layout (the true
  state with position, velocity, attitude and body rate replaced by the estimate; in
  ``estimator = "truth"`` flights the true state itself);
* ``er``: the estimate record (:mod:`autopilot.ekf_record`: nominal state, covariance diagonal, innovations and
  test ratios, counters, ready, errors against the truth) for the log;
* ``eacc``: running sums of the estimation errors once the filter is ready (``EA_*``).

:mod:`missions.runner` calls it after each control tick's physics (for the next tick), and at
the start; :func:`missions.fast_loop.run_ticks` calls it in the same place, so both paths
draw the same noise in the same order (bit-identical flights). (numba's cache of this kernel
is checked against this file only: after editing the kernels it calls, clear the cache.)
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from tiltsil.autopilot import ekf as K
from tiltsil.autopilot.ekf_record import ER_COUNT, ER_ERR_ATT, ER_ERR_POS, ER_ERR_VEL, ER_INNOV, ER_MODE, ER_PDIAG, ER_READY, ER_XN, NER  # noqa: F401
from tiltsil.frames import quat_angle
from tiltsil.vehicle_model.sensor_sampling import sample_into
from tiltsil.vehicle_model.state import I_OMEGA, I_POS, I_QUAT, I_VEL, NX

# ---- eacc: estimation error statistics (while ready)
EA_N, EA_ATT2, EA_ATT_MAX, EA_POS2, EA_POS_MAX, EA_VEL2, EA_VEL_MAX = range(7)
NEA = 7


@njit(cache=True)
def sense_and_estimate(t, x, sf, sp, si, sb, hist, rng, so, use_ekf, xn, P, es, ep, eh, xe, er, eacc):
    """See the module docstring. ``x``: true state (simulator layout), ``sf``: true specific
    force [m/s^2 FRD]; sensor arrays (``sp``..``rng``) of :class:`vehicle_model.sensors.SensorSuite`,
    filter arrays (``xn``..``eh``) of :class:`autopilot.ekf_setup.Ekf`."""
    sample_into(so, t, x[I_POS:I_POS + 3], x[I_VEL:I_VEL + 3], x[I_QUAT:I_QUAT + 4], x[I_OMEGA:I_OMEGA + 3], sf, sp, si, sb, hist, rng)
    for k in range(NX):
        xe[k] = x[k]
    if not use_ekf:
        return
    K.ekf_step_so(xn, P, es, ep, eh, t, so)
    for k in range(3):
        xe[I_POS + k] = xn[K.X_P + k]
        xe[I_VEL + k] = xn[K.X_V + k]
        xe[I_OMEGA + k] = es[K.ES_OMEGA + k]
    for k in range(4):
        xe[I_QUAT + k] = xn[K.X_Q + k]
    for k in range(K.NXN):
        er[ER_XN + k] = xn[k]
    for k in range(K.NE):
        er[ER_PDIAG + k] = P[k, k]
    for k in range(16):
        er[ER_INNOV + k] = es[K.ES_INN_GPS_P + k]
    for k in range(8):
        er[ER_COUNT + k] = es[K.ES_N_GPS + k]
    er[ER_READY] = es[K.ES_READY]
    er[ER_MODE] = es[K.ES_MODE]
    att = math.degrees(quat_angle(x[I_QUAT:I_QUAT + 4], xn[K.X_Q:K.X_Q + 4]))
    p2 = 0.0
    v2 = 0.0
    for k in range(3):
        p2 += (x[I_POS + k] - xn[K.X_P + k]) ** 2
        v2 += (x[I_VEL + k] - xn[K.X_V + k]) ** 2
    er[ER_ERR_ATT] = att
    er[ER_ERR_POS] = math.sqrt(p2)
    er[ER_ERR_VEL] = math.sqrt(v2)
    if es[K.ES_READY] != 0.0:
        eacc[EA_N] += 1.0
        eacc[EA_ATT2] += att * att
        eacc[EA_POS2] += p2
        eacc[EA_VEL2] += v2
        eacc[EA_ATT_MAX] = max(eacc[EA_ATT_MAX], att)
        eacc[EA_POS_MAX] = max(eacc[EA_POS_MAX], math.sqrt(p2))
        eacc[EA_VEL_MAX] = max(eacc[EA_VEL_MAX], math.sqrt(v2))


def error_figures(eacc: np.ndarray) -> dict:
    """RMS and max estimation errors from ``eacc`` (NaN before the filter was ready)."""
    n = eacc[EA_N]
    if n <= 0:
        nan = float("nan")
        return {"est_attitude_rms_deg": nan, "est_attitude_max_deg": nan, "est_position_rms_m": nan, "est_position_max_m": nan,
                "est_velocity_rms_m_s": nan, "est_velocity_max_m_s": nan}
    return {"est_attitude_rms_deg": math.sqrt(eacc[EA_ATT2] / n), "est_attitude_max_deg": float(eacc[EA_ATT_MAX]),
            "est_position_rms_m": math.sqrt(eacc[EA_POS2] / n), "est_position_max_m": float(eacc[EA_POS_MAX]),
            "est_velocity_rms_m_s": math.sqrt(eacc[EA_VEL2] / n), "est_velocity_max_m_s": float(eacc[EA_VEL_MAX])}
