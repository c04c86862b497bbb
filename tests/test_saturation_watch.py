"""The rotor-saturation watch over a stretch of ticks (missions.runner._SaturationWatch.run)
equals the watch fed tick by tick: the same events, texts and times."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tiltsil.logs.flight_data import FIELDS, SAT_LEVEL, SLICES
from tiltsil.missions.runner import SAT_AFTER_US, _SaturationWatch


@pytest.mark.parametrize("seed", range(6))
def test_stretch_watch_equals_tick_by_tick(seed):
    rng = np.random.default_rng(seed)
    K, dt = 3000, 4000
    rows = np.zeros((K, sum(FIELDS.values()) + 1))
    cmd, att = SLICES["cmd_ratio"].start, SLICES["att_err"].start
    rows[:, cmd:cmd + 4] = 0.5
    # bursts of saturation, some closer than SAT_AFTER_US (merged episodes), some single ticks
    for _ in range(12):
        a = int(rng.integers(0, K))
        n = int(rng.integers(1, 200))
        rows[a:a + n, cmd + int(rng.integers(0, 4))] = SAT_LEVEL + rng.random() * 0.1
    rows[:, att] = rng.random(K) * 20.0
    rows[rng.random(K) < 0.02, att] = math.nan
    a, b = _SaturationWatch(), _SaturationWatch()
    got, want = [], []
    j = 0
    for n in rng.integers(1, 400, 100):
        n = min(int(n), K - j)
        if n <= 0:
            break
        got += [(j + i, e.as_dict()) for i, e in a.run(j * dt, dt, rows[j:j + n], 7)]
        j += n
    for i in range(j):
        want += [(i, e.as_dict()) for e in b.tick(i * dt, rows[i], 7)]
    assert got == want and len(want) >= 1
    assert [e.as_dict() for e in a.finish(j * dt, 7)] == [e.as_dict() for e in b.finish(j * dt, 7)]
    assert SAT_AFTER_US == 2_000_000
