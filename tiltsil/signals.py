"""SIGINT / SIGTERM for every long-running command, honoured at any moment.

Python runs a signal handler only when the main thread executes bytecode. During a cold numba
compile the main thread sits for seconds inside LLVM (C code reached through ctypes), so a
plain ``signal.signal`` handler is not run until the compile is over -- 41 s was measured. This
module therefore also routes signals through :func:`signal.set_wakeup_fd`: the C-level handler
writes the signal number to a socket at once, and a small watcher thread (which runs while the
main thread is in C code, ctypes releases the GIL) acts on it:

1. it calls every registered stop callback (thread-safe ones: set an event, wake a loop), or,
   when none is registered, interrupts the main thread (:class:`KeyboardInterrupt` at its next
   bytecode);
2. it arms a deadline of ``grace_s`` (1.5 s): a command that has not returned by then -- the
   main thread stuck in a compile -- is ended with ``os._exit`` (130 for SIGINT, 143 for
   SIGTERM) after one line on stderr. Nothing is left half-written by that: results are
   written through :mod:`tiltsil.atomic_io` (temp file + rename) and logs as ``.part`` files;
3. a second signal ends the process at once, the same way.

``tiltsil``'s entry point installs one :class:`StopSignals` around every command; a command
takes it with :func:`active` and says how it wants to be stopped::

    stop = signals.active()
    stop.on_stop(ap.stop)            # a thread-safe callback: the main loop returns soon after
    ap.run()
    if stop.signum is not None: ...  # which signal ended it

or ``event = stop.use_event()`` for a loop that polls an event. A command that registers
nothing gets a :class:`KeyboardInterrupt` in its main thread (and the deadline).

The command decides its own exit code from ``stop.signum``; a :class:`KeyboardInterrupt` that
reaches ``tiltsil``'s entry point exits with :func:`exit_code` of the signal that caused it
(130 for SIGINT, 143 for SIGTERM), naming it. The SIGINT that :func:`_thread.interrupt_main`
trips to deliver that KeyboardInterrupt is not counted as a second signal. Outside the main thread (a test
calling a command function in a thread) nothing is installed and ``stop.event`` never fires.
"""

from __future__ import annotations

import _thread
import os
import signal
import socket
import sys
import threading
from typing import Callable

SIGNALS = (signal.SIGINT, signal.SIGTERM)
GRACE_S = 1.5


def exit_code(signum: int) -> int:
    """The shell's convention: 128 + signal number (130 for SIGINT, 143 for SIGTERM)."""
    return 128 + int(signum)


def signal_name(signum: int) -> str:
    """``SIGTERM``, ``SIGINT``, ... (the number as text when it has no name)."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return str(signum)


_ACTIVE: list["StopSignals"] = []


def active() -> "StopSignals":
    """The innermost installed :class:`StopSignals` (a fresh, not installed one if none is:
    its event then never fires)."""
    return _ACTIVE[-1] if _ACTIVE else StopSignals()


class StopSignals:
    """Context manager: SIGINT/SIGTERM set :attr:`event`, call the ``on_stop`` callbacks, and
    end the process if the command has not returned ``grace_s`` later (see module doc)."""

    def __init__(self, name: str = "tiltsil", grace_s: float = GRACE_S, interrupt_main: bool | None = None):
        self.name = name
        self.grace_s = grace_s
        self.event = threading.Event()
        self.signum: int | None = None
        self._callbacks: list[Callable[[], None]] = []
        self._interrupt_main = interrupt_main
        self._installed = False
        self._old_handlers: dict[int, object] = {}
        self._old_wakeup = -1
        self._rsock: socket.socket | None = None
        self._wsock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._done = threading.Event()
        self._count = 0
        self._lock = threading.Lock()
        self._raise_pending = False  # the next Python-level handler call raises KeyboardInterrupt
        self._echoes = 0  # SIGINT bytes our own interrupt_main() writes to the wakeup fd

    # ---------------------------------------------------------------- registration
    def on_stop(self, cb: Callable[[], None]) -> None:
        """Call ``cb()`` (from the watcher thread: it must be thread-safe) on the first signal."""
        self._callbacks.append(cb)
        if self.event.is_set():
            cb()

    def use_event(self) -> threading.Event:
        """For a loop that polls :attr:`event`: no KeyboardInterrupt is raised in the main
        thread (the deadline still applies)."""
        self._interrupt_main = False
        return self.event

    @property
    def installed(self) -> bool:
        return self._installed

    @property
    def exit_code(self) -> int | None:
        return None if self.signum is None else exit_code(self.signum)

    # ---------------------------------------------------------------- install / remove
    def __enter__(self) -> "StopSignals":
        if threading.current_thread() is not threading.main_thread():
            return self
        self._rsock, self._wsock = socket.socketpair()
        self._rsock.setblocking(True)
        self._wsock.setblocking(False)
        for s in SIGNALS:
            self._old_handlers[s] = signal.signal(s, self._python_handler)
        self._old_wakeup = signal.set_wakeup_fd(self._wsock.fileno(), warn_on_full_buffer=False)
        self._installed = True
        self._thread = threading.Thread(target=self._watch, name="tiltsil-signals", daemon=True)
        self._thread.start()
        _ACTIVE.append(self)
        return self

    def __exit__(self, *exc) -> None:
        self._done.set()
        if not self._installed:
            return
        if self in _ACTIVE:
            _ACTIVE.remove(self)
        signal.set_wakeup_fd(self._old_wakeup)
        for s, h in self._old_handlers.items():
            signal.signal(s, h)
        self._installed = False
        try:
            self._wsock.send(b"\0")  # wake the watcher so it can leave
        except OSError:
            pass
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        for s in (self._rsock, self._wsock):
            s.close()

    # ---------------------------------------------------------------- handlers
    def _python_handler(self, signum, frame) -> None:
        # The watcher thread does the work (it sees the signal even while this handler is held
        # back by C code); this handler exists so that the default action (exit / raise) is off
        # and the wakeup fd is written. When the watcher asked for it (a command that registered
        # no callback), it raises KeyboardInterrupt in the main thread, once.
        if self._raise_pending:
            self._raise_pending = False
            raise KeyboardInterrupt

    def _watch(self) -> None:
        while not self._done.is_set():
            try:
                data = self._rsock.recv(64)
            except OSError:
                return
            if not data:
                return
            for b in data:
                if b == signal.SIGINT and self._echoes > 0:
                    self._echoes -= 1  # written by our own interrupt_main(): not a second signal
                    continue
                if b in SIGNALS and not self._done.is_set():
                    self._on_signal(b)

    def _on_signal(self, signum: int) -> None:
        with self._lock:
            self._count += 1
            first = self._count == 1
            if first:
                self.signum = signum
        if not first:
            self._force_exit(signum, "second signal")
            return
        self.event.set()
        cbs = list(self._callbacks)
        for cb in cbs:
            try:
                cb()
            except Exception:  # noqa: BLE001 - a stop callback must not kill the watcher
                pass
        if (self._interrupt_main is None and not cbs) or self._interrupt_main:
            self._raise_pending = True
            self._echoes += 1  # interrupt_main() trips SIGINT, which writes the wakeup fd too
            _thread.interrupt_main()
        t = threading.Timer(self.grace_s, self._deadline, args=(signum,))
        t.daemon = True
        t.start()

    def _deadline(self, signum: int) -> None:
        if not self._done.is_set():
            self._force_exit(signum, f"still busy {self.grace_s:g} s after the signal")

    def _force_exit(self, signum: int, why: str) -> None:
        name = signal_name(signum)
        try:
            sys.stderr.write(f"{self.name}: {name}: stopped ({why})\n")
            sys.stderr.flush()
        except Exception:  # noqa: BLE001
            pass
        os._exit(exit_code(signum))
