"""HITL over a pseudo-terminal pair standing in for the Pixhawk's USB serial port: the bridge
opens the slave end with pyserial, the test plays the board on the master end and QGC /
MAVSDK on loopback UDP sockets."""

from __future__ import annotations

import os
import select
import socket
import threading
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from tiltsil.bridge.cli import physics_factory
from tiltsil.bridge.hitl import HitlBridge
from tiltsil.bridge.mavlink_io import Parser
from tiltsil.config import load_vehicle

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.fixture(scope="module")
def cfg():
    return load_vehicle(CONFIGS / "paper_pil.toml")


class Board:
    def __init__(self, fd):
        self.fd = fd
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser = Parser()
        self.got = []

    def send(self, msg):
        os.write(self.fd, msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256

    def read(self, timeout=0.2):
        r, _, _ = select.select([self.fd], [], [], timeout)
        if not r:
            return []
        try:
            data = os.read(self.fd, 65536)
        except OSError:
            return []
        msgs = [m for m in self.parser.feed(data) if hasattr(m, "get_type")]
        self.got += msgs
        return msgs

    def names(self):
        return [m.get_type() for m in self.got]


def _udp():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(5)
    return s


def _until(pred, step, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached")
        step()


def _count_opens(br) -> list:
    """Record every attempt of ``br`` to open its serial device (the list grows per attempt)."""
    attempts: list = []
    real = br._open

    def counting():
        attempts.append(time.monotonic())
        return real()

    br._open = counting
    return attempts


@pytest.fixture
def hitl(cfg):
    master, slave = os.openpty()
    dev = os.ttyname(slave)
    qgc, sdk = _udp(), _udp()
    lines: list[str] = []
    br = HitlBridge(
        cfg, physics_factory(cfg, 0), dev, 921600,
        gcs_addr=qgc.getsockname(), api_addr=sdk.getsockname(), log=lines.append, reopen_s=0.05,
    )
    th = threading.Thread(target=br.serve, daemon=True)
    th.start()
    state = {"master": master}
    yield br, Board(master), qgc, sdk, lines, state
    br.stop()
    th.join(timeout=10)
    assert not th.is_alive()
    for fd in (state["master"], slave):
        if fd is not None:
            try:
                os.close(fd)
            except OSError:
                pass
    qgc.close()
    sdk.close()


def test_hitl_heartbeats_forwarding_and_device_loss(hitl):
    br, board, qgc, sdk, lines, state = hitl
    # 1. only heartbeats until the board answers
    _until(lambda: board.names().count("HEARTBEAT") >= 3, board.read)
    assert set(board.names()) == {"HEARTBEAT"}
    assert br.session.time_us == 0
    # 2. the board answers: real-time sensors start, no lockstep, no ground truth
    board.send(board.mav.heartbeat_encode(2, 12, 0, 0, 3))
    board.send(board.mav.command_long_encode(0, 0, 511, 0, 115, 5000, 0, 0, 0, 0, 0))
    _until(lambda: board.names().count("HIL_SENSOR") >= 60, board.read)
    _until(lambda: "HIL_GPS" in board.names(), board.read)
    assert "HIL_STATE_QUATERNION" not in board.names()
    sensors = [m for m in board.got if m.get_type() == "HIL_SENSOR"]
    ts = [m.time_usec for m in sensors]
    # whole intervals, no waiting for answers; an interval missing between two samples is one
    # the bridge stepped but did not send (a late tick sends only its newest sample)
    assert all(b > a and (b - a) % 4000 == 0 for a, b in zip(ts, ts[1:]))
    assert sum((b - a) // 4000 - 1 for a, b in zip(ts, ts[1:])) <= br.session.sensors_coalesced
    # 3. board -> QGC and MAVSDK (all but the HIL actuator stream)
    data, bridge_gcs_addr = qgc.recvfrom(4096)
    m = Parser().feed(data)[0]
    assert m.get_type() == "HEARTBEAT" and m.type == 2
    data, bridge_api_addr = sdk.recvfrom(4096)
    assert Parser().feed(data)[0].get_type() == "HEARTBEAT"
    assert bridge_gcs_addr[0] == "127.0.0.1"
    board.send(board.mav.hil_actuator_controls_encode(0, [0.6] * 4 + [0.0] * 12, 1 | 32 | 128, 0b1111))
    board.send(board.mav.statustext_encode(6, b"hello qgc"))
    _until(lambda: br.session.cmd.armed, lambda: time.sleep(0.01))
    got = []
    while not any(x.get_type() == "STATUSTEXT" for x in got):
        got += Parser().feed(qgc.recvfrom(4096)[0])
    assert not any(x.get_type() == "HIL_ACTUATOR_CONTROLS" for x in got)
    # 4. QGC / MAVSDK -> board
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    qgc.sendto(gcs.param_request_list_encode(1, 1).pack(gcs), bridge_gcs_addr)
    sdk.sendto(gcs.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs), bridge_api_addr)
    _until(lambda: "PARAM_REQUEST_LIST" in board.names() and "COMMAND_LONG" in board.names(), board.read)
    # 5. the device vanishes: reported, retried, the bridge stays up
    attempts = _count_opens(br)
    os.close(state["master"])
    state["master"] = None
    _until(lambda: br.device_lost >= 1, lambda: time.sleep(0.02))
    _until(lambda: len(attempts) >= 3, lambda: time.sleep(0.02))  # a few reopen attempts, counted
    assert any("lost" in ln for ln in lines)
    assert sum("lost" in ln for ln in lines) == 1  # one line, not one per retry
    st = br.status()
    assert st["mode"] == "hitl" and st["device_lost"] == 1 and st["steps"] > 0


def test_hitl_device_missing_at_start_is_retried(cfg):
    lines: list[str] = []
    br = HitlBridge(cfg, physics_factory(cfg, 0), "/dev/does-not-exist-tiltsil", log=lines.append, reopen_s=0.02,
                    gcs_addr=("127.0.0.1", 9), api_addr=None)
    attempts = _count_opens(br)
    th = threading.Thread(target=br.serve, daemon=True)
    th.start()
    _until(lambda: len(attempts) >= 3, lambda: time.sleep(0.02))  # retried, counted
    br.stop()
    th.join(timeout=5)
    assert not th.is_alive()
    assert sum("cannot open" in ln for ln in lines) == 1
    assert br.status()["peers"] == 0
