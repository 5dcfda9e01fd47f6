"""``reachaudit learn``: a GP disturbance model and a D(x) table per training batch.

Batch k (flights 1..k, see :mod:`reachaudit.pipeline.batches`) gives, per learned
channel (those whose prior box has width), a :class:`~reachaudit.pipeline.gp.DisturbanceGP`
on the system's GP inputs. Its mean and standard deviation are tabulated on the system's
grid over those inputs: ``D(x) = mu(x) +/- m sigma(x)`` (paper eq. 9). The calibration of
batch k is measured on flight k + 1, which it has not seen.

Writes ``OUT/batch_<k>/gp.npz`` (the fitted models as arrays), ``OUT/batch_<k>/
disturbance.npz`` (CLI.md) and ``OUT/learn.json``; everything atomically.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from .. import __version__
from ..core.errors import InputError
from ..core.executors import Executor, SerialExecutor, every_value, run_stage
from ..core.outputs import write_json, write_npz
from ..core.progress import Reporter
from ..kernels.grid import Grid
from ..systems import System
from .gp import DisturbanceGP, GPError
from .ingest import IngestResult

CHUNK = 50_000


@dataclass(frozen=True)
class LearnSettings:
    """How each batch's GPs are fitted and tabulated; recorded whole in ``learn.json``.

    ``m``: D(x) = mu +/- m sigma. ``restarts``: optimiser restarts per GP. ``seed``: of
    k-means and the restarts (batch k uses seed + k). ``fallback``: where the GP's latent
    standard deviation exceeds this fraction of ``sigma_f`` (it knows nothing there), the
    table holds the prior D0 instead (as ``mu`` = its centre, ``sigma`` = its half-width
    / m); None keeps the paper's plain ``mu +/- m sigma`` everywhere.
    """

    m: float = 2.0
    seed: int = 0
    restarts: int = 2
    fallback: float | None = None

    def as_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return dict(self.__dict__)


@dataclass(frozen=True)
class BatchModel:
    """The GPs of one batch, by channel, and their report."""

    index: int
    models: dict[str, DisturbanceGP]
    report: dict[str, Any]


def calibration(
    models: dict[str, DisturbanceGP], inputs: tuple[str, ...], table: pl.DataFrame, m: float
) -> dict[str, dict[str, float]]:
    """Per channel, on a flight's valid residuals: the fraction inside mu +/- m sigma and
    the RMS of residual minus mu."""
    valid = table.filter(pl.col("valid"))
    X = valid.select(list(inputs)).to_numpy()
    out = {}
    for channel, gp in models.items():
        y = valid[f"d_{channel}"].to_numpy()
        mu, sd = gp.predict(X)
        out[channel] = {
            "samples": len(y),
            "inside_m_sigma": float(np.mean(np.abs(y - mu) <= m * sd)),
            "rms_residual_minus_mu": float(np.sqrt(np.mean((y - mu) ** 2))),
        }
    return out


@dataclass(frozen=True)
class FitTask:
    """One batch to fit: its entry of ``ingest.json``, the folders, the (id, residuals) of
    its last flight and the one that calibrates it, and the fit's settings."""

    system: System
    entry: dict[str, Any]
    ingest_dir: Path
    out: Path
    flights: list[tuple[str, pl.DataFrame]]
    settings: LearnSettings


def _fit_batch(task: FitTask) -> BatchModel:
    """Worker: fit one batch's GPs and write its folder ``out/batch_<k>``."""
    system, entry, ingest_dir, out, flights = (
        task.system, task.entry, task.ingest_dir, task.out, task.flights
    )  # fmt: skip
    m, seed, restarts, fallback = (
        task.settings.m, task.settings.seed, task.settings.restarts, task.settings.fallback
    )  # fmt: skip
    channels = system.learned_channels
    inputs = system.gp_inputs
    periodic = tuple(bool(system.periodic[system.state_index(n)]) for n in inputs)
    grid = Grid.for_system(system).section(inputs)
    points = grid.points()
    order = [fid for fid, _ in flights]
    k = entry["batch"]
    table = pl.read_parquet(ingest_dir / entry["file"])
    X = table.select(list(inputs)).to_numpy()
    models: dict[str, DisturbanceGP] = {}
    arrays: dict[str, np.ndarray] = {}
    report: dict[str, Any] = {"batch": k, "flights": entry["flights"], "channels": {}}
    for channel in channels:
        start = time.perf_counter()
        try:
            gp = DisturbanceGP(periodic, restarts=restarts, seed=seed + k).fit(
                X, table[f"d_{channel}"].to_numpy()
            )
        except GPError as exc:
            report["channels"][channel] = {"error": str(exc)}
            continue
        models[channel] = gp
        arrays |= gp.to_arrays(f"{channel}__")
        mu = np.empty(len(points))
        sd = np.empty(len(points))
        latent = np.empty(len(points))
        for s in range(0, len(points), CHUNK):
            mu[s : s + CHUNK], sd[s : s + CHUNK] = gp.predict(points[s : s + CHUNK])
            latent[s : s + CHUNK] = gp.predict(points[s : s + CHUNK], latent=True)[1]
        unknown = np.zeros(len(points), dtype=bool)
        if fallback is not None:
            sigma_f = np.sqrt(gp.hyperparameters()["sigma_f2"])
            unknown = latent >= fallback * sigma_f
            c = system.channel_index(channel)
            lo, hi = system.d_prior_lo[c], system.d_prior_hi[c]
            mu[unknown], sd[unknown] = 0.5 * (lo + hi), 0.5 * (hi - lo) / m
        arrays[f"{channel}__table_mu"] = mu.reshape(grid.shape)
        arrays[f"{channel}__table_sigma"] = sd.reshape(grid.shape)
        report["channels"][channel] = {
            "samples": gp.n_samples_,
            "method": gp.method_,
            "hyperparameters": gp.hyperparameters(),
            "hyperparameter_samples": gp.hyper_samples_,
            "prior_fallback_fraction": float(unknown.mean()),
            "seconds": round(time.perf_counter() - start, 3),
        }
    last = order.index(entry["flights"][-1])
    if last + 1 < len(flights) and models:
        held_out, held_table = flights[last + 1]
        report["calibration"] = {
            "flight": held_out,
            "m": m,
            "channels": calibration(models, inputs, held_table, m),
        }
    folder = out / f"batch_{k}"
    folder.mkdir(exist_ok=True)
    write_npz(folder / "gp.npz", arrays | {"meta": np.asarray(json.dumps(report))})
    table_arrays: dict[str, np.ndarray] = {
        "grid_min": grid.lo, "grid_max": grid.hi, "shape": np.asarray(grid.shape),
        "dim_names": np.asarray(grid.names), "m": np.asarray(m),
    }  # fmt: skip
    for channel in models:
        table_arrays[f"mu_{channel}"] = arrays[f"{channel}__table_mu"]
        table_arrays[f"sigma_{channel}"] = arrays[f"{channel}__table_sigma"]
    meta = report | {"system": system.name, "reachaudit": __version__}
    write_npz(folder / "disturbance.npz", table_arrays | {"meta": np.asarray(json.dumps(meta))})
    return BatchModel(k, models, report)


def learn_batches(
    system: System,
    batches: list[dict[str, Any]],
    ingest_dir: Path,
    out: Path,
    flights: list[tuple[str, pl.DataFrame]],
    settings: LearnSettings = LearnSettings(),
    executor: Executor | None = None,
    reporter: Reporter | None = None,
) -> list[BatchModel]:
    """Fit the ``batches`` (entries of ``ingest.json``, files in ``ingest_dir``) and write
    each one's files and ``learn.json`` into ``out``.

    ``flights`` are the (id, residual table) of the flights in order, at least each
    batch's last and the one after it (its calibration). The batches are fitted on
    ``executor`` (default: here, in order); a batch that fails raises after the others
    are done.
    """
    out.mkdir(parents=True, exist_ok=True)
    order = [fid for fid, _ in flights]
    tasks = []
    for entry in batches:
        last = order.index(entry["flights"][-1])
        needed = flights[last : last + 2]  # the batch's last flight and the calibrating one
        tasks.append(FitTask(system, entry, ingest_dir, out, needed, settings))
    labels = [f"batch {entry['batch']}" for entry in batches]
    done = run_stage(executor or SerialExecutor(), _fit_batch, tasks, "learn", labels, reporter)
    results = every_value(done, labels, "GP fitting")
    write_json(
        out / "learn.json",
        {
            "reachaudit": __version__,
            "system": system.name,
            "system_digest": system.digest,
            "m": settings.m,
            "fallback": settings.fallback,
            "inputs": list(system.gp_inputs),
            "seed": settings.seed,
            "settings": settings.as_dict(),
            "batches": [r.report for r in results],
        },
    )
    return results


def learn(
    system: System,
    ingested: IngestResult,
    out: Path,
    settings: LearnSettings = LearnSettings(),
    executor: Executor | None = None,
    reporter: Reporter | None = None,
) -> list[BatchModel]:
    """Every batch of an ingest run (its result, not its files re-read) into ``out``."""
    if ingested.folder is None:
        raise InputError("the ingest result names no folder: ingest with ingest_logs")
    return learn_batches(system, ingested.batches, ingested.folder, out,
                         ingested.residual_tables(), settings, executor, reporter)  # fmt: skip
