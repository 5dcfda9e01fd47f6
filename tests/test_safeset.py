"""Safe-set outputs: interpolation, safe control, the .npz file of CLI.md."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from reachaudit.kernels.grid import Grid
from reachaudit.kernels.safeset import SafeSet
from reachaudit.kernels.solver import SolverSettings, solve
from reachaudit.systems import load_system
from reachaudit.systems.tables import interpolate

DI = load_system(str(Path(__file__).parent / "systems" / "double_integrator.toml"))


@pytest.fixture(scope="module")
def di_safe_set() -> SafeSet:
    grid = Grid(
        np.array([-1.2, -2.0]), np.array([1.2, 2.0]), (81, 81), np.array([False, False]), ("x", "v")
    )
    return SafeSet.from_solution(DI, solve(DI, grid, settings=SolverSettings.with_accuracy("fast")))


def test_multilinear_interpolation_is_exact_for_multilinear_fields() -> None:
    lo, hi, shape = np.array([0.0, -1.0, 2.0]), np.array([1.0, 1.0, 3.0]), (5, 7, 6)
    grid = Grid(lo, hi, shape, np.array([False, False, False]), ("a", "b", "c"))
    P = grid.points()
    f = 1.0 + 2 * P[:, 0] - P[:, 1] + 0.5 * P[:, 2] + 3 * P[:, 0] * P[:, 1] * P[:, 2]
    args = (grid.lo, grid.dx, np.asarray(shape, dtype=np.int64), grid.periodic)
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = rng.uniform(lo, hi)
        want = 1.0 + 2 * x[0] - x[1] + 0.5 * x[2] + 3 * x[0] * x[1] * x[2]
        assert interpolate(f[None, :], *args, x)[0] == pytest.approx(want)
    # outside a non-periodic face the state is clamped to it
    assert interpolate(f[None, :], *args, np.array([2.0, 0.0, 2.5]))[0] == pytest.approx(
        interpolate(f[None, :], *args, np.array([1.0, 0.0, 2.5]))[0]
    )


def test_periodic_dimension_wraps() -> None:
    n = 16
    grid = Grid(
        np.array([-np.pi, 0.0]),
        np.array([np.pi, 1.0]),
        (n, 5),
        np.array([True, False]),
        ("th", "y"),
    )
    P = grid.points()
    f = np.cos(P[:, 0])[None, :]
    args = (grid.lo, grid.dx, np.asarray(grid.shape, dtype=np.int64), grid.periodic)
    # halfway between the last node (pi - dx) and the first (-pi, the same as pi)
    x = np.array([np.pi - 0.5 * grid.dx[0], 0.5])
    assert interpolate(f, *args, x)[0] == pytest.approx((-np.cos(grid.dx[0]) - 1.0) / 2)
    turned = x + np.array([2 * np.pi, 0.0])  # a whole turn later: the same value
    assert interpolate(f, *args, turned)[0] == pytest.approx(interpolate(f, *args, x)[0])


def test_safe_control_brakes_at_the_boundary(di_safe_set: SafeSet) -> None:
    # on the kernel's edge moving towards the right wall (v = sqrt(1 - x)): brake, u = -1;
    # towards the left wall: u = +1
    for state, want in (((0.5, 0.70), -1.0), ((-0.5, -0.70), 1.0)):
        V, dV, u = di_safe_set.at(np.array(state))
        assert abs(V) < 0.05 and u[0] == pytest.approx(want)
    V, dV, _ = di_safe_set.at(np.array([0.0, 0.0]))
    assert V > 0.5 and dV[0] == pytest.approx(0.0, abs=0.05)


def test_safe_set_file_round_trip(tmp_path, di_safe_set: SafeSet) -> None:
    path = di_safe_set.save(tmp_path / "safe.npz")
    with np.load(path, allow_pickle=False) as f:
        for key in (
            "V",
            "grid_min",
            "grid_max",
            "periodic",
            "dim_names",
            "converged",
            "iterations",
            "meta",
            "u_star",
            "dV",
        ):
            assert key in f.files
        meta = json.loads(str(f["meta"]))
        assert meta["system"] == "double_integrator" and meta["scheme"] == "eno2"
        assert f["dV"].shape == (2, 81, 81) and f["u_star"].shape == (1, 81, 81)
    loaded = SafeSet.load(path)
    x = np.array([0.3, -0.4])
    assert loaded.at(x)[0] == pytest.approx(di_safe_set.at(x)[0])
    assert loaded.volume_fraction == di_safe_set.volume_fraction
    assert list(tmp_path.iterdir()) == [path]


def test_slices_and_volume(di_safe_set: SafeSet) -> None:
    xa, xb, V = di_safe_set.slice2d((0, 1), {}, resolution=50)
    assert V.shape == (50, 50) and xa[0] == -1.2 and xb[-1] == 2.0
    exact = np.abs(xb[None, :]) <= np.sqrt(np.clip(1 - xa[:, None] * np.sign(xb[None, :]), 0, None))
    exact &= np.abs(xa[:, None]) <= 1
    assert np.mean((V >= 0) == exact) > 0.97
    assert 0.2 < di_safe_set.volume_fraction < 0.5
