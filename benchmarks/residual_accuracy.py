"""Accuracy of ingested residuals against the simulator's true disturbance.

Run: .venv/bin/python benchmarks/residual_accuracy.py
Simulates flights (seed 3), writes them as MCAP, ingests them, and compares the valid
residual samples with the true disturbance at the logged times, both as it is and
averaged over each 10 ms sample and passed through the same Gaussian filter the
ingestion chose (what a 100 Hz residual can resolve at best).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import polars as pl

from reachaudit.pipeline.derivatives import filt
from reachaudit.pipeline.ingest import ingest_logs
from reachaudit.pipeline.profiles import load_profile
from reachaudit.replay.campaign import simulate_campaign
from reachaudit.replay.sensors import perfect_sensors
from reachaudit.systems import System, load_system

CASES = [
    ("quadrotor", {"ground_effect": 0.4, "linear_drag": 0.3}, True, 60.0, "accel"),
    ("quadrotor", {"ground_effect": 0.4, "linear_drag": 0.3}, False, 60.0, "accel"),
    ("quadrotor", {"actuator_lag": 0.7}, True, 60.0, "rotor"),
    ("cartpole", {"coulomb_friction": 1.5}, True, 20.0, "force"),
    ("cartpole", {"coulomb_friction": 1.5}, False, 20.0, "force"),
    ("cartpole", {"viscous_friction": 2.0}, True, 20.0, "force"),
]


def measure(
    system: System, effects: dict, perfect: bool, duration: float, channel: str, tmp: Path
) -> tuple[float, float, float]:
    """(RMS error, RMS error against the filtered truth, RMS of the true d)."""
    if perfect:
        system = perfect_sensors(system)
    (rec,) = simulate_campaign(
        system, tmp / "logs", 1, duration, effects, seed=3, noise=not perfect
    )
    (flight,) = ingest_logs([rec.path], system, load_profile(system.name), tmp / "ing").flights
    table = pl.read_parquet(flight.folder / "residuals.parquet")
    t = (flight.start_ns - rec.start_ns) / 1e9 + table["t"].to_numpy()
    j = system.channel_index(channel)
    per_bin = round(0.01 / rec.truth.settings["dt"])
    binned = np.convolve(rec.truth.d[:, j], np.ones(per_bin) / per_bin, mode="same")
    filtered = np.full(table.height, np.nan)
    for seg in flight.report["segments"]:
        m = table["segment"].to_numpy() == seg["segment"]
        sigma = seg["filter_sigma_s"] / 0.01
        filtered[m] = filt(np.interp(t[m], rec.truth.t, binned), sigma, 0.01)
    valid = table["valid"].to_numpy()
    est = table[f"d_{channel}"].to_numpy()[valid]
    true = np.interp(t, rec.truth.t, rec.truth.d[:, j])[valid]
    return (
        float(np.sqrt(np.mean((est - true) ** 2))),
        float(np.sqrt(np.mean((est - filtered[valid]) ** 2))),
        float(np.sqrt(np.mean(true**2))),
    )


def main() -> None:
    print(f"{'system':10} {'effects':38} {'sensors':8} {'ch':6} {'rms err':>9} {'filtered':>9} "
          f"{'rms d':>8} {'err %':>6}")  # fmt: skip
    for name, effects, perfect, duration, channel in CASES:
        with tempfile.TemporaryDirectory() as tmp:
            err, err_f, scale = measure(
                load_system(name), effects, perfect, duration, channel, Path(tmp)
            )
        label = ", ".join(f"{k}={v}" for k, v in effects.items())
        print(
            f"{name:10} {label:38} {'perfect' if perfect else 'noisy':8} {channel:6} "
            f"{err:9.4g} {err_f:9.4g} {scale:8.4g} {100 * err / scale:6.2f}"
        )


if __name__ == "__main__":
    main()
