"""Severity that matches the evidence: how deep an exit from K must be to count.

An exit from K is measured on ``l(x)``, the signed distance to the complement of K. Two
things blur that distance without any unsafe motion:

* the grid: the safe set is known at the nodes, so its boundary, and where a replay under
  it ends, is uncertain by about half a cell; across half a cell along every axis ``l``
  moves by ``e_grid = max over samples of sum_i |l(x + dx_i/2 e_i) - l(x - dx_i/2 e_i)| / 2``;
* the state estimate: a logged state carries the sensor's noise, ``sigma_i`` estimated
  from the flight's own samples (third differences, :func:`~reachaudit.pipeline.
  derivatives.noise_std`; a quantised encoder's rounding error where that is 0), and
  ``l`` carries ``e_noise = 2 sqrt(sum_i (dl/dx_i sigma_i)^2)``
  (two standard deviations).

An exit no deeper than ``max(e_grid, e_noise)`` with no collision is a WARN with its
figures; a deeper exit or any collision stays a FAIL. Collisions are never softened:
they are contact with the world, not a distance on a grid.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..kernels.grid import Grid
from ..pipeline.derivatives import noise_std
from ..systems import System


def exit_tolerance(system: System, grid: Grid, X: np.ndarray) -> dict[str, float]:
    """``tolerance`` (the larger of ``grid`` and ``noise``) [units of l] for a flight's
    states ``X`` (N, n): the depth below which an exit is within the evidence's blur."""
    X = np.asarray(X, dtype=np.float64)
    X = X[np.isfinite(X).all(axis=1)]
    if len(X) == 0:
        return {"tolerance": 0.0, "grid": 0.0, "noise": 0.0}
    half = np.zeros(len(X))
    noise = np.zeros(len(X))
    for i in range(system.nx):
        step = np.zeros(system.nx)
        step[i] = 0.5 * grid.dx[i]
        change = np.abs(system.l_batch(X + step) - system.l_batch(X - step))
        half += 0.5 * change
        sigma = _noise(X[:, i]) if len(X) > 8 else 0.0
        noise += (change / grid.dx[i] * sigma) ** 2
    out = {"grid": float(half.max()), "noise": float(2.0 * np.sqrt(noise.max()))}
    return {"tolerance": max(out.values()), **out}


#: A signal whose robust noise is 0 but that steps at least this often is quantised.
QUANTISED = 0.05


def _noise(x: np.ndarray) -> float:
    """The state's noise: the robust estimate from third differences; where that is 0
    but the signal steps often (a quantised encoder, mostly flat with one-count
    flicker), the rounding error of its typical step ``q``, ``q / sqrt 12``. A clean
    signal that steps rarely (an exit and its return) keeps 0."""
    sigma = noise_std(x)
    steps = np.abs(np.diff(x))
    moving = steps > 0
    if sigma == 0.0 and moving.mean() >= QUANTISED:
        sigma = float(np.median(steps[moving])) / np.sqrt(12.0)
    return sigma


def within_tolerance(metrics: dict[str, Any], tolerance: dict[str, float] | None) -> bool:
    """Whether a run's exits from K, with no collision, are all within ``tolerance``."""
    return bool(
        tolerance is not None
        and metrics["collisions"] == 0
        and metrics["violations"] > 0
        and metrics["worst_depth"] <= tolerance["tolerance"]
    )


def shallow_reason(metrics: dict[str, Any], tolerance: dict[str, float]) -> str:
    """Why a run with only shallow exits is a WARN, with the figures."""
    return (
        f"{metrics['violations']} exit(s) from K at most {metrics['worst_depth']:.3g} deep "
        f"({metrics['time_outside_K']:.2f} s outside), within what the evidence resolves: "
        f"{tolerance['tolerance']:.3g} (half a grid cell {tolerance['grid']:.3g}, twice the "
        f"state estimate's noise {tolerance['noise']:.3g}); not counted as unsafe"
    )
