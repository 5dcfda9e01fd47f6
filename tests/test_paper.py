"""The paper's quadrotor experiments, simulated end to end (section V-B, Figs. 3-5)."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from reachaudit.cli import app


@pytest.fixture(scope="module")
def fig5(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("fig5")
    res = CliRunner().invoke(app, ["paper", "fig5", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert (out / "fig5.png").stat().st_size > 10_000 and (out / "fig5.pdf").exists()
    return json.loads((out / "fig5.json").read_text())


def test_fig5_standard_collides_and_validated_does_not(fig5: dict) -> None:
    """A prior 10x too small: the standard supervisor trusts it and hits the floor; the
    validated one sees the measured disturbance outside D0 and retracts."""
    assert fig5["standard"]["collisions"] >= 1
    # a collision at the floor, K's lower edge, is also an exit from K; each names its cause
    assert fig5["standard"]["violations"] >= fig5["standard"]["collisions"]
    assert {e["cause"] for e in fig5["standard"]["events"]} == {"disturbance_outside_D"}
    assert all("accel" in e["detail"] for e in fig5["standard"]["events"])
    assert fig5["validated"]["collisions"] == 0 and fig5["validated"]["violations"] == 0
    assert fig5["validated"]["contractions"] >= 1 and fig5["validated"]["final_V_L"] > 0
    assert fig5["standard"]["contractions"] == 0
    assert fig5["rule"] == "sampled" and fig5["task"]["dash_max"] < 2.8


def test_experiment2_task_stays_inside_K() -> None:
    """Fig. 5's reference does not itself try to leave K = [0.2, 2.8] m (the paper's)."""
    import numpy as np

    from reachaudit.replay.controllers import AltitudeTracking
    from reachaudit.systems import load_system

    q = load_system("quadrotor:experiment2")
    for seed in range(5):
        task = AltitudeTracking(q, q.simulator["gains"], np.random.default_rng(seed), 60.0)
        ref = np.array([task.reference(t)["ref"] for t in np.arange(0, 60, 0.05)])
        assert ref.min() >= 0.3 - 1e-9 and ref.max() <= 2.6 + 1e-9


@pytest.fixture(scope="module")
def fig34(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("fig34")
    res = CliRunner().invoke(app, ["paper", "fig4", "--out", str(out)])
    assert res.exit_code == 0, res.output
    for name in ("fig3.png", "fig3.pdf", "fig4.png", "fig4.pdf", "omega1.npz"):
        assert (out / name).exists(), name
    return json.loads((out / "fig4.json").read_text())


def test_fig4_kernels_grow_with_data_and_omega2_lies_inside_omega1(fig34: dict) -> None:
    vol = fig34["volume_fraction"]
    assert vol["omega0"] < vol["omega2"] and vol["omega0"] < vol["omega1"]
    assert fig34["omega0_inside_omega2"] >= 0.999
    assert fig34["omega2_inside_omega1"] >= 0.98  # up to the grid's resolution
    assert vol["omega1_contracted"] <= vol["omega1"]


def test_fig3_run2_contracts_and_stays_in_K(fig34: dict) -> None:
    run1, run2 = fig34["runs"]["run1"], fig34["runs"]["run2"]
    assert run1["violations"] == 0 and run1["collisions"] == 0
    assert run2["violations"] == 0 and run2["collisions"] == 0
    assert run2["contractions"] >= 1
