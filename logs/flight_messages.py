"""The in-process flight's record-rate and sensor-rate messages, and the compiled path that
writes a whole stretch of ticks of them at once.

The message layouts are the dict builders below (``*_message``): :class:`logs.flight_log.FlightLog`
fills them with a tick's values (the general path, one record tick at a time, e.g. a MAVLink
flight's recording), and :class:`StretchMessages` turns them into :mod:`logs.json_templates`
templates. :func:`stretch_values` computes, for the ticks of one stretch, the values of every
message in template order -- the same float64 operations as the dict path, so the messages are
byte for byte the same (tests/test_bulk_log.py) -- and :func:`logs.json_templates.assemble`
frames them as MCAP records.

Per tick ``j`` of a stretch the messages come in the dict path's order, each with the key
``10 j + phase`` (:data:`PH_SENSORS` ... :data:`PH_TELEMETRY`), so that a caller can put its
own messages (events, ``/envelope``, ``/gps``, ``/actuators``, ``/scene``: the ``PH_*`` phases
between) in the same place the per-tick path puts them.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from tiltsil.autopilot.ekf_record import ER_COUNT, ER_ERR_ATT, ER_ERR_POS, ER_ERR_VEL, ER_INNOV, ER_MODE, ER_PDIAG, ER_RATIO, ER_READY, ER_XN
from tiltsil.autopilot.ekf_record import COUNTER_NAMES
from tiltsil.frames import quat_to_euler
from tiltsil.vehicle_model import sensor_sampling as ss

from . import json_templates as jt
from .flight_data import SLICES

#: key phases of one tick (10 j + phase); the runner's own messages take the odd ones
PH_EVENTS, PH_MARGIN, PH_SENSORS, PH_GPS, PH_ESTIMATE, PH_ACTUATORS, PH_TICK, PH_SCENE, PH_TELEMETRY = range(9)
_DEG = 180.0 / math.pi


# ------------------------------------------------------------------ the layouts
def _xyz(v) -> dict:
    return {"x": v[0], "y": v[1], "z": v[2]}


def _xyzw(q_wxyz) -> dict:
    return {"x": q_wxyz[1], "y": q_wxyz[2], "z": q_wxyz[3], "w": q_wxyz[0]}


def tf_message(ts: dict, pos, quat, rotors: list) -> dict:
    """``/tf`` (``foxglove.FrameTransforms``): world -> body, then body -> rotor<i> for each
    ``(hub position, rotation [x, y, z, w])`` in ``rotors`` (empty: not re-sent)."""
    tf = [{"timestamp": ts, "parent_frame_id": "world", "child_frame_id": "body", "translation": _xyz(pos), "rotation": _xyzw(quat)}]
    for i, (hub, r) in enumerate(rotors):
        tf.append({"timestamp": ts, "parent_frame_id": "body", "child_frame_id": f"rotor{i + 1}", "translation": _xyz(hub),
                   "rotation": {"x": r[0], "y": r[1], "z": r[2], "w": r[3]}})
    return {"transforms": tf}


def setpoint_message(ts: dict, pos_sp, quat_sp) -> dict:
    """``/setpoint/pose`` (``foxglove.PoseInFrame``)."""
    return {"timestamp": ts, "frame_id": "world", "pose": {"position": _xyz(pos_sp), "orientation": _xyzw(quat_sp)}}


def rotors_message(ts, thrust_n, thrust_ratio, cmd_ratio, speed, speed_cmd, tilt_deg, tilt_cmd_deg, saturated, demand) -> dict:
    return {"timestamp": ts, "thrust_n": thrust_n, "thrust_ratio": thrust_ratio, "thrust_cmd_ratio": cmd_ratio, "speed_rad_s": speed,
            "speed_cmd_rad_s": speed_cmd, "tilt_deg": tilt_deg, "tilt_cmd_deg": tilt_cmd_deg, "saturated": saturated, "demand_ratio": demand}


def wrench_message(ts, requested, achieved, d_force, d_moment) -> dict:
    return {"timestamp": ts, "requested_frd": requested, "achieved_frd": achieved, "force_disturbance_ned": d_force,
            "moment_disturbance_frd": d_moment}


def attitude_message(ts, euler_deg, tilt_from_vertical_deg, attitude_error_deg, euler_ref_deg) -> dict:
    return {"timestamp": ts, "roll_deg": euler_deg[0], "pitch_deg": euler_deg[1], "yaw_deg": euler_deg[2],
            "tilt_from_vertical_deg": tilt_from_vertical_deg, "attitude_error_deg": attitude_error_deg,
            "roll_ref_deg": euler_ref_deg[0], "pitch_ref_deg": euler_ref_deg[1], "yaw_ref_deg": euler_ref_deg[2]}


def velocity_message(ts, v) -> dict:
    return {"timestamp": ts, "ned": _xyz(v)}


def telemetry_message(ts, t: int, row, columns=None) -> dict:
    """``/telemetry``: the first message also names the columns."""
    if columns is None:
        return {"timestamp": ts, "sim_time_us": t, "row": row}
    return {"timestamp": ts, "sim_time_us": t, "columns": columns, "row": row}


def imu_message(ts, accel, gyro) -> dict:
    return {"timestamp": ts, "accel_m_s2": accel, "gyro_rad_s": gyro}


def mag_message(ts, mag) -> dict:
    return {"timestamp": ts, "mag_gauss": mag}


def baro_message(ts, abs_pressure_hpa, pressure_alt_m, temperature_c) -> dict:
    return {"timestamp": ts, "abs_pressure_hpa": abs_pressure_hpa, "pressure_alt_m": pressure_alt_m, "temperature_c": temperature_c}


def estimate_pose_message(ts, p, q) -> dict:
    """``/estimate/pose`` (``foxglove.PoseInFrame``)."""
    return {"timestamp": ts, "frame_id": "world", "pose": {"position": _xyz(p), "orientation": _xyzw(q)}}


def estimate_message(ts, q, euler_deg, p, v, bg, ba, baro, att_std_deg, v_std, p_std, bg_std, ba_std, baro_std, err_att, err_pos, err_vel, ready,
                     aligned) -> dict:
    return {"timestamp": ts, "quat_wxyz": q, "roll_deg": euler_deg[0], "pitch_deg": euler_deg[1], "yaw_deg": euler_deg[2],
            "position_ned_m": p, "velocity_ned_m_s": v, "gyro_bias_rad_s": bg, "accel_bias_m_s2": ba, "baro_offset_m": baro,
            "attitude_std_deg": att_std_deg, "velocity_std_m_s": v_std, "position_std_m": p_std, "gyro_bias_std_rad_s": bg_std,
            "accel_bias_std_m_s2": ba_std, "baro_offset_std_m": baro_std, "attitude_error_deg": err_att, "position_error_m": err_pos,
            "velocity_error_m_s": err_vel, "ready": ready, "aligned": aligned}


def innovations_message(ts, gps_pos, gps_vel, baro, heading, r_pos, r_vel, r_baro, r_heading, counts) -> dict:
    return {"timestamp": ts, "gps_pos_m": gps_pos, "gps_vel_m_s": gps_vel, "baro_m": baro, "heading_rad": heading, "gps_pos_test_ratio": r_pos,
            "gps_vel_test_ratio": r_vel, "baro_test_ratio": r_baro, "heading_test_ratio": r_heading,
            "counts": dict(zip(COUNTER_NAMES, counts))}


# ------------------------------------------------------------------ templates
#: template ids, in :func:`_templates`' order
(T_IMU, T_MAG, T_BARO, T_EPOSE, T_EST, T_EINN, T_TF, T_TF_ROTORS, T_SETPOINT, T_ROTORS, T_WRENCH, T_ATT, T_VEL, T_TEL, T_TEL0) = range(15)
#: their topics (the channel of each template)
TOPICS = ("/sensors/imu", "/sensors/mag", "/sensors/baro", "/estimate/pose", "/estimate", "/estimate/innovations", "/tf", "/tf",
          "/setpoint/pose", "/rotors", "/wrench", "/attitude", "/velocity", "/telemetry", "/telemetry")
#: templates of Foxglove well-known channels: a message with a non-finite number is dropped
FOXGLOVE_T = (T_EPOSE, T_TF, T_TF_ROTORS, T_SETPOINT)


def templates(telemetry_columns: list) -> jt.TemplateSet:
    """The templates of :data:`TOPICS`, numbered ``T_*``."""
    F, I, B = jt.F, jt.I, jt.B
    ts = {"sec": I, "nsec": I}
    f3, f4, f6 = [F] * 3, [F] * 4, [F] * 6
    s = jt.TemplateSet()
    s.add(imu_message(ts, f3, f3))
    s.add(mag_message(ts, f3))
    s.add(baro_message(ts, F, F, F))
    s.add(estimate_pose_message(ts, f3, f4))
    s.add(estimate_message(ts, f4, f3, f3, f3, f3, f3, F, f3, f3, f3, f3, f3, F, F, F, F, B, B))
    s.add(innovations_message(ts, f3, f3, F, F, f3, f3, F, F, [I] * len(COUNTER_NAMES)))
    s.add(tf_message(ts, f3, f4, []))
    s.add(tf_message(ts, f3, f4, [(f3, f4)] * 4))
    s.add(setpoint_message(ts, f3, f4))
    s.add(rotors_message(ts, f4, f4, f4, f4, f4, f4, f4, f4, F))
    s.add(wrench_message(ts, f6, f6, f3, f3))
    s.add(attitude_message(ts, f3, F, F, f3))
    s.add(velocity_message(ts, f3))
    n = len(telemetry_columns)
    s.add(telemetry_message(ts, I, [F] * n))
    s.add(telemetry_message(ts, I, [F] * n, telemetry_columns))
    return s


# ------------------------------------------------------------------ the values kernel
_C = {f: SLICES[f].start for f in ("pos", "pos_sp", "vel", "euler", "euler_ref", "att_err", "thrust_ratio", "cmd_ratio", "tilt", "tilt_cmd",
                                   "speed", "wrench", "achieved", "d_force", "d_moment", "demand")}
#: row columns the kernel reads, in this order (passed in: numba's cache does not follow globals)
ROW_COLS = np.array([_C[f] for f in ("pos", "pos_sp", "vel", "euler", "euler_ref", "att_err", "thrust_ratio", "cmd_ratio", "tilt", "tilt_cmd",
                                     "speed", "wrench", "achieved", "d_force", "d_moment", "demand")], dtype=np.int64)
(RC_POS, RC_POS_SP, RC_VEL, RC_EUL, RC_EUL_REF, RC_ATT_ERR, RC_THR, RC_CMD, RC_TILT, RC_TILT_CMD, RC_SPEED, RC_WRENCH, RC_ACH, RC_DF, RC_DM,
 RC_DEMAND) = range(16)
# the kernel's parameters (int64 ``ip``): sensors-output, estimate-record and aux layouts
IP_SO = 0  # SO_HAS_IMU, SO_HAS_MAG, SO_HAS_BARO, SO_ACC, SO_GYRO, SO_MAG, SO_BARO_HPA (7)
IP_ER = 7  # ER_XN, ER_PDIAG, ER_INNOV, ER_RATIO, ER_COUNT, ER_READY, ER_MODE, ER_ERR_ATT, ER_ERR_POS, ER_ERR_VEL (10)
IP_AUX = 17  # AUX_QUAT, AUX_QSP, AUX_TILT, AUX_SPEED_CMD (4)
IP_NCOUNT = 21
NIP = 22
# tilt state (int64 ``tst``): [sent yet, sent at us]; tilts sent (float64 ``tsent``, 4)


def kernel_params(aux_offsets: tuple) -> np.ndarray:
    ip = np.zeros(NIP, dtype=np.int64)
    ip[IP_SO:IP_SO + 7] = (ss.SO_HAS_IMU, ss.SO_HAS_MAG, ss.SO_HAS_BARO, ss.SO_ACC, ss.SO_GYRO, ss.SO_MAG, ss.SO_BARO_HPA)
    ip[IP_ER:IP_ER + 10] = (ER_XN, ER_PDIAG, ER_INNOV, ER_RATIO, ER_COUNT, ER_READY, ER_MODE, ER_ERR_ATT, ER_ERR_POS, ER_ERR_VEL)
    ip[IP_AUX:IP_AUX + 4] = aux_offsets
    ip[IP_NCOUNT] = len(COUNTER_NAMES)
    return ip


@njit(cache=True)
def _msg(m_tid, m_ch, m_tns, m_key, nm, tid, chs, tns, key):
    m_tid[nm] = tid
    m_ch[nm] = chs[tid]
    m_tns[nm] = tns
    m_key[nm] = key
    return nm + 1


@njit(cache=True)
def _finite(V, a, b):
    for i in range(a, b):
        if not math.isfinite(V[i]):
            return False
    return True


@njit(cache=True)
def _stamp(IV, ni, sec, nsec):
    """A message's header stamp (sec, nsec) into ``IV[ni:ni + 2]``; returns the next ``ni``."""
    IV[ni] = sec
    IV[ni + 1] = nsec
    return ni + 2


@njit(cache=True)
def _pose(V, nv, p, ip, q, iq):
    """A pose into ``V[nv:nv + 7]``: position ``p[ip:ip + 3]``, then the quaternion ``q[iq:iq + 4]``
    (w, x, y, z: tiltsil's order) as x, y, z, w (Foxglove's); returns the next ``nv``."""
    for i in range(3):
        V[nv + i] = p[ip + i]
    V[nv + 3] = q[iq + 1]
    V[nv + 4] = q[iq + 2]
    V[nv + 5] = q[iq + 3]
    V[nv + 6] = q[iq]
    return nv + 7


@njit(cache=True, nogil=True)
def stretch_values(K, k0, t0, dt_us, epoch_ns, rec_every, sens_every, use_ekf, n_rec0, rows, aux, srows, erows, rc, telcols, fmax, sat_level,
                   resend_rad, hubs, axes, ip, tst, tsent, chs, V, IV, m_tid, m_ch, m_tns, m_key):
    """The messages of ticks ``k0 .. k0 + K - 1`` (tick ``j`` at sim time ``t0 + j dt_us``
    [us]; its FlightData row ``rows[j]``, aux numbers ``aux[j]``, sensor output ``srows[j]``,
    estimate record ``erows[j]``): per message its template, channel (``chs[template]``), log
    time [ns] and key (``m_*``); floats into ``V``, integers and booleans into ``IV``, in
    template order. A record tick (``k % rec_every == 0``; ``n_rec0`` of them before this
    stretch: the first /telemetry names its columns) gets the record-rate messages; the IMU is written at ``k % sens_every == 0``. ``tst``,
    ``tsent``: when and which tilts the body -> rotor transforms last carried (advanced).
    Returns (messages, floats, ints, Foxglove messages dropped for a non-finite number)."""
    nm = 0
    nv = 0
    ni = 0
    dropped = 0
    n_rec = n_rec0
    so_imu, so_mag, so_baro, so_acc, so_gyro, so_m, so_hpa = ip[0], ip[1], ip[2], ip[3], ip[4], ip[5], ip[6]
    e_xn, e_pd, e_inn, e_rat, e_cnt, e_rdy, e_mode, e_ea, e_ep, e_ev = ip[7], ip[8], ip[9], ip[10], ip[11], ip[12], ip[13], ip[14], ip[15], ip[16]
    a_q, a_qsp, a_tilt, a_scmd = ip[17], ip[18], ip[19], ip[20]
    ncount = ip[21]
    ntel = telcols.shape[0]
    d = 180.0 / math.pi
    for j in range(K):
        k = k0 + j
        t = t0 + j * dt_us
        tns = epoch_ns + t * 1000
        sec = tns // 1_000_000_000
        nsec = tns % 1_000_000_000
        so = srows[j]
        key = 10 * j
        # ---- sensors (FlightLog.sensors: imu, mag, baro)
        if k % sens_every == 0 and so[so_imu] != 0.0:
            ni = _stamp(IV, ni, sec, nsec)
            for i in range(3):
                V[nv + i] = so[so_acc + i]
                V[nv + 3 + i] = so[so_gyro + i]
            nv += 6
            nm = _msg(m_tid, m_ch, m_tns, m_key, nm, 0, chs, tns, key + 2)
        if so[so_mag] != 0.0:
            ni = _stamp(IV, ni, sec, nsec)
            for i in range(3):
                V[nv + i] = so[so_m + i]
            nv += 3
            nm = _msg(m_tid, m_ch, m_tns, m_key, nm, 1, chs, tns, key + 2)
        if so[so_baro] != 0.0:
            ni = _stamp(IV, ni, sec, nsec)
            for i in range(3):
                V[nv + i] = so[so_hpa + i]
            nv += 3
            nm = _msg(m_tid, m_ch, m_tns, m_key, nm, 2, chs, tns, key + 2)
        if k % rec_every != 0:
            continue
        r = rows[j]
        a = aux[j]
        # ---- estimate (logs.estimate_channels.messages)
        if use_ekf:
            er = erows[j]
            v0, i0 = nv, ni
            ni = _stamp(IV, ni, sec, nsec)
            nv = _pose(V, nv, er, e_xn + 7, er, e_xn)
            if _finite(V, v0, nv):
                nm = _msg(m_tid, m_ch, m_tns, m_key, nm, 3, chs, tns, key + 4)
            else:
                nv, ni = v0, i0
                dropped += 1
            ni = _stamp(IV, ni, sec, nsec)
            for i in range(4):
                V[nv + i] = er[e_xn + i]
            eul = quat_to_euler(er[e_xn:e_xn + 4])
            V[nv + 4] = eul[0] * d
            V[nv + 5] = eul[1] * d
            V[nv + 6] = eul[2] * d
            nv += 7
            for i in range(3):
                V[nv + i] = er[e_xn + 7 + i]  # p
                V[nv + 3 + i] = er[e_xn + 4 + i]  # v
                V[nv + 6 + i] = er[e_xn + 10 + i]  # b_g
                V[nv + 9 + i] = er[e_xn + 13 + i]  # b_a
            V[nv + 12] = er[e_xn + 16]
            nv += 13
            for i in range(16):
                x = er[e_pd + i]
                sd = math.sqrt(0.0 if 0.0 > x else x)  # math.sqrt(max(x, 0.0))
                V[nv + i] = sd * d if i < 3 else sd
            nv += 16
            V[nv] = er[e_ea]
            V[nv + 1] = er[e_ep]
            V[nv + 2] = er[e_ev]
            nv += 3
            IV[ni] = 1 if er[e_rdy] != 0.0 else 0
            IV[ni + 1] = 1 if er[e_mode] != 0.0 else 0
            ni += 2
            nm = _msg(m_tid, m_ch, m_tns, m_key, nm, 4, chs, tns, key + 4)
            ni = _stamp(IV, ni, sec, nsec)
            for i in range(8):
                V[nv + i] = er[e_inn + i]
                V[nv + 8 + i] = er[e_rat + i]
            nv += 16
            for i in range(ncount):
                IV[ni + i] = int(er[e_cnt + i])
            ni += ncount
            nm = _msg(m_tid, m_ch, m_tns, m_key, nm, 5, chs, tns, key + 4)
        # ---- /tf (world -> body; body -> rotor<i> when a tilt moved or a second passed)
        resend = tst[0] == 0 or t - tst[1] >= 1_000_000
        if not resend:
            dmax = abs(a[a_tilt] - tsent[0])
            for i in range(1, 4):
                di = abs(a[a_tilt + i] - tsent[i])
                if di > dmax:
                    dmax = di
            resend = dmax > resend_rad
        v0, i0 = nv, ni
        ni = _stamp(IV, ni, sec, nsec)
        nv = _pose(V, nv, r, rc[RC_POS], a, a_q)
        if resend:
            tst[0] = 1
            tst[1] = t
            for i in range(4):
                tsent[i] = a[a_tilt + i]
                ni = _stamp(IV, ni, sec, nsec)
                al = a[a_tilt + i]
                s = math.sin(0.5 * al)
                for c in range(3):
                    V[nv + c] = hubs[i, c]
                    V[nv + 3 + c] = s * axes[i, c]
                V[nv + 6] = math.cos(0.5 * al)
                nv += 7
        if _finite(V, v0, nv):
            nm = _msg(m_tid, m_ch, m_tns, m_key, nm, 7 if resend else 6, chs, tns, key + 6)
        else:
            nv, ni = v0, i0
            dropped += 1
        # ---- /setpoint/pose (none before the mission sets one)
        p0 = r[rc[RC_POS_SP]]
        if p0 == p0:
            v0, i0 = nv, ni
            ni = _stamp(IV, ni, sec, nsec)
            nv = _pose(V, nv, r, rc[RC_POS_SP], a, a_qsp)
            if _finite(V, v0, nv):
                nm = _msg(m_tid, m_ch, m_tns, m_key, nm, 8, chs, tns, key + 6)
            else:
                nv, ni = v0, i0
                dropped += 1
        # ---- /rotors
        ni = _stamp(IV, ni, sec, nsec)
        for i in range(4):
            thr = r[rc[RC_THR] + i]
            cmd = r[rc[RC_CMD] + i]
            V[nv + i] = thr * fmax
            V[nv + 4 + i] = thr
            V[nv + 8 + i] = cmd
            V[nv + 12 + i] = r[rc[RC_SPEED] + i]
            V[nv + 16 + i] = a[a_scmd + i]
            V[nv + 20 + i] = r[rc[RC_TILT] + i]
            V[nv + 24 + i] = r[rc[RC_TILT_CMD] + i]
            V[nv + 28 + i] = 1.0 if cmd >= sat_level else 0.0
        V[nv + 32] = r[rc[RC_DEMAND]]
        nv += 33
        nm = _msg(m_tid, m_ch, m_tns, m_key, nm, 9, chs, tns, key + 6)
        # ---- /wrench
        ni = _stamp(IV, ni, sec, nsec)
        for i in range(6):
            V[nv + i] = r[rc[RC_WRENCH] + i]
            V[nv + 6 + i] = r[rc[RC_ACH] + i]
        for i in range(3):
            V[nv + 12 + i] = r[rc[RC_DF] + i]
            V[nv + 15 + i] = r[rc[RC_DM] + i]
        nv += 18
        nm = _msg(m_tid, m_ch, m_tns, m_key, nm, 10, chs, tns, key + 6)
        # ---- /attitude
        ni = _stamp(IV, ni, sec, nsec)
        for i in range(3):
            V[nv + i] = r[rc[RC_EUL] + i] * d
        q1 = a[a_q + 1]
        q2 = a[a_q + 2]
        c33 = 1.0 - 2.0 * (q1 * q1 + q2 * q2)
        c = c33 if c33 < 1.0 else 1.0  # max(-1.0, min(1.0, c33)), Python's NaN semantics
        c = c if c > -1.0 else -1.0
        V[nv + 3] = math.degrees(math.acos(c))
        V[nv + 4] = r[rc[RC_ATT_ERR]]
        for i in range(3):
            V[nv + 5 + i] = r[rc[RC_EUL_REF] + i] * d
        nv += 8
        nm = _msg(m_tid, m_ch, m_tns, m_key, nm, 11, chs, tns, key + 6)
        # ---- /velocity
        ni = _stamp(IV, ni, sec, nsec)
        for i in range(3):
            V[nv + i] = r[rc[RC_VEL] + i]
        nv += 3
        nm = _msg(m_tid, m_ch, m_tns, m_key, nm, 12, chs, tns, key + 6)
        # ---- /telemetry (the first one also names the columns)
        IV[ni] = sec
        IV[ni + 1] = nsec
        IV[ni + 2] = t
        ni += 3
        for i in range(ntel):
            V[nv + i] = r[telcols[i]]
        nv += ntel
        nm = _msg(m_tid, m_ch, m_tns, m_key, nm, 13 if n_rec > 0 else 14, chs, tns, key + 8)
        n_rec += 1
    return nm, nv, ni, dropped
