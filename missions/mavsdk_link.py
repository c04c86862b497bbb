"""MAVSDK transport for :class:`missions.executor.MissionExecutor`: fly a mission on any PX4-faced
vehicle (``tiltsil autopilot`` behind ``tiltsil bridge``, or PX4 SITL) with the real MAVSDK
library (native binding, ``mavsdk >= 4``), as a user would.

Full pose through MAVSDK. MAVSDK's offboard plugin streams one setpoint type at a time, so a
:class:`~autopilot.controller.PoseSetpoint` goes out as two MAVLink messages:

* the position with ``Offboard.set_position_ned`` (MAVSDK streams SET_POSITION_TARGET_LOCAL_NED,
  type_mask 2552, at 20 Hz and keeps PX4's offboard heartbeat alive), and
* the attitude quaternion as SET_ATTITUDE_TARGET through MAVSDK's ``MavlinkDirect`` plugin
  (type_mask 71: body rates and thrust ignored), sent when it changes and at least every
  ``attitude_refresh_s`` of sim time.

Both are queued with the plugins' synchronous calls on the event loop (see :func:`_call_now`).

``tiltsil autopilot`` combines the two into one full-pose setpoint (each keeps its last value).
Telemetry for the executor: LOCAL_POSITION_NED through ``MavlinkDirect`` (it carries
``time_boot_ms``, the vehicle's sim-time clock, with position and velocity in one sample), the
attitude from ``Telemetry.attitude_quaternion`` and ``on_ground`` from ``Telemetry.landed_state``.
Every wait is on that sim-time telemetry, with a sim-time timeout; the wall-clock ``timeout_s``
arguments only guard against a dead link.
"""

from __future__ import annotations

import asyncio
import json
import math
from dataclasses import dataclass, field

import numpy as np

from tiltsil.frames import quat_to_euler

ATTITUDE_TYPE_MASK = 0b0100_0111  # ignore body roll/pitch/yaw rates (1|2|4) and thrust (64)


@dataclass
class Telemetry:
    """One telemetry sample, in the shape :class:`missions.executor.Telemetry` reads."""

    time_us: int
    position_ned: np.ndarray
    velocity_ned: np.ndarray
    quat: np.ndarray
    on_ground: bool
    armed: bool = False
    flight_mode: str = ""


@dataclass
class MavsdkFlight:
    samples: list[Telemetry] = field(default_factory=list)
    events: list = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    done: bool = False
    first_setpoint_time_us: int | None = None


class MavsdkLink:
    """One vehicle over MAVSDK. ``url`` as MAVSDK takes it (``udpin://127.0.0.1:14540`` for PX4
    SITL instance 0 / ``tiltsil autopilot -i 0``)."""

    def __init__(self, url: str = "udpin://127.0.0.1:14540", attitude_refresh_s: float = 0.2):
        self.url = url
        self.attitude_refresh_us = int(attitude_refresh_s * 1e6)
        self.mavsdk = None
        self.system = None
        self.sysid = 0
        self._tasks: list[asyncio.Task] = []
        self._quat = np.array([1.0, 0.0, 0.0, 0.0])
        self._landed_state = None
        self._armed = False
        self._flight_mode = ""
        self._latest: Telemetry | None = None
        self._queue: asyncio.Queue | None = None
        self._last_att_sent: tuple | None = None
        self._last_att_time = -(10**12)
        self._last_pos_sent: tuple | None = None
        #: the newest fields of each actuator-output message, by name ("SERVO_OUTPUT_RAW",
        #: "ACTUATOR_OUTPUT_STATUS")
        self.actuator_msgs: dict[str, dict] = {}
        #: the newest fields of the autopilot's own setpoint messages, by name
        #: ("ATTITUDE_TARGET", "POSITION_TARGET_LOCAL_NED"), each with "_rx_us": the telemetry
        #: time [us] of the newest LOCAL_POSITION_NED when it arrived
        self.targets: dict[str, dict] = {}
        #: STATUSTEXTs received (type name, text), oldest first
        self.status_texts: list[tuple[str, str]] = []
        self.samples_seen = 0

    # ------------------------------------------------------------------ connection
    async def connect(self, timeout_s: float = 30.0) -> None:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        self.mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        await self.mavsdk.add_any_connection(self.url)
        self.system = await self.mavsdk.first_autopilot(timeout_s)
        if self.system is None:
            raise TimeoutError(f"no autopilot on {self.url} within {timeout_s} s")
        self.sysid = await self.system.get_system_id()
        self.telemetry = TelemetryAsync(self.system)
        self.action = ActionAsync(self.system)
        self.offboard = OffboardAsync(self.system)
        self.direct = MavlinkDirectAsync(self.system)
        self._queue = asyncio.Queue(maxsize=1000)
        self._tasks = [
            asyncio.create_task(self._watch_attitude()),
            asyncio.create_task(self._watch_landed()),
            asyncio.create_task(self._watch_armed()),
            asyncio.create_task(self._watch_mode()),
            asyncio.create_task(self._watch_local_position()),
            asyncio.create_task(self._watch_direct("SERVO_OUTPUT_RAW")),
            asyncio.create_task(self._watch_direct("ACTUATOR_OUTPUT_STATUS")),
            asyncio.create_task(self._watch_status_text()),
        ]

    def _attitude_fields(self, q, time_us: int) -> dict:
        return {
            "time_boot_ms": int(time_us // 1000),
            "target_system": self.sysid,
            "target_component": 1,
            "type_mask": ATTITUDE_TYPE_MASK,
            "q": [float(x) for x in q],
            "body_roll_rate": 0.0,
            "body_pitch_rate": 0.0,
            "body_yaw_rate": 0.0,
            "thrust": 0.0,
            "thrust_body": [0.0, 0.0, 0.0],
        }

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            try:
                await t
            except (asyncio.CancelledError, Exception):
                pass
        self._tasks = []
        if self.mavsdk is not None:
            self.mavsdk.destroy()
            self.mavsdk = None

    async def __aenter__(self):
        await self.connect()
        return self

    async def __aexit__(self, *exc):
        await self.close()

    # ------------------------------------------------------------------ telemetry
    async def _watch_attitude(self):
        async for q in self.telemetry.subscribe_attitude_quaternion():
            self._quat = np.array([q.w, q.x, q.y, q.z], dtype=float)

    async def _watch_landed(self):
        async for s in self.telemetry.subscribe_landed_state():
            self._landed_state = s

    async def _watch_armed(self):
        async for a in self.telemetry.subscribe_armed():
            self._armed = bool(a)

    async def _watch_mode(self):
        async for m in self.telemetry.subscribe_flight_mode():
            self._flight_mode = getattr(m, "name", str(m))

    async def _watch_local_position(self):
        async for msg in self.direct.subscribe_message("LOCAL_POSITION_NED"):
            if msg.system_id != self.sysid:
                continue
            f = json.loads(msg.fields_json)
            tel = Telemetry(
                time_us=int(f["time_boot_ms"]) * 1000,
                position_ned=np.array([f["x"], f["y"], f["z"]], dtype=float),
                velocity_ned=np.array([f["vx"], f["vy"], f["vz"]], dtype=float),
                quat=self._quat.copy(),
                on_ground=self.on_ground,
                armed=self._armed,
                flight_mode=self._flight_mode,
            )
            self._latest = tel
            self.samples_seen += 1
            if self._queue.full():
                self._queue.get_nowait()
            self._queue.put_nowait(tel)

    async def _watch_direct(self, name: str):
        async for msg in self.direct.subscribe_message(name):
            if msg.system_id == self.sysid:
                self.actuator_msgs[name] = json.loads(msg.fields_json)

    def watch_targets(self) -> None:
        """Start recording the autopilot's ATTITUDE_TARGET / POSITION_TARGET_LOCAL_NED into
        :attr:`targets`. Called once the vehicle flies: subscribed before the offboard start,
        these two extra MavlinkDirect streams were seen to keep stock PX4 SITL from entering
        offboard on the loaded 2-core machine (MAVSDK dropped callbacks; the vehicle armed, never
        switched mode and auto-disarmed)."""
        for name in ("ATTITUDE_TARGET", "POSITION_TARGET_LOCAL_NED"):
            self._tasks.append(asyncio.create_task(self._watch_target(name)))

    async def _watch_target(self, name: str):
        async for msg in self.direct.subscribe_message(name):
            if msg.system_id == self.sysid:
                f = json.loads(msg.fields_json)
                f["_rx_us"] = self._latest.time_us if self._latest is not None else 0
                self.targets[name] = f

    async def _watch_status_text(self):
        async for st in self.telemetry.subscribe_status_text():
            self.status_texts.append((getattr(st.type, "name", str(st.type)), str(st.text)))

    # ------------------------------------------------------------------ capabilities
    async def param_int(self, name: str) -> int | None:
        """An INT32 parameter of the autopilot (None when it has no such parameter)."""
        from mavsdk.asyncio.plugins.param import ParamAsync

        try:
            return int(await ParamAsync(self.system).get_param_int(name))
        except Exception:  # ParamError (timeout / does not exist / wrong type)
            return None

    async def version_string(self, samples: int = 200) -> str:
        """The autopilot's version as AUTOPILOT_VERSION gives it (``PX4 v1.15.0-dev (9ececfdd)``);
        waits up to ``samples`` telemetry samples for MAVSDK to have received it."""
        from mavsdk.asyncio.plugins.info import InfoAsync

        info = InfoAsync(self.system)
        ap = await self.system.autopilot_type()
        name = getattr(ap, "name", str(ap))
        name = {"PX4": "PX4", "ARDUPILOT": "ArduPilot"}.get(name, name)
        for _ in range(samples):
            try:
                v = await info.get_version()
            except Exception:
                await self.next_sample(10.0)
                continue
            kind = getattr(v.flight_sw_version_type, "name", "").lower()
            suffix = "" if kind in ("release", "unknown", "") else f"-{kind}"
            git = (v.flight_sw_git_hash or "").strip().strip("0")  # (all zeros: none given)
            git = (v.flight_sw_git_hash or "").strip() if git else ""
            return f"{name} v{v.flight_sw_major}.{v.flight_sw_minor}.{v.flight_sw_patch}{suffix}" + (f" ({git[:8]})" if git else "")
        return f"{name} (no AUTOPILOT_VERSION)"

    async def set_message_interval(self, msg_id: int, rate_hz: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL (511) for ``msg_id`` at ``rate_hz`` (fire and forget: the
        telemetry that arrives is what counts)."""
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkMessage

        fields = {"target_system": self.sysid, "target_component": 1, "command": 511, "confirmation": 0,
                  "param1": float(msg_id), "param2": float(1e6 / rate_hz), "param3": 0.0, "param4": 0.0,
                  "param5": 0.0, "param6": 0.0, "param7": 0.0}
        msg = MavlinkMessage(message_name="COMMAND_LONG", system_id=0, component_id=0, target_system_id=self.sysid,
                             target_component_id=1, fields_json=json.dumps(fields))
        await _call_now(self.direct, "send_message", msg)

    @property
    def on_ground(self) -> bool:
        name = getattr(self._landed_state, "name", "")
        return name in ("ON_GROUND", "UNKNOWN", "")

    @property
    def latest(self) -> Telemetry | None:
        return self._latest

    async def next_sample(self, timeout_s: float = 10.0) -> Telemetry:
        """The next telemetry sample (waits on the link; wall timeout only against a dead link)."""
        return await asyncio.wait_for(self._queue.get(), timeout_s)

    def drain(self) -> None:
        """Drop queued samples (the next one read is a fresh one)."""
        while not self._queue.empty():
            self._queue.get_nowait()

    async def wait_until(self, pred, sim_timeout_s: float, wall_timeout_s: float = 120.0) -> Telemetry:
        """Wait for a fresh sample satisfying ``pred`` within ``sim_timeout_s`` of sim time
        (counted from the newest sample at the call)."""
        self.drain()
        first = self._latest.time_us if self._latest is not None else None
        loop = asyncio.get_running_loop()
        end = loop.time() + wall_timeout_s
        while True:
            tel = await self.next_sample(max(0.1, end - loop.time()))
            if first is None:
                first = tel.time_us
            if pred(tel):
                return tel
            if tel.time_us - first > sim_timeout_s * 1e6:
                raise TimeoutError(f"condition not met within {sim_timeout_s} s of sim time")

    async def wait_ready(self, wall_timeout_s: float = 60.0) -> None:
        """Until the vehicle reports armable with a home position (PX4's pre-arm checks)."""

        async def _wait():
            async for h in self.telemetry.subscribe_health():
                if h.is_armable and h.is_home_position_ok and h.is_local_position_ok:
                    return

        await asyncio.wait_for(_wait(), wall_timeout_s)
        while self._latest is None:
            await self.next_sample(wall_timeout_s)

    # ------------------------------------------------------------------ setpoints
    async def send_attitude(self, quat, time_us: int = 0, force: bool = False) -> None:
        """SET_ATTITUDE_TARGET with ``quat`` [w, x, y, z] through MavlinkDirect."""
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkMessage

        q = tuple(float(x) for x in quat)
        if not force and q == self._last_att_sent and time_us - self._last_att_time < self.attitude_refresh_us:
            return
        fields = self._attitude_fields(q, time_us)
        msg = MavlinkMessage(message_name="SET_ATTITUDE_TARGET", system_id=0, component_id=0, target_system_id=self.sysid,
                             target_component_id=1, fields_json=json.dumps(fields))
        await _call_now(self.direct, "send_message", msg)
        self._last_att_sent = q
        self._last_att_time = time_us

    async def send_position(self, position_ned, yaw_rad: float) -> None:
        from mavsdk.asyncio.plugins.offboard import PositionNedYaw

        p = (float(position_ned[0]), float(position_ned[1]), float(position_ned[2]), math.degrees(float(yaw_rad)))
        if p == self._last_pos_sent:
            return
        await _call_now(self.offboard, "set_position_ned", PositionNedYaw(*p))
        self._last_pos_sent = p

    async def send_pose(self, setpoint, time_us: int = 0, attitude: bool = True) -> None:
        """One full-pose setpoint (``PoseSetpoint``): position via the offboard plugin, attitude via
        SET_ATTITUDE_TARGET (MavlinkDirect). The attitude goes first so that it is in place when a
        new position arrives. ``attitude=False``: position (and the reference's yaw) only -- for an
        autopilot without full pose, where a SET_ATTITUDE_TARGET would switch stock PX4's offboard
        mode to attitude control."""
        q = np.asarray(setpoint.quat, dtype=float)
        if attitude:
            await self.send_attitude(q, time_us)
        await self.send_position(setpoint.position_ned, float(quat_to_euler(q)[2]))

    async def start_offboard(self, setpoint, time_us: int = 0, attitude: bool = True) -> None:
        await self.send_pose(setpoint, time_us, attitude)
        # blocking until the DO_SET_MODE ACK (milliseconds on a live link); not through the thread
        # pool, where a stall would let the single setpoint go stale before the mode switch
        await _call_now(self.offboard, "start")


async def _call_now(plugin_async, name: str, *args):
    """Call a MAVSDK plugin method that only queues a message (a ~0.1 ms C call) right here on the
    event loop. The asyncio wrappers run every call through the loop's default thread pool, and
    there the first SET_ATTITUDE_TARGET of a flight was measured to wait 0.6-1.9 s of wall time
    (several seconds of sim time at 5x real time), long enough to distort a setpoint sequence."""
    sync = getattr(plugin_async, "_plugin", None)
    if sync is not None:
        return getattr(sync, name)(*args)
    return await getattr(plugin_async, name)(*args)


async def fly_mission(link: MavsdkLink, steps, sim_timeout_s: float = 600.0, wall_timeout_s: float = 600.0,
                      record: bool = True) -> MavsdkFlight:
    """Run the mission ``steps`` with :class:`~missions.executor.MissionExecutor` over ``link``:
    wait for pre-arm, arm, start offboard with the executor's first setpoint, then one executor update per
    telemetry sample (sim time), each setpoint sent with :meth:`MavsdkLink.send_pose`; when the
    mission is done, wait for the vehicle to disarm (the autopilot auto-disarms after landing) or
    disarm it when it is on the ground."""

    from .executor import MissionExecutor

    out = MavsdkFlight()
    await link.wait_ready()
    await link.action.arm()
    await link.wait_until(lambda s: s.armed, sim_timeout_s=5.0)
    exe = MissionExecutor(steps)
    # the executor's first setpoint is the one offboard starts with: no extra ground setpoint
    # before it, so the flight begins as the in-process one does (armed, motors idle, first
    # mission setpoint at once)
    tel = await link.next_sample()
    if record:
        out.samples.append(tel)
    info = exe.update(tel)
    out.first_setpoint_time_us = tel.time_us
    await link.start_offboard(info.setpoint, tel.time_us)
    link.drain()
    loop = asyncio.get_running_loop()
    wall_end = loop.time() + wall_timeout_s
    t0 = tel.time_us
    while not exe.done:
        tel = await link.next_sample(max(0.1, wall_end - loop.time()))
        if record:
            out.samples.append(tel)
        info = exe.update(tel)
        await link.send_pose(info.setpoint, tel.time_us)
        if tel.time_us - t0 > sim_timeout_s * 1e6:
            out.failures.append(f"mission not finished within {sim_timeout_s} s of sim time")
            break
    out.events = list(exe.events)
    out.failures += list(exe.failures)
    out.done = exe.done
    # after landing: the autopilot disarms by itself (COM_DISARM_LAND); else disarm on the ground
    try:
        await link.wait_until(lambda s: not s.armed, sim_timeout_s=5.0, wall_timeout_s=60.0)
    except TimeoutError:
        if link.on_ground:
            await link.action.disarm()
    if record:
        # a little telemetry after the end, for the landed/disarmed state
        for _ in range(10):
            try:
                out.samples.append(await link.next_sample(2.0))
            except asyncio.TimeoutError:
                break
    return out
