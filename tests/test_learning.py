"""The cart-pole learning experiment (paper V-A, Fig. 1): PGSD in the supervised loop."""

from __future__ import annotations

import json

import numpy as np
import pytest

from reachaudit.replay.learning import (
    LearningSettings,
    learn_online,
    moving_average,
    quadratic_cost,
)
from reachaudit.replay.paper import compute_kernel
from reachaudit.replay.pgsd import LinearPolicy, cartpole_initial_theta
from reachaudit.systems import load_system


@pytest.fixture(scope="module")
def cart():
    return load_system("cartpole")


@pytest.fixture(scope="module")
def omega0(cart):
    return compute_kernel(cart, (17, 17, 16, 17), None)  # the coarsest whose W settles


def test_moving_average_is_the_trailing_window_mean() -> None:
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.uniform(0.01, 0.03, 400))
    v = rng.normal(size=400)
    got = moving_average(v, t, 0.5)
    want = [v[(t > ti - 0.5) & (t <= ti)].mean() for ti in t]
    np.testing.assert_allclose(got, want)


def test_quadratic_cost_of_eq_12(cart) -> None:
    X = np.array([[0.0, 0.0, np.pi, 0.0], [0.25, 3.0, 2 * np.pi + 0.1, 7.0]])
    # hanging at the origin: 1/2 (0.25^2 + 2 pi^2); at the target with a wrapped angle
    np.testing.assert_allclose(quadratic_cost(cart, X), [0.5 * (0.0625 + 2 * np.pi**2), 0.01])


def test_policy_file_round_trip_and_errors(cart, tmp_path) -> None:
    policy = LinearPolicy(cart, "cartpole", [0.25, 0, 0, 0], cartpole_initial_theta(cart))
    path = tmp_path / "policy.json"
    path.write_text(json.dumps(policy.to_dict(seed=3)))
    back = LinearPolicy.load(path, cart)
    x = np.array([0.1, -0.2, 0.3, 0.4])
    np.testing.assert_array_equal(back.command(0.0, x), policy.command(0.0, x))
    with pytest.raises(ValueError, match="not 'quadrotor'"):
        LinearPolicy.load(path, load_system("quadrotor"))
    with pytest.raises(ValueError, match="shape"):
        LinearPolicy(cart, "cartpole", [0.25, 0, 0, 0], np.zeros((1, 4)))
    path.write_text("{}")
    with pytest.raises(ValueError, match=r"policy\.json: not a policy file"):
        LinearPolicy.load(path, cart)


def test_pgsd_learns_to_swing_up_inside_the_track(cart, omega0) -> None:
    """The starting policy only balances, so without learning the pole hangs (cost 9.9);
    PGSD learns to pump it up within 30 s, with and without the safety metric, and the
    supervisor keeps the cart on the track."""
    frozen = learn_online(cart, omega0, 2, False, LearningSettings(duration=30.0, alpha=0.0))
    assert frozen.metrics["final_cost"] == pytest.approx(9.9, abs=0.2)
    for safety in (False, True):
        run = learn_online(cart, omega0, 2, safety, LearningSettings(duration=30.0))
        assert run.updates == 29  # one step per horizon of 1 s, the first after 1 s + 1 tick
        assert run.metrics["final_cost"] < 0.5 * frozen.metrics["final_cost"]
        assert run.metrics["collisions"] == 0 and run.metrics["max_abs_position"] < 0.5
        assert not np.array_equal(run.policy.theta, cartpole_initial_theta(cart))
