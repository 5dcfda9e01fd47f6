"""Read the topics a profile needs from any log container of LOGS.md.

MCAP files (ROS 2 CDR, ROS 1 and JSON messages) are read with the ``mcap`` reader and
decoded by rosbags from the schemas the file carries; ROS 1 bags and ROS 2 bag folders
(sqlite3 or mcap storage) with rosbags' ``AnyReader``, which also decodes custom types
from the definitions stored in the file; PX4 ULog files through pyulog
(:mod:`reachaudit.pipeline.ulog`). Only requested topics are decoded, and of each
message only the requested fields are kept. Several connections on one topic are merged.
"""

from __future__ import annotations

import io
import json
import os
import stat
import struct
import zlib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.base import TypesysError
from ruamel.yaml import YAML
from ruamel.yaml.error import YAMLError

from ..core.errors import InputError, LimitError
from ..core.outputs import walk_tree
from . import bag1
from .fastdecode import extract_group
from .limits import Budget, ReadLimits

_NAME, _ARRAY, _SEQUENCE = 2, 3, 4  # rosbags Nodetype of a field: another type, T[n], T[]

MCAP_MAGIC = b"\x89MCAP0\r\n"
BAG1_MAGIC = b"#ROSBAG V2.0\n"
ULOG_MAGIC = b"ULog\x01\x12\x35"


class LogError(InputError):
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


@dataclass(frozen=True)
class _Codec:
    """How to decode one topic's raw messages: a decoder, and for the bulk path the
    typestore holding the type and the wire format."""

    decode: Any
    store: Any = None
    ros1: bool = False


class _Collector:
    """Accumulates one topic's raw messages; decodes the requested fields at the end,
    in bulk where the layout can be proved (:mod:`reachaudit.pipeline.fastdecode`)."""

    def __init__(self, topic: str, msgtype: str, paths: Sequence[str], codec: _Codec) -> None:
        self.topic, self.msgtype, self.paths, self.codec = topic, msgtype, list(paths), codec
        self.log: list[int] = []
        self.raws: list[bytes] = []
        self.connections = 0

    def add(self, log_ns: int, raw: bytes) -> None:
        self.log.append(log_ns)
        self.raws.append(bytes(raw))

    def _decode_one(self, path: Path, raw: bytes, index: int) -> tuple[list[Any], int | None]:
        try:
            message = self.codec.decode(raw)
        except Exception as exc:  # each encoding's decoder raises its own error types
            reason = f"message {index} cannot be decoded: {type(exc).__name__}: {exc}"
            raise LogError(path, reason, self.topic) from None
        values = []
        for p in self.paths:
            try:
                values.append(extract(message, p))
            except (AttributeError, KeyError, TypeError, IndexError):
                reason = f"messages of type {self.msgtype} have no field {p!r}"
                raise LogError(path, reason, self.topic) from None
        return values, _stamp(message)

    def result(self, path: Path) -> TopicData:
        n = len(self.raws)
        values: dict[str, list[Any]] = {p: [None] * n for p in self.paths}
        stamps: list[int | None] = [None] * n
        groups: dict[int, list[int]] = {}
        for i, raw in enumerate(self.raws):
            groups.setdefault(len(raw), []).append(i)
        for idx in groups.values():
            got = None
            if self.codec.store is not None:
                try:
                    got = extract_group(
                        self.codec.store, self.msgtype, [self.raws[i] for i in idx],
                        self.paths, self.codec.ros1, self.codec.decode, extract,
                    )  # fmt: skip
                except Exception:  # a message the bulk path cannot take: one by one
                    got = None
            if got is None:
                for i in idx:
                    row, stamps[i] = self._decode_one(path, self.raws[i], i)
                    for p, v in zip(self.paths, row, strict=True):
                        values[p][i] = v
                continue
            if len(idx) == n:  # one group, in order (the usual case): its lists as they are
                values = {p: got[p] for p in self.paths}
                if "header.stamp.sec" in got:
                    sec = np.asarray(got["header.stamp.sec"], np.int64)
                    nsec = np.asarray(got["header.stamp.nanosec"], np.int64)
                    stamps = (sec * 1_000_000_000 + nsec).tolist()
                continue
            for p in self.paths:
                for i, v in zip(idx, got[p], strict=True):
                    values[p][i] = v
            if "header.stamp.sec" in got:
                for k, i in enumerate(idx):
                    stamps[i] = int(got["header.stamp.sec"][k]) * 1_000_000_000 + int(
                        got["header.stamp.nanosec"][k]
                    )
        has_header = n > 0 and all(s is not None for s in stamps)
        try:
            log_ns = np.asarray(self.log, dtype=np.int64)
            stamp_ns = np.asarray(stamps, dtype=np.int64) if has_header else None
        except (OverflowError, ValueError, TypeError):
            raise LogError(path, "time stamps beyond the year 2262", self.topic) from None
        return TopicData(self.topic, self.msgtype, log_ns, stamp_ns, values, self.connections)


def check_type(store: Any, name: str, path: Path, topic: str, limits: ReadLimits) -> None:
    """Refuse, before rosbags generates a deserialiser for it, a message type that holds
    itself (directly, through another type or a sequence: the generator would recurse
    without end), nests deeper than ``limits.schema_depth``, or whose fixed-size arrays
    flatten to more than ``limits.schema_fields`` fields."""
    flat: dict[str, int] = {}

    def size(kind: int, detail: Any, trail: tuple[str, ...]) -> int:
        if kind == _NAME:
            return count(detail, trail)
        if kind == _ARRAY:
            return max(int(detail[1]), 1) * size(*detail[0], trail)
        if kind == _SEQUENCE:
            return size(*detail[0], trail)
        return 1

    def count(t: str, trail: tuple[str, ...]) -> int:
        if t in flat:
            return flat[t]
        if t in trail:
            loop = " -> ".join((*trail[trail.index(t) :], t))
            raise LogError(path, f"message type {name} holds itself ({loop}): a damaged or "
                           "hostile schema", topic)  # fmt: skip
        if len(trail) >= limits.schema_depth:
            raise LimitError(f"{path}: {topic}: message type {name} nests more than "
                             f"{limits.schema_depth} levels deep (a damaged or hostile "
                             "schema)")  # fmt: skip
        total = 0
        for _, (kind, detail) in store.fielddefs.get(t, ((), ()))[1]:
            total += size(int(kind), detail, (*trail, t))
            if total > limits.schema_fields:
                break
        flat[t] = total
        return total

    if count(name, ()) > limits.schema_fields:
        raise LimitError(
            f"{path}: {topic}: message type {name} flattens to more than "
            f"{limits.schema_fields} fields, the limit per type (a damaged or hostile schema; "
            "for a real one raise the profile's [limits] schema_fields)"
        )


def _mcap_codec(path: Path, schema: Any, channel: Any, limits: ReadLimits) -> _Codec:
    """How to decode one MCAP channel's messages."""
    enc = channel.message_encoding
    if enc == "json":
        return _Codec(json.loads)
    if schema is None or not schema.data:
        raise LogError(path, f"message encoding {enc!r} without a schema", channel.topic)
    text = schema.data.decode()
    name = _msgtype_name(schema.name)
    try:
        if schema.encoding in ("ros2msg", "ros2idl") and enc == "cdr":
            store = schema_store(schema.encoding, text, name)
            check_type(store, name, path, channel.topic, limits)
            return _Codec(lambda data: store.deserialize_cdr(data, name), store)
        if schema.encoding == "ros1msg" and enc == "ros1":
            store = schema_store("ros1msg", text, name)
            check_type(store, name, path, channel.topic, limits)
            return _Codec(lambda data: store.deserialize_ros1(data, name), store, ros1=True)
    except TypesysError as exc:
        raise LogError(
            path, f"cannot parse the schema {schema.name!r}: {exc}", channel.topic
        ) from None
    raise LogError(
        path,
        f"unsupported encoding: schema {schema.encoding!r}, messages {enc!r}",
        channel.topic,
    )


@lru_cache(maxsize=64)
def schema_store(encoding: str, text: str, name: str) -> Any:
    """A rosbags typestore holding one schema's types (``ros2msg``, ``ros2idl`` or
    ``ros1msg`` text; ``name`` its message type), shared by every log and channel with
    that schema in this process: rosbags generates a type's deserialiser on first use
    and keeps it in the store, so a campaign builds it once instead of once per file.
    Raises rosbags' ``TypesysError`` on a schema it cannot parse."""
    store = get_typestore(Stores.EMPTY)
    types = get_types_from_idl(text) if encoding == "ros2idl" else get_types_from_msg(text, name)
    store.register(types)
    return store


def _msgtype_name(name: str) -> str:
    """``geometry_msgs/PoseStamped`` -> ``geometry_msgs/msg/PoseStamped``."""
    return name if "/msg/" in name or "/" not in name else name.replace("/", "/msg/", 1)


_MESSAGE_OPCODE = 0x05
_MESSAGE_HEADER = 22  # channel id u16, sequence u32, log time u64, publish time u64


def _chunk_messages(
    stream: Any, summary: Any, wanted: set[int], budget: Budget
) -> Iterator[tuple[Any, Any, tuple[int, bytes]]]:
    """Messages of the wanted channels, chunk by chunk in file order.

    Each chunk is checked against its index's claimed sizes before it is read, and
    decompressed within ``budget``; walking the records inside is done here in one tight
    loop, without building a record object per message.
    """
    for index in summary.chunk_indexes:
        if not wanted & set(index.message_index_offsets):
            continue
        what = f"the chunk at byte {index.chunk_start_offset}"
        budget.check_claim(what, max(index.uncompressed_size, index.compressed_size))
        stream.seek(index.chunk_start_offset + 9)  # past the opcode and record length
        chunk = Chunk.read(ReadDataStream(stream))
        data = _chunk_data(chunk, what, budget)
        for cid, log_time, payload in _messages_in(data):
            if cid in wanted:
                channel = summary.channels[cid]
                yield summary.schemas.get(channel.schema_id), channel, (log_time, payload)


def _chunk_data(chunk: Chunk, what: str, budget: Budget) -> bytes:
    """A chunk's records, decompressed within ``budget`` and checked by CRC."""
    data = budget.decompress(what, chunk.compression, chunk.data, chunk.uncompressed_size)
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise CRCValidationError(chunk.uncompressed_crc, zlib.crc32(data), chunk)
    return data


def _records(data: bytes) -> Iterator[tuple[int, int, int]]:
    """(opcode, start, end) of each record in a run of MCAP records."""
    unpack = struct.unpack_from
    pos, length = 0, len(data)
    while pos + 9 <= length:
        opcode, size = unpack("<BQ", data, pos)
        start = pos + 9
        if size > length - start:
            raise ValueError(f"a record of {size} bytes runs past the end of its chunk")
        yield opcode, start, start + size
        pos = start + size


def _messages_in(data: bytes) -> Iterator[tuple[int, int, bytes]]:
    """(channel id, log time, payload) of each message record of a chunk."""
    unpack = struct.unpack_from
    for opcode, start, end in _records(data):
        if opcode == _MESSAGE_OPCODE and end - start >= _MESSAGE_HEADER:
            (cid,) = unpack("<H", data, start)
            (log_time,) = unpack("<Q", data, start + 6)
            yield cid, log_time, data[start + _MESSAGE_HEADER : end]


_SCHEMA, _CHANNEL, _CHUNK, _METADATA = 0x03, 0x04, 0x06, 0x0C


def _walk_mcap(
    stream: Any, topics: set[str], budget: Budget, metadata: dict[str, str]
) -> Iterator[tuple[Any, Any, tuple[int, bytes]]]:
    """Messages of the wanted topics from the front of a file without a usable summary
    (a truncated recording), records and chunks in file order, each record and chunk
    within ``budget``; metadata records are added to ``metadata`` as they come."""
    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}

    def records(data: bytes) -> Iterator[tuple[Any, Any, tuple[int, bytes]]]:
        for opcode, start, end in _records(data):
            body = ReadDataStream(io.BytesIO(data[start:end]))
            if opcode == _SCHEMA:
                schema = Schema.read(body)
                schemas[schema.id] = schema
            elif opcode == _CHANNEL:
                channel = Channel.read(body)
                channels[channel.id] = channel
            elif opcode == _MESSAGE_OPCODE:
                message = Message.read(body, end - start)
                channel = channels.get(message.channel_id)
                if channel is not None and channel.topic in topics:
                    schema = schemas.get(channel.schema_id)
                    yield schema, channel, (message.log_time, message.data)
            elif opcode == _METADATA:
                metadata.update(Metadata.read(body).metadata)

    stream.seek(len(MCAP_MAGIC))
    while True:
        head = stream.read(9)
        if len(head) < 9:
            return
        opcode, size = struct.unpack("<BQ", head)
        budget.check_claim(f"the record at byte {stream.tell() - 9}", size)
        content = stream.read(size)
        if len(content) < size:
            raise EOFError(f"the file ends inside a record of {size} bytes")
        if opcode == _CHUNK:
            what = f"the chunk at byte {stream.tell() - size - 9}"
            yield from records(_chunk_data(Chunk.read(ReadDataStream(io.BytesIO(content))),
                                           what, budget))  # fmt: skip
        else:
            yield from records(_one(opcode, content))


def _one(opcode: int, content: bytes) -> bytes:
    """One top-level record framed as a run of records."""
    return struct.pack("<BQ", opcode, len(content)) + content


def _read_mcap(
    path: Path, requests: Mapping[str, Sequence[str]], limits: ReadLimits
) -> LogContents:
    warnings: list[str] = []
    budget = Budget(path, limits)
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
            if summary.chunk_indexes:
                wanted = {cid for cid, ch in channels.items() if ch.topic in requests}
                records = _chunk_messages(stream, summary, wanted, budget)
            else:
                records = reader.iter_messages(topics=list(requests), log_time_order=False)
        except Exception as exc:  # the mcap library's errors, struct's, zstd's, lz4's
            # No usable summary (a truncated file): read front to back what is intact.
            stream.seek(0)
            warnings.append(
                f"{path}: no intact summary section ({type(exc).__name__}: {exc}); "
                "reading the file from the start"
            )
            channels, schemas, metadata = {}, {}, {}
            records = _walk_mcap(stream, set(requests), budget, metadata)
        collectors: dict[str, _Collector] = {}
        codecs: dict[int, _Codec] = {}
        partial = False
        seen_channels: dict[str, set[int]] = {}
        try:
            for schema, channel, message in records:
                channels.setdefault(channel.id, channel)
                if schema is not None:
                    schemas.setdefault(schema.id, schema)
                if channel.id not in codecs:
                    codecs[channel.id] = _mcap_codec(path, schema, channel, limits)
                    name = _msgtype_name(schema.name) if schema is not None else "json"
                    col = collectors.get(channel.topic)
                    if col is None:
                        col = collectors[channel.topic] = _Collector(
                            channel.topic, name, requests[channel.topic], codecs[channel.id]
                        )
                    elif col.msgtype != name:
                        raise LogError(
                            path,
                            f"channels of types {col.msgtype} and {name} share the topic",
                            channel.topic,
                        )
                seen_channels.setdefault(channel.topic, set()).add(channel.id)
                log_time, data = (
                    message if isinstance(message, tuple) else (message.log_time, message.data)
                )
                collectors[channel.topic].add(log_time, data)
        except (LogError, LimitError):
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
    topics = {t: c.result(path) for t, c in collectors.items()}
    return LogContents(path, "mcap", topics, available, metadata, warnings, partial)


def _read_bag1_fast(
    path: Path, requests: Mapping[str, Sequence[str]], limits: ReadLimits
) -> LogContents:
    """A ROS 1 bag through :mod:`reachaudit.pipeline.bag1`; raises BagLayoutError."""
    index = bag1.read_index(path)
    available = {c.topic: c.msgtype for c in index.connections.values()}
    collectors: dict[str, _Collector] = {}
    for conn in index.connections.values():
        if conn.topic not in requests:
            continue
        col = collectors.get(conn.topic)
        if col is None:
            try:
                store = schema_store("ros1msg", conn.msgdef, conn.msgtype)
            except TypesysError as exc:
                raise bag1.BagLayoutError(str(exc)) from None
            check_type(store, conn.msgtype, path, conn.topic, limits)

            def decode(raw: bytes, store: Any = store, msgtype: str = conn.msgtype) -> Any:
                return store.deserialize_ros1(raw, msgtype)

            col = collectors[conn.topic] = _Collector(
                conn.topic, conn.msgtype, requests[conn.topic], _Codec(decode, store, ros1=True)
            )
        elif col.msgtype != conn.msgtype:
            raise LogError(
                path, f"connections of types {col.msgtype} and {conn.msgtype}", conn.topic
            )
        col.connections += 1
    for topic, t, raw in bag1.messages(path, set(collectors), index, Budget(path, limits)):
        collectors[topic].add(t, raw)
    topics = {t: c.result(path) for t, c in collectors.items()}
    return LogContents(path, "ROS 1 bag", topics, available)


def _read_rosbag(
    path: Path,
    requests: Mapping[str, Sequence[str]],
    kind: str,
    limits: ReadLimits,
    refuse: str = "",
) -> LogContents:
    """A bag through rosbags' ``AnyReader``; with ``refuse`` (why), only opened, for the
    precise error it gives, and otherwise refused."""
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:  # rosbags' errors, and its assertions on a damaged file
        hint = " (a ROS 1 bag cut short loses its index: `rosbag reindex` may recover it)"
        reason = f"cannot open {kind}: {exc}" + (hint if kind == "ROS 1 bag" else "")
        raise LogError(path, reason) from None
    if refuse:
        reader.close()
        raise LogError(path, f"a {kind} laid out in a way not read here ({refuse})")
    try:
        available = {c.topic: c.msgtype for c in reader.connections}
        wanted = [c for c in reader.connections if c.topic in requests]
        store = reader.typestore
        collectors: dict[str, _Collector] = {}
        for conn in wanted:
            col = collectors.get(conn.topic)
            if col is None:
                msgtype = conn.msgtype
                check_type(store, msgtype, path, conn.topic, limits)

                def decode(raw: bytes, msgtype: str = msgtype) -> Any:
                    return reader.deserialize(raw, msgtype)

                codec = _Codec(decode, store, ros1=not reader.is2)
                col = collectors[conn.topic] = _Collector(
                    conn.topic, conn.msgtype, requests[conn.topic], codec
                )
            elif col.msgtype != conn.msgtype:
                raise LogError(
                    path, f"connections of types {col.msgtype} and {conn.msgtype}", conn.topic
                )
            col.connections += 1
        try:
            # rosbags reads every connection when given none: ask only when some match.
            for conn, t, raw in reader.messages(connections=wanted) if wanted else ():
                collectors[conn.topic].add(t, raw)
        except Exception as exc:  # rosbags' reader errors for a damaged file
            raise LogError(path, f"damaged {kind}: {type(exc).__name__}: {exc}") from None
        topics = {t: c.result(path) for t, c in collectors.items()}
    finally:
        reader.close()
    return LogContents(path, kind, topics, available)


def check_log_path(path: Path) -> None:
    """Refuse anything but a regular file, or a folder of regular files and folders (a
    FIFO or a device would block a reader or never end). Inside a folder nothing is
    followed: a symbolic link there (to ``/proc``, to a user's file) is refused, by
    ``lstat``, before anything reads it. The path itself may be a link the user named."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise LogError(path, "no such file") from None
    except OSError as exc:
        raise LogError(path, f"cannot be read: {exc.strerror}") from None
    if stat.S_ISDIR(mode):
        for sub in walk_tree(path):
            kind = os.lstat(sub).st_mode
            if stat.S_ISLNK(kind):
                raise LogError(sub, "a symbolic link inside a bag folder: not followed (copy "
                               "the file it points to into the folder)")  # fmt: skip
            if not (stat.S_ISREG(kind) or stat.S_ISDIR(kind)):
                raise LogError(sub, "neither a regular file nor a folder: not read")
    elif not stat.S_ISREG(mode):
        raise LogError(path, "neither a regular file nor a bag folder (a FIFO or device?)")


def container_of(path: Path) -> str:
    """What kind of log ``path`` is, from its content (not its name)."""
    check_log_path(path)
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return "ROS 2 bag"
        raise LogError(path, "a folder that is not a ROS 2 bag (it has no metadata.yaml)")
    with path.open("rb") as f:
        head = f.read(16)
    if not head:
        raise LogError(path, "the file is empty")
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(BAG1_MAGIC):
        return "ROS 1 bag"
    if head.startswith(ULOG_MAGIC):
        return "PX4 ULog"
    if head.startswith(b"SQLite format 3"):
        raise LogError(path, "a bare .db3 file: pass the ROS 2 bag folder with its metadata.yaml")
    raise LogError(path, f"not a log container this tool reads (starts with {head[:8]!r})")


#: The largest ``metadata.yaml`` of a ROS 2 bag that is read [bytes].
MAX_BAG2_METADATA = 1 << 20


def _bag2_storage(path: Path) -> tuple[str, list[Path]]:
    """The storage plugin of a ROS 2 bag folder and its files, from ``metadata.yaml``;
    compressed bags are refused (their decompression could not be bounded)."""
    meta = path / "metadata.yaml"
    if meta.stat().st_size > MAX_BAG2_METADATA:
        raise LimitError(f"{meta}: larger than {MAX_BAG2_METADATA} bytes: not a bag's metadata")
    try:
        doc = YAML(typ="safe").load(meta.read_text())["rosbag2_bagfile_information"]
        storage = str(doc["storage_identifier"])
        files = [path / Path(str(p)).name for p in doc["relative_file_paths"]]
        mode = str(doc.get("compression_mode", "") or "").lower()
    except (YAMLError, OSError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise LogError(meta, f"not a ROS 2 bag's metadata ({type(exc).__name__}: {exc})") from None
    if mode not in ("", "none"):
        raise LogError(
            path,
            f"a compressed ROS 2 bag (compression_mode {mode}): not read, since its "
            "decompression cannot be bounded; `ros2 bag convert` it without compression",
        )
    return storage, files


def _merge(path: Path, kind: str, parts: list[LogContents]) -> LogContents:
    """The contents of a bag stored in several files, in file order."""
    topics: dict[str, TopicData] = {}
    for part in parts:
        for name, d in part.topics.items():
            if name not in topics:
                topics[name] = d
                continue
            old = topics[name]
            stamps = None
            if old.stamp_ns is not None and d.stamp_ns is not None:
                stamps = np.concatenate([old.stamp_ns, d.stamp_ns])
            fields = {k: old.fields[k] + d.fields[k] for k in old.fields}
            log_ns = np.concatenate([old.log_ns, d.log_ns])
            topics[name] = TopicData(name, old.msgtype, log_ns, stamps, fields,
                                     max(old.connections, d.connections))  # fmt: skip
    available = {k: v for p in parts for k, v in p.available.items()}
    metadata = {k: v for p in parts for k, v in p.metadata.items()}
    warnings = [w for p in parts for w in p.warnings]
    return LogContents(path, kind, topics, available, metadata, warnings,
                       any(p.partial for p in parts))  # fmt: skip


def read_log(
    path: Path | str,
    requests: Mapping[str, Sequence[str]],
    limits: ReadLimits | None = None,
) -> LogContents:
    """Read the requested ``{topic: [field paths]}`` of the log at ``path``, decompressing
    within ``limits`` (a :class:`LimitError` past them)."""
    path = Path(path)
    limits = limits or ReadLimits()
    kind = container_of(path)
    if kind == "mcap":
        return _read_mcap(path, requests, limits)
    if kind == "ROS 1 bag":
        try:
            return _read_bag1_fast(path, requests, limits)
        except bag1.BagLayoutError as exc:
            # rosbags reads it, or says precisely what is wrong with it; a compressed one
            # it only opens, since it would decompress without a limit
            unbounded = f"{exc}; its chunks are compressed" if bag1.compressed_chunks(path) else ""
            return _read_rosbag(path, requests, kind, limits, refuse=unbounded)
    if kind == "PX4 ULog":
        from .ulog import read_ulog  # it builds on this module's types

        return read_ulog(path, requests, limits)
    if kind == "ROS 2 bag":
        storage, files = _bag2_storage(path)
        if storage == "mcap":
            parts = []
            for f in files:
                check_log_path(f)
                parts.append(_read_mcap(f, requests, limits))
            return _merge(path, kind, parts)
    return _read_rosbag(path, requests, kind, limits)
