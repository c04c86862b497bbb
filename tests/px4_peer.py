"""A PX4-SITL-side test peer for contract tests and benchmarks, built on the one PX4-side
simulator link, :class:`tiltsil.autopilot.sim_link.SimLink` (connect as a TCP client, one
HEARTBEAT and one ``SET_MESSAGE_INTERVAL(115)``, one HIL_ACTUATOR_CONTROLS per HIL_SENSOR
stamped with its ``time_usec``), with no autopilot logic: the controls come from
``controls_fn(sensor_msg)`` (default: disarmed, all zero). Test-only: not shipped."""

from __future__ import annotations

import select
import time
from dataclasses import dataclass, field
from typing import Callable

from tiltsil.autopilot.sim_link import SimLink, SimLinkClosed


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
        self.link = SimLink(self.host, self.port, sysid=self.sysid, state_interval_us=5000)
        self.mav = self.link.mav
        self.sensors_seen = 0
        self.answers_sent = 0

    @property
    def sock(self):
        return self.link.sock

    def connect(self, timeout: float = 5.0) -> None:
        deadline = time.monotonic() + timeout
        if not self.link.connect(lambda: time.monotonic() > deadline, retry_s=0.01):
            raise TimeoutError(f"nothing accepted on tcp://{self.host}:{self.port} within {timeout} s")
        if self.request_ground_truth:
            self.link.send_hello()
        else:
            self.send(self.mav.heartbeat_encode(0, 12, 0, 0, 0))

    def send(self, msg) -> None:
        self.link.send(msg)

    def send_raw(self, data: bytes) -> None:
        self.link.write(data)

    def actuator_msg(self, time_usec: int, controls=None, mode: int = 1, flags: int | None = None):
        c = list(controls) if controls is not None else [0.0] * 16
        c = (c + [0.0] * 16)[:16]
        return self.mav.hil_actuator_controls_encode(
            int(time_usec), c, mode, (1 if self.lockstep else 0) if flags is None else flags
        )

    def read(self, timeout: float = 1.0) -> list[Received]:
        """Read what is available (waiting up to ``timeout`` for the first bytes)."""
        r, _, _ = select.select([self.link.sock], [], [], timeout)
        if not r:
            return []
        try:
            msgs = self.link.read()
        except SimLinkClosed as e:
            raise ConnectionError("bridge closed the connection") from e
        out = []
        for m in msgs:
            rr = Received(m.get_type(), m, time.monotonic())
            self.received.append(rr)
            out.append(rr)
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
        self.link.close()

    def of_type(self, name: str) -> list:
        return [r.msg for r in self.received if r.name == name]
