"""HITL transport: a Pixhawk with ``SYS_HITL 1`` on a serial/USB port (thin; the protocol is
:class:`bridge.session.LockstepSession` with ``hitl=True``).

* Opens the device with pyserial (921600 baud by default: PX4 enables HIL only on a link
  faster than 5000 B/s). Heartbeats go out every 0.1 s until the board sends anything; then
  physics runs in real time, HIL_SENSOR at 250 Hz, HIL_GPS at the GPS rate, no lockstep and
  no HIL_STATE_QUATERNION (PX4 would treat it as state-level HIL in HITL).
* Forwards every other MAVLink message between the board and UDP: to QGroundControl at
  127.0.0.1:14550 and to MAVSDK/offboard APIs at 127.0.0.1:14540, each from its own local
  socket bound to ``bind_host`` (127.0.0.1), so replies come back to the bridge and go to
  the board.
* If the device vanishes (unplugged, board reboot) the bridge says so once, retries opening
  it every ``reopen_s`` and starts a fresh session (fresh physics) when it is back.
"""

from __future__ import annotations

import select
import socket
import threading
import time
from typing import Callable

import serial

from tiltsil.config import VehicleConfig

from .faults import FaultLog, stderr_log
from .session import LockstepSession, unknown_totals, Outbox, SessionOptions

GCS_PORT = 14550
API_PORT = 14540


class HitlBridge:
    def __init__(
        self,
        cfg: VehicleConfig,
        make_physics: Callable[[int], tuple[object, object]],
        device: str,
        baud: int = 921600,
        *,
        bind_host: str = "127.0.0.1",
        gcs_addr: tuple[str, int] = ("127.0.0.1", GCS_PORT),
        api_addr: tuple[str, int] | None = ("127.0.0.1", API_PORT),
        log: Callable[[str], None] | None = None,
        reopen_s: float = 1.0,
        options: SessionOptions | None = None,
    ):
        self.cfg = cfg
        self.make_physics = make_physics
        self.device = device
        self.baud = baud
        self.log = log or stderr_log
        self.faults = FaultLog(self.log)
        self.reopen_s = reopen_s
        self.options = options or SessionOptions(hitl=True, speed_factor=1.0)
        self.options.hitl = True
        self.stop_event = threading.Event()
        self.session: LockstepSession | None = None
        self.sessions: list[dict] = []
        self.opens = 0
        self.device_lost = 0
        self.ser: serial.Serial | None = None
        self.udp: list[tuple[socket.socket, tuple[str, int]]] = []
        for addr in (gcs_addr, api_addr):
            if addr is None:
                continue
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((bind_host, 0))
            s.setblocking(False)
            self.udp.append((s, addr))
        self.status_every_s = 10.0
        self._last_status = time.monotonic()
        self.ready = threading.Event()

    def stop(self) -> None:
        self.stop_event.set()

    # ------------------------------------------------------------------ serial
    def _open(self) -> bool:
        try:
            self.ser = serial.Serial(self.device, self.baud, timeout=0, write_timeout=1.0)
        except (serial.SerialException, OSError) as e:
            if self.opens == 0 and self.device_lost == 0 and not getattr(self, "_open_fail_logged", False):
                self.log(f"tiltsil bridge: cannot open {self.device} ({e}); retrying every {self.reopen_s:g} s")
                self._open_fail_logged = True
            return False
        self._open_fail_logged = False
        self.opens += 1
        physics, sensors = self.make_physics(self.opens - 1)
        self.session = LockstepSession(self.cfg, physics, sensors, self.options, self.faults, self.log)
        self.log(f"tiltsil bridge: HITL on {self.device} @ {self.baud} baud; heartbeats until the board answers")
        self._write(self.session.start(time.monotonic()))
        return True

    def _lost(self, why: str) -> None:
        self.device_lost += 1
        self.log(f"tiltsil bridge: serial device {self.device} lost ({why}); retrying every {self.reopen_s:g} s")
        self._end_session(why)
        self._open_fail_logged = True  # the loss itself was reported

    def _end_session(self, why: str) -> None:
        if self.session is not None:
            self.session.close()
            st = self.session.status()
            st["ended"] = why
            self.sessions.append(st)
            self.session = None
        if self.ser is not None:
            try:
                self.ser.close()
            except (serial.SerialException, OSError):
                pass
            self.ser = None

    def _write(self, out: Outbox) -> None:
        if out.to_peer and self.ser is not None:
            try:
                self.ser.write(b"".join(out.to_peer))
            except (serial.SerialException, OSError) as e:
                self._lost(str(e))
                return
        for frame in out.to_gcs:
            for s, addr in self.udp:
                try:
                    s.sendto(frame, addr)
                except OSError:
                    pass  # nobody listening there (yet)

    # ------------------------------------------------------------------ loop
    def serve(self) -> None:
        self.ready.set()
        try:
            while not self.stop_event.is_set():
                try:
                    if self.ser is None:
                        if not self._open():
                            self.stop_event.wait(self.reopen_s)
                            continue
                    self._once()
                except Exception as e:  # noqa: BLE001 - a bug must not take the bridge down
                    import traceback

                    self.faults.counts["internal_error"] += 1
                    self.log("tiltsil bridge: internal error, restarting the session:\n" + "".join(traceback.format_exception(e)).rstrip())
                    self._end_session(f"internal error: {e}")
                    self.stop_event.wait(self.reopen_s)
        finally:
            self._end_session("bridge stopping")
            for s, _ in self.udp:
                s.close()

    def _once(self) -> None:
        sess = self.session
        now = time.monotonic()
        wait = min(0.05, sess.next_wakeup(now))
        fds = [self.ser.fileno()] + [s for s, _ in self.udp]
        try:
            r, _, _ = select.select(fds, [], [], wait)
        except (OSError, ValueError) as e:
            self._lost(str(e))
            return
        if self.ser.fileno() in r:
            try:
                data = self.ser.read(65536)
            except (serial.SerialException, OSError) as e:
                self._lost(str(e))
                return
            if data:
                self._write(sess.receive(data, time.monotonic()))
                if self.ser is None:
                    return
        for s, _ in self.udp:
            if s in r:
                while True:
                    try:
                        data, _src = s.recvfrom(65536)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        break  # e.g. ICMP port unreachable reported on a UDP socket
                    self._write(sess.receive_gcs(data, time.monotonic()))
        if self.ser is not None:
            self._write(sess.tick(time.monotonic()))
        now = time.monotonic()
        if now - self._last_status >= self.status_every_s:
            self._last_status = now
            st = sess.status()
            self.log(f"tiltsil bridge: HITL {st['phase']}, sim t = {st['sim_time_us'] / 1e6:.1f} s, {st['steps']} steps")
            self.faults.maybe_summarise()

    def status(self) -> dict:
        sessions = list(self.sessions)
        if self.session is not None:
            sessions.append(self.session.status())
        return {
            "mode": "hitl",
            "link": f"serial://{self.device}:{self.baud}",
            "peers": self.opens,
            "device_lost": self.device_lost,
            "steps": sum(s["steps"] for s in sessions),
            "timeouts": 0,
            "faults": self.faults.as_dict(),
            "unknown_ids": unknown_totals(sessions),
            "gcs_unknown_ids": unknown_totals(sessions, "gcs_unknown_ids"),
            "sim_time_us": sessions[-1]["sim_time_us"] if sessions else 0,
            "udp": [f"{a[0]}:{a[1]}" for _, a in self.udp],
            "sessions": sessions,
        }
