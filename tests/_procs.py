"""Test helpers for real ``python -m tiltsil`` processes: start one, wait for a line it prints
(never a fixed sleep), free loopback ports."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class Proc:
    """A ``python -m tiltsil ...`` child whose stderr lines are collected by a thread."""

    def __init__(self, args: list[str], env: dict | None = None, cwd: Path | None = None):
        self.args = args
        self.lines: list[str] = []
        self._cv = threading.Condition()
        self.p = subprocess.Popen([sys.executable, "-m", "tiltsil", *args], cwd=cwd or ROOT,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  env=dict(os.environ, **(env or {})))
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()
        self._out: list[str] = []
        self._to = threading.Thread(target=lambda: self._out.append(self.p.stdout.read()), daemon=True)
        self._to.start()

    def _read(self) -> None:
        for line in self.p.stderr:
            with self._cv:
                self.lines.append(line.rstrip("\n"))
                self._cv.notify_all()
        with self._cv:
            self._cv.notify_all()

    @property
    def stderr(self) -> str:
        return "\n".join(self.lines)

    def wait_line(self, text: str, timeout: float = 120.0) -> str:
        """Block until a stderr line contains ``text``; returns it (AssertionError on timeout/exit)."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                for ln in self.lines:
                    if text in ln:
                        return ln
                if self.p.poll() is not None and not self._t.is_alive():
                    raise AssertionError(f"process exited ({self.p.returncode}) before printing {text!r}:\n{self.stderr}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no {text!r} within {timeout} s:\n{self.stderr}")
                self._cv.wait(min(left, 0.5))

    def alive(self) -> bool:
        return self.p.poll() is None

    def stop(self, sig=None, timeout: float = 30.0) -> tuple[int, str]:
        """Signal (default SIGTERM) and wait; returns (exit code, stdout)."""
        import signal

        if self.p.poll() is None:
            self.p.send_signal(sig or signal.SIGTERM)
        try:
            self.p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()
        self._to.join(timeout=5)
        self._t.join(timeout=5)
        return self.p.returncode, "".join(self._out)

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait()
