"""``reachaudit compare``: flights of one or more audits side by side on the same axes.

An audit's output folder holds everything a flight's panels need: ``manifest.json``
(the system), ``summary.json`` (verdicts, and per flight its name, log and safe set),
``replay/<flight>/`` (metrics and a trace per supervisor), ``ingest/<flight>/`` (the
recorded flight) and ``kernels/omega_<k>.npz``. Flights are named ``<audit>/<flight>``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .audit import FlightAudit, KernelInfo, load_flight
from .core.errors import InputError, UsageError
from .core.outputs import write_json
from .kernels.safeset import SafeSet
from .reports.compare_report import Compared, write_compare, write_compare_pdf
from .systems import System, load_system

#: More flights than this on one set of axes cannot be told apart.
MOST_FLIGHTS = 8


@dataclass
class AuditFolder:
    """One audit's output folder, read back: its system and, by flight id, what
    ``summary.json`` says of each flight (name, log, safe set); :meth:`flight` reads a
    flight's traces only when it is compared."""

    path: Path
    system: System
    flights: dict[str, dict]

    def flight(self, fid: str) -> tuple[FlightAudit, SafeSet]:
        """Flight ``fid`` with the safe set it was replayed under."""
        meta = self.flights[fid]
        k = int(meta["omega"])
        path = self.path / "kernels" / f"omega_{k}.npz"
        safe = SafeSet.load(path)
        kernel = KernelInfo.of(k, "", path, safe, None, safe.problem(self.system))
        audited = load_flight(
            self.system,
            fid,
            self.path / "replay" / fid,
            self.path / "ingest" / fid,
            str(meta["log"]),
            kernel,
            str(meta["name"]),
            safe.grid,
        )
        return audited, safe


def _json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(
            f"{path.parent}: not an audit's output folder (no {path.name}); give the folder "
            "that `reachaudit audit --out` wrote"
        ) from None
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: unreadable ({exc}); re-run the audit") from None


def _system(manifest: dict, folder: Path) -> System:
    spec = manifest.get("system") or {}
    source, name, variant = str(spec.get("source", "")), spec.get("name"), spec.get("variant")
    where = name if source.startswith("<builtin") else source
    try:
        return load_system(where, variant)
    except (OSError, ValueError) as exc:
        raise InputError(f"{folder}: cannot load its system {where!r}: {exc}") from None


def load_audit(folder: Path) -> AuditFolder:
    """The audit written into ``folder`` by ``reachaudit audit``."""
    folder = Path(folder)
    system = _system(_json(folder / "manifest.json"), folder)
    summary = _json(folder / "summary.json")
    info = summary.get("flight_info")
    if info is None:
        raise InputError(
            f"{folder}: written by an older reachaudit (no flight_info in "
            "summary.json); re-run the audit"
        )
    # a flight the audit could not replay has no traces to compare
    return AuditFolder(folder, system, {k: v for k, v in info.items() if v.get("audited", True)})


def choose(audits: list[AuditFolder], flights: list[str]) -> list[Compared]:
    """The flights to compare: those named (``<flight>`` in every audit that has it, or
    ``<audit>/<flight>``); by default every flight of one audit, or the flights that
    several audits share (audit against audit)."""
    names = [a.path.name for a in audits]
    if len(set(names)) < len(names):  # audits in folders of one name: their whole paths
        names = [str(a.path) for a in audits]
    label = {id(a): n for a, n in zip(audits, names, strict=True)}
    labelled = [(a, fid) for a in audits for fid in a.flights]
    if flights:
        chosen = [
            (a, fid) for a, fid in labelled if fid in flights or f"{label[id(a)]}/{fid}" in flights
        ]
        missing = [
            n for n in flights if not any(n in (fid, f"{label[id(a)]}/{fid}") for a, fid in chosen)
        ]
        if missing:
            known = ", ".join(f"{label[id(a)]}/{fid}" for a, fid in labelled)
            raise UsageError(f"no flight {', '.join(missing)} in these audits; they hold: {known}")
    elif len(audits) == 1:
        chosen = labelled
    else:
        shared = set.intersection(*(set(a.flights) for a in audits))
        chosen = [(a, fid) for a, fid in labelled if fid in shared]
        if not chosen:
            raise UsageError(
                "these audits share no flight id: name the flights with --flight <audit>/<flight>"
            )
    if len(chosen) < 2:
        raise UsageError("compare needs two or more flights: name them with --flight")
    if len(chosen) > MOST_FLIGHTS:
        raise UsageError(
            f"{len(chosen)} flights: at most {MOST_FLIGHTS} can be told apart on "
            "one set of axes; name them with --flight"
        )
    # variants of one system (another K, D0 or grid) share its states and controls
    systems = {(a.system.state_names, a.system.control_names) for a, _ in chosen}
    if len(systems) > 1:
        raise UsageError(
            "these audits are of systems with different states or controls; "
            "compare flights of one system (or of its variants)"
        )
    return [Compared(f"{label[id(a)]}/{fid}", a.system, *a.flight(fid)) for a, fid in chosen]


def run_compare(folders: list[Path], flights: list[str], out: Path) -> dict[str, Any]:
    """``compare.html``, ``compare.pdf`` and ``compare.json`` in ``out``: the chosen flights
    of the audits in ``folders``; the JSON's content (each flight's label, sentence and
    verdicts, and the files)."""
    audits = [load_audit(f) for f in folders]
    chosen = choose(audits, flights)
    html = write_compare(chosen, out / "compare.html")
    pdf = write_compare_pdf(chosen, out / "compare.pdf")
    doc = {
        "flights": {c.label: {"sentence": c.flight.sentence, "verdicts": c.flight.verdicts,
                              "omega": c.flight.omega} for c in chosen},
        "html": str(html),
        "pdf": str(pdf),
        "json": str(out / "compare.json"),
    }  # fmt: skip
    write_json(out / "compare.json", doc)
    return doc
