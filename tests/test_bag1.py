"""The ROS 1 chunk reader yields exactly what rosbags' reader yields."""

from __future__ import annotations

from pathlib import Path

import pytest
from rosbags.rosbag1 import Reader

from reachaudit.pipeline import bag1
from reachaudit.pipeline.logwriters import write_log
from reachaudit.pipeline.messages import Message

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared" / "data" / "real"
BAGS = sorted((REPO / "data" / "sample" / "cartpole").glob("*.bag")) + sorted(REAL.glob("*.bag"))


def _rosbags(path: Path) -> tuple[set[str], list[tuple[str, int, bytes]]]:
    with Reader(path) as reader:
        topics = {c.topic for c in reader.connections}
        return topics, sorted((c.topic, t, bytes(raw)) for c, t, raw in reader.messages())


@pytest.mark.parametrize("path", BAGS, ids=lambda p: p.name)
def test_same_records_as_rosbags(path: Path) -> None:
    topics, expected = _rosbags(path)
    assert sorted(bag1.messages(path, topics)) == expected


@pytest.mark.parametrize("compression", ["none", "lz4", "bz2"])
def test_every_chunk_compression(tmp_path, compression: str) -> None:
    msgs = [
        Message(
            "/a" if i % 3 else "/b", "std_msgs/msg/Float64", 10**18 + i * 10**6, None, {"data": i}
        )
        for i in range(3000)
    ]
    path = write_log(msgs, tmp_path / "x.bag", "bag", bag_compression=compression)
    _, expected = _rosbags(path)
    got = sorted(bag1.messages(path, {"/a"}))
    assert got == [m for m in expected if m[0] == "/a"] and len(got) == 2000


@pytest.mark.skipif(not REAL.is_dir(), reason=f"no real logs at {REAL}")
def test_connection_records_carry_types_and_definitions() -> None:
    index = bag1.read_index(REAL / "jsk_quadcopter_2014-10-10-bad1.bag")
    pose = next(c for c in index.connections.values() if c.topic == "/ground_truth/pose")
    assert pose.msgtype == "jsk_quadcopter/msg/SlamDebug" and "float32 posZ" in pose.msgdef


def test_a_damaged_bag_is_left_to_rosbags(tmp_path) -> None:
    path = tmp_path / "cut.bag"
    path.write_bytes(BAGS[0].read_bytes()[:5000])
    with pytest.raises(bag1.BagLayoutError):
        list(bag1.messages(path, {"/cartpole/cmd"}))


def _record(fields: dict[bytes, bytes], data: bytes) -> bytes:
    import struct

    header = b"".join(struct.pack("<I", len(k) + 1 + len(v)) + k + b"=" + v
                      for k, v in fields.items())  # fmt: skip
    return struct.pack("<I", len(header)) + header + struct.pack("<I", len(data)) + data


def test_the_chunk_scan_finds_every_record_and_the_first_damaged_one() -> None:
    """5000 message records (more than the scan's first buffer) in a varied field order,
    with a connection record among them; then the same chunk cut inside a record."""
    import struct

    import numpy as np

    parts, want = [], []
    for i in range(5000):
        fields = {b"op": b"\x02", b"conn": struct.pack("<I", i % 3),
                  b"time": struct.pack("<II", 1000 + i, 7 * i)}  # fmt: skip
        if i % 2:
            fields = dict(reversed(list(fields.items())))
        at = sum(map(len, parts))
        parts.append(_record(fields, bytes([i % 256]) * (i % 11)))
        want.append((2, i % 3, (1000 + i) * 1_000_000_000 + 7 * i, at + len(parts[-1]) - i % 11,
                     i % 11))  # fmt: skip
        if i == 2500:
            parts.append(_record({b"op": b"\x07", b"conn": struct.pack("<I", 9)}, b"topic"))
    chunk = b"".join(parts)
    rows, bad = bag1.scan_chunk(np.frombuffer(chunk, np.uint8))
    assert bad == -1
    got = [tuple(r) for r in rows.tolist() if r[0] == 2]
    assert got == want and sum(1 for r in rows.tolist() if r[0] == 7) == 1
    cut = len(chunk) - 3
    rows, bad = bag1.scan_chunk(np.frombuffer(chunk[:cut], np.uint8))
    assert bad == len(chunk) - len(parts[-1]) and len(rows) == len(parts) - 1
