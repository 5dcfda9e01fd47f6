"""How far a model's trajectories stray from the recorded ones (the gap at trajectory level).

Open loop: from the recorded state at the start of a window, fly the recorded commands
for ``horizon`` seconds on the model (nominal, or nominal + diagnosed effects) and
measure how far the tracked state ends from the recording. Closed loop: fly the whole
flight with the task controller on the model and compare the tracked state throughout.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from ..systems import System
from .counterfactual import Plant, RecordedFlight, _Recorded, replay_flight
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
            controller=_Recorded(flight, None),
            initial=x0,
        )
        end = float(flight.t[k]) + horizon
        errors.append(float(truth.x[-1, i] - np.interp(end, flight.t, flight.x[:, i])))
        start += every
    return np.asarray(errors)


def divergence(
    system: System,
    flights: list[RecordedFlight],
    effects: Mapping[str, Any],
    horizons: tuple[float, ...] = (0.5, 1.0, 5.0),
) -> dict[str, Any]:
    """Per horizon, the RMS open-loop end error under the nominal model and under the
    nominal model plus ``effects``; and the closed-loop RMS tracked-state error."""
    out: dict[str, Any] = {"state": system.tracked, "open_loop": {}, "closed_loop": {}}
    for h in horizons:
        before = np.concatenate([open_loop(system, f, {}, h) for f in flights])
        after = np.concatenate([open_loop(system, f, effects, h) for f in flights])
        out["open_loop"][f"{h:g}s"] = {
            "windows": int(before.size),
            "rms_nominal": round(float(np.sqrt(np.mean(before**2))), 5) if before.size else None,
            "rms_with_effects": round(float(np.sqrt(np.mean(after**2))), 5) if after.size else None,
        }
    i = system.state_index(system.tracked or system.state_names[0])
    for label, eff in (("rms_nominal", {}), ("rms_with_effects", dict(effects))):
        errs = []
        for f in flights:
            r = replay_flight(system, f, Plant("learned", eff), None, desired="controller")
            z = np.interp(f.t, r.trace["t"].to_numpy(), r.trace[system.state_names[i]].to_numpy())
            errs.append(z - f.x[:, i])
        e = np.concatenate(errs)
        out["closed_loop"][label] = round(float(np.sqrt(np.mean(e**2))), 5)
    return out
