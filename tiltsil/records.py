"""One documented fast constructor for the frozen dataclasses built on hot paths.

A frozen dataclass's generated ``__init__`` sets each field through ``object.__setattr__`` (it
must bypass its own ``__setattr__``, which raises): for the 10-field allocation record that is
1.5-3.5 µs against 0.2-0.5 µs this way, a third to a half of a ~5 µs run-time allocation
(``benchmarks/envelope.py`` prints both on its machine). On the paths that run every control tick
(:class:`tiltsil.allocator.runtime.Allocation`, :class:`tiltsil.vehicle_model.state.VehicleState`)
:func:`fast_instance` builds the same instance.

Contract (``tests/test_records.py`` checks it for each user): ``cls`` is a dataclass without
``__slots__``, ``__post_init__`` or ``InitVar``/``init=False`` fields, and ``fields`` names
*every* field exactly once with an already-converted value; the result then equals
``cls(**fields)`` -- same ``==``, ``hash``, ``repr`` and immutability (the frozen
``__setattr__`` still guards it). Anywhere else, call ``cls(**fields)``.
"""

from __future__ import annotations

import dataclasses

_new = object.__new__


def fast_instance(cls, fields: dict):
    """``cls(**fields)`` without the per-field ``__init__`` cost (see the module's contract)."""
    obj = _new(cls)
    obj.__dict__.update(fields)
    return obj


def check_fast_instance(cls, fields: dict) -> None:
    """Raise ``TypeError`` unless ``fast_instance(cls, fields)`` is valid by the contract and
    equal to ``cls(**fields)`` (used by the tests, never on a hot path)."""
    if not dataclasses.is_dataclass(cls) or hasattr(cls, "__slots__") or hasattr(cls, "__post_init__"):
        raise TypeError(f"{cls.__name__}: fast_instance needs a plain dataclass without __slots__/__post_init__")
    names = [f.name for f in dataclasses.fields(cls)]
    if any(not f.init for f in dataclasses.fields(cls)):
        raise TypeError(f"{cls.__name__}: fast_instance cannot build init=False fields")
    if sorted(names) != sorted(fields):
        raise TypeError(f"{cls.__name__}: fields {sorted(fields)} != {sorted(names)}")
    a, b = fast_instance(cls, fields), cls(**fields)
    if repr(a) != repr(b):
        raise TypeError(f"{cls.__name__}: fast_instance differs from the constructor")
