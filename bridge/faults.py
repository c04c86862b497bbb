"""Fault counters with rate-limited, one-line-per-kind logging.

Every kind of bad input (garbage bytes, bad CRC, truncated frame, unknown message, NaN/inf or
out-of-range controls, ...) is counted under a short ``kind`` name. The first occurrence of a
kind logs one clear line; later ones are only counted, and a summary line of the kinds that
grew is logged at most every ``summary_every_s`` seconds of wall time -- a peer that floods
garbage cannot flood the log.
"""

from __future__ import annotations

import sys
import time
from collections import Counter
from typing import Callable


def stderr_log(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


class FaultLog:
    def __init__(
        self,
        log: Callable[[str], None] | None = None,
        *,
        prefix: str = "tiltsil bridge",
        summary_every_s: float = 10.0,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.counts: Counter[str] = Counter()
        self._log = log or stderr_log
        self._prefix = prefix
        self._every = summary_every_s
        self._clock = clock
        self._reported: Counter[str] = Counter()
        self._last_summary = clock()

    def fault(self, kind: str, detail: str = "") -> None:
        """Count one fault of ``kind``; log it if it is the first of its kind."""
        self.counts[kind] += 1
        if self.counts[kind] == 1:
            more = f": {detail}" if detail else ""
            self._log(f"{self._prefix}: fault {kind}{more} (further ones counted, summarised every {self._every:g} s)")
            self._reported[kind] = 1
        else:
            self.maybe_summarise()

    def maybe_summarise(self, force: bool = False) -> None:
        now = self._clock()
        if not force and now - self._last_summary < self._every:
            return
        grown = {k: v for k, v in self.counts.items() if v != self._reported[k]}
        self._last_summary = now
        if grown:
            parts = ", ".join(f"{k} +{v - self._reported[k]} (total {v})" for k, v in sorted(grown.items()))
            self._log(f"{self._prefix}: faults {parts}")
            self._reported.update({k: v - self._reported[k] for k, v in grown.items()})

    def as_dict(self) -> dict[str, int]:
        return dict(sorted(self.counts.items()))
