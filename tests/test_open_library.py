"""A user's effect over a signal the log carries and the simulator does not know runs
through the trajectory check (it read the simulator's battery signals only)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pytest

from reachaudit.core.errors import InputError
from reachaudit.pipeline.ingest import ingest_logs
from reachaudit.pipeline.profiles import load_profile
from reachaudit.replay.counterfactual import RecordedFlight
from reachaudit.replay.divergence import divergence
from reachaudit.systems import load_system

REPO = Path(__file__).resolve().parents[1]
TETHER = """
[effects.tether]
channel = "accel"
description = "a tether pulling down with the logged tension"
expr = "-k*ct"
params = { k = { default = 0.5, min = 0.0, max = 2.0, unit = "1/kg" } }
"""


@pytest.fixture(scope="module")
def tethered(tmp_path_factory) -> tuple[object, Path]:
    """The quadrotor with a logged signal ``ct`` (a tether's tension [N]) and an effect
    that reads it; a bundled flight ingested with it, the tension added to its signals."""
    root = tmp_path_factory.mktemp("tether")
    text = (REPO / "data" / "systems" / "quadrotor.toml").read_text()
    text = text.replace(
        'v0 = "battery voltage at take-off [V]"',
        'v0 = "battery voltage at take-off [V]"\nct = "tether tension [N]"',
    )
    path = root / "tethered.toml"
    path.write_text(text + TETHER)
    system = load_system(str(path))
    log = sorted((REPO / "data" / "sample" / "quadrotor").glob("*.mcap"))[0]
    ingested = ingest_logs([log], system, load_profile("quadrotor"), root / "ingest")
    folder = ingested.flights[0].folder
    signals = pl.read_parquet(folder / "signals.parquet")
    tension = 1.0 + 0.5 * np.sin(signals["t"].to_numpy())
    signals.with_columns(pl.Series("ct", tension)).write_parquet(folder / "signals.parquet")
    return system, folder


def test_an_effect_over_a_logged_signal_runs_through_the_trajectory_check(tethered) -> None:
    """The logged tension drives the effect: the trajectories with it differ from the
    nominal ones by what a 0.5-1.5 m/s^2 pull does over 0.5 s."""
    system, folder = tethered
    flight = RecordedFlight.load(system, folder)
    assert np.isfinite(flight.sig[:, system.signal_names.index("ct")]).all()
    doc = divergence(system, [flight], {"tether": {"k": 1.0}}, horizons=(0.5,))
    open_loop = doc["open_loop"]["0.5s"]
    assert open_loop["rms_with_effects"] != open_loop["rms_nominal"]
    # a pull of about 1 N/kg for 0.5 s moves the altitude by about 0.1 m
    assert abs(open_loop["rms_with_effects"] - open_loop["rms_nominal"]) > 0.02


def test_an_effect_over_a_signal_nobody_gives_is_an_error_naming_both(tethered) -> None:
    system, folder = tethered
    signals = pl.read_parquet(folder / "signals.parquet").drop("ct")
    residuals = pl.read_parquet(folder / "residuals.parquet")
    flight = RecordedFlight.from_tables(system, "no-tension", signals, residuals)
    with pytest.raises(InputError, match="effect 'tether' reads the signal 'ct'"):
        divergence(system, [flight], {"tether": {"k": 1.0}}, horizons=(0.5,))


def test_effects_that_make_the_trajectories_worse_are_said_to() -> None:
    from reachaudit.diagnosis import worse_trajectories

    trajectory = {
        "open_loop": {"0.5s": {"rms_nominal": 0.10, "rms_with_effects": 0.04},
                      "5s": {"rms_nominal": 0.20, "rms_with_effects": 0.50}},
        "closed_loop": {"rms_nominal": 0.30, "rms_with_effects": 0.31},
    }  # fmt: skip
    assert worse_trajectories(trajectory) == ["open loop 5s RMS 0.2 -> 0.5"]
    trajectory["closed_loop"]["rms_with_effects"] = 4.5
    assert worse_trajectories(trajectory)[-1] == "closed loop RMS 0.3 -> 4.5"
