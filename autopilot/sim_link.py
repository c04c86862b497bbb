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

MAV_CMD_SET_MESSAGE_INTERVAL = 511
HIL_STATE_QUATERNION_ID = 115
LOCKSTEP_FLAG = 1


class SimLinkClosed(ConnectionError):
    """The simulator closed the TCP connection."""


class SimLink:
    def __init__(self, host: str = "127.0.0.1", port: int = 4560, sysid: int = 1, compid: int = 1,
                 state_interval_us: int = 4000):
        self.host, self.port = host, port
        self.state_interval_us = state_interval_us
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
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
    def _send(self, msg) -> None:
        buf = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        assert self.sock is not None
        self.sock.setblocking(True)
        try:
            self.sock.sendall(buf)
        except (BrokenPipeError, ConnectionResetError) as e:
            raise SimLinkClosed(str(e)) from e
        finally:
            self.sock.setblocking(False)

    def send_hello(self, armed: bool = False) -> None:
        """The one HEARTBEAT and the HIL_STATE_QUATERNION interval request PX4 sends on connect."""
        base = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
        self._send(self.mav.heartbeat_encode(0, mavlink2.MAV_AUTOPILOT_PX4, base, 0, 0))
        self._send(self.mav.command_long_encode(0, 0, MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                HIL_STATE_QUATERNION_ID, self.state_interval_us, 0, 0, 0, 0, 0))

    def send_actuators(self, time_usec: int, controls, armed: bool) -> None:
        ctl = [float(c) for c in controls] if armed else [0.0] * 16
        ctl = (ctl + [0.0] * 16)[:16]
        mode = (mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | 1) if armed else 1
        self._send(self.mav.hil_actuator_controls_encode(int(time_usec), ctl, mode, LOCKSTEP_FLAG))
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
            msgs = self.mav.parse_buffer(data)
            if msgs:
                for m in msgs:
                    if m.get_type() != "BAD_DATA":
                        out.append(m)
            if len(data) < 65536:
                break
        self.rx_messages += len(out)
        return out
