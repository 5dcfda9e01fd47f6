"""The simulator of the true plant: exact residuals, effects, contact, noise, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from reachaudit.core.errors import InputError
from reachaudit.replay.simulator import simulate_flight
from reachaudit.systems import load_system

QUAD = load_system("quadrotor")
CART = load_system("cartpole")


def _derivative(x: np.ndarray, dt: float) -> np.ndarray:
    """Fourth-order central difference along axis 0 (two samples lost at each end)."""
    out = np.full_like(x, np.nan)
    out[2:-2] = (x[:-4] - 8 * x[1:-3] + 8 * x[3:-1] - x[4:]) / (12 * dt)
    return out


def _held(times: np.ndarray, values: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Zero-order hold: the value set at the last of ``times`` not after ``at``."""
    idx = np.clip(np.searchsorted(times, at + 1e-12, side="right") - 1, 0, None)
    return values[idx]


def _commands_at(truth, at: np.ndarray) -> np.ndarray:
    return _held(truth.cmd_t, truth.cmd_u, at)


def _smooth_mask(truth, extra_switch_times: np.ndarray | None = None) -> np.ndarray:
    """Samples whose 5-point stencil sees no command switch, contact or signal step."""
    dt = truth.settings["dt"]
    ok = np.ones(len(truth.t), dtype=bool)
    ok[:3] = ok[-3:] = False
    switches = truth.cmd_t if extra_switch_times is None else np.r_[truth.cmd_t, extra_switch_times]
    for ts in switches:
        i = round(ts / dt)
        ok[max(i - 3, 0) : i + 3] = False
    for i in np.flatnonzero(truth.contact):
        ok[max(i - 3, 0) : i + 5] = False
    return ok


def _residual(system, truth) -> np.ndarray:
    """d_hat = pinv(G_d) (xdot - h - g u) at the simulated states."""
    xdot = _derivative(truth.x, truth.settings["dt"])
    u = _commands_at(truth, truth.t)
    H, G, GD = system.dynamics_batch(truth.x)
    rhs = xdot - H - np.einsum("nij,nj->ni", G, u)
    return np.einsum("nij,nj->ni", np.linalg.pinv(GD), rhs)


def test_no_effects_no_noise_residual_is_zero() -> None:
    for system, dur in ((QUAD, 20.0), (CART, 10.0)):
        truth = simulate_flight(system, {}, duration=dur, seed=4, noise=False)
        ok = _smooth_mask(truth)
        res = _residual(system, truth)[ok]
        assert ok.mean() > 0.5
        # 4th-order differences of an RK4 trajectory: errors far below any effect size.
        assert np.max(np.abs(res)) < 2e-4, system.name


def _quad_formula(name: str, z, vz, w, u, v, v0, p) -> tuple[int, np.ndarray]:
    """EFFECTS.md, written out again: (channel index, residual)."""
    kT, kp = 5.5556e-5, 1 / 0.15
    T = kT * w**2
    if name == "ground_effect":
        a = np.minimum((p / (4 * z)) ** 2, 0.5)
        return 0, T * a / (1 - a)
    if name == "ceiling_effect":
        a = np.minimum((p / (4 * (3.0 - z))) ** 2, 0.5)
        return 0, T * a / (1 - a)
    if name == "linear_drag":
        return 0, -p * vz
    if name == "quadratic_drag":
        return 0, -p * vz * np.abs(vz)
    if name == "thrust_gain":
        return 0, p * T
    if name == "battery_sag":
        return 0, T * ((v / v0) ** 2 - 1)
    if name == "bias":
        return 0, np.full_like(z, p)
    if name == "actuator_lag":
        return 1, (p - 1) * kp * (u - w)
    raise KeyError(name)


QUAD_CASES = [
    ("ground_effect", 0.5),
    ("ceiling_effect", 0.3),
    ("linear_drag", 0.4),
    ("quadratic_drag", 0.3),
    ("thrust_gain", -0.08),
    ("battery_sag", 2.0),
    ("bias", 0.4),
    ("actuator_lag", 0.7),
]


@pytest.mark.parametrize(("name", "value"), QUAD_CASES)
def test_quadrotor_effect_residual_matches_effects_md(name: str, value: float) -> None:
    truth = simulate_flight(QUAD, {name: value}, duration=15.0, seed=11, noise=False)
    ok = _smooth_mask(truth)
    res = _residual(QUAD, truth)
    z, vz, w = truth.x.T
    u = _commands_at(truth, truth.t)[:, 0]
    v = _held(truth.cmd_t, truth.signals["v"], truth.t)
    ch, want = _quad_formula(name, z, vz, w, u, v, 12.6, value)
    scale = max(np.max(np.abs(want[ok])), 1e-3)
    assert scale > 1e-2, f"{name} not excited by the flight"
    np.testing.assert_allclose(res[ok, ch], want[ok], atol=2e-4 + 1e-4 * scale)
    other = 1 - ch
    assert np.max(np.abs(res[ok, other])) < 2e-4


def _cart_formula(name: str, x, u, ulag, p) -> tuple[int, np.ndarray]:
    pdot, thd = x[:, 1], x[:, 3]
    if name == "coulomb_friction":
        return 0, p * np.tanh(pdot / 0.01)
    if name == "viscous_friction":
        return 0, p * pdot
    if name == "force_gain":
        return 0, (1 - p) * u
    if name == "actuator_delay":
        return 0, u - ulag
    if name == "pivot_damping":
        return 1, -p * thd / (0.1 * 0.5**2)
    raise KeyError(name)


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("coulomb_friction", 1.0),
        ("viscous_friction", 2.0),
        ("force_gain", 0.85),
        ("actuator_delay", 0.03),
        ("pivot_damping", 0.01),
    ],
)
def test_cartpole_effect_residual_matches_effects_md(name: str, value: float) -> None:
    truth = simulate_flight(CART, {name: value}, duration=8.0, seed=5, noise=False)
    delayed_switches = truth.cmd_t + (value if name == "actuator_delay" else 0.0)
    ok = _smooth_mask(truth, delayed_switches)
    if name == "coulomb_friction":  # tanh(pdot/0.01) is too steep to differentiate across 0
        ok &= np.abs(truth.x[:, 1]) > 0.05
    res = _residual(CART, truth)
    u = _commands_at(truth, truth.t)[:, 0]
    ulag = _commands_at(truth, truth.t - value)[:, 0] if name == "actuator_delay" else u
    ch, want = _cart_formula(name, truth.x, u, ulag, value)
    scale = np.max(np.abs(want[ok]))
    assert scale > 1e-2, f"{name} not excited by the flight"
    np.testing.assert_allclose(res[ok, ch], want[ok], atol=5e-4 + 1e-4 * scale)


def test_quadrotor_never_passes_floor_or_ceiling() -> None:
    truth = simulate_flight(QUAD, {"ground_effect": 0.2}, duration=60.0, seed=3)
    assert truth.x[:, 0].min() >= 0.2 - 1e-12
    assert truth.x[:, 0].max() <= 2.9 + 1e-12


def test_cart_end_stop_keeps_bob_velocity_across_the_rod() -> None:
    """A pinned massless rod passes only axial force: the bob's velocity normal to the
    rod is the same just before and after the cart stops dead."""
    ell = 0.5
    for th, thd, v in [(0.3, 1.0, 2.0), (-2.0, -3.0, -1.5), (2.9, 0.5, 0.7)]:
        x = np.array([0.6, v, th, thd])
        after = CART.module.impact(x)
        normal = np.array([math.cos(th), -math.sin(th)])
        bob_before = np.array([v + ell * math.cos(th) * thd, -ell * math.sin(th) * thd])
        bob_after = np.array([ell * math.cos(th) * after[3], -ell * math.sin(th) * after[3]])
        assert bob_before @ normal == pytest.approx(bob_after @ normal)


def test_cart_never_passes_end_stops() -> None:
    truth = simulate_flight(CART, {"force_gain": 1.2}, duration=20.0, seed=8)
    assert np.abs(truth.x[:, 0]).max() <= 0.6 + 1e-12


def test_turbulence_grows_near_the_floor() -> None:
    truth = simulate_flight(QUAD, {}, duration=60.0, seed=2)
    z, d = truth.x[:, 0], truth.d[:, 0]
    near, far = d[z < 0.4], d[z > 1.0]
    assert len(near) > 500
    assert np.std(near) > 2.0 * np.std(far)


def test_same_seed_same_flight_other_seed_other_flight() -> None:
    a = simulate_flight(QUAD, {"bias": 0.2}, duration=5.0, seed=9)
    b = simulate_flight(QUAD, {"bias": 0.2}, duration=5.0, seed=9)
    c = simulate_flight(QUAD, {"bias": 0.2}, duration=5.0, seed=10)
    np.testing.assert_array_equal(a.x, b.x)
    assert not np.array_equal(a.x, c.x)


def test_quadrotor_reference_leaves_k_towards_floor_and_ceiling() -> None:
    truth = simulate_flight(QUAD, {}, duration=60.0, seed=1)
    ref = truth.reference["ref"]
    assert ref.min() < 0.5 and ref.max() > 2.8
    assert (truth.cmd_u == QUAD.u_min).any() and (truth.cmd_u == QUAD.u_max).any()


def test_unknown_effect_or_parameter_is_a_clear_error() -> None:
    with pytest.raises(InputError, match="no effect 'wind'"):
        simulate_flight(QUAD, {"wind": 1.0}, duration=1.0)
    with pytest.raises(InputError, match="no parameter"):
        simulate_flight(QUAD, {"ground_effect": {"radius": 0.3}}, duration=1.0)
