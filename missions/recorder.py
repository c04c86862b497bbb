"""MCAP flight log (Foxglove-viewable), written crash-safely.

* Written with the ``mcap`` package's :class:`mcap.writer.Writer` (ZSTD chunks, summary with
  statistics and indexes) to ``<name>.mcap.part``; :meth:`McapRecorder.close` calls
  ``finish()`` and renames to ``<name>.mcap``. Use it as a context manager (or call
  ``close()`` in a ``finally``): an exception or Ctrl-C (``KeyboardInterrupt``; the CLI also
  maps SIGTERM to it) still leaves a valid, finished file, with ``/mission/status`` saying
  how the flight ended.
* Messages go straight into the open chunk (``_FastMessages``: the bytes ``add_message``
  would write, ~1 us a message) and full 1 MiB chunks are zstd-compressed in a worker thread
  while the next one fills; ``McapRecorder(path, fast=False)`` uses ``add_message`` throughout.
* Messages are JSON (``orjson`` when installed, else the standard ``json``; NaN -> null with
  orjson). Log times are sim time in ns (``time_us * 1000``); ``publish_time`` = log time; every message
  also carries ``timestamp`` ({sec, nsec}) for Foxglove's panels.
* Foxglove well-known schemas, JSON Schema encoding: ``/tf`` (``foxglove.FrameTransforms``:
  world -> body, body -> rotor_i, the rotor frames tilted by alpha_i about their arm) and
  ``/pose``, ``/setpoint/pose`` (``foxglove.PoseInFrame`` in ``world``). ``world`` is NED and
  ``body`` FRD; Foxglove only composes transforms, so the axes display as recorded.
* tiltsil JSON-schema channels: ``/setpoint``, ``/rotors``, ``/wrench``, ``/envelope``,
  ``/telemetry`` (the flat row replay and plots use), ``/sensors/imu|mag|baro|gps``,
  ``/preflight``, ``/mission/events``, ``/mission/status``, ``/summary``.
"""

from __future__ import annotations

import json
import os
import struct
import threading
import zlib
from pathlib import Path
from typing import Any

from mcap.records import Chunk, ChunkIndex, MessageIndex
from mcap.writer import CompressionType, IndexType, Writer

_VEC3 = {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}}
_QUAT = {
    "type": "object",
    "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}, "w": {"type": "number"}},
}
_TIME = {
    "type": "object",
    "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
}
_FRAME_TRANSFORM = {
    "title": "foxglove.FrameTransform",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": _VEC3,
        "rotation": _QUAT,
    },
}
SCHEMAS: dict[str, dict] = {
    "foxglove.FrameTransforms": {
        "title": "foxglove.FrameTransforms",
        "description": "An array of FrameTransform messages",
        "type": "object",
        "properties": {"transforms": {"type": "array", "items": _FRAME_TRANSFORM}},
    },
    "foxglove.PoseInFrame": {
        "title": "foxglove.PoseInFrame",
        "description": "A timestamped pose for an object or reference frame in 3D space",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "pose": {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}},
        },
    },
}

_NUM = {"type": "number"}
_NUMS = {"type": "array", "items": {"type": "number"}}


def _obj(title: str, **props) -> dict:
    return {"title": title, "type": "object", "properties": {"timestamp": _TIME, **props}}


CUSTOM = {
    "/setpoint": _obj("tiltsil.Setpoint", position_ned_m=_NUMS, quat_wxyz=_NUMS, euler_ref_deg=_NUMS, step_index=_NUM, step_kind={"type": "string"}),
    "/rotors": _obj(
        "tiltsil.Rotors",
        thrust_n=_NUMS,
        thrust_ratio=_NUMS,
        thrust_cmd_ratio=_NUMS,
        speed_rad_s=_NUMS,
        speed_cmd_rad_s=_NUMS,
        tilt_deg=_NUMS,
        tilt_cmd_deg=_NUMS,
        saturated=_NUMS,
        demand_ratio=_NUM,
    ),
    "/wrench": _obj("tiltsil.Wrench", requested_frd=_NUMS, achieved_frd=_NUMS, force_disturbance_ned=_NUMS, moment_disturbance_frd=_NUMS),
    "/envelope": _obj("tiltsil.EnvelopeMargin", roll_deg=_NUM, pitch_deg=_NUM, chi=_NUM, limit=_NUM, margin=_NUM),
    "/telemetry": _obj("tiltsil.TelemetryRow", columns={"type": "array", "items": {"type": "string"}}, row=_NUMS),
    "/sensors/imu": _obj("tiltsil.Imu", accel_m_s2=_NUMS, gyro_rad_s=_NUMS),
    "/sensors/mag": _obj("tiltsil.Mag", mag_gauss=_NUMS),
    "/sensors/baro": _obj("tiltsil.Baro", abs_pressure_hpa=_NUM, pressure_alt_m=_NUM, temperature_c=_NUM),
    "/sensors/gps": _obj("tiltsil.Gps", lat_deg_e7=_NUM, lon_deg_e7=_NUM, alt_mm=_NUM, vel_ned_cm_s=_NUMS, eph_cm=_NUM, epv_cm=_NUM, fix_type=_NUM, satellites=_NUM),
    "/preflight": {"title": "tiltsil.Preflight", "type": "object"},
    "/mission": {"title": "tiltsil.Mission", "type": "object"},
    "/mission/events": {"title": "tiltsil.MissionEvent", "type": "object"},
    "/mission/status": {"title": "tiltsil.MissionStatus", "type": "object"},
    "/summary": {"title": "tiltsil.Summary", "type": "object"},
}
FOXGLOVE_TOPICS = {"/tf": "foxglove.FrameTransforms", "/pose": "foxglove.PoseInFrame", "/setpoint/pose": "foxglove.PoseInFrame"}


def stamp(time_us: int) -> dict:
    return {"sec": int(time_us // 1_000_000), "nsec": int(time_us % 1_000_000) * 1000}


def _json_default(o: Any):
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o)}")


_JSON_ENC = json.JSONEncoder(default=_json_default, separators=(",", ":"), check_circular=False).encode
try:  # optional accelerator (~9x faster on the flight's messages); same JSON text otherwise
    import orjson as _orjson

    def _encode(msg: dict) -> bytes:
        return _orjson.dumps(msg, option=_orjson.OPT_SERIALIZE_NUMPY)

except ImportError:  # pragma: no cover - depends on the environment

    def _encode(msg: dict) -> bytes:
        return _JSON_ENC(msg).encode()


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

        th = threading.Thread(target=work, name="mcap-chunk", daemon=True)
        th.start()
        self._pending = (th, full, res)

    def drain(self) -> None:
        """Write the pending compressed chunk, if any (the Writer's own chunk layout)."""
        if self._pending is None:
            return
        th, full, res = self._pending
        self._pending = None
        th.join()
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
            for cid, mi in full.message_indices.items():
                index.message_index_offsets[cid] = mi_start + rb.count
                mi.write(rb)
        index.message_index_length = rb.count
        w._Writer__flush()
        w._Writer__chunk_indices.append(index)


def _zstd_compress(data: bytes) -> bytes:
    import zstandard

    return zstandard.compress(data)


class McapRecorder:
    """``McapRecorder(path)`` -> ``write(topic, time_us, dict)`` ... ``close(status)``.

    ``fast=False`` writes every message through ``mcap.writer.Writer.add_message`` (the
    reference path; the default appends the same bytes directly, see ``_FastMessages``)."""

    def __init__(self, path: str | Path, *, library: str = "tiltsil", fast: bool = True):
        self.path = Path(path)
        if self.path.suffix != ".mcap":
            self.path = self.path.with_name(self.path.name + ".mcap")
        self.part = self.path.with_name(self.path.name + ".part")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.part, "wb")
        chunk_size = 1 << 20
        self._w = Writer(self._f, compression=CompressionType.ZSTD, chunk_size=chunk_size)
        self._w.start(profile="", library=library)
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._closed = False
        self.last_time_us = 0
        for topic, schema_name in FOXGLOVE_TOPICS.items():
            sid = self._w.register_schema(name=schema_name, encoding="jsonschema", data=json.dumps(SCHEMAS[schema_name]).encode())
            self._channels[topic] = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        for topic, schema in CUSTOM.items():
            sid = self._w.register_schema(name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode())
            self._channels[topic] = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        self._fast = _FastMessages.attach(self._w, chunk_size) if fast else None
        self._add = self._fast.add if self._fast is not None else self._add_message

    def _add_message(self, channel_id: int, t_ns: int, data: bytes, sequence: int) -> None:
        self._w.add_message(channel_id=channel_id, log_time=t_ns, data=data, publish_time=t_ns, sequence=sequence)

    def write(self, topic: str, time_us: int, msg: dict) -> None:
        if self._closed:
            return
        ch = self._channels[topic]
        t_ns = int(time_us) * 1000
        if "timestamp" not in msg:
            msg = {"timestamp": stamp(time_us), **msg}
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        self._add(ch, t_ns, _encode(msg), seq)
        if time_us > self.last_time_us:
            self.last_time_us = int(time_us)

    def write_raw(self, topic: str, time_us: int, json_text: str) -> None:
        """Write an already-encoded JSON message (must carry its own ``timestamp``)."""
        if self._closed:
            return
        t_ns = int(time_us) * 1000
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        self._add(self._channels[topic], t_ns, json_text.encode(), seq)
        if time_us > self.last_time_us:
            self.last_time_us = int(time_us)

    def close(self, status: str = "finished", detail: str = "") -> Path:
        """Finish the MCAP (summary, indexes, footer) and rename ``.part`` -> ``.mcap``."""
        if self._closed:
            return self.path
        try:
            self.write("/mission/status", self.last_time_us, {"status": status, "detail": detail})
            if self._fast is not None:
                self._fast.drain()
            self._w.finish()
        finally:
            self._closed = True
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()
            os.replace(self.part, self.path)
        return self.path

    def __enter__(self) -> "McapRecorder":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close("finished")
        elif issubclass(exc_type, KeyboardInterrupt):
            self.close("interrupted", "KeyboardInterrupt")
        else:
            self.close("error", f"{exc_type.__name__}: {exc}")
