"""PGSD (paper eqs. 12-16): the gradient against finite differences, the barrier, S."""

from __future__ import annotations

import numpy as np
import pytest

from reachaudit.replay.pgsd import (
    Horizon,
    barrier,
    barrier_gradient,
    cartpole_features,
    pgsd_gradient,
    signed_derivative,
)
from reachaudit.systems import load_system

DT, H, Q, X_STAR, GAMMA, V_L = 0.05, 40, 2.0, 0.3, 0.002, 0.1


def _V(x: float) -> float:
    return 1.0 - x * x  # K = {|x| < 1}


def _rollout(theta: np.ndarray) -> Horizon:
    """x_{t+1} = x_t + dt u_t, u_t = theta . [x_t, 1]."""
    x = np.empty(H + 1)
    x[0] = -0.4
    u, phi = np.empty((H, 1)), np.empty((H, 2))
    for t in range(H):
        phi[t] = [x[t], 1.0]
        u[t] = theta @ phi[t]
        x[t + 1] = x[t] + DT * u[t, 0]
    V = np.array([_V(v) for v in x])
    dV = (-2.0 * x)[:, None]
    return Horizon(x[:, None], u, phi, V, dV, V_L)


def _cost(h: Horizon, gamma: float) -> float:
    x = h.x[1:, 0]
    return float(np.sum(0.5 * Q * (x - X_STAR) ** 2 - gamma * np.log(h.V[1:] - V_L)))


@pytest.mark.parametrize("gamma", [0.0, GAMMA])
def test_gradient_is_the_open_loop_gradient_through_the_signed_derivative(gamma: float) -> None:
    """On an integrator d x_t' / d u_t = dt exactly (S = 1), so eqs. 14b/14c/16 equal the
    finite-difference gradient of J in each control, chained with the features, over dt H."""
    theta = np.array([-1.5, 0.2])
    h = _rollout(theta)
    got = pgsd_gradient(
        h, np.array([[1.0]]), np.array([[Q]]), np.zeros((1, 1)), np.array([X_STAR]), gamma=gamma
    )
    eps, fd = 1e-6, np.zeros(H)
    for t in range(H):
        # an open-loop nudge of u_t alone: later controls keep their recorded values
        plus, minus = h.u.copy(), h.u.copy()
        plus[t] += eps
        minus[t] -= eps
        fd[t] = (_cost(_replay(h, plus), gamma) - _cost(_replay(h, minus), gamma)) / (2 * eps)
    want = (fd[:, None] * h.phi).sum(axis=0)[None, :] / (DT * H)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-9)


def _replay(h: Horizon, u: np.ndarray) -> Horizon:
    x = np.empty(H + 1)
    x[0] = h.x[0, 0]
    for t in range(H):
        x[t + 1] = x[t] + DT * u[t, 0]
    return Horizon(x[:, None], u, h.phi, np.array([_V(v) for v in x]), None, V_L)


def test_barrier_and_its_gradient_in_closed_form() -> None:
    assert barrier(0.6, 0.1, 0.002) == pytest.approx(-0.002 * np.log(0.5))
    assert barrier(0.1, 0.1, 0.002) == np.inf and barrier(0.05, 0.1, 0.002) == np.inf
    # d/dx of -gamma log(V(x) - V_L) by finite differences, V = 1 - x^2
    x, eps = 0.35, 1e-6
    fd = (barrier(_V(x + eps), V_L, GAMMA) - barrier(_V(x - eps), V_L, GAMMA)) / (2 * eps)
    assert barrier_gradient(_V(x), np.array([-2 * x]), V_L, GAMMA)[0] == pytest.approx(fd, rel=1e-6)
    # the barrier pushes away from the boundary: its gradient grows as V nears V_L
    near = barrier_gradient(V_L + 1e-3, np.array([1.0]), V_L, GAMMA)
    far = barrier_gradient(V_L + 1.0, np.array([1.0]), V_L, GAMMA)
    assert abs(near[0]) == pytest.approx(1000 * abs(far[0]))


def test_signed_derivative_of_the_cart_pole() -> None:
    """Thrust pushes the cart forward; with the pole up (theta clockwise) the pole tips
    back, so its angle falls: one nonzero sign per row."""
    cart = load_system("cartpole")
    S = signed_derivative(cart, np.zeros(4), np.zeros(1))
    np.testing.assert_array_equal(S[:, 0], [1.0, 1.0, -1.0, -1.0])


def test_cartpole_features_switch_at_the_horizon() -> None:
    x_star = np.array([0.25, 0.0, 0.0, 0.0])
    up = cartpole_features(np.array([0.1, 0.2, 0.3, -0.4]), x_star)
    assert np.allclose(up[:5], [-0.15, 0.2, 0.3, -0.4, 0.1]) and not up[5:].any()
    down = cartpole_features(np.array([-0.2, 0.5, 3.0, 1.0]), x_star)
    assert not down[:5].any()
    assert np.allclose(down[5:8], [-0.45, 0.5, 0.2])
    # angle error 3.0 and positive angular velocity: the "same sign" feature
    assert down[8] == pytest.approx(3.0) and down[9] == 0.0


def test_signed_derivative_flips_with_the_pole_below_the_horizon() -> None:
    cart = load_system("cartpole")
    S = signed_derivative(cart, np.array([0.0, 0.0, np.pi, 0.0]), np.zeros(1))
    np.testing.assert_array_equal(S[:, 0], [1.0, 1.0, 1.0, 1.0])


def test_per_tick_signed_derivative_and_overridden_ticks() -> None:
    """A constant per-tick S equals the fixed S; ticks where the supervisor applied u*
    drop out of eq. 14b: the same gradient as leaving those features out."""
    h = _rollout(np.array([-1.5, 0.2]))
    args = (np.array([[Q]]), np.zeros((1, 1)), np.array([X_STAR]))
    fixed = pgsd_gradient(h, np.array([[1.0]]), *args, gamma=GAMMA)
    per_tick = pgsd_gradient(h, np.ones((H, 1, 1)), *args, gamma=GAMMA)
    np.testing.assert_allclose(per_tick, fixed)
    applied = np.arange(H) % 3 != 0
    h.applied = applied
    masked = pgsd_gradient(h, np.array([[1.0]]), *args, gamma=GAMMA)
    h.applied, h.phi = None, h.phi * applied[:, None]
    np.testing.assert_allclose(masked, pgsd_gradient(h, np.array([[1.0]]), *args, gamma=GAMMA))


def test_barrier_gradient_moves_the_policy_away_from_the_boundary() -> None:
    """Near the upper edge of K = {|x| < 1} the barrier term makes the step of eq. 14a
    lower the control there, so the state turns back inside (V rises)."""
    h = _rollout(np.array([0.0, 2.0]))  # drives x from -0.4 up to 1.2: past the edge
    h.x, h.V = h.x[:14], h.V[:14]  # x reaches 0.9: V - V_L still > 0
    h.u, h.phi, h.grad_v = h.u[:13], h.phi[:13], h.grad_v[:14]
    args = (np.array([[1.0]]), np.array([[1.0]]), np.zeros((1, 1)), np.array([0.0]))
    plain = pgsd_gradient(h, *args, gamma=0.0)[0]
    safe = pgsd_gradient(h, *args, gamma=GAMMA)[0]
    # the bias feature (always 1): a larger gradient means a lower control after the step
    assert safe[1] > plain[1] > 0


def test_a_state_past_the_critical_level_needs_a_floor() -> None:
    h = _rollout(np.array([0.0, 2.0]))  # x leaves K: V - V_L < 0 at the end
    args = (np.array([[1.0]]), np.array([[Q]]), np.zeros((1, 1)), np.array([X_STAR]))
    with pytest.raises(ValueError, match="barrier is infinite"):
        pgsd_gradient(h, *args, gamma=GAMMA)
    assert np.isfinite(pgsd_gradient(h, *args, gamma=GAMMA, gap_floor=1e-3)).all()
