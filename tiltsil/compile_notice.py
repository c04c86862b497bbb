"""Say so when numba compiles: "compiling kernels (first run only)…", once per process, on stderr.

tiltsil's kernels are ``@njit(cache=True)``: the first run on an empty cache compiles them (a
minute or two on a slow machine), later runs load them from the cache in milliseconds. numba fires
its ``"numba:compile"`` event only on a cache miss (a load from the cache fires nothing), so the
listener installed here *is* the cold-cache detector: it prints the line once, shows a spinner on a
terminal while a compile runs, and keeps the total compile time so that a reported figure can
leave it out (:func:`compile_seconds`; :func:`tiltsil.allocator.envelope.compute_grid` warms up
before it starts its clock instead).

``install()`` is called by the ``tiltsil`` command after its arguments are parsed (so ``--help``
does not import numba); library users may call it themselves. It is idempotent.
"""

from __future__ import annotations

import os
import sys
import threading
import time

MESSAGE = "compiling kernels (first run only)…"

_lock = threading.Lock()
_installed = False
_announced = False
_depth = 0
_t_start = 0.0
_total_s = 0.0
_count = 0
_status = None


def compile_seconds() -> float:
    """Wall time [s] this process has spent compiling numba kernels so far (0.0 on a warm cache)."""
    with _lock:
        extra = time.perf_counter() - _t_start if _depth else 0.0
        return _total_s + extra


def kernels_compiled() -> int:
    """How many top-level kernel compiles (cache misses) this process has run."""
    return _count


def _start_spinner(stream) -> None:
    global _status
    if not (hasattr(stream, "isatty") and stream.isatty()) or os.environ.get("TERM") == "dumb":
        return
    try:
        from rich.console import Console

        _status = Console(file=stream).status(MESSAGE, spinner="dots")
        _status.start()
    except Exception:  # another live display (a progress bar) is active: the printed line suffices
        _status = None


def _stop_spinner() -> None:
    global _status
    if _status is not None:
        try:
            _status.stop()
        finally:
            _status = None


def _on_start() -> None:
    global _depth, _t_start, _announced
    with _lock:
        _depth += 1
        if _depth != 1:
            return
        _t_start = time.perf_counter()
        first = not _announced
        _announced = True
    stream = sys.stderr
    if first:
        print(f"tiltsil: {MESSAGE}", file=stream, flush=True)
    _start_spinner(stream)


def _on_end() -> None:
    global _depth, _total_s, _count
    with _lock:
        _depth -= 1
        if _depth != 0:
            return
        _total_s += time.perf_counter() - _t_start
        _count += 1
    _stop_spinner()


def install() -> None:
    """Register the compile listener with numba (once per process)."""
    global _installed
    with _lock:
        if _installed:
            return
        _installed = True
    from numba.core import event

    class _Listener(event.Listener):
        # numba compiles under its global compiler lock, so one depth counter serves all threads
        def on_start(self, ev):
            _on_start()

        def on_end(self, ev):
            _on_end()

    event.register("numba:compile", _Listener())
