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
        str(PROFILES / "jsk_hydra.toml"),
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
        ("px4_pyulog_sample_log_small.ulg", "PX4 ULog file: not supported"),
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
