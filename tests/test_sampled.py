"""The sampled-data kernel W: inside the exact kernel, invariant for a held control."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.interpolate import RegularGridInterpolator

from reachaudit.kernels.grid import Grid
from reachaudit.kernels.safeset import SafeSet
from reachaudit.kernels.sampled import (
    SampledSettings,
    Successors,
    best_worst,
    control_candidates,
    corner_offsets,
    padded,
    sampled_kernel,
    worst_per_control,
)
from reachaudit.kernels.solver import SolverSettings, solve
from reachaudit.systems import load_system

SYSTEMS = Path(__file__).parent / "systems"
DI = load_system(str(SYSTEMS / "double_integrator.toml"))
PERIOD = 0.05  # s: the double integrator has no command rate of its own


def _grid(n: int) -> Grid:
    return Grid(np.array([-1.2, -2.0]), np.array([1.2, 2.0]), (n, n), np.array([False] * 2),
                ("x", "v"))  # fmt: skip


def _exact(grid: Grid, dmax: float = 0.5) -> np.ndarray:
    """The exact kernel |v| <= sqrt(2 (1 - dmax)(1 - x sign v)) of x'' = u + d on the grid."""
    P = grid.points()
    x, v = P[:, 0], P[:, 1]
    room = np.sqrt(np.maximum(2 * (1 - dmax) * (1 - x * np.sign(v)), 0.0))
    return ((np.abs(x) <= 1) & (np.abs(v) <= room)).reshape(grid.shape)


def _inside_by(grid: Grid, inside: np.ndarray, dmax: float = 0.5) -> np.ndarray:
    """Per x column with |x| <= 0.9: how far [m/s] the set's top edge is below the exact."""
    x, v = grid.axis(0), grid.axis(1)
    gaps = []
    for i in np.flatnonzero(np.abs(x) <= 0.9):
        top = v[np.flatnonzero(inside[i])[-1]]
        gaps.append(np.sqrt(2 * (1 - dmax) * (1 - x[i])) - top)
    return np.array(gaps)


@pytest.fixture(scope="module")
def di_kernels() -> dict[str, tuple[Grid, np.ndarray]]:
    """The double integrator's V at 101^2 for both presets."""
    grid = _grid(101)
    return {acc: (grid, solve(DI, grid, settings=SolverSettings.with_accuracy(acc)).V)
            for acc in ("fast", "accurate")}  # fmt: skip


# Measured at 101^2 (cell 0.04 m/s in v), period 0.05 s: the fast preset's V >= 0 has 16
# nodes outside the exact kernel (its edge up to 0.012 m/s outside), the accurate one none
# (but 6 at 51^2); W has none for either at 51^2, 101^2 and 201^2, and its edge lies
# 0.010-0.071 m/s (fast, mean 0.040) and 0.022-0.059 m/s (accurate, mean 0.042) inside the
# exact one: about one cell (mean 0.022 m/s at 201^2, cell 0.02).
@pytest.mark.parametrize("accuracy", ["fast", "accurate"])
def test_sampled_kernel_of_every_preset_lies_inside_the_exact_kernel(di_kernels, accuracy):
    grid, V = di_kernels[accuracy]
    exact = _exact(grid)
    box = (DI.d_prior_lo[None, :], DI.d_prior_hi[None, :])
    k = sampled_kernel(DI, grid, V, *box, "eno2" if accuracy == "fast" else "weno5",
                       SampledSettings(PERIOD))  # fmt: skip
    assert k.converged
    W = k.W >= 0
    assert int(np.sum(W & ~exact)) == 0
    gap = _inside_by(grid, W)
    assert gap.min() > 0 and gap.mean() < 2 * grid.dx[1]  # inside, by about a cell
    # without the half-cell erosion the fast preset's set is optimistic
    if accuracy == "fast":
        bare = sampled_kernel(DI, grid, V, *box, "eno2", SampledSettings(PERIOD, erosion=0.0))
        assert int(np.sum((V >= 0) & ~exact)) > 0
        assert int(np.sum((bare.W >= 0) & ~exact)) > 0


def _one_period_best(x: np.ndarray, W: RegularGridInterpolator, lo: float, hi: float) -> float:
    """``max_u min_d min(W(x(T)), min l)`` with scipy's integrator and interpolator."""
    best = -np.inf
    for u in control_candidates(DI)[:, 0]:
        worst = np.inf
        for d in (lo, hi):
            sol = solve_ivp(lambda t, y, u=u, d=d: [y[1], u + d], (0, PERIOD), x, rtol=1e-10,
                            atol=1e-12, dense_output=True)  # fmt: skip
            path = sol.sol(np.linspace(0, PERIOD, 11))
            lmin = float(np.min(1 - np.abs(path[0])))
            end = np.clip(sol.y[:, -1], [-1.2, -2.0], [1.2, 2.0])  # clamped to the grid
            worst = min(worst, float(W(end)[0]), lmin)
        best = max(best, worst)
    return best


def test_every_superlevel_set_of_W_is_invariant_for_a_held_control(di_kernels) -> None:
    """At every node near the edge (0 <= W <= 0.1) and at nodes sampled further in
    (W <= 0.5), some held control keeps W >= W(x) one period later and l >= W(x) on the
    way, for either constant corner of D: checked with scipy's integrator and
    interpolator. (The iteration stops on the band |W| <= 0.1, so near W's maximum the
    property holds to its tolerance only: measured 1.5e-4 at W = 0.97.) Without the
    one-period game (the eroded V alone) the property fails at nodes near the edge."""
    grid, V = di_kernels["fast"]
    box = (DI.d_prior_lo[None, :], DI.d_prior_hi[None, :])
    rng = np.random.default_rng(1)

    def violations(W: np.ndarray) -> int:
        interp = RegularGridInterpolator((grid.axis(0), grid.axis(1)), W, bounds_error=False,
                                         fill_value=None)  # fmt: skip
        P, w = grid.points(), W.ravel()
        edge = np.flatnonzero((w >= 0) & (w <= 0.1))
        nodes = np.concatenate([edge, rng.choice(np.flatnonzero((w > 0.1) & (w <= 0.5)), 100)])
        return sum(_one_period_best(P[i], interp, -0.5, 0.5) < w[i] - 1e-5 for i in nodes)

    game = sampled_kernel(DI, grid, V, *box, "eno2", SampledSettings(PERIOD))
    assert violations(game.W) == 0
    eroded = sampled_kernel(DI, grid, V, *box, "eno2", SampledSettings(PERIOD, max_periods=0))
    assert not eroded.converged and violations(eroded.W) > 0


def test_safe_set_file_keeps_the_sampled_kernel(tmp_path: Path) -> None:
    q = load_system("quadrotor")
    sol = solve(q, Grid.for_system(q, (31, 31, 15)), settings=SolverSettings.with_accuracy("fast"))
    safe = SafeSet.from_solution(q, sol, sampled=SampledSettings.for_system(q))
    again = SafeSet.from_solution(q, sol, sampled=SampledSettings.for_system(q))
    np.testing.assert_array_equal(safe.W, again.W)  # seeded, the same inputs give the same W
    loaded = SafeSet.load(safe.save(tmp_path / "omega.npz"))
    np.testing.assert_array_equal(loaded.W, safe.W)
    assert loaded.sampled == SampledSettings.for_system(q)
    info = loaded.meta["sampled"]
    assert info["converged"] and 0 < info["volume_fraction"] < safe.volume_fraction
    assert 0 <= info["defect"] < 0.05
    x = np.array([1.5, 0.0, 420.0])
    W, dW = loaded.sampled_at(x)
    assert loaded.at(x)[0] >= W and dW.shape == (3,)
    values, grads = loaded.values_and_gradients(x[None, :], sampled=True)
    assert values[0] == W and np.array_equal(grads[0], dW)


def test_the_one_tick_game_on_cells_equals_interpolation_at_the_states() -> None:
    """best_worst on located cells (padded periodic axis, float32 fractions) against the
    state-by-state multilinear interpolation of systems.tables, on a 3-D grid with a
    periodic axis and successors outside the grid and across the seam."""
    grid = Grid(np.array([-1.0, -np.pi, 0.0]), np.array([1.0, np.pi - 2 * np.pi / 12, 2.0]),
                (9, 12, 7), np.array([False, True, False]), ("a", "b", "c"))  # fmt: skip
    rng = np.random.default_rng(3)
    W = rng.normal(size=grid.size)
    c, q, M = 3, 2, 500
    Y = rng.uniform([-1.5, -3 * np.pi, -0.5], [1.5, 3 * np.pi, 2.5], (c * q, M, 3))
    Y[0, :40, 1] = grid.lo[1] + grid.dx[1] * 11.5  # in the cell that wraps
    L = rng.normal(size=(c * q, M))
    succ = Successors.locate(Y, L, q, grid)
    first = rng.integers(0, c, M).astype(np.int16)  # any order of the controls
    got = best_worst(padded(W, grid), succ.base, succ.frac, succ.L, q, corner_offsets(grid), first)
    args = (grid.lo, grid.dx, np.asarray(grid.shape, np.int64), grid.periodic)
    per_control = np.array([
        worst_per_control(W, *args, np.ascontiguousarray(Y[:, i]), L[:, i], q)[0]
        for i in range(M)
    ])  # fmt: skip
    want = per_control.max(axis=1)
    assert np.abs(got - want).max() < 1e-6 * np.abs(W).max()
    # each state's first control is now one of its best
    assert np.abs(per_control[np.arange(M), first] - want).max() < 1e-6 * np.abs(W).max()
    assert np.all(succ.L <= L)  # the least l is rounded down, never up
