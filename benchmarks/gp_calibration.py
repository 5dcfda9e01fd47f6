"""Calibration of the learned GP disturbance models on the bundled simulated flights.

Run: .venv/bin/python benchmarks/gp_calibration.py

For each system: ingest the bundled flights, learn batch 2 (flights 1 and 2) twice, its
hyperparameters searched from scratch and warm-started from batch 1's (as a campaign's
chain does for a batch that is not one of its fresh searches), and on flight 3 (not used
for fitting) report the fraction of valid residuals inside mu +/- 2 sigma and the RMS
of mu against the true unmodelled effect at those states,
computed from the effects and parameters in the sample's truth.json (an evaluation
script may read it; the analysis never does).
"""

from __future__ import annotations

import json
import tempfile
from importlib import resources
from pathlib import Path

import numpy as np
import polars as pl

from reachaudit.pipeline.gp import DisturbanceGP
from reachaudit.pipeline.ingest import ingest_logs
from reachaudit.pipeline.profiles import load_profile
from reachaudit.systems import load_system

SAMPLE = Path(str(resources.files("reachaudit.data") / "sample"))
CASES = {"quadrotor": ("*.mcap", "accel"), "cartpole": ("*.bag", "force")}


def true_effect(system, effects: dict, table: pl.DataFrame, channel: str) -> np.ndarray:
    """The sum of the simulated effects on ``channel`` at the table's states."""
    X = np.ascontiguousarray(table.select(list(system.state_names)).to_numpy())
    U = np.ascontiguousarray(table.select(list(system.control_names)).to_numpy())
    S = np.zeros((len(X), len(system.signal_names)))
    total = np.zeros(len(X))
    for name, params in effects.items():
        effect = system.effect(name)
        if effect.channel_name == channel:
            p = np.array([params[q.name] for q in effect.params])
            total += effect.batch(X, U, U, S, p)
    return total


def main() -> None:
    print(f"{'system':10} {'channel':8} {'start':10} {'N':>5} {'inside 2 sigma':>14} "
          f"{'rms(mu - d_eff)':>16} {'rms d_eff':>10} {'relative':>8}")  # fmt: skip
    for name, (pattern, channel) in CASES.items():
        system = load_system(name)
        truth = json.loads((SAMPLE / name / "truth.json").read_text())
        logs = sorted((SAMPLE / name).glob(pattern))
        with tempfile.TemporaryDirectory() as tmp:
            result = ingest_logs(logs, system, load_profile(name), Path(tmp))
            first, batch = (pl.read_parquet(Path(tmp) / "batches" / f"batch_{k}.parquet")
                            for k in (1, 2))  # fmt: skip
        inputs = list(system.gp_inputs)
        periodic = tuple(bool(system.periodic[system.state_index(n)]) for n in inputs)
        X, y_fit = batch.select(inputs).to_numpy(), batch[f"d_{channel}"].to_numpy()
        before = DisturbanceGP(periodic).fit_hyperparameters(
            first.select(inputs).to_numpy(), first[f"d_{channel}"].to_numpy()
        )
        test = result.flights[2].residuals.filter(pl.col("valid"))
        y = test[f"d_{channel}"].to_numpy()
        effect = true_effect(system, truth["flights"][2]["effects"], test, channel)
        scale = float(np.sqrt(np.mean(effect**2)))
        for start in (None, before.hyper):
            gp = DisturbanceGP(periodic).fit(X, y_fit, start=start)
            mu, sd = gp.predict(test.select(inputs).to_numpy())
            err = float(np.sqrt(np.mean((mu - effect) ** 2)))
            inside = float(np.mean(np.abs(y - mu) <= 2 * sd))
            how = gp.hyper_fit_.start.replace(", ", "+")
            print(f"{name:10} {channel:8} {how:10} {batch.height:5d} {inside:14.3f} {err:16.3f} "
                  f"{scale:10.3f} {err / scale:8.1%}")  # fmt: skip


if __name__ == "__main__":
    main()
