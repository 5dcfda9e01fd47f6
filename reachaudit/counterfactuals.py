"""``reachaudit replay``: recorded flights replayed under the supervisors, composed end to
end from the files a user names (safe set, D(x), the learned plant's table, a policy)."""

from __future__ import annotations

from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .core.errors import UsageError
from .core.executors import Executor
from .core.progress import Reporter
from .kernels.safeset import SafeSet
from .kernels.sampled import SampledSettings
from .pipeline.ingest import IngestResult
from .replay.batch import SupervisionSettings, replay_flights
from .replay.counterfactual import Plant, RecordedFlight, learned_plant, truth_plant
from .replay.pgsd import LinearPolicy
from .replay.supervisors import DisturbanceBound
from .systems import System
from .systems.tables import DisturbanceTable


@dataclass(frozen=True)
class ReplaySettings:
    """How flights are replayed: what moves the state (``learned``, ``learned-mean``,
    ``recorded`` or ``truth``) and the supervision (supervisors, desired control, seed,
    rule and threshold)."""

    plant: str = "learned"
    supervision: SupervisionSettings = SupervisionSettings()


@dataclass(frozen=True)
class ReplayInputs:
    """The files a replay reads: the safe set, D(x) for the validated supervisor (None: the
    prior), the learned plant's table (None: D(x)'s), ``truth.json`` (None: beside each
    log) and a learned policy as the desired controller."""

    safe_set: Path
    disturbance: Path | None = None
    plant_model: Path | None = None
    truth: Path | None = None
    policy: Path | None = None

    def check(self, settings: ReplaySettings) -> None:
        """Raise a :class:`UsageError` for inputs that do not go with ``settings``."""
        if settings.plant == "learned-mean" and (self.plant_model or self.disturbance) is None:
            raise UsageError("--plant learned-mean needs --plant-model (a disturbance.npz)")
        if self.policy is not None and settings.supervision.desired != "controller":
            raise UsageError("--policy replaces the task controller: use --desired controller")


def run_replay(
    system: System,
    ingested: IngestResult,
    out: Path,
    inputs: ReplayInputs,
    settings: ReplaySettings = ReplaySettings(),
    executor: Executor | None = None,
    reporter: Reporter | None = None,
    status: Callable[[str], Any] | None = None,
) -> dict[str, Any]:
    """Replay the ingested flights and write ``replay.json`` and the traces into ``out``;
    ``replay.json``'s content. ``status(text)`` is a context manager shown while a safe
    set's sampled-data kernel is computed for this system's control period."""
    inputs.check(settings)
    try:
        safe = SafeSet.load(inputs.safe_set)
        given = inputs.disturbance
        bound = DisturbanceBound(
            system, None if given is None else DisturbanceTable.load(given, system)
        )
        model_path = inputs.plant_model or inputs.disturbance
        model = None if model_path is None else DisturbanceTable.load(model_path, system)
        policy = None if inputs.policy is None else LinearPolicy.load(inputs.policy, system)
    except (OSError, ValueError, KeyError) as exc:
        raise UsageError(f"cannot read an input: {exc}") from None
    wanted = SampledSettings.for_system(system)
    if settings.supervision.rule == "sampled" and (
        safe.sampled is None or safe.sampled.period != wanted.period
    ):
        why = "has none" if safe.sampled is None else "has one for another control period"
        text = f"the safe set {why}: computing its sampled-data kernel"
        with status(text) if status is not None else nullcontext():
            lo, hi = bound.at_many(safe.grid.points())
            safe = safe.with_sampled(system, lo, hi, wanted)
    problem = safe.problem(system, sampled=settings.supervision.rule == "sampled")
    if problem is not None:
        raise UsageError(f"--safe-set {inputs.safe_set}: {problem}")
    logs_of = {f.flight_id: f.log for f in ingested.flights}

    def plant_for(flight: RecordedFlight) -> Plant:
        if settings.plant in ("learned", "learned-mean"):
            return learned_plant(model, innovation=settings.plant == "learned")
        if settings.plant == "truth":
            truth = inputs.truth or Path(logs_of[flight.flight_id]).parent / "truth.json"
            return truth_plant(truth, flight.flight_id)
        return Plant("recorded")

    flights = [RecordedFlight.load(system, f.folder, str(f.log)) for f in ingested.flights]
    return replay_flights(system, flights, safe, bound, plant_for, out, settings.supervision,
                          policy, executor, reporter)  # fmt: skip
