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

import numpy as np
from numba import njit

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


@njit(inline="always", cache=True)
def _u32(buf: np.ndarray, i: int) -> int:
    return (np.int64(buf[i]) | np.int64(buf[i + 1]) << 8 | np.int64(buf[i + 2]) << 16
            | np.int64(buf[i + 3]) << 24)  # fmt: skip


@njit(inline="always", cache=True)
def _named(buf: np.ndarray, i: int, eq: int, name: tuple[int, ...]) -> bool:
    """Whether the field name ``buf[i:eq]`` is ``name`` (given as its byte values)."""
    if eq - i != len(name):
        return False
    for k in range(len(name)):  # noqa: SIM110 (Numba compiles no all() over a generator)
        if buf[i + k] != name[k]:
            return False
    return True


@njit(cache=True)
def scan_chunk(buf: np.ndarray) -> tuple[np.ndarray, int]:
    """The records of a decompressed chunk ``buf`` (uint8): rows (records, 5) of op,
    conn, log time [ns], data offset, data length (conn and time -1 where absent), and
    the byte offset of the first damaged record, or -1. Every read is bounds-checked."""
    end = buf.shape[0]
    out = np.empty((min(1024, end // 16 + 1), 5), np.int64)  # a record takes >= 16 bytes
    n, pos = 0, 0
    OP, CONN, TIME = (111, 112), (99, 111, 110, 110), (116, 105, 109, 101)
    while pos < end:
        if pos + 4 > end:
            return out[:n], pos
        hend = pos + 4 + _u32(buf, pos)
        if hend + 4 > end:
            return out[:n], pos
        op, conn, time, i = -1, -1, -1, pos + 4
        while i < hend:
            if i + 4 > hend:
                return out[:n], pos
            stop = i + 4 + _u32(buf, i)
            if stop > hend:
                return out[:n], pos
            eq = i + 4
            while eq < stop and buf[eq] != 61:  # '='
                eq += 1
            if eq == stop:
                return out[:n], pos
            size = stop - eq - 1
            if _named(buf, i + 4, eq, OP) and size >= 1:
                op = np.int64(buf[eq + 1])
            elif _named(buf, i + 4, eq, CONN) and size == 4:
                conn = _u32(buf, eq + 1)
            elif _named(buf, i + 4, eq, TIME) and size == 8:
                time = _u32(buf, eq + 1) * 1_000_000_000 + _u32(buf, eq + 5)
            i = stop
        data = hend + 4
        length = _u32(buf, hend)
        if op < 0 or data + length > end or (op == OP_MSG_DATA and (conn < 0 or time < 0)):
            return out[:n], pos
        if n == out.shape[0]:  # grown by doubling: memory follows the records found
            grown = np.empty((2 * n, 5), np.int64)
            for r in range(n):  # not grown[:n] = out: no shape-error path to compile
                for c in range(5):
                    grown[r, c] = out[r, c]
            out = grown
        out[n, 0], out[n, 1], out[n, 2], out[n, 3], out[n, 4] = op, conn, time, data, length
        n += 1
        pos = data + length
    return out[:n], -1


def _chunk_messages(data: bytes, wanted: dict[int, str]) -> Iterator[tuple[str, int, bytes]]:
    rows, bad = scan_chunk(np.frombuffer(data, np.uint8))
    if bad >= 0:
        raise BagLayoutError(f"a damaged record at byte {bad} of a chunk")
    keep = (rows[:, 0] == OP_MSG_DATA) & np.isin(rows[:, 1], list(wanted))
    for _, conn, time, start, length in rows[keep].tolist():
        yield wanted[conn], time, data[start : start + length]
