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


def intact_bytes(data: bytes) -> int:
    """How far the chain of message headers (uint16 size, uint8 type) runs from the file
    header without a message that overruns the file or has no type: the file's size if
    it is whole."""
    pos, end = HEADER_BYTES, len(data)
    while pos + 3 <= end:
        size, kind = struct.unpack_from("<HB", data, pos)
        if kind == 0 or pos + 3 + size > end:
            return pos
        pos += 3 + size
    return pos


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
    intact = intact_bytes(data)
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
