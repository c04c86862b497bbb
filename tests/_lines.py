"""A child process's output read line by line on a thread, waited on for a line (never by sleeping):
the PX4 console readers of the real-PX4 tests."""

from __future__ import annotations

import threading
import time


class Lines(threading.Thread):
    """Collects ``stream``'s lines; :meth:`wait_for` returns once a line holds ``needle`` (False at
    end of stream or after ``timeout`` s)."""

    def __init__(self, stream):
        super().__init__(daemon=True)
        self.stream, self.lines, self.cond = stream, [], threading.Condition()
        self.start()

    def run(self):
        for line in iter(self.stream.readline, ""):
            with self.cond:
                self.lines.append(line)
                self.cond.notify_all()
        with self.cond:
            self.lines.append(None)
            self.cond.notify_all()

    def wait_for(self, needle, timeout=120.0):
        end = time.monotonic() + timeout
        with self.cond:
            while True:
                if any(ln is not None and needle in ln for ln in self.lines):
                    return True
                if None in self.lines or time.monotonic() > end:
                    return False
                self.cond.wait(max(0.0, end - time.monotonic()))
