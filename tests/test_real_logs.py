"""Ingestion of the six real recordings in ../shared/data/real: success or a clear error."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from reachaudit.pipeline.ingest import ingest_logs
from reachaudit.pipeline.profiles import load_profile
from reachaudit.systems import load_system

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared" / "data" / "real"
PROFILES = Path(__file__).parent / "profiles"

pytestmark = pytest.mark.skipif(not REAL.is_dir(), reason=f"no real logs at {REAL}")


def _ingest(tmp_path: Path, name: str, system: str, profile: str):
    result = ingest_logs([REAL / name], load_system(system), load_profile(profile), tmp_path)
    doc = json.loads((tmp_path / "ingest.json").read_text())
    return result, doc


def test_cognipilot_mcap_mocap_altitude_with_dropouts(tmp_path) -> None:
    result, doc = _ingest(
        tmp_path, "cognipilot_cubs2_cub_stabilize_2025_11_13.mcap", "quadrotor",
        str(PROFILES / "cognipilot_cub.toml"),
    )  # fmt: skip
    assert not result.failures
    (flight,) = doc["flights"]
    assert flight["container"] == "mcap"
    z = flight["variables"]["z"]
    assert z["time_source"] == "header" and z["messages"] == 19703
    assert z["rate_hz"] == pytest.approx(100.0, rel=0.01)
    # the README reports header gaps up to 169 ms: they split the flight into segments
    assert len(z["gaps"]) >= 1 and len(flight["segments"]) >= 2
    signals = pl.read_parquet(result.flights[0].folder / "signals.parquet")
    assert signals["z"].min() > 1.1 and signals["z"].max() < 3.6
    assert not flight["residuals"]
    assert any("residuals not computed" in w for w in flight["warnings"])


def test_hydra_joint_states_with_empty_velocity_and_zero_stamps(tmp_path) -> None:
    result, doc = _ingest(
        tmp_path, "jsk_hydra_2015-01-12-17-06-03.bag", "cartpole",
        "jsk-hydra",
    )  # fmt: skip
    assert not result.failures, result.failures
    (flight,) = doc["flights"]
    assert flight["variables"]["u"]["time_source"] == "log"
    assert any("/hydra/joints_ctrl: header stamps are all zero" in w for w in flight["warnings"])
    assert "pdot" not in flight["variables"]  # empty arrays: differentiated instead
    res = pl.read_parquet(result.flights[0].folder / "residuals.parquet")
    assert res.height > 100 and np.isfinite(res["pdot"].to_numpy()).all()
    assert {"d_force", "d_pivot", "valid", "flag"} <= set(res.columns)


def test_jsk_quadcopter_custom_types_decode_from_the_bag(tmp_path) -> None:
    result, doc = _ingest(
        tmp_path, "jsk_quadcopter_2014-10-10-bad1.bag", "quadrotor",
        str(PROFILES / "jsk_quadcopter.toml"),
    )  # fmt: skip
    assert not result.failures, result.failures
    (flight,) = doc["flights"]
    assert flight["topics_used"]["/ground_truth/pose"]["type"] == "jsk_quadcopter/msg/SlamDebug"
    signals = pl.read_parquet(result.flights[0].folder / "signals.parquet")
    assert signals["z"].max() == pytest.approx(0.056, abs=0.01)  # "mocap z only reaches 0.056 m"


def test_husky_bz2_chunks(tmp_path) -> None:
    result, doc = _ingest(
        tmp_path, "robot_localization_husky_test1.bag", "cartpole",
        str(PROFILES / "husky_odom.toml"),
    )  # fmt: skip
    assert not result.failures, result.failures
    (flight,) = doc["flights"]
    assert flight["variables"]["p"]["messages"] == 3952
    signals = pl.read_parquet(result.flights[0].folder / "signals.parquet")
    assert signals["p"].max() == pytest.approx(0.1359, abs=0.002)


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("ethz_jay_sysid_2017-04-10-10-09-32.bag", "required topic /quad/pose"),
        ("cognipilot_cubs2_cub_stabilize_2025_11_13.mcap", "required topic /quad/pose"),
        ("jsk_quadcopter_2014-10-10-bad1.bag", "required topic /quad/pose"),
        ("jsk_hydra_2015-01-12-17-06-03.bag", "required topic /quad/pose"),
        ("robot_localization_husky_test1.bag", "required topic /quad/pose"),
        ("px4_pyulog_sample_log_small.ulg", "required topic /quad/pose"),
    ],
)
def test_default_profile_on_foreign_logs_fails_clearly(tmp_path, name: str, message: str) -> None:
    result, doc = _ingest(tmp_path, name, "quadrotor", "quadrotor")
    (failure,) = result.failures
    assert message in failure["error"] and name in failure["error"]
    assert doc["failures"] == result.failures and doc["flights"] == []
    if "required topic" in message:
        assert "topics present:" in failure["error"] and "--profile" in failure["error"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["batches", "ingest.json"]


ULG = "px4_pyulog_sample_log_small.ulg"


def test_px4_ulog_with_the_px4_profile_reads_the_estimator_s_climb_rate(tmp_path) -> None:
    """The real PX4 hop through the default PX4 profile: altitude and climb rate up from
    NED, against the log's own vehicle_local_position read independently with pyulog;
    the estimator's climb rate disagrees with its altitude's derivative, which is said."""
    from pyulog import ULog

    result, doc = _ingest(tmp_path, ULG, "quadrotor", "px4-quadrotor")
    assert not result.failures, result.failures
    (flight,) = doc["flights"]
    assert flight["container"] == "PX4 ULog" and not flight["partial"]
    signals = pl.read_parquet(result.flights[0].folder / "signals.parquet")
    lp = next(d for d in ULog(str(REAL / ULG)).data_list if d.name == "vehicle_local_position")
    t_log = (lp.data["timestamp"].astype(np.int64) * 1000 - flight["start_ns"]) / 1e9
    t, vz = signals["t"].to_numpy(), signals["vz"].to_numpy()
    inside = (t_log >= t[0]) & (t_log <= t[-1])
    want = -lp.data["vz"][inside]  # NED: down is positive
    got = np.interp(t_log[inside], t, vz)
    assert np.sqrt(np.mean((got - want) ** 2)) < 0.02  # m/s
    # the 1.15 s between the land detector's take-off and landing (the rest is excluded)
    assert signals["z"].max() == pytest.approx(-lp.data["z"][inside].min(), abs=0.01)
    assert {e["reason"] for e in flight["excluded"]} == {"landed", "disarmed"}
    assert t[-1] - t[0] == pytest.approx(1.15, abs=0.02)
    (check,) = (s["consistency"]["vz"] for s in flight["segments"])
    assert check["correlation"] < 0.3  # measured 0.06: the estimator's outputs disagree
    assert any("the logged vz and the derivative of the logged z disagree" in w
               for w in flight["warnings"])  # fmt: skip
    assert flight["variables"]["u"]["messages"] == 65  # actuator_outputs[0]


@pytest.mark.parametrize(
    ("cut", "outcome"),
    [
        (lambda b: b[:16], "a damaged PX4 ULog: no message definitions"),
        (lambda b: b[:200], "a damaged PX4 ULog: its definitions section breaks at byte 188"),
        (lambda b: b[:16] + bytes(range(256)) * 400, "a damaged PX4 ULog"),
        (lambda b: b[: len(b) // 2], "partial"),
        (lambda b: b[:300_000] + bytes(20_000) + b[320_000:], "partial"),
    ],
    ids=["header-only", "cut-in-definitions", "garbage-after-magic", "cut-in-half", "zeroed"],
)
def test_damaged_ulogs_give_a_clear_error_or_a_partial_flight(tmp_path, cut, outcome) -> None:
    bad = tmp_path / "bad.ulg"
    bad.write_bytes(cut((REAL / ULG).read_bytes()))
    out = tmp_path / "out"
    # the damage, not the flight's segments: the land detector's rules left out (the first
    # half of the hop is all on the ground)
    text = (REPO / "data" / "profiles" / "px4-quadrotor.toml").read_text()
    profile = tmp_path / "px4.toml"
    profile.write_text(text[: text.index("\n# Time on the ground")])
    result = ingest_logs([bad], load_system("quadrotor"), load_profile(profile), out)
    if outcome == "partial":
        (flight,) = result.flights
        assert flight.report["partial"]
        assert any("the ULog is damaged" in w and "intact up to byte" in w
                   for w in flight.report["warnings"])  # fmt: skip
    else:
        (failure,) = result.failures
        assert outcome in failure["error"] and "bad.ulg" in failure["error"]
