"""``reachaudit gap validate``: the diagnosis judged on flights whose truth is known.

For each case (every effect of the library alone, none, a pair, an effect outside the
library along the state and one periodic in time) and each seed: simulate flights with
the effect in the plant and withheld from the model, ingest them like logs, diagnose,
and compare the verdict with the truth. Magnitudes are drawn per seed at mid-range (see
:func:`_magnitudes`; delays from their whole range), never tuned. The logs come as real
ones do (:func:`_as_logged`): per seed, a mix of containers, and for the cart-pole
joint states with empty velocity arrays and a swing-up task without a catch.

A seed is right when no channel without an effect alarms and the selection names the
truth (an actuator delay inside the command timing's range also when the verdict gives
both readings); with an effect outside the library, when nothing of the library is
selected and the channel that carries it alarms.
"""

from __future__ import annotations

import tempfile
import time
import zlib
from collections.abc import Callable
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
from .replay.simulator import Extra, with_simulator_settings
from .systems import System
from .systems.model import BUILTIN, system_file_text, system_from_text

#: The effect outside every library: a smooth altitude-periodic force (quadrotor) or a
#: position-dependent one (cart-pole) that no vocabulary effect has the shape of.
OUTSIDE = {
    "quadrotor": ("accel", "a*sin(6.0*z)", "a", 0.6),
    "cartpole": ("force", "a*sin(12.0*p)", "a", 2.0),
}
#: The gust outside every library: periodic in time on the learned channel, its RMS
#: [channel's unit] and frequency [Hz] drawn from these ranges, its phase per flight.
GUST = {
    "quadrotor": ("accel", (0.1, 0.4), (0.05, 0.5)),
    "cartpole": ("force", (0.2, 0.8), (0.05, 0.5)),
}
#: The containers a mixed campaign cycles through, flight by flight.
MIXED = ("mcap", "bag", "ros2-db3")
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
    if system.name in GUST:
        out.append(("periodic_gust", []))
    return out


def _gust(
    system: System, rng: np.random.Generator
) -> tuple[dict[str, float], Callable[[int], Extra]]:
    """(its RMS and frequency, the plant's ``extra`` for flight ``i``): a sinusoid in
    time on the gust's channel, a phase of its own in every flight."""
    channel, rms_range, freq_range = GUST[system.name]
    rms, freq = float(rng.uniform(*rms_range)), float(rng.uniform(*freq_range))
    phases = rng.uniform(0.0, 2 * np.pi, 64)
    c = system.channel_index(channel)

    def extra(i: int) -> Extra:
        def push(t: np.ndarray) -> np.ndarray:
            out = np.zeros((len(t), system.nd))
            out[:, c] = np.sqrt(2.0) * rms * np.sin(2 * np.pi * freq * t + phases[i % 64])
            return out

        return push

    return {"rms": rms, "frequency_hz": freq}, extra


def _as_logged(
    system: System, rng: np.random.Generator
) -> tuple[System, str | tuple[str, ...], dict[str, Any]]:
    """(the plant's simulator settings, the containers, the variant in words) of one
    seed's logs as real ones come: half the seeds mix containers flight by flight; for a
    system whose sensors may leave joint velocities empty, half the seeds do, and a
    third fly a swing-up with no catch (fast swings all along)."""
    variant: dict[str, Any] = {"containers": "mcap"}
    fmt: str | tuple[str, ...] = "mcap"
    if rng.uniform() < 0.5:
        fmt, variant["containers"] = MIXED, "+".join(MIXED)
    settings: dict[str, Any] = {}
    if system.simulator.get("sensors") == "cartpole_default":
        if rng.uniform() < 0.5:
            settings["joint_velocity"] = variant["velocities"] = "empty"
        if rng.uniform() < 1.0 / 3.0:
            settings["gains"] = {"catch_angle": 0.0}
            variant["task"] = "swing-up, no catch"
    return (with_simulator_settings(system, settings) if settings else system), fmt, variant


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
            if p.name == eff.delay_param:  # the whole range: short delays read as timing
                values[p.name] = float(rng.uniform(p.lo, p.hi))
                continue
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
    as_logged: bool = True


def _case_task(task: CaseTask) -> dict[str, Any]:
    """Worker: one case and seed, simulated, ingested and diagnosed in a folder of its
    own; its row of the validation."""
    system, plant, case, names, seed = task.system, task.plant, task.case, task.names, task.seed
    flights, duration = task.flights, task.duration
    rng = np.random.default_rng([seed, zlib.crc32(case.encode())])
    effects = _magnitudes(plant, names, rng)
    gust, extra = _gust(system, rng) if case == "periodic_gust" else (None, None)
    flown, fmt, variant = _as_logged(plant, rng) if task.as_logged else (plant, "mcap", {})
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        simulate_campaign(flown, folder / "logs", flights, duration, effects, fmt,
                          seed=1000 + seed, extra=extra)  # fmt: skip
        logs = sorted(p for p in (folder / "logs").iterdir() if p.name != "truth.json")
        ingested = ingest_logs(logs, system, load_profile(system.name), folder / "ingest",
                               BatchSettings(seed=seed))  # fmt: skip
        doc = diagnose(system, load_flights(system, ingested), task.selection).doc
    truth = set(names) - {"outside_library"}
    selected = set(doc["selected"])
    groups = [set(g) for ch in doc["channels"].values() for g in ch["indistinguishable"]]
    # a delay the verdict gives as a second reading of the command's timing
    read = {d["effect"] for ch in doc["channels"].values()
            for d in (ch.get("timing_or_delay") or {}).get("delays", [])}  # fmt: skip
    named = (selected == truth or selected | read == truth or any(
        truth <= g | selected and selected <= g | truth for g in groups))  # fmt: skip
    # an alarm is justified on a channel where the plant has an effect the model lacks
    acting = {plant.effect(n).channel_name for n in names}
    if case == "periodic_gust":
        acting.add(GUST[system.name][0])
    alarms = {name: alarm(ch) for name, ch in doc["channels"].items()}
    unexplained = any(alarms[name] for name in acting if name in alarms)
    false_alarms = sorted(name for name, a in alarms.items() if a and name not in acting)
    errors = {}
    for name in truth & selected:
        fitted = next(e["params"] for e in doc["effects"] if e["name"] == name)
        errors[name] = {k: round(fitted[k] - v, 5) for k, v in effects[name].items() if k in fitted}
    outside = case in ("outside_library", "periodic_gust")
    return {
        "case": case,
        "seed": seed,
        "effects": effects,
        "gust": gust,
        "logs": variant,
        "selected": sorted(selected),
        "read_as_timing": sorted(read),
        "correct": not false_alarms and (unexplained and not selected if outside else named),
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
    #: logs as real ones come (:func:`_as_logged`); False: every signal, one container
    as_logged: bool = True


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
                 s.flights, s.duration, s.selection, s.as_logged)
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
        "as_logged": s.as_logged,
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
