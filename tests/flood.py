"""A bounded MAVLink flood on loopback, for tests/test_gcs_flood.py (and by hand):
``python tests/flood.py PORT RATE_MSG_S DURATION_S`` sends RATE messages per second of wall time
for DURATION seconds to 127.0.0.1:PORT -- MISSION_REQUEST_LIST, partial uploads (MISSION_COUNT and
a first item), PARAM_REQUEST_LIST, REQUEST_MESSAGE commands, heartbeats, garbage, and datagrams
packed with 100 messages -- then prints one JSON line (messages, datagrams, wall s) and
exits. It is a load generator: its pacing is its own business (it sleeps between batches); the
test waits on what it observes, never on this timing. Loopback only: the target host is fixed."""

from __future__ import annotations

import json
import random
import socket
import sys
import time

from pymavlink.dialects.v20 import common as M


def datagrams(seed: int = 16) -> list[tuple[bytes, int]]:
    """(datagram, number of messages in it), a mix that repeats."""
    rng = random.Random(seed)
    mav = M.MAVLink(None, srcSystem=254, srcComponent=190)

    def pk(msg) -> bytes:
        b = bytes(msg.pack(mav))
        mav.seq = (mav.seq + 1) % 256
        return b

    one = [
        pk(mav.mission_request_list_encode(1, 1, 0)),
        pk(mav.mission_request_list_encode(1, 1, 1)),
        pk(mav.mission_count_encode(1, 1, 5, 0)),
        pk(mav.mission_item_int_encode(1, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 0, 1, 0, 0, 0, 0,
                                       473977420, 85455940, 5.0, 0)),
        pk(mav.param_request_list_encode(1, 1)),
        pk(mav.command_long_encode(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)),
        pk(mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)),
        pk(mav.mission_set_current_encode(1, 1, 60000)),
    ]
    out = [(d, 1) for d in one] * 50  # mostly one message a datagram, as a GCS sends
    out.append((bytes(rng.randrange(256) for _ in range(300)), 0))
    out.append((b"".join(one[k % len(one)] for k in range(100)), 100))  # and one packed with 100
    return out


def flood(port: int, rate: float, duration_s: float) -> dict:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setblocking(False)
    mix = datagrams()
    per_cycle = sum(n for _, n in mix) or 1
    msgs = dgrams = 0
    t0 = time.monotonic()
    batch_s = 0.005
    while True:
        now = time.monotonic() - t0
        if now >= duration_s:
            break
        due = int(rate * min(duration_s, now + batch_s))
        while msgs < due:
            for d, n in mix:
                try:
                    s.sendto(d, ("127.0.0.1", port))
                except (BlockingIOError, ConnectionRefusedError, OSError):
                    pass
                dgrams += 1
                msgs += max(n, 1)
        time.sleep(batch_s)
    wall = time.monotonic() - t0
    s.close()
    return {"messages": msgs, "datagrams": dgrams, "wall_s": round(wall, 3), "per_cycle": per_cycle}


if __name__ == "__main__":
    print(json.dumps(flood(int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3]))), flush=True)
