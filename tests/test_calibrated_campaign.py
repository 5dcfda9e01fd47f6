"""The conformal calibration (reachaudit.pipeline.conformal, learn's ``--bound``) checked
on simulated campaigns where it can fail: turbulence, battery sag (an effect outside the
GP's inputs z, vz) and ground effect, logs read back through ingestion. Batch 1's GP
(flight 1) is calibrated on the next flights and judged on flights that neither the fit
nor the calibration saw:

* per sample: the mean fraction of a new flight's samples inside the calibrated D(x) is
  at least the coverage, less its sampling tolerance; a multiplier taken from the
  training flight's own residuals (what an uncalibrated bound does) misses it, so the
  check can fail;
* whole flights: the stated probability that a new flight stays in K is not above the
  frequency with which new flights, flown again on the true plant (fresh turbulence)
  under both supervisors on the calibrated safe set, stayed in K, nor above the
  frequency with which they stayed inside D(x) throughout (one-sided binomial test at 1%).

A 20-flight campaign of 30 s flights runs by default; the 100-flight one of 60 s flights
is opt-in (``-m slow``, about two minutes)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from scipy.stats import binom
from typer.testing import CliRunner

from reachaudit.cli import app
from reachaudit.pipeline.learn import LearnSettings, calibration_scores, learn_batches
from reachaudit.replay.guarantee import probability_in_k
from reachaudit.systems import load_system
from reachaudit.systems.tables import DisturbanceTable

runner = CliRunner()
EFFECTS = ["--effect", "battery_sag=1.5", "--effect", "ground_effect=0.4"]


def _ok(args: list[str]) -> None:
    res = runner.invoke(app, args)
    assert res.exit_code in (0, 1), res.output  # 1: a recorded flight left K, as meant


def _campaign(root: Path, flights: int, calibrating: int, coverage: float, duration: float) -> dict:
    """Simulate ``flights`` of ``duration`` s, ingest, fit batch 1 and calibrate it on the
    next ``calibrating`` flights with both calibrated bounds; judge it on the rest."""
    logs, ingest = root / "logs", root / "ingest"
    _ok(["simulate", "--system", "quadrotor", "--flights", str(flights), *EFFECTS,
         "--duration", str(duration), "--seed", "3", "--out", str(logs)])  # fmt: skip
    files = sorted(logs.glob("*.mcap"))
    _ok(["ingest", *map(str, files), "--system", "quadrotor", "--out", str(ingest)])
    system = load_system("quadrotor")
    doc = json.loads((ingest / "ingest.json").read_text())
    ids = [f["flight_id"] for f in doc["flights"]]
    residuals = [(i, pl.read_parquet(ingest / i / "residuals.parquet")) for i in ids]
    seen, new = residuals[: 1 + calibrating], residuals[1 + calibrating :]
    out: dict = {"new": [i for i, _ in new], "files": files[1 + calibrating :]}
    for bound in ("per-sample", "whole-flight"):
        settings = LearnSettings(restarts=1, coverage=coverage, bound=bound)
        batch_1 = doc["batches"]["list"][:1]
        (model,) = learn_batches(system, batch_1, ingest, root / bound, seen, settings)
        assert model.report["bound"] == bound, model.report["bound"]
        table_path = root / bound / "batch_1" / "disturbance.npz"
        table = DisturbanceTable.load(table_path, system)
        periods = calibration_scores(system, table, new, 1.0 / system.rates["cmd"])
        out[bound] = {"report": model.report, "table": table_path, "m": float(table.m[0]),
                      "samples": calibration_scores(system, table, new)["accel"],
                      "periods": periods["accel"]}  # fmt: skip
    train = DisturbanceTable.load(out["per-sample"]["table"], system)
    own = calibration_scores(system, train, residuals[:1])["accel"][0]
    out["training_quantile"] = float(np.quantile(own, coverage))
    return out


def _not_above(p: float, stayed: int, n: int) -> bool:
    """Whether ``stayed`` of ``n`` is consistent with a probability of at least ``p``
    (one-sided binomial test at 1%)."""
    return bool(binom.cdf(stayed, n, p) >= 0.01)


def _check(root: Path, flights: int, calibrating: int, coverage: float, duration: float) -> dict:
    c = _campaign(root, flights, calibrating, coverage, duration)
    ps = c["per-sample"]
    F = np.array([np.mean(z <= ps["m"]) for z in ps["samples"]])
    tolerance = 3 * F.std(ddof=1) / math.sqrt(len(F))
    assert F.mean() >= coverage - tolerance, (F.mean(), tolerance, ps["m"])
    naive = np.array([np.mean(z <= c["training_quantile"]) for z in ps["samples"]])
    assert naive.mean() < coverage - tolerance, naive.mean()  # the check can fail

    wf = c["whole-flight"]
    p, _ = probability_in_k("a new flight", wf["report"])
    assert p is not None and p >= coverage
    inside = sum(bool(np.max(z) <= wf["m"]) for z in wf["periods"])
    assert _not_above(p, inside, len(wf["periods"])), (p, inside, len(wf["periods"]))
    kernel = root / "omega_wf.npz"
    _ok(["kernel", "--system", "quadrotor", "--disturbance", str(wf["table"]), "--accuracy",
         "fast", "--out", str(kernel)])  # fmt: skip
    replay = root / "replay"
    truth = root / "logs" / "truth.json"
    _ok(["replay", *map(str, c["files"]), "--system", "quadrotor", "--safe-set", str(kernel),
         "--disturbance", str(wf["table"]), "--plant", "truth", "--truth", str(truth),
         "--out", str(replay), "--executor", "serial"])  # fmt: skip
    runs = json.loads((replay / "replay.json").read_text())["flights"]
    stayed = sum(all(runs[f][s]["violations"] == 0 and runs[f][s]["collisions"] == 0
                     for s in ("standard", "validated")) for f in c["new"])  # fmt: skip
    assert _not_above(p, stayed, len(c["new"])), (p, stayed, len(c["new"]))
    return {"per_sample_m": ps["m"], "mean_inside": F.mean(), "naive": naive.mean(),
            "whole_flight_m": wf["m"], "p": p, "inside_throughout": inside,
            "stayed_in_K": stayed, "new_flights": len(c["new"])}  # fmt: skip


def test_twenty_flights_are_covered_as_stated(tmp_path: Path) -> None:
    # 30 s flights (half the paper's: half the time): measured per-sample m 3.91 (10
    # calibration flights at 0.9), 99.0% of a new flight's samples inside against 58% at
    # the training flight's own 0.9 quantile (one 30 s flight covers less of the
    # envelope than one of 60 s, where they were 2.72, 98.6% and 80%); whole-flight m
    # 6.68, stated p 0.909: 9 of 9 new flights inside throughout, 9 of 9 flown again on
    # the true plant stayed in K
    print(_check(tmp_path, 20, 10, 0.9, 30.0))


@pytest.mark.slow
def test_a_hundred_flights_are_covered_as_stated(tmp_path: Path) -> None:
    # measured: per-sample m 2.45 (40 calibration flights at 0.95), 96.7% inside against
    # 86% at the training flight's own quantile; whole-flight m 4.51, stated p 0.951: 55
    # of 59 new flights inside throughout, 59 of 59 stayed in K (153 s)
    print(_check(tmp_path, 100, 40, 0.95, 60.0))
