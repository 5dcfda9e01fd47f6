"""Raw message records of a ROS 1 bag (format 2.0), chunk by chunk, for chosen topics.

rosbags opens and validates the bag and knows its types; it also reads records one by
one through a general header parser, which costs more than the rest of ingestion. This
reader walks the same documented structure (bag header -> index section -> chunk infos
-> chunks of connection and message-data records) in one tight loop per chunk. Any
surprise raises :class:`BagLayoutError`; the caller then reads the bag through rosbags,
if it has no compressed chunk (:func:`compressed_chunks`): this reader decompresses
within :class:`~reachaudit.pipeline.limits.ReadLimits`, rosbags would not.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from ..core.errors import LimitError
from .limits import Budget

OP_MSG_DATA, OP_BAG_HEADER, OP_CHUNK, OP_CHUNK_INFO, OP_CONNECTION = 0x02, 0x03, 0x05, 0x06, 0x07
MAGIC = b"#ROSBAG V2.0\n"


class BagLayoutError(Exception):
    """The bag is not laid out as this reader expects."""


def _fields(header: bytes | memoryview) -> dict[bytes, bytes]:
    out: dict[bytes, bytes] = {}
    i, n = 0, len(header)
    while i < n:
        (size,) = struct.unpack_from("<I", header, i)
        name, _, value = bytes(header[i + 4 : i + 4 + size]).partition(b"=")
        out[name] = value
        i += 4 + size
    return out


def _record(f: BinaryIO) -> tuple[dict[bytes, bytes], bytes]:
    (hlen,) = struct.unpack("<I", f.read(4))
    header = _fields(f.read(hlen))
    (dlen,) = struct.unpack("<I", f.read(4))
    return header, f.read(dlen)


def _op(header: dict[bytes, bytes]) -> int:
    return header[b"op"][0]


@dataclass(frozen=True)
class Connection:
    """A connection record: its topic, type (ROS 2 style name) and message definition."""

    topic: str
    msgtype: str
    msgdef: str


@dataclass(frozen=True)
class BagIndex:
    """Connections by id and chunk positions, from the bag's index section."""

    connections: dict[int, Connection]
    chunks: tuple[int, ...]


def read_index(path: Path) -> BagIndex:
    """The connections and chunk positions of a ROS 1 bag v2.0."""
    try:
        with path.open("rb") as f:
            if f.read(len(MAGIC)) != MAGIC:
                raise BagLayoutError("not a ROS 1 bag v2.0")
            header, _ = _record(f)
            if _op(header) != OP_BAG_HEADER:
                raise BagLayoutError("no bag header record")
            (index_pos,) = struct.unpack("<Q", header[b"index_pos"])
            (conn_count,) = struct.unpack("<I", header[b"conn_count"])
            (chunk_count,) = struct.unpack("<I", header[b"chunk_count"])
            if index_pos == 0:
                raise BagLayoutError("the bag is not indexed")
            f.seek(index_pos)
            connections: dict[int, Connection] = {}
            chunks: list[int] = []
            for _ in range(conn_count + chunk_count):
                header, data = _record(f)
                if _op(header) == OP_CONNECTION:
                    (cid,) = struct.unpack("<I", header[b"conn"])
                    info = _fields(data)
                    msgtype = info[b"type"].decode()
                    connections[cid] = Connection(
                        header[b"topic"].decode(),
                        msgtype if "/msg/" in msgtype else msgtype.replace("/", "/msg/", 1),
                        info[b"message_definition"].decode(),
                    )
                elif _op(header) == OP_CHUNK_INFO:
                    chunks.append(struct.unpack("<Q", header[b"chunk_pos"])[0])
            return BagIndex(connections, tuple(sorted(chunks)))
    except (struct.error, KeyError, IndexError, OSError, ValueError) as exc:
        raise BagLayoutError(f"{type(exc).__name__}: {exc}") from None


def messages(
    path: Path, topics: set[str], index: BagIndex | None = None, budget: Budget | None = None
) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log time [ns], serialized message) for the chosen topics, in file order;
    chunks are decompressed within ``budget`` (a :class:`LimitError` past it)."""
    index = index or read_index(path)
    budget = budget or Budget(path)
    wanted = {cid: c.topic for cid, c in index.connections.items() if c.topic in topics}
    try:
        with path.open("rb") as f:
            for pos in index.chunks:
                f.seek(pos)
                header, data = _record(f)
                if _op(header) != OP_CHUNK:
                    raise BagLayoutError(f"no chunk record at byte {pos}")
                kind = header[b"compression"].decode()
                if kind not in ("none", "lz4", "bz2"):
                    raise BagLayoutError(f"chunk compression {kind!r}")
                (size,) = struct.unpack("<I", header[b"size"])
                raw = budget.decompress(f"the chunk at byte {pos}", kind, data, size)
                yield from _chunk_messages(raw, wanted)
    except LimitError:
        raise
    except (struct.error, KeyError, IndexError, OSError, ValueError, RuntimeError) as exc:
        raise BagLayoutError(f"{type(exc).__name__}: {exc}") from None


def compressed_chunks(path: Path) -> bool:
    """Whether any top-level chunk record of the bag is compressed, or may be (read front
    to back, headers only; past an unreadable record anything may be)."""
    try:
        with path.open("rb") as f:
            f.seek(len(MAGIC))
            while True:
                head = f.read(4)
                if len(head) < 4:
                    return False
                header = _fields(f.read(struct.unpack("<I", head)[0]))
                (dlen,) = struct.unpack("<I", f.read(4))
                chunk = header.get(b"op", b"\0")[:1] == bytes([OP_CHUNK])
                if chunk and header.get(b"compression", b"none") != b"none":
                    return True
                f.seek(dlen, 1)
    except (struct.error, OSError, ValueError):
        return True  # what lies past the damage cannot be vouched for


def _chunk_messages(data: bytes, wanted: dict[int, str]) -> Iterator[tuple[str, int, bytes]]:
    unpack = struct.unpack_from
    view = memoryview(data)
    pos, end = 0, len(data)
    while pos < end:
        (hlen,) = unpack("<I", data, pos)
        header = _fields(view[pos + 4 : pos + 4 + hlen])
        pos += 4 + hlen
        (dlen,) = unpack("<I", data, pos)
        pos += 4
        if _op(header) == OP_MSG_DATA:
            (conn,) = struct.unpack("<I", header[b"conn"])
            topic = wanted.get(conn)
            if topic is not None:
                secs, nsecs = struct.unpack("<II", header[b"time"])
                yield topic, secs * 1_000_000_000 + nsecs, data[pos : pos + dlen]
        pos += dlen
