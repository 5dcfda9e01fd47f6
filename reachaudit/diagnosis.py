"""``reachaudit gap``: the sim-to-real gap of ingested flights, composed end to end.

The diagnosis (:mod:`reachaudit.pipeline.gap`), the trajectory-level check of the selected
effects (:mod:`reachaudit.replay.divergence`, for a system file with a ``[simulator]``
section, which flies the task), the D(x) and kernel comparison
(:mod:`reachaudit.gap_safety`) and the reports, written as ``gap.json``, ``gap.html`` and
``gap.pdf``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .core.errors import InputError
from .core.executors import Executor, SerialExecutor
from .core.outputs import finite, write_json
from .core.progress import Reporter
from .gap_safety import safety_check
from .pipeline.effects import FlightData
from .pipeline.gap import Diagnosis, SelectionSettings, diagnose, load_flights
from .pipeline.ingest import IngestResult
from .replay.counterfactual import RecordedFlight
from .replay.divergence import divergence
from .reports.gap_report import write_gap_reports
from .systems import System


@dataclass(frozen=True)
class GapSettings:
    """A gap run's settings, recorded whole in ``gap.json`` (``settings``): the effect
    selection's and the gap test's thresholds, and whether to add the safety comparison
    (a GP and a kernel per side, the slow part)."""

    safety: bool = True
    selection: SelectionSettings = SelectionSettings()

    def as_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return {"safety": self.safety, "selection": self.selection.as_dict()}


@dataclass(frozen=True)
class GapResult:
    """A gap run: ``doc`` is ``gap.json``'s content, ``diagnosis`` the fitted selectors,
    ``files`` what was written."""

    doc: dict[str, Any]
    diagnosis: Diagnosis
    flights: list[FlightData]
    files: tuple[Path, ...]

    @property
    def alarm(self) -> bool:
        """Whether a channel holds a significant gap that no selected effect explains."""
        return self.diagnosis.alarm


#: A trajectory error this much larger with the effects than without is "worse".
WORSE = 1.05


def worse_trajectories(trajectory: dict[str, Any]) -> list[str]:
    """Where the trajectory check's RMS error with the selected effects exceeds the
    nominal model's by more than 5%, as ``"<where> RMS a -> b"``."""
    rows = [(f"open loop {h}", r) for h, r in trajectory.get("open_loop", {}).items()]
    rows.append(("closed loop", trajectory.get("closed_loop", {})))
    out = []
    for where, r in rows:
        before, after = r.get("rms_nominal"), r.get("rms_with_effects")
        if before is not None and after is not None and after > WORSE * before:
            out.append(f"{where} RMS {before:.3g} -> {after:.3g}")
    return out


def run_gap(
    system: System,
    ingested: IngestResult,
    out: Path,
    settings: GapSettings = GapSettings(),
    executor: Executor | None = None,
    reporter: Reporter | None = None,
) -> GapResult:
    """Diagnose the ingested flights and write ``gap.json``, ``gap.html`` and
    ``gap.pdf`` into ``out``; each stage runs on ``executor`` (one task per channel, flight,
    or side of the safety check)."""
    workers = executor or SerialExecutor()
    if not ingested.residual_tables():
        raise InputError(
            "no flight with residuals to diagnose: " + ingested.why_no_residuals(system)
        )
    flights = load_flights(system, ingested)
    folders = {f.flight_id: f.folder for f in ingested.flights}
    diagnosis = diagnose(system, flights, settings.selection, workers, reporter)
    doc = dict(diagnosis.doc) | {"settings": settings.as_dict()}
    recorded = [RecordedFlight.load(system, folders[fid]) for fid in doc["logs"]]
    if system.simulator:
        doc["trajectory"] = divergence(system, recorded, diagnosis.effect_params(),
                                       executor=workers, reporter=reporter)  # fmt: skip
        worse = worse_trajectories(doc["trajectory"])
        if worse and diagnosis.effect_params():
            doc["trajectory"]["worse_with_effects"] = worse
            doc["verdict"] += (
                "; the selected effects make the trajectories worse ("
                + ", ".join(worse)
                + "): they fit the residual, not the motion"
            )
    if settings.safety:
        doc["safety"] = safety_check(system, flights, diagnosis.selectors, recorded=recorded,
                                     executor=workers, reporter=reporter)  # fmt: skip
    doc = finite(doc)
    write_json(out / "gap.json", doc, sort_keys=True, strict=True)
    write_gap_reports(system, flights, doc, diagnosis.selectors, out)
    return GapResult(doc, diagnosis, flights, (out / "gap.json", out / "gap.html", out / "gap.pdf"))
