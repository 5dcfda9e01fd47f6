"""reachaudit learn: batches of GP models, D(x) tables, calibration, and Fig. 4."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from reachaudit.cli import app
from reachaudit.kernels.grid import Grid
from reachaudit.kernels.solver import DisturbanceBox, SolverSettings, solve
from reachaudit.pipeline.gp import DisturbanceGP
from reachaudit.systems import load_system

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample" / "quadrotor"


@pytest.fixture(scope="module")
def learned(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("learned")
    logs = [str(p) for p in sorted(SAMPLE.glob("*.mcap"))[:2]]
    result = CliRunner().invoke(app, ["learn", *logs, "--out", str(out), "--restarts", "1"])
    assert result.exit_code == 0, result.output
    return out


def test_learn_writes_gp_tables_and_calibration(learned: Path) -> None:
    doc = json.loads((learned / "learn.json").read_text())
    first, second = doc["batches"]
    assert first["flights"] == ["quadrotor_s7_f001"] and len(second["flights"]) == 2
    cal = first["calibration"]
    assert cal["flight"] == "quadrotor_s7_f002"
    # the held-out flight's residuals inside mu +/- 2 sigma: the issue asks for 90-98%
    assert 0.90 <= cal["channels"]["accel"]["inside_m_sigma"] <= 0.98
    assert "calibration" not in second  # no later flight to hold out
    with np.load(learned / "batch_1" / "disturbance.npz", allow_pickle=False) as f:
        assert list(f["dim_names"]) == ["z", "vz"] and f["mu_accel"].shape == (41, 41)
        assert float(f["m"]) == 2.0 and np.all(f["sigma_accel"] > 0)
        assert "rotor" not in {k.split("_", 1)[1] for k in f.files if k.startswith("mu_")}


def test_learn_calibrates_each_batch_on_the_flights_after_it(tmp_path: Path) -> None:
    """Three flights: batch 1 is calibrated on flights 2 and 3, batch 2 on flight 3,
    batch 3 on none; at coverage 0.5 (one flight suffices) the per-sample bound writes
    each channel's multiplier into the table (the whole-flight one is written by
    tests/test_calibrated_campaign.py); the report and --json say which bound each batch
    holds, and the whole-flight multiplier of two flights at 0.5 is the larger score."""
    logs = [str(p) for p in sorted(SAMPLE.glob("*.mcap"))]
    args = ["--restarts", "1", "--coverage", "0.5", "--bound", "per-sample", "--json"]
    res = CliRunner().invoke(app, ["learn", *logs, "--out", str(tmp_path), *args])
    assert res.exit_code == 0, res.output
    said = json.loads(res.stdout[res.stdout.index("{") :])["batches"]
    first, second, third = json.loads((tmp_path / "learn.json").read_text())["batches"]
    doc = first["conformal"]
    assert doc["flights"] == ["quadrotor_s7_f002", "quadrotor_s7_f003"]
    assert second["conformal"]["flights"] == ["quadrotor_s7_f003"]
    assert "conformal" not in third and third["bound"] == "fixed"
    assert said[0]["bound"] == first["bound"] == "per-sample"
    with np.load(tmp_path / "batch_1" / "disturbance.npz", allow_pickle=False) as f:
        m = float(f["m_accel"])
    assert m == doc["channels"]["accel"]["multiplier"] != 2.0
    assert doc["channels"]["accel"]["held_out"]["flights"] == 2
    assert doc["whole_flight_multiplier"] == max(doc["whole_flight_scores"])
    assert "bound per-sample" in res.output


def test_a_later_flight_without_a_finite_residual_is_left_out_and_named(
    learned: Path, tmp_path: Path
) -> None:
    import polars as pl

    from reachaudit.pipeline.learn import LearnSettings, learn_batches

    doc = json.loads((learned / "ingest" / "ingest.json").read_text())
    ids = [f["flight_id"] for f in doc["flights"]]
    flights = [(i, pl.read_parquet(learned / "ingest" / i / "residuals.parquet")) for i in ids]
    broken = flights[1][1].with_columns(pl.lit(float("nan")).alias("d_accel"))
    settings = LearnSettings(restarts=0, coverage=0.5, bound="per-sample")
    (model,) = learn_batches(load_system("quadrotor"), doc["batches"]["list"][:1],
                             learned / "ingest", tmp_path, [flights[0], (ids[1], broken)],
                             settings)  # fmt: skip
    assert model.report["calibration_left_out"] == [ids[1]]
    assert "conformal" not in model.report and model.report["bound"] == "fixed"


def test_saved_gp_predicts_what_the_fitted_one_did(learned: Path) -> None:
    with np.load(learned / "batch_1" / "gp.npz", allow_pickle=False) as f:
        arrays = dict(f)
    gp = DisturbanceGP.from_arrays(arrays, "accel__")
    with np.load(learned / "batch_1" / "disturbance.npz", allow_pickle=False) as f:
        mu_table, sd_table = f["mu_accel"], f["sigma_accel"]
        lo, hi = f["grid_min"], f["grid_max"]
    z = np.linspace(lo[0], hi[0], 41)[7]
    vz = np.linspace(lo[1], hi[1], 41)[22]
    mu, sd = gp.predict(np.array([[z, vz]]))
    assert mu[0] == pytest.approx(mu_table[7, 22]) and sd[0] == pytest.approx(sd_table[7, 22])


def test_learned_disturbance_grows_the_kernel_as_in_fig4(learned: Path) -> None:
    """The data show a disturbance far smaller than the conservative prior +/-2 m/s^2,
    so the kernel under D = mu +/- 2 sigma is larger than the prior's (paper Fig. 4)."""
    q = load_system("quadrotor")
    grid = Grid.for_system(q, (31, 31, 21))
    fast = SolverSettings.with_accuracy("fast")
    prior = solve(q, grid, settings=fast)
    box = DisturbanceBox.from_table(learned / "batch_2" / "disturbance.npz", q, grid)
    omega = solve(q, grid, box, fast)
    assert prior.converged and omega.converged
    assert omega.volume_fraction > 1.2 * prior.volume_fraction
    assert np.all((prior.V >= 0) <= (omega.V >= 0))  # it contains the prior's kernel


def test_prior_fallback_where_the_gp_knows_nothing(tmp_path) -> None:
    """With --fallback 0.5 the table holds D0 exactly where the saved GP's latent sigma
    is at least half of sigma_f. (On this flight the GP's latent sigma reaches at most
    0.67 sigma_f over the table, so the usual 0.9 would leave it untouched.)"""
    logs = [str(sorted(SAMPLE.glob("*.mcap"))[0])]
    out = tmp_path / "fb"
    args = ["learn", *logs, "--out", str(out), "--restarts", "0", "--fallback", "0.5"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    doc = json.loads((out / "learn.json").read_text())
    assert doc["settings"] == {"m": 2.0, "seed": 0, "restarts": 0, "fallback": 0.5,
                               "warm_start": True, "coverage": 0.95, "bound": "fixed"}  # fmt: skip
    share = doc["batches"][0]["channels"]["accel"]["prior_fallback_fraction"]
    assert 0.0 < share < 0.2
    with np.load(out / "batch_1" / "gp.npz", allow_pickle=False) as f:
        gp = DisturbanceGP.from_arrays(dict(f), "accel__")
    with np.load(out / "batch_1" / "disturbance.npz", allow_pickle=False) as f:
        mu, sigma, m = f["mu_accel"], f["sigma_accel"], float(f["m"])
        lo, hi, shape = f["grid_min"], f["grid_max"], tuple(f["shape"])
    Z, VZ = np.meshgrid(
        *(np.linspace(a, b, n) for a, b, n in zip(lo, hi, shape, strict=True)), indexing="ij"
    )
    _, latent = gp.predict(np.c_[Z.ravel(), VZ.ravel()], latent=True)
    unknown = (latent >= 0.5 * np.sqrt(gp.signal_var_) * gp.y_scale_).reshape(shape)
    assert np.array_equal(np.isclose(mu, 0.0) & np.isclose(sigma, 2.0 / m), unknown)
