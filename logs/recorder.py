"""MCAP flight log, Foxglove-native and self-contained, written crash-safely.

Container
* Written with the ``mcap`` package's :class:`mcap.writer.Writer` (ZSTD chunks, summary with
  statistics and indexes) to ``<name>.mcap.part``; :meth:`McapRecorder.close` calls
  ``finish()`` and renames to ``<name>.mcap``. Use it as a context manager (or call
  ``close()`` in a ``finally``): an exception or Ctrl-C still leaves a valid, finished file,
  with ``/mission/status`` saying how the flight ended. A SIGKILLed ``.part`` is read back up
  to its last complete chunk by ``tiltsil replay`` (:mod:`logs.log_reader`).
* Messages go straight into the open chunk (``_FastMessages``: the bytes ``add_message``
  would write) and full 1 MiB chunks are zstd-compressed in a worker thread.

Time
* Log time = ``epoch_ns + sim_time_us * 1000``: the sim clock anchored to a real UTC date
  (the sensors' configured UTC epoch, the same one the GPS reports; default 2025-01-01), so
  Foxglove shows a sensible clock. The epoch is in the ``tiltsil.log`` metadata record;
  sim time is kept as a field (``/telemetry`` ``t`` and ``sim_time_us``).

Encoding and schemas
* Every message is JSON (``orjson``) with a JSON Schema. Foxglove's well-known messages
  (``/tf``, ``/tf_static``, ``/setpoint/pose``, ``/scene``, ``/gps``, ``/log``)
  use the schemas Foxglove's own SDK defines (:mod:`logs.foxglove_schemas`); their numbers
  are always finite (a message that would carry a non-finite number is dropped and counted).
* tiltsil's own channels declare every number as :data:`NUMBER`: a JSON number, or for a
  non-finite value one of the strings ``"nan"``, ``"inf"``, ``"-inf"`` -- the one
  representation of non-finite values in a tiltsil log (JSON has none).

Self-contained
* Attachments ``mission.toml`` and ``vehicle.toml`` (the exact files flown) and the metadata
  records ``tiltsil.log`` (epoch, seed, tiltsil version, git commit when known, numpy, numba,
  cvxpy, pymavlink, mcap, foxglove-sdk versions): ``tiltsil fly --from LOG.mcap`` re-flies it.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import struct
import threading
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import orjson as _orjson
from mcap.records import Chunk, ChunkIndex, MessageIndex
from mcap.writer import CompressionType, IndexType, Writer

from . import foxglove_schemas

from .log_schemas import NUMBER  # noqa: F401 - (re-exported: the one representation of a number in a tiltsil channel)


def _custom_schemas() -> dict:
    from .log_schemas import custom_schemas

    return custom_schemas()


#: Foxglove well-known channels: topic -> foxglove schema name
FOXGLOVE_TOPICS = {
    "/tf_static": "FrameTransform",
    "/tf": "FrameTransforms",
    "/setpoint/pose": "PoseInFrame",
    "/scene": "SceneUpdate",
    "/gps": "LocationFix",
    "/log": "Log",
}
# ---- the estimator's channels (ekf15): declared in logs/estimate_channels.py (their JSON
# schemas join logs.log_schemas.custom_schemas)
from .estimate_channels import FOXGLOVE as _ESTIMATE_FOXGLOVE  # noqa: E402

FOXGLOVE_TOPICS.update(_ESTIMATE_FOXGLOVE)
LOG_LEVEL = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}


def stamp(time_ns: int) -> dict:
    """Foxglove ``time`` of an absolute time in ns."""
    return {"sec": int(time_ns // 1_000_000_000), "nsec": int(time_ns % 1_000_000_000)}


def finite_or_str(x: float):
    """The log's representation of a float: itself if finite, else "nan"/"inf"/"-inf"."""
    if math.isfinite(x):
        return x
    return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")


def clean(o: Any):
    """``o`` with every non-finite float replaced by its string (recursively; numpy -> lists)."""
    if isinstance(o, float):
        return finite_or_str(o)
    if isinstance(o, dict):
        return {k: clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [clean(v) for v in o]
    if hasattr(o, "tolist"):
        return clean(o.tolist())
    return o


def from_log_number(x) -> float:
    """Inverse of :func:`finite_or_str` (None -- older logs' NaN -- reads as NaN)."""
    if x is None:
        return math.nan
    if isinstance(x, str):
        return {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}[x]
    return float(x)


def _dumps(msg: dict) -> bytes:
    """orjson (a dependency) with numpy arrays; it writes NaN/inf as null, which :func:`encode` catches."""
    return _orjson.dumps(msg, option=_orjson.OPT_SERIALIZE_NUMPY)


def encode(msg: dict) -> tuple[bytes, bool]:
    """(JSON bytes, all numbers finite). A ``null`` in orjson's output may be a non-finite
    float: then the message is re-encoded with :func:`clean` (exact, slower, rare)."""
    data = _dumps(msg)
    if b"null" not in data:
        return data, True
    c = clean(msg)
    data2 = _dumps(c)
    return data2, data2 == data


_NONFINITE_TOKEN = re.compile(r"(-?inf|nan)")


def format_row(template: str, values: tuple) -> bytes:
    """``template % values`` with C-style "%.7g" numbers; non-finite ones become strings."""
    s = template % values
    if "n" in s[s.index('"row"') + 6:]:  # "%.7g" of a finite float never contains an n
        head, _, tail = s.partition('"row":')
        s = head + '"row":' + _NONFINITE_TOKEN.sub(r'"\1"', tail)
    return s.encode()


#: MCAP Message record header: opcode 0x05, record length, channel id, sequence, log and
#: publish time (the byte layout ``mcap.records.Message.write`` produces)
_MSG_HDR = struct.Struct("<BQHIQQ")
_MSG_OP = 0x05


class _FastMessages:
    """Appends Message records straight into the ``mcap`` Writer's open chunk, with the same
    bookkeeping ``Writer.add_message`` does (chunk message index and time range, file
    statistics), one ``struct.pack`` per message: ~1 us instead of ~6 us.

    A full chunk (past ``chunk_size``) is handed to a worker thread that compresses it
    (``zstandard.compress``, as the Writer does; it releases the GIL, so on a multi-core
    machine the ~5 ms per MiB leave the flight loop) while the next chunk fills; the compressed
    chunk is written -- Chunk record, MessageIndex records, ChunkIndex, exactly as
    ``Writer``'s chunk finalisation writes them -- when the next chunk is full or at
    :meth:`drain` (called before ``finish``/``flush``). At most one chunk is pending.

    Needs the ``mcap`` 1.x Writer internals; :meth:`attach` returns None when they are not there
    (the recorder then calls ``add_message``). The file is byte-identical to the
    ``add_message`` one (tests/test_mcap_log.py)."""

    _NEED = ("chunk_builder", "statistics", "stream", "record_builder", "chunk_indices", "index_types", "enable_crcs", "compression", "flush")

    def __init__(self, w: Writer, chunk_size: int):
        self._w = w
        self._cb = w._Writer__chunk_builder
        self._stats = w._Writer__statistics
        self._chunk_size = chunk_size
        self._pending: tuple | None = None  # (thread, builder, result dict)
        self._bulk: list = []  # add_block's index entries of the open chunk: (channels, times, offsets)

    @classmethod
    def attach(cls, w: Writer, chunk_size: int) -> "_FastMessages | None":
        if not all(hasattr(w, "_Writer__" + a) for a in cls._NEED):
            return None
        cb = w._Writer__chunk_builder
        stats = w._Writer__statistics
        rw = getattr(cb, "record_writer", None)
        need = ("num_messages", "message_start_time", "message_end_time", "message_indices", "end", "reset")
        if cb is None or not hasattr(rw, "_buffer") or not all(hasattr(cb, a) for a in need):
            return None
        if not all(hasattr(stats, a) for a in ("message_count", "message_start_time", "message_end_time", "channel_message_counts", "chunk_count")):
            return None
        if w._Writer__compression not in (CompressionType.ZSTD, CompressionType.NONE):
            return None
        return cls(w, chunk_size)

    def add(self, channel_id: int, t_ns: int, data: bytes, sequence: int) -> None:
        cb = self._cb
        buf = cb.record_writer._buffer  # (a new BytesIO after every chunk)
        offset = buf.tell()
        if cb.num_messages == 0:
            cb.message_start_time = t_ns
        elif t_ns < cb.message_start_time:
            cb.message_start_time = t_ns
        if t_ns > cb.message_end_time:
            cb.message_end_time = t_ns
        idx = cb.message_indices.get(channel_id)
        if idx is None:
            idx = cb.message_indices[channel_id] = MessageIndex(channel_id=channel_id, records=[])
        idx.records.append((t_ns, offset))
        cb.num_messages += 1
        buf.write(_MSG_HDR.pack(_MSG_OP, 22 + len(data), channel_id, sequence, t_ns, t_ns))
        buf.write(data)
        st = self._stats
        if st.message_count == 0:
            st.message_start_time = t_ns
        elif t_ns < st.message_start_time:
            st.message_start_time = t_ns
        if t_ns > st.message_end_time:
            st.message_end_time = t_ns
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        if offset + 31 + len(data) > self._chunk_size:
            self._rotate()

    def add_many(self, t_ns: int, items: list, seqs: dict) -> None:
        """Several messages at one log time: ``items`` = [(channel_id, data)], sequence numbers
        from (and advanced in) ``seqs`` -- the bytes ``add`` would append for each, in order."""
        cb = self._cb
        buf = cb.record_writer._buffer
        if cb.num_messages == 0 or t_ns < cb.message_start_time:
            cb.message_start_time = t_ns
        if t_ns > cb.message_end_time:
            cb.message_end_time = t_ns
        st = self._stats
        if st.message_count == 0 or t_ns < st.message_start_time:
            st.message_start_time = t_ns
        if t_ns > st.message_end_time:
            st.message_end_time = t_ns
        mi = cb.message_indices
        counts = st.channel_message_counts
        pack = _MSG_HDR.pack
        parts: list = []
        put = parts.append
        offset = buf.tell()
        for ch, data in items:
            idx = mi.get(ch)
            if idx is None:
                idx = mi[ch] = MessageIndex(channel_id=ch, records=[])
            idx.records.append((t_ns, offset))
            seq = seqs.get(ch, 0)
            seqs[ch] = seq + 1
            n = len(data)
            put(pack(_MSG_OP, 22 + n, ch, seq, t_ns, t_ns))
            put(data)
            counts[ch] += 1
            offset += 31 + n
        buf.write(b"".join(parts))  # one write for the lot
        k = len(items)
        cb.num_messages += k
        st.message_count += k
        if offset > self._chunk_size:
            self._rotate()

    def add_block(self, data: bytes, ch: np.ndarray, t_ns: np.ndarray, offsets: np.ndarray, origin: int = 0) -> None:
        """Message records already framed (``logs.json_templates.assemble``), in time order:
        ``data`` holds them back to back, record ``m`` on channel ``ch[m]`` at log time
        ``t_ns[m]`` starting at ``offsets[m] - origin``. Their message-index entries and per-channel counts
        are kept as arrays and joined to the chunk's and the file's at :meth:`drain`."""
        n = len(ch)
        if not n:
            return
        cb = self._cb
        buf = cb.record_writer._buffer
        base = buf.tell()
        lo, hi = int(t_ns[0]), int(t_ns[n - 1])
        if cb.num_messages == 0 or lo < cb.message_start_time:
            cb.message_start_time = lo
        if hi > cb.message_end_time:
            cb.message_end_time = hi
        st = self._stats
        if st.message_count == 0 or lo < st.message_start_time:
            st.message_start_time = lo
        if hi > st.message_end_time:
            st.message_end_time = hi
        buf.write(data)
        self._bulk.append((ch, t_ns, offsets, base - origin))
        cb.num_messages += n
        st.message_count += n
        if base + len(data) > self._chunk_size:
            self._rotate()

    def _take_bulk(self):
        """The open chunk's block entries as ``(channels, times, offsets)`` sorted by channel
        (file order kept within one), or None; their counts join the file's statistics."""
        if not self._bulk:
            return None
        ch = np.concatenate([b[0] for b in self._bulk])
        tn = np.concatenate([b[1] for b in self._bulk])
        off = np.concatenate([b[2] for b in self._bulk]) + np.repeat([b[3] for b in self._bulk], [len(b[0]) for b in self._bulk])
        self._bulk = []
        counts = self._stats.channel_message_counts
        nc = np.bincount(ch)
        for c in np.flatnonzero(nc).tolist():
            counts[c] += int(nc[c])
        order = np.argsort(ch, kind="stable")
        return ch[order], tn[order], off[order]

    @staticmethod
    def _bulk_by_channel(bulk) -> dict:
        """``{channel: (n, 2) uint64 [log time, offset]}`` of :meth:`_take_bulk`'s arrays."""
        if bulk is None:
            return {}
        ch, tn, off = bulk
        cuts = np.flatnonzero(np.diff(ch)) + 1
        starts = np.concatenate([[0], cuts]).tolist()
        ends = np.concatenate([cuts, [len(ch)]]).tolist()
        return {int(ch[a]): np.column_stack((tn[a:b], off[a:b])).astype(np.uint64) for a, b in zip(starts, ends)}

    def finish_chunks(self) -> None:
        """Before ``Writer.finish``: write the pending chunk and join the open chunk's block
        entries to its message indices (the Writer finalises that chunk itself)."""
        self.drain()
        mi = self._cb.message_indices
        for c, arr in self._bulk_by_channel(self._take_bulk()).items():
            new = [tuple(r) for r in arr.tolist()]
            idx = mi.get(c)
            if idx is None:
                mi[c] = MessageIndex(channel_id=c, records=new)
            else:
                idx.records = sorted(idx.records + new, key=lambda r: r[1])

    # ---------------------------------------------------------------- chunks
    def _rotate(self) -> None:
        """Detach the full chunk (the Writer gets a fresh builder) and compress it in a thread."""
        self.drain()
        full = self._cb
        self._cb = self._w._Writer__chunk_builder = type(full)()
        res: dict = {}
        data = full.end()
        zstd = self._w._Writer__compression == CompressionType.ZSTD
        crcs = self._w._Writer__enable_crcs

        def work():
            res["data"] = data
            res["compressed"] = _zstd_compress(data) if zstd else data
            res["crc"] = zlib.crc32(data) if crcs else 0

        th = worker("mcap-chunk").submit(work)
        self._pending = (th, full, res, self._take_bulk())

    def drain(self) -> None:
        """Write the pending compressed chunk, if any (the Writer's own chunk layout); the
        pending chunk's block entries join its message indices."""
        if self._pending is None:
            return
        th, full, res, bulk = self._pending
        self._pending = None
        th.result()
        w = self._w
        data, comp = res["data"], res["compressed"]
        w._Writer__statistics.chunk_count += 1
        chunk = Chunk(
            compression="zstd" if w._Writer__compression == CompressionType.ZSTD else "",
            data=comp,
            message_start_time=full.message_start_time,
            message_end_time=full.message_end_time,
            uncompressed_crc=res["crc"],
            uncompressed_size=len(data),
        )
        rb = w._Writer__record_builder
        w._Writer__flush()
        chunk_start = w._Writer__stream.tell()
        chunk.write(rb)
        index = ChunkIndex(
            message_start_time=chunk.message_start_time,
            message_end_time=chunk.message_end_time,
            chunk_start_offset=chunk_start,
            chunk_length=rb.count,
            message_index_offsets={},
            message_index_length=0,
            compression=chunk.compression,
            compressed_size=len(comp),
            uncompressed_size=chunk.uncompressed_size,
        )
        w._Writer__flush()
        mi_start = w._Writer__stream.tell()
        if w._Writer__index_types & IndexType.MESSAGE:
            blocks = self._bulk_by_channel(bulk)
            for cid, mi in full.message_indices.items():
                index.message_index_offsets[cid] = mi_start + rb.count
                arr = blocks.pop(cid, None)
                if arr is None:
                    rb.write(_message_index_bytes(cid, mi.records))  # == mi.write(rb), one pack
                else:
                    rb.write(_message_index_array_bytes(cid, np.concatenate([np.array(mi.records, dtype=np.uint64).reshape(-1, 2), arr])))
            for cid, arr in blocks.items():
                index.message_index_offsets[cid] = mi_start + rb.count
                rb.write(_message_index_array_bytes(cid, arr))
        index.message_index_length = rb.count
        w._Writer__flush()
        w._Writer__chunk_indices.append(index)


_WORKERS: dict = {}
_WORKERS_LOCK = threading.Lock()


def worker(name: str):
    """The process's one background thread for ``name`` (a ``ThreadPoolExecutor`` of one
    worker, started on first use): starting a thread per job costs ~0.1-1 ms, more than a
    job's hand-over. Keyed by process too: a forked child starts its own."""
    key = (name, os.getpid())
    ex = _WORKERS.get(key)
    if ex is None:
        from concurrent.futures import ThreadPoolExecutor

        with _WORKERS_LOCK:
            ex = _WORKERS.get(key)
            if ex is None:
                ex = _WORKERS[key] = ThreadPoolExecutor(max_workers=1, thread_name_prefix=name)
    return ex


def _message_index_bytes(channel_id: int, records: list) -> bytes:
    """A MessageIndex record (opcode 0x07) as ``MessageIndex.write`` lays it out: channel id,
    byte length of the entries, then (log time, offset) u64 pairs."""
    n = len(records)
    return struct.pack("<BQHI", 0x07, 6 + 16 * n, channel_id, 16 * n) + struct.pack(f"<{2 * n}Q", *itertools.chain.from_iterable(records))


def _message_index_array_bytes(channel_id: int, records: np.ndarray) -> bytes:
    """:func:`_message_index_bytes` of ``(n, 2)`` [log time, offset] rows, in offset order."""
    records = records[np.argsort(records[:, 1], kind="stable")]
    n = len(records)
    return struct.pack("<BQHI", 0x07, 6 + 16 * n, channel_id, 16 * n) + records.astype("<u8").tobytes()


def _zstd_compress(data: bytes) -> bytes:
    import zstandard

    return zstandard.compress(data)


def library_versions() -> dict[str, str]:
    """Versions of tiltsil and the libraries a flight depends on ("" when not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in ("tiltsil", "numpy", "numba", "cvxpy", "pymavlink", "mcap", "foxglove-sdk", "scipy", "clarabel"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = ""
    return out


def git_commit() -> str:
    """The source tree's git commit (+ "-dirty") when tiltsil runs from a checkout, else ""."""
    import subprocess

    here = Path(__file__).resolve().parent
    try:
        r = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        if r.returncode != 0:
            return ""
        commit = r.stdout.strip()
        d = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True, timeout=5)
        return commit + ("-dirty" if d.returncode == 0 and d.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return ""


class McapRecorder:
    """``McapRecorder(path)`` -> ``write(topic, time_us, dict)`` ... ``close(status)``.

    ``epoch_ns``: UTC time [ns] of sim time 0 (log time = epoch_ns + time_us * 1000).
    ``attachments``: {name: bytes} written first (media type from the suffix).
    ``metadata``: {record name: {str: str}} written first.
    ``schemas``: {topic: JSON Schema} replacing the default schema of a tiltsil channel (the
    flight log declares its mission's own fields, :func:`logs.log_schemas.mission_schema`), or
    adding a channel.
    ``live``: a :class:`logs.live_view.LiveView` that gets every message too; default: the
    process's active view (``--foxglove``, :func:`logs.live_view.active`), None: no view.
    ``fast=False`` writes every message through ``mcap.writer.Writer.add_message`` (the
    reference path; the default appends the same bytes directly, see ``_FastMessages``)."""

    def __init__(self, path: str | Path, *, library: str = "tiltsil", fast: bool = True, epoch_ns: int = 0,
                 attachments: dict[str, bytes] | None = None, metadata: dict[str, dict[str, str]] | None = None,
                 schemas: dict[str, dict] | None = None, live="active"):
        self.path = Path(path)
        if self.path.suffix != ".mcap":
            self.path = self.path.with_name(self.path.name + ".mcap")
        self.part = self.path.with_name(self.path.name + ".part")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.epoch_ns = int(epoch_ns)
        self._f = open(self.part, "wb")
        chunk_size = 1 << 20
        self._w = Writer(self._f, compression=CompressionType.ZSTD, chunk_size=chunk_size)
        self._w.start(profile="", library=library)
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._closed = False
        self.last_time_us = 0
        self.dropped_nonfinite = 0  # Foxglove-schema messages not written (a non-finite number)
        md = {"tiltsil.log": {"epoch_ns": str(self.epoch_ns), "sim_time": "log_time - epoch_ns"}}
        md.update(metadata or {})
        for name, rec in md.items():
            self._w.add_metadata(name=name, data={str(k): str(v) for k, v in rec.items()})
        for name, data in (attachments or {}).items():
            mt = "application/toml" if name.endswith(".toml") else "application/octet-stream"
            self._w.add_attachment(create_time=self.epoch_ns, log_time=self.epoch_ns, name=name, media_type=mt, data=data)
        self._foxglove_ch: set[int] = set()
        self._stamped: set[int] = set()  # channels whose schema has a top-level timestamp
        self.schemas: dict[str, tuple[str, bytes]] = {}  # topic -> (schema name, JSON Schema bytes)
        sids: dict[str, int] = {}
        for topic, schema_name in FOXGLOVE_TOPICS.items():
            if schema_name not in sids:
                sids[schema_name] = self._w.register_schema(name="foxglove." + schema_name, encoding="jsonschema",
                                                            data=foxglove_schemas.json_schema_bytes(schema_name))
            ch = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sids[schema_name])
            self._channels[topic] = ch
            self._foxglove_ch.add(ch)
            self.schemas[topic] = ("foxglove." + schema_name, foxglove_schemas.json_schema_bytes(schema_name))
            if "timestamp" in foxglove_schemas.json_schema(schema_name)["properties"]:
                self._stamped.add(ch)
        for topic, schema in {**_custom_schemas(), **(schemas or {})}.items():
            data = json.dumps(schema).encode()
            sid = self._w.register_schema(name=schema["title"], encoding="jsonschema", data=data)
            self._channels[topic] = ch = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self.schemas[topic] = (schema["title"], data)
            if "timestamp" in schema.get("properties", {}):
                self._stamped.add(ch)
        if isinstance(live, str):
            from .live_view import active

            live = active()
        self.live = live
        if live is not None:
            live.open(self.schemas, self._channels, self.epoch_ns)
        self._fast = _FastMessages.attach(self._w, chunk_size) if fast else None
        self._add = self._fast.add if self._fast is not None else self._add_message

    def _add_message(self, channel_id: int, t_ns: int, data: bytes, sequence: int) -> None:
        self._w.add_message(channel_id=channel_id, log_time=t_ns, data=data, publish_time=t_ns, sequence=sequence)

    def stamp(self, time_us: int) -> dict:
        """Foxglove ``time`` of sim time ``time_us`` (epoch-anchored)."""
        return stamp(self.epoch_ns + int(time_us) * 1000)

    def write(self, topic: str, time_us: int, msg: dict) -> None:
        """Write ``msg`` (a dict; numpy values allowed) at sim time ``time_us``; adds
        ``timestamp`` when absent and the channel's schema has one (``foxglove.FrameTransforms``
        and ``foxglove.SceneUpdate`` have none)."""
        if self._closed:
            return
        ch = self._channels[topic]
        if "timestamp" not in msg and ch in self._stamped:
            msg = {"timestamp": self.stamp(time_us), **msg}
        data, finite = encode(msg)
        if not finite and ch in self._foxglove_ch:
            self.dropped_nonfinite += 1
            return
        self._put(topic, ch, time_us, data)

    def write_raw(self, topic: str, time_us: int, data: bytes) -> None:
        """Write an already-encoded JSON message (must carry its own ``timestamp``)."""
        if self._closed:
            return
        self._put(topic, self._channels[topic], time_us, data if isinstance(data, bytes) else data.encode())

    def _put(self, topic: str, ch: int, time_us: int, data: bytes) -> None:
        seq = self._seq.get(ch, 0)
        self._seq[ch] = seq + 1
        t_ns = self.epoch_ns + int(time_us) * 1000
        self._add(ch, t_ns, data, seq)
        if self.live is not None:
            self.live.publish(ch, t_ns, data)
        if time_us > self.last_time_us:
            self.last_time_us = int(time_us)

    def channel(self, topic: str) -> int:
        return self._channels[topic]

    def write_many(self, time_us: int, items: list) -> None:
        """Already-encoded messages at one sim time: ``items`` = [(channel id, JSON bytes)]
        (:meth:`channel`; each message carries its own timestamp)."""
        if self._closed:
            return
        t_ns = self.epoch_ns + int(time_us) * 1000
        if self._fast is not None:
            self._fast.add_many(t_ns, items, self._seq)
        else:
            for ch, data in items:
                seq = self._seq.get(ch, 0)
                self._seq[ch] = seq + 1
                self._add_message(ch, t_ns, data, seq)
        if self.live is not None:
            self.live.publish_many(t_ns, items)
        if time_us > self.last_time_us:
            self.last_time_us = int(time_us)

    def write_block(self, data: bytes, ch: np.ndarray, t_ns: np.ndarray, offsets: np.ndarray, origin: int = 0) -> None:
        """Message records framed by :func:`logs.json_templates.assemble` (sequence numbers from
        :meth:`sequences`, given back with :meth:`set_sequences`): see
        ``_FastMessages.add_block``. Without the fast path, or with a live view, each record is
        taken apart and written as a message."""
        if self._closed or not len(ch):
            return
        if self._fast is not None:
            self._fast.add_block(data, ch, t_ns, offsets, origin)
        if self._fast is None or self.live is not None:
            rel = (offsets - origin).tolist()
            for c, t, a, b in zip(ch.tolist(), t_ns.tolist(), rel, rel[1:] + [len(data)]):
                body = data[a + 31:b]
                if self._fast is None:
                    self._add_message(c, t, body, int.from_bytes(data[a + 11:a + 15], "little"))
                if self.live is not None:
                    self.live.publish(c, t, body)
        t_us = (int(t_ns[len(t_ns) - 1]) - self.epoch_ns) // 1000
        if t_us > self.last_time_us:
            self.last_time_us = t_us

    def sequences(self, channels: np.ndarray, seq: np.ndarray) -> None:
        """Into ``seq[c]`` for each of ``channels``: the channel's next sequence number, for
        :func:`logs.json_templates.assemble` (:meth:`set_sequences` gives them back)."""
        for c in channels.tolist():
            seq[c] = self._seq.get(c, 0)

    def set_sequences(self, channels: np.ndarray, seq: np.ndarray) -> None:
        for c in channels.tolist():
            self._seq[c] = int(seq[c])

    def close(self, status: str = "finished", detail: str = "") -> Path:
        """Finish the MCAP (summary, indexes, footer) and rename ``.part`` -> ``.mcap``."""
        if self._closed:
            return self.path
        try:
            self.write("/mission/status", self.last_time_us, {"status": status, "detail": detail})
            if status != "finished":
                self.write("/log", self.last_time_us, log_message(self.stamp(self.last_time_us), "error" if status == "error" else "warning",
                                                                   f"log ended: {status} {detail}".strip()))
            if self._fast is not None:
                self._fast.finish_chunks()
            self._w.finish()
        finally:
            self._closed = True
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()
            os.replace(self.part, self.path)
        return self.path

    def discard(self) -> None:
        """Close without finishing and delete the ``.part``: nothing is left under either name
        (a conversion that failed half-way, ``tiltsil ulog2mcap``)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._f.close()
        finally:
            self.part.unlink(missing_ok=True)

    def __enter__(self) -> "McapRecorder":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close("finished")
        elif issubclass(exc_type, KeyboardInterrupt):
            self.close("interrupted", "KeyboardInterrupt")
        else:
            self.close("error", f"{exc_type.__name__}: {exc}")


def log_message(ts: dict, level: str, message: str, name: str = "tiltsil.mission") -> dict:
    """A ``foxglove.Log`` message."""
    return {"timestamp": ts, "level": LOG_LEVEL[level], "message": message, "name": name, "file": "", "line": 0}
