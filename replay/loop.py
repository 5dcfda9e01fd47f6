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
from .supervisors import (
    NOISE_SIGMAS,
    SIGMA_FLOOR,
    ZERO_WIDTH_SIGMAS,
    Decision,
    Measurement,
    Supervisor,
)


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


@dataclass(frozen=True)
class Observation:
    """What the supervisor was given at one control tick, beside its :class:`Decision`:
    the desired control (m,), the causal estimate of the disturbance (k, NaN until the
    estimator's window is full) and the bound ``D`` it was judged against (k each)."""

    desired: np.ndarray
    d: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


@dataclass
class SupervisedLoop:
    """The ``supervise`` hook of :func:`reachaudit.replay.simulator.simulate_flight`.

    ``noise`` (n,): the noise on the states it is given (the estimate's noise follows from
    it and widens every channel's bound); ``log_noise`` (k,): the error of a single
    residual measurement per channel, at least the system's declared one (the tolerance
    of channels whose bound has no width, whose recorded innovation the learned plant
    carries).
    """

    supervisor: Supervisor
    noise: np.ndarray | None = None
    log_noise: np.ndarray | None = None
    window: float = 0.2
    decisions: list[Decision] = field(default_factory=list)
    observations: list[Observation] = field(default_factory=list)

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
        self.observations.clear()
        self._boxes: deque[np.ndarray] = deque()
        self._sum = np.zeros((2, self.supervisor.system.nd))

    def _window_box(self, x: np.ndarray) -> np.ndarray:
        """``D`` (2, k: lo, hi) averaged over the estimator's window: the trapezoid mean
        over the intervals between the last ``ticks + 1`` states seen."""
        box = np.array(self.supervisor.bound.at(x))
        self._boxes.append(box)
        self._sum += box
        if len(self._boxes) > self.estimator.ticks + 1:
            self._sum -= self._boxes.popleft()
        if len(self._boxes) < 2:
            return box
        ends = 0.5 * (self._boxes[0] + self._boxes[-1])
        return (self._sum - ends) / (len(self._boxes) - 1)

    def __call__(self, t: float, x: np.ndarray, u: np.ndarray, d_last: np.ndarray) -> np.ndarray:
        d, sd = self.estimator.observe(x)
        lo, hi = self._window_box(x)
        measured = None
        if np.all(np.isfinite(d)):
            # a channel with no width has only the measurement's error to be judged by
            error = ZERO_WIDTH_SIGMAS * np.maximum(np.maximum(sd, self._log), SIGMA_FLOOR)
            measured = Measurement(d, lo, hi, np.where(hi > lo, NOISE_SIGMAS * sd, error))
        decision = self.supervisor.decide(x, u, measured)
        self.estimator.hold(decision.u)
        self.decisions.append(decision)
        self.observations.append(Observation(np.array(u, dtype=np.float64), d, lo, hi))
        return decision.u
