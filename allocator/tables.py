"""CSV outputs of the envelope commands, written crash-safely (:mod:`tiltsil.atomic_io`).

Kept apart from :mod:`.plots` so that writing data never imports matplotlib."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from tiltsil.atomic_io import atomic_write_text


def write_csv(path: str | Path, header: Sequence[str], rows: Iterable[Sequence]) -> Path:
    """Write ``header`` and ``rows`` as CSV; floats as ``repr`` (round-trip exact), inf/nan spelled out."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow([_fmt(x) for x in r])
    return atomic_write_text(path, buf.getvalue())


def _fmt(x):
    if isinstance(x, (float, np.floating)):
        return repr(float(x)) if np.isfinite(x) else ("inf" if x > 0 else ("-inf" if x < 0 else "nan"))
    return x
