"""Online validation as a deployed supervisor runs it, and attributed exits and collisions."""

from __future__ import annotations

import numpy as np
import pytest

from reachaudit.kernels.grid import Grid
from reachaudit.kernels.safeset import SafeSet
from reachaudit.kernels.sampled import SampledSettings
from reachaudit.kernels.solver import SolverSettings, solve
from reachaudit.replay.adversaries import BangBang
from reachaudit.replay.counterfactual import metrics, tick_trace
from reachaudit.replay.estimation import CausalEstimate
from reachaudit.replay.loop import SupervisedLoop, state_noise
from reachaudit.replay.simulator import simulate_flight
from reachaudit.replay.supervisors import (
    Adaptation,
    DisturbanceBound,
    Measurement,
    Supervisor,
    reliability_margin,
)
from reachaudit.systems import load_system

QUAD = load_system("quadrotor")
PERIOD = 1.0 / QUAD.rates["cmd"]


@pytest.fixture(scope="module")
def omega0() -> SafeSet:
    """The quadrotor's prior kernel at the system file's grid, with its sampled kernel."""
    sol = solve(QUAD, Grid.for_system(QUAD), settings=SolverSettings.with_accuracy("fast"))
    return SafeSet.from_solution(QUAD, sol, sampled=SampledSettings.for_system(QUAD))


class _Recorder:
    """A ``supervise`` hook that only estimates: the task's control passes unchanged."""

    def __init__(self, estimator: CausalEstimate, noise: np.ndarray | None = None) -> None:
        self.estimator, self.noise = estimator, noise
        self.rng = np.random.default_rng(5)
        self.d: list[np.ndarray] = []
        self.sd: list[np.ndarray] = []

    def __call__(self, t: float, x: np.ndarray, u: np.ndarray, d_last: np.ndarray) -> np.ndarray:
        seen = x if self.noise is None else x + self.rng.normal(0.0, self.noise)
        d, sd = self.estimator.observe(seen)
        self.estimator.hold(u)
        self.d.append(d)
        self.sd.append(sd)
        return u


def test_causal_estimate_is_the_mean_disturbance_of_its_trailing_window() -> None:
    """Against the plant's own disturbance (switching between -1.5 and +1.5 every second,
    plus a bias), the estimate at each tick equals the true disturbance averaged over the
    window just past: causal, lagging by half its window, NaN until a window is seen."""
    est = CausalEstimate(QUAD, PERIOD, window=0.2)
    hook = _Recorder(est)
    bound = DisturbanceBound(QUAD)
    switch = BangBang(bound, every=1.0)
    adversary = type(
        "Scaled", (), {"updates_per_tick": 8, "__call__": lambda self, t, x: 0.75 * switch(t, x)}
    )()
    truth = simulate_flight(QUAD, {"bias": -0.3}, duration=6.0, seed=2, noise=False,
                            supervise=hook, adversary=adversary)  # fmt: skip
    d = np.array(hook.d)
    N = est.ticks
    assert N == 6 and est.lag == pytest.approx(0.1)
    assert np.all(np.isnan(d[:N, 0])) and np.all(np.isfinite(d[N:, 0]))
    per = len(truth.t) // len(truth.cmd_t)
    for k in range(N, len(truth.cmd_t)):
        window = truth.d[(k - N) * per : k * per, 0].mean()
        assert d[k, 0] == pytest.approx(window, abs=0.01), k
        assert abs(d[k, 1]) < 1e-3  # nothing on the rotor channel


def test_causal_estimate_noise_matches_its_prediction() -> None:
    """White noise on the states the supervisor sees (the simulator's estimation noise):
    the spread of the estimate over a flight against the predicted standard deviation."""
    noise = state_noise(QUAD, True)
    est = CausalEstimate(QUAD, PERIOD, window=0.2, state_noise=noise)
    hook = _Recorder(est, noise)
    truth = simulate_flight(QUAD, {}, duration=60.0, seed=3, noise=False, supervise=hook)
    # the unsupervised task hits the floor: a contact is a real force, left out here
    touched = truth.contact.reshape(len(truth.cmd_t), -1).any(axis=1)
    near = np.convolve(touched, np.ones(est.ticks + 2), mode="full")[: len(touched)] > 0
    keep = ~near
    keep[: est.ticks] = False
    d, sd = np.array(hook.d)[keep], np.array(hook.sd)[keep]
    assert keep.sum() > 1000
    measured = d.std(axis=0)
    assert measured == pytest.approx(sd[0], rel=0.2), (measured, sd[0])
    assert 0.05 < sd[0, 0] < 0.5  # m/s^2: the accel channel from 30 Hz estimates


def _validated_flight(omega0: SafeSet, effects: dict, tolerance: bool = True):
    """A 20 s quadrotor flight under the validated supervisor at the prior; its margins."""
    sup = Supervisor("validated", QUAD, omega0, DisturbanceBound(QUAD))
    loop = SupervisedLoop(sup, state_noise(QUAD, False), np.array([0.02, 0.5]))
    loop.reset()
    seen = []
    decide = sup.decide

    def spy(x, u, measured=None):
        seen.append(measured)
        return decide(x, u, measured)

    sup.decide = spy  # type: ignore[method-assign]
    truth = simulate_flight(QUAD, effects, duration=20.0, seed=4, noise=False, supervise=loop)
    m = metrics(QUAD, truth, tick_trace(QUAD, truth, loop.decisions), sup, "truth")
    measured = [s for s in seen if s is not None]  # None: no full window seen yet
    assert len(measured) > 0.9 * len(seen)
    margins = np.array([s.margin for s in measured])
    bare = np.array([reliability_margin(s.d, s.lo, s.hi) for s in measured])
    return m, margins, bare


def test_a_channel_with_no_width_takes_part_in_the_margin(omega0: SafeSet) -> None:
    """The rotor channel's prior is {0}: a rotor loop 20% slower than modelled (actuator
    lag k = 0.8) is an inconsistency there that the validated supervisor now sees and
    contracts on; left out of the margin (the old rule) it goes unseen. Without the
    effect the same flight does not contract."""
    m, margins, bare = _validated_flight(omega0, {"actuator_lag": 0.8})
    assert m["contractions"] >= 1 and np.nanmin(margins) < 0
    assert np.nanmin(bare) > QUAD.lambda_L  # the accel channel alone is consistent
    clean, margins, _ = _validated_flight(omega0, {})
    assert clean["contractions"] == 0 and np.nanmin(margins) > QUAD.lambda_L


def _fly(omega0: SafeSet, rule: str, effects: dict, initial=None, seed: int = 0, sup="standard"):
    s = Supervisor(sup, QUAD, omega0, DisturbanceBound(QUAD), rule)
    loop = SupervisedLoop(s, state_noise(QUAD, False))
    loop.reset()
    truth = simulate_flight(QUAD, effects, duration=30.0, seed=seed, noise=False,
                            supervise=loop, initial=initial)  # fmt: skip
    return metrics(QUAD, truth, tick_trace(QUAD, truth, loop.decisions), s, "truth")


def test_every_exit_and_collision_names_its_cause(omega0: SafeSet) -> None:
    # a bias of -3 m/s^2 where D0 allows 2: the model was wrong, on the accel channel
    wrong = _fly(omega0, "sampled", {"bias": -3.0})
    assert wrong["violations"] > 0
    assert {e["cause"] for e in wrong["events"]} == {"disturbance_outside_D"}
    assert all(e["detail"].startswith("accel: up to 1") for e in wrong["events"])
    # the paper's continuous-time rule at 30 Hz with the disturbance inside D0
    late = _fly(omega0, "paper", {"bias": -1.6})
    assert late["violations"] > 0
    assert {e["cause"] for e in late["events"]} == {"late_switch"}
    # falling at 4 m/s half a metre above K's floor: outside the kernel from the start
    outside = _fly(omega0, "sampled", {}, initial=np.array([1.0, -4.5, 280.0]))
    assert outside["events"] and outside["events"][0]["cause"] == "started_outside"
    for m in (wrong, late, outside):
        kinds = [e["kind"] for e in m["events"]]
        assert kinds.count("exit") == m["violations"]
        assert kinds.count("collision") == m["collisions"]
        assert all(e["t"] >= 0 and e["depth"] >= 0 and e["detail"] for e in m["events"])


def test_the_adaptive_level_keeps_its_long_run_bound_against_the_worst_measurements(
    omega0: SafeSet,
) -> None:
    """An adversary puts every measurement just outside the adapted box while it can
    (up to S = 3 half-widths: the most misses the update allows), in the accel channel
    and in the rotor channel of no width (judged by its noise tolerance), then near the
    centre.
    The rate outside the adapted box stays within alpha + (S + eta - 1) / (eta T) at
    every T; the level follows W up while the scale exceeds 1 and is released once it
    is back, where the paper's rule keeps it. A scale that did not adapt (eta ~ 0) lets
    the adversary miss every time, far beyond the bound."""
    x = np.array([1.0, 0.0, QUAD.u_max[0] * 0.6])  # hovering mid-range, inside the kernel
    u = np.array([QUAD.u_max[0] * 0.6])
    lo, hi = np.array([-2.0, 0.0]), np.array([2.0, 0.0])  # the prior D0: accel +/- 2
    tol = np.array([0.0, 0.1])  # the rotor channel, of no width, judged by its tolerance
    adapt = Adaptation(alpha=0.05, eta=0.05)
    sup = Supervisor("validated", QUAD, omega0, DisturbanceBound(QUAD), adapt=adapt)
    paper = Supervisor("validated", QUAD, omega0, DisturbanceBound(QUAD))
    S, levels = 3.0, []
    for t in range(2000):
        scale = sup.scale
        k = min(1.01 * scale, S) if t < 1000 else 0.05  # half-widths from the centre
        measured = Measurement(np.array([2.0 * k, 0.1 * k]), lo, hi, tol)
        sup.decide(x, u, measured)
        paper.decide(x, u, measured)
        levels.append(sup.V_L)
        report = sup.adaptation_report()
        bound = adapt.alpha + (S + adapt.eta - 1.0) / (adapt.eta * report["measurements"])
        assert report["outside_rate"] <= bound + 1e-12, (t, report)
        if t == 999:  # the bound is nearly attained: 0.090 of 0.091 (measured)
            assert sup.scale > 1.0 and sup.V_L > 0.0 and report["outside_rate"] > 0.08
    assert sup.scale <= 1.0 and sup.V_L == 0.0 and max(levels) > 0.0  # released
    assert paper.V_L > 0.0  # the paper's rule never lowers it
    assert report["rate_bound"] == pytest.approx(bound) and report["widest"] <= S + 1e-12
    stuck = Supervisor("validated", QUAD, omega0, DisturbanceBound(QUAD),
                       adapt=Adaptation(alpha=0.05, eta=1e-9))  # fmt: skip
    for _ in range(1000):
        stuck.decide(x, u, Measurement(np.array([min(1.01 * stuck.scale, S) * 2.0, 0.0]), lo, hi))
    T = stuck.adaptation_report()["measurements"]
    assert stuck.adaptation_report()["outside_rate"] > 0.05 + (S + 0.05 - 1.0) / (0.05 * T)
