"""``reachaudit gap validate``: the diagnosis judged on flights whose truth is known.

For each case (every effect of the library alone, none, a pair, and an effect outside
the library) and each seed: simulate flights with the effect in the plant and withheld
from the model, ingest them like logs, diagnose, and compare the verdict with the truth.
Magnitudes are drawn per seed at mid-range (see :func:`_magnitudes`), never tuned.
"""

from __future__ import annotations

import tempfile
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.optimize

from .core.executors import Executor, SerialExecutor, every_value, run_stage
from .core.outputs import finite, write_json
from .core.progress import Reporter
from .pipeline.batches import BatchSettings
from .pipeline.gap import SelectionSettings, alarm, diagnose, load_flights
from .pipeline.ingest import ingest_logs
from .pipeline.profiles import load_profile
from .replay.campaign import simulate_campaign
from .systems import System
from .systems.model import BUILTIN, system_file_text, system_from_text

#: The effect outside every library: a smooth altitude-periodic force (quadrotor) or a
#: position-dependent one (cart-pole) that no vocabulary effect has the shape of.
OUTSIDE = {
    "quadrotor": ("accel", "a*sin(6.0*z)", "a", 0.6),
    "cartpole": ("force", "a*sin(12.0*p)", "a", 2.0),
}
PAIRS = {
    "quadrotor": ("ground_effect", "linear_drag"),
    "cartpole": ("coulomb_friction", "viscous_friction"),
}


def _outside_system(system: System) -> System:
    """The system file plus one effect the diagnoser's library does not hold."""
    channel, expr, param, value = OUTSIDE[system.name]
    text, _ = system_file_text(system.name if system.name in BUILTIN else system.source)
    bounds = f'default = {value}, min = 0.0, max = {2 * value}, unit = "1"'
    text += (
        f'\n[effects.outside_library]\nchannel = "{channel}"\nexpr = "{expr}"\n'
        f"params = {{ {param} = {{ {bounds} }} }}\n"
    )
    return system_from_text(text, f"{system.name}_outside.toml")


def cases(system: System) -> list[tuple[str, list[str]]]:
    """(case name, effects in the plant) of a validation."""
    out = [(name, [name]) for name in system.effects]
    out.append(("none", []))
    if system.name in PAIRS:
        out.append(("pair", list(PAIRS[system.name])))
    if system.name in OUTSIDE:
        out.append(("outside_library", ["outside_library"]))
    return out


def _null_value(system: System, name: str, rng: np.random.Generator) -> float | None:
    """The parameter value inside the physical range where the effect vanishes (e.g. a
    gain of 1, a shift of 0), or None when it vanishes nowhere inside (a radius)."""
    eff = system.effect(name)
    if len(eff.params) != 1:
        return None
    p = eff.params[0]
    n = 64
    X = rng.uniform(system.grid_min, system.grid_max, (n, system.nx))
    U = rng.uniform(system.u_min, system.u_max, (n, system.nu))
    ulag = rng.uniform(system.u_min, system.u_max, (n, system.nu))
    sig = rng.uniform(5.0, 15.0, (n, len(system.signal_names)))

    def size(v: float) -> float:
        return float(np.abs(eff.batch(X, U, ulag, sig, np.array([v]))).max())

    biggest = max(size(p.lo), size(p.hi))
    best = scipy.optimize.minimize_scalar(
        size, bounds=(p.lo, p.hi), method="bounded", options={"xatol": 1e-10}
    )
    inside = p.lo < best.x < p.hi
    return float(best.x) if inside and best.fun <= 1e-6 * max(biggest, 1e-300) else None


def _magnitudes(
    system: System, names: list[str], rng: np.random.Generator
) -> dict[str, dict[str, float]]:
    """Each effect at mid-range magnitude: its parameter from the middle third of the
    physical range, or, where the range holds the value at which the effect vanishes,
    from the middle third of the distance to the farther bound, on a random side."""
    out = {}
    for name in names:
        eff = system.effect(name)
        null = _null_value(system, name, rng)
        values = {}
        for p in eff.params:
            if null is None:
                values[p.name] = float(
                    rng.uniform(p.lo + (p.hi - p.lo) / 3, p.hi - (p.hi - p.lo) / 3)
                )
                continue
            reach = max(null - p.lo, p.hi - null)
            dist = rng.uniform(reach / 3, 2 * reach / 3)
            sides = [sd for sd in (-1.0, 1.0) if p.lo <= null + sd * dist <= p.hi]
            values[p.name] = float(null + rng.choice(sides) * dist)
        out[name] = values
    return out


@dataclass(frozen=True)
class CaseTask:
    """One case and seed of a validation: the model's system, the plant's (the model's,
    or with the effect outside the library), the effects in the plant, and the flights."""

    system: System
    plant: System
    case: str
    names: list[str]
    seed: int
    flights: int
    duration: float
    selection: SelectionSettings


def _case_task(task: CaseTask) -> dict[str, Any]:
    """Worker: one case and seed, simulated, ingested and diagnosed in a folder of its
    own; its row of the validation."""
    system, plant, case, names, seed = task.system, task.plant, task.case, task.names, task.seed
    flights, duration = task.flights, task.duration
    rng = np.random.default_rng([seed, zlib.crc32(case.encode())])
    effects = _magnitudes(plant, names, rng)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        simulate_campaign(plant, folder / "logs", flights, duration, effects, seed=1000 + seed)
        logs = sorted(p for p in (folder / "logs").iterdir() if p.name != "truth.json")
        ingested = ingest_logs(logs, system, load_profile(system.name), folder / "ingest",
                               BatchSettings(seed=seed))  # fmt: skip
        doc = diagnose(system, load_flights(system, ingested), task.selection).doc
    truth = set(names) - {"outside_library"}
    selected = set(doc["selected"])
    groups = [set(g) for ch in doc["channels"].values() for g in ch["indistinguishable"]]
    named = selected == truth or any(
        truth <= g | selected and selected <= g | truth for g in groups
    )
    # an alarm is justified on a channel where the plant has an effect the model lacks
    acting = {plant.effect(n).channel_name for n in names}
    alarms = {name: alarm(ch) for name, ch in doc["channels"].items()}
    unexplained = any(alarms[name] for name in acting if name in alarms)
    false_alarms = sorted(name for name, a in alarms.items() if a and name not in acting)
    errors = {}
    for name in truth & selected:
        fitted = next(e["params"] for e in doc["effects"] if e["name"] == name)
        errors[name] = {k: round(fitted[k] - v, 5) for k, v in effects[name].items() if k in fitted}
    return {
        "case": case,
        "seed": seed,
        "effects": effects,
        "selected": sorted(selected),
        "correct": not false_alarms
        and (named if case != "outside_library" else unexplained and not _claims_most(doc)),
        "selection_correct": named,
        "unexplained": unexplained,
        "false_alarms": false_alarms,
        "param_errors": errors,
        "rms": {
            ch: [r["heldout_rms_nominal"], r["heldout_rms_final"], r["noise_level"]]
            for ch, r in doc["channels"].items()
        },
        "seconds": round(time.perf_counter() - start, 1),
    }


@dataclass(frozen=True)
class ValidationSettings:
    """A validation: ``seeds`` per case, each ``flights`` simulated flights of
    ``duration`` s; ``cases`` only these (None: every case); the diagnosis run with
    ``selection``."""

    seeds: int = 5
    flights: int = 3
    duration: float = 30.0
    cases: tuple[str, ...] | None = None
    selection: SelectionSettings = SelectionSettings()


def validate(
    system: System,
    settings: ValidationSettings = ValidationSettings(),
    executor: Executor | None = None,
    reporter: Reporter | None = None,
) -> dict[str, Any]:
    """The confusion table, false alarms per channel, parameter errors and RMS recovery
    over the seeds of each case; one task per case and seed on ``executor`` (default:
    here, in order)."""
    s = settings
    outside = _outside_system(system) if system.name in OUTSIDE else None
    tasks = [
        CaseTask(system, outside if case == "outside_library" else system, case, names, seed,
                 s.flights, s.duration, s.selection)
        for case, names in cases(system)
        if not s.cases or case in s.cases
        for seed in range(s.seeds)
    ]  # fmt: skip
    labels = [f"{t.case} seed {t.seed}" for t in tasks]
    done = run_stage(executor or SerialExecutor(), _case_task, tasks, "validate", labels, reporter)
    rows = every_value(done, labels, "the validation")
    table: dict[str, dict[str, int]] = {}
    for r in rows:
        verdict = ", ".join(r["selected"]) or "none"
        table.setdefault(r["case"], {}).setdefault(verdict, 0)
        table[r["case"]][verdict] += 1
    rate = {
        case: float(np.mean([r["correct"] for r in rows if r["case"] == case])) for case in table
    }
    false_alarms = {
        case: {ch: sum(ch in r["false_alarms"] for r in rows if r["case"] == case)
               for ch in system.learned_channels + _exact_channels(system)}
        for case in table
    }  # fmt: skip
    return {
        "system": system.name,
        "seeds": s.seeds,
        "flights": s.flights,
        "duration": s.duration,
        "settings": s.selection.as_dict(),
        "confusion": table,
        "correct_fraction": rate,
        "false_alarms": false_alarms,
        "runs": rows,
    }


def run_gap_validation(
    system: System,
    out: Path,
    settings: ValidationSettings = ValidationSettings(),
    executor: Executor | None = None,
    reporter: Reporter | None = None,
) -> dict[str, Any]:
    """:func:`validate`, written as ``out/validation.json`` and ``out/validation.html``."""
    from .reports.gap_report import write_validation_html  # matplotlib: not in the workers

    doc = finite(validate(system, settings, executor, reporter))
    write_json(out / "validation.json", doc, sort_keys=True, strict=True)
    write_validation_html(doc, out)
    return doc


def _exact_channels(system: System) -> tuple[str, ...]:
    """Channels the model says are exactly known (a prior of zero width)."""
    return tuple(c for c in system.channel_names if c not in system.learned_channels)


def _claims_most(doc: dict[str, Any]) -> bool:
    """Whether some library effect is said to explain most of a channel's residual."""
    return any(ch["selected"] and ch["explained_fraction"] > 0.5 for ch in doc["channels"].values())
