"""Severity that matches the evidence: a shallow exit is a WARN, a deep one or a collision
a FAIL (replay/severity.py)."""

from __future__ import annotations

import numpy as np
import pytest

from reachaudit.audit import recorded_verdict, verdict
from reachaudit.kernels.grid import Grid
from reachaudit.replay.counterfactual import logged_metrics
from reachaudit.replay.severity import exit_tolerance
from reachaudit.systems import load_system

QUAD = load_system("quadrotor")


def _flight(dip: float, seconds: float, noise: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A 100 Hz hover at 1.5 m, its altitude logged with ``noise`` [m], with one dip to
    ``z_lo - dip`` lasting ``seconds``."""
    t = np.arange(0.0, 10.0, 0.01)
    z = 1.5 + np.random.default_rng(0).normal(0.0, noise, len(t))
    low = (t >= 5.0) & (t < 5.0 + seconds - 1e-9)
    z[low] = QUAD.constants["z_lo"] - dip
    X = np.column_stack([z, np.zeros(len(t)), np.full(len(t), 420.0)])
    return t, X


def _judge(t: np.ndarray, X: np.ndarray, tolerance: dict | None) -> tuple[str, str]:
    metrics = logged_metrics(QUAD, t, X)
    return recorded_verdict(metrics, tolerance)


def test_a_5_mm_25_ms_exit_is_a_warn_and_a_10_cm_exit_a_fail() -> None:
    """On the default grid (z every 8 cm: half a cell is 4 cm) a 5 mm exit is within
    what the evidence resolves, a 10 cm one is not."""
    grid = Grid.for_system(QUAD)
    shallow, deep = _flight(0.005, 0.025), _flight(0.10, 0.025)
    tol = exit_tolerance(QUAD, grid, shallow[1])
    assert tol["grid"] == pytest.approx(0.5 * 3.2 / 40)  # half a cell of z, l's slope 1
    kind, why = _judge(*shallow, tol)
    assert kind == "WARN" and "0.005 deep" in why and "half a grid cell 0.04" in why
    assert _judge(*deep, exit_tolerance(QUAD, grid, deep[1]))[0] == "FAIL"
    # with the rule switched off the shallow exit fails too: the rule is what moves it
    assert _judge(*shallow, None)[0] == "FAIL"


def test_the_state_estimate_s_noise_widens_the_tolerance_on_a_fine_grid() -> None:
    """On a grid fine enough that half a cell is 1 mm, a 5 mm exit in a flight whose
    altitude is logged with 5 mm of noise is still a WARN (twice the noise: 1 cm); the
    same exit in a clean log is a FAIL."""
    fine = Grid.for_system(QUAD, (1601, 5, 5))
    noisy = _flight(0.005, 0.025, noise=0.005)
    tol = exit_tolerance(QUAD, fine, noisy[1])
    assert tol["noise"] == pytest.approx(0.010, rel=0.15) and tol["grid"] < 0.0011
    assert _judge(*noisy, tol)[0] == "WARN"
    clean = _flight(0.005, 0.025)
    assert _judge(*clean, exit_tolerance(QUAD, fine, clean[1]))[0] == "FAIL"


def test_a_collision_is_a_fail_however_shallow() -> None:
    """Contact with the floor is never softened: a 1 mm collision is a FAIL."""
    t, X = _flight(0.0, 0.05)
    X[(t >= 5.0) & (t < 5.05), 0] = QUAD.constants["z_floor"] - 0.001
    metrics = logged_metrics(QUAD, t, X)
    assert metrics["collisions"] == 1
    tol = {"tolerance": 1.0, "grid": 1.0, "noise": 0.0}
    assert recorded_verdict(metrics, tol)[0] == "FAIL"
    assert verdict(metrics | {"contractions": 0}, True, tol)[0] == "FAIL"


def test_a_replay_s_shallow_exits_do_not_make_the_audit_unsafe() -> None:
    """A supervised replay's verdict follows the same rule: WARN within the tolerance,
    FAIL beyond it (and only a FAIL makes exit code 1)."""
    base = {"collisions": 0, "violations": 2, "time_outside_K": 0.05, "events": [],
            "contractions": 0, "safe_control_fraction": 0.1}  # fmt: skip
    tol = {"tolerance": 0.04, "grid": 0.04, "noise": 0.001}
    assert verdict(base | {"worst_depth": 0.004}, True, tol)[0] == "WARN"
    assert verdict(base | {"worst_depth": 0.1}, True, tol)[0] == "FAIL"
    assert verdict(base | {"worst_depth": 0.004}, True, None)[0] == "FAIL"


def test_a_quantised_encoder_s_noise_is_not_zero() -> None:
    """Positions in counts of 1 mm, mostly flat with single-count flicker: the robust
    third-difference estimate is 0, the tolerance's noise term is not."""
    grid = Grid.for_system(QUAD, (1601, 5, 5))
    t, X = _flight(0.0, 0.0)
    flicker = np.random.default_rng(1).random(len(t)) < 0.1
    X[:, 0] = np.round((1.5 + 0.001 * flicker) / 0.001) * 0.001
    assert exit_tolerance(QUAD, grid, X)["noise"] > 0.0002
