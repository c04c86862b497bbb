"""Read an MCAP file up to its damage: finished logs, SIGKILLed ``.part`` files, cut-off copies.

:func:`read_mcap` reads records in file order (chunks checked against their CRC and expanded),
and stops at the first record it cannot read. The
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
_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_ATTACHMENT, _OP_METADATA = 0x02, 0x03, 0x04, 0x05, 0x06, 0x09, 0x0C


class LogError(TiltsilError):
    pass


@dataclass
class McapContents:
    path: Path
    size: int
    schemas: dict = field(default_factory=dict)  # id -> (name, encoding, data)
    channels: dict = field(default_factory=dict)  # id -> (topic, schema_id, message_encoding)
    messages: list = field(default_factory=list)  # (channel_id, log_time_ns, data) in file order
    counts: dict = field(default_factory=dict)  # channel_id -> messages seen (kept or not)
    want: set | None = None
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
        for cid, k in self.counts.items():
            topic = self.channels[cid][0] if cid in self.channels else f"<channel {cid}>"
            n[topic] = n.get(topic, 0) + k
        return n


def read_mcap(path: str | Path, topics=None) -> McapContents:
    """Read ``path`` up to its damage. ``topics``: keep only the messages of these topics
    (others are counted in ``counts`` but not copied; None keeps all).

    Records are walked in file order by their (opcode, length) framing; Chunk, Attachment and
    Metadata records are parsed by ``mcap``'s own record classes, Schema/Channel/Message records
    by their spec layout; index and summary records are skipped (nothing here needs them), as
    are unknown opcodes and padding inside a record."""
    from io import BytesIO

    from mcap.data_stream import ReadDataStream
    from mcap.records import Attachment, Chunk, Metadata

    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: no such log file")
    if p.is_dir():
        raise LogError(f"{p}: is a directory, not a log file")
    try:
        buf = p.read_bytes()
    except OSError as e:
        raise LogError(f"{p}: cannot read ({e.strerror})") from None
    size = len(buf)
    out = McapContents(path=p, size=size)
    want = None if topics is None else set(topics)
    out.want = want
    if size < 8 or buf[:8] != MAGIC:
        what = f"{size} bytes, too short for MCAP's 8-byte magic" if size < 8 else "does not start with MCAP's magic"
        raise LogError(f"{p}: not an MCAP log ({what})")
    i = 8
    unpack_rec = _REC_HEAD.unpack_from
    while True:
        if i + 9 > size:
            if i < size or not out.finished:
                out.damage = f"file ends inside a record header at byte {i} of {size}" if i < size else f"no footer (file ends at byte {size})"
            break
        op, ln = unpack_rec(buf, i)
        body, nxt = i + 9, i + 9 + ln
        if nxt > size:
            out.damage = f"record (opcode 0x{op:02x}) at byte {i} runs past the end of the file ({size} bytes): cut off"
            if op == _OP_CHUNK:
                out.salvaged = _salvage_chunk(p, i, out)
            break
        try:
            if op == _OP_CHUNK:
                _scan_chunk(Chunk.read(ReadDataStream(BytesIO(buf[body:nxt]))), out, want)
            elif op == _OP_MESSAGE:
                _message(buf, body, nxt, out, want)
            elif op in (_OP_SCHEMA, _OP_CHANNEL):
                _schema_or_channel(op, buf[body:nxt], out)
            elif op == _OP_ATTACHMENT:
                a = Attachment.read(ReadDataStream(BytesIO(buf[body:nxt])))
                out.attachments[a.name] = bytes(a.data)
            elif op == _OP_METADATA:
                m = Metadata.read(ReadDataStream(BytesIO(buf[body:nxt])))
                out.metadata[m.name] = dict(m.metadata)
            elif op == _OP_FOOTER:
                out.finished = True
                if buf[nxt : nxt + 8] != MAGIC:
                    out.damage = f"footer at byte {i} is not followed by MCAP's closing magic"
                break
        except Exception as e:  # noqa: BLE001 - any damage ends the read here
            out.damage = f"damaged record (opcode 0x{op:02x}) at byte {i}: {type(e).__name__}" + (f": {e}" if str(e) else "")
            break
        i = nxt
    return out


def _message(buf: bytes, body: int, nxt: int, out: McapContents, want) -> None:
    cid, _seq, t = _MSG_HEAD.unpack_from(buf, body)
    out.counts[cid] = out.counts.get(cid, 0) + 1
    if want is None or (cid in out.channels and out.channels[cid][0] in want):
        out.messages.append((cid, t, bytes(buf[body + 22 : nxt])))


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
            out.counts[cid] = out.counts.get(cid, 0) + 1
            if out.want is None or (cid in out.channels and out.channels[cid][0] in out.want):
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


_MSG_HEAD = struct.Struct("<HIQ")  # channel id, sequence, log time (publish time follows)
_REC_HEAD = struct.Struct("<BQ")


def _scan_chunk(chunk, out: McapContents, want) -> None:
    """The records of a Chunk (decompressed, CRC checked), scanned in place: Schema/Channel
    records parsed, Message records kept only for the wanted topics (the bytes sliced once).
    Raises on any inconsistency (the caller reports the damage)."""
    import zlib

    if chunk.compression == "zstd":
        import zstandard

        raw = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame

        raw = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        raw = chunk.data
    else:
        raise ValueError(f"unsupported chunk compression {chunk.compression!r}")
    if len(raw) != chunk.uncompressed_size:
        raise ValueError("chunk size mismatch")
    if chunk.uncompressed_crc and zlib.crc32(raw) != chunk.uncompressed_crc:
        raise ValueError("chunk CRC mismatch")
    i, end = 0, len(raw)
    channels, counts, msgs = out.channels, out.counts, out.messages
    keep: dict[int, bool] = {}
    mv = memoryview(raw)
    unpack_rec, unpack_msg = _REC_HEAD.unpack_from, _MSG_HEAD.unpack_from
    while i < end:
        op, ln = unpack_rec(raw, i)
        body = i + 9
        nxt = body + ln
        if nxt > end:
            raise ValueError("record past the chunk")
        if op == _OP_MESSAGE:
            cid, _seq, t = unpack_msg(raw, body)
            counts[cid] = counts.get(cid, 0) + 1
            k = keep.get(cid)
            if k is None:
                k = keep[cid] = want is None or (cid in channels and channels[cid][0] in want)
            if k:
                msgs.append((cid, t, bytes(mv[body + 22 : nxt])))
        elif op in (_OP_SCHEMA, _OP_CHANNEL):
            _schema_or_channel(op, bytes(mv[body:nxt]), out)
            keep.clear()
        i = nxt
