"""``reachaudit simulate``: simulated flights of the true plant, written as logs.

Writes one log per flight and ``truth.json`` (what was simulated: effects, parameters,
seeds, files). ``truth.json`` exists to check the analysis; no analysis code reads it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__
from ..core.errors import InputError
from ..core.outputs import write_json
from ..pipeline.logwriters import FORMATS, log_path, write_log
from ..systems import System
from .sensors import SENSORS
from .simulator import Extra, Supervise, Truth, simulate_flight

#: 2026-01-01T00:00:00Z: simulated flights start here (plus a day per seed), never at
#: the wall clock, so that the same command gives byte-identical logs.
EPOCH_NS = 1_767_225_600 * 1_000_000_000


@dataclass(frozen=True)
class FlightRecord:
    """One simulated flight as recorded in ``truth.json``."""

    flight_id: str
    path: Path
    seed: int
    start_ns: int
    truth: Truth


def flight_seeds(seed: int, flights: int) -> list[int]:
    """Independent per-flight seeds derived from the campaign seed."""
    children = np.random.SeedSequence(seed).spawn(flights)
    return [int(c.generate_state(1, dtype=np.uint32)[0]) for c in children]


def simulate_campaign(
    system: System,
    out: Path,
    flights: int = 1,
    duration: float | None = None,
    effects: Mapping[str, Mapping[str, float] | float] | None = None,
    fmt: str | tuple[str, ...] = "mcap",
    seed: int = 0,
    noise: bool = True,
    progress: Callable[[int, str], None] | None = None,
    bag_compression: str = "lz4",
    supervise: Callable[[int], Supervise | None] | None = None,
    extra: Callable[[int], Extra | None] | None = None,
) -> list[FlightRecord]:
    """Simulate ``flights`` flights of ``system`` and write them to ``out`` in ``fmt`` (a
    tuple: flight ``i`` in its ``(i - 1) % len``-th format, a mixed campaign).

    Flight ``i`` is named ``<system>_s<seed>_f<i>``; each has its own seed from
    :func:`flight_seeds`. ``bag_compression`` (``none``, ``lz4``, ``bz2``) applies to
    ROS 1 bags. ``supervise(i)`` may put a supervisor in the loop of flight ``i`` (the
    paper's online experiments); ``extra(i)`` may add a disturbance along time to flight
    ``i``'s plant (:func:`~.simulator.simulate_flight`'s ``extra``). Returns the records
    written to ``out/truth.json``.
    """
    formats = (fmt,) if isinstance(fmt, str) else tuple(fmt)
    for one in formats:
        if one not in FORMATS:
            raise InputError(f"unknown format {one!r}; choose one of {', '.join(FORMATS)}")
    sensors = SENSORS.get(system.simulator.get("sensors", ""))
    if sensors is None:
        raise InputError(f"system {system.name!r} names no known sensor suite (simulator.sensors)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    records: list[FlightRecord] = []
    for i, fseed in enumerate(flight_seeds(seed, flights), start=1):
        flight_id = f"{system.name}_s{seed}_f{i:03d}"
        hook = None if supervise is None else supervise(i)
        truth = simulate_flight(system, effects, duration, seed=fseed, noise=noise, supervise=hook,
                                extra=None if extra is None else extra(i))  # fmt: skip
        start_ns = EPOCH_NS + seed * 86_400_000_000_000 + i * 600_000_000_000
        rng = np.random.default_rng([fseed, 1])
        messages = sensors(system, truth, rng, start_ns)
        meta = {
            "flight_id": flight_id,
            "system": system.name,
            "source": f"reachaudit {__version__} simulate",
        }
        one = formats[(i - 1) % len(formats)]
        path = write_log(messages, log_path(out, flight_id, one), one, meta, bag_compression)
        records.append(FlightRecord(flight_id, path, fseed, start_ns, truth))
        if progress is not None:
            progress(i, flight_id)
    _write_truth(system, out, records, fmt if isinstance(fmt, str) else list(formats), seed,
                 noise)  # fmt: skip
    return records


def _write_truth(
    system: System,
    out: Path,
    records: list[FlightRecord],
    fmt: str | list[str],
    seed: int,
    noise: bool,
) -> None:
    doc = {
        "reachaudit": __version__,
        "system": system.name,
        "variant": system.variant,
        "system_digest": system.digest,
        "format": fmt,
        "seed": seed,
        "noise": noise,
        "sensors": {k: system.simulator.get(k) for k in ("latency", "drops", "noise")},
        "flights": [
            {
                "flight_id": r.flight_id,
                "file": r.path.name,
                "seed": r.seed,
                "start_ns": r.start_ns,
                "duration": r.truth.settings["duration"],
                "dt": r.truth.settings["dt"],
                "effects": r.truth.effects,
                "contact_steps": int(r.truth.contact.sum()),
            }
            for r in records
        ],
    }
    write_json(out / "truth.json", doc, sort_keys=True)
