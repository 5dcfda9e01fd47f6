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
from pathlib import Path
from typing import Any

import numpy as np

from ..kernels.safeset import SafeSet
from ..systems import System
from ..systems.tables import DisturbanceTable
from .campaign import simulate_campaign
from .counterfactual import metrics, tick_trace
from .loop import SupervisedLoop, state_noise
from .paper import compute_kernel, learn_tables
from .simulator import Adversary, simulate_flight
from .supervisors import DisturbanceBound, Supervisor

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


def adversaries(system: System, safe_set: SafeSet, bound: DisturbanceBound) -> dict[str, Adversary]:
    """The stress tests of the module doc, by name: bias at +/-80% of the bound, the worst
    case, bang-bang every 0.5 s (switching 13 ms after a tick, inside a held period)."""
    return {
        "bias +80%": Bias(bound, 0.8),
        "bias -80%": Bias(bound, -0.8),
        "worst case": WorstCase(system, safe_set, bound),
        "bang-bang 0.5 s": BangBang(bound, every=0.5, phase=0.013),
    }


def stress(
    system: System,
    safe_set: SafeSet,
    bound: DisturbanceBound,
    kind: str,
    rule: str,
    adversary: Adversary,
    seed: int,
    duration: float,
) -> dict[str, Any]:
    """The replay metrics of one simulated flight of ``system``'s task (drawn by
    ``seed``) whose only disturbance is ``adversary``'s, under a ``kind`` supervisor
    deciding by ``rule`` with exact states, at the system's command rate."""
    sup = Supervisor(kind, system, safe_set, bound, rule)
    loop = SupervisedLoop(sup, state_noise(system, False))
    loop.reset()
    truth = simulate_flight(system, {}, duration=duration, seed=seed, noise=False,
                            supervise=loop, adversary=adversary)  # fmt: skip
    return metrics(
        system, truth, tick_trace(system, truth, loop.decisions, loop.observations), sup, "truth"
    )


#: What a stress test's learned kernel is learned from: two simulated flights (of this
#: many seconds) with each system's usual unmodelled effects.
LEARNED_FROM = {
    "quadrotor": ({"ground_effect": 0.4, "linear_drag": 0.3}, 30.0),
    "cartpole": ({"coulomb_friction": 1.5}, 20.0),
}


def stress_kernels(system: System, root: Path) -> dict[str, tuple[SafeSet, DisturbanceBound]]:
    """The prior kernel and a kernel learned from two simulated flights (``LEARNED_FROM``,
    written under ``root``), each with its sampled-data kernel and its D(x)."""
    effects, duration = LEARNED_FROM[system.name]
    records = simulate_campaign(system, Path(root) / "logs", 2, duration, effects, seed=1)
    table = learn_tables(system, [r.path for r in records], Path(root) / "learn", 0)[-1]
    return {
        "prior": (compute_kernel(system, system.grid_shape, None), DisturbanceBound(system)),
        "learned": (compute_kernel(system, system.grid_shape, table),
                    DisturbanceBound(system, DisturbanceTable.load(table, system))),
    }  # fmt: skip
