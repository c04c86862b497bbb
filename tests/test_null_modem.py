"""bridge.null_modem: two pseudo-terminals joined, as a serial cable between PX4 and the bridge.
Both ends opened as serial ports (pyserial, 921600 baud as the bridge does); waits are on the
bytes arriving, with timeouts."""

from __future__ import annotations

import os
import time

import serial

from tiltsil.bridge.null_modem import NullModem


def _read(port: serial.Serial, n: int, timeout_s: float = 10.0) -> bytes:
    got = b""
    end = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < end:
        got += port.read(n - len(got))
    return got


def test_bytes_cross_both_ways_unchanged_and_an_end_may_reopen():
    with NullModem() as nm:
        assert nm.a != nm.b and os.path.exists(nm.a) and os.path.exists(nm.b)
        a = serial.Serial(nm.a, 921600, timeout=0.2)
        b = serial.Serial(nm.b, 921600, timeout=0.2)
        blob = bytes(range(256)) * 40  # every byte value, incl. XON/XOFF, CR, LF, ^C: raw line
        a.write(blob)
        assert _read(b, len(blob)) == blob
        b.write(blob[::-1])
        assert _read(a, len(blob)) == blob[::-1]
        a.close()  # PX4 restarts: its end closes and reopens; the other side sees no hang-up
        b.write(b"kept?")
        a = serial.Serial(nm.a, 921600, timeout=0.2)
        a.reset_input_buffer()
        a.write(b"again")
        assert _read(b, 5) == b"again"
        a.close()
        b.close()
        st = nm.status()
    assert st["bytes_a_to_b"] == len(blob) + 5 and st["dropped_bytes"] == 0
