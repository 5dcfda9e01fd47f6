"""Bulk extraction of requested fields from many serialized messages of one type.

Deserialising every message costs several microseconds; a flight has tens of thousands.
Messages of one type whose variable-length parts (strings, sequences) have the same
lengths share one byte layout, and then each requested numeric field sits at the same
offset in every message: one numpy slice reads it for all of them.

The layout is *proved*, not guessed: a walk over the type's field definitions gives
the offsets of every length prefix in a probe message; if every message of the group
has the same byte length and the same value at each of those offsets, then (by
induction over the prefixes) all share the probe's layout. String fields must also be
byte-identical across the group. A few messages are then decoded in full and compared.
Anything that does not verify is decoded message by message by the caller.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from rosbags.typesys.store import Typestore

_SIZES = {
    "bool": 1, "int8": 1, "uint8": 1, "byte": 1, "char": 1, "int16": 2, "uint16": 2,
    "int32": 4, "uint32": 4, "float32": 4, "int64": 8, "uint64": 8, "float64": 8,
}  # fmt: skip
_DTYPES = {
    "bool": "?", "int8": "i1", "uint8": "u1", "byte": "u1", "char": "u1", "int16": "<i2",
    "uint16": "<u2", "int32": "<i4", "uint32": "<u4", "float32": "<f4", "int64": "<i8",
    "uint64": "<u8", "float64": "<f8",
}  # fmt: skip
_BASE, _NAME, _ARRAY, _SEQUENCE = 1, 2, 3, 4
#: Groups smaller than this are cheaper to decode one by one.
MIN_GROUP = 16
#: How many messages of a group are decoded in full to cross-check the extraction.
CHECKS = 3


@dataclass
class Layout:
    """Offsets in one message: numeric leaves, string leaves and length prefixes."""

    numeric: dict[str, tuple[int, str, int | None]] = field(default_factory=dict)
    strings: dict[str, tuple[int, int]] = field(default_factory=dict)
    prefixes: list[int] = field(default_factory=list)


class _Walker:
    """Walks one serialized message (CDR little-endian or ROS 1) along its field defs."""

    def __init__(self, store: Typestore, data: bytes, ros1: bool) -> None:
        self.store, self.data, self.ros1 = store, data, ros1
        self.pos = 0 if ros1 else 4  # CDR: a 4-byte encapsulation header first
        self.layout = Layout()

    def align(self, size: int) -> None:
        if not self.ros1 and size > 1:
            rel = self.pos - 4
            self.pos = 4 + (rel + size - 1) // size * size

    def count(self) -> int:
        self.align(4)
        self.layout.prefixes.append(self.pos)
        (n,) = struct.unpack_from("<I", self.data, self.pos)
        self.pos += 4
        return n

    def string(self, path: str | None) -> None:
        n = self.count()
        if path is not None:
            self.layout.strings[path] = (self.pos, n)
        self.pos += n

    def message(self, msgtype: str, prefix: str) -> None:
        for name, spec in self.store.fielddefs[msgtype][1]:
            self.node(spec, f"{prefix}{name}")

    def node(self, spec: tuple[Any, Any], path: str) -> None:
        kind, detail = spec
        if kind == _BASE:
            base = detail[0]
            if base == "string":
                self.string(path)
                return
            self.align(_SIZES[base])
            self.layout.numeric[path] = (self.pos, base, None)
            self.pos += _SIZES[base]
        elif kind == _NAME:
            self.message(detail, f"{path}.")
        else:
            sub, length = (detail[0], detail[1]) if kind == _ARRAY else (detail[0], None)
            if not self.ros1 and kind == _SEQUENCE:
                self.align(4)
            start = self.pos
            n = length if kind == _ARRAY else self.count()
            if sub[0] == _BASE and sub[1][0] != "string":
                base = sub[1][0]
                if n:  # CDR pads before the first element: an empty sequence has none
                    self.align(_SIZES[base])
                self.layout.numeric[path] = (self.pos, base, n)
                self.pos += n * _SIZES[base]
                return
            for i in range(n):
                self.node(sub, f"{path}[{i}]")
            if sub[0] == _BASE:  # a sequence of strings: its whole span, count included
                self.layout.strings[path] = (start, self.pos - start)


def layout_of(store: Typestore, msgtype: str, data: bytes, ros1: bool) -> Layout | None:
    """The layout of one serialized message, or None where it cannot be walked."""
    if not ros1 and (len(data) < 4 or data[1] != 1):  # only little-endian CDR
        return None
    walker = _Walker(store, data, ros1)
    try:
        walker.message(msgtype, "")
    except (struct.error, KeyError, IndexError):
        return None
    return walker.layout if walker.pos <= len(data) else None


def _values(buf: np.ndarray, spec: tuple[int, str, int | None]) -> np.ndarray:
    offset, base, count = spec
    if count == 0:
        return np.zeros((buf.shape[0], 0), dtype=_DTYPES[base])
    width = _SIZES[base] * (1 if count is None else count)
    raw = np.ascontiguousarray(buf[:, offset : offset + width])
    out = raw.view(_DTYPES[base])
    return out[:, 0] if count is None else out


def extract_group(
    store: Typestore,
    msgtype: str,
    raws: Sequence[bytes],
    paths: Sequence[str],
    ros1: bool,
    decode: Callable[[bytes], Any],
    get: Callable[[Any, str], Any],
) -> dict[str, list[Any]] | None:
    """Values of ``paths`` (plus ``header.stamp.*`` where present) for each message of a
    group of equal-length messages, or None if the shared layout cannot be proved."""
    n = len(raws)
    if n < MIN_GROUP:
        return None
    layout = layout_of(store, msgtype, raws[0], ros1)
    if layout is None:
        return None
    buf = np.frombuffer(b"".join(raws), dtype=np.uint8).reshape(n, len(raws[0]))
    for offset in layout.prefixes:
        column = np.ascontiguousarray(buf[:, offset : offset + 4])
        if not np.all(column == column[0]):
            return None
    probe = decode(raws[0])
    out: dict[str, list[Any]] = {}
    wanted = [*paths]
    for key in ("header.stamp.sec", "header.stamp.nanosec"):
        if key in layout.numeric:
            wanted.append(key)
    for path in wanted:
        if path in layout.numeric:
            values = _values(buf, layout.numeric[path])
            out[path] = list(values) if values.ndim == 2 else values.tolist()
        elif path in layout.strings:
            start, width = layout.strings[path]
            span = buf[:, start : start + width]
            if not np.all(span == span[0]):
                return None
            value = get(probe, path)
            out[path] = [value] * n
        else:
            return None  # a nested message or a field this walk does not cover
    rng = np.random.default_rng(n)
    for i in {0, n - 1, *rng.integers(0, n, CHECKS).tolist()}:
        msg = decode(raws[i])
        for path in paths:
            want = get(msg, path)
            got = out[path][i]
            if not np.array_equal(np.asarray(want), np.asarray(got)):
                return None
    return out
