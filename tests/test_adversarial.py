"""The supervisors against the disturbances that hurt most inside their bound.

Both systems at their logged control rates (30 Hz, 50 Hz), under the prior kernel and
under a kernel learned from two flights (the demo's audit of the bundled samples, which
the ``demo`` fixture runs once for the test run), with the plant's disturbance chosen by
an adversary inside the kernel's own D(x) (so the truth lies in the learned bound): a
bias at 80% of the bound either way, the worst case ``d* = argmin dW/dx . G_d d``
updated eight times a period, and bang-bang switching every 0.5 s (off the tick grid).
Three seeds each in the default run, seven more with ``-m slow`` (the seed draws the task:
its dives, dashes and set-points), both supervisors: no exit from K and no collision
under the sampled-data rule. The paper's
continuous-time rule on the same cases leaves K (the README gives the numbers).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from reachaudit.kernels.safeset import SafeSet
from reachaudit.replay.adversaries import LEARNED_FROM, adversaries, stress
from reachaudit.replay.supervisors import DisturbanceBound
from reachaudit.systems import System, load_system
from reachaudit.systems.tables import DisturbanceTable

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"

#: The seeds of the default run and the opt-in rest (``benchmarks/adversarial.py`` flies
#: all ten for the reference table).
SEEDS = [range(3), pytest.param(range(3, 10), marks=pytest.mark.slow, id="range(3, 10)")]
DURATION = 20.0  # s: each seed's task has two to four dives and dashes (or set-points)


@pytest.fixture(scope="module", params=["quadrotor", "cartpole"])
def kernels(request, demo) -> tuple[System, dict[str, tuple[SafeSet, DisturbanceBound]]]:
    """A system with its prior kernel and a kernel learned from two flights, each with
    its D(x): the demo's audit of the bundled samples, Omega_0 and Omega_2 with batch 2's
    table (its first two flights, flown with the effects of ``LEARNED_FROM``, as
    ``stress_kernels`` simulates them for the benchmark), each checked as that
    function checks its own."""
    system = load_system(request.param)
    audit = demo[0] / request.param
    truth = json.loads((SAMPLE / request.param / "truth.json").read_text())
    for flight in truth["flights"][:2]:  # the effects the benchmark's kernel learns
        flown = {name: next(iter(p.values())) for name, p in flight["effects"].items()}
        assert flown == LEARNED_FROM[system.name][0], flown
    sets = {}
    for which, k in (("prior", 0), ("learned", 2)):
        safe = SafeSet.load(audit / "kernels" / f"omega_{k}.npz")
        assert safe.converged and safe.problem(system) is None, (which, safe.problem(system))
        path = audit / "learn" / f"batch_{k}" / "disturbance.npz"
        table = DisturbanceTable.load(path, system) if k else None
        sets[which] = safe, DisturbanceBound(system, table)
    return system, sets


@pytest.mark.parametrize("seeds", SEEDS)
@pytest.mark.parametrize("which", ["prior", "learned"])
def test_sampled_supervisors_never_leave_K_under_the_worst_disturbances_inside_D(
    kernels, which: str, seeds: range
) -> None:
    system, sets = kernels
    safe, bound = sets[which]
    failures, overrides = [], []
    for name, adversary in adversaries(system, safe, bound).items():
        for seed in seeds:
            for kind in ("standard", "validated"):
                m = stress(system, safe, bound, kind, "sampled", adversary, seed, DURATION)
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
    for name, adversary in adversaries(system, safe, bound).items():
        if name.startswith("bang"):
            continue
        for seed in range(3):
            m = stress(system, safe, bound, "standard", "paper", adversary, seed, DURATION)
            exits += m["violations"]
            assert all(e["cause"] == "late_switch" for e in m["events"]), m["events"]
    assert exits > 0
