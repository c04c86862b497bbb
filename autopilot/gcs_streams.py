"""What PX4 v1.15 streams to a ground station beyond the basic telemetry of ``gcs_link``, and the
mission protocol's timed outputs (``../shared/reference/px4-gcs-face.md`` lists what real PX4
SITL sends):

* ``SERVO_OUTPUT_RAW`` (20 Hz; PX4: 50): all 8 outputs as PX4's PWM outputs map them -- motors 1-4
  ``1000 + 1000 u`` us for u in [0, 1], tilt servos 5-8 ``1500 + 500 u`` for u in [-1, 1]; u are
  the HIL_ACTUATOR_CONTROLS values. Disarmed, all 16 read 900 (``PWM_MAIN_DISn``), as PX4 SITL.
  Mapped back: thrust ratio ``((pwm - 1000) / 1000)^2`` (u is omega / omega_max), tilt
  ``(pwm - 1500) / 500 * tilt_max`` (``vehicle_model.actuator_map``).
* ``ATTITUDE_TARGET`` (20 Hz; PX4: 50): the commander's attitude setpoint and the controller's body-rate
  setpoint (thrust: the mean motor output).
* ``POSITION_TARGET_LOCAL_NED`` (20 Hz; PX4: 50): the position setpoint, its velocity feed-forward and
  yaw, ``MAV_FRAME_LOCAL_NED``.
* ``VFR_HUD`` (4 Hz): ground speed, heading, throttle (mean motor output, %), AMSL altitude, climb.
* ``MISSION_CURRENT`` (1 Hz, and at once when the current item changes): seq, total (65535
  when there is no mission, as PX4), mission_state.
* ``MISSION_ITEM_REACHED`` as items complete; ``STATUSTEXT`` for the commander's events.

Rates are sim time and can be changed with SET_MESSAGE_INTERVAL like every stream.
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as M

from tiltsil.frames import quat_to_euler

# PX4's GCS link sends the first three at 50 Hz; trimmed to 20 Hz like ATTITUDE here (each
# message costs the lockstep step that sends it; a client asks for more with SET_MESSAGE_INTERVAL)
DEFAULT_RATES_HZ = {
    "SERVO_OUTPUT_RAW": 20.0,
    "ATTITUDE_TARGET": 20.0,
    "POSITION_TARGET_LOCAL_NED": 20.0,
    "VFR_HUD": 4.0,
    "MISSION_CURRENT": 1.0,
}
MSG_IDS = {"SERVO_OUTPUT_RAW": 36, "ATTITUDE_TARGET": 83, "POSITION_TARGET_LOCAL_NED": 85, "VFR_HUD": 74,
           "MISSION_CURRENT": 42}

PWM_MIN, PWM_MAX, PWM_DISARMED, PWM_SERVO_CENTRE = 1000, 2000, 900, 1500


def pwm_of_controls(controls, armed: bool) -> list[int]:
    """SERVO_OUTPUT_RAW values [us] of outputs 1-16 (see module doc; 9-16 unused)."""
    c = np.asarray(controls, dtype=float)
    out = [PWM_DISARMED] * 16
    if not armed:
        return out
    for i in range(8):
        u = float(c[i]) if i < c.shape[0] and math.isfinite(c[i]) else 0.0
        if i < 4:
            out[i] = int(round(PWM_MIN + (PWM_MAX - PWM_MIN) * min(1.0, max(0.0, u))))
        else:
            out[i] = int(round(PWM_SERVO_CENTRE + 500.0 * min(1.0, max(-1.0, u))))
    return out


_CRITICAL_WORDS = ("Geofence", "failsafe", "Failsafe", "termination", "No valid mission", "rejected", "too far")


def _severity(text: str) -> int:
    """STATUSTEXT severity of a commander event (PX4 sends these as mavlink_log_critical)."""
    if any(w in text for w in _CRITICAL_WORDS):
        return M.MAV_SEVERITY_CRITICAL
    return M.MAV_SEVERITY_WARNING if "denied" in text or "lost" in text else M.MAV_SEVERITY_INFO


class Streams:
    """The extra streams and the mission outputs of one :class:`autopilot.gcs_link.GcsLink`."""

    def __init__(self, link):
        self.link = link
        self._last_current: tuple | None = None
        self._n_events = 0
        self.reached_log: list[int] = []  # MISSION_ITEM_REACHED sent (seq), for the status

    @property
    def auto(self):
        return self.link.cmd.auto

    def _mission_current(self):
        store = self.link.missions
        n = store.count(0)
        state = self.auto.mission_state() if self.auto is not None else 0
        return M.MAVLink_mission_current_message(max(0, store.current_seq), n if n > 0 else 65535, state, 0)

    def after_mission_input(self) -> None:
        """A mission message was handled: a SET_CURRENT while flying jumps there."""
        store = self.link.missions
        if store.set_current_requests:
            seq = store.set_current_requests[-1]
            store.set_current_requests.clear()
            a, cmd = self.auto, self.link.cmd
            if a is not None and a.active and cmd.main == 4 and cmd.sub == 4:
                a.jump(self.link.now_us, self.link.est.state, seq)
        self.tick(self.link.now_us)

    def tick(self, t: int) -> None:
        link = self.link
        for ep in link.endpoints:
            for out in link._mission_links[ep.name].tick(t):
                link.send(out, ep)
        a = self.auto
        if a is not None:
            while a.reached:
                seq = a.reached.pop(0)
                self.reached_log.append(seq)
                link.send(M.MAVLink_mission_item_reached_message(seq))
        store = link.missions
        key = (store.current_seq, store.count(0), a.mission_state() if a is not None else 0)
        if key != self._last_current:
            self._last_current = key
            link.send(self._mission_current())
        cmd = link.cmd
        new = cmd.events_total - self._n_events
        if new > 0:  # the commander keeps the last EVENTS_KEPT events: send what is still there
            self._n_events = cmd.events_total
            for _, text in cmd.events[-min(new, len(cmd.events)):]:
                link.send(M.MAVLink_statustext_message(_severity(text), text.encode()[:50], 0, 0))

    def build(self, name: str):
        link = self.link
        est, cmd, o = link.est, link.cmd, link.outputs
        t = link.now_us
        boot_ms = (t // 1000) & 0xFFFFFFFF
        if name == "MISSION_CURRENT":
            return self._mission_current()
        if name == "SERVO_OUTPUT_RAW":
            pwm = pwm_of_controls(o.controls, cmd.armed)
            return M.MAVLink_servo_output_raw_message(t & 0xFFFFFFFF, 0, *pwm)
        if not est.have_state:
            return None
        s = est.state
        sp = cmd.last_setpoint
        if name == "ATTITUDE_TARGET":
            q = [float(x) for x in (sp.quat if sp is not None else s.quat)]
            rate = getattr(o, "rate_sp", None)
            rate = [0.0, 0.0, 0.0] if rate is None else [float(x) for x in rate]
            thrust = float(np.mean(o.controls[0:4]))
            return M.MAVLink_attitude_target_message(boot_ms, 0, q, *rate, thrust)
        if name == "POSITION_TARGET_LOCAL_NED":
            p = sp.position_ned if sp is not None else s.position_ned
            v = sp.velocity_ned if sp is not None and sp.velocity_ned is not None else np.zeros(3)
            yaw = float(quat_to_euler(sp.quat if sp is not None else s.quat)[2])
            mask = 0b0000_1101_1100_0000 if sp is not None else 0b0000_1101_1111_1000  # accel (+vel) ignored, yaw rate ignored
            return M.MAVLink_position_target_local_ned_message(boot_ms, M.MAV_FRAME_LOCAL_NED, mask, *map(float, p),
                                                              *map(float, v), 0.0, 0.0, 0.0, yaw, 0.0)
        if name == "VFR_HUD":
            vel = s.velocity_ned
            gs = float(math.hypot(vel[0], vel[1]))
            hdg = int(round(math.degrees(quat_to_euler(s.quat)[2]))) % 360
            thr = int(round(100.0 * float(np.mean(o.controls[0:4])))) if cmd.armed else 0
            return M.MAVLink_vfr_hud_message(gs, gs, hdg, thr, s.alt_mm * 1e-3, float(-vel[2]))
        return None
