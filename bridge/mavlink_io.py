"""MAVLink framing for the bridge: pymavlink packs and decodes every frame.

:class:`Encoder` packs messages (sys 1, comp 200, MAVLink 2 -- what Gazebo sends PX4).
:class:`Parser` turns an arbitrary byte stream into valid messages and classified faults:

| kind               | what                                                             |
|--------------------|------------------------------------------------------------------|
| ``garbage``        | bytes that are not the start of a frame (skipped up to a magic)  |
| ``bad_crc``        | a whole frame whose checksum is wrong                            |
| ``truncated_frame``| a frame cut short: a valid frame starts inside it, or the stream |
|                    | ended mid-frame                                                  |
| ``bad_frame``      | unsupported incompat flags / undecodable header or payload       |

A well-framed frame whose message id this dialect does not know (PX4's EVENT 410,
CURRENT_EVENT_SEQUENCE 411, CURRENT_MODE 436, ...) is no fault: it comes out as an
:class:`UnknownFrame` (its id and its bytes, unchanged) for the caller to count and forward.
Its CRC cannot be checked (the CRC_EXTRA of an unknown id is unknown), so it is accepted only
when no valid frame starts inside it (else it is a ``truncated_frame``, as before); while a
frame that starts inside it is still incomplete, it is held until that one can be checked.

The framing scan is our own, over our own buffer; each candidate frame (a magic byte and the
length its header gives) is handed whole to pymavlink's ``MAVLink.decode``, which checks the
CRC (with the message's CRC_EXTRA) and unpacks the payload. No state of pymavlink's stream
parser is touched. The rule that keeps good frames: **a candidate that is not a valid frame
only ever skips its first byte** -- the scan resumes at the next byte, so a valid frame that
starts inside a corrupt, truncated or phantom frame (a magic byte in damaged data whose
length field runs past the good frames after it), or inside a frame of unknown id (whose CRC
cannot be checked), is found and delivered. Faults found while re-scanning the bytes of a
fault already reported are not counted again. A frame still incomplete at the end of the
buffer is held until more bytes come, unless a complete valid frame starts after its first
byte (then it cannot be a real frame: it is a truncated one, and the scan moves on).

MAVLink v1 frames (magic 0xFE) are accepted as well as v2: pymavlink's v2 dialect decodes
both, and a v1 frame's CRC is checked the same way. PX4 itself sends v2 on this link.

Decoding (:class:`FrameDecoder`): an unsigned MAVLink 2 frame of a message without text fields
(the whole HIL set, HEARTBEAT, COMMAND_LONG, ...) is checked and unpacked by a decoder made once
per message id -- CRC over the frame and the id's CRC_EXTRA (fastcrc, as pymavlink does),
the payload zero-extended to its full size (MAVLink 2 truncation), one precompiled
``struct`` unpack, the fields put in order -- and handed to the dialect's message class, with
the header, buffer and CRC pymavlink's ``decode`` sets (tests/test_mavlink_fast_decode.py: the
same messages, the same faults). Every other frame (v1, signed, text fields, unknown ids) goes
through pymavlink's ``MAVLink.decode``. ~4x less Python per frame than pymavlink's general path.
"""

from __future__ import annotations

import operator
import re
import struct
from dataclasses import dataclass

from fastcrc.crc16 import mcrf4xx
from pymavlink.dialects.v20 import common as mavlink2

SYS_ID = 1
COMP_ID = 200  # MAV_COMP_ID_... used by Gazebo/jMAVSim for the simulator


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


@dataclass(frozen=True)
class UnknownFrame:
    """A whole frame of a message id outside the dialect: ``data`` is the frame as received."""

    msgid: int
    data: bytes


_HDR2 = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")


class FramePacker:
    """MAVLink 2 frames of one message id straight from its values in wire order
    (``wire_fields``: the dialect's ``ordered_fieldnames``, arrays flattened) -- the bytes
    pymavlink's ``msg.pack(mav)`` writes (payload truncated after its last non-zero byte, CRC
    with CRC_EXTRA; unsigned, as this link is), without a message object per frame
    (tests/test_mavlink_fast_decode.py). ``frame(link, *values)`` uses and advances
    ``link.mav.seq`` (an :class:`Encoder`, a ``SimLink``)."""

    def __init__(self, cls):
        self.cls = cls
        self.wire_fields = list(cls.ordered_fieldnames)
        self._st = cls.unpacker
        self._extra = bytes([cls.crc_extra])
        self._lo, self._hi = cls.id & 0xFFFF, cls.id >> 16

    def frame(self, link, *values) -> bytes:
        payload = self._st.pack(*values)
        return self.frame_payload(link, payload.rstrip(b"\0") or payload[:1])

    def payload(self, *values) -> bytes:
        """The (truncated) payload of ``values``: :meth:`frame_payload` frames it for any link,
        so one set of values packed once can go out on two streams (the bridge's peer and its
        sensor record) with each stream's own sequence numbers."""
        payload = self._st.pack(*values)
        return payload.rstrip(b"\0") or payload[:1]

    def frame_payload(self, link, body: bytes) -> bytes:
        mav = link.mav
        seq = mav.seq
        mav.seq = (seq + 1) % 256
        hdr = _HDR2.pack(253, len(body), 0, 0, seq, mav.srcSystem, mav.srcComponent, self._lo, self._hi)
        crc = mcrf4xx(self._extra, mcrf4xx(body, mcrf4xx(hdr[1:], 0xFFFF)))
        return hdr + body + _CRC.pack(crc)


class LightMessage(tuple):
    """A decoded message as a tuple of its wire values (no pymavlink object): the fields are
    read-only attributes by their pymavlink names (arrays as lists, as pymavlink gives them),
    ``get_type()`` / ``get_msgId()`` as pymavlink's. What :class:`FrameDecoder` returns for the
    ids it is given as ``light`` (the lockstep link's hot messages): the same values as
    pymavlink's message, without the header, buffer and CRC it keeps (nothing on that path
    reads them). One subclass per message id (:func:`light_class`)."""

    __slots__ = ()
    msgname = ""
    _msgid = -1  # (not ``id``: HIL_SENSOR has a field of that name)

    def get_type(self) -> str:
        return self.msgname

    def get_msgId(self) -> int:
        return self._msgid

    def to_dict(self) -> dict:
        d = {"mavpackettype": self.msgname}
        for k in self._fieldnames:
            d[k] = getattr(self, k)
        return d

    def __repr__(self) -> str:
        return f"{self.msgname} {{" + ", ".join(f"{k} : {getattr(self, k)}" for k in self._fieldnames) + "}"


_LIGHT: dict[int, type] = {}


def light_class(cls) -> type:
    """The :class:`LightMessage` subclass of pymavlink message class ``cls`` (cached): a tuple
    of the flat wire values (``cls.unpacker``'s order), each field a property."""
    lc = _LIGHT.get(cls.id)
    if lc is not None:
        return lc
    ns: dict = {"__slots__": (), "msgname": cls.msgname, "_msgid": cls.id, "_fieldnames": tuple(cls.fieldnames)}
    start = 0
    for name, n in zip(cls.ordered_fieldnames, cls.lengths):
        if n == 1:
            ns[name] = property(operator.itemgetter(start))
        else:
            ns[name] = property(lambda t, a=start, b=start + n: list(t[a:b]))
        start += n
    lc = type(f"Light_{cls.msgname}", (LightMessage,), ns)
    _LIGHT[cls.id] = lc
    return lc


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


_V1, _V2 = mavlink2.PROTOCOL_MARKER_V1, mavlink2.PROTOCOL_MARKER_V2
_MAGIC_RE = re.compile(b"[\xfd\xfe]")
_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
_SIG_LEN = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN


def _frame_len(buf, i: int) -> int | None:
    """Total length of the frame whose magic is at ``buf[i]``, from its header (None: the
    header is not complete yet)."""
    n = len(buf) - i
    if buf[i] == _V2:
        if n < 3:
            return None
        return mavlink2.HEADER_LEN_V2 + buf[i + 1] + 2 + (_SIG_LEN if buf[i + 2] & _SIGNED else 0)
    if n < 2:
        return None
    return mavlink2.HEADER_LEN_V1 + buf[i + 1] + 2


def _msgid(buf, i: int) -> int:
    """The message id in the header of the frame whose magic is at ``buf[i]``."""
    if buf[i] == _V2:
        return buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16
    return buf[i + 5]


class FrameDecoder:
    """``decode(frame)`` -> message, ``MAVLink_unknown``, or raises ``MAVError`` -- what
    ``mavlink2.MAVLink(None).decode`` does with a whole frame, the common frames faster (see
    the module docstring)."""

    def __init__(self, light=()):
        self.mav = mavlink2.MAVLink(None)
        self._specs: dict[int, tuple | None] = {}
        #: message ids decoded to :class:`LightMessage` tuples instead of pymavlink objects
        self.light = frozenset(light)

    def _spec(self, msg_id: int):
        cls = mavlink2.mavlink_map.get(msg_id)
        if cls is None or any(t == "char" for t in cls.fieldtypes):
            return None  # unknown ids and text fields: pymavlink's path
        lengths, orders = list(cls.lengths), list(cls.orders)
        if msg_id in self.light:
            lc = light_class(cls)
            return lc, cls.unpacker, cls.unpacker.size, bytes([cls.crc_extra]), None
        if all(n == 1 for n in lengths):
            get = operator.itemgetter(*orders) if len(orders) > 1 else (lambda t, o=orders[0]: (t[o],))
            build = get
        else:  # arrays: the wire order's slices, put in field order
            starts = [sum(lengths[:k]) for k in range(len(lengths))]
            parts = [(starts[o], lengths[o]) for o in orders]

            def build(t, parts=parts):
                return [t[a] if n == 1 else list(t[a : a + n]) for a, n in parts]
        return cls, cls.unpacker, cls.unpacker.size, bytes([cls.crc_extra]), build

    def decode(self, frame: bytearray):
        if frame[0] != _V2 or frame[2]:  # v1, or signed / other incompat flags: pymavlink
            return self.mav.decode(frame)
        msg_id = frame[7] | (frame[8] << 8) | (frame[9] << 16)
        spec = self._specs.get(msg_id, False)
        if spec is False:
            spec = self._specs[msg_id] = self._spec(msg_id)
        mlen = frame[1]
        if spec is None or len(frame) != mlen + 12:
            return self.mav.decode(frame)  # (its own messages for a length mismatch)
        cls, unpacker, size, extra, build = spec
        crc = frame[-2] | (frame[-1] << 8)
        body = bytes(frame[1:-2])
        want = mcrf4xx(extra, mcrf4xx(body, 0xFFFF))
        if crc != want:
            raise mavlink2.MAVError("invalid MAVLink CRC in msgID %u 0x%04x should be 0x%04x" % (msg_id, crc, want))
        payload = body[9:]
        if len(payload) < size:
            payload += bytes(size - len(payload))
        if build is None:  # a light id: the wire values as they are
            return tuple.__new__(cls, unpacker.unpack(payload[:size]))
        m = cls(*build(unpacker.unpack(payload[:size])))
        m._msgbuf = frame
        m._payload = frame[6:-2]
        m._crc = crc
        m._header = mavlink2.MAVLink_header(msg_id, 0, frame[3], mlen, frame[4], frame[5], frame[6])
        return m


class Parser:
    """Stream parser. ``feed(data) -> list[message | UnknownFrame | BadFrame]`` in stream order
    (see module doc)."""

    def __init__(self, light=()):
        self._decoder = FrameDecoder(light)  # CRC check + unpack (``light``: see FrameDecoder)
        self.mav = self._decoder.mav
        self._buf = bytearray()
        self._fold = 0  # bytes at the front of _buf inside a fault already reported

    def _decode(self, frame: bytearray):
        """A message, a ``MAVLink_unknown``, or a BadFrame kind string."""
        if frame[0] == _V2 and frame[2] & ~_SIGNED:
            return "bad_frame"
        try:
            return self._decoder.decode(frame)
        except Exception as e:  # noqa: BLE001 - pymavlink raises MAVError / struct errors
            return _classify(str(getattr(e, "message", e)))

    def _valid_after(self, buf, i: int, stop: int) -> int | None:
        """Offset of the first complete, valid (known id, good CRC) frame starting in
        ``(i, stop)`` of ``buf``, or None."""
        j = i
        while True:
            mt = _MAGIC_RE.search(buf, j + 1, stop)
            if mt is None:
                return None
            j = mt.start()
            n = _frame_len(buf, j)
            if n is not None and j + n <= len(buf):
                m = self._decode(buf[j : j + n])
                if not isinstance(m, (str, mavlink2.MAVLink_unknown)):
                    return j

    @staticmethod
    def _open_inside(buf, i: int, stop: int) -> bool:
        """Whether a candidate frame starting in ``(i, stop)`` runs past the end of ``buf``."""
        j = i
        while True:
            mt = _MAGIC_RE.search(buf, j + 1, stop)
            if mt is None:
                return False
            j = mt.start()
            n = _frame_len(buf, j)
            if n is None or j + n > len(buf):
                return True

    def feed(self, data: bytes) -> list:
        out: list = []
        buf = self._buf
        buf += data
        i = 0
        size = len(buf)
        # fast path: whole, valid, unsigned MAVLink 2 frames back to back from the start (a
        # lockstep step's frames in one read) -- exactly what the scan below does with them (a
        # magic at i, the header's length, a valid decode -> taken, on to i + n); the first
        # thing that is not such a frame goes to the scan, from where the fast path stopped
        decode = self._decode
        while size - i >= 12 and buf[i] == _V2 and not buf[i + 2]:
            n = buf[i + 1] + 12
            if i + n > size:
                break
            m = decode(buf[i : i + n])
            if type(m) is str or isinstance(m, mavlink2.MAVLink_unknown):
                break
            out.append(m)
            i += n
        while i < size:
            mt = _MAGIC_RE.search(buf, i)
            j = mt.start() if mt is not None else size
            if j > i:  # bytes that cannot start a frame
                if j > self._fold:
                    out.append(BadFrame("garbage", "bytes outside any frame", j - max(i, self._fold)))
                i = j
                if i >= size:
                    break
            n = _frame_len(buf, i)
            if n is None or i + n > size:  # incomplete: hold it, unless it holds back a valid frame
                k = self._valid_after(buf, i, size)
                if k is None:
                    break
                if i >= self._fold:
                    out.append(BadFrame("truncated_frame", "incomplete frame followed by a valid one", k - i))
                    self._fold = k
                i += 1
                continue
            m = self._decode(buf[i : i + n])
            if isinstance(m, str) or isinstance(m, mavlink2.MAVLink_unknown):
                inner = self._valid_after(buf, i, i + n)
                if inner is None and not isinstance(m, str) and self._open_inside(buf, i, i + n):
                    break  # a frame starting inside it is not complete yet: decide when it is
                if inner is None and not isinstance(m, str):
                    # a well-framed frame of an id this dialect lacks: passed on whole
                    out.append(UnknownFrame(_msgid(buf, i), bytes(buf[i : i + n])))
                    i += n
                    continue
                if i >= self._fold:
                    if inner is not None:
                        kind, detail = "truncated_frame", "frame cut short by the next frame"
                    else:
                        kind, detail = m, f"{m.replace('_', ' ')} ({n} bytes)"
                    out.append(BadFrame(kind, detail, n))
                    self._fold = i + n
                i += 1  # re-scan from the next byte: a good frame may start inside
                continue
            out.append(m)
            i += n
        # keep what is not consumed
        del buf[:i]
        self._fold = max(0, self._fold - i)
        return out

    def pending_bytes(self) -> int:
        """Bytes held in the parser (an incomplete frame) -- 'truncated' if the stream ends now."""
        return len(self._buf)

    def reset(self) -> None:
        self._buf = bytearray()
        self._fold = 0
