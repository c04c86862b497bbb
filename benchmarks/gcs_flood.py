"""Sim time under a GCS flood: ``python benchmarks/gcs_flood.py [--rate 40000] [--seconds 10]``.

Starts ``tiltsil bridge`` (speed factor 1, the default 100 ms lockstep bound) and ``tiltsil
autopilot`` on loopback, takes off, then measures sim seconds per wall second for ``--seconds``
without a flood and for ``--seconds`` under a flood of ``--rate`` messages/s on the autopilot's
GCS link (tests/flood.py), and for ``--seconds`` with the same flood sent to a port nobody reads
(the control: what the flooder's own CPU costs on this machine). Prints the machine line and one JSON object: both rates, the flood's
achieved rate, the bridge's lockstep timeouts over the whole run, the autopilot's gcs_dropped.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
from _machine import machine, machine_line  # noqa: E402
from _procs import Proc, free_port  # noqa: E402
from pymavlink.dialects.v20 import common as M  # noqa: E402
from test_faces_fuzz import Gcs, _take_off  # noqa: E402


def sim_rate(gcs: Gcs, seconds: float) -> float:
    def t_sim():
        return gcs.wait(lambda m: m.get_type() == "ATTITUDE_QUATERNION", 10).time_boot_ms * 1e-3

    s0, w0 = t_sim(), time.monotonic()
    end = w0 + seconds
    while time.monotonic() < end:
        gcs.recv(0.2)
    return (t_sim() - s0) / (time.monotonic() - w0)


def main(argv=None) -> int:
    ap_ = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap_.add_argument("--rate", type=float, default=40000.0)
    ap_.add_argument("--seconds", type=float, default=10.0)
    ap_.add_argument("--json", action="store_true", help="one JSON object after the machine line")
    a = ap_.parse_args(argv)
    m = machine()
    bport, flood_port = free_port(), free_port(socket.SOCK_DGRAM)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    bridge = Proc(["bridge", "--config", "paper_pil", "--link", f"tcp://127.0.0.1:{bport}", "--speed-factor", "1", "--json"])
    gcs = Gcs()
    ap = Proc(["autopilot", "--config", "paper_pil", "--sim-port", str(bport), "--mavsdk-local-port", str(gcs.ap_port),
               "--mavsdk-port", str(gcs.port), "--qgc-local-port", str(flood_port), "--qgc-port", str(sink.getsockname()[1]),
               "--param", "COM_OF_LOSS_T=600", "--json"])
    try:
        bridge.wait_line("lockstep engaged", 180)
        gcs.wait(lambda x: x.get_type() == "HEARTBEAT" and x.system_status == M.MAV_STATE_STANDBY, 60, "STANDBY")
        _take_off(gcs)
        quiet = sim_rate(gcs, a.seconds)
        fl = subprocess.Popen([sys.executable, str(HERE.parent / "tests" / "flood.py"), str(flood_port), str(a.rate),
                               str(a.seconds)], stdout=subprocess.PIPE, text=True)
        flooded = sim_rate(gcs, a.seconds)
        fstats = json.loads(fl.communicate(timeout=60)[0])
        # control: the same flood to a port nobody reads (the flooder's own CPU, not the autopilot's work)
        ctl = subprocess.Popen([sys.executable, str(HERE.parent / "tests" / "flood.py"), str(free_port(socket.SOCK_DGRAM)),
                                str(a.rate), str(a.seconds)], stdout=subprocess.PIPE, text=True)
        control = sim_rate(gcs, a.seconds)
        ctl.communicate(timeout=60)
    finally:
        _, out = ap.stop()
        _, bout = bridge.stop()
        gcs.close()
        sink.close()
    st, bst = json.loads(out), json.loads(bout)
    res = {"sim_per_wall_quiet": round(quiet, 3), "sim_per_wall_flood": round(flooded, 3),
           "sim_per_wall_flood_elsewhere": round(control, 3),
           "flood_msgs_per_s": round(fstats["messages"] / fstats["wall_s"]),
           "lockstep_timeouts_100ms": bst["timeouts"], "gcs_dropped": st["gcs_dropped"],
           "gcs_handled": st["gcs_handled"], "stage_failures": st["stage_failures"],
           "max_step_wall_ms": st["max_step_wall_ms"]}
    print(machine_line(m))
    if a.json:
        print(json.dumps({"machine": m, **res, "flood": fstats}))
        return 0
    for k, v in res.items():
        print(f"{k:30s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
