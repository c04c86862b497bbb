"""/telemetry carries the flight record's own float64 values (logs.flight_log.telemetry_message):
every record-rate message equals its FlightData row exactly, the log's strings for non-finite
entries."""

from __future__ import annotations

import json
import math

from mcap.reader import make_reader

from tiltsil.logs.flight_log import TELEMETRY_COLS
from tiltsil.logs.recorder import from_log_number


def test_telemetry_rows_are_the_flight_rows_exactly(tmp_path):
    from tiltsil.missions.runner import fly
    from tiltsil.missions.schema import load_mission

    r = fly(load_mission("pil_beta61"), tmp_path, plots=False, stop_after_s=4.0)
    raw = r.data.raw[: r.data.n]
    by_t = {int(round(row[0] * 1e6)): row for row in raw}  # column 0 is t [s]
    n = 0
    with open(r.mcap_path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(topics=["/telemetry"]):
            msg = json.loads(m.data)
            want = by_t[msg["sim_time_us"]][TELEMETRY_COLS].tolist()
            got = [from_log_number(x) for x in msg["row"]]
            assert len(got) == len(want)
            for a, b in zip(got, want):
                assert a == b or (math.isnan(a) and math.isnan(b))
            n += 1
    assert n == 4 * 50  # 50 Hz for 4 s
