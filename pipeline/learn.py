"""``reachaudit learn``: a GP disturbance model and a D(x) table per training batch.

Batch k (flights 1..k, see :mod:`reachaudit.pipeline.batches`) gives, per learned
channel (those whose prior box has width), a :class:`~reachaudit.pipeline.gp.DisturbanceGP`
on the system's GP inputs. Its mean and standard deviation are tabulated on the system's
grid over those inputs: ``D(x) = mu(x) +/- m sigma(x)`` (paper eq. 9). Batch k is then
calibrated on the flights after it, which it has not seen (:func:`calibrate`): on flight
k + 1 at the fixed m, and by conformal calibration over all of them
(:mod:`reachaudit.pipeline.conformal`), which can set the table's multipliers.

The hyperparameters of batch k start from batch k - 1's (``warm_start``), a search from
scratch following only where the likelihood says the warm optimum may be wrong
(:meth:`~reachaudit.pipeline.gp.DisturbanceGP.fit_hyperparameters`) and in the batches
of :func:`fresh_searches` (the first, then each time the data have doubled). That makes the
hyperparameters a chain, found batch after batch in this process (each search a few
likelihood evaluations); the posteriors and tables then run on the executor. With
``warm_start=False`` every batch searches from scratch, on the executor.

Writes ``OUT/batch_<k>/gp.npz`` (the fitted models as arrays), ``OUT/batch_<k>/
disturbance.npz`` (CLI.md) and ``OUT/learn.json``; everything atomically.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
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
from ..systems.tables import DisturbanceTable
from . import conformal
from .gp import DisturbanceGP, GPError, HyperparameterFit, Hyperparameters
from .ingest import IngestResult


@dataclass(frozen=True)
class LearnSettings:
    """How each batch's GPs are fitted and tabulated; recorded whole in ``learn.json``.

    ``m``: D(x) = mu +/- m sigma. ``restarts``: optimiser restarts of a search from
    scratch. ``seed``: of k-means and the restarts (batch k uses seed + k).
    ``warm_start``: each batch's hyperparameter search starts from the previous batch's
    (see the module's docstring). ``fallback``: where the GP's latent
    standard deviation exceeds this fraction of ``sigma_f`` (it knows nothing there), the
    table holds the prior D0 instead (as ``mu`` = its centre, ``sigma`` = its half-width
    / m); None keeps the paper's plain ``mu +/- m sigma`` everywhere. ``coverage``: the
    level of the conformal calibration (:mod:`reachaudit.pipeline.conformal`) each batch
    reports on the flights after it. ``bound``: the multiplier its table holds: ``fixed``
    (``m``, the paper's), ``per-sample`` (each channel's calibrated multiplier: a new
    flight's expected fraction of samples inside is at least ``coverage``) or
    ``whole-flight`` (one multiplier: a new flight stays inside throughout with
    probability at least ``coverage``); a batch with too few later flights to calibrate
    keeps ``m`` and says so.
    """

    m: float = 2.0
    seed: int = 0
    restarts: int = 2
    fallback: float | None = None
    warm_start: bool = True
    coverage: float = 0.95
    bound: str = "fixed"

    def __post_init__(self) -> None:
        if self.bound not in BOUNDS:
            raise InputError(f"bound {self.bound!r}: use one of {', '.join(BOUNDS)}")
        if not 0.0 < self.coverage < 1.0:
            raise InputError(f"coverage {self.coverage}: give a number between 0 and 1")

    def as_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return dict(self.__dict__)


#: The multipliers a table may hold (:class:`LearnSettings`).
BOUNDS = ("fixed", "per-sample", "whole-flight")


@dataclass(frozen=True)
class BatchModel:
    """The GPs of one batch, by channel, and their report."""

    index: int
    models: dict[str, DisturbanceGP]
    report: dict[str, Any]


def calibration(
    system: System, table: DisturbanceTable, residuals: pl.DataFrame
) -> dict[str, dict[str, float]]:
    """Per table channel, on a flight's valid residuals: the fraction inside the table's
    ``mu +/- m sigma`` and the RMS of residual minus mu."""
    valid = residuals.filter(pl.col("valid"))
    mu, sigma = table.at_many(_states(system, valid))
    out = {}
    for j, channel in enumerate(table.channels):
        y = valid[f"d_{channel}"].to_numpy()
        out[channel] = {
            "samples": len(y),
            "inside_m_sigma": float(np.mean(np.abs(y - mu[:, j]) <= table.m[j] * sigma[:, j])),
            "rms_residual_minus_mu": float(np.sqrt(np.mean((y - mu[:, j]) ** 2))),
        }
    return out


def _states(system: System, rows: pl.DataFrame) -> np.ndarray:
    """States (n, nx) with the GP inputs filled from ``rows`` (what a table reads)."""
    X = np.zeros((len(rows), system.nx))
    for name in system.gp_inputs:
        X[:, system.state_index(name)] = rows[name].to_numpy()
    return X


def _usable(system: System, channels: tuple[str, ...]) -> pl.Expr:
    """The residual rows a calibration scores: valid, with finite GP inputs and
    residuals on ``channels``."""
    columns = [*system.gp_inputs, *(f"d_{c}" for c in channels)]
    return pl.col("valid") & pl.all_horizontal(pl.col(columns).is_finite())


def calibration_scores(
    system: System,
    table: DisturbanceTable,
    flights: list[tuple[str, pl.DataFrame]],
    period: float | None = None,
) -> dict[str, list[np.ndarray]]:
    """Per table channel, each flight's scores ``|d - mu(x)| / sigma(x)`` (n_j,) on its
    valid residuals, against the table as kernels and supervisors read it; with a
    ``period`` [s], of the residuals and states averaged over each control period of
    each segment (the disturbance as the sampled supervisor meets it, held over a
    period; averaging also takes out most of the differentiation noise)."""
    out: dict[str, list[np.ndarray]] = {c: [] for c in table.channels}
    columns = [*system.gp_inputs, *(f"d_{c}" for c in table.channels)]
    usable = _usable(system, table.channels)
    for _, residuals in flights:
        valid = residuals.filter(usable)
        if period is not None and len(valid):
            tick = ((pl.col("t") - pl.col("t").min().over("segment")) / period).floor()
            valid = (valid.with_columns(tick.alias("_tick"))
                     .group_by("segment", "_tick", maintain_order=True)
                     .agg(pl.col(columns).mean()))  # fmt: skip
        mu, sigma = table.at_many(_states(system, valid))
        for j, channel in enumerate(table.channels):
            d = valid[f"d_{channel}"].to_numpy()
            out[channel].append(conformal.scores(d, mu[:, j], np.maximum(sigma[:, j], 1e-12)))
    return out


def conformal_report(
    by_channel: dict[str, list[np.ndarray]],
    by_period: dict[str, list[np.ndarray]],
    ids: list[str],
    m: float,
    coverage: float,
) -> dict[str, Any]:
    """What the J flights after a batch say of its table (:mod:`~reachaudit.pipeline.
    conformal`), from the scores of their samples and of their control periods
    (:func:`calibration_scores`): per channel the calibrated per-sample multiplier (None
    with fewer than :func:`~reachaudit.pipeline.conformal.least_flights`), its held-out
    coverage (each flight judged by the multiplier of the others) and the coverage at the
    fixed ``m``, each with its interval; over all channels and control periods, the
    whole-flight scores (in the order of ``ids``), multiplier and the probability that a
    new flight stays inside at ``m`` throughout. Every flight needs at least one score
    (:func:`calibrate` leaves out those without)."""
    J, need = len(ids), conformal.least_flights(coverage)
    channels: dict[str, Any] = {}
    for channel, by_flight in by_channel.items():
        mult = conformal.flight_multiplier(by_flight, coverage)
        held = None
        if need < J:  # each flight judged by the J - 1 others
            inside = [z <= conformal.flight_multiplier(by_flight[:i] + by_flight[i + 1 :],
                                                       coverage)
                      for i, z in enumerate(by_flight)]  # fmt: skip
            held = conformal.coverage(inside).as_dict()
        channels[channel] = {
            "multiplier": None if math.isinf(mult) else round(mult, 4),
            "held_out": held,
            "at_m": conformal.coverage([z <= m for z in by_flight]).as_dict(),
        }
    joint = [np.max(np.stack([by_period[c][j] for c in by_period]), axis=0) for j in range(J)]
    whole = conformal.whole_flight_scores(joint)
    wmult = conformal.whole_flight_multiplier(whole, coverage)
    return {
        "coverage": coverage,
        "m": m,
        "flights": ids,
        "least_flights": need,
        "channels": channels,
        "whole_flight_scores": [round(float(v), 4) for v in whole],
        "whole_flight_multiplier": None if math.isinf(wmult) else round(wmult, 4),
        "probability_inside_at_m": round(conformal.probability_inside(whole, m), 4),
    }


def _multipliers(doc: dict[str, Any], bound: str, m: float) -> tuple[dict[str, float], str]:
    """The multiplier per channel that a batch's table holds under ``bound``, and why
    (from its :func:`conformal_report`)."""
    channels = doc["channels"]
    if bound == "per-sample" and all(c["multiplier"] is not None for c in channels.values()):
        return {c: v["multiplier"] for c, v in channels.items()}, "per-sample"
    if bound == "whole-flight" and doc["whole_flight_multiplier"] is not None:
        return {c: doc["whole_flight_multiplier"] for c in channels}, "whole-flight"
    if bound == "fixed":
        return {c: m for c in channels}, "fixed"
    J = len(doc["flights"])
    return {c: m for c in channels}, (
        f"fixed: {J} later flight{'s' * (J != 1)}, a {bound} calibration at coverage "
        f"{doc['coverage']:g} needs {doc['least_flights']}"
    )


#: One batch's hyperparameters by channel: the search's record, or why it failed.
BatchHyper = dict[str, HyperparameterFit | str]


def _gp(system: System, k: int, settings: LearnSettings) -> DisturbanceGP:
    """Batch k's unfitted GP on the system's GP inputs."""
    periodic = tuple(bool(system.periodic[system.state_index(n)]) for n in system.gp_inputs)
    return DisturbanceGP(periodic, restarts=settings.restarts, seed=settings.seed + k)


def batch_hyperparameters(
    system: System,
    table: pl.DataFrame,
    k: int,
    settings: LearnSettings,
    start: dict[str, Hyperparameters],
) -> BatchHyper:
    """Batch k's hyperparameters for each learned channel of its residual ``table``,
    warm from ``start`` where it has the channel."""
    X = table.select(list(system.gp_inputs)).to_numpy()
    out: BatchHyper = {}
    for channel in system.learned_channels:
        try:
            out[channel] = _gp(system, k, settings).fit_hyperparameters(
                X, table[f"d_{channel}"].to_numpy(), start.get(channel)
            )
        except GPError as exc:
            out[channel] = str(exc)
    return out


def next_start(start: dict[str, Hyperparameters], hyper: BatchHyper) -> dict[str, Hyperparameters]:
    """The chain's state after a batch: its hyperparameters where it found them."""
    found = {c: f.hyper for c, f in hyper.items() if isinstance(f, HyperparameterFit)}
    return start | found


def cached_hyper(report: dict[str, Any]) -> BatchHyper:
    """A batch's hyperparameter records back from its report (``learn.json``)."""
    out: BatchHyper = {}
    for channel, doc in report["channels"].items():
        if "error" in doc:
            out[channel] = doc["error"]
            continue
        rec = doc["hyperparameter_search"]
        out[channel] = HyperparameterFit(
            Hyperparameters.from_dict(rec["hyperparameters"]), rec["log_marginal_likelihood"],
            doc["hyperparameter_samples"], rec["start"], rec["evaluations"],
            rec.get("likelihood_ratio"), rec.get("critical"),
        )  # fmt: skip
    return out


def fresh_searches(batches: list[dict[str, Any]]) -> list[bool]:
    """Which batches search their hyperparameters from scratch in a warm-started chain:
    the first, and each that shares at most half its flights with the last batch that
    did (cumulative batches: 1, 2, 4, 8, ...; sliding ones: every half window).

    A warm start follows the optimum it starts in; a mode that the data only later
    favour (a signal emerging from what looked like noise) is found by these searches,
    at most a doubling of the data late. Their number grows with the logarithm of a
    cumulative campaign's length, so the cost per flight does not grow.
    """
    out, last = [], set()
    for entry in batches:
        flights = set(entry["flights"])
        fresh = 2 * len(flights & last) <= len(flights)
        out.append(fresh)
        last = flights if fresh else last
    return out


def hyperparameter_chain(
    system: System,
    batches: list[dict[str, Any]],
    ingest_dir: Path,
    settings: LearnSettings,
    reporter: Reporter | None = None,
    known: Callable[[int], BatchHyper | None] = lambda i: None,
) -> list[BatchHyper]:
    """Every batch's hyperparameters, each search warm from the batch before's except
    those of :func:`fresh_searches`, in this process and in order (the progress stage
    ``hyperparameters``). ``known(i)`` gives batch ``i``'s where they were found before
    (a cache), else None."""
    reporter = reporter or Reporter()
    reporter.start("hyperparameters", len(batches))
    out: list[BatchHyper] = []
    start: dict[str, Hyperparameters] = {}
    for i, (entry, fresh) in enumerate(zip(batches, fresh_searches(batches), strict=True)):
        hyper = known(i)
        if hyper is None:
            table = pl.read_parquet(ingest_dir / entry["file"])
            hyper = batch_hyperparameters(system, table, entry["batch"], settings,
                                          {} if fresh else start)  # fmt: skip
        out.append(hyper)
        start = next_start(start, hyper)
        reporter.advance("hyperparameters", f"batch {entry['batch']}", True)
    reporter.finish("hyperparameters")
    return out


@dataclass(frozen=True)
class FitTask:
    """One batch to fit: its entry of ``ingest.json``, the folders, the fit's settings,
    and its hyperparameters where the chain found them (None: search from scratch
    here)."""

    system: System
    entry: dict[str, Any]
    ingest_dir: Path
    out: Path
    settings: LearnSettings
    hyper: BatchHyper | None = None


def _fit_batch(task: FitTask) -> BatchModel:
    """Worker: fit one batch's GPs and write its folder ``out/batch_<k>``."""
    system, entry, ingest_dir, out = task.system, task.entry, task.ingest_dir, task.out
    m, fallback = task.settings.m, task.settings.fallback
    channels = system.learned_channels
    inputs = system.gp_inputs
    grid = Grid.for_system(system).section(inputs)
    points = grid.points()
    k = entry["batch"]
    table = pl.read_parquet(ingest_dir / entry["file"])
    X = table.select(list(inputs)).to_numpy()
    models: dict[str, DisturbanceGP] = {}
    arrays: dict[str, np.ndarray] = {}
    report: dict[str, Any] = {"batch": k, "flights": entry["flights"], "channels": {}}
    for channel in channels:
        start = time.perf_counter()
        y = table[f"d_{channel}"].to_numpy()
        hyper = None if task.hyper is None else task.hyper[channel]
        try:
            if isinstance(hyper, str):
                raise GPError(hyper)
            gp = (_gp(system, k, task.settings).fit(X, y) if hyper is None
                  else _gp(system, k, task.settings).fit_posterior(X, y, hyper))  # fmt: skip
        except GPError as exc:
            report["channels"][channel] = {"error": str(exc)}
            continue
        models[channel] = gp
        arrays |= gp.to_arrays(f"{channel}__")
        mu, latent = gp.predict(points, latent=True)
        sd = gp.measurement_std(latent)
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
            "hyperparameter_search": gp.hyper_fit_.report()
            | {"hyperparameters": gp.hyper_fit_.hyper.as_dict()},
            "prior_fallback_fraction": float(unknown.mean()),
            "seconds": round(time.perf_counter() - start, 3),
        }
    table_arrays: dict[str, np.ndarray] = {
        "grid_min": grid.lo, "grid_max": grid.hi, "shape": np.asarray(grid.shape),
        "dim_names": np.asarray(grid.names), "m": np.asarray(m),
    }  # fmt: skip
    for channel in models:
        table_arrays[f"mu_{channel}"] = arrays[f"{channel}__table_mu"]
        table_arrays[f"sigma_{channel}"] = arrays[f"{channel}__table_sigma"]
    folder = out / f"batch_{k}"
    folder.mkdir(exist_ok=True)
    write_npz(folder / "gp.npz", arrays | {"meta": np.asarray(json.dumps(report))})
    meta = report | {"system": system.name, "reachaudit": __version__}
    write_npz(folder / "disturbance.npz", table_arrays | {"meta": np.asarray(json.dumps(meta))})
    return BatchModel(k, models, report)


def calibrate(
    system: System,
    folder: Path,
    report: dict[str, Any],
    later: list[tuple[str, pl.DataFrame]],
    settings: LearnSettings,
) -> dict[str, Any]:
    """Calibrate the batch in ``folder`` (its ``disturbance.npz``) on the ``later``
    flights (id, residuals), those after its last: its report gains ``conformal``
    (:func:`conformal_report`), ``bound`` and ``multipliers``, and its table the
    multipliers (``m_<c>``) the settings' bound asks for; rewritten atomically. The first
    later flight also gives the plain ``calibration`` at the table's m. A step
    of its own after the fit, so that a cached fit is not refitted when a flight is
    added: only its calibration changes. A later flight without one finite valid
    residual is left out and named (``calibration_left_out``). Returns the table's notes
    (its ``meta``) as rewritten."""
    path = folder / "disturbance.npz"
    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files if not k.startswith("m_")}
    meta = json.loads(str(arrays["meta"]))
    m = float(arrays["m"])
    table = DisturbanceTable.from_arrays(arrays, system, str(path))
    report["bound"], report["multipliers"] = "fixed", dict.fromkeys(table.channels, m)
    # a flight without one finite valid residual says nothing: left out of the J
    usable = _usable(system, table.channels)
    left_out = [fid for fid, r in later if not r.filter(usable).height]
    later = [(fid, r) for fid, r in later if fid not in left_out]
    if left_out:
        report["calibration_left_out"] = left_out
    if later and table.channels:
        report["calibration"] = {"flight": later[0][0], "m": m,
                                 "channels": calibration(system, table, later[0][1])}  # fmt: skip
        period = 1.0 / system.rates["cmd"]
        doc = conformal_report(calibration_scores(system, table, later),
                               calibration_scores(system, table, later, period),
                               [fid for fid, _ in later], m, settings.coverage)  # fmt: skip
        multipliers, report["bound"] = _multipliers(doc, settings.bound, m)
        report["conformal"], report["multipliers"] = doc, multipliers
        if settings.bound != "fixed":
            arrays |= {f"m_{c}": np.asarray(v) for c, v in multipliers.items()}
    keys = ("calibration", "conformal", "bound", "multipliers", "calibration_left_out")
    meta |= {k: report[k] for k in keys if k in report}
    write_npz(path, arrays | {"meta": np.asarray(json.dumps(meta))})
    return meta


def learn_batches(
    system: System,
    batches: list[dict[str, Any]],
    ingest_dir: Path,
    out: Path,
    flights: list[tuple[str, pl.DataFrame]],
    settings: LearnSettings = LearnSettings(),
    executor: Executor | None = None,
    reporter: Reporter | None = None,
    hyper: list[BatchHyper | None] | None = None,
    conformal_step: bool = True,
) -> list[BatchModel]:
    """Fit the ``batches`` (entries of ``ingest.json``, files in ``ingest_dir``) and write
    each one's files and ``learn.json`` into ``out``.

    ``flights`` are the (id, residual table) of the flights in order: each batch is
    calibrated on those after its last (:func:`calibrate`; none with ``conformal_step``
    off). ``hyper``: each batch's
    hyperparameters where found already (default: the warm-started chain, or with
    ``settings.warm_start`` off a search from scratch in each batch's task). The batches
    are fitted on ``executor`` (default: here, in order); a batch that fails raises after
    the others are done. ``conformal_step`` off leaves the calibration to the caller
    (an audit calibrates its cached fits on every later flight).
    """
    out.mkdir(parents=True, exist_ok=True)
    if hyper is None and settings.warm_start:
        hyper = hyperparameter_chain(system, batches, ingest_dir, settings, reporter)
    tasks = [FitTask(system, entry, ingest_dir, out, settings, None if hyper is None else hyper[i])
             for i, entry in enumerate(batches)]  # fmt: skip
    labels = [f"batch {entry['batch']}" for entry in batches]
    done = run_stage(executor or SerialExecutor(), _fit_batch, tasks, "learn", labels, reporter)
    results = every_value(done, labels, "GP fitting")
    order = [fid for fid, _ in flights]
    for entry, result in zip(batches, results, strict=True):
        later = flights[order.index(entry["flights"][-1]) + 1 :] if conformal_step else []
        calibrate(system, out / f"batch_{result.index}", result.report, later, settings)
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
