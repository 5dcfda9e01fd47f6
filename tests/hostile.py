"""Hostile logs built byte by byte: decompression bombs in MCAP and ROS 1 bag form.

The payload is compressed as a stream of zero blocks, so a bomb of a gigabyte costs the
test a few megabytes to make.
"""

from __future__ import annotations

import struct
from pathlib import Path

import lz4.frame
import zstandard

MCAP_MAGIC = b"\x89MCAP0\r\n"
BLOCK = 1 << 20


def _s(text: str) -> bytes:
    raw = text.encode()
    return struct.pack("<I", len(raw)) + raw


def _record(opcode: int, content: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(content)) + content


def _zeros_compressed(prefix: bytes, size: int, kind: str) -> bytes:
    """``prefix`` then ``size`` zero bytes, compressed as one zstd or lz4 frame."""
    zero = bytes(BLOCK)
    if kind == "zstd":
        c = zstandard.ZstdCompressor(level=3).compressobj()
        parts = [c.compress(prefix)]
        parts += [c.compress(zero) for _ in range(size // BLOCK)]
        parts += [c.compress(bytes(size % BLOCK)), c.flush()]
        return b"".join(parts)
    c = lz4.frame.LZ4FrameCompressor()
    parts = [c.begin(), c.compress(prefix)]
    parts += [c.compress(zero) for _ in range(size // BLOCK)]
    parts += [c.compress(bytes(size % BLOCK)), c.flush()]
    return b"".join(parts)


def mcap_bomb(path: Path, size: int, lie: bool = False, cut: bool = False) -> Path:
    """An MCAP of one message of ``size`` zero bytes on ``/quad/pose`` in a zstd chunk.
    ``lie``: the chunk and its index claim 1000 bytes; ``cut``: no summary (a truncated
    recording)."""
    schema = _record(0x03, struct.pack("<H", 1) + _s("geometry_msgs/msg/PoseStamped")
                     + _s("ros2msg") + _s("float64 x"))  # fmt: skip
    channel = _record(0x04, struct.pack("<HH", 1, 1) + _s("/quad/pose") + _s("cdr")
                      + struct.pack("<I", 0))  # fmt: skip
    message_head = struct.pack("<BQ", 0x05, 22 + size) + struct.pack("<HIQQ", 1, 0, 1, 1)
    records = _zeros_compressed(message_head, size, "zstd")
    claimed = 1000 if lie else 9 + 22 + size
    chunk = _record(0x06, struct.pack("<QQQI", 1, 1, claimed, 0) + _s("zstd")
                    + struct.pack("<Q", len(records)) + records)  # fmt: skip
    header = _record(0x01, _s("") + _s("hostile"))
    data = MCAP_MAGIC + header + schema + channel
    chunk_start = len(data)
    data += chunk
    if cut:
        path.write_bytes(data)
        return path
    data += _record(0x0F, struct.pack("<I", 0))
    summary_start = len(data)
    offsets = struct.pack("<I", 10) + struct.pack("<HQ", 1, chunk_start + len(chunk))
    index = _record(0x08, struct.pack("<QQQQ", 1, 1, chunk_start, len(chunk)) + offsets
                    + struct.pack("<Q", 0) + _s("zstd")
                    + struct.pack("<QQ", len(records), claimed))  # fmt: skip
    data += schema + channel + index
    data += _record(0x02, struct.pack("<QQI", summary_start, 0, 0)) + MCAP_MAGIC
    path.write_bytes(data)
    return path


def _fields(**fields: bytes) -> bytes:
    out = b""
    for name, value in fields.items():
        item = name.encode() + b"=" + value
        out += struct.pack("<I", len(item)) + item
    return out


def _bag_record(header: bytes, data: bytes) -> bytes:
    return struct.pack("<I", len(header)) + header + struct.pack("<I", len(data)) + data


def bag1_bomb(path: Path, size: int, lie: bool = False) -> Path:
    """A ROS 1 bag of one ``std_msgs/String`` of ``size`` zero bytes on ``/bomb`` in an
    lz4 chunk; ``lie``: the chunk claims 1000 bytes."""
    conn_data = _fields(topic=b"/bomb", type=b"std_msgs/String",
                        md5sum=b"992ce8a1687cec8c8bd883ec73ca41d1",
                        message_definition=b"string data")  # fmt: skip
    conn = _bag_record(_fields(op=b"\x07", conn=struct.pack("<I", 0), topic=b"/bomb"), conn_data)
    msg_header = _fields(op=b"\x02", conn=struct.pack("<I", 0), time=struct.pack("<II", 1, 0))
    prefix = conn + struct.pack("<I", len(msg_header)) + msg_header
    prefix += struct.pack("<I", 4 + size) + struct.pack("<I", size)
    inner_size = len(prefix) + size
    packed = _zeros_compressed(prefix, size, "lz4")
    claimed = 1000 if lie else inner_size
    chunk = _bag_record(_fields(op=b"\x05", compression=b"lz4", size=struct.pack("<I", claimed)),
                        packed)  # fmt: skip
    magic = b"#ROSBAG V2.0\n"
    head_len = len(_bag_record(_fields(op=b"\x03", index_pos=bytes(8), conn_count=bytes(4),
                                       chunk_count=bytes(4)), bytes(4096)))  # fmt: skip
    chunk_pos = len(magic) + head_len
    index_pos = chunk_pos + len(chunk)
    bag_header = _bag_record(
        _fields(op=b"\x03", index_pos=struct.pack("<Q", index_pos),
                conn_count=struct.pack("<I", 1), chunk_count=struct.pack("<I", 1)),
        bytes(4096),
    )  # fmt: skip
    info = _bag_record(
        _fields(op=b"\x06", ver=struct.pack("<I", 1), chunk_pos=struct.pack("<Q", chunk_pos),
                start_time=struct.pack("<II", 1, 0), end_time=struct.pack("<II", 1, 0),
                count=struct.pack("<I", 1)),
        struct.pack("<II", 0, 1),
    )  # fmt: skip
    path.write_bytes(magic + bag_header + chunk + conn + info)
    return path


ULOG_MAGIC = b"ULog\x01\x12\x35\x01" + struct.pack("<Q", 0)


def _ulog_message(kind: str, body: bytes) -> bytes:
    return struct.pack("<HB", len(body), ord(kind)) + body


def ulog(path: Path, formats: list[str], added: list[str], data: int = 0) -> Path:
    """A ULog of the ``formats`` ("name:type field;...") and a subscription ('A') per name
    of ``added``, then ``data`` data messages of 8 zero bytes for the first one."""
    parts = [ULOG_MAGIC]
    parts += [_ulog_message("F", f.encode()) for f in formats]
    parts += [_ulog_message("A", struct.pack("<BH", 0, i) + name.encode())
              for i, name in enumerate(added)]  # fmt: skip
    parts += [_ulog_message("D", struct.pack("<H", 0) + struct.pack("<Q", k)) for k in range(data)]
    path.write_bytes(b"".join(parts))
    return path


def ulog_nested(path: Path, outer: int, inner: int) -> Path:
    """The format bomb: ``outer`` structs of ``inner`` floats, about 170 bytes."""
    return ulog(path, [f"inner:float[{inner}] x;",
                       f"outer:uint64_t timestamp;inner[{outer}] a;"], ["outer"], 1)  # fmt: skip


def ulog_cyclic(path: Path) -> Path:
    """A format that holds itself, through another."""
    return ulog(path, ["a:uint64_t timestamp;b x;", "b:uint64_t timestamp;a y;"], ["a"], 1)


def ulog_broken_definitions(path: Path) -> Path:
    """About 40 kB of valid formats, then a message of an unknown type that claims 20000
    bytes with 100 left: pyulog steps back over it into the formats and loops for ever."""
    ulog(path, [f"pad{i}:uint64_t timestamp;float x{i};" for i in range(1000)], [])
    path.write_bytes(path.read_bytes() + struct.pack("<HB", 20000, ord("z")) + b"x" * 100)
    return path
