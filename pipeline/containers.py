"""Read the topics a profile needs from any log container of LOGS.md.

MCAP files (ROS 2 CDR, ROS 1 and JSON messages) are read with the ``mcap`` reader and
decoded by rosbags from the schemas the file carries; ROS 1 bags and ROS 2 bag folders
(sqlite3 or mcap storage) with rosbags' ``AnyReader``, which also decodes custom types
from the definitions stored in the file. Only requested topics are decoded, and of each
message only the requested fields are kept. Several connections on one topic are merged.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, SeekingReader
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.base import TypesysError

MCAP_MAGIC = b"\x89MCAP0\r\n"
BAG1_MAGIC = b"#ROSBAG V2.0\n"
ULOG_MAGIC = b"ULog\x01\x12\x35"


class LogError(Exception):
    """A log that cannot be read: names the file, the topic and the offset where known."""

    def __init__(
        self, path: Path | str, reason: str, topic: str | None = None, offset: int | None = None
    ) -> None:
        self.path, self.reason, self.topic, self.offset = str(path), reason, topic, offset
        where = f"{self.path}" + (f": topic {topic}" if topic else "")
        at = f" (at byte {offset})" if offset is not None else ""
        super().__init__(f"{where}: {reason}{at}")


@dataclass
class TopicData:
    """What was read of one topic: times in integer ns and the requested fields.

    ``stamp_ns`` is None when the type has no header. ``fields`` maps each requested
    field path to one value per message (a number, a string, or an array).
    """

    topic: str
    msgtype: str
    log_ns: np.ndarray
    stamp_ns: np.ndarray | None
    fields: dict[str, list[Any]]
    connections: int = 1


@dataclass
class LogContents:
    """The requested topics of one log, what else it holds, and what went wrong."""

    path: Path
    container: str
    topics: dict[str, TopicData]
    available: dict[str, str]
    metadata: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    partial: bool = False  # damage stopped reading early: what came before is kept


def _get(obj: Any, name: str) -> Any:
    return obj[name] if isinstance(obj, Mapping) else getattr(obj, name)


def extract(message: Any, path: str) -> Any:
    """The value at a dotted field path (``pose.position.z``) of a decoded message."""
    value = message
    for part in path.split("."):
        value = _get(value, part)
    return value


def _stamp(message: Any) -> int | None:
    try:
        st = _get(_get(message, "header"), "stamp")
    except (AttributeError, KeyError, TypeError):
        return None
    try:
        return int(_get(st, "sec")) * 1_000_000_000 + int(_get(st, "nanosec"))
    except (AttributeError, KeyError):
        return int(_get(st, "secs")) * 1_000_000_000 + int(_get(st, "nsecs"))


class _Collector:
    """Accumulates the requested fields of one topic's messages."""

    def __init__(self, topic: str, msgtype: str, paths: Sequence[str]) -> None:
        self.topic, self.msgtype, self.paths = topic, msgtype, list(paths)
        self.log: list[int] = []
        self.stamp: list[int | None] = []
        self.values: dict[str, list[Any]] = {p: [] for p in self.paths}
        self.connections = 0

    def add(self, path: Path, log_ns: int, message: Any) -> None:
        self.log.append(log_ns)
        self.stamp.append(_stamp(message))
        for p in self.paths:
            try:
                value = extract(message, p)
            except (AttributeError, KeyError, TypeError):
                raise LogError(
                    path, f"messages of type {self.msgtype} have no field {p!r}", self.topic
                ) from None
            self.values[p].append(value)

    def result(self) -> TopicData:
        has_header = bool(self.stamp) and all(s is not None for s in self.stamp)
        return TopicData(
            self.topic,
            self.msgtype,
            np.asarray(self.log, dtype=np.int64),
            np.asarray(self.stamp, dtype=np.int64) if has_header else None,
            self.values,
            self.connections,
        )


def _mcap_decoder(path: Path, schema: Any, channel: Any) -> Any:
    """A function raw bytes -> decoded message for one MCAP channel."""
    enc = channel.message_encoding
    if enc == "json":
        return lambda data: json.loads(data)
    if schema is None or not schema.data:
        raise LogError(path, f"message encoding {enc!r} without a schema", channel.topic)
    text = schema.data.decode()
    try:
        if schema.encoding == "ros2msg" and enc == "cdr":
            store = get_typestore(Stores.EMPTY)
            store.register(get_types_from_msg(text, schema.name))
            name = schema.name
            return lambda data: store.deserialize_cdr(data, name)
        if schema.encoding == "ros2idl" and enc == "cdr":
            store = get_typestore(Stores.EMPTY)
            store.register(get_types_from_idl(text))
            name = schema.name
            return lambda data: store.deserialize_cdr(data, name)
        if schema.encoding == "ros1msg" and enc == "ros1":
            store = get_typestore(Stores.EMPTY)
            name = schema.name if "/msg/" in schema.name else schema.name.replace("/", "/msg/", 1)
            store.register(get_types_from_msg(text, name))
            return lambda data: store.deserialize_ros1(data, name)
    except TypesysError as exc:
        raise LogError(
            path, f"cannot parse the schema {schema.name!r}: {exc}", channel.topic
        ) from None
    raise LogError(
        path,
        f"unsupported encoding: schema {schema.encoding!r}, messages {enc!r}",
        channel.topic,
    )


def _read_mcap(path: Path, requests: Mapping[str, Sequence[str]]) -> LogContents:
    warnings: list[str] = []
    with path.open("rb") as stream:
        try:
            reader: Any = SeekingReader(stream, validate_crcs=True)
            summary = reader.get_summary()
            if summary is None:
                raise McapError("no summary section")
            channels = summary.channels
            schemas = summary.schemas
            metadata = {}
            for m in reader.iter_metadata():
                metadata |= dict(m.metadata)
            records = reader.iter_messages(topics=list(requests), log_time_order=True)
        except (McapError, ValueError, EOFError, OSError) as exc:
            # No usable summary (a truncated file): read front to back what is intact.
            stream.seek(0)
            warnings.append(
                f"{path}: no intact summary section ({type(exc).__name__}: {exc}); "
                "reading the file from the start"
            )
            channels, schemas, metadata = {}, {}, {}
            # file order: sorting by log time would read everything before yielding
            records = NonSeekingReader(stream, validate_crcs=True).iter_messages(
                topics=list(requests), log_time_order=False
            )
        collectors: dict[str, _Collector] = {}
        decoders: dict[int, Any] = {}
        partial = False
        seen_channels: dict[str, set[int]] = {}
        try:
            for schema, channel, message in records:
                channels.setdefault(channel.id, channel)
                if schema is not None:
                    schemas.setdefault(schema.id, schema)
                if channel.id not in decoders:
                    decoders[channel.id] = _mcap_decoder(path, schema, channel)
                    name = schema.name if schema is not None else "json"
                    name = name if "/msg/" in name else name.replace("/", "/msg/", 1)
                    col = collectors.get(channel.topic)
                    if col is None:
                        col = collectors[channel.topic] = _Collector(
                            channel.topic, name, requests[channel.topic]
                        )
                    elif col.msgtype != name:
                        raise LogError(
                            path,
                            f"channels of types {col.msgtype} and {name} share the topic",
                            channel.topic,
                        )
                seen_channels.setdefault(channel.topic, set()).add(channel.id)
                try:
                    decoded = decoders[channel.id](message.data)
                except Exception as exc:  # a decoder's own error types vary by encoding
                    raise LogError(
                        path, f"message cannot be decoded: {exc}", channel.topic, stream.tell()
                    ) from None
                collectors[channel.topic].add(path, message.log_time, decoded)
        except LogError:
            raise
        except Exception as exc:  # mcap, zstd and lz4 each raise their own error types
            got = sum(len(c.log) for c in collectors.values())
            what = f"corrupt or truncated MCAP ({type(exc).__name__}: {exc})"
            if got == 0:
                raise LogError(path, what, offset=stream.tell()) from None
            warnings.append(
                f"{path}: {what} near byte {stream.tell()} after {got} messages; "
                "kept the messages before it"
            )
            partial = True
    available = {}
    for ch in channels.values():
        sch = schemas.get(ch.schema_id)
        available[ch.topic] = sch.name if sch is not None else ch.message_encoding
    for topic, col in collectors.items():
        col.connections = len(seen_channels.get(topic, ()))
    topics = {t: c.result() for t, c in collectors.items()}
    return LogContents(path, "mcap", topics, available, metadata, warnings, partial)


def _read_rosbag(path: Path, requests: Mapping[str, Sequence[str]], kind: str) -> LogContents:
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except (AnyReaderError, OSError, ValueError, KeyError) as exc:
        hint = " (a ROS 1 bag cut short loses its index: `rosbag reindex` may recover it)"
        reason = f"cannot open {kind}: {exc}" + (hint if kind == "ROS 1 bag" else "")
        raise LogError(path, reason) from None
    try:
        available = {c.topic: c.msgtype for c in reader.connections}
        wanted = [c for c in reader.connections if c.topic in requests]
        collectors: dict[str, _Collector] = {}
        for conn in wanted:
            col = collectors.get(conn.topic)
            if col is None:
                collectors[conn.topic] = _Collector(conn.topic, conn.msgtype, requests[conn.topic])
            elif col.msgtype != conn.msgtype:
                raise LogError(
                    path, f"connections of types {col.msgtype} and {conn.msgtype}", conn.topic
                )
            collectors[conn.topic].connections += 1
        try:
            # rosbags reads every connection when given none: ask only when some match.
            for conn, t, raw in reader.messages(connections=wanted) if wanted else ():
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                except Exception as exc:  # rosbags raises several types for bad bytes
                    reason = f"message at t={t} ns cannot be decoded: {exc}"
                    raise LogError(path, reason, conn.topic) from None
                collectors[conn.topic].add(path, t, msg)
        except LogError:
            raise
        except Exception as exc:  # rosbags' reader errors for a damaged file
            raise LogError(path, f"damaged {kind}: {type(exc).__name__}: {exc}") from None
    finally:
        reader.close()
    topics = {t: c.result() for t, c in collectors.items()}
    return LogContents(path, kind, topics, available)


def container_of(path: Path) -> str:
    """What kind of log ``path`` is, from its content (not its name)."""
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return "ROS 2 bag"
        raise LogError(path, "a folder that is not a ROS 2 bag (it has no metadata.yaml)")
    if not path.exists():
        raise LogError(path, "no such file")
    with path.open("rb") as f:
        head = f.read(16)
    if not head:
        raise LogError(path, "the file is empty")
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(BAG1_MAGIC):
        return "ROS 1 bag"
    if head.startswith(ULOG_MAGIC):
        raise LogError(path, "a PX4 ULog file: not supported yet (convert it to MCAP)")
    if head.startswith(b"SQLite format 3"):
        raise LogError(path, "a bare .db3 file: pass the ROS 2 bag folder with its metadata.yaml")
    raise LogError(path, f"not a log container this tool reads (starts with {head[:8]!r})")


def read_log(path: Path | str, requests: Mapping[str, Sequence[str]]) -> LogContents:
    """Read the requested ``{topic: [field paths]}`` of the log at ``path``."""
    path = Path(path)
    kind = container_of(path)
    if kind == "mcap":
        return _read_mcap(path, requests)
    return _read_rosbag(path, requests, kind)
