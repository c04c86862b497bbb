"""Jitter of the HITL sensor stream as a board receives it. A script, not a test.

    python benchmarks/hitl_jitter.py [--config paper_pil] [--seconds 20] [--baud 921600]

``tiltsil bridge --link serial://<pty>:BAUD`` (a subprocess, as a user runs it) on one end of a
pseudo-terminal; this script plays the board on the other: one HEARTBEAT, then
HIL_ACTUATOR_CONTROLS at 200 Hz (as PX4's HIL stream does, armed, hover-ish outputs) while
it stamps every HIL_SENSOR with ``time.perf_counter()`` at reception -- what PX4 does
(``handle_message_hil_sensor`` stamps samples with its clock when they arrive). Prints:

* inter-arrival time of HIL_SENSOR (target 4000 us): mean, standard deviation, p50/p95/p99,
  max, and the share of gaps longer than 2 intervals;
* how many samples arrived in the same read as the previous one (PX4 would stamp them alike);
* gaps in HIL_SENSOR ``time_usec`` (intervals the bridge stepped but did not send because it
  was late: ``sensors_coalesced``) and the ratio of sim time to wall time.

The figures include this script's own scheduling (one Python process reading the pty); on a
Pixhawk, USB CDC adds its own latency (1 ms frames) that a pty does not have.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import subprocess
import sys
import time
import tty
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._machine import machine_line  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="paper_pil")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--baud", type=int, default=921600)
    a = ap.parse_args(argv)
    print(machine_line(), flush=True)

    from tiltsil.bridge.mavlink_io import Parser

    master, slave = os.openpty()
    tty.setraw(slave)
    dev = os.ttyname(slave)
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    gcs_port = s.getsockname()[1]
    br = subprocess.Popen([sys.executable, "-m", "tiltsil", "bridge", "--config", a.config, "--link", f"serial://{dev}:{a.baud}",
                           "--api-port", "0", "--gcs-port", str(gcs_port), "--json", "--quiet"],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = Parser()
    arrivals, stamps, same_read = [], [], 0
    try:
        # wait for the bridge's first heartbeat, then answer: it starts streaming
        end = time.monotonic() + 120
        while time.monotonic() < end:
            r, _, _ = select.select([master], [], [], 1.0)
            if r and any(getattr(m, "get_type", lambda: "")() == "HEARTBEAT" for m in parser.feed(os.read(master, 4096))):
                break
        else:
            raise SystemExit("the bridge sent no heartbeat within 120 s")
        os.write(master, bytes(mav.heartbeat_encode(2, 12, 0, 0, 3).pack(mav)))
        t0 = time.perf_counter()
        next_act = t0
        hover = [0.45] * 4 + [0.0] * 12
        while True:
            now = time.perf_counter()
            if now - t0 > a.seconds:
                break
            if now >= next_act:
                os.write(master, bytes(mav.hil_actuator_controls_encode(int(now * 1e6), hover, 1 | 128, 0).pack(mav)))
                next_act += 0.005
            r, _, _ = select.select([master], [], [], max(0.0, next_act - time.perf_counter()))
            if not r:
                continue
            data = os.read(master, 65536)
            t = time.perf_counter()
            first = True
            for m in parser.feed(data):
                if getattr(m, "get_type", lambda: "")() == "HIL_SENSOR":
                    if not first:
                        same_read += 1
                    first = False
                    arrivals.append(t)
                    stamps.append(int(m.time_usec))
    finally:
        br.terminate()
        out, _ = br.communicate(timeout=30)
        os.close(master)
        os.close(slave)
    st = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
    sess = (st.get("sessions") or [{}])[-1]
    dt = np.diff(np.array(arrivals)) * 1e6
    ds = np.diff(np.array(stamps))
    wall = arrivals[-1] - arrivals[0]
    sim = (stamps[-1] - stamps[0]) * 1e-6
    print(f"HIL_SENSOR at the board: {len(arrivals)} samples in {wall:.1f} s ({len(arrivals) / wall:.1f} Hz; target 250 Hz)")
    print(f"  inter-arrival [us]: mean {dt.mean():.0f}, std {dt.std():.0f}, p50 {np.percentile(dt, 50):.0f}, "
          f"p95 {np.percentile(dt, 95):.0f}, p99 {np.percentile(dt, 99):.0f}, max {dt.max():.0f}; "
          f"> 8000 us: {np.mean(dt > 8000) * 100:.2f} %")
    print(f"  arrived in the same read as the previous sample: {same_read} ({same_read / len(arrivals) * 100:.2f} %)")
    print(f"  time_usec gaps (intervals stepped, not sent): {int(np.sum(ds // 4000 - 1))}; bridge sensors_coalesced "
          f"{sess.get('sensors_coalesced')}; sim/wall time {sim / wall:.4f}")
    print(f"  bridge faults {st.get('faults')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
