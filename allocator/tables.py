"""CSV outputs of the envelope commands, written crash-safely (:mod:`tiltsil.atomic_io`).

Kept apart from :mod:`.plots` so that writing data never imports matplotlib."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from tiltsil.atomic_io import atomic_write_text


def write_csv(path: str | Path, header: Sequence[str], rows: Iterable[Sequence]) -> Path:
    """Write ``header`` and ``rows`` as CSV; floats as ``repr`` (round-trip exact), inf/nan spelled out.
    (Rows of Python floats and ints -- ``ndarray.tolist()`` -- are the fast case: the grid's
    32,761 rows.)"""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows([[_fmt(x) for x in r] for r in rows])
    return atomic_write_text(path, buf.getvalue())


def _fmt(x):
    t = type(x)
    if t is float:
        return repr(x) if _isfinite(x) else ("inf" if x > 0 else ("-inf" if x < 0 else "nan"))
    if t is int or t is str:
        return x
    if isinstance(x, (float, np.floating)):
        return _fmt(float(x))
    return x


_isfinite = math.isfinite
