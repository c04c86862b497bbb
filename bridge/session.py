"""The simulator side of PX4's simulator-MAVLink protocol as a pure state machine.

:class:`LockstepSession` is fed bytes from the peer (PX4), bytes from ground stations (HITL
forwarding) and the passing of wall time; it returns the bytes to send. It owns no sockets,
threads or clocks -- the transports in :mod:`bridge.sitl` and :mod:`bridge.hitl` are thin
loops around it -- and no physics: it drives the injected ``physics`` (``time_us``, ``state``,
``command()``, ``advance()``) and ``sensors`` (``sample(state)``) objects.

Rules (PX4 v1.15 ``SimulatorMavlink``, see docs/bridge.md):

* Every interval (4000 us of sim time, 250 Hz) the session sends one ``HIL_SENSOR`` (id 0) with
  ``time_usec`` = sim time, plus ``HIL_GPS`` whenever the sensor suite has a new GPS sample,
  ``HIL_STATE_QUATERNION`` every interval once the peer asked for it with
  ``COMMAND_LONG SET_MESSAGE_INTERVAL(param1=115)`` (SITL only), and a ``HEARTBEAT`` every
  second of sim time (and one at connect).
* SITL, before the first ``HIL_ACTUATOR_CONTROLS`` with the lockstep flag: *free-run* --
  sensors are sent paced by the wall clock (``speed_factor``; 0 free-runs at real time, as PX4
  boots in wall time) and physics advances with the motors off. From then on: *lockstep* --
  each valid actuator message advances exactly one interval and releases the next
  ``HIL_SENSOR`` (paced to ``speed_factor`` x real time; 0 = as soon as the peer answers).
* Bounded wait: if no valid answer arrives within ``timeout_s`` of wall time after a
  ``HIL_SENSOR`` was sent, the timeout is counted and logged (rate-limited) and the very same
  ``HIL_SENSOR`` (same ``time_usec``) is sent again; sim time never moves except by whole
  intervals on valid answers. PX4 stamps its answer with the time of the last HIL_SENSOR it
  received; an answer stamped with the time of an *earlier* HIL_SENSOR (one sent during
  free-run, or a re-sent one answered twice) is stale and ignored, so exactly one interval
  is simulated per HIL_SENSOR. Any other stamp (0, the future, the far past) is counted and
  logged (``answer_time_mismatch``) and still steps: peers that do not echo sensor time are
  answered 1:1.
* Bad input never steps the physics: unparsable bytes, bad CRCs, truncated frames and actuator messages with NaN/inf/out-of-range controls are counted by kind
  (:class:`~bridge.faults.FaultLog`) and ignored; a rejected actuator message is not an answer.
* HITL: no lockstep, no HIL_STATE_QUATERNION. Heartbeats every 0.1 s until the board sends
  anything, then physics runs in real time (one interval per 4 ms of wall time) using the
  latest valid actuator command; a tick late by more than one interval steps the physics
  through every missed interval but sends only the newest HIL_SENSOR (PX4 stamps samples at
  reception: a burst would repeat one stamp), counted as ``sensors_coalesced``; more than
  0.5 s behind, the pacing re-anchors (logged once); every other message is forwarded to the ground stations
  (``to_gcs``) and their messages to the board -- also frames of ids outside the dialect
  (PX4's EVENT, CURRENT_MODE, ...), passed on byte for byte and counted by id
  (``unknown_ids``), never as faults.
"""

from __future__ import annotations

import math
import os
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from tiltsil.config import VehicleConfig
from tiltsil.vehicle_model.geodesy import home_from_config, local_frame, ned_to_geodetic

from . import messages
from .actuators import LOCKSTEP_FLAG, ActuatorCommand, BadControls, decode_controls, idle_command
from .faults import FaultLog, stderr_log
from .mavlink_io import BadFrame, Encoder, Parser, UnknownFrame

INTERVAL_US = 4000  # one HIL_SENSOR per 4 ms of sim time (PX4 IMU_INTEG_RATE 250)
HEARTBEAT_PERIOD_US = 1_000_000
HITL_HEARTBEAT_PERIOD_S = 0.1  # until the board answers
MSG_ID_HIL_STATE_QUATERNION = mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
BEHIND_REANCHOR_S = 0.5  # pacing gives up catching up beyond this lag (re-anchors, logs once)


@dataclass
class SessionOptions:
    hitl: bool = False
    speed_factor: float = 1.0  # 1 = real time, 0 = as fast as the peer answers (lockstep)
    timeout_s: float = 0.1  # bounded lockstep wait (wall)
    interval_us: int = INTERVAL_US
    #: append every accepted HIL_ACTUATOR_CONTROLS to this CSV file (time_usec, armed, the 8
    #: driven controls, the rotor thrust ratios F_i/F_max the command asks for) -- the bridge's
    #: own record of a flight, to check a PX4 log against (tests/test_ulog_sitl.py)
    record_actuators: str | None = None
    #: write the sensor stream sent to PX4 (HIL_SENSOR, HIL_GPS) and the true state to this
    #: MAVLink .tlog (bridge.sensor_record; ``tiltsil replay --estimate``)
    record_sensors: str | None = None
    #: called after every physics step with (time_us, VehicleState, ActuatorCommand): the live
    #: view (``--foxglove``); it must not raise
    observer: Callable | None = None

    def __post_init__(self):
        if not (math.isfinite(self.speed_factor) and self.speed_factor >= 0):
            raise ValueError(f"speed factor {self.speed_factor!r} must be >= 0")
        if not (math.isfinite(self.timeout_s) and self.timeout_s > 0):
            raise ValueError(f"lockstep timeout {self.timeout_s!r} must be > 0")


@dataclass
class Outbox:
    to_peer: list[bytes] = field(default_factory=list)
    to_gcs: list[bytes] = field(default_factory=list)

    def extend(self, other: "Outbox") -> "Outbox":
        self.to_peer += other.to_peer
        self.to_gcs += other.to_gcs
        return self


def unknown_totals(sessions: list[dict], key: str = "unknown_ids") -> dict[str, int]:
    """Frames of ids outside the dialect over all ``sessions`` (their ``status()``), by id."""
    tot: Counter[str] = Counter()
    for st in sessions:
        tot.update(st.get(key, {}))
    return dict(sorted(tot.items(), key=lambda kv: int(kv[0])))


class LockstepSession:
    """One peer's session (a new peer gets a new session with fresh physics)."""

    FREE_RUN = "free_run"
    LOCKSTEP = "lockstep"
    HITL_WAIT = "hitl_wait"
    HITL_RUN = "hitl_run"

    def __init__(
        self,
        cfg: VehicleConfig,
        physics,
        sensors,
        options: SessionOptions | None = None,
        faults: FaultLog | None = None,
        log: Callable[[str], None] | None = None,
    ):
        self.cfg = cfg
        self.physics = physics
        self.sensors = sensors
        self.opt = options or SessionOptions()
        self.log = log or stderr_log
        self.faults = faults or FaultLog(self.log)
        self.enc = Encoder()
        self._home = home_from_config(cfg)
        # ned_to_geodetic's home frame, looked up once instead of per step (same arithmetic)
        self._frame = local_frame(self._home)
        self._geo_ned: list | None = None  # the last position converted, and its result
        self._geo = None
        # the peer's HIL_ACTUATOR_CONTROLS as light tuples (mavlink_io.LightMessage): read field
        # by field below, never forwarded; every other message (and the GCS side) as pymavlink's
        self.parser = Parser(light=(mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS,))
        self.gcs_parser = Parser()
        self.phase = self.HITL_WAIT if self.opt.hitl else self.FREE_RUN
        self.cmd: ActuatorCommand = idle_command()
        self.steps = 0
        self.timeouts = 0
        self.answers = 0
        self.stale_answers = 0
        self.extra_actuator_msgs = 0
        #: HITL: HIL_SENSOR samples not sent because a later one of the same late tick went instead
        self.sensors_coalesced = 0
        self.sent = Counter()  # message name -> count
        self.received = Counter()
        #: frames of ids outside the dialect, by id: from the peer / from the ground stations
        self.unknown_ids: Counter[int] = Counter()
        self.gcs_unknown_ids: Counter[int] = Counter()
        self.hil_state_requested = False
        self.peer_heartbeat = None
        self.lockstep_since_us: int | None = None
        self._awaiting_since: float | None = None  # wall time the pending HIL_SENSOR went out
        self._held: list[bytes] = []  # next sensor frames, waiting for their paced release
        self._release_at = 0.0
        self._last_sensor_msg = None  # the last HIL_SENSOR message object (for re-sends)
        self._sent_times: deque[int] = deque(maxlen=256)  # time_usec of recent HIL_SENSORs
        self._next_tick = 0.0
        self._next_hb_us = 0
        self._next_hitl_hb = 0.0
        self._pace_wall0 = 0.0
        self._pace_sim0 = 0
        self._behind_logged = False
        self._last_timeout_log = -math.inf
        self._started = False
        self._act_rec = None
        if self.opt.record_actuators:
            new = not os.path.exists(self.opt.record_actuators)
            self._act_rec = open(self.opt.record_actuators, "a", encoding="utf-8")
            if new:
                self._act_rec.write("time_usec,armed," + ",".join(f"c{i}" for i in range(8)) + "," + ",".join(f"thrust_ratio{i}" for i in range(4)) + "\n")
        self._sens_rec = None
        if self.opt.record_sensors:
            from .sensor_record import SensorRecord

            self._sens_rec = SensorRecord(self.opt.record_sensors)
        imu_period_us = 1e6 / cfg.sensors.imu_rate_hz
        if abs(imu_period_us - self.opt.interval_us) > 1e-6 * self.opt.interval_us:
            self.log(
                f"tiltsil bridge: warning: sensors.imu_rate_hz = {cfg.sensors.imu_rate_hz:g} but HIL_SENSOR goes out every "
                f"{self.opt.interval_us} us; samples without accel/gyro will lack those fields_updated bits"
            )
        if self.opt.interval_us % getattr(physics, "period_us", 1):
            raise ValueError(f"interval {self.opt.interval_us} us is not a multiple of the physics period")

    # ------------------------------------------------------------------ helpers
    @property
    def time_us(self) -> int:
        return int(self.physics.time_us)

    def _pack(self, msg) -> bytes:
        self.sent[msg.get_type()] += 1
        return self.enc.pack(msg)

    def _heartbeat(self) -> bytes:
        self.sent["HEARTBEAT"] += 1
        return self.enc.heartbeat()

    def _free_run_speed(self) -> float:
        return self.opt.speed_factor if self.opt.speed_factor > 0 else 1.0

    def _geodetic(self, pos_ned):
        """``ned_to_geodetic(self._home, pos_ned)`` with the frame looked up once."""
        if type(pos_ned) is not np.ndarray or pos_ned.dtype != np.float64:
            return ned_to_geodetic(self._home, pos_ned)
        ned = pos_ned.tolist()
        if ned == self._geo_ned:  # a pure function of the position: standing still, reuse it
            return self._geo
        self._geo_ned, self._geo = ned, self._frame.to_geodetic(*ned)
        return self._geo

    def _step(self) -> list[bytes]:
        """Advance exactly one interval with the current command; return the frames to send."""
        self.physics.command(self.cmd.motor_speed_rad_s, self.cmd.tilt_rad)
        self.physics.advance(self.opt.interval_us)
        self.steps += 1
        return self._sample_frames()

    def _sample_frames(self) -> list[bytes]:
        state = self.physics.state
        t = self.time_us
        if self.opt.observer is not None:
            self.opt.observer(t, state, self.cmd)
        sample = self.sensors.sample(state)
        frames = []
        frame, _fields = messages.hil_sensor(self.enc, t, sample)
        self.sent["HIL_SENSOR"] += 1
        self._last_sensor_msg = frame
        self._sent_times.append(t)
        frames.append(frame)
        gps = getattr(sample, "gps", None)
        if gps is not None:
            frames.append(messages.hil_gps(self.enc, gps))
            self.sent["HIL_GPS"] += 1
        hqs = None  # the true state's HIL_STATE_QUATERNION payload: packed once for the peer and the record
        if self.hil_state_requested and not self.opt.hitl:
            lat, lon, alt = self._geodetic(state.position_ned)
            hqs = messages.hil_state_quaternion_payload(state, lat, lon, alt)
            frames.append(messages.frame_hil_state_quaternion(self.enc, hqs))
            self.sent["HIL_STATE_QUATERNION"] += 1
        if self._sens_rec is not None:  # what went to PX4 and the truth (ekf15)
            self._sens_rec.write(t, frames[:2] if gps is not None else frames[:1], state, *self._geodetic(state.position_ned),
                                 state_payload=hqs)
        if t >= self._next_hb_us:
            frames.append(self._heartbeat())
            self._next_hb_us = t + HEARTBEAT_PERIOD_US
        return frames

    # ------------------------------------------------------------------ inputs
    def start(self, now: float) -> Outbox:
        """The peer has just connected (SITL) / the device was opened (HITL)."""
        self._started = True
        out = Outbox()
        out.to_peer.append(self._heartbeat())
        self._next_hb_us = self.time_us + HEARTBEAT_PERIOD_US
        if self.opt.hitl:
            self._next_hitl_hb = now + HITL_HEARTBEAT_PERIOD_S
            return out
        out.to_peer += self._step()
        self._next_tick = now + self.opt.interval_us * 1e-6 / self._free_run_speed()
        return out

    def receive(self, data: bytes, now: float) -> Outbox:
        """Bytes from the peer."""
        items = self.parser.feed(data)
        if len(items) == 1 and not isinstance(items[0], (BadFrame, UnknownFrame)):
            return self._handle(items[0], now)  # the common case: one answer per read
        out = Outbox()
        for item in items:
            if isinstance(item, BadFrame):
                self.faults.fault(item.kind, item.detail)
                continue
            if isinstance(item, UnknownFrame):
                out.extend(self._on_unknown(item, now))
                continue
            out.extend(self._handle(item, now))
        return out

    def _on_unknown(self, item: UnknownFrame, now: float) -> Outbox:
        """A well-framed frame of an id outside the dialect (PX4's EVENT 410, CURRENT_MODE 436,
        ...): counted by id, apart from faults; in HITL forwarded to the ground stations as is."""
        out = Outbox()
        self.unknown_ids[item.msgid] += 1
        if self.phase == self.HITL_WAIT:
            self._board_answered(f"message id {item.msgid}", now)
        if self.opt.hitl:
            out.to_gcs.append(item.data)
        return out

    def receive_gcs(self, data: bytes, now: float) -> Outbox:
        """Bytes from a ground station / API (HITL forwarding): valid frames go to the peer."""
        out = Outbox()
        for item in self.gcs_parser.feed(data):
            if isinstance(item, BadFrame):
                self.faults.fault("gcs_" + item.kind, item.detail)
                continue
            if isinstance(item, UnknownFrame):
                self.gcs_unknown_ids[item.msgid] += 1
                out.to_peer.append(item.data)
                continue
            out.to_peer.append(bytes(item.get_msgbuf()))
        return out

    def _handle(self, msg, now: float) -> Outbox:
        name = msg.get_type()
        self.received[name] += 1
        if self.phase == self.HITL_WAIT:
            self._board_answered(name, now)
        if name == "HIL_ACTUATOR_CONTROLS":
            return self._on_actuators(msg, now)
        out = Outbox()
        if self.opt.hitl:
            out.to_gcs.append(bytes(msg.get_msgbuf()))
            return out
        if name == "HEARTBEAT":
            self.peer_heartbeat = msg
        elif name == "COMMAND_LONG":
            self._on_command(msg)
        return out

    def _board_answered(self, what: str, now: float) -> None:
        self.phase = self.HITL_RUN
        self.log(f"tiltsil bridge: board answered ({what}); streaming sensors in real time")
        self._next_tick = now
        self._pace_wall0 = now
        self._pace_sim0 = self.time_us

    def _on_command(self, msg) -> None:
        if msg.command != mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            return
        p1, p2 = float(msg.param1), float(msg.param2)
        if not (math.isfinite(p1) and math.isfinite(p2)):
            self.faults.fault("bad_command_param", f"SET_MESSAGE_INTERVAL param1 {p1}, param2 {p2}: not finite; ignored")
            return
        if round(p1) == MSG_ID_HIL_STATE_QUATERNION:
            want = not (p2 < 0)  # -1 disables; 0 = default rate; > 0 = interval
            if want != self.hil_state_requested:
                self.log(f"tiltsil bridge: peer {'requested' if want else 'stopped'} HIL_STATE_QUATERNION (ground truth)")
            self.hil_state_requested = want

    def _record(self, msg, cmd: ActuatorCommand) -> None:
        w = cmd.motor_speed_rad_s
        r = self.cfg.kf * w * w / self.cfg.max_thrust_n
        self._act_rec.write(f"{int(msg.time_usec)},{int(cmd.armed)}," + ",".join(repr(float(c)) for c in msg.controls[:8]) + ","
                            + ",".join(repr(float(x)) for x in r) + "\n")

    def _on_actuators(self, msg, now: float) -> Outbox:
        out = Outbox()
        try:
            cmd = decode_controls(self.cfg, msg.controls, msg.mode)
        except BadControls as e:
            self.faults.fault(e.kind, e.detail)
            return out  # not an answer: no step, the bounded wait re-sends the sensor
        if self._act_rec is not None:
            self._record(msg, cmd)
        if self.opt.hitl or self.phase == self.FREE_RUN and not (msg.flags & LOCKSTEP_FLAG):
            self.cmd = cmd  # real-time peer: latest command holds until the next one
            return out
        t = int(msg.time_usec)
        if self.phase == self.FREE_RUN:
            self.phase = self.LOCKSTEP
            self.lockstep_since_us = self.time_us
            self._pace_wall0 = now
            self._pace_sim0 = self.time_us
            self._awaiting_since = now  # the latest free-run HIL_SENSOR is in flight
            self.log(f"tiltsil bridge: lockstep engaged at sim t = {self.time_us / 1e6:.3f} s")
        if self._awaiting_since is None:
            # the next sensor is still held for pacing: one answer per sensor
            self.extra_actuator_msgs += 1
            return out
        if t != self.time_us:
            if t in self._sent_times:
                # answers an earlier HIL_SENSOR (sent in free run, or re-sent after a timeout and
                # answered twice): the answer to the latest one is still to come
                self.stale_answers += 1
                return out
            # a stamp that is no HIL_SENSOR's time (0, the future, the far past): PX4 stamps
            # with the last sensor time, so this is counted and logged; it still steps (1:1),
            # so a peer that does not echo sensor time keeps working
            how = "0" if t == 0 else ("in the future" if t > self.time_us else "in the past")
            self.faults.fault("answer_time_mismatch",
                              f"HIL_ACTUATOR_CONTROLS time_usec {t} ({how}) answers HIL_SENSOR {self.time_us}; stepped")
        self.answers += 1
        self.cmd = cmd
        self._awaiting_since = None
        self._held = self._step()
        if self.opt.speed_factor > 0:
            self._release_at = self._pace_wall0 + (self.time_us - self._pace_sim0) * 1e-6 / self.opt.speed_factor
            if now - self._release_at > BEHIND_REANCHOR_S:
                if not self._behind_logged:
                    self.log(
                        f"tiltsil bridge: lockstep peer slower than {self.opt.speed_factor:g}x real time; pacing re-anchored"
                    )
                    self._behind_logged = True
                self._pace_wall0 = now
                self._pace_sim0 = self.time_us
                self._release_at = now
        else:
            self._release_at = now
        return self.tick(now)  # out is still empty here

    def tick(self, now: float) -> Outbox:
        """Wall time has passed: release paced sensors, run free-run/HITL steps, time out waits."""
        out = Outbox()
        if not self._started:
            return out
        if self.phase == self.LOCKSTEP:
            if self._held and now >= self._release_at:
                out.to_peer += self._held
                self._held = []
                self._awaiting_since = now
            elif self._awaiting_since is not None and now - self._awaiting_since >= self.opt.timeout_s:
                self.timeouts += 1
                self._awaiting_since = now
                if now - self._last_timeout_log >= 10.0:
                    self._last_timeout_log = now
                    self.log(
                        f"tiltsil bridge: lockstep timeout #{self.timeouts}: no answer to HIL_SENSOR "
                        f"t = {self.time_us} us within {self.opt.timeout_s * 1e3:.0f} ms; re-sent it, time held"
                    )
                if self._last_sensor_msg is not None:
                    out.to_peer.append(self._resend_sensor())
            return out
        if self.phase == self.HITL_WAIT:
            if now >= self._next_hitl_hb:
                out.to_peer.append(self._heartbeat())
                self._next_hitl_hb = now + HITL_HEARTBEAT_PERIOD_S
            return out
        # free run (SITL before lockstep / non-lockstep peer) and HITL: paced by the wall clock
        speed = 1.0 if self.phase == self.HITL_RUN else self._free_run_speed()
        period = self.opt.interval_us * 1e-6 / speed
        if now - self._next_tick > BEHIND_REANCHOR_S:
            if not self._behind_logged:
                self.log("tiltsil bridge: simulation fell behind real time; pacing re-anchored")
                self._behind_logged = True
            self._next_tick = now
        burst = []
        while now >= self._next_tick:
            burst.append(self._step())
            self._next_tick += period
        if self.phase == self.HITL_RUN and len(burst) > 1:
            # late by more than one interval: physics has caught up, but PX4 stamps HIL_SENSOR at
            # reception, so the older samples of a burst would reach it with the newest one's
            # stamp (vehicle_imu rejects a repeated timestamp_sample): only the newest HIL_SENSOR
            # goes; every other frame (HIL_GPS, HEARTBEAT) goes as sampled
            for frames in burst[:-1]:
                del frames[0]
            self.sensors_coalesced += len(burst) - 1
            self.sent["HIL_SENSOR"] -= len(burst) - 1
        for frames in burst:
            out.to_peer += frames
        return out

    def _resend_sensor(self) -> bytes:
        """The last HIL_SENSOR again (same content, new sequence number)."""
        msg = self.enc.mav.decode(bytearray(self._last_sensor_msg))
        self.sent["HIL_SENSOR_RESENT"] += 1
        return self.enc.pack(msg)

    def next_wakeup(self, now: float) -> float:
        """Seconds until :meth:`tick` has something to do (0 = now)."""
        if self.phase == self.LOCKSTEP:
            if self._held:
                return max(0.0, self._release_at - now)
            if self._awaiting_since is not None:
                return max(0.0, self._awaiting_since + self.opt.timeout_s - now)
            return 0.1
        if self.phase == self.HITL_WAIT:
            return max(0.0, self._next_hitl_hb - now)
        return max(0.0, self._next_tick - now)

    def close(self) -> None:
        """The peer went away: an incomplete frame left in the parser is a truncated frame."""
        if self._act_rec is not None:
            self._act_rec.close()
            self._act_rec = None
        if self._sens_rec is not None:
            self._sens_rec.close()
            self._sens_rec = None
        if self.parser.pending_bytes():
            self.faults.fault("truncated_frame", f"stream ended {self.parser.pending_bytes()} bytes into a frame")
            self.parser.reset()

    def status(self) -> dict:
        return {
            "phase": self.phase,
            "steps": self.steps,
            "sim_time_us": self.time_us,
            "timeouts": self.timeouts,
            "answers": self.answers,
            "stale_answers": self.stale_answers,
            "extra_actuator_msgs": self.extra_actuator_msgs,
            "sensors_coalesced": self.sensors_coalesced,
            "lockstep_since_us": self.lockstep_since_us,
            "hil_state_requested": self.hil_state_requested,
            "sent": dict(self.sent),
            "received": dict(self.received),
            "unknown_ids": {str(k): v for k, v in sorted(self.unknown_ids.items())},
            "gcs_unknown_ids": {str(k): v for k, v in sorted(self.gcs_unknown_ids.items())},
        }
