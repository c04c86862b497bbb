"""The bridge's framing scan (bridge.mavlink_io.Parser) against pymavlink's own stream parser,
in the same run: cost per frame on a clean stream (one frame per read, as the lockstep sees it)
and intact frames delivered from a damaged stream (one byte dropped from one frame in five).

    python benchmarks/parser.py [--frames 20000] [--smoke]
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine, machine_line  # noqa: E402
from pymavlink.dialects.v20 import common as M  # noqa: E402

from tiltsil.bridge.mavlink_io import Encoder, Parser  # noqa: E402


class PymavlinkStream:
    """pymavlink's parser as a user would run it on a stream (robust_parsing)."""

    def __init__(self):
        self.mav = M.MAVLink(None)
        self.mav.robust_parsing = True

    def feed(self, data: bytes) -> list:
        return [m for m in (self.mav.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"
                and not m.get_type().startswith("UNKNOWN")]


def frames(n: int) -> list[bytes]:
    enc = Encoder()
    return [enc.pack(enc.mav.hil_actuator_controls_encode(t, [0.1] * 16, 129, 1)) for t in range(1, n + 1)]


def per_frame_us(make, fr, rounds: int = 3) -> float:
    best = float("inf")
    for _ in range(rounds):
        p = make()
        t0 = time.perf_counter()
        for f in fr:
            p.feed(f)
        best = min(best, time.perf_counter() - t0)
    return best / len(fr) * 1e6


def damaged_delivery(make, fr, chunk: int = 4096) -> tuple[int, int]:
    rng = random.Random(1)
    stream, intact = bytearray(), 0
    for k, f in enumerate(fr):
        if k % 5 == 0:
            j = rng.randrange(len(f))
            f = f[:j] + f[j + 1:]
        else:
            intact += 1
        stream += f
    p, got = make(), 0
    for i in range(0, len(stream), chunk):
        got += sum(1 for m in p.feed(bytes(stream[i:i + chunk])) if hasattr(m, "get_type"))  # messages only
    return got, intact


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--smoke", action="store_true", help="tiny size (CI)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    n = 500 if a.smoke else a.frames
    fr = frames(n)
    m = machine()
    res = {"machine": m, "frames": n}
    for name, make in (("tiltsil", Parser), ("pymavlink", PymavlinkStream)):
        got, intact = damaged_delivery(make, fr)
        res[name] = {"clean_us_per_frame": round(per_frame_us(make, fr), 2), "damaged_delivered": got,
                     "damaged_intact": intact, "damaged_lost_pct": round(100 * (1 - got / intact), 2)}
    if a.json:
        print(json.dumps(res))
        return 0
    print(machine_line(m))
    for name in ("tiltsil", "pymavlink"):
        r = res[name]
        print(f"{name:10s} clean {r['clean_us_per_frame']:6.2f} us/frame; damaged stream: "
              f"{r['damaged_delivered']}/{r['damaged_intact']} intact frames delivered ({r['damaged_lost_pct']} % lost)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
