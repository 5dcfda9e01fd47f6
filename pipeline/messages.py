"""Messages in a container-neutral form, and their ROS 1, ROS 2 and JSON encodings.

A :class:`Message` holds the fields of a ROS 2 message as nested dicts (without the
header stamp, which is kept in nanoseconds beside them). The encoders walk rosbags'
field definitions, so any type in the typestores can be written, and fields a message
leaves out get the ROS default (0, "", empty array).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

_NUMPY = {
    "bool": np.bool_,
    "int8": np.int8,
    "uint8": np.uint8,
    "byte": np.uint8,
    "char": np.uint8,
    "int16": np.int16,
    "uint16": np.uint16,
    "int32": np.int32,
    "uint32": np.uint32,
    "int64": np.int64,
    "uint64": np.uint64,
    "float32": np.float32,
    "float64": np.float64,
}
_JSON_TYPES = {"bool": "boolean", "string": "string", "float32": "number", "float64": "number"}
_BASE, _NAME, _ARRAY, _SEQUENCE = 1, 2, 3, 4


@dataclass
class Message:
    """One message: ``stamp_ns`` is the header stamp (None: the type has no header)."""

    topic: str
    msgtype: str
    log_ns: int
    stamp_ns: int | None = None
    fields: dict[str, Any] = field(default_factory=dict)
    frame_id: str = ""


@cache
def typestore(ros_version: int) -> Typestore:
    """The typestore used to encode ROS 1 (Noetic) or ROS 2 (Humble) messages."""
    return get_typestore(Stores.ROS1_NOETIC if ros_version == 1 else Stores.ROS2_HUMBLE)


def msgdef(msgtype: str, ros_version: int) -> str:
    """The concatenated message definition a recorder stores for ``msgtype``."""
    return typestore(ros_version).generate_msgdef(msgtype, ros_version=ros_version)[0]


def ros1_name(msgtype: str) -> str:
    """``geometry_msgs/msg/PoseStamped`` -> ``geometry_msgs/PoseStamped``."""
    return msgtype.replace("/msg/", "/")


def _time(ns: int) -> dict[str, int]:
    return {"sec": int(ns // 1_000_000_000), "nanosec": int(ns % 1_000_000_000)}


def _default(ros_version: int, spec: tuple[Any, Any]) -> Any:
    """The ROS default of a field that a message leaves out (a new object each call)."""
    kind, detail = spec
    if kind == _BASE:
        name = detail[0]
        return "" if name == "string" else _NUMPY[name](0).item()
    if kind == _NAME:
        return _builder(ros_version, detail)({})
    if kind == _ARRAY:
        (sub, count) = detail
        if sub[0] == _BASE and sub[1][0] != "string":
            return np.zeros(count, dtype=_NUMPY[sub[1][0]])
        return [_default(ros_version, sub) for _ in range(count)]
    sub = detail[0]
    if sub[0] == _BASE and sub[1][0] != "string":
        return np.zeros(0, dtype=_NUMPY[sub[1][0]])
    return []


def _converter(ros_version: int, spec: tuple[Any, Any]) -> Callable[[Any], Any]:
    """The function that turns a value given for a field of type ``spec`` into what the
    rosbags message class takes (a range error raises, as numpy's scalar types do)."""
    kind, detail = spec
    if kind == _BASE:
        name = detail[0]
        if name == "string":
            return str
        if name == "float64":
            return float
        scalar = _NUMPY[name]
        return lambda value: scalar(value).item()
    if kind == _NAME:
        return _builder(ros_version, detail)
    sub = detail[0]
    if sub[0] == _BASE and sub[1][0] != "string":
        dtype = _NUMPY[sub[1][0]]
        return lambda value: np.asarray(value, dtype=dtype)
    item = _converter(ros_version, sub)
    return lambda value: [item(v) for v in value]


@cache
def _builder(ros_version: int, msgtype: str) -> Callable[[dict[str, Any]], Any]:
    """A function from a message's field values (nested dicts) to its rosbags object,
    the type's fields walked once: the simulator writes hundreds of thousands."""
    ts = typestore(ros_version)
    cls = ts.types[msgtype]
    plan = [(name, _converter(ros_version, spec), spec) for name, spec in ts.fielddefs[msgtype][1]]

    def build(values: dict[str, Any]) -> Any:
        return cls(**{
            name: convert(values[name]) if name in values else _default(ros_version, spec)
            for name, convert, spec in plan
        })  # fmt: skip

    return build


def _with_header(msg: Message, seq: int) -> dict[str, Any]:
    values = dict(msg.fields)
    if msg.stamp_ns is not None:
        values["header"] = {"seq": seq, "stamp": _time(msg.stamp_ns), "frame_id": msg.frame_id}
    return values


def to_ros(msg: Message, ros_version: int, seq: int = 0) -> Any:
    """The rosbags message object of ``msg`` for ROS 1 or ROS 2."""
    values = _with_header(msg, seq)
    if ros_version == 2 and "header" in values:
        values["header"].pop("seq")
    return _builder(ros_version, msg.msgtype)(values)


def serialize(msg: Message, ros_version: int, seq: int = 0) -> bytes:
    """ROS 1 wire bytes or ROS 2 CDR bytes of ``msg``."""
    ts = typestore(ros_version)
    obj = to_ros(msg, ros_version, seq)
    data = (
        ts.serialize_ros1(obj, msg.msgtype)
        if ros_version == 1
        else ts.serialize_cdr(obj, msg.msgtype)
    )
    return bytes(data)


def _plain(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, list):
        return [_plain(v) for v in obj]
    if hasattr(obj, "__dataclass_fields__"):
        return {k: _plain(getattr(obj, k)) for k in obj.__dataclass_fields__ if k != "__msgtype__"}
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def to_json(msg: Message) -> bytes:
    """The JSON encoding of ``msg`` (ROS 2 field names; NaN becomes null)."""
    return json.dumps(_plain(to_ros(msg, 2)), separators=(",", ":"), allow_nan=False).encode()


def _schema_of(ts: Typestore, spec: tuple[Any, Any]) -> dict[str, Any]:
    kind, detail = spec
    if kind == _BASE:
        name = detail[0]
        return {"type": _JSON_TYPES.get(name, "integer")} | (
            {"type": ["number", "null"]} if name.startswith("float") else {}
        )
    if kind == _NAME:
        return json_schema(detail, ts)
    return {"type": "array", "items": _schema_of(ts, detail[0])}


def json_schema(msgtype: str, ts: Typestore | None = None) -> dict[str, Any]:
    """A JSON Schema (draft 2020-12 subset) for the ROS 2 type ``msgtype``."""
    ts = ts or typestore(2)
    fields = ts.fielddefs[msgtype][1]
    schema: dict[str, Any] = {
        "type": "object",
        "title": msgtype,
        "properties": {name: _schema_of(ts, spec) for name, spec in fields},
        "required": [name for name, _ in fields],
    }
    return schema
