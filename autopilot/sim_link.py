"""PX4's side of the simulator link (``simulator_mavlink``), as a TCP client.

As PX4 does (SimulatorMavlink::run): connect to the simulator's TCP server on ``4560 + instance``,
retrying until it accepts, set TCP_NODELAY, send one HEARTBEAT (autopilot 12, base_mode 128 when
armed) and one ``COMMAND_LONG SET_MESSAGE_INTERVAL(115 HIL_STATE_QUATERNION, 4000 µs)``, then
answer every HIL_SENSOR with exactly one HIL_ACTUATOR_CONTROLS (``flags`` = 1 lockstep, ``mode``
129 armed / 1 disarmed, ``time_usec`` = the sensor's, all controls 0 while disarmed). No periodic
heartbeat on this link (PX4 sends none either).
"""

from __future__ import annotations

import errno
import socket
import time
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink2

from tiltsil.bridge.mavlink_io import BadFrame, FramePacker, Parser, UnknownFrame

MAV_CMD_SET_MESSAGE_INTERVAL = mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
HIL_STATE_QUATERNION_ID = mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
LOCKSTEP_FLAG = mavlink2.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP
_MODE_DISARMED = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED  # 1
_MODE_ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | _MODE_DISARMED  # 129
_ZEROS16 = [0.0] * 16
_ACTUATORS = FramePacker(mavlink2.MAVLink_hil_actuator_controls_message)  # wire: time_usec, flags, controls[16], mode


class SimLinkClosed(ConnectionError):
    """The simulator closed the TCP connection."""


class SimLink:
    def __init__(self, host: str = "127.0.0.1", port: int = 4560, sysid: int = 1, compid: int = 1,
                 state_interval_us: int = 4000):
        self.host, self.port = host, port
        self.state_interval_us = state_interval_us
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.parser = Parser()  # the bridge's framing: every good frame after damaged bytes
        self.bad_frames = 0
        self.unknown_frames = 0  # frames of ids outside the dialect (not faults; ignored here)
        self.sock: socket.socket | None = None
        self.rx_messages = 0
        self.tx_actuators = 0
        self.bytes_rx = 0

    # ------------------------------------------------------------------ connection
    def connect(self, should_stop: Callable[[], bool] = lambda: False, retry_s: float = 0.005,
                on_wait: Callable[[], None] | None = None, log: Callable[[str], None] | None = None) -> bool:
        """Connect, retrying every ``retry_s`` until the simulator accepts or ``should_stop()``.
        ``on_wait`` runs between attempts (the runner services the GCS link there)."""
        if log:
            log(f"Waiting for simulator to accept connection on TCP port {self.port}")
        while not should_stop():
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            try:
                s.connect((self.host, self.port))
            except OSError as e:
                s.close()
                if e.errno not in (errno.ECONNREFUSED, errno.ECONNRESET, errno.ETIMEDOUT, errno.EHOSTUNREACH, None):
                    raise
                if on_wait:
                    on_wait()
                time.sleep(retry_s)
                continue
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            s.setblocking(False)
            self.sock = s
            if log:
                log(f"Simulator connected on TCP port {self.port}.")
            return True
        return False

    def fileno(self) -> int:
        return self.sock.fileno() if self.sock else -1

    def close(self) -> None:
        if self.sock:
            try:
                self.sock.close()
            finally:
                self.sock = None

    # ------------------------------------------------------------------ I/O
    def send(self, msg) -> None:
        """Pack and send one message."""
        self._send(msg)

    def write(self, buf: bytes) -> None:
        """Send raw bytes (tests: damaged frames)."""
        self._write(buf)

    def _send(self, msg) -> None:
        buf = msg.pack(self.mav)  # pymavlink frames it (one pack per message)
        self.mav.seq = (self.mav.seq + 1) % 256
        self._write(buf)

    def _write(self, buf: bytes) -> None:
        """Write ``buf`` whole. The socket is non-blocking: one ``send`` normally takes all of
        a frame this small; only when the kernel buffer is full does it fall back to a blocking
        ``sendall`` of the rest (two extra system calls, off the common path)."""
        sock = self.sock
        assert sock is not None
        try:
            n = sock.send(buf)
        except (BlockingIOError, InterruptedError):
            n = 0
        except (BrokenPipeError, ConnectionResetError) as e:
            raise SimLinkClosed(str(e)) from e
        if n == len(buf):
            return
        sock.setblocking(True)
        try:
            sock.sendall(buf[n:])
        except (BrokenPipeError, ConnectionResetError) as e:
            raise SimLinkClosed(str(e)) from e
        finally:
            sock.setblocking(False)

    def send_hello(self, armed: bool = False) -> None:
        """The one HEARTBEAT and the HIL_STATE_QUATERNION interval request PX4 sends on connect."""
        base = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
        self._send(self.mav.heartbeat_encode(0, mavlink2.MAV_AUTOPILOT_PX4, base, 0, 0))
        self._send(self.mav.command_long_encode(0, 0, MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                HIL_STATE_QUATERNION_ID, self.state_interval_us, 0, 0, 0, 0, 0))

    def send_actuators(self, time_usec: int, controls, armed: bool) -> None:
        """One HIL_ACTUATOR_CONTROLS. ``controls``: up to 16 values (a numpy array or a sequence);
        all 0 when disarmed. Packed straight from the values (bridge.mavlink_io.FramePacker)."""
        if armed:
            ctl = controls.tolist() if hasattr(controls, "tolist") else [float(c) for c in controls]
            if len(ctl) != 16:
                ctl = (ctl + _ZEROS16)[:16]
            mode = _MODE_ARMED
        else:
            ctl, mode = _ZEROS16, _MODE_DISARMED
        self._write(_ACTUATORS.frame(self, int(time_usec), LOCKSTEP_FLAG, *ctl, mode))
        self.tx_actuators += 1

    def read(self) -> list:
        """All complete messages now readable (non-blocking); raises SimLinkClosed on EOF."""
        assert self.sock is not None
        out = []
        while True:
            try:
                data = self.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionResetError as e:
                raise SimLinkClosed(str(e)) from e
            if not data:
                raise SimLinkClosed("simulator closed the connection")
            self.bytes_rx += len(data)
            for m in self.parser.feed(data):
                if isinstance(m, BadFrame):
                    self.bad_frames += 1
                elif isinstance(m, UnknownFrame):
                    self.unknown_frames += 1  # an id outside the dialect: nothing the simulator link uses
                else:
                    out.append(m)
            if len(data) < 65536:
                break
        self.rx_messages += len(out)
        return out
