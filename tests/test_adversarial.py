"""The supervisors against the disturbances that hurt most inside their bound.

Both systems at their logged control rates (30 Hz, 50 Hz), under the prior kernel and
under a kernel learned from simulated flights, with the plant's disturbance chosen by
an adversary inside the kernel's own D(x) (so the truth lies in the learned bound): a
bias at 80% of the bound either way, the worst case ``d* = argmin dW/dx . G_d d``
updated eight times a period, and bang-bang switching every 0.5 s (off the tick grid).
Ten seeds each (the seed draws the task: its dives, dashes and set-points), both
supervisors: no exit from K and no collision under the sampled-data rule. The paper's
continuous-time rule on the same cases leaves K (the README gives the numbers).
"""

from __future__ import annotations

import numpy as np
import pytest

from reachaudit.kernels.safeset import SafeSet
from reachaudit.replay.adversaries import BangBang, Bias, WorstCase
from reachaudit.replay.campaign import simulate_campaign
from reachaudit.replay.counterfactual import _trace, metrics
from reachaudit.replay.loop import SupervisedLoop, state_noise
from reachaudit.replay.paper import compute_kernel, learn_tables
from reachaudit.replay.simulator import simulate_flight
from reachaudit.replay.supervisors import DisturbanceBound, Supervisor
from reachaudit.systems import System, load_system
from reachaudit.systems.tables import DisturbanceTable

SEEDS = range(10)
DURATION = 20.0  # s: each seed's task has two to four dives and dashes (or set-points)
#: What the learned kernels are learned from: the systems' usual unmodelled effects.
LEARNED_FROM = {
    "quadrotor": ({"ground_effect": 0.4, "linear_drag": 0.3}, 30.0),
    "cartpole": ({"coulomb_friction": 1.5}, 20.0),
}


@pytest.fixture(scope="module", params=["quadrotor", "cartpole"])
def kernels(request, tmp_path_factory) -> tuple[System, dict[str, tuple[SafeSet, object]]]:
    """A system with its prior kernel and a kernel learned from two simulated flights,
    each with its D(x)."""
    system = load_system(request.param)
    effects, duration = LEARNED_FROM[request.param]
    root = tmp_path_factory.mktemp(request.param)
    records = simulate_campaign(system, root / "logs", 2, duration, effects, seed=1)
    (_, table) = learn_tables(system, [r.path for r in records], root / "learn", 0)
    return system, {
        "prior": (compute_kernel(system, system.grid_shape, None), DisturbanceBound(system)),
        "learned": (compute_kernel(system, system.grid_shape, table),
                    DisturbanceBound(system, DisturbanceTable.load(table, system))),
    }  # fmt: skip


def _adversaries(system: System, safe: SafeSet, bound: DisturbanceBound) -> dict[str, object]:
    return {
        "bias +80%": Bias(bound, 0.8),
        "bias -80%": Bias(bound, -0.8),
        "worst case": WorstCase(system, safe, bound),
        "bang-bang 0.5 s": BangBang(bound, every=0.5, phase=0.013),
    }


def _fly(system, safe, bound, kind, rule, adversary, seed) -> dict:
    sup = Supervisor(kind, system, safe, bound, rule)
    loop = SupervisedLoop(sup, state_noise(system, False))
    loop.reset()
    truth = simulate_flight(system, {}, duration=DURATION, seed=seed, noise=False,
                            supervise=loop, adversary=adversary)  # fmt: skip
    return metrics(system, truth, _trace(system, truth, loop.decisions), sup, "truth")


@pytest.mark.parametrize("which", ["prior", "learned"])
def test_sampled_supervisors_never_leave_K_under_the_worst_disturbances_inside_D(
    kernels, which: str
) -> None:
    system, sets = kernels
    safe, bound = sets[which]
    failures, overrides = [], []
    for name, adversary in _adversaries(system, safe, bound).items():
        for seed in SEEDS:
            for kind in ("standard", "validated"):
                m = _fly(system, safe, bound, kind, "sampled", adversary, seed)
                overrides.append(m["safe_control_fraction"])
                if m["violations"] or m["collisions"]:
                    failures.append((name, seed, kind, m["worst_depth"], m["events"][:1]))
    assert not failures, failures
    assert np.mean(overrides) > 0.01  # the adversaries did push the flights to the edge


def test_the_papers_rule_leaves_K_on_the_same_cases(kernels) -> None:
    """The contrast: eq. 4 switching at V <= 0 every control period, prior kernel, the
    standard supervisor, three seeds of the bias and worst-case adversaries."""
    system, sets = kernels
    safe, bound = sets["prior"]
    exits = 0
    for name, adversary in _adversaries(system, safe, bound).items():
        if name.startswith("bang"):
            continue
        for seed in range(3):
            m = _fly(system, safe, bound, "standard", "paper", adversary, seed)
            exits += m["violations"]
            assert all(e["cause"] == "late_switch" for e in m["events"]), m["events"]
    assert exits > 0
