"""The paper's quadrotor experiments (section V-B), simulated end to end.

Every run is a flight of the true plant with a supervisor in the loop, written as a log,
ingested and learned from exactly like a user's log:

* fig3 / fig4: run 1 under the conservative prior kernel Omega0; a GP on run 1 gives
  Omega1; run 2 under Omega1 with the validated supervisor (contractions); a GP on runs
  1 + 2 gives Omega2. Fig. 3: the altitude of both runs with the interventions; Fig. 4:
  2-D sections of Omega0, Omega1, the contracted Omega1 and Omega2 at hover rotor speed.
* fig5: experiment 2 (K down to the floor, a prior 10x too small, a task that stays
  inside K) with a true disturbance the prior does not cover: the standard supervisor
  against the validated one, same flight, same seed.

The supervisors decide at the command rate (30 Hz) by the sampled-data rule of
:mod:`reachaudit.replay.supervisors` (``rule="paper"``, with a ``threshold``, gives the
paper's continuous-time rule instead) and estimate the disturbance causally from the
noisy state estimates they are given. ``fig3.json`` also holds run 2 flown under the
standard supervisor with the same Omega1.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from ..core.errors import ReachauditError
from ..kernels.grid import Grid
from ..kernels.safeset import SafeSet
from ..kernels.sampled import SampledSettings
from ..kernels.solver import DisturbanceBox, SolverSettings, solve
from ..pipeline.batches import BatchSettings
from ..pipeline.ingest import ingest_logs
from ..pipeline.learn import LearnSettings, learn
from ..pipeline.profiles import load_profile
from ..systems import System, load_system
from ..systems.tables import DisturbanceTable
from .campaign import simulate_campaign
from .counterfactual import metrics, tick_trace
from .loop import SupervisedLoop, state_noise
from .simulator import Truth
from .supervisors import DisturbanceBound, Supervisor


def live_loop(supervisor: Supervisor) -> SupervisedLoop:
    """A supervisor in the loop of a live simulated flight: the states it is given carry
    the simulator's estimation noise."""
    return SupervisedLoop(supervisor, state_noise(supervisor.system, True))


def compute_kernel(
    system: System, shape: tuple[int, ...], table: Path | None, accuracy: str = "fast"
) -> SafeSet:
    """The discriminating kernel under the prior (``table`` None) or a learned table, with
    its sampled-data kernel for the system's command period."""
    grid = Grid.for_system(system, shape)
    box = DisturbanceBox.prior(system) if table is None else DisturbanceBox.from_table(
        table, system, grid
    )  # fmt: skip
    sol = solve(system, grid, box, SolverSettings.with_accuracy(accuracy))
    if not sol.converged:
        raise ReachauditError(f"kernel {shape} did not converge (residual {sol.residual:.2e})")
    safe = SafeSet.from_solution(system, sol, sampled=SampledSettings.for_system(system))
    problem = safe.problem(system)
    if problem is not None:
        raise ReachauditError(f"kernel {shape}: {problem}")
    return safe


@dataclass
class Run:
    """One supervised flight: its log, true trajectory, per-tick trace and metrics."""

    name: str
    log: Path
    truth: Truth
    trace: pl.DataFrame
    metrics: dict[str, Any]


def fly(
    system: System,
    out: Path,
    name: str,
    supervisor: Supervisor,
    effects: Mapping[str, Any],
    seed: int,
    duration: float,
) -> Run:
    """Fly one supervised flight, write it as a log under ``out/name``."""
    hook = live_loop(supervisor)
    hook.reset()
    (record,) = simulate_campaign(
        system, out / name, 1, duration, effects, seed=seed, supervise=lambda _: hook
    )
    trace = tick_trace(system, record.truth, hook.decisions)
    return Run(name, record.path, record.truth, trace,
               metrics(system, record.truth, trace, supervisor, "truth"))  # fmt: skip


def learn_tables(system: System, logs: list[Path], out: Path, seed: int) -> list[Path]:
    """Ingest ``logs`` and learn one GP batch per flight (cumulative); the table paths."""
    result = ingest_logs(logs, system, load_profile(system.name), out / "ingest",
                         BatchSettings(seed=seed))  # fmt: skip
    if result.failures:
        raise ReachauditError(f"ingest failed: {result.failures}")
    models = learn(system, result, out, LearnSettings(seed=seed, restarts=1))
    return [out / f"batch_{b.index}" / "disturbance.npz" for b in models]


def _inside(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of the set ``a`` (bool grid) that lies in ``b``."""
    return float(np.sum(a & b) / max(np.sum(a), 1))


def fig34(
    out: Path,
    shape: tuple[int, ...] = (41, 41, 41),
    seed: int = 3,
    duration: float = 60.0,
    effects: Mapping[str, Any] | None = None,
    rule: str = "sampled",
    threshold: float = 0.0,
) -> dict[str, Any]:
    """Runs 1 and 2 of experiment 1 and the kernels Omega0, Omega1, Omega2; run 2 is
    also flown under the standard supervisor for comparison."""
    effects = dict(effects or {"ground_effect": 0.4, "linear_drag": 0.3})
    q = load_system("quadrotor")
    timings: dict[str, float] = {}
    t = time.perf_counter()
    omega0 = compute_kernel(q, shape, None)
    timings["omega0"] = time.perf_counter() - t
    run1 = fly(q, out, "run1", Supervisor("validated", q, omega0, DisturbanceBound(q), rule,
                                          threshold), effects, seed, duration)  # fmt: skip
    (table1,) = learn_tables(q, [run1.log], out / "learn1", seed)
    t = time.perf_counter()
    omega1 = compute_kernel(q, shape, table1)
    timings["omega1"] = time.perf_counter() - t
    bound1 = DisturbanceBound(q, DisturbanceTable.load(table1, q))
    run2 = fly(q, out, "run2", Supervisor("validated", q, omega1, bound1, rule, threshold),
               effects, seed, duration)  # fmt: skip
    run2_standard = fly(q, out, "run2_standard", Supervisor("standard", q, omega1, bound1, rule,
                        threshold), effects, seed, duration)  # fmt: skip
    tables = learn_tables(q, [run1.log, run2.log], out / "learn2", seed)
    omega2 = compute_kernel(q, shape, tables[-1])
    V_L = float(run2.metrics["final_V_L"])
    sets = {"omega0": omega0.V >= 0, "omega1": omega1.V >= 0, "omega2": omega2.V >= 0,
            "omega1_contracted": omega1.V >= V_L}  # fmt: skip
    for name, s in (("omega0", omega0), ("omega1", omega1), ("omega2", omega2)):
        s.save(out / f"{name}.npz")
    doc = {
        "effects": effects, "seed": seed, "grid": list(shape),
        "rule": rule, "threshold": threshold,
        "runs": {"run1": run1.metrics, "run2": run2.metrics,
                 "run2_standard": run2_standard.metrics},
        "volume_fraction": {k: float(np.mean(v)) for k, v in sets.items()},
        "omega0_inside_omega2": _inside(sets["omega0"], sets["omega2"]),
        "omega2_inside_omega1": _inside(sets["omega2"], sets["omega1"]),
        "contracted_V_L": V_L,
        "kernel_seconds": timings,
    }  # fmt: skip
    return {
        "doc": doc,
        "runs": [run1, run2, run2_standard],
        "sets": (omega0, omega1, omega2),
        "V_L": V_L,
    }


def fig5(
    out: Path,
    shape: tuple[int, ...] = (41, 41, 41),
    seed: int = 5,
    duration: float = 60.0,
    effects: Mapping[str, Any] | None = None,
    rule: str = "sampled",
    threshold: float = 0.0,
) -> dict[str, Any]:
    """Experiment 2: a prior 10x too small, standard against validated, same flight, on a
    task that stays inside K. The true plant has a bias of -2 m/s^2 (ten times the
    prior's bound: a payload a fifth heavier than the model) and ground effect."""
    effects = dict(effects or {"bias": -2.0, "ground_effect": 0.4})
    q = load_system("quadrotor:experiment2")  # its task stays inside K (the system file)
    omega0 = compute_kernel(q, shape, None)
    runs = [
        fly(q, out, kind, Supervisor(kind, q, omega0, DisturbanceBound(q), rule, threshold),
            effects, seed, duration)
        for kind in ("standard", "validated")
    ]  # fmt: skip
    doc = {"effects": effects, "seed": seed, "grid": list(shape), "variant": "experiment2",
           "task": {k: q.simulator["gains"][k] for k in ("dive_min", "dive_max", "dash_min",
                                                          "dash_max")},
           "rule": rule, "threshold": threshold,
           "standard": runs[0].metrics, "validated": runs[1].metrics}  # fmt: skip
    return {"doc": doc, "runs": runs, "omega0": omega0}
