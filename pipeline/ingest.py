"""``reachaudit ingest``: logs to ``signals.parquet``, ``residuals.parquet``, ``ingest.json``.

Each log is read, aligned, differentiated and turned into residuals independently; a log
that fails is listed with its reason and the others go on. Every output is written to a
staging path and renamed when complete, so a folder that exists is whole.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import polars as pl

from .. import __version__
from ..core.cache import Cache
from ..core.cache import digest as cache_digest
from ..core.executors import Executor, SerialExecutor, run_stage
from ..core.outputs import safe_name, save_parquet, sha256_log, staged_folder, write_json
from ..core.progress import Reporter
from ..core.runs import RESERVED
from ..systems import System
from .batches import BatchSettings, make_batches
from .containers import LogError, check_log_path, read_log
from .profiles import Profile, ProfileError, apply_exclusions, apply_profile
from .residuals import FlightTables, flight_tables


def missing_reason(system: System, profile: Profile, report: dict[str, Any]) -> str:
    """Why an ingested flight has no residuals (so no disturbance model, no replay and no
    gap diagnosis), naming each variable it lacks, where ``profile`` looks for it, and
    what to do; ``report`` is the flight's entry of ``ingest.json``."""
    parts = []
    for n in report.get("residuals_missing", []):
        v = profile.variables.get(n)
        unit = dict(zip(system.state_names, system.state_units, strict=True)).get(n, "")
        what = f"{n}" + (f" [{unit}]" if unit else "")
        if v is None or v.topic is None:
            parts.append(f"{what}: profile {profile.name!r} maps it to no topic; add "
                         f"[variables.{n}] with the topic and field that carry it")  # fmt: skip
        else:
            parts.append(f"{what}: profile {profile.name!r} reads it from {v.topic} "
                         f"(field {v.field}), which this log does not carry; map "
                         f"[variables.{n}] to the topic that has it")  # fmt: skip
    if not parts:
        return "no residuals were computed: see the flight's warnings in ingest/ingest.json"
    hint = ""
    if system.name == "quadrotor" and "w" in report.get("residuals_missing", []):
        hint = (
            "; a log without rotor-speed telemetry is audited with --system "
            "quadrotor_thrust, whose input is the thrust command (PX4: --profile px4-thrust; "
            "`reachaudit identify` first fits its hover thrust and motor lag)"
        )
    return (
        "no residual, so no disturbance model and no replay: the model needs "
        + "; ".join(parts)
        + hint
    )


@dataclass
class IngestedFlight:
    """One log that went through: where its tables are and its report."""

    flight_id: str
    log: Path
    folder: Path
    start_ns: int
    report: dict[str, Any]
    residuals: pl.DataFrame | None = field(default=None, repr=False)


@dataclass
class IngestResult:
    """All logs of one run: those that went through, in time order, and those that failed."""

    flights: list[IngestedFlight] = field(default_factory=list)
    failures: list[dict[str, str]] = field(default_factory=list)
    #: The GP training batches as ``ingest.json`` lists them (``batch``, ``file``, ...).
    batches: list[dict[str, Any]] = field(default_factory=list)
    #: The ingest folder the flights and batch files are in.
    folder: Path | None = None
    #: The profile the logs were read with.
    profile: Profile | None = None

    def why_no_residuals(self, system: System) -> str:
        """Per flight without residuals and per failed log, why, in one line."""
        why = [
            f"{f.flight_id}: " + (missing_reason(system, self.profile, f.report)
                                  if self.profile else "no residuals")
            for f in self.flights if f.residuals is None
        ]  # fmt: skip
        why += [f"{f['log']}: {f['error']}" for f in self.failures]
        return "; ".join(why) or "no log was given"

    def residual_tables(self) -> list[tuple[str, pl.DataFrame]]:
        """(flight id, residual table) of the flights that have residuals, in order."""
        return [(f.flight_id, f.residuals) for f in self.flights if f.residuals is not None]


def flight_name(path: Path, metadata: dict[str, str]) -> str:
    """The flight's name as the log gives it (metadata ``flight_id``, else the file name):
    for display only, it may hold any character."""
    return metadata.get("flight_id") or (path.name if path.is_dir() else path.stem)


def _flight_id(path: Path, metadata: dict[str, str], taken: set[str]) -> str:
    """A unique id that is safe as a folder name (:func:`safe_name` of the flight's name,
    never one of the names a command writes beside the flights)."""
    base = safe_name(flight_name(path, metadata), reserved=RESERVED)
    fid, k = base, 2
    while fid in taken:
        fid, k = f"{base}_{k}", k + 1
    taken.add(fid)
    return fid


def _write_flight(out: Path, flight_id: str, tables: FlightTables) -> Path:
    with staged_folder(out / flight_id) as staging:
        save_parquet(tables.signals, staging / "signals.parquet")
        if tables.residuals is not None:
            save_parquet(tables.residuals, staging / "residuals.parquet")
    return out / flight_id


def ingest_one(
    system: System, profile: Profile, path: Path
) -> tuple[FlightTables, dict[str, str], dict[str, Any]]:
    """Read and process one log; raises :class:`LogError` with a specific reason."""
    contents = read_log(path, profile.requests(), profile.limits)
    series = apply_profile(profile, contents)
    if not series:
        raise LogError(path, "the profile found none of its topics in the log")
    tables = flight_tables(
        system, profile, series, str(path), exclusions=apply_exclusions(profile, contents)
    )
    info = {
        "container": contents.container,
        "partial": contents.partial,
        "topics_used": {
            t: {"type": d.msgtype, "messages": len(d.log_ns), "connections": d.connections}
            for t, d in sorted(contents.topics.items())
        },
    }
    tables.report["warnings"] = contents.warnings + tables.report["warnings"]  # type: ignore[operator]
    return tables, contents.metadata, info


def _read_key(system: System, profile: Profile, sha: str) -> str:
    """The cache key of a log read with ``profile`` for ``system``."""
    profile_sha = hashlib.sha256(profile.text.encode()).hexdigest()
    return cache_digest("ingest", system.digest, profile_sha, sha)


@dataclass(frozen=True)
class ReadTask:
    """One log to read: the cache's root (None: no cache) and the log's hash when the
    caller has it (the cache key's input)."""

    system: System
    profile: Profile
    path: Path
    cache_root: Path | None = None
    sha256: str | None = None


def _read_task(task: ReadTask) -> dict[str, Any]:
    """Worker: one log's tables, metadata, report fields and hash (from the cache when a
    ``cache`` is given and holds them). Raises :class:`LogError` for a bad log."""
    system, profile, path, root, sha = (
        task.system, task.profile, task.path, task.cache_root, task.sha256
    )  # fmt: skip
    check_log_path(path)  # before hashing: a FIFO would never end
    sha = sha or sha256_log(path)
    if root is None:
        tables, metadata, info = ingest_one(system, profile, path)
        return {"tables": tables, "metadata": metadata, "info": info, "sha256": sha,
                "built": True}  # fmt: skip
    key = _read_key(system, profile, sha)

    def build(folder: Path) -> None:
        tables, metadata, info = ingest_one(system, profile, path)
        save_parquet(tables.signals, folder / "signals.parquet")
        if tables.residuals is not None:
            save_parquet(tables.residuals, folder / "residuals.parquet")
        doc = {"metadata": metadata, "info": info, "report": tables.report}
        (folder / "read.json").write_text(json.dumps(doc, default=str))

    cache = Cache(root)
    return _load(cache.get_or_build("ingest", key, build), sha, bool(cache.built))


def _load(folder: Path, sha: str, built: bool) -> dict[str, Any]:
    """What :func:`_read_task` returns, from a finished cache folder."""
    doc = json.loads((folder / "read.json").read_text())
    residuals = folder / "residuals.parquet"
    tables = FlightTables(
        pl.read_parquet(folder / "signals.parquet"),
        pl.read_parquet(residuals) if residuals.exists() else None,
        doc["report"],
    )
    return {"tables": tables, "metadata": doc["metadata"], "info": doc["info"], "sha256": sha,
            "built": built}  # fmt: skip


def ingest_logs(
    paths: Sequence[Path],
    system: System,
    profile: Profile,
    out: Path,
    batching: BatchSettings = BatchSettings(),
    executor: Executor | None = None,
    cache: Cache | None = None,
    reporter: Reporter | None = None,
) -> IngestResult:
    """Ingest every log into ``out``; failures are listed, never fatal to the others.

    Flights are ordered by their first timestamp; GP training batches (see
    :mod:`reachaudit.pipeline.batches`) go to ``out/batches/batch_<k>.parquet``. The logs
    are read on ``executor`` (default: here, in order); with a ``cache`` a log already
    read with the same profile and system is not read again; ``reporter`` hears of each
    log as it is done.
    """
    if profile.system != system.name:
        raise ProfileError(
            f"{profile.source}: profile is for system {profile.system!r}, not {system.name!r}"
        )
    out.mkdir(parents=True, exist_ok=True)
    executor = executor or SerialExecutor()
    result = IngestResult(folder=out, profile=profile)
    taken: set[str] = set()
    paths = [Path(p) for p in paths]
    tasks = [ReadTask(system, profile, p) for p in paths]
    if cache is not None:
        for i, p in enumerate(paths):
            try:
                check_log_path(p)
                sha = sha256_log(p)
            except (LogError, OSError):  # the worker says what is wrong, as for any log
                sha = None
            tasks[i] = ReadTask(system, profile, p, cache.root, sha)

    def cached(i: int) -> dict[str, Any] | None:
        sha = tasks[i].sha256
        folder = None if sha is None else cache.find("ingest", _read_key(system, profile, sha))
        return None if folder is None else _load(folder, sha, built=False)

    done = run_stage(executor, _read_task, tasks, "ingest", [str(p) for p in paths], reporter,
                     None if cache is None else cached)  # fmt: skip
    reads: list[dict[str, Any] | str] = []
    for d in done:
        reads.append(d.value if d.ok else str(d.error))
        if d.ok and cache is not None:
            cache.count("ingest", d.value["built"])
    for path, read in zip(paths, reads, strict=True):
        if isinstance(read, str):
            result.failures.append({"log": str(path), "error": read})
            continue
        tables, metadata = read["tables"], read["metadata"]
        fid = _flight_id(path, metadata, taken)
        folder = _write_flight(out, fid, tables)
        report = {
            "flight_id": fid,
            "flight_name": flight_name(path, metadata),
            "log": str(path),
            "sha256": read["sha256"],
            **read["info"],
            **tables.report,
            "residuals": tables.residuals is not None,
        }
        start = int(tables.report["start_ns"])
        result.flights.append(IngestedFlight(fid, path, folder, start, report, tables.residuals))
    result.flights.sort(key=lambda f: (f.start_ns, f.flight_id))
    with_residuals = [(f.flight_id, f.residuals) for f in result.flights if f.residuals is not None]
    learned = list(system.learned_channels)
    batches = make_batches(
        with_residuals, system.gp_inputs, batching.mode, batching.window, batching.max_samples,
        batching.seed,
        channels=learned, rate=profile.rate,
    )  # fmt: skip
    with staged_folder(out / "batches") as batch_dir:
        for b in batches:
            save_parquet(b.table, batch_dir / f"batch_{b.index}.parquet")
    result.batches = [
        {
            "batch": b.index,
            "file": f"batches/batch_{b.index}.parquet",
            "flights": list(b.flights),
            "samples": b.table.height,
            "samples_before_thinning": b.samples_before_thinning,
            "time_thinning_lags": list(b.lags),
        }
        for b in batches
    ]
    write_json(
        out / "ingest.json",
        {
            "reachaudit": __version__,
            "system": system.name,
            "system_digest": system.digest,
            "profile": profile.name,
            "profile_sha256": hashlib.sha256(profile.text.encode()).hexdigest(),
            "flights": [f.report for f in result.flights],
            "failures": result.failures,
            "batches": {
                "mode": batching.mode,
                "window": batching.window if batching.mode == "sliding" else None,
                "max_samples": batching.max_samples,
                "inputs": list(system.gp_inputs),
                "channels": learned,
                "seed": batching.seed,
                "list": result.batches,
            },
        },
    )
    return result
