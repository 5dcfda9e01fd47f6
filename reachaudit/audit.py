"""``reachaudit audit``: from logs to a safety verdict per flight and supervisor.

Ingest the logs; in flight order, learn the GP of each cumulative batch and compute the
kernel of each (Omega_0 from the prior D0, Omega_k from batches 1..k); replay flight k+1
under Omega_k with the standard and the validated supervisor on the learned plant (the
GP mean of all flights at the counterfactual state plus each flight's own innovation);
then write the reports. Read logs, GP fits, kernels and
replays are cached by content (:mod:`reachaudit.cache`): a rerun with one more log, or
after an interruption, computes only what is new or unfinished. Each stage's items run
on an executor (:mod:`reachaudit.core.executors`).
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from . import __version__
from .core.cache import Cache, code_digest, copy_out, digest
from .core.errors import InputError
from .core.executors import Done, Executor, SerialExecutor, every_value, run_stage
from .core.outputs import finite, npz_digest, sha256_file, write_json, write_parquet
from .core.progress import Reporter
from .kernels.grid import Grid
from .kernels.safeset import SafeSet
from .kernels.sampled import SampledSettings
from .kernels.solver import DisturbanceBox, SolverSettings, solve
from .pipeline.batches import BatchSettings
from .pipeline.ingest import IngestResult, ingest_logs, missing_reason
from .pipeline.learn import (
    BatchHyper,
    LearnSettings,
    cached_hyper,
    calibrate,
    hyperparameter_chain,
    learn_batches,
)
from .pipeline.profiles import Profile
from .replay.batch import SupervisionSettings, replay_one
from .replay.counterfactual import (
    Plant,
    RecordedFlight,
    constraint_states,
    learned_plant,
    logged_metrics,
)
from .replay.guarantee import flight_guarantee
from .replay.severity import exit_tolerance, shallow_reason, within_tolerance
from .replay.supervisors import SUPERVISORS, Adaptation, DisturbanceBound
from .systems import System
from .systems.tables import DisturbanceTable


@dataclass(frozen=True)
class AuditSettings:
    """What an audit computes with; every field goes into the cache keys and manifest."""

    accuracy: str = "fast"
    grid: tuple[int, ...] | None = None
    m: float = 2.0
    restarts: int = 1
    seed: int = 0
    desired: str = "controller"
    rule: str = "sampled"
    threshold: float = 0.0
    max_samples: int = 4000
    warm_start: bool = True
    coverage: float = 0.95
    bound: str = "fixed"
    adapt: Adaptation | None = None  # the validated supervisor's adaptive validation

    def as_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return {k: (list(v) if isinstance(v, tuple) else v.as_dict() if k == "adapt" and v
                    else v) for k, v in self.__dict__.items()}  # fmt: skip

    @property
    def supervision(self) -> SupervisionSettings:
        """The replays' settings: both supervisors."""
        return SupervisionSettings(SUPERVISORS, self.desired, self.seed, self.rule,
                                   self.threshold, self.adapt)  # fmt: skip

    @property
    def learn(self) -> LearnSettings:
        """The GP fits' settings."""
        return LearnSettings(m=self.m, seed=self.seed, restarts=self.restarts,
                             warm_start=self.warm_start, coverage=self.coverage,
                             bound=self.bound)  # fmt: skip


@dataclass
class KernelInfo:
    """One safe set Omega_k of the audit."""

    index: int
    source: str
    path: Path
    volume_fraction: float
    converged: bool
    iterations: int
    seconds: float
    table: Path | None
    sampled_volume: float | None = None  # of W >= 0, what the supervisors switch on
    sampled_converged: bool | None = None
    sampled_periods: int | None = None
    problem: str | None = None  # why no supervisor may switch on it (SafeSet.problem)

    @classmethod
    def of(cls, index: int, source: str, path: Path, safe: SafeSet, table: Path | None,
           problem: str | None = None) -> KernelInfo:  # fmt: skip
        """The record of ``safe`` (read from ``path``) as Omega_``index``."""
        info = safe.meta.get("sampled") or {}
        return cls(index, source, path, safe.volume_fraction, safe.converged, safe.iterations,
                   float(safe.meta.get("seconds", 0.0)), table, safe.sampled_volume,
                   None if safe.W is None else bool(info.get("converged")),
                   info.get("periods"), problem)  # fmt: skip

    @property
    def usable(self) -> bool:
        """Nothing keeps a supervisor from switching on it: V converged and not empty,
        W (where there is one) settled and not empty, the audit's system."""
        return self.problem is None and self.converged

    def record(self) -> dict[str, Any]:
        """What summary.json says of this safe set."""
        W = None if self.sampled_converged is None else {
            "converged": self.sampled_converged, "periods": self.sampled_periods,
            "volume_fraction": self.sampled_volume,
        }  # fmt: skip
        return {"omega": self.index, "source": self.source, "usable": self.usable,
                "problem": self.problem,
                "V": {"converged": self.converged, "iterations": self.iterations,
                      "volume_fraction": self.volume_fraction}, "W": W}  # fmt: skip

    def describe(self) -> str:
        """One sentence on V and W for a reader (W is what the supervisors switch on)."""
        text = (f"Omega_{self.index} ({self.source}): kernel V >= 0 {self.volume_fraction:.1%} "
                f"of the grid, {'converged' if self.converged else 'NOT converged'} after "
                f"{self.iterations} steps")  # fmt: skip
        if self.sampled_converged is None:
            return text + "; no sampled-data kernel W."
        state = "settled" if self.sampled_converged else "NOT settled"
        text = (f"{text}; W >= 0 (the set the per-period supervisors keep) "
                f"{(self.sampled_volume or 0.0):.1%}, {state} after {self.sampled_periods} "
                "control periods.")  # fmt: skip
        if self.problem is None:
            return text
        return f"{text} No supervisor may switch on it: {self.problem}."


@dataclass
class FlightAudit:
    """One flight: which safe set it was replayed under, metrics, verdicts, traces."""

    flight_id: str
    name: str
    log: str
    omega: int
    metrics: dict[str, dict[str, Any]]
    verdicts: dict[str, str]
    reasons: dict[str, str]
    traces: dict[str, pl.DataFrame] = field(repr=False)
    #: The depth below which an exit is within the evidence (replay/severity.py).
    tolerance: dict[str, float] | None = None
    #: The one sentence on this flight (reports/headlines.py).
    sentence: str = ""
    #: What its data say about staying in K (replay/guarantee.py), once the audit has
    #: its batch's calibration.
    guarantee: dict[str, Any] | None = None


@dataclass
class UnauditedFlight:
    """A flight that was read but could not be replayed: why, in words a user can act
    on, and the flight as logged judged against K where its states allow (``recorded``
    metrics, else None with ``verdict`` "NOT JUDGED")."""

    flight_id: str
    name: str
    log: str
    reason: str
    recorded: dict[str, Any] | None
    verdict: str
    verdict_reason: str
    sentence: str = ""


@dataclass
class AuditResult:
    """Everything the reports show."""

    system: System
    out: Path
    flights: list[FlightAudit]
    kernels: list[KernelInfo]
    batches: list[dict[str, Any]]
    failures: list[dict[str, str]]
    manifest: dict[str, Any]
    plant: str
    ingested: IngestResult
    unaudited: list[UnauditedFlight] = field(default_factory=list)

    @property
    def flights_audited(self) -> int:
        """How many flights were replayed under the supervisors."""
        return len(self.flights)

    @property
    def supervised_unsafe(self) -> bool:
        """Whether any counterfactual replay FAILed: collided, or left K deeper than the
        evidence resolves (:mod:`reachaudit.replay.severity`)."""
        return any(f.verdicts.get(s) == "FAIL" for f in self.flights for s in SUPERVISORS)

    @property
    def recorded_unsafe(self) -> bool:
        """Whether any recorded flight FAILed (audited or not)."""
        return any(f.verdicts.get("recorded") == "FAIL" for f in self.flights) or any(
            u.verdict == "FAIL" for u in self.unaudited
        )

    @property
    def unsafe(self) -> bool:
        """A safety finding: a recorded flight or a supervised replay FAILed
        (:data:`reachaudit.reports.headlines.EXIT_RULE`)."""
        return self.recorded_unsafe or self.supervised_unsafe

    @property
    def headline(self) -> str:
        """The audit's first line (:mod:`reachaudit.reports.headlines`)."""
        from .reports.headlines import audit_headline

        recorded = [f.verdicts.get("recorded", "NOT JUDGED") for f in self.flights]
        recorded += [u.verdict for u in self.unaudited]
        supervised = {k: [f.verdicts[k] for f in self.flights if k in f.verdicts]
                      for k in SUPERVISORS}  # fmt: skip
        why = [f"{u.flight_id}: {u.reason}" for u in self.unaudited]
        why += [f"{f.get('flight', f.get('log', '?'))}: {f['error']}" for f in self.failures]
        total = self.flights_audited + len(self.unaudited)
        return audit_headline(recorded, supervised, self.flights_audited, total, why)


def causes(metrics: dict[str, Any]) -> str:
    """The events of a replay with their causes, as one line."""
    return "; ".join(
        f"{e['kind']} at {e['t']:.2f} s ({e['depth']:.3f} deep): {e['cause']}: {e['detail']}"
        for e in metrics.get("events", [])
    )


def verdict(
    metrics: dict[str, Any], converged: bool = True, tolerance: dict[str, float] | None = None
) -> tuple[str, str]:
    """PASS / WARN / FAIL of one replay and why (each exit and collision with its cause).

    Exits from K no deeper than ``tolerance`` (:func:`~reachaudit.replay.severity.
    exit_tolerance`) without a collision are a WARN, not a FAIL."""
    notes = []
    if within_tolerance(metrics, tolerance):
        assert tolerance is not None
        notes.append(shallow_reason(metrics, tolerance) + ": " + causes(metrics))
    elif metrics["collisions"] > 0 or metrics["violations"] > 0:
        return "FAIL", (
            f"{metrics['violations']} exit(s) from K ({metrics['time_outside_K']:.2f} s, "
            f"{metrics['worst_depth']:.3f} deep), {metrics['collisions']} collision(s): "
            + causes(metrics)
        )
    if not converged:
        notes.append("its safe set did not converge")
    if metrics.get("contractions", 0) > 0:
        notes.append(f"{metrics['contractions']} contraction(s): the model was contradicted")
    if metrics.get("safe_control_fraction", 0.0) > 0.5:
        notes.append(f"safe control {100 * metrics['safe_control_fraction']:.0f}% of the time")
    said = f" ({metrics['desired_note']})" if metrics.get("desired_note") else ""
    if notes:
        return "WARN", "; ".join(notes) + said
    return "PASS", "stayed in K, no collision" + said


def recorded_verdict(
    metrics: dict[str, Any], tolerance: dict[str, float] | None = None
) -> tuple[str, str]:
    """PASS / WARN / FAIL of the flight as logged (no model, no supervisor)."""
    if within_tolerance(metrics, tolerance):
        assert tolerance is not None
        return "WARN", shallow_reason(metrics, tolerance) + ": " + causes(metrics)
    if metrics["violations"] > 0 or metrics["collisions"] > 0:
        return "FAIL", verdict(metrics)[1]
    return "PASS", "stayed in K, no collision"


def _versions() -> dict[str, str]:
    import matplotlib
    import numba
    import scipy
    import sklearn

    return {
        "reachaudit": __version__,
        "reachaudit_source_sha256": code_digest(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "polars": pl.__version__,
        "scipy": scipy.__version__,
        "scikit-learn": sklearn.__version__,
        "matplotlib": matplotlib.__version__,
        "platform": platform.platform(),
    }


def run_audit(
    logs: list[Path],
    system: System,
    profile: Profile,
    out: Path,
    settings: AuditSettings | None = None,
    progress: Reporter | None = None,
    executor: Executor | None = None,
) -> AuditResult:
    """The audit of ``logs`` into ``out`` (see the module doc); no report yet.

    The work of each stage (a log, a batch, a kernel, a flight) runs on ``executor``
    (default: in this process) and ``progress`` hears of every item done.
    """
    settings = settings or AuditSettings()
    reporter = progress or Reporter()
    executor = executor or SerialExecutor()
    out = Path(out)
    cache = Cache(out / "cache")
    timings: dict[str, float] = {}

    t = time.perf_counter()
    ingested = ingest_logs(
        logs, system, profile, out / "ingest",
        BatchSettings(max_samples=settings.max_samples, seed=settings.seed),
        executor=executor, cache=cache, reporter=reporter,
    )  # fmt: skip
    timings["ingest"] = time.perf_counter() - t
    if not ingested.flights:
        from .reports.audit_report import write_summary

        nothing = AuditResult(system, out, [], [], [], ingested.failures, {}, "none", ingested)
        write_summary(nothing, out)  # flights_audited 0 and each log's reason, for CI
        raise InputError(
            "no flight audited: no log could be read: "
            + "; ".join(f"{f['log']}: {f['error']}" for f in ingested.failures)
        )

    t = time.perf_counter()
    tables, batch_reports = _learn(system, ingested, out, cache, settings, executor, reporter)
    timings["learn"] = time.perf_counter() - t

    t = time.perf_counter()
    kernels = _kernels(system, tables, out, cache, settings, executor, reporter)
    timings["kernels"] = time.perf_counter() - t

    t = time.perf_counter()
    plant = learned_plant(DisturbanceTable.load(tables[-1], system) if tables else None)
    grid = Grid.for_system(system, settings.grid)
    flights, failures = _replays(
        system, ingested, kernels, plant, out, cache, settings, executor, reporter, grid
    )
    unaudited = [_unaudited(system, profile, f, grid) for f in ingested.flights
                 if f.residuals is None]  # fmt: skip
    for f in flights:
        batch = batch_reports[f.omega - 1] if f.omega >= 1 else None
        f.guarantee = flight_guarantee(f.flight_id, f.traces.get("validated"), batch)
    timings["replay"] = time.perf_counter() - t

    doc = {
        "system": system.name,
        "plant": plant.name,
        "flights": {f.flight_id: f.metrics for f in flights},
        "failures": failures,
        "unaudited": {u.flight_id: u.reason for u in unaudited},
    }
    write_json(out / "replay.json", finite(doc), sort_keys=True, strict=True)
    manifest = {
        "reachaudit": __version__,
        "created_unix": round(time.time(), 3),
        "versions": _versions(),
        "system": {
            "name": system.name,
            "variant": system.variant,
            "digest": system.digest,
            "source": system.source,
        },
        "profile": profile.name,
        "settings": settings.as_dict(),
        "inputs": [
            {"log": str(f.log), "flight_id": f.flight_id, "sha256": f.report["sha256"]}
            for f in ingested.flights
        ],
        "failures": ingested.failures + failures,
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
        "cache": {"built": cache.built, "reused": cache.reused},
        "executor": {"kind": executor.name, "workers": executor.workers},
    }
    write_json(out / "manifest.json", manifest, sort_keys=True, strict=True)
    return AuditResult(
        system,
        out,
        flights,
        kernels,
        batch_reports,
        ingested.failures + failures,
        manifest,
        plant.name,
        ingested,
        unaudited,
    )


def _unaudited(system: System, profile: Profile, flight: Any, grid: Grid) -> UnauditedFlight:
    """A flight without residuals: why, and the flight as logged judged against K."""
    reason = missing_reason(system, profile, flight.report)
    name = str(flight.report.get("flight_name", flight.flight_id))
    signals = pl.read_parquet(flight.folder / "signals.parquet")
    try:
        t, X = constraint_states(system, signals)
    except InputError as exc:
        return UnauditedFlight(flight.flight_id, name, str(flight.log), reason, None,
                               "NOT JUDGED", f"not judged against K: {exc}")  # fmt: skip
    from .reports.headlines import recorded_phrase

    metrics = logged_metrics(system, t, X)
    tolerance = exit_tolerance(system, grid, X)
    v, why = recorded_verdict(metrics, tolerance)
    duration = float(t[-1] - t[0]) if len(t) > 1 else None
    text = recorded_phrase(metrics, system.l_unit, duration, v)
    sentence = f"{text[0].upper()}{text[1:]}; no supervisor replayed it ({reason})."
    return UnauditedFlight(flight.flight_id, name, str(flight.log), reason, metrics, v, why,
                           sentence)  # fmt: skip


@dataclass(frozen=True)
class _CachedTask:
    """A worker's task whose result is a cache entry: the cache and the entry's key."""

    system: System
    cache_root: Path
    key: str


@dataclass(frozen=True)
class LearnTask(_CachedTask):
    """One batch's GP: its entry of ``ingest.json``, the ingest folder, and its
    hyperparameters where the warm-started chain found them."""

    entry: dict[str, Any]
    ingest_dir: Path
    settings: AuditSettings
    hyper: BatchHyper | None


def _learn_task(task: LearnTask) -> tuple[str, bool]:
    """Worker: one batch's GP, from the cache or fitted into it."""
    cache, t = Cache(task.cache_root), task

    def build(folder: Path) -> None:
        learn_batches(t.system, [t.entry], t.ingest_dir, folder, [], t.settings.learn,
                      hyper=[t.hyper], conformal_step=False)  # fmt: skip

    folder = cache.get_or_build("learn", task.key, build)
    return str(folder), bool(cache.built)


def _learn(
    system: System,
    ingested: IngestResult,
    out: Path,
    cache: Cache,
    settings: AuditSettings,
    executor: Executor,
    reporter: Reporter,
) -> tuple[list[Path], list[dict[str, Any]]]:
    """One GP per cumulative batch, each cached by its data (and with warm starts the
    batch before's key: its hyperparameters start the search), then calibrated here on
    the flights after it (a flight added changes calibrations, never a fit); the table
    paths and the batch reports, in order."""
    flights = ingested.residual_tables()
    order = [fid for fid, _ in flights]
    keys: list[str] = []
    for entry in ingested.batches:
        chain = keys[-1] if keys and settings.warm_start else None
        keys.append(digest("learn", system.digest, sha256_file(out / "ingest" / entry["file"]),
                           settings.m, settings.seed, settings.restarts, settings.warm_start,
                           chain))  # fmt: skip

    def known(i: int) -> BatchHyper | None:
        folder = cache.find("learn", keys[i])
        if folder is None:
            return None
        return cached_hyper(json.loads((folder / "learn.json").read_text())["batches"][0])

    hyper: list[BatchHyper | None] = [None] * len(keys)
    if settings.warm_start:
        hyper = list(hyperparameter_chain(system, ingested.batches, out / "ingest",
                                          settings.learn, reporter, known))  # fmt: skip
    tasks = []
    for i, entry in enumerate(ingested.batches):
        tasks.append(LearnTask(system, cache.root, keys[i], entry, out / "ingest", settings,
                               hyper[i]))  # fmt: skip
    labels = [f"GP batch {t.entry['batch']}" for t in tasks]
    done = _run(executor, _learn_task, tasks, "learn", cache, reporter, labels)
    tables, reports = [], []
    for task, folder in zip(tasks, every_value(done, labels, "GP fitting"), strict=True):
        k = task.entry["batch"]
        target = out / "learn" / f"batch_{k}"
        copy_out(Path(folder) / f"batch_{k}", target)
        tables.append(target / "disturbance.npz")
        later = flights[order.index(task.entry["flights"][-1]) + 1 :]
        meta = calibrate(system, target, {}, later, settings.learn)
        reports.append({"batch": k, "flights": task.entry["flights"], "table": str(target), **meta})
    return tables, reports


#: The cache stage of each progress stage.
CACHED_AS = {"learn": "learn", "kernels": "kernel", "replay": "replay"}


def _run(
    executor: Executor,
    fn: Any,
    tasks: list[_CachedTask],
    stage: str,
    cache: Cache,
    reporter: Reporter,
    labels: list[str],
    kind: str | None = None,
) -> list[Done]:
    """Run a stage's cached tasks (each returning its cache folder and whether it built
    it); a :class:`Done` per task, in task order, with the folder as its value. Folders
    already in the cache are taken here. ``kind``: the cache stage (default: the
    stage's, :data:`CACHED_AS`)."""
    kind = kind or CACHED_AS[stage]

    def cached(i: int) -> tuple[str, bool] | None:
        folder = cache.find(kind, tasks[i].key)
        return None if folder is None else (str(folder), False)

    done = run_stage(executor, fn, tasks, stage, labels, reporter, cached)
    for d in done:
        if d.ok:
            cache.count(kind, d.value[1])
    return [Done(d.index, d.value[0]) if d.ok else d for d in done]


@dataclass(frozen=True)
class KernelTask(_CachedTask):
    """One safe set: the grid's shape, the solver preset, D(x)'s table (None: D0) and
    the safe set to start from (None: from l; see :func:`_warm_starts`)."""

    shape: tuple[int, ...]
    accuracy: str
    table: Path | None
    start: Path | None = None


def _box(system: System, grid: Grid, table: Path | None) -> DisturbanceBox:
    return (DisturbanceBox.prior(system) if table is None
            else DisturbanceBox.from_table(table, system, grid))  # fmt: skip


def _kernel_task(task: KernelTask) -> tuple[str, bool]:
    """Worker: one safe set, from the cache or solved into it."""
    system, cache = task.system, Cache(task.cache_root)

    def build(folder: Path) -> None:
        grid = Grid.for_system(system, task.shape)
        start = None if task.start is None else SafeSet.load(task.start).V
        solution = solve(system, grid, _box(system, grid, task.table),
                         SolverSettings.with_accuracy(task.accuracy), start=start)  # fmt: skip
        sampled = SampledSettings.for_system(system)
        SafeSet.from_solution(system, solution, sampled=sampled).save(folder / "safe_set.npz")

    return str(cache.get_or_build("kernel", task.key, build)), bool(cache.built)


def _warm_starts(system: System, grid: Grid, tables: list[Path | None]) -> list[int | None]:
    """For each kernel, the one before it when its D(x) contains that one's at every node
    (that kernel's V then over-approximates its own, a sound start: see
    :mod:`reachaudit.kernels.solver`), else None (from l)."""
    boxes = [_box(system, grid, t) for t in tables]
    return [None] + [k - 1 if boxes[k].contains(boxes[k - 1]) else None
                     for k in range(1, len(boxes))]  # fmt: skip


def _kernels(
    system: System,
    tables: list[Path],
    out: Path,
    cache: Cache,
    settings: AuditSettings,
    executor: Executor,
    reporter: Reporter,
) -> list[KernelInfo]:
    """Omega_0 from the prior and Omega_k from table k, cached by their inputs (and the
    key of the kernel they start from). Kernels that start from l run at once; one that
    starts from its predecessor runs in the wave after it."""
    grid = Grid.for_system(system, settings.grid)
    sources: list[Path | None] = [None, *tables]
    starts = _warm_starts(system, grid, sources)
    keys: list[str] = []
    for table, start in zip(sources, starts, strict=True):
        keys.append(digest("kernel", system.digest, list(grid.shape), settings.accuracy,
                           None if table is None else npz_digest(table),
                           SampledSettings.for_system(system).as_dict(),
                           None if start is None else keys[start]))  # fmt: skip
    wave = [0] * len(sources)
    for k, start in enumerate(starts):
        wave[k] = 0 if start is None else wave[start] + 1
    labels = [f"Omega_{k} ({'x'.join(map(str, grid.shape))})" for k in range(len(sources))]
    folders: list[Path | None] = [None] * len(sources)
    for w in range(max(wave) + 1):
        todo = [k for k in range(len(sources)) if wave[k] == w]
        tasks = [
            KernelTask(system, cache.root, keys[k], grid.shape, settings.accuracy, sources[k],
                       None if starts[k] is None else _entry(folders[starts[k]]))
            for k in todo
        ]  # fmt: skip
        stage = "kernels" if w == 0 else f"kernels (warm {w})"
        done = _run(executor, _kernel_task, tasks, stage, cache, reporter,
                    [labels[k] for k in todo], "kernel")  # fmt: skip
        for k, folder in zip(todo, every_value(done, [labels[k] for k in todo],
                                               "the kernel solve"), strict=True):  # fmt: skip
            folders[k] = Path(folder)
    infos = []
    for k, (table, folder) in enumerate(zip(sources, folders, strict=True)):
        target = out / "kernels" / f"omega_{k}.npz"
        copy_out(_entry(folder), target)
        safe = SafeSet.load(target)
        source = "prior D0" if table is None else f"GP batch {k}"
        if starts[k] is not None:
            source += f", started from Omega_{starts[k]}"
        problem = safe.problem(system, sampled=settings.rule == "sampled")
        infos.append(KernelInfo.of(k, source, target, safe, table, problem))
    return infos


def _entry(folder: Path | None) -> Path:
    """The safe set file of a kernel's cache folder."""
    assert folder is not None, "a kernel is read before its wave ran"
    return folder / "safe_set.npz"


@dataclass(frozen=True)
class ReplayTask(_CachedTask):
    """One flight's replays: its ingest folder and log, the kernel it flies under, the
    plant and the audit's settings."""

    folder: Path
    log: str
    kernel: KernelInfo
    plant: Plant
    settings: AuditSettings


def _replay_task(task: ReplayTask) -> tuple[str, bool]:
    """Worker: one flight's replays under both supervisors, from the cache or run."""
    system, info, cache = task.system, task.kernel, Cache(task.cache_root)

    def build(folder: Path) -> None:
        flight = RecordedFlight.load(system, task.folder, task.log)
        safe = SafeSet.load(info.path)
        bound = DisturbanceBound(
            system, None if info.table is None else DisturbanceTable.load(info.table, system)
        )
        metrics, replays = replay_one(system, flight, safe, bound, task.plant,
                                      task.settings.supervision)  # fmt: skip
        for kind, r in replays.items():
            write_parquet(folder / f"{kind}.parquet", r.trace)
        write_json(folder / "metrics.json", finite(metrics), sort_keys=True, strict=True)

    return str(cache.get_or_build("replay", task.key, build)), bool(cache.built)


def load_flight(
    system: System,
    flight_id: str,
    replay: Path,
    ingest: Path,
    log: str,
    info: KernelInfo,
    name: str,
    grid: Grid | None = None,
) -> FlightAudit:
    """Audited flight ``flight_id`` from its replay folder (``metrics.json``, a trace per
    supervisor) and its ingest folder (the recorded flight), replayed under ``info``; on
    ``grid`` (default: the system's) the depth an exit must pass to be a FAIL."""
    flight = RecordedFlight.load(system, ingest, log)
    tolerance = exit_tolerance(system, grid or Grid.for_system(system), flight.x)
    metrics = json.loads((replay / "metrics.json").read_text())
    traces = {k: pl.read_parquet(replay / f"{k}.parquet") for k in SUPERVISORS}
    traces["recorded"] = pl.DataFrame(
        {
            "t": flight.t,
            **{n: flight.x[:, j] for j, n in enumerate(system.state_names)},
            **({"ref": flight.ref} if flight.ref is not None else {}),
        }
    )
    verdicts, reasons = {}, {}
    for kind, m in metrics.items():
        if kind == "recorded":
            verdicts[kind], reasons[kind] = recorded_verdict(m, tolerance)
        else:
            verdicts[kind], reasons[kind] = verdict(m, info.usable, tolerance)
    from .reports.headlines import flight_sentence

    t = flight.t
    duration = float(t[-1] - t[0]) if len(t) > 1 else None
    sentence = flight_sentence(metrics, verdicts, system.l_unit, duration)
    return FlightAudit(flight_id, name, log, info.index, metrics, verdicts, reasons, traces,
                       tolerance, sentence)  # fmt: skip


def _replays(
    system: System,
    ingested: IngestResult,
    kernels: list[KernelInfo],
    plant: Plant,
    out: Path,
    cache: Cache,
    settings: AuditSettings,
    executor: Executor,
    reporter: Reporter,
    grid: Grid,
) -> tuple[list[FlightAudit], list[dict[str, str]]]:
    """Flight k+1 under Omega_k (the last safe set for any later flight), both supervisors;
    exits judged against ``grid``'s resolution."""
    plant_key = None if plant.table is None else sha256_file(Path(plant.table.path))
    tasks, infos = [], []
    replayable = [f for f in ingested.flights if f.residuals is not None]
    refused = []
    for i, f in enumerate(replayable):
        info = kernels[min(i, len(kernels) - 1)]
        if info.problem is not None:
            refused.append({"flight": f.flight_id, "error": f"not replayed under Omega_"
                            f"{info.index} ({info.source}): {info.problem}"})  # fmt: skip
            continue
        key = digest("replay", system.digest, sha256_file(f.folder / "signals.parquet"),
                     sha256_file(info.path), plant.name, plant_key, settings.desired,
                     settings.seed, settings.rule, settings.threshold,
                     None if settings.adapt is None else settings.adapt.as_dict())  # fmt: skip
        tasks.append(ReplayTask(system, cache.root, key, f.folder, str(f.log), info, plant,
                                settings))  # fmt: skip
        infos.append(info)
    replayable = [f for f in replayable if f.flight_id not in {r["flight"] for r in refused}]
    labels = [f"{f.flight_id} under Omega_{info.index}" for f, info in
              zip(replayable, infos, strict=True)]  # fmt: skip
    done = _run(executor, _replay_task, tasks, "replay", cache, reporter, labels)
    audits, failures = [], refused
    for f, info, d in zip(replayable, infos, done, strict=True):
        if not d.ok:
            failures.append({"flight": f.flight_id, "error": str(d.error)})
            continue
        target = out / "replay" / f.flight_id
        copy_out(Path(d.value), target)
        name = str(f.report.get("flight_name", f.flight_id))
        audits.append(load_flight(system, f.flight_id, target, f.folder, str(f.log), info, name,
                                  grid))  # fmt: skip
    return audits, failures
