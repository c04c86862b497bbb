"""PX4's own HITL code, on the host, in CI: ``tiltsil sitl --hitl`` starts PX4's non-lockstep
build (``../shared/px4-sitl/bin-nolockstep/px4``) on tiltsil's HITL start-up (``SYS_HITL 1``,
``sensors -h``, ``commander -h``, ``pwm_out_sim -m hil``, ``mavlink`` on a serial device) with the
vehicle's airframe, joined by a software null-modem to ``tiltsil bridge --link serial://...``,
the serial code path of a Pixhawk. ``tiltsil mission run --connect`` flies a waypoint mission
through it; a ground-station socket on UDP 14550 receives PX4's EVENT messages (id 410, not in
the bridge's dialect) through the bridge, each frame intact (its CRC checks with EVENT's
CRC_EXTRA computed here from the message definition).

PX4 uses fixed ports (14540, 14550) and /tmp/px4_lock-N: run in a private network + mount
namespace (``unshare -rnm sh -c 'mount -t tmpfs none /tmp; ip link set lo up; pytest ...'``).
Real time (non-lockstep): the mission is short. Waits are on printed lines with timeouts.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from _lines import Lines

from tiltsil.bridge.mavlink_io import Parser, UnknownFrame
from tiltsil.bridge.px4_sitl import find_build

ROOT = Path(__file__).resolve().parents[1]
BUILD = find_build(os.environ.get("TILTSIL_PX4"), search=(ROOT.parent / "shared" / "px4-sitl",))
pytestmark = pytest.mark.skipif(BUILD is None or not (BUILD.root / "bin-nolockstep" / "px4").is_file(),
                                reason="no PX4 non-lockstep build (../shared/px4-sitl/bin-nolockstep)")

#: EVENT (id 410, common.xml) in wire order: (type, name, array length or 0)
EVENT_FIELDS = (("uint32_t", "id", 0), ("uint32_t", "event_time_boot_ms", 0), ("uint16_t", "sequence", 0),
                ("uint8_t", "destination_component", 0), ("uint8_t", "destination_system", 0),
                ("uint8_t", "log_levels", 0), ("uint8_t", "arguments", 40))


def _crc_extra(name: str, fields) -> int:
    """MAVLink's CRC_EXTRA of a message definition (the seed every frame's CRC ends with)."""
    from pymavlink import mavutil

    crc = mavutil.x25crc()
    crc.accumulate_str(name + " ")
    for typ, fname, n in fields:
        crc.accumulate_str(typ + " ")
        crc.accumulate_str(fname + " ")
        if n:
            crc.accumulate([n])
    return (crc.crc & 0xFF) ^ (crc.crc >> 8)


def _crc_ok(frame: bytes, extra: int) -> bool:
    from pymavlink import mavutil

    n = frame[1]
    crc = mavutil.x25crc(frame[1:10 + n])
    crc.accumulate([extra])
    return crc.crc == int.from_bytes(frame[10 + n:12 + n], "little")


def _port_free(port: int, kind=socket.SOCK_DGRAM) -> bool:
    s = socket.socket(socket.AF_INET, kind)
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


class _Gcs(threading.Thread):
    """A ground station on UDP 14550: every datagram the bridge forwards, parsed."""

    def __init__(self):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 14550))
        self.sock.settimeout(0.5)
        self.parser, self.items, self.done = Parser(), [], threading.Event()
        self.start()

    def run(self):
        while not self.done.is_set():
            try:
                data, _ = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            self.items += self.parser.feed(data)
        self.sock.close()


def test_waypoint_mission_through_px4_hitl_and_events_reach_the_gcs(tmp_path):
    if not (_port_free(14540) and _port_free(14550)):
        pytest.skip("UDP 14540/14550 taken: run in a private network namespace (unshare -rn)")
    gcs = _Gcs()
    sitl = subprocess.Popen([sys.executable, "-m", "tiltsil", "sitl", "--px4", str(BUILD.root), "--config", "paper_pil", "--hitl",
                             "--out", str(tmp_path / "sitl"), "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    lines = Lines(sitl.stderr)
    try:
        assert lines.wait_for("Ctrl-C stops both"), "".join(x for x in lines.lines if x)
        run = subprocess.run([sys.executable, "-m", "tiltsil", "mission", "run", str(ROOT / "tests" / "missions" / "hitl_short.toml"),
                              "--connect", "udpin://0.0.0.0:14540", "--json", "--out", str(tmp_path / "run")],
                             capture_output=True, text=True, cwd=ROOT, timeout=240)
    finally:
        if sitl.poll() is None:
            sitl.send_signal(signal.SIGINT)
        out = sitl.stdout.read()
        sitl.wait(timeout=60)
        gcs.done.set()
        gcs.join(5)
    events_seen = "\n".join(ln for ln in run.stderr.splitlines() if ln.lstrip().startswith("t ="))
    assert run.returncode == 0, events_seen + "\n" + run.stderr[-1500:] + "\n" + "".join(x for x in lines.lines[-12:] if x)
    s = json.loads(run.stdout)
    print({k: s.get(k) for k in ("status", "verdict", "steps_completed", "max_thrust_ratio", "autopilot_version")})
    assert s["status"] == "finished" and s["steps_completed"] == 3, (s.get("verdict_reasons"), s.get("statustexts"))
    assert "PX4" in s["autopilot_version"] and not s["full_pose"]
    st = json.loads(out)
    assert sitl.returncode == 130 and st["hitl"] and st["px4_exit"] == 0 and st["instance"] == 0
    assert Path(st["px4_binary"]).parent.name == "bin-nolockstep"
    console = Path(st["console"]).read_text()
    assert "Armed by external command" in console
    # PX4's MAVLink on the serial device at 921600 baud: 46080 B/s (> 5000 B/s: HIL mode on)
    assert f"data rate: 46080 B/s on {st['null_modem']['a']} @ 921600B" in console
    assert "Simulator connected" not in console  # no simulator_mavlink: PX4's HITL path, not SITL
    assert st["ulogs"] and all(Path(u).stat().st_size > 0 for u in st["ulogs"])
    b = st["bridge"]
    assert b["mode"] == "hitl" and "unknown_message" not in b["faults"]
    # PX4's EVENTs: forwarded by the bridge, all of them reached the GCS socket, each intact
    events = [it for it in gcs.items if isinstance(it, UnknownFrame) and it.msgid == 410]
    extra = _crc_extra("EVENT", EVENT_FIELDS)
    assert events and len(events) == b["unknown_ids"]["410"], (len(events), b["unknown_ids"])
    assert all(_crc_ok(e.data, extra) for e in events)
    seqs = [int.from_bytes(e.data[18:20], "little") for e in events]  # EVENT.sequence (payload offset 8)
    assert seqs == sorted(seqs) and len(set(seqs)) >= 2
    assert st["null_modem"]["dropped_bytes"] == 0
