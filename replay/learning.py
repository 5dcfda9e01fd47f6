"""The paper's cart-pole learning experiment (section V-A, Fig. 1), simulated.

PGSD learns the swing-up online for 100 s inside the supervised loop, once with the
plain quadratic cost (eq. 12) and once with the safety metric of eq. 15, from the same
seed: the same turbulence, noise and starting policy, so the runs differ only by the
barrier. The disturbance (Coulomb friction and turbulence) stays inside the prior
``D0 = [-5, 5]`` N under which the kernel is computed.

The supervisor decides at the command rate (50 Hz) by the sampled-data rule of
:mod:`reachaudit.replay.supervisors` (``rule="paper"`` with a ``threshold`` gives the
continuous-time rule of the paper, which needs a hand-picked threshold at 50 Hz).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from ..core.outputs import write_json
from ..kernels.safeset import SafeSet
from ..systems import System, load_system
from .counterfactual import metrics, tick_trace
from .paper import compute_kernel, live_loop
from .pgsd import LinearPolicy, PGSDLearner, PGSDSettings, cartpole_initial_theta
from .simulator import simulate_flight
from .supervisors import DisturbanceBound, Supervisor

#: The task of SYSTEMS.md: target state and cost weights (eq. 12).
X_STAR = np.array([0.25, 0.0, 0.0, 0.0])
Q = np.diag([1.0, 0.0, 2.0, 0.0])
R = np.zeros((1, 1))


@dataclass(frozen=True)
class LearningSettings:
    """One learning run: ``duration`` [s] of simulated time, PGSD's step size ``alpha``
    and ``horizon`` [control ticks], the safety weight ``gamma`` used with the metric,
    the supervisor, its ``rule`` and (paper rule) switching ``threshold`` [m, units of
    V], the true plant's ``effects`` and the moving-average ``window`` [s] of the figure."""

    duration: float = 100.0
    alpha: float = 0.003
    horizon: int = 50
    gamma: float = 0.002
    supervisor: str = "validated"
    rule: str = "sampled"
    threshold: float = 0.0
    effects: dict[str, float] = field(default_factory=lambda: {"coulomb_friction": 1.5})
    window: float = 10.0


@dataclass
class LearningRun:
    """One run: per-tick ``trace`` (true state, control, supervisor, ``cost``), the
    replay ``metrics`` plus ``final_cost``, and the learned ``policy``."""

    seed: int
    safety: bool
    trace: pl.DataFrame
    metrics: dict[str, Any]
    policy: LinearPolicy
    updates: int


def quadratic_cost(system: System, X: np.ndarray) -> np.ndarray:
    """``C = 1/2 (x - x*)^T Q (x - x*)`` (N,) of eq. 12 at states ``X`` (N, n), R = 0;
    angle errors wrapped to [-pi, pi)."""
    e = X - X_STAR
    for i in np.flatnonzero(system.periodic):
        e[:, i] = (e[:, i] + np.pi) % (2 * np.pi) - np.pi
    return 0.5 * np.einsum("ti,ij,tj->t", e, Q, e)


def moving_average(values: np.ndarray, t: np.ndarray, window: float) -> np.ndarray:
    """Trailing mean (N,) of ``values`` over ``(t - window, t]`` at each sample time."""
    c = np.concatenate([[0.0], np.cumsum(np.asarray(values, dtype=np.float64))])
    first = np.searchsorted(t, t - window, side="right")
    idx = np.arange(len(t))
    return (c[idx + 1] - c[first]) / (idx + 1 - first)


def learn_online(
    system: System, safe_set: SafeSet, seed: int, safety: bool, settings: LearningSettings
) -> LearningRun:
    """PGSD from the starting policy for ``settings.duration`` in the supervised loop,
    with the safety metric (``safety``) or without."""
    supervisor = Supervisor(settings.supervisor, system, safe_set, DisturbanceBound(system),
                            settings.rule, settings.threshold)  # fmt: skip
    hook = live_loop(supervisor)
    hook.reset()
    start = LinearPolicy(system, "cartpole", X_STAR, cartpole_initial_theta(system))
    pgsd = PGSDSettings(Q, R, settings.horizon, settings.alpha,
                        settings.gamma if safety else 0.0)  # fmt: skip
    learner = PGSDLearner(start, pgsd, hook.decisions, settings.threshold)
    truth = simulate_flight(system, settings.effects, settings.duration, seed,
                            controller=learner, supervise=hook)  # fmt: skip
    trace = tick_trace(system, truth, hook.decisions)
    X = trace.select(system.state_names).to_numpy()
    trace = trace.with_columns(pl.Series("cost", quadratic_cost(system, X)))
    m = metrics(system, truth, trace, supervisor, "truth")
    t, cost = trace["t"].to_numpy(), trace["cost"].to_numpy()
    m["final_cost"] = float(moving_average(cost, t, settings.window)[-1])
    m["max_abs_position"] = float(np.max(np.abs(truth.x[:, system.state_index("p")])))
    policy = LinearPolicy(system, "cartpole", X_STAR, learner.theta)
    return LearningRun(seed, safety, trace, m, policy, len(learner.history) - 1)


def _summary(runs: list[LearningRun]) -> dict[str, Any]:
    """Per-seed lists, their means and spreads (CLI.md ``fig1.json``)."""
    sf = [r.metrics["safe_control_fraction"] for r in runs]
    fc = [r.metrics["final_cost"] for r in runs]
    return {
        "seeds": [r.seed for r in runs],
        "safe_control_fraction": sf,
        "final_cost": fc,
        "mean_safe_control_fraction": float(np.mean(sf)),
        "std_safe_control_fraction": float(np.std(sf)),
        "mean_final_cost": float(np.mean(fc)),
        "std_final_cost": float(np.std(fc)),
        "runs": [r.metrics for r in runs],
    }


def fig1(
    out: Path,
    seeds: list[int],
    shape: tuple[int, ...] | None = None,
    settings: LearningSettings | None = None,
) -> dict[str, Any]:
    """Both learning runs for every seed under the prior kernel; the kernel is written to
    ``out/omega0.npz`` and the learned policies to ``out/policies/``."""
    settings = settings or LearningSettings()
    system = load_system("cartpole")
    shape = tuple(shape or system.grid_shape)
    begin = time.perf_counter()
    safe_set = compute_kernel(system, shape, None)
    kernel_s = time.perf_counter() - begin
    runs: dict[bool, list[LearningRun]] = {True: [], False: []}
    for seed in seeds:
        for safety in (False, True):
            runs[safety].append(learn_online(system, safe_set, seed, safety, settings))
    safe_set.save(Path(out) / "omega0.npz")
    policies = Path(out) / "policies"
    policies.mkdir(parents=True, exist_ok=True)
    for safety, group in runs.items():
        for r in group:
            name = f"{'with' if safety else 'without'}_safety_seed{r.seed}.json"
            trained = {"seed": r.seed, "safety": safety, **asdict(settings)}
            write_json(policies / name, r.policy.to_dict(**trained), sort_keys=True, strict=True)
    doc = {
        "with_safety": _summary(runs[True]),
        "without_safety": _summary(runs[False]),
        "settings": asdict(settings),
        "grid": list(shape),
        "kernel_volume_fraction": safe_set.volume_fraction,
        "seconds": {"kernel": kernel_s, "total": time.perf_counter() - begin},
    }
    return {"doc": doc, "runs": runs, "safe_set": safe_set, "settings": settings}
