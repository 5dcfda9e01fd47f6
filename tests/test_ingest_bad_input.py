"""Untidy and broken logs (LOGS.md): a specific error or a warning, never a traceback,
a hang or a half-written output; in a batch the other logs still go through."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from reachaudit.cli import app
from reachaudit.pipeline.ingest import ingest_logs
from reachaudit.pipeline.logwriters import write_log
from reachaudit.pipeline.messages import Message
from reachaudit.pipeline.profiles import ProfileError, load_profile
from reachaudit.replay.campaign import EPOCH_NS
from reachaudit.replay.sensors import quadrotor_default
from reachaudit.replay.simulator import simulate_flight
from reachaudit.systems import load_system

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample" / "quadrotor"
GOOD = SAMPLE / "quadrotor_s7_f001.mcap"
QUAD = load_system("quadrotor")
PROFILE = load_profile("quadrotor")


@pytest.fixture(scope="module")
def messages() -> list[Message]:
    truth = simulate_flight(QUAD, {"bias": 0.2}, duration=20.0, seed=1)
    return quadrotor_default(QUAD, truth, np.random.default_rng(1), EPOCH_NS)


def _ingest(tmp_path: Path, *logs: Path):
    out = tmp_path / "out"
    result = ingest_logs(list(logs), QUAD, PROFILE, out)
    return result, json.loads((out / "ingest.json").read_text()), out


def _log(tmp_path: Path, msgs: list[Message], name: str = "f.mcap") -> Path:
    return write_log(msgs, tmp_path / name, "mcap")


def _only_complete_outputs(out: Path) -> None:
    for entry in out.iterdir():
        if entry.name == ".lock":  # the run's lock file stays; its lock does not
            continue
        assert not entry.name.startswith("."), f"leftover staging entry {entry}"
        if entry.is_dir() and entry.name != "batches":
            assert (entry / "signals.parquet").exists() and (entry / "residuals.parquet").exists()


def _chunks(data: bytes) -> list[tuple[int, int]]:
    summary = make_reader(io.BytesIO(data)).get_summary()
    return [(c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes]


def test_truncated_mcap_keeps_the_intact_chunks_and_reports_the_offset(tmp_path) -> None:
    data = GOOD.read_bytes()
    (start, length), _ = _chunks(data)[:2]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: start + length + 2000])  # the second chunk is cut short
    _result, doc, out = _ingest(tmp_path, cut)
    (flight,) = doc["flights"]
    assert flight["partial"] is True
    warning = next(w for w in flight["warnings"] if "corrupt or truncated MCAP" in w)
    assert str(cut) in warning and "near byte" in warning
    assert flight["segments"][-1]["end_s"] < 40.0  # only the first chunk's messages
    _only_complete_outputs(out)


def test_flipped_bytes_in_a_chunk_are_caught_by_its_crc(tmp_path) -> None:
    data = bytearray(GOOD.read_bytes())
    chunks = _chunks(bytes(data))
    first, second = chunks[0], chunks[1]
    for i in range(16):
        data[second[0] + 500 + i] ^= 0xFF
    bad = tmp_path / "flip2.mcap"
    bad.write_bytes(bytes(data))
    result, doc, _ = _ingest(tmp_path, bad)
    (flight,) = doc["flights"]
    assert any("CRCValidationError" in w and "near byte" in w for w in flight["warnings"])
    # damage in the first chunk leaves nothing to keep: an error naming file and offset
    data = bytearray(GOOD.read_bytes())
    for i in range(16):
        data[first[0] + 500 + i] ^= 0xFF
    bad1 = tmp_path / "flip1.mcap"
    bad1.write_bytes(bytes(data))
    result, doc, _out = _ingest(tmp_path / "b", bad1)
    (failure,) = result.failures
    assert str(bad1) in failure["error"] and "crc validation failed" in failure["error"]
    assert "at byte" in failure["error"]
    assert doc["flights"] == []


def test_bag_cut_mid_record_says_reindex(tmp_path, messages) -> None:
    bag = write_log(messages, tmp_path / "f.bag", "bag")
    data = bag.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) // 2 + 7])
    result, _, _ = _ingest(tmp_path, cut)
    (failure,) = result.failures
    assert str(cut) in failure["error"] and "rosbag reindex" in failure["error"]


def test_missing_required_topic_names_it(tmp_path, messages) -> None:
    log = _log(tmp_path, [m for m in messages if m.topic != "/quad/rotor_speed"])
    result, _, _ = _ingest(tmp_path, log)
    (failure,) = result.failures
    assert "required topic /quad/rotor_speed (variable w)" in failure["error"]
    assert "/quad/pose (geometry_msgs/msg/PoseStamped)" in failure["error"]


def test_missing_optional_topic_is_fine(tmp_path, messages) -> None:
    log = _log(tmp_path, [m for m in messages if m.topic != "/quad/battery"])
    result, doc, _ = _ingest(tmp_path, log)
    assert not result.failures and "v" not in doc["flights"][0]["variables"]


def _edit_pose(messages: list[Message], fn) -> list[Message]:
    out = []
    for i, m in enumerate(messages):
        if m.topic == "/quad/pose":
            out.extend(fn(i, m))
        else:
            out.append(m)
    return out


def _with_z(m: Message, z: float) -> Message:
    pose = {
        "position": dict(m.fields["pose"]["position"], z=z),
        "orientation": m.fields["pose"]["orientation"],
    }
    return Message(m.topic, m.msgtype, m.log_ns, m.stamp_ns, {"pose": pose}, m.frame_id)


def test_nan_and_absurd_values_are_dropped_and_counted(tmp_path, messages) -> None:
    def fn(i, m):
        if i % 97 == 0:
            return [_with_z(m, float("nan"))]
        if i % 89 == 0:
            return [_with_z(m, 1e6)]
        return [m]

    result, doc, _out = _ingest(tmp_path, _log(tmp_path, _edit_pose(messages, fn)))
    (flight,) = doc["flights"]
    z = flight["variables"]["z"]
    assert z["nan"] > 10 and z["absurd"] > 10
    assert any("nan samples" in w for w in flight["warnings"])
    assert any("absurd samples" in w for w in flight["warnings"])
    residuals = pl.read_parquet(result.flights[0].folder / "residuals.parquet")
    assert residuals["z"].max() < 3.0 and np.isfinite(residuals["d_accel"].to_numpy()).all()


def test_out_of_order_stamps_and_duplicates_are_reported_and_repaired(tmp_path, messages) -> None:
    poses = [m for m in messages if m.topic == "/quad/pose"]
    swapped = {id(poses[100]): poses[101].stamp_ns, id(poses[101]): poses[100].stamp_ns}

    def fn(i, m):
        if id(m) in swapped:
            m = Message(m.topic, m.msgtype, m.log_ns, swapped[id(m)], m.fields, m.frame_id)
        return [m, m] if i % 50 == 0 else [m]

    result, doc, _ = _ingest(tmp_path, _log(tmp_path, _edit_pose(messages, fn)))
    z = doc["flights"][0]["variables"]["z"]
    assert z["out_of_order"] >= 1 and z["duplicates"] > 5
    t = pl.read_parquet(result.flights[0].folder / "signals.parquet")["t"].to_numpy()
    assert np.all(np.diff(t) > 0)


def test_clock_jump_is_reported(tmp_path, messages) -> None:
    jump = 5 * 10**9

    def fn(i, m):
        late = m.stamp_ns - EPOCH_NS > 10 * 10**9
        stamp = m.stamp_ns - jump if late else m.stamp_ns
        return [Message(m.topic, m.msgtype, m.log_ns, stamp, m.fields, m.frame_id)]

    result, doc, _ = _ingest(tmp_path, _log(tmp_path, _edit_pose(messages, fn)))
    flight = doc["flights"][0] if doc["flights"] else None
    assert flight is not None, result.failures
    assert any("clock jumped backwards" in w for w in flight["warnings"])


@pytest.mark.parametrize("kind", ["empty", "folder", "junk", "db3"])
def test_unreadable_inputs_fail_with_a_specific_reason(tmp_path, kind: str) -> None:
    if kind == "empty":
        path, reason = tmp_path / "empty.mcap", "the file is empty"
        path.write_bytes(b"")
    elif kind == "folder":
        path, reason = tmp_path / "holiday_photos", "not a ROS 2 bag"
        path.mkdir()
    elif kind == "junk":
        path, reason = tmp_path / "notes.mcap", "not a log container"
        path.write_text("hello")
    else:
        path, reason = tmp_path / "x.db3", "pass the ROS 2 bag folder"
        path.write_bytes(b"SQLite format 3\x00" + bytes(100))
    result, _doc, out = _ingest(tmp_path, path)
    (failure,) = result.failures
    assert reason in failure["error"] and str(path) in failure["error"]
    _only_complete_outputs(out)


def test_ros2_bag_missing_its_database(tmp_path, messages) -> None:
    bag = write_log(messages, tmp_path / "bag2", "ros2-db3")
    for f in bag.glob("*.db3"):
        f.unlink()
    result, _, _ = _ingest(tmp_path, bag)
    (failure,) = result.failures
    assert "database files are missing" in failure["error"]


def test_a_batch_goes_on_past_broken_logs(tmp_path) -> None:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    logs = [GOOD, empty, SAMPLE / "quadrotor_s7_f002.mcap"]
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["ingest", *map(str, logs), "--out", str(out)])
    assert result.exit_code == 2  # unreadable input, after the others were done
    doc = json.loads((out / "ingest.json").read_text())
    assert [f["flight_id"] for f in doc["flights"]] == ["quadrotor_s7_f001", "quadrotor_s7_f002"]
    assert [f["log"] for f in doc["failures"]] == [str(empty)]
    assert "Traceback" not in result.output
    _only_complete_outputs(out)


def test_bad_profile_is_a_usage_error(tmp_path) -> None:
    prof = tmp_path / "p.toml"
    prof.write_text(
        'system = "quadrotor"\n[variables.z]\ntopic = "/a"\nfield = "b"\nreduc = "mean"\n'
    )
    with pytest.raises(ProfileError, match=r"variables.z: unknown keys \['reduc'\]"):
        load_profile(prof)
    result = CliRunner().invoke(
        app, ["ingest", str(GOOD), "--profile", str(prof), "--out", str(tmp_path / "o")]
    )
    assert result.exit_code == 2 and "unknown keys" in result.output


def test_wrong_field_path_names_topic_and_field(tmp_path) -> None:
    prof = tmp_path / "p.toml"
    text = (
        Path(__file__).resolve().parents[1] / "data" / "profiles" / "quadrotor.toml"
    ).read_text()
    prof.write_text(text.replace('field = "pose.position.z"', 'field = "pose.position.altitude"'))
    result = ingest_logs([GOOD], QUAD, load_profile(prof), tmp_path / "out")
    (failure,) = result.failures
    assert "/quad/pose" in failure["error"] and "'pose.position.altitude'" in failure["error"]


def test_rerun_replaces_outputs_whole(tmp_path) -> None:
    out = tmp_path / "out"
    ingest_logs([GOOD], QUAD, PROFILE, out)
    stale = out / "quadrotor_s7_f001" / "stale.txt"
    stale.write_text("old")
    ingest_logs([GOOD], QUAD, PROFILE, out)
    assert not stale.exists()
    shutil.rmtree(out)
