"""The estimator's log channels (ekf15), kept in one place: schemas and messages.

* ``/estimate/pose`` (``foxglove.PoseInFrame``, frame ``world``): the estimated pose, drawn in
  Foxglove's 3D panel beside the true ``body`` frame of ``/tf``;
* ``/estimate`` (``tiltsil.Estimate``): the estimate, its 1-sigma uncertainties (square roots of
  the covariance diagonal) and its errors against the truth;
* ``/estimate/innovations`` (``tiltsil.EstimateInnovations``): innovations, test ratios
  (EKF2's: > 1 rejected) and the fusion/rejection counters.

Every field is declared with its type and unit. Messages come from one estimate record row
(:mod:`autopilot.ekf_record`) at the record rate.
"""

from __future__ import annotations

import math

import numpy as np

from tiltsil.autopilot.ekf_record import (COUNTER_NAMES, ER_COUNT, ER_ERR_ATT, ER_ERR_POS, ER_ERR_VEL, ER_INNOV, ER_MODE, ER_PDIAG, ER_RATIO,
                                          ER_READY, ER_XN)
from tiltsil.frames import quat_to_euler

_NUMBER = {"anyOf": [{"type": "number"}, {"enum": ["nan", "inf", "-inf"]}]}


def _num(unit: str) -> dict:
    return {**_NUMBER, "description": unit}


def _vec3(unit: str) -> dict:
    return {"type": "array", "items": _NUMBER, "minItems": 3, "maxItems": 3, "description": unit}


def schemas(obj) -> dict:
    """topic -> JSON Schema (``obj``: the recorder's schema constructor ``_obj(title, description, required, **props)``)."""
    est = dict(
        quat_wxyz={"type": "array", "items": _NUMBER, "minItems": 4, "maxItems": 4, "description": "attitude quaternion [w,x,y,z] body FRD -> NED"},
        roll_deg=_num("deg (ZYX Euler of the quaternion, display only)"), pitch_deg=_num("deg"), yaw_deg=_num("deg"),
        position_ned_m=_vec3("m, NED"), velocity_ned_m_s=_vec3("m/s, NED"), gyro_bias_rad_s=_vec3("rad/s, FRD"),
        accel_bias_m_s2=_vec3("m/s^2, FRD"), baro_offset_m=_num("m (pressure altitude at p_D = 0)"),
        attitude_std_deg=_vec3("deg, 1-sigma of the body-frame rotation error"), velocity_std_m_s=_vec3("m/s, 1-sigma"),
        position_std_m=_vec3("m, 1-sigma"), gyro_bias_std_rad_s=_vec3("rad/s, 1-sigma"), accel_bias_std_m_s2=_vec3("m/s^2, 1-sigma"),
        baro_offset_std_m=_num("m, 1-sigma"), attitude_error_deg=_num("deg, rotation angle estimate -> truth"),
        position_error_m=_num("m, |p_est - p_true|"), velocity_error_m_s=_num("m/s, |v_est - v_true|"),
        ready={"type": "boolean", "description": "the filter's ready signal (pre-arm), no unit"},
        aligned={"type": "boolean", "description": "alignment done, the filter runs, no unit"},
    )
    inn = dict(
        gps_pos_m=_vec3("m, NED innovation z - h(x)"), gps_vel_m_s=_vec3("m/s, NED"), baro_m=_num("m"), heading_rad=_num("rad"),
        gps_pos_test_ratio=_vec3("1, innovation^2 / (gate^2 S); > 1 rejected"), gps_vel_test_ratio=_vec3("1"), baro_test_ratio=_num("1"),
        heading_test_ratio=_num("1"),
        counts={"type": "object", "description": "cumulative counts since the start (fusions, rejections, resets)",
                "properties": {k: {"type": "integer", "description": "count"} for k in COUNTER_NAMES}, "required": list(COUNTER_NAMES),
                "additionalProperties": False},
    )
    return {
        "/estimate": obj("tiltsil.Estimate", "The EKF's estimate, 1-sigma uncertainties and errors against the truth", tuple(est), **est),
        "/estimate/innovations": obj("tiltsil.EstimateInnovations", "EKF innovations, test ratios and counters", tuple(inn), **inn),
    }


#: the Foxglove well-known channel of the estimated pose
FOXGLOVE = {"/estimate/pose": "PoseInFrame"}


def _f(x: float):
    return x if math.isfinite(x) else ("nan" if math.isnan(x) else ("inf" if x > 0 else "-inf"))


def messages(ts: dict, er: np.ndarray) -> list[tuple[str, dict]]:
    """``[(topic, message)]`` of one estimate record row at Foxglove time ``ts``."""
    r = er.tolist()
    q = r[ER_XN:ER_XN + 4]
    p = r[ER_XN + 7:ER_XN + 10]
    sd = [math.sqrt(max(v, 0.0)) for v in r[ER_PDIAG:ER_PDIAG + 16]]
    eul = quat_to_euler(er[ER_XN:ER_XN + 4])
    d = 180.0 / math.pi
    from .flight_messages import estimate_message, estimate_pose_message, innovations_message

    pose = estimate_pose_message(ts, p, q)
    est = estimate_message(ts, q, [float(eul[0]) * d, float(eul[1]) * d, float(eul[2]) * d], p, r[ER_XN + 4:ER_XN + 7], r[ER_XN + 10:ER_XN + 13],
                           r[ER_XN + 13:ER_XN + 16], r[ER_XN + 16], [v * d for v in sd[0:3]], sd[3:6], sd[6:9], sd[9:12], sd[12:15], sd[15],
                           _f(r[ER_ERR_ATT]), _f(r[ER_ERR_POS]), _f(r[ER_ERR_VEL]), r[ER_READY] != 0.0, r[ER_MODE] != 0.0)
    i, k = ER_INNOV, ER_RATIO
    inn = innovations_message(ts, r[i:i + 3], r[i + 3:i + 6], r[i + 6], r[i + 7], r[k:k + 3], r[k + 3:k + 6], r[k + 6], r[k + 7],
                              [int(r[ER_COUNT + j]) for j in range(len(COUNTER_NAMES))])
    return [("/estimate/pose", pose), ("/estimate", est), ("/estimate/innovations", inn)]
