"""Reference trajectories for the task controllers: smooth minimum-jerk segments."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.errors import InputError


@dataclass(frozen=True)
class MinJerkPath:
    """A scalar path through knots ``(t_k, y_k)``, minimum-jerk between knots.

    Holds are knots with equal values. ``__call__`` gives value, rate and acceleration.
    """

    t: np.ndarray
    y: np.ndarray

    def __call__(self, time: float) -> tuple[float, float, float]:
        """Value, first and second derivative at ``time`` [s]."""
        k = min(max(int(np.searchsorted(self.t, time, side="right")) - 1, 0), len(self.t) - 2)
        t0, t1 = self.t[k], self.t[k + 1]
        y0, y1 = self.y[k], self.y[k + 1]
        T = t1 - t0
        s = min(max(float((time - t0) / T), 0.0), 1.0)
        pos = 10 * s**3 - 15 * s**4 + 6 * s**5
        vel = (30 * s**2 - 60 * s**3 + 30 * s**4) / T
        acc = (60 * s - 180 * s**2 + 120 * s**3) / T**2
        if time >= t1 or time < t0:
            vel = acc = 0.0
        return float(y0 + (y1 - y0) * pos), float((y1 - y0) * vel), float((y1 - y0) * acc)


def altitude_reference(
    duration: float,
    rng: np.random.Generator,
    start: float = 1.0,
    lows: tuple[float, float] = (0.25, 0.4),
    highs: tuple[float, float] = (2.85, 3.05),
) -> MinJerkPath:
    """The quadrotor's task (paper V-B): a reference that leaves K on purpose.

    Cruise legs inside the room alternate with aggressive dives towards the floor
    (to ``lows``, by default 0.25-0.4 m, below K's 0.5 m) and dashes towards the ceiling
    (to ``highs``, by default 2.85-3.05 m, above K's 2.8 m), each in 0.7-1.4 s, with
    holds between; floor and ceiling take turns.
    """
    t, y = [0.0, 2.0], [start, start]
    extreme = rng.integers(2)
    while t[-1] < duration:
        cruise = rng.uniform(0.9, 2.1)
        t += [t[-1] + rng.uniform(1.5, 3.0), 0.0]
        t[-1] = t[-2] + rng.uniform(0.5, 2.0)
        y += [cruise, cruise]
        target = rng.uniform(*lows) if extreme == 0 else rng.uniform(*highs)
        extreme = 1 - extreme
        t += [t[-1] + rng.uniform(0.7, 1.4), 0.0]
        t[-1] = t[-2] + rng.uniform(0.5, 2.5)
        y += [target, target]
    return MinJerkPath(np.asarray(t), np.asarray(y))


@dataclass(frozen=True)
class SampledPath:
    """A logged reference: samples ``(t, y)``, linear between them; rate and acceleration
    from central differences of the samples (held at the ends)."""

    t: np.ndarray
    y: np.ndarray

    def __post_init__(self) -> None:
        if len(self.t) < 3 or np.any(np.diff(self.t) <= 0):
            raise InputError("a sampled reference needs 3 or more samples at increasing times")
        rate = np.gradient(self.y, self.t)
        object.__setattr__(self, "_rate", rate)
        object.__setattr__(self, "_acc", np.gradient(rate, self.t))

    def __call__(self, time: float) -> tuple[float, float, float]:
        """Value, first and second derivative at ``time`` [s]."""
        return (
            float(np.interp(time, self.t, self.y)),
            float(np.interp(time, self.t, self._rate)),  # type: ignore[attr-defined]
            float(np.interp(time, self.t, self._acc)),  # type: ignore[attr-defined]
        )
