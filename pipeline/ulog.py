"""PX4 ULog files (``.ulg``) through pyulog, as the other containers' :class:`LogContents`.

A topic is named by its ULog message name; a multi-instance topic's instance 0 is the
bare name and instance k is ``name[k]`` (``battery_status[1]``). A field is a key of the
message (``z``, ``previous.x``); an array field is its base name (``output``, for
``output[0]`` .. ``output[15]``) and a member of an array of structs is
``esc[].esc_rpm``, one array per message. Times are the messages' ``timestamp``,
microseconds since boot, as integer nanoseconds; ``timestamp_sample`` (when the sample
was taken), where a message has it, serves as its header stamp.

pyulog reads past damage without raising: it re-synchronises and drops what it cannot
parse, and a file cut short simply ends. This reader walks the file's message headers
itself to tell how much of it is intact, refuses a file with no readable definitions or
data, and marks one damaged later as ``partial`` with a warning saying where.
"""

from __future__ import annotations

import contextlib
import io
import re
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pyulog import ULog
from pyulog.core import ULogException

from ..core.errors import LimitError
from .containers import LogContents, LogError, TopicData
from .limits import MiB, ReadLimits

HEADER_BYTES = 16  # magic (7), version (1), timestamp (8)
_INSTANCE = re.compile(r"^(?P<name>[A-Za-z0-9_]+)(\[(?P<k>\d+)\])?$")
#: Info fields copied into the flight's metadata, as ``ulog.<key>``.
INFO_KEYS = ("sys_name", "ver_hw", "ver_sw", "ver_sw_release", "sys_uuid", "time_ref_utc")


def topic_instance(topic: str) -> tuple[str, int]:
    """``("battery_status", 1)`` for ``battery_status[1]``, instance 0 for a bare name."""
    m = _INSTANCE.match(topic)
    if m is None:
        raise ValueError(f"not a ULog topic name: {topic!r} (use name or name[k])")
    return m["name"], int(m["k"] or 0)


@dataclass
class Layout:
    """What a walk of a ULog's message headers found, before pyulog parses anything:
    how far the chain of headers runs intact (the file's size if whole), the format
    definitions ``{name: [(type, array size, field)]}`` of its definitions section, and the
    message names its subscriptions ('A' messages) add, in order."""

    intact: int
    formats: dict[str, list[tuple[str, int, str]]]
    added: list[str]
    data_start: int | None = None  # where the data section begins (None: never reached)


_FORMAT, _ADD, _END_OF_DEFINITIONS = ord("F"), ord("A"), (ord("A"), ord("L"), ord("C"))


def _format_field(text: str) -> tuple[str, int, str] | None:
    """(type, array size, name) of one field of a format, split as pyulog splits it; None
    where pyulog would refuse it or there is nothing."""
    parts = text.split(" ")
    if len(parts) < 2:
        return None
    kind, a = parts[0], parts[0].find("[")
    if a == -1:
        return kind, 0, parts[1]
    try:
        return kind[:a], int(kind[a + 1 : kind.find("]")]), parts[1]
    except ValueError:
        return None


def walk(data: bytes) -> Layout:
    """The chain of message headers (uint16 size, uint8 type) from the file header, up to
    a message that overruns the file or has no type; its formats and subscriptions. A
    format field that does not parse is left for pyulog to refuse."""
    pos, end = HEADER_BYTES, len(data)
    formats: dict[str, list[tuple[str, int, str]]] = {}
    added: list[str] = []
    definitions, data_start = True, None
    while pos + 3 <= end:
        size, kind = struct.unpack_from("<HB", data, pos)
        if kind == 0 or pos + 3 + size > end:
            break
        body = data[pos + 3 : pos + 3 + size]
        if definitions and kind in _END_OF_DEFINITIONS:
            definitions, data_start = False, pos
        if definitions and kind == _FORMAT:
            name, _, spec = body.decode("utf-8", "replace").partition(":")
            formats[name] = [f for part in spec.split(";") if (f := _format_field(part))]
        elif kind == _ADD and size > 3:
            added.append(body[3:].decode("utf-8", "replace"))
        pos += 3 + size
    return Layout(pos, formats, added, data_start)


#: ULog's scalar types (a field of any other type names a nested format).
SCALARS = frozenset(("int8_t", "uint8_t", "int16_t", "uint16_t", "int32_t", "uint32_t",
                     "int64_t", "uint64_t", "float", "double", "bool", "char"))  # fmt: skip


def check_layout(path: Path, layout: Layout, limits: ReadLimits) -> None:
    """Refuse, before pyulog flattens them into one Python object per scalar, formats that
    nest deeper than ``limits.schema_depth``, refer to themselves, or flatten (over every
    subscription) to more than ``limits.schema_fields`` fields."""
    flat: dict[str, int] = {}

    def count(name: str, trail: tuple[str, ...]) -> int:
        if name in flat:
            return flat[name]
        if name in trail:
            raise LogError(path, f"format {trail[0]!r} nests itself ({' -> '.join((*trail, name))})"
                           ": a damaged or hostile ULog")  # fmt: skip
        if len(trail) >= limits.schema_depth:
            raise LimitError(
                f"{path}: format {trail[0]!r} nests more than "
                f"{limits.schema_depth} levels deep (a damaged or hostile ULog)"
            )
        total = 0
        for kind, n, _ in layout.formats.get(name, []):
            one = 1 if kind in SCALARS else count(kind, (*trail, name))
            total += one * max(n, 1)
            if total > limits.schema_fields:
                break
        flat[name] = total
        return total

    fields = 0
    for name in layout.added:
        fields += count(name, ())
        if fields > limits.schema_fields:
            raise LimitError(
                f"{path}: its subscriptions flatten to more than {limits.schema_fields} fields "
                f"({name!r} among them), the limit per log: a damaged or hostile ULog (for a "
                "real one raise the profile's [limits] schema_fields)"
            )


def _field(arrays: Mapping[str, np.ndarray], path: str) -> list[Any] | None:
    """One value per message of ``path``: a number; or an array, for an array field
    (``output`` gathers ``output[0]``, ``output[1]``, ...) or an array of structs
    (``esc[].esc_rpm`` gathers ``esc[0].esc_rpm``, ...), in index order."""
    if path in arrays:
        return arrays[path].tolist()
    head, _, tail = path.partition("[]") if "[]" in path else (path, "", "")
    pattern = re.compile(re.escape(head) + r"\[(\d+)\]" + re.escape(tail) + "$")
    parts = sorted((int(m[1]), k) for k in arrays if (m := pattern.match(k)))
    if not parts:
        return None
    return list(np.column_stack([arrays[k] for _, k in parts]).astype(np.float64))


def read_ulog(path: Path, requests: Mapping[str, Sequence[str]], limits: ReadLimits) -> LogContents:
    """The requested ``{topic: [field paths]}`` of the ULog at ``path``."""
    size = path.stat().st_size
    if size > limits.log_bytes:
        raise LimitError(
            f"{path}: a ULog of {size / MiB:.0f} MiB, more than the limit of "
            f"{limits.log_bytes / MiB:.0f} MiB per log (raise the profile's [limits] log_mib)"
        )
    wanted = {}
    for t in requests:
        with contextlib.suppress(ValueError):  # not a ULog name (/quad/pose): not in the log
            wanted[t] = topic_instance(t)
    data = path.read_bytes()
    layout = walk(data)
    check_layout(path, layout, limits)
    intact = layout.intact
    if layout.data_start is None and intact < size:
        # pyulog's definitions reader steps back over a message that overruns the file
        # and can loop there for ever: a log whose definitions are broken has no data
        raise LogError(path, f"a damaged PX4 ULog: its definitions section breaks at byte "
                             f"{intact} of {size}, before any data")  # fmt: skip
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # pyulog prints its warnings
            ulog = ULog(io.BytesIO(data), None, True)  # every topic: 30 ms a MB
    except (ULogException, struct.error, ValueError, TypeError, IndexError) as exc:
        raise LogError(path, f"not a readable PX4 ULog: {type(exc).__name__}: {exc}") from None
    if not ulog.message_formats or (not ulog.data_list and intact < size):
        raise LogError(
            path,
            f"a damaged PX4 ULog: no message definitions or data could be read (the "
            f"messages are intact up to byte {intact} of {size})",
        )
    available = {
        (d.name if d.multi_id == 0 else f"{d.name}[{d.multi_id}]"): d.name for d in ulog.data_list
    }
    instances = {(d.name, d.multi_id): d for d in ulog.data_list}
    topics: dict[str, TopicData] = {}
    for topic, (name, k) in wanted.items():
        d = instances.get((name, k))
        if d is None:
            continue
        arrays = d.data
        if "timestamp" not in arrays:
            raise LogError(path, f"messages of type {name} have no timestamp field", topic)
        fields: dict[str, list[Any]] = {}
        for p in requests[topic]:
            values = _field(arrays, p)
            if values is None:
                raise LogError(path, f"messages of type {name} have no field {p!r}", topic)
            fields[p] = values
        log_ns = arrays["timestamp"].astype(np.int64) * 1000
        sample = arrays.get("timestamp_sample")
        stamp_ns = None if sample is None else sample.astype(np.int64) * 1000
        topics[topic] = TopicData(topic, name, log_ns, stamp_ns, fields)
    warnings, partial = [], False
    if ulog.file_corruption or intact < size:
        partial = True
        warnings.append(
            f"the ULog is damaged (its messages are intact up to byte {intact} of {size}; "
            "pyulog skipped what it could not parse): the data read before and after is kept"
        )
    lost = sum(int(getattr(x, "duration", 0)) for x in ulog.dropouts)
    if lost:
        warnings.append(f"the logger dropped data {len(ulog.dropouts)} times ({lost} ms in all)")
    info = ulog.msg_info_dict
    metadata = {f"ulog.{k}": str(info[k]) for k in INFO_KEYS if k in info}
    return LogContents(path, "PX4 ULog", topics, available, metadata, warnings, partial)
