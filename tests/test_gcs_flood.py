"""Flood resilience (issue 16 §3): a 40,000 messages/s MAVLink flood (tests/flood.py) on the
autopilot's GCS link while it hovers against the real bridge in lockstep at speed factor 1.
Asserted: no lockstep timeout at all (the bridge's own count, 1 s bound), the GCS input handled
within its budget (per step and per 4 ms of wall time), the vehicle keeps holding its
altitude (its LOCAL_POSITION_NED, on the other, un-flooded link), a command sent in the
middle of the flood is ACKed, and the excess was dropped and counted (``gcs_dropped``). The
wall speed is printed, never asserted. Bounded: FLOOD_S seconds, loopback only."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import time
from pathlib import Path

from _procs import Proc, free_port
from pymavlink.dialects.v20 import common as M
from test_faces_fuzz import HOVER_Z, Gcs, _take_off

FLOOD_RATE = 40_000
FLOOD_S = 5.0


def test_flood_keeps_lockstep_and_tracking():
    bport = free_port()
    flood_port = free_port(socket.SOCK_DGRAM)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # where the flooded link's answers go
    sink.bind(("127.0.0.1", 0))
    bridge = Proc(["bridge", "--config", "paper_pil", "--link", f"tcp://127.0.0.1:{bport}", "--speed-factor", "1",
                   "--lockstep-timeout-ms", "1000", "--json"])  # 1 s: no scheduling stall of a loaded machine
    gcs = Gcs()
    ap = Proc(["autopilot", "--config", "paper_pil", "--sim-port", str(bport), "--mavsdk-local-port", str(gcs.ap_port),
               "--mavsdk-port", str(gcs.port), "--qgc-local-port", str(flood_port), "--qgc-port",
               str(sink.getsockname()[1]), "--param", "COM_OF_LOSS_T=600", "--json"])
    flooder = None
    w_start = time.monotonic()
    try:
        bridge.wait_line("lockstep engaged", 180)
        gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and m.system_status == M.MAV_STATE_STANDBY, 60, "STANDBY")
        _take_off(gcs)
        settled = 0  # the take-off's transient over: 30 samples (1 s of sim time) within 5 cm
        end = time.monotonic() + 60
        while settled < 30 and time.monotonic() < end:
            settled = settled + 1 if abs(gcs.z() - HOVER_Z) < 0.05 else 0
        assert settled >= 30
        t_sim0 = gcs.wait(lambda m: m.get_type() == "ATTITUDE_QUATERNION", 10).time_boot_ms
        w0 = time.monotonic()
        flooder = subprocess.Popen([sys.executable, str(Path(__file__).with_name("flood.py")), str(flood_port),
                                    str(FLOOD_RATE), str(FLOOD_S)], stdout=subprocess.PIPE, text=True)
        zs, acked = [], None
        while flooder.poll() is None:
            for m in gcs.recv(0.2):
                if m.get_type() == "LOCAL_POSITION_NED":
                    zs.append(m.z)
            if acked is None and len(zs) > 5:  # mid-flood: a command on the other link is answered
                acked = gcs.command(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1, timeout=10)
        stats = json.loads(flooder.stdout.read())
        wall = time.monotonic() - w0
        t_sim1 = gcs.wait(lambda m: m.get_type() == "ATTITUDE_QUATERNION", 10).time_boot_ms
        print(f"flood: {stats['messages']} messages in {stats['wall_s']} s ({stats['messages'] / stats['wall_s']:.0f}/s); "
              f"sim advanced {(t_sim1 - t_sim0) / 1e3:.2f} s in {wall:.2f} s of wall time")
        assert acked == M.MAV_RESULT_ACCEPTED
        assert len(zs) > 5 and all(abs(z - HOVER_Z) < 0.3 for z in zs), (min(zs), max(zs))
        assert all(math.isfinite(z) for z in zs)
        assert ap.alive() and bridge.alive()
    finally:
        if flooder is not None and flooder.poll() is None:
            flooder.kill()
        code, out = ap.stop()
        bcode, bout = bridge.stop()
        gcs.close()
        sink.close()
    wall_ms = (time.monotonic() - w_start) * 1e3
    st, bst = json.loads(out), json.loads(bout)
    assert bst["timeouts"] == 0, bst["sessions"]  # the lockstep never waited 1 s on the autopilot
    # bounded by construction: at most the budget per step, plus one per 4 ms of wall time
    from tiltsil.autopilot.runner import GCS_BUDGET_PER_STEP

    assert st["gcs_handled"] <= GCS_BUDGET_PER_STEP * (st["sensor_steps"] + wall_ms / 4 + 1), st
    assert st["unanswered_steps"] == 0 and st["stage_failures"] == {}, st
    assert st["gcs_dropped"] > st["gcs_handled"] > 0, st  # a flood: most of it beyond the input budget
    assert st["armed"] and st["mode"] == "HOLD"
