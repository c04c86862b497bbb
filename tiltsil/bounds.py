"""Declared ranges of every number read from a file (issue 16 §4): one place, one message.

A :class:`Bound` is the range a key accepts; the schemas declare one per numeric key (the
vehicle config in its dataclass field metadata, ``tiltsil.config._f(..., bound=...)``; missions in
``missions.schema``'s field tables; campaigns in ``campaigns.spec``), docs/configuration.md shows
them, and ``tests/test_bounds_fuzz.py`` feeds every key NaN, +-inf, +-1e308 and huge integers.

    from tiltsil.bounds import Bound
    DURATION_S = Bound(0.0, 3600.0, lo_open=True, unit="s")
    value = DURATION_S.check("mission.toml: duration_limit_s", raw)   # float, or ConfigError

A value outside is one :class:`~tiltsil.errors.ConfigError` line naming the key and the value
(shortened: a 400-digit integer is shown by its first digits), never an ``OverflowError``:
the comparison is made on the raw Python number (ints compare exactly with floats) before any
conversion.

Beside numbers: :data:`MAX_TEXT` (the longest free-text string, e.g. a description),
:data:`MAX_NAME`, :data:`MAX_PATH`, :data:`MAX_FILE_BYTES` (a TOML file) and :data:`MAX_DEPTH`
(TOML nesting), checked by :func:`check_text` and :func:`check_depth`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from .errors import ConfigError

#: longest free-text value (a description) [characters]
MAX_TEXT = 65_536
#: longest name (mission, vehicle, campaign; they become file names) [characters]
MAX_NAME = 128
#: longest path or shipped name [characters]
MAX_PATH = 4096
#: largest TOML file read (vehicle, mission, campaign) [bytes]
MAX_FILE_BYTES = 4 * 1024 * 1024
#: deepest nesting of tables/arrays in a TOML file
MAX_DEPTH = 16
#: seeds fit a signed 64-bit integer, as ``--seed`` (tiltsil.argtypes): numpy's SeedSequence
#: takes any size, but the log's JSON (orjson) stops at 64 bits and a Parquet seed column is int64
SEED_MAX = 2**63 - 1


def show(value: Any, limit: int = 40) -> str:
    """``repr(value)`` shortened to ``limit`` characters (a huge integer or string stays one short line)."""
    r = repr(value) if not isinstance(value, int) or isinstance(value, bool) or abs(value) < 10**30 else _big(value)
    return r if len(r) <= limit else r[: limit - 3] + "..."


def clip(text: str, limit: int = 60) -> str:
    """Plain ``text`` (a key name) cut to ``limit`` characters."""
    text = str(text)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _big(v: int) -> str:
    # never str(v): Python refuses int -> str beyond 4300 digits
    return f"{'-' if v < 0 else ''}<integer of {v.bit_length()} bits>"


def _g(x: float) -> str:
    if isinstance(x, int):
        return str(x) if abs(x) < 10**30 else f"{x:.3g}"
    if float(x).is_integer() and abs(x) < 1e16:
        return str(int(x))
    return f"{x:g}"


@dataclass(frozen=True)
class Bound:
    """A closed or half-open interval a numeric key accepts, with its unit and a hint naming
    the likely mistake of a value outside (a unit slip). ``integer``: only integers."""

    lo: float
    hi: float
    lo_open: bool = False
    hi_open: bool = False
    unit: str = ""
    hint: str = ""
    integer: bool = False

    def interval(self) -> str:
        """E.g. ``(0, 3600]`` (integers: ``0 .. 9223372036854775807``)."""
        if self.integer:
            return f"{_g(self.lo)} .. {_g(self.hi)}"
        return f"{'(' if self.lo_open else '['}{_g(self.lo)}, {_g(self.hi)}{')' if self.hi_open else ']'}"

    def text(self) -> str:
        """E.g. ``(0, 3600] s``, for messages and docs."""
        return f"{self.interval()} {self.unit}".rstrip()

    def contains(self, v) -> bool:
        try:
            lo_ok = v > self.lo if self.lo_open else v >= self.lo
            hi_ok = v < self.hi if self.hi_open else v <= self.hi
        except TypeError:
            return False
        return bool(lo_ok and hi_ok)

    def check(self, where: str, value: Any, why: str = "", word: str = "outside") -> float | int:
        """``value`` as a float (an int for ``integer`` bounds) if inside, else one ConfigError
        line ``"{where} = {value}: ..."``. ``why`` replaces the default out-of-range text;
        ``word`` starts it ("outside [lo, hi] unit; hint")."""
        loc = f"{where} = {show(value)}"
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{loc}: expected {'an integer' if self.integer else 'a number'}"
                              + (f" ({self.unit})" if self.unit else ""))
        if self.integer and not isinstance(value, int):
            raise ConfigError(f"{loc}: expected an integer")
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{loc}: must be finite")
        if not self.contains(value):
            if why:
                raise ConfigError(f"{loc}: {why}")
            if self.lo == 0 and value <= 0:
                raise ConfigError(f"{loc}: must be {'>' if self.lo_open else '>='} 0" + (f" ({self.unit})" if self.unit else ""))
            hint = f"; {self.hint}" if self.hint else ""
            raise ConfigError(f"{loc}: {word} {self.text()}{hint}")
        return int(value) if self.integer else float(value)


def positive(hi: float, unit: str = "", hint: str = "") -> Bound:
    """(0, hi]."""
    return Bound(0.0, hi, lo_open=True, unit=unit, hint=hint)


def nonneg(hi: float, unit: str = "", hint: str = "") -> Bound:
    """[0, hi]."""
    return Bound(0.0, hi, unit=unit, hint=hint)


def symmetric(hi: float, unit: str = "", hint: str = "") -> Bound:
    """[-hi, hi]."""
    return Bound(-hi, hi, unit=unit, hint=hint)


#: a seed: an integer in [0, 2^63 - 1]
SEED = Bound(0, SEED_MAX, integer=True, hint="a seed fits a signed 64-bit integer")


def check_text(where: str, value: Any, limit: int = MAX_TEXT, *, empty: bool = True) -> str:
    """``value`` if a string of at most ``limit`` characters, else one ConfigError line."""
    if not isinstance(value, str):
        raise ConfigError(f"{where} = {show(value)}: expected a string")
    if not empty and not value:
        raise ConfigError(f"{where} = {value!r}: expected a non-empty string")
    if len(value) > limit:
        raise ConfigError(f"{where} = {show(value)}: too long ({len(value)} characters, at most {limit})")
    return value


def check_depth(data: Any, where: str, limit: int = MAX_DEPTH) -> None:
    """Refuse tables/arrays nested deeper than ``limit`` (iterative: never a RecursionError)."""
    stack = [(data, 1)]
    while stack:
        obj, d = stack.pop()
        if isinstance(obj, dict):
            items = obj.values()
        elif isinstance(obj, list):
            items = obj
        else:
            continue
        if d > limit:
            raise ConfigError(f"{where}: nested deeper than {limit} tables/arrays")
        stack.extend((v, d + 1) for v in items if isinstance(v, (dict, list)))
