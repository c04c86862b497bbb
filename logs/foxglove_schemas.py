"""Foxglove's well-known schemas as JSON Schema, derived from Foxglove's own definitions.

The definitions come from the ``foxglove-sdk`` package: ``foxglove.messages.<Name>.get_schema()``
is the schema Foxglove's SDK writes (a protobuf ``FileDescriptorSet``, name ``foxglove.<Name>``).
:func:`json_schema` turns that descriptor into the JSON Schema of the same message in Foxglove's
JSON encoding, following the rules of Foxglove's published JSON schemas (``@foxglove/schemas``):

* every message is an object with ``title`` = its full name (``foxglove.Vector3``, nested too);
* ``google.protobuf.Timestamp``/``Duration`` -> ``{"sec", "nsec"}`` objects titled
  ``time``/``duration``; ``bytes`` -> a base64 string; an enum -> its integer values
  (``oneOf`` of ``const``, each titled with the value's name);
* double/float -> number, integer types -> integer, bool -> boolean, string -> string,
  repeated -> array;
* ``required``: every field except proto3 ``optional`` ones and the ``metadata`` key-value
  lists (added to the definitions later; Foxglove reads files without them).

Nothing here is a hand-written copy: a field Foxglove adds or renames shows up in the schema
the next time the SDK is upgraded.
"""

from __future__ import annotations

import functools
import json

_INT = {"TYPE_INT32", "TYPE_INT64", "TYPE_UINT32", "TYPE_UINT64", "TYPE_SINT32", "TYPE_SINT64", "TYPE_FIXED32", "TYPE_FIXED64",
        "TYPE_SFIXED32", "TYPE_SFIXED64"}
_TIME = {
    "type": "object",
    "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
    "required": ["sec", "nsec"],
}
_DURATION = {
    "type": "object",
    "title": "duration",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
    "required": ["sec", "nsec"],
}


@functools.cache
def _descriptors(name: str):
    """{full message/enum name: descriptor proto} of ``foxglove.<name>``'s FileDescriptorSet."""
    import foxglove.messages as fm
    from google.protobuf import descriptor_pb2

    cls = getattr(fm, name, None)
    if cls is None or not hasattr(cls, "get_schema"):
        raise KeyError(f"foxglove-sdk has no message foxglove.{name}")
    s = cls.get_schema()
    fds = descriptor_pb2.FileDescriptorSet.FromString(bytes(s.data))
    types: dict = {}

    def walk(prefix: str, msgs, enums):
        for e in enums:
            types[f"{prefix}.{e.name}"] = e
        for m in msgs:
            full = f"{prefix}.{m.name}"
            types[full] = m
            walk(full, m.nested_type, m.enum_type)

    for f in fds.file:
        walk(f.package, f.message_type, f.enum_type)
    return s.name, types


def _field_schema(field, types: dict) -> dict:
    from google.protobuf import descriptor_pb2 as d

    FD = d.FieldDescriptorProto
    t = FD.Type.Name(field.type)
    if t == "TYPE_MESSAGE":
        s = _message_schema(field.type_name.lstrip("."), types)
    elif t == "TYPE_ENUM":
        en = field.type_name.lstrip(".")
        e = types[en]
        s = {"title": en, "oneOf": [{"title": v.name, "const": v.number} for v in e.value]}
    elif t in ("TYPE_DOUBLE", "TYPE_FLOAT"):
        s = {"type": "number"}
    elif t in _INT:
        s = {"type": "integer"}
    elif t == "TYPE_BOOL":
        s = {"type": "boolean"}
    elif t == "TYPE_STRING":
        s = {"type": "string"}
    elif t == "TYPE_BYTES":
        s = {"type": "string", "contentEncoding": "base64"}
    else:  # pragma: no cover - not used by Foxglove's schemas
        raise ValueError(f"unsupported protobuf field type {t}")
    if field.label == FD.LABEL_REPEATED:
        s = {"type": "array", "items": s}
    return s


def _message_schema(full: str, types: dict) -> dict:
    if full == "google.protobuf.Timestamp":
        return dict(_TIME)
    if full == "google.protobuf.Duration":
        return dict(_DURATION)
    m = types[full]
    props, req = {}, []
    for f in m.field:
        props[f.name] = _field_schema(f, types)
        if not f.proto3_optional and f.name != "metadata":
            req.append(f.name)
    return {"title": full, "type": "object", "properties": props, "required": req}


@functools.cache
def _schema_text(name: str) -> str:
    full, types = _descriptors(name)
    s = _message_schema(full, types)
    s = {"$schema": "https://json-schema.org/draft/2020-12/schema", "$comment": "derived from foxglove-sdk's protobuf definition", **s}
    return json.dumps(s, separators=(",", ":"))


def json_schema(name: str) -> dict:
    """JSON Schema of ``foxglove.<name>`` (``name`` without the prefix: ``"LocationFix"``)."""
    return json.loads(_schema_text(name.removeprefix("foxglove.")))


def json_schema_bytes(name: str) -> bytes:
    return _schema_text(name.removeprefix("foxglove.")).encode()


def sdk_version() -> str:
    from importlib.metadata import version

    return version("foxglove-sdk")
