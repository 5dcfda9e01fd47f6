"""Write messages to every log container of LOGS.md, as a real recorder would.

Formats: ``mcap`` (ROS 2 CDR), ``mcap-ros1``, ``mcap-json``, ``bag`` (ROS 1, lz4 or bz2
chunks), ``ros2-db3`` and ``ros2-mcap`` (ROS 2 bag folders). Messages go out in log-time
order, one connection per topic, with the type definitions the file format carries.
Every file is written to a temporary path beside the target and renamed when complete.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Literal

from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from rosbags.rosbag1 import Writer as Bag1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Bag2Writer

from ..core.errors import InputError
from ..core.outputs import safe_name, staged_folder, write_with
from ..core.runs import RESERVED
from .messages import Message, json_schema, msgdef, ros1_name, serialize, to_json, typestore

Format = Literal["mcap", "mcap-ros1", "mcap-json", "bag", "ros2-db3", "ros2-mcap"]
FORMATS: tuple[str, ...] = ("mcap", "mcap-ros1", "mcap-json", "bag", "ros2-db3", "ros2-mcap")
_CALLERID = "/reachaudit_sim"


def log_path(out_dir: Path, flight_id: str, fmt: str) -> Path:
    """Where the log of one flight goes: a file, or a folder for ROS 2 bags, named by
    :func:`~reachaudit.core.outputs.safe_name` of ``flight_id`` (never outside
    ``out_dir``)."""
    name = safe_name(flight_id, reserved=RESERVED)
    if fmt.startswith("ros2-"):
        return out_dir / name
    return out_dir / f"{name}.{'bag' if fmt == 'bag' else 'mcap'}"


def _ordered(messages: Iterable[Message]) -> list[Message]:
    return sorted(messages, key=lambda m: (m.log_ns, m.topic))


def _write_mcap(
    messages: Sequence[Message], path: Path, encoding: str, metadata: dict[str, str]
) -> None:
    profile = {"ros2": "ros2", "ros1": "ros1", "json": ""}[encoding]
    with path.open("wb") as stream:
        writer = McapWriter(stream, compression=CompressionType.ZSTD)
        writer.start(profile=profile, library="reachaudit")
        channels: dict[str, int] = {}
        sequence: dict[str, int] = {}
        for msg in messages:
            if msg.topic not in channels:
                if encoding == "ros2":
                    sid = writer.register_schema(
                        msg.msgtype, "ros2msg", msgdef(msg.msgtype, 2).encode()
                    )
                elif encoding == "ros1":
                    sid = writer.register_schema(
                        ros1_name(msg.msgtype), "ros1msg", msgdef(msg.msgtype, 1).encode()
                    )
                else:
                    sid = writer.register_schema(
                        msg.msgtype, "jsonschema", json.dumps(json_schema(msg.msgtype)).encode()
                    )
                message_encoding = {"ros2": "cdr", "ros1": "ros1", "json": "json"}[encoding]
                channels[msg.topic] = writer.register_channel(msg.topic, message_encoding, sid)
                sequence[msg.topic] = 0
            seq = sequence[msg.topic]
            sequence[msg.topic] = seq + 1
            if encoding == "ros2":
                data = serialize(msg, 2)
            elif encoding == "ros1":
                data = serialize(msg, 1, seq)
            else:
                data = to_json(msg)
            writer.add_message(
                channels[msg.topic],
                log_time=msg.log_ns,
                data=data,
                publish_time=msg.log_ns,
                sequence=seq,
            )
        if metadata:
            writer.add_metadata("reachaudit.flight", metadata)
        writer.finish()


def _write_bag1(
    messages: Sequence[Message], path: Path, compression: str, metadata: dict[str, str]
) -> None:
    writer = Bag1Writer(path)
    if compression != "none":
        writer.set_compression(Bag1Writer.CompressionFormat[compression.upper()])
    ts = typestore(1)
    with writer:
        conns = {}
        sequence: dict[str, int] = {}
        for msg in messages:
            if msg.topic not in conns:
                conns[msg.topic] = writer.add_connection(
                    msg.topic, msg.msgtype, typestore=ts, callerid=_CALLERID
                )
                sequence[msg.topic] = 0
            seq = sequence[msg.topic]
            sequence[msg.topic] = seq + 1
            writer.write(conns[msg.topic], msg.log_ns, serialize(msg, 1, seq))
        if metadata:
            # ROS 1 bags have no metadata record: a latched string topic carries it.
            meta = Message(
                "/reachaudit/metadata",
                "std_msgs/msg/String",
                messages[0].log_ns if messages else 0,
                fields={"data": json.dumps(metadata, sort_keys=True)},
            )
            conn = writer.add_connection(
                meta.topic, meta.msgtype, typestore=ts, callerid=_CALLERID, latching=1
            )
            writer.write(conn, meta.log_ns, serialize(meta, 1))


def _write_bag2(
    messages: Sequence[Message], path: Path, storage: str, metadata: dict[str, str]
) -> None:
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    writer = Bag2Writer(path, version=9, storage_plugin=plugin)
    ts = typestore(2)
    with writer:
        conns = {}
        for msg in messages:
            if msg.topic not in conns:
                conns[msg.topic] = writer.add_connection(msg.topic, msg.msgtype, typestore=ts)
            writer.write(conns[msg.topic], msg.log_ns, serialize(msg, 2))
        for key, value in metadata.items():
            writer.set_custom_data(key, value)


def write_log(
    messages: Iterable[Message],
    path: Path,
    fmt: str,
    metadata: dict[str, str] | None = None,
    bag_compression: str = "lz4",
) -> Path:
    """Write ``messages`` to ``path`` in format ``fmt``, atomically; returns ``path``.

    ``metadata`` (string to string) goes into an MCAP metadata record, the ROS 2 bag's
    ``custom_data``, or a latched ``/reachaudit/metadata`` topic in a ROS 1 bag.
    ``bag_compression`` is ``none``, ``lz4`` or ``bz2`` (ROS 1 bags only).
    """
    if fmt not in FORMATS:
        raise InputError(f"unknown log format {fmt!r}; choose one of {', '.join(FORMATS)}")
    ordered = _ordered(messages)
    known = typestore(1 if fmt in ("bag", "mcap-ros1") else 2).fielddefs
    for topic, msgtype in {(m.topic, m.msgtype) for m in ordered}:
        if msgtype not in known:
            raise InputError(f"{path}: topic {topic!r} has message type {msgtype!r}, unknown here")
    meta = {str(k): str(v) for k, v in (metadata or {}).items()}
    path = Path(path)
    if fmt.startswith("ros2-"):  # the folder's files are named after it: built inside
        with staged_folder(path) as staging:
            _write_bag2(ordered, staging / path.name, fmt.removeprefix("ros2-"), meta)
            for part in (staging / path.name).iterdir():
                part.rename(staging / part.name)
            (staging / path.name).rmdir()
    elif fmt == "bag":
        write_with(path, lambda tmp: _write_bag1(ordered, tmp, bag_compression, meta))
    else:
        encoding = {"mcap": "ros2", "mcap-ros1": "ros1", "mcap-json": "json"}[fmt]
        write_with(path, lambda tmp: _write_mcap(ordered, tmp, encoding, meta))
    return path
