"""tiltsil.records.fast_instance: the fast constructor of the hot-path records keeps its contract
(the same instance as the dataclass constructor) for each record built with it."""

import dataclasses

import numpy as np
import pytest

from tiltsil.config import load_vehicle
from tiltsil.records import check_fast_instance, fast_instance


def _fields(obj):
    return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}


def test_allocation_record():
    from tiltsil.allocator.runtime import Allocation, Allocator

    cfg = load_vehicle("paper_pil")
    out = Allocator(cfg).allocate(np.array([0.3, -0.2, -cfg.weight_n, 0.05, -0.05, 0.02]))
    check_fast_instance(Allocation, _fields(out))
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.mode = "x"  # still immutable


def test_vehicle_state_record():
    from tiltsil.vehicle_model.state import VehicleState, make_state_vector

    x = make_state_vector(position_ned=(1.0, 2.0, -3.0), quat=(0.9, 0.1, 0.0, 0.0))
    s = VehicleState.from_vector(1234, x, False, np.array([0.0, 0.0, -9.8]))
    check_fast_instance(VehicleState, _fields(s))
    assert s.time_us == 1234 and np.allclose(s.position_ned, [1.0, 2.0, -3.0])


def test_contract_is_enforced():
    @dataclasses.dataclass(frozen=True)
    class R:
        a: int
        b: int

    assert fast_instance(R, {"a": 1, "b": 2}) == R(1, 2)
    assert hash(fast_instance(R, {"a": 1, "b": 2})) == hash(R(1, 2))
    with pytest.raises(TypeError, match="fields"):
        check_fast_instance(R, {"a": 1})

    @dataclasses.dataclass(frozen=True)
    class P:
        a: int

        def __post_init__(self):
            pass

    with pytest.raises(TypeError, match="__post_init__"):
        check_fast_instance(P, {"a": 1})
