"""How far the gap shrinks for safety: D(x) and the kernel with and without the effects.

Before: a GP on the residuals of all flights, ``D(x) = mu +/- m sigma`` as the learn
stage builds it. After: the selected effects join the model, a GP learns what they
leave, and the kernel's box at each grid node is ``E(x) + mu_rest +/- m sigma_rest``,
with ``E`` the effects' value at that node. This is exact for effects of the state
alone; an effect that depends on the control cannot sit in a state-dependent box, so
then the kernel comparison is left out (and said so).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .core.executors import Executor, SerialExecutor, every_value, run_stage
from .core.progress import Reporter
from .kernels.grid import Grid
from .kernels.safeset import SafeSet
from .kernels.sampled import SampledSettings
from .kernels.solver import DisturbanceBox, SolverSettings, solve
from .pipeline.effects import Candidate, FlightData
from .pipeline.gap import EffectSelector
from .pipeline.gp import DisturbanceGP
from .replay.counterfactual import Plant, RecordedFlight, replay_flight
from .replay.supervisors import Supervisor
from .systems import System
from .systems.tables import DisturbanceTable

MAX_SAMPLES = 800  # per GP: enough for a smooth D(x), seconds to fit


def _fit(system: System, X: np.ndarray, y: np.ndarray, seed: int) -> DisturbanceGP:
    periodic = tuple(bool(system.periodic[system.state_index(n)]) for n in system.gp_inputs)
    return DisturbanceGP(periodic, restarts=1, seed=seed).fit(X, y)


def _samples(flights: list[FlightData], values: list[np.ndarray], dims: list[int], seed: int):
    X = np.concatenate([f.X[f.valid][:, dims] for f in flights])
    y = np.concatenate([v[f.valid] for f, v in zip(flights, values, strict=True)])
    if len(y) > MAX_SAMPLES:
        keep = np.random.default_rng(seed).choice(len(y), MAX_SAMPLES, replace=False)
        X, y = X[keep], y[keep]
    return X, y


class _GPBound:
    """D(x) for the validated supervisor: ``E(x) + mu(x) +/- m sigma(x)`` on one channel,
    the prior on the others (duck-types :class:`DisturbanceBound`). ``mu``, ``sigma`` and
    ``m`` are the GP's one-channel table on the grid's section over the GP inputs, read
    as the audit's supervisor reads its ``disturbance.npz``; ``E`` is evaluated at the
    state."""

    def __init__(
        self,
        system: System,
        channel: int,
        table: DisturbanceTable,
        effects: list[tuple[Candidate, np.ndarray]],
    ) -> None:
        self.system, self.channel, self.table, self.effects = system, channel, table, effects
        self.source = "gap GP bound"

    def at(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.at_many(np.asarray(x, dtype=np.float64)[None, :])
        return lo[0], hi[0]

    def at_many(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mu, sd = self.table.at_many(X)
        centre = mu[:, 0].copy()
        zeros = np.zeros((len(X), self.system.nu))
        sig = np.zeros((len(X), len(self.system.signal_names)))
        for cand, p in self.effects:
            centre += cand.effect.batch(X, zeros, zeros, sig, p)
        lo = np.repeat(self.system.d_prior_lo[None, :], len(X), axis=0)
        hi = np.repeat(self.system.d_prior_hi[None, :], len(X), axis=0)
        m = self.table.m[0]
        lo[:, self.channel] = centre - m * sd[:, 0]
        hi[:, self.channel] = centre + m * sd[:, 0]
        return lo, hi


def _state_only(cand: Candidate, system: System, p: np.ndarray) -> bool:
    """Whether the effect's value ignores the control and the signals."""
    rng = np.random.default_rng(0)
    n = 32
    X = rng.uniform(system.grid_min, system.grid_max, (n, system.nx))
    U1 = rng.uniform(system.u_min, system.u_max, (n, system.nu))
    U2 = rng.uniform(system.u_min, system.u_max, (n, system.nu))
    S1 = rng.uniform(5, 15, (n, len(system.signal_names)))
    S2 = rng.uniform(5, 15, (n, len(system.signal_names)))
    a = cand.effect.batch(X, U1, U1, S1, p)
    b = cand.effect.batch(X, U2, U2, S2, p)
    return bool(np.allclose(a, b))


@dataclass(frozen=True)
class SideTask:
    """One channel's GP ``before`` or ``after`` the effects: its samples ``X`` (N, d) and
    ``y`` (N,), the chosen (candidate, params) whose value is added to the centre, whether
    to compare kernels, the recorded flights, ``m`` and the seed."""

    system: System
    channel: int
    side: str
    X: np.ndarray
    y: np.ndarray
    chosen: list[tuple[Any, np.ndarray]]
    kernel: bool
    recorded: list[RecordedFlight]
    m: float
    seed: int


def _side_task(task: SideTask) -> dict[str, Any]:
    """Worker: one channel's GP ``before`` or ``after`` the effects: its mean D(x) width
    over the table grid and, with ``kernel``, the kernel under its box and the validated
    supervisor's contractions on the ``recorded`` flights."""
    system, c, side, X, y = task.system, task.channel, task.side, task.X, task.y
    chosen, kernel, recorded, m, seed = task.chosen, task.kernel, task.recorded, task.m, task.seed
    gp = _fit(system, X, y, seed)
    grid = Grid.for_system(system)
    mu_table, sd_table = gp.predict(grid.section(system.gp_inputs).points())
    out: dict[str, Any] = {f"mean_width_{side}": round(float(np.mean(2 * m * sd_table)), 5)}
    if not kernel:
        return out
    nodes = grid.points()
    at = grid.section_index(system.gp_inputs)
    mu, sd = mu_table[at], sd_table[at]
    centre = mu.copy()
    zeros = np.zeros((len(nodes), system.nu))
    sig = np.zeros((len(nodes), len(system.signal_names)))
    for cd, p in chosen:
        centre += cd.effect.batch(nodes, zeros, zeros, sig, p)
    lo = np.repeat(system.d_prior_lo[None, :], len(nodes), axis=0)
    hi = np.repeat(system.d_prior_hi[None, :], len(nodes), axis=0)
    lo[:, c], hi[:, c] = centre - m * sd, centre + m * sd
    sol = solve(system, grid, DisturbanceBox(lo, hi, f"gap {side}"),
                SolverSettings.with_accuracy("fast"))  # fmt: skip
    out[f"kernel_volume_{side}"] = round(sol.volume_fraction, 4)
    out[f"kernel_converged_{side}"] = sol.converged
    if recorded:
        safe = SafeSet.from_solution(system, sol, sampled=SampledSettings.for_system(system))
        out[f"sampled_volume_{side}"] = safe.sampled_volume
        problem = safe.problem(system)
        out[f"kernel_problem_{side}"] = problem
        if problem is not None:  # no contraction count from a W nobody could switch on
            return out
        section = grid.section(system.gp_inputs)
        name = system.channel_names[c]
        table = DisturbanceTable.from_arrays(
            {"grid_min": section.lo, "grid_max": section.hi, "shape": np.asarray(section.shape),
             "dim_names": np.asarray(section.names), "m": np.asarray(m),
             f"mu_{name}": mu_table, f"sigma_{name}": sd_table},
            system, f"gap GP table ({side})",
        )  # fmt: skip
        bound = _GPBound(system, c, table, chosen)
        count = 0
        for flight in recorded:
            sup = Supervisor("validated", system, safe, bound)  # type: ignore[arg-type]
            r = replay_flight(system, flight, Plant("recorded"), sup, "recorded")
            count += int(r.metrics["contractions"])
        out[f"contractions_{side}"] = count
    return out


def safety_check(
    system: System,
    flights: list[FlightData],
    selectors: dict[str, EffectSelector],
    m: float = 2.0,
    seed: int = 0,
    recorded: list[Any] | None = None,
    executor: Executor | None = None,
    reporter: Reporter | None = None,
) -> dict[str, Any]:
    """Per channel whose fitted selector chose effects: mean D(x) width over the table
    grid before and after, the kernel volumes under both (when the effects depend on the
    state only), and, given the ``recorded`` flights, the validated supervisor's contractions when
    they are replayed on their recorded residual under each kernel and bound. One task
    per channel and side (before, after) on ``executor`` (default: here, in order)."""
    dims = [system.state_index(n) for n in system.gp_inputs]
    tasks, labels, channels, kernel = [], [], [], {}
    for channel, selector in selectors.items():
        if not selector.selected_ or channel not in system.learned_channels:
            continue
        c = system.channel_index(channel)
        chosen = selector.fitted()
        kernel[channel] = all(_state_only(cd, system, p) for cd, p in chosen)
        raw = [f.D[:, c] for f in flights]
        rest = [
            f.D[:, c] - sum((cd.feature(f, p) for cd, p in chosen), np.zeros(len(f.t)))
            for f in flights
        ]
        for side, resid, extra in (("before", raw, []), ("after", rest, chosen)):
            X, y = _samples(flights, resid, dims, seed)
            tasks.append(SideTask(system, c, side, X, y, extra, kernel[channel], recorded, m,
                                  seed))  # fmt: skip
            labels.append(f"{channel} {side} the effects")
            channels.append(channel)
    done = run_stage(executor or SerialExecutor(), _side_task, tasks, "safety", labels,
                     reporter)  # fmt: skip
    merged: dict[str, dict[str, Any]] = {}
    for channel, values in zip(channels, every_value(done, labels, "the safety check"),
                               strict=True):  # fmt: skip
        merged.setdefault(channel, {}).update(values)
    out: dict[str, Any] = {}
    order = tuple(f"{key}_{side}" for side in ("before", "after")
                  for key in ("kernel_volume", "kernel_converged", "sampled_volume",
                              "kernel_problem", "contractions"))  # fmt: skip
    order = ("mean_width_before", "mean_width_after", *order)
    for channel, both in merged.items():
        out[channel] = {key: both[key] for key in order if key in both}
        if not kernel[channel]:
            out[channel]["kernel"] = "not compared: a selected effect depends on the control"
    return out
