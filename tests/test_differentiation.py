"""The pipeline's own numerics as part of the floor: a state differentiated from another
(an empty velocity array) biases the residual where the log is fast, the bias is
measured per sample (pipeline/residuals.py ``differentiation_bias``), and the gap
diagnosis does not call it a finding."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from reachaudit.pipeline.gap import diagnose, load_flights
from reachaudit.pipeline.ingest import ingest_logs
from reachaudit.pipeline.profiles import load_profile
from reachaudit.replay.campaign import simulate_campaign
from reachaudit.replay.sensors import perfect_sensors
from reachaudit.replay.simulator import with_simulator_settings
from reachaudit.systems import load_system

CART = load_system("cartpole")
#: A cart-pole that never catches the pole: it swings through the bottom at about 9
#: rad/s a quarter of the time, and its log has no joint velocities.
SWING = {"joint_velocity": "empty", "gains": {"catch_angle": 0.0}}


def _ingest(root: Path, effects: dict, perfect: bool, seed: int = 9):
    plant = with_simulator_settings(perfect_sensors(CART) if perfect else CART, SWING)
    simulate_campaign(plant, root, 2, 20.0, effects, "bag", seed)
    return ingest_logs(sorted(root.glob("*.bag")), CART, load_profile("cartpole"),
                       root / "ingest")  # fmt: skip


@pytest.fixture(scope="module")
def nominal_swing(tmp_path_factory):
    """No effect in the plant, perfect sensors, turbulence on: every residual beyond the
    turbulence is the pipeline's own."""
    return _ingest(tmp_path_factory.mktemp("swing"), {}, perfect=True, seed=5)


def test_the_measured_bias_is_what_differentiating_a_swing_puts_into_the_pivot_residual(
    nominal_swing,
) -> None:
    """On a plant that is exactly the nominal model, the pivot residual of a swinging
    pole with differentiated velocities is mostly the pipeline's bias: the measured bias
    follows it (correlation above 0.9) and takes most of it away."""
    for f in nominal_swing.flights:
        r = f.residuals.filter(pl.col("valid"))
        d, b = r["d_pivot"].to_numpy(), r["bias_pivot"].to_numpy()
        assert np.corrcoef(d, b)[0, 1] > 0.9
        assert np.sqrt(np.mean((d - b) ** 2)) < 0.4 * np.sqrt(np.mean(d**2))
        (seg, *_) = f.report["segments"]
        assert seg["differentiation_bias"]["pivot"]["rms"] > 0
        assert any("differentiating" in w and "pivot residual" in w for w in f.report["warnings"])


def test_a_log_that_measures_its_velocities_has_no_differentiation_bias(tmp_path) -> None:
    plant = perfect_sensors(CART)
    simulate_campaign(plant, tmp_path, 1, 10.0, {}, "bag", 3)
    ingested = ingest_logs(sorted(tmp_path.glob("*.bag")), CART, load_profile("cartpole"),
                           tmp_path / "ingest")  # fmt: skip
    (flight,) = ingested.flights
    for c in CART.channel_names:
        assert np.all(flight.residuals[f"bias_{c}"].to_numpy() == 0.0)


def test_no_alarm_on_a_nominal_swing_and_the_edge_of_one_when_the_bias_is_left_out(
    nominal_swing,
):
    """The false alarm of differentiation: without the bias in the floor the no-effect
    swing's pivot residual comes to the edge of significance (0.98 of its threshold on
    this seed, past it with fewer tests), with it to half (the test fails if the feature
    is switched off)."""
    flights = load_flights(CART, nominal_swing)
    doc = diagnose(CART, flights).doc
    assert not any(c["significant_gap"] for c in doc["channels"].values()), doc["verdict"]
    blind = [dataclasses.replace(f, B=None) for f in flights]
    without = diagnose(CART, blind).doc
    near, far = doc["channels"]["pivot"]["closest"], without["channels"]["pivot"]["closest"]
    assert far["ratio"] > 0.9 and near["ratio"] < 0.6 * far["ratio"], (near, far)


def test_a_real_effect_in_a_swing_is_still_found(tmp_path) -> None:
    """The floor does not hide a gap: pivot damping in the same swinging task, realistic
    sensors, is selected on the pivot channel."""
    ingested = _ingest(tmp_path, {"pivot_damping": 0.01}, perfect=False)
    doc = diagnose(CART, load_flights(CART, ingested)).doc
    assert doc["channels"]["pivot"]["selected"] == ["pivot_damping"], doc["verdict"]
    json.dumps(doc)  # the bins' differentiation_bias is plain JSON


def test_a_model_that_does_not_read_the_differentiated_state_gets_no_bias(tmp_path) -> None:
    """The paper's quadrotor differentiates its climb rate from the altitude, but its
    channels' rows do not depend on it and its projection is constant: no bias, and no
    cost (the measurement is skipped)."""
    quad = load_system("quadrotor")
    log = Path(__file__).resolve().parents[1] / "data" / "sample" / "quadrotor"
    ingested = ingest_logs([sorted(log.glob("*.mcap"))[0]], quad, load_profile("quadrotor"),
                           tmp_path)  # fmt: skip
    (flight,) = ingested.flights
    for c in quad.channel_names:
        assert np.all(flight.residuals[f"bias_{c}"].to_numpy() == 0.0)
