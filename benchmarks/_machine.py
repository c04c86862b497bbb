"""The machine line every benchmark prints first, so readers can scale its figures.

CPU model, cores, 1/5/15-minute load average, Python version, and a one-line Python speed probe
(``sum(range(1000))`` in µs, best of 200 runs of 100): on the project's 2-core machine kind this is
~10 µs; a figure taken where it reads 20 µs was taken on a machine (or a moment) twice as slow.
"""

from __future__ import annotations

import os
import platform
import sys
import timeit


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def python_probe_us() -> float:
    """Best time of ``sum(range(1000))`` in µs."""
    t = timeit.Timer("sum(range(1000))")
    return min(t.repeat(repeat=200, number=100)) / 100 * 1e6


def machine() -> dict:
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "load_avg": [round(x, 2) for x in load],
        "python": sys.version.split()[0],
        "probe_sum_range_1000_us": round(python_probe_us(), 2),
    }


def machine_line(m: dict | None = None) -> str:
    m = m or machine()
    la = "/".join(f"{x:.2f}" for x in m["load_avg"])
    return (f"machine: {m['cpu']}, {m['cores']} cores, load {la}, Python {m['python']}, "
            f"probe sum(range(1000)) = {m['probe_sum_range_1000_us']:.2f} us")


if __name__ == "__main__":
    print(machine_line())
