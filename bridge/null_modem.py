"""A software null-modem: two pseudo-terminals whose masters are joined, so a program on one
slave (PX4's ``mavlink start -d``) and a program on the other (``tiltsil bridge --link
serial://...``) talk as over a serial cable. Pure Python (``os.openpty``, one relay thread).

* Both slaves are set raw (no echo, no line discipline) and stay open in this process as
  well, so either side may open, close and reopen its device without the other seeing a hang-up.
* A pty has no baud rate: bytes pass as fast as the relay copies them (PX4 paces itself to
  baud/20 B/s on its own; the bridge sends ~25 kB/s at 921600 baud).
* Like a UART whose receiver does not read, bytes that do not fit into the far side's input
  buffer are dropped and counted (``dropped``); the relay never blocks on one direction.
"""

from __future__ import annotations

import errno
import os
import select
import threading
import tty


class NullModem:
    """``NullModem()`` opens the pair; ``.a`` / ``.b`` are the slave device paths;
    ``start()`` runs the relay thread, ``close()`` stops it and closes everything."""

    def __init__(self):
        self._ma, self._sa = os.openpty()
        self._mb, self._sb = os.openpty()
        for fd in (self._sa, self._sb):
            tty.setraw(fd)
        for fd in (self._ma, self._mb):
            os.set_blocking(fd, False)
        self.a = os.ttyname(self._sa)
        self.b = os.ttyname(self._sb)
        self.bytes_ab = 0  # copied from side a to side b
        self.bytes_ba = 0
        self.dropped = 0
        self._stop_r, self._stop_w = os.pipe()
        self._thread: threading.Thread | None = None

    def start(self) -> "NullModem":
        self._thread = threading.Thread(target=self._run, name="null-modem", daemon=True)
        self._thread.start()
        return self

    def _copy(self, src: int, dst: int) -> int:
        try:
            data = os.read(src, 65536)
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError as e:
            if e.errno == errno.EIO:  # no slave open (cannot happen while we hold both)
                return 0
            raise
        n = 0
        while n < len(data):
            try:
                n += os.write(dst, data[n:])
            except (BlockingIOError, InterruptedError):
                self.dropped += len(data) - n  # the far side's input is full: lost, as on a UART
                break
        return len(data)

    def _run(self) -> None:
        while True:
            r, _, _ = select.select([self._ma, self._mb, self._stop_r], [], [])
            if self._stop_r in r:
                return
            if self._ma in r:
                self.bytes_ab += self._copy(self._ma, self._mb)
            if self._mb in r:
                self.bytes_ba += self._copy(self._mb, self._ma)

    def status(self) -> dict:
        return {"a": self.a, "b": self.b, "bytes_a_to_b": self.bytes_ab, "bytes_b_to_a": self.bytes_ba,
                "dropped_bytes": self.dropped}

    def close(self) -> None:
        if self._stop_w is None:
            return
        os.write(self._stop_w, b"x")
        if self._thread is not None:
            self._thread.join(5)
        for fd in (self._ma, self._sa, self._mb, self._sb, self._stop_r, self._stop_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._stop_w = None

    def __enter__(self) -> "NullModem":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["NullModem"]
