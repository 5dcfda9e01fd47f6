"""How far a model's trajectories stray from the recorded ones (the gap at trajectory level).

Open loop: from the recorded state at the start of a window, fly the recorded commands
for ``horizon`` seconds on the model (nominal, or nominal + diagnosed effects) and
measure how far the tracked state ends from the recording. Closed loop: fly the whole
flight with the task controller on the model and compare the tracked state throughout.
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import partial
from typing import Any

import numpy as np

from ..core.executors import Executor, SerialExecutor, every_value, run_stage
from ..core.progress import Reporter
from ..systems import System
from .counterfactual import Plant, RecordedCommands, RecordedFlight, replay_flight
from .simulator import simulate_flight


def open_loop(
    system: System,
    flight: RecordedFlight,
    effects: Mapping[str, Any],
    horizon: float,
    every: float = 2.5,
) -> np.ndarray:
    """End errors [unit of the tracked state] of windows of ``horizon`` s every ``every`` s."""
    i = system.state_index(system.tracked or system.state_names[0])
    errors = []
    start = float(flight.t[0])
    while start + horizon <= flight.t[-1]:
        k = int(np.searchsorted(flight.t, start))
        x0 = flight.x[k]
        truth = simulate_flight(
            system,
            effects,
            horizon,
            noise=False,
            start=float(flight.t[k]),
            controller=RecordedCommands(flight, None),
            initial=x0,
            signals=flight.signals_at,
        )
        end = float(flight.t[k]) + horizon
        errors.append(float(truth.x[-1, i] - np.interp(end, flight.t, flight.x[:, i])))
        start += every
    return np.asarray(errors)


def _flight_errors(
    system: System,
    effects: dict[str, Any],
    horizons: tuple[float, ...],
    flight: RecordedFlight,
) -> dict[str, Any]:
    """Worker: one flight's open-loop end errors per horizon and closed-loop tracked-state
    errors, under the nominal model and with the effects."""
    i = system.state_index(system.tracked or system.state_names[0])
    out: dict[str, Any] = {"open": {}, "closed": {}}
    for h in horizons:
        out["open"][h] = (open_loop(system, flight, {}, h), open_loop(system, flight, effects, h))
    for label, eff in (("rms_nominal", {}), ("rms_with_effects", dict(effects))):
        r = replay_flight(system, flight, Plant("learned", eff), None, desired="controller")
        z = np.interp(flight.t, r.trace["t"].to_numpy(), r.trace[system.state_names[i]].to_numpy())
        out["closed"][label] = z - flight.x[:, i]
    return out


def _rms(errors: np.ndarray) -> float | None:
    return round(float(np.sqrt(np.mean(errors**2))), 5) if errors.size else None


def divergence(
    system: System,
    flights: list[RecordedFlight],
    effects: Mapping[str, Any],
    horizons: tuple[float, ...] = (0.5, 1.0, 5.0),
    executor: Executor | None = None,
    reporter: Reporter | None = None,
) -> dict[str, Any]:
    """Per horizon, the RMS open-loop end error under the nominal model and under the
    nominal model plus ``effects``; and the closed-loop RMS tracked-state error. One task
    per flight on ``executor`` (default: here, in order)."""
    worker = partial(_flight_errors, system, dict(effects), tuple(horizons))
    done = run_stage(executor or SerialExecutor(), worker, list(flights), "trajectories",
                     [f.flight_id for f in flights], reporter)  # fmt: skip
    per = every_value(done, [f.flight_id for f in flights], "the trajectory check")
    out: dict[str, Any] = {"state": system.tracked, "open_loop": {}, "closed_loop": {}}
    for h in horizons:
        before = np.concatenate([p["open"][h][0] for p in per])
        after = np.concatenate([p["open"][h][1] for p in per])
        out["open_loop"][f"{h:g}s"] = {
            "windows": int(before.size),
            "rms_nominal": _rms(before),
            "rms_with_effects": _rms(after),
        }
    for label in ("rms_nominal", "rms_with_effects"):
        out["closed_loop"][label] = _rms(np.concatenate([p["closed"][label] for p in per]))
    return out
