"""Every simulated log format opens with independent readers (mcap, rosbags AnyReader)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros1.decoder import DecoderFactory as Ros1Decoder
from mcap_ros2.decoder import DecoderFactory as Ros2Decoder
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from reachaudit.pipeline.logwriters import FORMATS, write_log
from reachaudit.pipeline.messages import Message
from reachaudit.replay.campaign import simulate_campaign
from reachaudit.replay.simulator import with_simulator_settings
from reachaudit.systems import load_system

QUAD_TOPICS = {
    "/quad/pose": ("geometry_msgs/msg/PoseStamped", 100.0),
    "/quad/rotor_speed": ("sensor_msgs/msg/JointState", 100.0),
    "/quad/cmd": ("std_msgs/msg/Float64", 30.0),
    "/quad/reference": ("geometry_msgs/msg/PointStamped", 30.0),
    "/quad/battery": ("sensor_msgs/msg/BatteryState", 10.0),
}
CART_TOPICS = {
    "/cartpole/joint_states": ("sensor_msgs/msg/JointState", 100.0),
    "/cartpole/cmd": ("std_msgs/msg/Float64", 50.0),
}
DURATION = 12.0


@pytest.fixture(scope="module")
def quad_logs(tmp_path_factory) -> dict[str, tuple[Path, object]]:
    system = load_system("quadrotor")
    out = {}
    for fmt in FORMATS:
        folder = tmp_path_factory.mktemp(fmt)
        (rec,) = simulate_campaign(
            system, folder, 1, DURATION, {"ground_effect": 0.4}, fmt=fmt, seed=3
        )
        out[fmt] = (rec.path, rec)
    return out


def _mcap_inventory(path: Path) -> dict[str, tuple[str, int, float, float]]:
    """topic -> (schema name, count, first, last log time [s]) with the mcap reader."""
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        first: dict[str, float] = {}
        last: dict[str, float] = {}
        for _schema, channel, message in reader.iter_messages():
            first.setdefault(channel.topic, message.log_time / 1e9)
            last[channel.topic] = message.log_time / 1e9
        return {
            ch.topic: (
                summary.schemas[ch.schema_id].name,
                summary.statistics.channel_message_counts[cid],
                first[ch.topic],
                last[ch.topic],
            )
            for cid, ch in summary.channels.items()
        }


def _anyreader_inventory(path: Path) -> dict[str, tuple[str, int, float, float]]:
    store = get_typestore(Stores.ROS2_HUMBLE)
    with AnyReader([path], default_typestore=store) as reader:
        out = {}
        for conn in reader.connections:
            times = [t for _, t, _ in reader.messages(connections=[conn])]
            out[conn.topic] = (conn.msgtype, conn.msgcount, times[0] / 1e9, times[-1] / 1e9)
        return out


def _check_inventory(inv: dict, topics: dict, ros1_names: bool = False) -> None:
    for topic, (msgtype, rate) in topics.items():
        assert topic in inv, f"{topic} missing"
        name, count, first, last = inv[topic]
        want = msgtype.replace("/msg/", "/") if ros1_names else msgtype
        assert name == want
        expected = rate * DURATION
        # Dropouts lose at most a few percent; never more messages than the rate allows.
        assert 0.93 * expected <= count <= expected + 1, (topic, count, expected)
        assert (last - first) == pytest.approx(DURATION, abs=2.5 / rate)


@pytest.mark.parametrize("fmt", ["mcap", "mcap-ros1", "mcap-json"])
def test_mcap_files_list_expected_topics_types_rates(quad_logs, fmt: str) -> None:
    path, _ = quad_logs[fmt]
    _check_inventory(_mcap_inventory(path), QUAD_TOPICS, ros1_names=fmt == "mcap-ros1")


@pytest.mark.parametrize("fmt", ["mcap", "bag", "ros2-db3", "ros2-mcap"])
def test_anyreader_lists_expected_topics_types_rates(quad_logs, fmt: str) -> None:
    path, _ = quad_logs[fmt]
    inv = _anyreader_inventory(path)
    _check_inventory(inv, QUAD_TOPICS)
    if fmt == "bag":
        assert "/reachaudit/metadata" in inv


def _decoded_pose(path: Path, fmt: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(header stamp [s], log time [s], z) of /quad/pose, decoded independently."""
    rows = []
    if fmt in ("mcap", "mcap-ros1", "mcap-json"):
        factories = {"mcap": [Ros2Decoder()], "mcap-ros1": [Ros1Decoder()], "mcap-json": []}[fmt]
        with path.open("rb") as f:
            reader = make_reader(f, decoder_factories=factories)
            if fmt == "mcap-json":
                for _s, _c, m in reader.iter_messages(topics=["/quad/pose"]):
                    d = json.loads(m.data)
                    st = d["header"]["stamp"]
                    rows.append(
                        (st["sec"] + st["nanosec"] * 1e-9, m.log_time, d["pose"]["position"]["z"])
                    )
            else:
                for _s, _c, m, d in reader.iter_decoded_messages(topics=["/quad/pose"]):
                    st = d.header.stamp
                    sec, ns = (st.sec, st.nanosec) if fmt == "mcap" else (st.secs, st.nsecs)
                    rows.append((sec + ns * 1e-9, m.log_time, d.pose.position.z))
    else:
        with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            conns = [c for c in reader.connections if c.topic == "/quad/pose"]
            for conn, t, raw in reader.messages(connections=conns):
                d = reader.deserialize(raw, conn.msgtype)
                st = d.header.stamp
                rows.append((st.sec + st.nanosec * 1e-9, t, d.pose.position.z))
    a = np.array(rows, dtype=np.float64)
    return a[:, 0], a[:, 1] / 1e9, a[:, 2]


@pytest.mark.parametrize("fmt", FORMATS)
def test_logged_altitude_is_the_simulated_altitude(quad_logs, fmt: str) -> None:
    path, rec = quad_logs[fmt]
    stamp, log, z = _decoded_pose(path, fmt)
    t0 = rec.start_ns / 1e9
    # A recorder receives a message after it was stamped: a few ms of transport.
    lag = log - stamp
    assert np.all(lag > 0) and np.median(lag) == pytest.approx(0.002, abs=0.001)
    truth = np.interp(stamp - t0, rec.truth.t, rec.truth.x[:, 0])
    # 1 mm mocap noise; 0.2 ms stamp jitter at up to ~5 m/s adds about 1 mm more.
    assert np.std(z - truth) < 0.003
    assert abs(np.mean(z - truth)) < 5e-4


def test_cartpole_logs_with_bz2_and_empty_velocities(tmp_path) -> None:
    system = with_simulator_settings(load_system("cartpole"), {"joint_velocity": "empty"})
    (rec,) = simulate_campaign(system, tmp_path, 1, DURATION, {}, fmt="bag", seed=2)
    inv = _anyreader_inventory(rec.path)
    _check_inventory(inv, CART_TOPICS)
    with AnyReader([rec.path]) as reader:
        conn = next(c for c in reader.connections if c.topic == "/cartpole/joint_states")
        _, _, raw = next(iter(reader.messages(connections=[conn])))
        msg = reader.deserialize(raw, conn.msgtype)
        assert list(msg.name) == ["cart", "pole"] and len(msg.velocity) == 0
        # encoder quantisation: the angle is a whole number of counts
        counts = msg.position[1] / (2 * np.pi / 4096)
        assert counts == pytest.approx(round(counts), abs=1e-6)


def test_ros1_bag_compression_is_what_was_asked(tmp_path) -> None:
    msgs = [
        Message(
            "/cartpole/cmd", "std_msgs/msg/Float64", 10**18 + i * 10**7, None, {"data": 1.0 * i}
        )
        for i in range(500)
    ]
    for comp, tag in (
        ("bz2", b"compression=bz2"),
        ("lz4", b"compression=lz4"),
        ("none", b"compression=none"),
    ):
        path = write_log(msgs, tmp_path / f"{comp}.bag", "bag", bag_compression=comp)
        assert tag in path.read_bytes()
        with AnyReader([path]) as reader:
            assert sum(1 for _ in reader.messages()) == 500


def test_failed_write_leaves_nothing_behind(tmp_path) -> None:
    good = Message("/a", "std_msgs/msg/Float64", 10**18, None, {"data": 1.0})
    bad = Message("/b", "no_such_msgs/msg/Thing", 10**18 + 1, None, {})
    for fmt in FORMATS:
        target = tmp_path / f"flight.{fmt}"
        with pytest.raises(ValueError, match="'/b' has message type 'no_such_msgs/msg/Thing'"):
            write_log([good, bad], target, fmt)
        assert not target.exists()
        assert list(tmp_path.iterdir()) == [], fmt
        # A failure half-way through (a value that cannot be encoded) loses nothing either.
        corrupt = Message("/a", "std_msgs/msg/Float64", 10**18 + 2, None, {"data": "oops"})
        with pytest.raises(ValueError):
            write_log([good] * 50 + [corrupt], target, fmt)
        assert list(tmp_path.iterdir()) == [], fmt


def test_sixty_second_quadrotor_flight_simulates_and_writes_under_five_seconds(tmp_path) -> None:
    system = load_system("quadrotor")
    simulate_campaign(system, tmp_path / "warm", 1, 1.0, {}, fmt="mcap", seed=0)  # JIT warm-up
    start = time.perf_counter()
    simulate_campaign(system, tmp_path / "timed", 1, 60.0, {"ground_effect": 0.4}, fmt="mcap")
    assert time.perf_counter() - start < 5.0


def test_mocap_latency_delays_the_logged_pose(tmp_path) -> None:
    system = with_simulator_settings(load_system("quadrotor"), {"latency": {"pose": 0.05}})
    (rec,) = simulate_campaign(system, tmp_path, 1, DURATION, {}, fmt="mcap", seed=6)
    stamp, _, z = _decoded_pose(rec.path, "mcap")
    t = stamp - rec.start_ns / 1e9
    late = np.std(z - np.interp(t - 0.05, rec.truth.t, rec.truth.x[:, 0]))
    on_time = np.std(z - np.interp(t, rec.truth.t, rec.truth.x[:, 0]))
    assert late < 0.003 < on_time
    doc = json.loads((tmp_path / "truth.json").read_text())
    assert doc["sensors"]["latency"]["pose"] == 0.05


def test_truth_json_records_effects_and_seeds(quad_logs) -> None:
    path, rec = quad_logs["mcap"]
    doc = json.loads((path.parent / "truth.json").read_text())
    (flight,) = doc["flights"]
    assert flight["effects"] == {"ground_effect": {"r": 0.4}}
    assert flight["seed"] == rec.seed and doc["seed"] == 3
    assert flight["file"] == path.name


def test_same_command_gives_byte_identical_logs(tmp_path) -> None:
    system = load_system("quadrotor")
    a = simulate_campaign(system, tmp_path / "a", 1, 3.0, {"bias": 0.1}, fmt="mcap", seed=5)
    b = simulate_campaign(system, tmp_path / "b", 1, 3.0, {"bias": 0.1}, fmt="mcap", seed=5)
    assert a[0].path.read_bytes() == b[0].path.read_bytes()
