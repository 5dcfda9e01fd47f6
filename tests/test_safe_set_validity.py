"""A safe set carries its own validity and every consumer checks it: an empty or
unconverged sampled-data kernel W, or one of another system, gives no verdict."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from reachaudit.cli import app
from reachaudit.kernels.grid import Grid
from reachaudit.kernels.safeset import SafeSet
from reachaudit.kernels.sampled import SampledSettings, sampled_kernel
from reachaudit.kernels.solver import DisturbanceBox, SolverSettings, solve
from reachaudit.systems import load_system

QUAD = load_system("quadrotor")
SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample" / "quadrotor"
LOG = sorted(SAMPLE.glob("*.mcap"))[0]
runner = CliRunner()


def _said(res) -> str:
    return " ".join(res.output.split())


def _kernel(shape: tuple[int, ...], accuracy: str = "fast"):
    grid = Grid.for_system(QUAD, shape)
    return grid, solve(QUAD, grid, DisturbanceBox.prior(QUAD),
                       SolverSettings.with_accuracy(accuracy))  # fmt: skip


def _drain(grid: Grid, V: np.ndarray, periods: int) -> float:
    """W's volume fraction after exactly ``periods`` periods of the one-tick game."""
    box = DisturbanceBox.prior(QUAD)
    settings = SampledSettings.for_system(QUAD, max_periods=periods, tol=0.0)
    return sampled_kernel(QUAD, grid, V, box.lo, box.hi, "eno2", settings).volume_fraction


def test_a_settled_w_is_a_fixed_point_and_a_draining_one_is_not_called_converged() -> None:
    """At 21^3 the band residual dips below tol after about 12 periods while W goes on
    draining (its volume falls between 15 and 300 periods): the confirmed test does not
    call it converged. At 31x31x15 the W it calls converged keeps its volume over 300
    more periods (an independent check: the iteration itself, run on)."""
    grid, sol = _kernel((21, 21, 21))
    assert _drain(grid, sol.V, 300) < _drain(grid, sol.V, 15)
    coarse = SafeSet.from_solution(QUAD, sol, sampled=SampledSettings.for_system(QUAD))
    assert not coarse.meta["sampled"]["converged"] or coarse.sampled_volume == 0
    assert "drains" in coarse.problem(QUAD) and "cells" in coarse.problem(QUAD)
    grid, sol = _kernel((31, 31, 15))
    fine = SafeSet.from_solution(QUAD, sol, sampled=SampledSettings.for_system(QUAD))
    assert fine.problem(QUAD) is None
    periods = fine.meta["sampled"]["periods"]
    assert _drain(grid, sol.V, periods + 300) == pytest.approx(fine.sampled_volume, abs=2e-4)


@pytest.fixture(scope="module")
def kept(tmp_path_factory) -> Path:
    """The 21^3 accurate kernel of the report, written only because it was asked for."""
    out = tmp_path_factory.mktemp("kernels") / "coarse.npz"
    args = ["kernel", "--system", "quadrotor", "--grid", "21,21,21", "--accuracy", "accurate"]
    refused = runner.invoke(app, [*args, "--out", str(out)])
    assert refused.exit_code == 2 and not out.exists(), refused.output
    said = _said(refused)
    assert "W" in said and "finer --grid" in said and "--keep-unusable" in said
    kept = runner.invoke(app, [*args, "--out", str(out), "--keep-unusable", "--json"])
    assert kept.exit_code == 0 and out.exists(), kept.output
    doc = json.loads(kept.stdout[kept.stdout.index("{") :])
    assert doc["usable"] is False and "W" in doc["problem"]
    return out


def test_replay_refuses_an_unusable_w(kept: Path, tmp_path: Path) -> None:
    res = runner.invoke(app, ["replay", str(LOG), "--system", "quadrotor", "--safe-set",
                              str(kept), "--plant", "recorded", "--out", str(tmp_path / "r"),
                              "--executor", "serial"])  # fmt: skip
    assert res.exit_code == 2 and "sampled-data kernel W" in _said(res), res.output
    assert not (tmp_path / "r" / "replay.json").exists()


def test_replay_refuses_a_safe_set_of_another_system(tmp_path: Path) -> None:
    """A kernel of quadrotor:experiment2 (another K and D0) replayed as the quadrotor."""
    out = tmp_path / "exp2.npz"
    res = runner.invoke(app, ["kernel", "--system", "quadrotor:experiment2", "--grid",
                              "31,31,15", "--accuracy", "fast", "--out", str(out)])  # fmt: skip
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["replay", str(LOG), "--system", "quadrotor", "--safe-set",
                              str(out), "--plant", "recorded", "--out", str(tmp_path / "r"),
                              "--executor", "serial"])  # fmt: skip
    said = _said(res)
    assert res.exit_code == 2 and "computed for the system quadrotor:experiment2" in said, said
    ok = runner.invoke(app, ["replay", str(LOG), "--system", "quadrotor:experiment2",
                             "--safe-set", str(out), "--plant", "recorded", "--out",
                             str(tmp_path / "r2"), "--executor", "serial"])  # fmt: skip
    assert ok.exit_code in (0, 1), ok.output
    doc = json.loads((tmp_path / "r2" / "replay.json").read_text())
    assert doc["kernel"]["W"]["converged"] and doc["kernel"]["W"]["volume_fraction"] > 0


def test_an_audit_gives_no_supervised_verdict_from_an_unusable_w(tmp_path: Path) -> None:
    """The report's audit on 21^3 with the accurate preset: the flight is listed as not
    replayed and why, summary.json shows W's figures, the exit code is not 0."""
    out = tmp_path / "audit"
    res = runner.invoke(app, ["audit", str(LOG), "--grid", "21,21,21", "--accuracy",
                              "accurate", "--out", str(out), "--executor", "serial"])  # fmt: skip
    assert res.exit_code == 2, res.output
    summary = json.loads((out / "summary.json").read_text())
    (kernel, *_) = summary["kernels"]
    assert kernel["usable"] is False and "W" in kernel["problem"]
    assert kernel["W"]["converged"] is False or kernel["W"]["volume_fraction"] == 0
    for per in summary["flights"].values():
        assert set(per) <= {"recorded"}
    assert any("not replayed under Omega_0" in f["error"] for f in summary["failures"])
