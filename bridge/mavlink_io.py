"""MAVLink 2 framing for the bridge: pymavlink does all packing and parsing.

:class:`Encoder` packs messages (sys 1, comp 200, MAVLink 2 -- what Gazebo sends PX4).
:class:`Parser` turns an arbitrary byte stream into valid messages and classified faults:

| kind               | what                                                             |
|--------------------|------------------------------------------------------------------|
| ``garbage``        | bytes that are not the start of a frame (skipped up to a magic)  |
| ``bad_crc``        | a whole frame whose checksum is wrong                            |
| ``truncated_frame``| a frame cut short: a valid frame starts inside it, or the stream |
|                    | ended mid-frame                                                  |
| ``bad_frame``      | unsupported incompat flags / undecodable header or payload       |
| ``unknown_message``| a well-formed frame with a message id this dialect does not know |

After a bad frame the parser re-scans the frame's bytes after its first byte, so one
corrupt or truncated frame never swallows the valid frame that follows it.
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

SYS_ID = 1
COMP_ID = 200  # MAV_COMP_ID_... used by Gazebo/jMAVSim for the simulator

_MAGIC = (mavlink2.PROTOCOL_MARKER_V1, mavlink2.PROTOCOL_MARKER_V2)


class Encoder:
    """Packs messages into MAVLink 2 frames (``encode(name, **fields) -> bytes``)."""

    def __init__(self, src_system: int = SYS_ID, src_component: int = COMP_ID):
        self.mav = mavlink2.MAVLink(None, srcSystem=src_system, srcComponent=src_component)

    def pack(self, msg) -> bytes:
        buf = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def heartbeat(self) -> bytes:
        return self.pack(
            self.mav.heartbeat_encode(
                mavlink2.MAV_TYPE_GENERIC, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE
            )
        )


@dataclass
class BadFrame:
    kind: str
    detail: str
    nbytes: int


def _classify(reason: str) -> str:
    r = reason.lower()
    if "bad prefix" in r or "invalid mavlink prefix" in r:
        return "garbage"
    if "crc" in r:
        return "bad_crc"
    if "length" in r or "needs" in r:
        return "truncated_frame"
    return "bad_frame"


class Parser:
    """Stateful stream parser. ``feed(data) -> list[message | BadFrame]`` in stream order."""

    def __init__(self):
        self.mav = mavlink2.MAVLink(None)
        self.mav.robust_parsing = True
        self._fold_budget = 0  # bytes of a re-scanned bad frame whose faults are already counted

    def _rescan(self, data: bytes) -> None:
        """Put ``data`` back in front of the unparsed remainder."""
        mav = self.mav
        rest = bytes(mav.buf[mav.buf_index :])
        mav.buf = bytearray(data) + bytearray(rest)
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2

    def _valid_frame_inside(self, data: bytes) -> bool:
        """True if a CRC-valid frame starts somewhere after the first byte of ``data`` (what a
        truncated frame followed by the next frame looks like)."""
        rest = bytes(self.mav.buf[self.mav.buf_index :])
        return _valid_frame_starts(data + rest, len(data))

    @staticmethod
    def _valid_frame_inside_held(held: bytes) -> bool:
        return _valid_frame_starts(held, len(held))

    def feed(self, data: bytes) -> list:
        out: list = []
        mav = self.mav
        pending = bytes(data)
        while True:
            try:
                m = mav.parse_char(pending)
            except Exception as e:  # noqa: BLE001 - pymavlink raises bare MAVError/struct errors
                out.append(BadFrame("bad_frame", str(e), 0))
                m = None
                # drop one byte and carry on
                if mav.buf_len() > 0:
                    mav.buf_index += 1
                pending = b""
                continue
            pending = b""
            if m is None:
                held = bytes(mav.buf[mav.buf_index :])
                if len(held) > 1 and self._valid_frame_inside_held(held):
                    # an incomplete frame header (truncated frame, or garbage that happened to
                    # contain a magic byte) is holding back a complete valid frame: drop it
                    out.append(BadFrame("truncated_frame", "incomplete frame followed by a valid one", 0))
                    mav.buf = bytearray()
                    mav.buf_index = 0
                    mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
                    self._rescan(held[1:])
                    self._fold_budget = 0
                    continue
                return out
            if isinstance(m, mavlink2.MAVLink_bad_data):
                raw = bytes(m.data)
                kind = _classify(m.reason)
                if self._fold_budget > 0:
                    # the re-scanned rest of a bad frame we already reported (its bytes, or a
                    # phantom frame starting at a magic byte inside it): not a new fault
                    self._fold_budget -= max(1, len(raw))
                    continue
                if kind != "garbage" and len(raw) > 1:
                    if kind == "bad_crc" and self._valid_frame_inside(raw):
                        kind = "truncated_frame"
                    out.append(BadFrame(kind, m.reason, len(raw)))
                    self._rescan(raw[1:])
                    self._fold_budget = len(raw) - 1
                else:
                    out.append(BadFrame(kind, m.reason, len(raw)))
                continue
            if isinstance(m, mavlink2.MAVLink_unknown) and self._fold_budget > 0:
                self._fold_budget -= len(m.get_msgbuf())
                continue
            if isinstance(m, mavlink2.MAVLink_unknown):
                mb = bytes(m.get_msgbuf())
                mid = mb[7] | mb[8] << 8 | mb[9] << 16 if mb[:1] == b"\xfd" and len(mb) > 9 else mb[5] if len(mb) > 5 else -1
                out.append(BadFrame("unknown_message", f"message id {mid}", len(mb)))
                continue
            self._fold_budget = 0
            out.append(m)
            if not mav.buf:
                # nothing left (parse_char empties the buffer once it is consumed): another
                # parse_char(b"") would only return None, so skip that call
                return out

    def pending_bytes(self) -> int:
        """Bytes held in the parser (an incomplete frame) -- 'truncated' if the stream ends now."""
        return self.mav.buf_len()

    def reset(self) -> None:
        self.__init__()


def _valid_frame_starts(buf: bytes, stop: int) -> bool:
    """True if a CRC-valid frame starts at some offset 1 <= i < stop of ``buf`` (probing with a
    throw-away pymavlink parser)."""
    for i in range(1, stop):
        if buf[i] in _MAGIC:
            probe = mavlink2.MAVLink(None)
            probe.robust_parsing = True
            try:
                m = probe.parse_char(buf[i:])
            except Exception:  # noqa: BLE001 - probing only
                continue
            if m is not None and not isinstance(m, mavlink2.MAVLink_bad_data):
                return True
    return False

