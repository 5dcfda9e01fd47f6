"""A supervisor in the closed loop of a flight, as a deployed one would run.

At every control tick it sees the state it is given (the plant's state estimate), updates
its causal estimate of the disturbance from the states and the controls it held so far
(:mod:`reachaudit.replay.estimation`), judges it against ``D`` averaged over the same
window (trapezoids over the states it saw), decides, and keeps its decision for the trace.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..systems import System
from .estimation import CausalEstimate
from .supervisors import SIGMA_FLOOR, ZERO_WIDTH_SIGMAS, Decision, Measurement, Supervisor


def declared_noise(system: System) -> np.ndarray:
    """The error (k,) of one residual measurement per channel with the system's sensors
    (system file ``simulator.measurement_noise``; zeros without it)."""
    value = system.simulator.get("measurement_noise")
    return np.zeros(system.nd) if value is None else np.asarray(value, dtype=np.float64)


def state_noise(system: System, noisy: bool) -> np.ndarray:
    """The noise (n,) on the states a supervisor in the simulator is given: the system
    file's ``simulator.estimate_noise`` on a noisy plant, none otherwise."""
    value = system.simulator.get("estimate_noise") if noisy else None
    return np.zeros(system.nx) if value is None else np.asarray(value, dtype=np.float64)


@dataclass
class SupervisedLoop:
    """The ``supervise`` hook of :func:`reachaudit.replay.simulator.simulate_flight`.

    ``noise`` (n,): the noise on the states it is given; ``log_noise`` (k,): the error of
    a single residual measurement per channel, at least the system's declared one (it
    widens the tolerance of channels whose bound has no width, whose recorded
    innovation the learned plant carries).
    """

    supervisor: Supervisor
    noise: np.ndarray | None = None
    log_noise: np.ndarray | None = None
    window: float = 0.2
    decisions: list[Decision] = field(default_factory=list)

    def __post_init__(self) -> None:
        system = self.supervisor.system
        self.estimator = CausalEstimate(system, 1.0 / system.rates["cmd"], self.window, self.noise)
        declared = declared_noise(system)
        self._log = declared if self.log_noise is None else np.maximum(self.log_noise, declared)

    def reset(self) -> None:
        """A new flight."""
        self.supervisor.reset()
        self.estimator.reset()
        self.decisions.clear()
        self._boxes: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=self.estimator.ticks + 1)

    def __call__(self, t: float, x: np.ndarray, u: np.ndarray, d_last: np.ndarray) -> np.ndarray:
        d, sd = self.estimator.observe(x)
        self._boxes.append(self.supervisor.bound.at(x))
        lo, hi = (np.array([b[i] for b in self._boxes]) for i in (0, 1))
        spread = np.sqrt(np.nan_to_num(sd) ** 2 + self._log**2)
        measured = Measurement(
            d, _trapezoid(lo), _trapezoid(hi), ZERO_WIDTH_SIGMAS * np.maximum(spread, SIGMA_FLOOR)
        )
        decision = self.supervisor.decide(x, u, measured)
        self.estimator.hold(decision.u)
        self.decisions.append(decision)
        return decision.u


def _trapezoid(values: np.ndarray) -> np.ndarray:
    """The mean (k,) over the intervals between consecutive rows of ``values`` (M, k)."""
    if len(values) < 2:
        return values[-1]
    return 0.5 * (values[:-1] + values[1:]).mean(axis=0)
