"""The record of a MAVLink flight: one row of :data:`tiltsil.logs.flight_data.FIELDS` per telemetry
sample, the envelope margin at 10 Hz while airborne, and the MCAP in ``tiltsil fly``'s layout.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from tiltsil.clock import s_to_us
from tiltsil.frames import quat_angle, quat_to_euler

from tiltsil.logs.flight_data import SAT_LEVEL, SLICES, FlightData


#: an autopilot setpoint older than this (telemetry time) is not shown as the current one [us]
TARGET_MAX_AGE_US = 1_000_000
#: POSITION_TARGET_LOCAL_NED type_mask bits 0-2: x, y, z to be ignored (velocity/acceleration control)
_POS_IGNORED = 0b111


def _targets_into(r: np.ndarray, targets: dict, t_us: int) -> None:
    """The ``ap_pos_sp`` / ``ap_euler_sp`` columns from the autopilot's target messages (NaN when
    absent, stale, or, for the position, flagged ignored in its type_mask)."""
    S = SLICES
    p = targets.get("POSITION_TARGET_LOCAL_NED")
    if p is not None and t_us - int(p.get("_rx_us", 0)) <= TARGET_MAX_AGE_US and not (int(p.get("type_mask", 0)) & _POS_IGNORED) == _POS_IGNORED:
        r[S["ap_pos_sp"]] = [float(p.get(k, math.nan)) for k in ("x", "y", "z")]
    a = targets.get("ATTITUDE_TARGET")
    if a is not None and t_us - int(a.get("_rx_us", 0)) <= TARGET_MAX_AGE_US:
        q = np.asarray(a.get("q", [math.nan] * 4), dtype=float)
        n = float(np.linalg.norm(q)) if np.all(np.isfinite(q)) else 0.0
        if n > 0.5:
            r[S["ap_euler_sp"]] = quat_to_euler(q / n)


class MavlinkRecording:
    """Rows + MCAP in tiltsil fly's layout, written the way the in-process runner writes them:
    through ``logs.flight_log.FlightLog`` where the package has it, else through
    :class:`logs.recorder.McapRecorder` with the runner's own message builders."""

    def __init__(self, mission, out_dir: Path | None, pre, record: bool = True):
        from . import runner as R

        self.R = R
        self.mission = mission
        cfg = mission.vehicle
        self.data = FlightData(capacity=4096)
        self.fmax = cfg.max_thrust_n
        self.rec_period_us = s_to_us(1.0 / mission.rates.record_hz)
        self.next_rec = 0
        self.next_margin = 0
        self._margin_rows: list[int] = []  # rows handed to the margin batch (last_margin)
        self._margin_last = float("nan")
        self.log = None
        self.rec = None
        from tiltsil.vehicle_model.rotor_geometry import geometry_from_config

        geom = geometry_from_config(cfg)
        if record and out_dir is not None:
            path = Path(out_dir) / f"{mission.name}.mcap"
            try:
                from tiltsil.logs.flight_log import FlightLog
            except ImportError:
                FlightLog = None
            if FlightLog is not None:
                # the log's epoch: the wall clock at the start (the vehicle's time runs from its boot)
                self.log = FlightLog(path, mission, geom, epoch_us=int(time.time() * 1e6), control_period_us=self.rec_period_us,
                                     record_every=1)
                self.rec = self.log
            else:
                from tiltsil.logs.recorder import McapRecorder

                self.rec = McapRecorder(path)
                self.rec.write("/mission", 0, R._mission_msg(mission))
                self.frames = R._RotorFrames(geom)
            self.rec.write("/preflight", 0, pre.to_dict())
        self.margins = R._MarginBatch(cfg, self.data, self.rec)

    def row(self, tel, info, act, airborne: bool, att_window: bool, pos_window: bool, targets: dict | None = None) -> np.ndarray:
        """The row of this telemetry sample; ``targets``: the autopilot's newest
        ATTITUDE_TARGET / POSITION_TARGET_LOCAL_NED fields (:attr:`MavsdkLink.targets`), kept
        in the ``ap_*`` columns while no older than :data:`TARGET_MAX_AGE_US`."""
        S = SLICES
        r = self.data.row()
        _targets_into(r, targets or {}, tel.time_us)
        sp = info.setpoint
        t = tel.time_us
        r[S["t"]] = t * 1e-6
        r[S["pos"]] = tel.position_ned
        r[S["pos_sp"]] = sp.position_ned
        r[S["vel"]] = tel.velocity_ned
        r[S["euler"]] = quat_to_euler(tel.quat)
        r[S["euler_ref"]] = info.euler_ref_rad
        r[S["att_err"]] = math.degrees(quat_angle(tel.quat, sp.quat))
        r[S["pos_err"]] = float(np.linalg.norm(np.asarray(sp.position_ned) - tel.position_ned))
        thr, tilt, speed = act if act is not None else (np.full(4, np.nan),) * 3
        r[S["thrust_ratio"]] = thr
        r[S["cmd_ratio"]] = thr
        r[S["tilt"]] = np.degrees(tilt)
        r[S["tilt_cmd"]] = np.degrees(tilt)
        r[S["speed"]] = speed
        r[S["saturated"]] = 1.0 if act is not None and np.nanmax(thr) >= SAT_LEVEL else 0.0
        r[S["att_window"]] = 1.0 if att_window else 0.0
        r[S["pos_window"]] = 1.0 if pos_window else 0.0
        r[S["airborne"]] = 1.0 if airborne else 0.0
        r[S["step"]] = info.step_index
        if airborne and t >= self.next_margin:
            self.next_margin = t + 100_000  # 10 Hz, as tiltsil fly
            self.margins.add(self.data.n - 1, t, float(r[S["euler"].start]), float(r[S["euler"].start + 1]))
            self._margin_rows.append(self.data.n - 1)
        if self.log is not None and t >= self.next_rec:
            self.next_rec = t + self.rec_period_us
            tl = np.nan_to_num(tilt)
            self.log.command(t, speed, tl)
            self.log.tick(t, np.asarray(tel.position_ned, float), np.asarray(tel.quat, float), np.asarray(tel.velocity_ned, float), tl,
                          np.asarray(sp.quat, float), r, speed, info.step_kind)
        elif self.rec is not None and t >= self.next_rec:
            self.next_rec = t + self.rec_period_us
            st = SimpleNamespace(quat=np.asarray(tel.quat, float), position_ned=np.asarray(tel.position_ned, float),
                                 tilt_rad=np.nan_to_num(tilt))
            out = SimpleNamespace(motor_speed_rad_s=speed)
            self.R._record_tick(self.rec, t, st, info, out, None, r, self.frames, self.fmax)
        return r

    def event(self, ev) -> None:
        if self.log is not None:
            self.log.event(ev)
        elif self.rec is not None:
            self.rec.write("/mission/events", ev.time_us, ev.as_dict())

    def last_margin(self) -> float:
        """The newest margin solved so far (NaN before the first). Only the rows handed to the
        margin batch ever get one, in row order: the newest of them with a value, looked up from
        the end of that list (the rows still pending), not by scanning the whole column every
        sample as before (which grew with the flight)."""
        rows, raw, c = self._margin_rows, self.data.raw, SLICES["margin"].start
        for k in range(len(rows) - 1, -1, -1):
            v = raw[rows[k], c]
            if v == v:  # not NaN
                self._margin_last = float(v)
                del rows[:k]  # older rows cannot be newer than this one
                break
        return self._margin_last

    def finish(self, status: str, detail: str, summary: dict | None, t_us: int) -> Path | None:
        try:
            self.margins.flush()
        except Exception:  # the flight's result stands without the last margin batch
            pass
        if self.rec is None:
            return None
        if summary is not None:
            self.rec.write("/summary", t_us, summary)
        return self.rec.close(status, detail)
