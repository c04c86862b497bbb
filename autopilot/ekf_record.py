"""Layout of the estimate record: one flat float64 row per instant of what the EKF holds
(written by :func:`missions.sense_estimate.sense_and_estimate`, read by the log's estimate
channels, :mod:`logs.estimate_channels`, and by ``tiltsil replay --estimate``)."""

from __future__ import annotations

ER_XN = 0  # (17) q [w,x,y,z] body->NED, v [m/s NED], p [m NED], b_g [rad/s FRD], b_a [m/s^2 FRD], baro offset [m] (autopilot.ekf X_*)
ER_PDIAG = 17  # (16) diagonal of P: dtheta [rad^2], dv, dp, db_g, db_a, db (autopilot.ekf E_*)
ER_INNOV = 33  # (8) innovations: GPS pos N,E,D [m], GPS vel N,E,D [m/s], baro [m], heading [rad]
ER_RATIO = 41  # (8) their test ratios (same order; > 1: rejected)
ER_COUNT = 49  # (8) counters, autopilot.ekf_setup.COUNTERS order
ER_READY, ER_MODE = 57, 58  # 1 = ready; 0 = aligning, 1 = running
ER_ERR_ATT, ER_ERR_POS, ER_ERR_VEL = 59, 60, 61  # |estimate - truth|: deg, m, m/s (NaN without a truth)
NER = 62

#: the EKF's counters, in the order of their status entries (autopilot.ekf ES_N_GPS ...) and of ER_COUNT
COUNTER_NAMES = ("gps_fused", "baro_fused", "mag_fused", "gps_pos_rejected", "gps_vel_rejected", "baro_rejected", "mag_rejected", "gps_resets")
