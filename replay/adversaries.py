"""Disturbances that hurt most inside a bound: stress tests for a supervisor.

Each is a :class:`~reachaudit.replay.simulator.Adversary`: it picks ``d`` (k,) in the
bound ``D(x)`` at the true state, and the simulator holds it for an eighth of a control
period. Channels whose bound has no width get their (single) value.

* :class:`Bias`: ``centre + fraction * half-width`` on every channel (a constant bias at
  80% of the bound: ``fraction = +/-0.8``);
* :class:`WorstCase`: ``d* = argmin_d dW/dx . G_d(x) d``, the corner of ``D(x)`` that
  lowers the supervisor's value fastest (the disturbance player of the HJI game);
* :class:`BangBang`: all channels at the lower corner, then the upper, switching every
  ``every`` seconds from ``phase``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..kernels.safeset import SafeSet
from ..systems import System
from .supervisors import DisturbanceBound

#: Adversary updates per control period: it switches inside a held period.
UPDATES = 8


@dataclass
class Bias:
    """A bias at ``fraction`` (-1..1) of the half-width of ``bound`` about its centre."""

    bound: DisturbanceBound
    fraction: float
    updates_per_tick: int = UPDATES

    def __call__(self, t: float, x: np.ndarray) -> np.ndarray:
        lo, hi = self.bound.at(x)
        return 0.5 * (lo + hi) + self.fraction * 0.5 * (hi - lo)


@dataclass
class WorstCase:
    """The corner of ``bound`` that minimises ``dV/dx . G_d(x) d`` for the safe set's
    sampled-data value ``W`` (``V`` without one)."""

    system: System
    safe_set: SafeSet
    bound: DisturbanceBound
    updates_per_tick: int = UPDATES

    def __call__(self, t: float, x: np.ndarray) -> np.ndarray:
        lo, hi = self.bound.at(x)
        if self.safe_set.W is not None:
            _, grad = self.safe_set.sampled_at(x)
        else:
            _, grad, _ = self.safe_set.at(x)
        slope = grad @ self.system.gd(np.asarray(x, dtype=np.float64))
        return np.where(slope > 0, lo, hi)


@dataclass
class BangBang:
    """Every channel at the bound's lower corner, then its upper one, switching every
    ``every`` [s] from time ``phase`` [s]."""

    bound: DisturbanceBound
    every: float = 0.5
    phase: float = 0.0
    updates_per_tick: int = UPDATES

    def __call__(self, t: float, x: np.ndarray) -> np.ndarray:
        lo, hi = self.bound.at(x)
        return hi if int(np.floor((t - self.phase) / self.every)) % 2 else lo
