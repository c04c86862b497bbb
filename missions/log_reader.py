"""Read an MCAP file up to its damage: finished logs, SIGKILLed ``.part`` files, cut-off copies.

:func:`read_mcap` reads records in file order with ``mcap``'s :class:`StreamReader` (chunks
checked against their CRC and expanded), and stops at the first record it cannot read. The
damaged record, when it is a chunk cut short (the usual end of a killed or truncated log), is
salvaged: its compressed bytes are decompressed as a stream as far as they go and the
complete Message records in them are kept. Everything up to the damage is returned, with
``damage`` saying what stopped the read.

A file shorter than MCAP's magic, or that does not start with it, is refused with one line
(:class:`LogError`).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

from tiltsil.errors import TiltsilError

MAGIC = b"\x89MCAP0\r\n"
_OP_CHUNK, _OP_MESSAGE, _OP_SCHEMA, _OP_CHANNEL = 0x06, 0x05, 0x03, 0x04


class LogError(TiltsilError):
    pass


@dataclass
class McapContents:
    path: Path
    size: int
    schemas: dict = field(default_factory=dict)  # id -> (name, encoding, data)
    channels: dict = field(default_factory=dict)  # id -> (topic, schema_id, message_encoding)
    messages: list = field(default_factory=list)  # (channel_id, log_time_ns, data) in file order
    attachments: dict = field(default_factory=dict)  # name -> bytes
    metadata: dict = field(default_factory=dict)  # name -> {str: str}
    finished: bool = False  # Footer reached
    damage: str = ""  # why the read stopped early ("" = it did not)
    salvaged: int = 0  # messages recovered from a cut-off chunk

    def topic_messages(self, topic: str) -> list:
        """[(log_time_ns, data)] of one topic, sorted by log time."""
        ids = {cid for cid, (t, _, _) in self.channels.items() if t == topic}
        out = [(t, d) for cid, t, d in self.messages if cid in ids]
        out.sort(key=lambda x: x[0])
        return out

    def topic_counts(self) -> dict:
        n: dict = {}
        for cid, _, _ in self.messages:
            topic = self.channels[cid][0] if cid in self.channels else f"<channel {cid}>"
            n[topic] = n.get(topic, 0) + 1
        return n


def read_mcap(path: str | Path) -> McapContents:
    from mcap.records import Attachment, Channel, Chunk, Footer, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader, breakup_chunk

    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: no such log file")
    if p.is_dir():
        raise LogError(f"{p}: is a directory, not a log file")
    size = p.stat().st_size
    out = McapContents(path=p, size=size)
    with open(p, "rb") as f:
        head = f.read(8)
        if len(head) < 8 or head != MAGIC:
            what = f"{size} bytes, too short for MCAP's 8-byte magic" if len(head) < 8 else "does not start with MCAP's magic"
            raise LogError(f"{p}: not an MCAP log ({what})")
        f.seek(0)
        reader = StreamReader(f, emit_chunks=True, validate_crcs=True, record_size_limit=max(size, 1 << 16))
        it = reader.records
        pos = f.tell()
        while True:
            try:
                rec = next(it)
            except StopIteration:
                break
            except Exception as e:  # noqa: BLE001 - any damage ends the read here
                out.damage = f"{type(e).__name__} at byte {pos} of {size}" + (f": {e}" if str(e) else "")
                out.salvaged = _salvage_chunk(p, pos, out)
                break
            if isinstance(rec, Chunk):
                try:
                    inner = breakup_chunk(rec, validate_crc=True)
                except Exception as e:  # noqa: BLE001
                    out.damage = f"damaged chunk at byte {pos}: {type(e).__name__}"
                    break
                for r in inner:
                    _take(out, r, Schema, Channel, Message)
            elif isinstance(rec, Attachment):
                out.attachments[rec.name] = bytes(rec.data)
            elif isinstance(rec, Metadata):
                out.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Footer):
                out.finished = True
            else:
                _take(out, rec, Schema, Channel, Message)
            pos = f.tell()
    if not out.finished and not out.damage:
        out.damage = f"no footer (file ends at byte {size})"
    return out


def _take(out: McapContents, r, Schema, Channel, Message) -> None:
    if isinstance(r, Message):
        out.messages.append((r.channel_id, r.log_time, r.data))
    elif isinstance(r, Channel):
        out.channels[r.id] = (r.topic, r.schema_id, r.message_encoding)
    elif isinstance(r, Schema):
        out.schemas[r.id] = (r.name, r.encoding, r.data)


def _salvage_chunk(p: Path, offset: int, out: McapContents) -> int:
    """Messages from a Chunk record cut short at ``offset`` (zstd or uncompressed): the
    complete Message records of the bytes that decompress. Returns how many were added."""
    with open(p, "rb") as f:
        f.seek(offset)
        buf = f.read()
    if len(buf) < 9 + 32 or buf[0] != _OP_CHUNK:
        return 0
    try:
        k = 9 + 8 + 8 + 8 + 4  # opcode, length, start, end, uncompressed size, crc
        (clen,) = struct.unpack_from("<I", buf, k)
        comp = buf[k + 4 : k + 4 + clen].decode()
        k += 4 + clen + 8  # + records byte length
        data = buf[k:]
        if comp == "zstd":
            import zstandard

            try:
                raw = zstandard.ZstdDecompressor().decompressobj().decompress(data)
            except zstandard.ZstdError:
                return 0
        elif comp == "":
            raw = data
        else:
            return 0
    except (struct.error, UnicodeDecodeError):
        return 0
    n = 0
    i = 0
    while i + 9 <= len(raw):
        op = raw[i]
        (ln,) = struct.unpack_from("<Q", raw, i + 1)
        body = i + 9
        if body + ln > len(raw):
            break
        if op == _OP_MESSAGE and ln >= 22:
            cid, _seq, log_time, _pub = struct.unpack_from("<HIQQ", raw, body)
            out.messages.append((cid, log_time, bytes(raw[body + 22 : body + ln])))
            n += 1
        elif op in (_OP_SCHEMA, _OP_CHANNEL):
            try:
                _schema_or_channel(op, bytes(raw[body : body + ln]), out)
            except (struct.error, UnicodeDecodeError):
                break
        i = body + ln
    return n


def _string(b: bytes, k: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", b, k)
    if k + 4 + n > len(b):
        raise struct.error("string past the record")
    return b[k + 4 : k + 4 + n].decode(), k + 4 + n


def _schema_or_channel(op: int, b: bytes, out: McapContents) -> None:
    """A Schema or Channel record body (MCAP spec field order) into ``out``."""
    if op == _OP_SCHEMA:
        (sid,) = struct.unpack_from("<H", b, 0)
        name, k = _string(b, 2)
        enc, k = _string(b, k)
        (n,) = struct.unpack_from("<I", b, k)
        out.schemas[sid] = (name, enc, b[k + 4 : k + 4 + n])
    else:
        cid, sid = struct.unpack_from("<HH", b, 0)
        topic, k = _string(b, 4)
        enc, k = _string(b, k)
        out.channels[cid] = (topic, sid, enc)
