"""Estimation errors of a flight: ``tiltsil replay --estimate LOG``.

* ``LOG.tlog`` (the bridge's ``--record-sensors`` record, :mod:`bridge.sensor_record`): tiltsil's
  EKF (:class:`autopilot.estimate.Estimator`, mode ``ekf``) runs offline on the HIL_SENSOR /
  HIL_GPS stream PX4 was sent, and is compared with the recorded truth (HIL_STATE_QUATERNION),
  in NED about the filter's origin (its first 3-D fix). With ``ulog=`` (PX4's ULog of the same
  flight), PX4 EKF2's ``vehicle_attitude`` and ``vehicle_local_position`` are compared with the
  same truth (in NED about EKF2's own origin ``ref_lat/ref_lon/ref_alt``; PX4's lockstep clock is
  the HIL_SENSOR time, so ULog timestamps are sim time).
* ``LOG.mcap`` of ``tiltsil fly``: the in-flight estimate's errors logged on ``/estimate``.

Figures (after the filter is ready; with ``airborne_only``, from the instant the vehicle is 0.3 m
above where it stood to its first touchdown (0.05 m) -- for both filters; the simulator's
ground contact is a hard stop, a bounce an IMU can clip on, which is no estimation test):
RMS and max of the attitude error angle [deg], the position and velocity error norms [m,
m/s]; for tiltsil's EKF also the NEES of (attitude, velocity, position) (mean, and the
fraction of samples within the 95 % chi-square(9) interval) and the mean NIS per sensor (a
consistent filter: the measurement dimension, 1 per scalar fusion).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from tiltsil.errors import TiltsilError
from tiltsil.frames import quat_angle


def _stats(att_deg, pos_m, vel_m_s) -> dict:
    a, p, v = (np.asarray(x, dtype=float) for x in (att_deg, pos_m, vel_m_s))
    if a.size == 0:
        return {"samples": 0}

    def rms(x):
        return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")

    return {"samples": int(a.size), "attitude_rms_deg": rms(a), "attitude_max_deg": float(a.max()), "position_rms_m": rms(p),
            "position_max_m": float(p.max()), "velocity_rms_m_s": rms(v) if v.size else float("nan"),
            "velocity_max_m_s": float(v.max()) if v.size else float("nan")}


def _att_error_vec(q_est, q_true) -> np.ndarray:
    """Body-frame rotation error dtheta with q_true = q_est (x) Exp(dtheta)."""
    w0, x0, y0, z0 = q_est
    w1, x1, y1, z1 = q_true
    # conj(q_est) (x) q_true
    w = w0 * w1 + x0 * x1 + y0 * y1 + z0 * z1
    x = w0 * x1 - x0 * w1 - y0 * z1 + z0 * y1
    y = w0 * y1 + x0 * z1 - y0 * w1 - z0 * x1
    z = w0 * z1 - x0 * y1 + y0 * x1 - z0 * w1
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-15:
        return np.zeros(3)
    a = 2.0 * math.atan2(s, w) / s
    return np.array([a * x, a * y, a * z])


def check_tlog(path: str | Path, cfg, ulog: str | Path | None = None, airborne_only: bool = True) -> dict:
    """Run tiltsil's EKF on a bridge sensor record and compare (see the module docstring)."""
    from pymavlink import mavutil
    from scipy.stats import chi2

    from tiltsil.autopilot import ekf as K
    from tiltsil.autopilot.estimate import Estimator

    path = Path(path)
    if not path.is_file():
        raise TiltsilError(f"replay --estimate: {path}: no such file")
    conn = mavutil.mavlink_connection(str(path), dialect="common", notimestamps=False)
    est = Estimator(mode="ekf", cfg=cfg)
    truth_t: list = []
    truth_q: list = []
    truth_lla: list = []
    truth_v: list = []
    rows = []  # t, att err deg, pos err, vel err, nees
    nis = {"gps_pos": [], "gps_vel": [], "baro": [], "heading": []}
    last_counts = None
    n_msgs = 0
    z_ground = None  # the truth's D where the filter became ready (on the ground)
    while True:
        m = conn.recv_match(type=["HIL_SENSOR", "HIL_GPS", "HIL_STATE_QUATERNION"], blocking=False)
        if m is None:
            break
        n_msgs += 1
        typ = m.get_type()
        if typ == "HIL_STATE_QUATERNION":
            truth_t.append(int(m.time_usec))
            truth_q.append(np.array(m.attitude_quaternion, dtype=float))
            truth_lla.append((m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3))
            truth_v.append((m.vx * 0.01, m.vy * 0.01, m.vz * 0.01))
            est.on_hil_state_quaternion(m, armed=False)
            tr = est.truth
            f = est.ekf
            if tr is None or f is None or not f.ready:
                continue
            if z_ground is None:
                z_ground = float(tr.position_ned[2])
            height = z_ground - float(tr.position_ned[2])
            q, p, v = f.quat, f.position_ned, f.velocity_ned
            dth = _att_error_vec(q, tr.quat)
            e = np.concatenate([dth, tr.velocity_ned - v, tr.position_ned - p])
            try:
                nees = float(e @ np.linalg.solve(f.P[:9, :9], e))
            except np.linalg.LinAlgError:
                nees = float("nan")
            rows.append((int(m.time_usec), math.degrees(quat_angle(q, tr.quat)), float(np.linalg.norm(e[6:9])), float(np.linalg.norm(e[3:6])), nees,
                         height))
        elif typ == "HIL_GPS":
            est.on_hil_gps(m)
        else:
            est.on_hil_sensor(m, armed=False)
            f = est.ekf
            if f is None or not f.ready:
                continue
            c = f.counts()
            es, ep = f.es, f.ep
            g2p, g2v, g2b, g2m = (ep[i] ** 2 for i in (K.EP_GATE_GPS_P, K.EP_GATE_GPS_V, K.EP_GATE_BARO, K.EP_GATE_MAG))
            if last_counts is not None:  # a fusion or a rejection happened: its NIS = test ratio * gate^2
                if c["gps_fused"] + c["gps_pos_rejected"] > last_counts["gps_fused"] + last_counts["gps_pos_rejected"]:
                    nis["gps_pos"].extend((es[K.ES_TR_GPS_P:K.ES_TR_GPS_P + 3] * g2p).tolist())
                    nis["gps_vel"].extend((es[K.ES_TR_GPS_V:K.ES_TR_GPS_V + 3] * g2v).tolist())
                if c["baro_fused"] + c["baro_rejected"] > last_counts["baro_fused"] + last_counts["baro_rejected"]:
                    nis["baro"].append(float(es[K.ES_TR_BARO]) * g2b)
                if c["mag_fused"] + c["mag_rejected"] > last_counts["mag_fused"] + last_counts["mag_rejected"]:
                    nis["heading"].append(float(es[K.ES_TR_MAG]) * g2m)
            last_counts = c
    if n_msgs == 0 or est.ekf is None:
        raise TiltsilError(f"replay --estimate: {path}: no HIL_SENSOR/HIL_GPS stream with a 3-D fix in it")
    r = np.array(rows) if rows else np.zeros((0, 6))
    if airborne_only and len(r):  # from 0.3 m above the ground to the first touchdown (0.05 m)
        up = np.nonzero(r[:, 5] > 0.3)[0]
        if up.size:
            down = np.nonzero(r[up[0]:, 5] < 0.05)[0]
            r = r[up[0]:up[0] + down[0]] if down.size else r[up[0]:]
        else:
            r = r[:0]
    lo, hi = chi2.ppf(0.025, 9), chi2.ppf(0.975, 9)
    tiltsil = _stats(r[:, 1], r[:, 2], r[:, 3])
    nees = r[:, 4][np.isfinite(r[:, 4])]
    tiltsil.update({"nees_mean": float(nees.mean()) if nees.size else float("nan"), "nees_dim": 9,
                    "nees_in_95pct": float(np.mean((nees >= lo) & (nees <= hi))) if nees.size else float("nan"),
                    "nis_mean": {k: (float(np.mean(v)) if v else float("nan")) for k, v in nis.items()}, "nis_dim": 1,
                    "counts": est.ekf.counts()})
    out = {"source": "tiltsil-bridge-tlog", "log": str(path), "estimator": "tiltsil ekf (offline, same stream)",
           "origin": est.origin, "tiltsil": tiltsil, "flight_s": (r[-1, 0] - r[0, 0]) * 1e-6 if len(r) else 0.0}
    if ulog is not None:
        tt = np.array(truth_t, dtype=float)
        out["px4_ekf2"] = _compare_ulog(ulog, tt, np.array(truth_q), truth_lla, np.array(truth_v),
                                        (r[0, 0], r[-1, 0]) if len(r) else None)
        px = out["px4_ekf2"]
        if px.get("samples"):
            out["ratio_tiltsil_to_px4"] = {k: tiltsil[k] / px[k] for k in ("attitude_rms_deg", "position_rms_m", "velocity_rms_m_s")
                                           if px.get(k)}
    return out


def _compare_ulog(ulog, tt, tq, tlla, tv, window) -> dict:
    """PX4 EKF2's estimate (``vehicle_attitude``, ``vehicle_local_position``) against the
    truth, at the ULog samples inside ``window`` (the sim-time span tiltsil's figures cover)."""
    from pyulog import ULog

    from tiltsil.vehicle_model.geodesy import LocalFrame

    u = ULog(str(ulog), ["vehicle_attitude", "vehicle_local_position"])
    data = {d.name: d.data for d in u.data_list if d.multi_id == 0}
    if "vehicle_attitude" not in data or "vehicle_local_position" not in data:
        raise TiltsilError(f"replay --estimate --ulog {ulog}: no vehicle_attitude / vehicle_local_position in the log")
    att = data["vehicle_attitude"]
    lp = data["vehicle_local_position"]
    if tt.size == 0:
        return {"samples": 0}
    lo, hi = (tt[0], tt[-1]) if window is None else window

    def nearest(ts):
        i = np.clip(np.searchsorted(tt, ts), 1, tt.size - 1)
        return np.where(np.abs(tt[i - 1] - ts) <= np.abs(tt[i] - ts), i - 1, i)

    ta = att["timestamp"].astype(float)
    m = (ta >= lo) & (ta <= hi)
    idx = nearest(ta[m])
    qa = np.stack([att[f"q[{k}]"][m] for k in range(4)], axis=1)
    att_err = np.array([math.degrees(quat_angle(qa[j].astype(float), tq[i])) for j, i in enumerate(idx)])
    tp = lp["timestamp"].astype(float)
    mp = (tp >= lo) & (tp <= hi) & (lp["xy_valid"] > 0) & (lp["z_valid"] > 0)
    j0 = np.argmax(mp) if mp.any() else 0
    frame = LocalFrame(float(lp["ref_lat"][j0]), float(lp["ref_lon"][j0]), float(lp["ref_alt"][j0]))
    idx = nearest(tp[mp])
    pos_err, vel_err = [], []
    for j, i in zip(np.nonzero(mp)[0], idx):
        n, e, d = frame.to_ned(*tlla[i])
        pos_err.append(math.sqrt((lp["x"][j] - n) ** 2 + (lp["y"][j] - e) ** 2 + (lp["z"][j] - d) ** 2))
        vel_err.append(math.sqrt((lp["vx"][j] - tv[i][0]) ** 2 + (lp["vy"][j] - tv[i][1]) ** 2 + (lp["vz"][j] - tv[i][2]) ** 2))
    out = _stats(att_err, np.array(pos_err), np.array(vel_err))
    out["position_samples"] = len(pos_err)
    return out


def check_mcap(path: str | Path) -> dict:
    """The in-flight estimate's errors logged on ``/estimate`` by ``tiltsil fly``."""
    import orjson
    from mcap.reader import make_reader

    att, pos, vel = [], [], []
    counts = None
    with open(path, "rb") as fh:
        for _, ch, msg in make_reader(fh).iter_messages(topics=["/estimate", "/estimate/innovations"]):
            d = orjson.loads(msg.data)
            if ch.topic == "/estimate/innovations":
                counts = d.get("counts")
                continue
            if not d.get("ready"):
                continue
            att.append(float(d["attitude_error_deg"]))
            pos.append(float(d["position_error_m"]))
            vel.append(float(d["velocity_error_m_s"]))
    if not att:
        raise TiltsilError(f"replay --estimate: {path}: no /estimate messages (a flight with estimator = \"truth\"?)")
    out = {"source": "tiltsil-mcap", "log": str(path), "estimator": "tiltsil ekf (in flight)",
           "tiltsil": {**_stats(np.array(att), np.array(pos), np.array(vel)), "counts": counts}}
    return out
