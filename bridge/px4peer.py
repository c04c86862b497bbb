"""A minimal PX4-SITL-side protocol client, for contract tests and benchmarks.

It follows PX4 v1.15 ``SimulatorMavlink``'s rules on the simulator link -- connect as a TCP
client, send one HEARTBEAT (autopilot 12) and one ``COMMAND_LONG SET_MESSAGE_INTERVAL(115,
5000 us)``, then answer each ``HIL_SENSOR`` with exactly one ``HIL_ACTUATOR_CONTROLS``
stamped with that sensor's ``time_usec`` and the lockstep flag -- and has no autopilot logic:
the controls it sends come from ``controls_fn(sensor_msg)`` (default: disarmed, all zero).
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass, field
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink2

from .mavlink_io import Parser


@dataclass
class Received:
    name: str
    msg: object
    wall: float


@dataclass
class Px4TestPeer:
    host: str = "127.0.0.1"
    port: int = 4560
    sysid: int = 1
    request_ground_truth: bool = True
    lockstep: bool = True
    answer_from: int = 0  # ignore the first N HIL_SENSORs (PX4 still booting)
    controls_fn: Callable[[object], tuple[list[float], int]] | None = None
    received: list[Received] = field(default_factory=list)

    def __post_init__(self):
        self.mav = mavlink2.MAVLink(None, srcSystem=self.sysid, srcComponent=1)
        self.parser = Parser()
        self.sock: socket.socket | None = None
        self.sensors_seen = 0
        self.answers_sent = 0
        self.bad = []

    def connect(self, timeout: float = 5.0) -> None:
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.sock = socket.create_connection((self.host, self.port), timeout=timeout)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.01)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.send(self.mav.heartbeat_encode(0, 12, 0, 0, 0))
        if self.request_ground_truth:
            self.send(
                self.mav.command_long_encode(
                    0, 0, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 115, 5000, 0, 0, 0, 0, 0
                )
            )

    def send(self, msg) -> None:
        self.send_raw(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256

    def send_raw(self, data: bytes) -> None:
        self.sock.sendall(data)

    def actuator_msg(self, time_usec: int, controls=None, mode: int = 1, flags: int | None = None):
        c = list(controls) if controls is not None else [0.0] * 16
        c = (c + [0.0] * 16)[:16]
        return self.mav.hil_actuator_controls_encode(
            int(time_usec), c, mode, (1 if self.lockstep else 0) if flags is None else flags
        )

    def read(self, timeout: float = 1.0) -> list[Received]:
        """Read what is available (waiting up to ``timeout`` for the first bytes)."""
        self.sock.settimeout(timeout)
        try:
            data = self.sock.recv(65536)
        except socket.timeout:
            return []
        if not data:
            raise ConnectionError("bridge closed the connection")
        out = []
        for m in self.parser.feed(data):
            if not hasattr(m, "get_type"):
                self.bad.append(m)
                continue
            r = Received(m.get_type(), m, time.monotonic())
            self.received.append(r)
            out.append(r)
        return out

    def run(self, answers: int, timeout: float = 5.0, answer: bool = True) -> None:
        """Read and answer HIL_SENSORs until ``answers`` answers have been sent."""
        target = self.answers_sent + answers
        deadline = time.monotonic() + timeout
        while self.answers_sent < target:
            if time.monotonic() > deadline:
                raise TimeoutError(f"only {self.answers_sent} answers sent")
            for r in self.read(timeout=0.5):
                if r.name == "HIL_SENSOR":
                    self.sensors_seen += 1
                    if answer and self.sensors_seen > self.answer_from:
                        self.answer(r.msg)

    def answer(self, sensor_msg) -> None:
        if self.controls_fn is not None:
            controls, mode = self.controls_fn(sensor_msg)
        else:
            controls, mode = None, 1
        self.send(self.actuator_msg(sensor_msg.time_usec, controls, mode))
        self.answers_sent += 1

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def of_type(self, name: str) -> list:
        return [r.msg for r in self.received if r.name == name]
