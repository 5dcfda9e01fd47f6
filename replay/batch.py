"""Replay many flights under the supervisors and write what CLI.md promises.

``<out>/<flight>/<supervisor>.parquet`` (per-tick traces) and ``<out>/replay.json``
(metrics per flight and supervisor, ``recorded`` being the flight as logged), each
written atomically.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import polars as pl

from ..core.errors import ReachauditError
from ..core.executors import Executor, SerialExecutor, run_stage
from ..core.outputs import finite, write_json, write_parquet
from ..core.progress import Reporter
from ..kernels.safeset import SafeSet
from ..systems import System
from .counterfactual import Plant, RecordedFlight, Replay, recorded_metrics, replay_flight
from .pgsd import LinearPolicy
from .supervisors import Adaptation, DisturbanceBound, Supervisor


@dataclass(frozen=True)
class SupervisionSettings:
    """How flights are replayed: the supervisors, the desired control (``controller``
    re-run on the new state, or the ``recorded`` commands), the noise seed, and the
    supervisors' rule (``sampled`` or ``paper``) and threshold; recorded in
    ``replay.json``'s ``settings``."""

    supervisors: tuple[str, ...] = ("standard", "validated")
    desired: str = "controller"
    seed: int = 0
    rule: str = "sampled"
    threshold: float = 0.0
    adapt: Adaptation | None = None  # the validated supervisor's adaptive validation


def replay_one(
    system: System,
    flight: RecordedFlight,
    safe_set: SafeSet,
    bound: DisturbanceBound,
    plant: Plant,
    settings: SupervisionSettings = SupervisionSettings(),
    policy: LinearPolicy | None = None,
) -> tuple[dict[str, Any], dict[str, Replay]]:
    """Metrics of one flight as logged and under each supervisor, and the replays."""
    s = settings
    metrics: dict[str, Any] = {"recorded": recorded_metrics(system, flight, safe_set)}
    replays: dict[str, Replay] = {}
    for kind in s.supervisors:
        adapt = s.adapt if kind == "validated" else None
        sup = Supervisor(kind, system, safe_set, bound, s.rule, s.threshold, adapt=adapt)
        r = replay_flight(system, flight, plant, sup, s.desired, s.seed, policy)
        metrics[kind] = r.metrics
        replays[kind] = r
    return metrics, replays


@dataclass(frozen=True)
class ReplaySetup:
    """What every flight of a replay shares: the safe set, the bound, the settings and a
    learned policy."""

    system: System
    safe_set: SafeSet
    bound: DisturbanceBound
    settings: SupervisionSettings
    policy: LinearPolicy | None


@dataclass(frozen=True)
class FlightTask:
    """One flight to replay and the plant that moves its counterfactual state."""

    flight: RecordedFlight
    plant: Plant


def _replay_task(
    setup: ReplaySetup, task: FlightTask
) -> tuple[dict[str, Any], dict[str, pl.DataFrame]]:
    """Worker: one flight's metrics and per-supervisor traces."""
    s = setup
    metrics, replays = replay_one(s.system, task.flight, s.safe_set, s.bound, task.plant,
                                  s.settings, s.policy)  # fmt: skip
    return metrics, {kind: r.trace for kind, r in replays.items()}


def replay_flights(
    system: System,
    flights: list[RecordedFlight],
    safe_set: SafeSet,
    bound: DisturbanceBound,
    plant_for: Callable[[RecordedFlight], Plant],
    out: Path,
    settings: SupervisionSettings = SupervisionSettings(),
    policy: LinearPolicy | None = None,
    executor: Executor | None = None,
    reporter: Reporter | None = None,
) -> dict[str, Any]:
    """Replay every flight on ``executor`` (default: here, in order); a flight that cannot
    be replayed is listed, the others go on. ``policy``, when given, is the desired
    controller in place of the task's.

    Returns (and writes as ``replay.json``) ``{"flights": {id: {supervisor: metrics}},
    "failures": [...], "settings": {...}}``.
    """
    out, s = Path(out), settings
    doc: dict[str, Any] = {
        "system": system.name,
        "safe_set": safe_set.meta.get("disturbance"),
        "kernel": safe_set.validity(),
        "bound": bound.source,
        "settings": {"desired": s.desired, "seed": s.seed, "rule": s.rule,
                     "threshold": s.threshold, "lambda_L": system.lambda_L,
                     "supervisors": list(s.supervisors),
                     "validation": "paper" if s.adapt is None else "adaptive",
                     "adaptation": None if s.adapt is None else s.adapt.as_dict(),
                     "policy": None if policy is None else policy.to_dict()},
        "flights": {},
        "failures": [],
    }  # fmt: skip
    tasks, names = [], []
    for flight in flights:
        try:
            plant = plant_for(flight)
        except (ReachauditError, OSError) as exc:
            doc["failures"].append({"flight": flight.flight_id, "error": str(exc)})
            continue
        tasks.append(FlightTask(flight, plant))
        names.append((flight.flight_id, plant.name))
    setup = ReplaySetup(system, safe_set, bound, settings, policy)
    done = run_stage(executor or SerialExecutor(), partial(_replay_task, setup), tasks, "replay",
                     [fid for fid, _ in names], reporter)  # fmt: skip
    for (fid, plant_name), d in zip(names, done, strict=True):
        if not d.ok:
            doc["failures"].append({"flight": fid, "error": str(d.error)})
            continue
        metrics, traces = d.value
        for kind, trace in traces.items():
            write_parquet(out / fid / f"{kind}.parquet", trace)
        doc["flights"][fid] = metrics
        doc["plant"] = plant_name
    order = {f.flight_id: i for i, f in enumerate(flights)}
    doc["failures"].sort(key=lambda fail: order[fail["flight"]])
    write_json(out / "replay.json", finite(doc), sort_keys=True, strict=True)
    return doc


def unsafe(doc: dict[str, Any]) -> list[str]:
    """``flight/supervisor`` of every counterfactual replay with a violation or collision."""
    return [
        f"{fid}/{kind}"
        for fid, per in doc["flights"].items()
        for kind, m in per.items()
        if kind != "recorded" and (m["violations"] > 0 or m["collisions"] > 0)
    ]
