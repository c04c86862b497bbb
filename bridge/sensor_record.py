"""The bridge's record of the sensor stream it sends to PX4: a MAVLink telemetry log (``.tlog``).

Each record is the standard tlog entry -- an 8-byte big-endian timestamp [us] followed by one
MAVLink 2 frame -- so ``pymavlink.mavutil.mavlink_connection(path)`` (and QGroundControl) read
it. The timestamp is the sim time. Written per step:

* the HIL_SENSOR frame exactly as sent to PX4, and the HIL_GPS frame when one was sent;
* the simulator's true state as a HIL_STATE_QUATERNION (packed by a separate encoder, so the
  sequence numbers PX4 sees are unchanged; it is recorded whether or not PX4 asked for it).

``tiltsil replay --estimate FILE.tlog`` runs tiltsil's EKF on this stream offline and compares
it with the truth (and with PX4's own EKF2 from the flight's ULog, ``--ulog``).
The file is written to ``<path>.part`` and renamed when the session closes (tiltsil.atomic_io's rule).
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

from . import messages
from .mavlink_io import Encoder

_TS = struct.Struct(">Q")


class SensorRecord:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._part = self.path.with_name(self.path.name + ".part")
        self._f = open(self._part, "wb")
        self._enc = Encoder()
        self.records = 0

    def write(self, time_us: int, frames: list[bytes], state, lat: float, lon: float, alt: float,
              state_payload: bytes | None = None) -> None:
        """The frames sent at ``time_us`` (HIL_SENSOR, HIL_GPS, ...) and the true state
        (``state_payload``: its HIL_STATE_QUATERNION payload when already packed for the peer)."""
        f = self._f
        if f is None:
            return
        ts = _TS.pack(max(0, int(time_us)))
        for fr in frames:
            f.write(ts)
            f.write(fr)
        f.write(ts)
        if state_payload is None:
            state_payload = messages.hil_state_quaternion_payload(state, lat, lon, alt)
        f.write(messages.frame_hil_state_quaternion(self._enc, state_payload))
        self.records += len(frames) + 1

    def close(self) -> Path:
        if self._f is not None:
            self._f.close()
            self._f = None
            os.replace(self._part, self.path)
        return self.path
