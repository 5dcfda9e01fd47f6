"""HJI discriminating kernels against analytic solutions and monotonicity in D(x)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from reachaudit.kernels.grid import Grid
from reachaudit.kernels.solver import DisturbanceBox, Problem, SolverSettings, solve
from reachaudit.kernels.stencils import gradients
from reachaudit.systems import load_system

SYSTEMS = Path(__file__).parent / "systems"
DI = load_system(str(SYSTEMS / "double_integrator.toml"))


def _di_grid(n: int) -> Grid:
    return Grid(
        np.array([-1.2, -2.0]), np.array([1.2, 2.0]), (n, n), np.array([False, False]), ("x", "v")
    )


def _upper_boundary(V: np.ndarray, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """For each x column, the largest v with V >= 0 (zero crossing interpolated)."""
    x, v = grid.axis(0), grid.axis(1)
    out = np.full(len(x), np.nan)
    for i in range(len(x)):
        inside = np.flatnonzero(V[i] >= 0)
        if len(inside) and inside[-1] + 1 < len(v):
            j = inside[-1]
            out[i] = v[j] + (v[j + 1] - v[j]) * V[i, j] / (V[i, j] - V[i, j + 1])
    return x, out


def _boundary_error(V: np.ndarray, grid: Grid, dmax: float) -> tuple[float, float]:
    x, vb = _upper_boundary(V, grid)
    keep = np.abs(x) <= 0.9  # the exact boundary is vertical at the wall
    exact = np.sqrt(2 * (1 - dmax) * (1 - x[keep]))
    err = np.abs(vb[keep] - exact)
    return float(err.max()), float(err.mean())


def test_stencils_reach_their_order() -> None:
    orders = {}
    for scheme in ("eno2", "weno5"):
        errs = []
        for n in (40, 80):
            x = np.arange(n) * 2 * np.pi / n
            y = np.linspace(-1, 1, n)
            X, Y = np.meshgrid(x, y, indexing="ij")
            V = np.sin(X) * np.exp(Y)
            left, right = gradients(
                V, np.array([2 * np.pi / n, 2 / (n - 1)]), np.array([True, False]), scheme
            )
            want = np.cos(X) * np.exp(Y)
            errs.append(max(np.abs(left[0] - want).max(), np.abs(right[0] - want).max()))
        orders[scheme] = np.log2(errs[0] / errs[1])
    assert orders["eno2"] == pytest.approx(2.0, abs=0.1)
    assert orders["weno5"] == pytest.approx(5.0, abs=0.2)


# Measured (tol 1e-5): max / mean boundary error [m/s], cell 0.04 at 101^2, 0.02 at 201^2
#   ENO2 + RK2 : 101^2 0.0171 / 0.0081, 201^2 0.0043 / 0.0025   (mean order 1.7)
#   WENO5 + RK3: 101^2 0.0034 / 0.0014, 201^2 0.0011 / 0.0006   (mean order 1.2)
@pytest.mark.parametrize(("scheme", "integrator"), [("eno2", "rk2"), ("weno5", "rk3")])
def test_double_integrator_matches_the_analytic_kernel(scheme: str, integrator: str) -> None:
    settings = SolverSettings(scheme=scheme, integrator=integrator, tol=1e-5)
    errors = {}
    for n in (101, 201):
        grid = _di_grid(n)
        sol = solve(DI, grid, settings=settings)
        assert sol.converged
        worst, mean = _boundary_error(sol.V, grid, 0.5)
        assert worst < grid.dx[1], (n, worst)  # within one cell
        errors[n] = mean
    assert errors[201] < 0.6 * errors[101]  # and it falls as the grid is refined


def test_local_steps_reach_the_analytic_kernel_in_fewer_steps() -> None:
    """Each node at its own CFL step: the same kernel as one global step (both within a
    cell of the analytic boundary), reached in fewer steps; the residual is measured in
    each node's own pseudo-time, so the looser stop is not what saves the steps."""
    grid = _di_grid(101)
    runs = {
        cap: solve(DI, grid, settings=SolverSettings.with_accuracy("accurate", tol=1e-5,
                                                                   local_steps=cap))
        for cap in (1.0, 4.0)
    }  # fmt: skip
    for sol in runs.values():
        assert sol.converged
        assert _boundary_error(sol.V, grid, 0.5)[0] < grid.dx[1]
    a, b = runs[1.0].V >= 0, runs[4.0].V >= 0
    assert (a & b).sum() / (a | b).sum() > 0.995
    assert runs[4.0].iterations < 0.8 * runs[1.0].iterations
    scale = Problem.build(DI, grid, DisturbanceBox.prior(DI)).step_scale(4.0)
    assert scale.min() == pytest.approx(1.0) and 2.0 < scale.max() <= 4.0  # 3.2 here


def test_product_system_kernel_is_the_product_of_kernels() -> None:
    """A decoupled 3-D system: its kernel is the 2-D double integrator's kernel (solved
    alone on the same resolution) times the analytic interval of the 1-D factor."""
    system = load_system(str(SYSTEMS / "product3d.toml"))
    grid = Grid.for_system(system, (41, 41, 41))
    fast = SolverSettings.with_accuracy("fast")
    sol = solve(system, grid, settings=fast)
    assert sol.converged
    di = solve(
        DI, Grid(grid.lo[:2], grid.hi[:2], (41, 41), grid.periodic[:2], ("x", "v")), settings=fast
    )
    y = grid.axis(2)
    expected = (di.V >= 0)[:, :, None] & ((y >= -0.6) & (y <= 0.2))[None, None, :]
    got = sol.V >= 0
    # Away from the 1-D factor's edges the slices agree with the 2-D kernel up to
    # boundary nodes (the 3-D run's smaller step and its smoothing across the kink of
    # min(l1, l2)): measured IoU 0.96 there at 41^3; the whole kernel has IoU 0.90 with
    # the analytic product (ENO2), 0.94 (WENO5).
    edge = (np.abs(y + 0.6) < grid.dx[2]) | (np.abs(y - 0.2) < grid.dx[2])
    a, b = got[:, :, ~edge], expected[:, :, ~edge]
    assert (a & b).sum() / (a | b).sum() > 0.95
    iy = np.flatnonzero(sol.V[20, 20] >= 0)  # the slice x = v = 0
    assert y[iy[0]] == pytest.approx(-0.6, abs=grid.dx[2] + 1e-9)
    # y = 0.2 is a saddle (y' = y - 0.2 there): the drift is weak against the dissipation
    # coefficient (about 1.3), which smears the edge outwards by an O(dx) amount; measured
    # 0.04, 0.10, 0.04 at 21, 41, 81 nodes in y (1.3-1.7 cells at the finer two)
    assert y[iy[-1]] == pytest.approx(0.2, abs=2 * grid.dx[2])


def _assert_v_nested(wide: np.ndarray, narrow: np.ndarray, grid: Grid) -> None:
    """V under the wider box is no larger, up to the schemes' O(dx) dissipation: a wider
    box has a larger Lax-Friedrichs coefficient, which smooths V by a few percent of a
    cell (measured: at most 1.3e-3 on the double integrator at 101^2, cell 0.024). Only
    ``max(V, 0)`` is compared: outside the kernel V falls for as long as one iterates."""
    excess = np.maximum(wide, 0) - np.maximum(narrow, 0)
    assert excess.max() < 0.1 * grid.dx.min()


def test_a_wider_disturbance_never_gives_a_larger_kernel() -> None:
    q = load_system("quadrotor")
    grid = Grid.for_system(q, (31, 31, 21))
    fast = SolverSettings.with_accuracy("fast")
    kernels = [solve(q, grid, DisturbanceBox.prior(q, s), fast) for s in (0.25, 1.0, 1.5)]
    for narrow, wide in itertools.pairwise(kernels):
        assert narrow.converged and wide.converged
        assert np.all((wide.V >= 0) <= (narrow.V >= 0))  # the kernel: strictly nested
        _assert_v_nested(wide.V, narrow.V, grid)
        assert wide.volume_fraction < narrow.volume_fraction


def test_state_dependent_disturbance_shrinks_the_kernel_where_it_widens() -> None:
    grid = _di_grid(101)
    X = grid.points()
    lo = np.full((grid.size, 1), -0.5)
    hi = np.full((grid.size, 1), 0.5)
    wide = X[:, 0] > 0.3  # more disturbance only near the right wall
    lo[wide], hi[wide] = -0.8, 0.8
    settings = SolverSettings.with_accuracy("fast", tol=1e-5)
    base = solve(DI, grid, settings=settings)
    local = solve(DI, grid, DisturbanceBox(lo, hi, "wider for x > 0.3"), settings)
    assert np.all((local.V >= 0) <= (base.V >= 0))
    _assert_v_nested(local.V, base.V, grid)
    shrunk = (base.V >= 0) & ~(local.V >= 0)
    P = X.reshape(*grid.shape, 2)
    # it shrinks where trajectories brake inside the wide region: moving right, x > 0
    assert shrunk[(P[..., 0] > 0.3) & (P[..., 1] > 0)].sum() > 20
    # and not where they brake against the left wall, far from it
    left = (P[..., 0] < -0.2) & (P[..., 1] < 0)
    assert not shrunk[left].any()
    # near the right wall the boundary is the analytic one for dmax = 0.8
    x, vb = _upper_boundary(local.V, grid)
    near = (x > 0.5) & (x < 0.9)
    exact = np.sqrt(2 * (1 - 0.8) * (1 - x[near]))
    assert np.abs(vb[near] - exact).max() < grid.dx[1]


def test_quadrotor_and_cartpole_kernels_converge_at_the_prior() -> None:
    q = load_system("quadrotor")
    sol = solve(q, Grid.for_system(q, (31, 31, 21)), settings=SolverSettings.with_accuracy("fast"))
    assert sol.converged and 0.1 < sol.volume_fraction < 0.5
    c = load_system("cartpole")
    sol = solve(
        c, Grid.for_system(c, (15, 15, 15, 15)), settings=SolverSettings.with_accuracy("fast")
    )
    assert sol.converged and 0.1 < sol.volume_fraction < 0.7


def _cartpole_shifted(periodic: bool, shift: int) -> np.ndarray:
    """The cart-pole's V at 15^4 with the theta axis starting ``shift`` cells after -pi."""
    c = load_system("cartpole")
    base = Grid.for_system(c, (15, 15, 15, 15))
    lo, hi = base.lo.copy(), base.hi.copy()
    lo[2] += shift * base.dx[2]
    hi[2] += shift * base.dx[2]
    flags = base.periodic.copy()
    flags[2] = periodic
    grid = Grid(lo, hi, base.shape, flags, base.names)
    sol = solve(c, grid, settings=SolverSettings.with_accuracy("fast"))
    assert sol.converged
    return sol.V


def test_the_pole_angle_wraps_around() -> None:
    """theta is periodic: starting its axis 7 cells further round gives the same V, node
    for node. With theta treated as an interval the two grids have their ends at
    different angles (the pole hanging down, against nearly level) and disagree."""
    same = _cartpole_shifted(True, 0)
    turned = _cartpole_shifted(True, 7)
    np.testing.assert_allclose(turned, np.roll(same, -7, axis=2), atol=1e-9)
    open_ends = _cartpole_shifted(False, 0), _cartpole_shifted(False, 7)
    assert np.abs(open_ends[1] - np.roll(open_ends[0], -7, axis=2)).max() > 0.01


def test_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="scheme"):
        SolverSettings(scheme="weno7")
    with pytest.raises(ValueError, match="accuracy"):
        SolverSettings.with_accuracy("perfect")
    with pytest.raises(ValueError, match="hi < lo"):
        solve(DI, _di_grid(21), DisturbanceBox(np.array([[1.0]]), np.array([[0.0]]), "bad"))


def _table(path: Path, mu: np.ndarray, sigma: np.ndarray, m: float = 2.0) -> Path:
    np.savez(
        path, mu_d=mu, sigma_d=sigma, grid_min=np.array([-1.2]), grid_max=np.array([1.2]),
        shape=np.array(mu.shape), dim_names=np.array(["x"]), m=np.array(m),
        meta=np.array("{}"),
    )  # fmt: skip
    return path


def test_disturbance_table_is_interpolated_and_broadcast(tmp_path) -> None:
    grid = _di_grid(61)
    flat = _table(tmp_path / "flat.npz", np.zeros(13), np.full(13, 0.25))  # = the prior +/-0.5
    box = DisturbanceBox.from_table(flat, DI, grid)
    np.testing.assert_allclose(box.lo, -0.5)
    np.testing.assert_allclose(box.hi, 0.5)
    xs = np.linspace(-1.2, 1.2, 13)
    ramp = _table(tmp_path / "ramp.npz", 0.1 * xs, np.full(13, 0.1), m=1.0)
    box = DisturbanceBox.from_table(ramp, DI, grid)
    X = grid.points()
    np.testing.assert_allclose(0.5 * (box.lo + box.hi)[:, 0], 0.1 * X[:, 0], atol=1e-12)
    settings = SolverSettings.with_accuracy("fast")
    assert (
        solve(DI, grid, box, settings).volume_fraction
        > solve(DI, grid, settings=settings).volume_fraction
    )


def test_a_table_s_own_channel_multiplier_sets_the_box(tmp_path) -> None:
    """``m_<channel>`` (a calibrated multiplier) overrides the table's ``m``: the box is
    mu +/- m_d sigma, in the kernel and in the supervisors' bound alike."""
    from reachaudit.replay.supervisors import DisturbanceBound
    from reachaudit.systems.tables import DisturbanceTable

    grid = _di_grid(61)
    path = _table(tmp_path / "t.npz", np.zeros(13), np.full(13, 0.1), m=2.0)
    with np.load(path) as f:
        np.savez(tmp_path / "c.npz", **dict(f), m_d=np.array(3.5))
    box = DisturbanceBox.from_table(tmp_path / "c.npz", DI, grid)
    np.testing.assert_allclose(box.hi, 0.35)
    np.testing.assert_allclose(box.lo, -0.35)
    assert "m = 3.5" in box.source
    bound = DisturbanceBound(DI, DisturbanceTable.load(tmp_path / "c.npz", DI))
    lo, hi = bound.at(np.array([0.3, 0.0]))
    assert lo[0] == pytest.approx(-0.35) and hi[0] == pytest.approx(0.35)
    assert DisturbanceBox.from_table(path, DI, grid).hi.max() == pytest.approx(0.2)


def test_the_supervisors_bound_is_the_table_interpolated_between_its_nodes(tmp_path) -> None:
    """DisturbanceBound.at off the nodes: mu +/- m sigma of a table whose mu and sigma
    vary, against numpy's linear interpolation of the nodes; the prior where x leaves
    the table (clamped to its face)."""
    from reachaudit.replay.supervisors import DisturbanceBound
    from reachaudit.systems.tables import DisturbanceTable

    xs = np.linspace(-1.2, 1.2, 13)
    mu, sigma = 0.1 * xs + 0.05 * np.sin(3 * xs), 0.05 + 0.02 * xs**2
    path = _table(tmp_path / "t.npz", mu, sigma, m=2.0)
    bound = DisturbanceBound(DI, DisturbanceTable.load(path, DI))
    for x in (-1.7, -0.93, -0.2, 0.0, 0.31, 1.07, 1.2, 2.5):
        lo, hi = bound.at(np.array([x, 0.4]))
        m_x, s_x = np.interp(x, xs, mu), np.interp(x, xs, sigma)
        assert lo[0] == pytest.approx(m_x - 2 * s_x, abs=1e-12)
        assert hi[0] == pytest.approx(m_x + 2 * s_x, abs=1e-12)
        many = bound.at_many(np.array([[x, 0.4]]))
        assert many[0][0, 0] == pytest.approx(lo[0]) and many[1][0, 0] == pytest.approx(hi[0])


def test_kernel_command_writes_the_safe_set_file(tmp_path) -> None:
    from typer.testing import CliRunner

    from reachaudit.cli import app

    out = tmp_path / "omega.npz"
    table = _table(tmp_path / "d.npz", np.zeros(13), np.full(13, 0.1))
    args = ["kernel", "--system", str(SYSTEMS / "double_integrator.toml"), "--grid", "41,41"]
    result = CliRunner().invoke(
        app, [*args, "--disturbance", str(table), "--period", "0.05", "--out", str(out), "--json"]
    )
    assert result.exit_code == 0, result.output
    import json

    summary = json.loads(result.stdout)
    assert summary["converged"] and "table d.npz" in summary["disturbance"]
    assert summary["sampled"]["converged"] and summary["sampled"]["period"] == 0.05
    with np.load(out) as f:
        assert f["V"].shape == (41, 41) and bool(f["converged"])
        assert f["V_sampled"].shape == (41, 41)
        assert np.all(f["V_sampled"] <= f["V"])  # the sampled-data set lies inside the kernel
    # the system file has no command rate: the period must be given (0: no sampled kernel)
    bare = CliRunner().invoke(app, [*args, "--out", str(out)])
    assert bare.exit_code == 2 and "--period" in bare.output
    assert CliRunner().invoke(app, [*args, "--period", "0", "--out", str(out)]).exit_code == 0
    with np.load(out) as f:
        assert "V_sampled" not in f
    bad = CliRunner().invoke(app, [*args[:3], "--grid", "41,x", "--out", str(out)])
    assert bad.exit_code == 2 and "--grid" in bad.output


@pytest.mark.parametrize("scheme", ["eno2", "weno5"])
def test_stage_matches_an_independent_numpy_hamiltonian(scheme: str) -> None:
    """The Numba stage against the formula written out in numpy: H at the mean gradient,
    plus alpha (p+ - p-)/2 with alpha the box bound of |f_i|, on a 4-D grid with a
    periodic axis and a random state-dependent disturbance box."""
    from reachaudit.kernels.solver import Problem

    c = load_system("cartpole")
    grid = Grid.for_system(c, (9, 11, 12, 10))
    rng = np.random.default_rng(4)
    lo = -rng.uniform(1, 5, (grid.size, 2))
    hi = rng.uniform(0, 5, (grid.size, 2))
    problem = Problem.build(c, grid, DisturbanceBox(lo, hi, "random"))
    V = problem.l + 0.1 * rng.standard_normal(grid.shape)
    left, right = gradients(V, grid.dx, grid.periodic, scheme)
    Dm = np.stack([x.ravel() for x in left], axis=1)
    Dp = np.stack([x.ravel() for x in right], axis=1)
    p = 0.5 * (Dm + Dp)
    h, g, gd = c.dynamics_batch(grid.points())
    um, uh = 0.5 * (c.u_min + c.u_max), 0.5 * (c.u_max - c.u_min)
    dmid, dhalf = 0.5 * (lo + hi), 0.5 * (hi - lo)
    cu = np.einsum("ni,nij->nj", p, g)
    cd = np.einsum("ni,nij->nj", p, gd)
    H = np.sum(p * h, 1) + cu @ um + np.abs(cu) @ uh + np.sum(cd * dmid - np.abs(cd) * dhalf, 1)
    centre = h + g @ um + np.einsum("nij,nj->ni", gd, dmid)
    alpha = np.abs(centre) + np.abs(g) @ uh + np.einsum("nij,nj->ni", np.abs(gd), dhalf)
    want = np.minimum(0.0, H + 0.5 * np.sum(alpha * (Dp - Dm), 1))
    np.testing.assert_allclose(problem.rate(V, scheme).ravel(), want, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("name", ["quadrotor", "cartpole"])
def test_a_grid_section_indexes_each_node_at_its_coordinates(name: str) -> None:
    """The disturbance table's grid is the system grid over the GP inputs: each kernel
    node reads the table node at its own coordinates (periodic axes included)."""
    system = load_system(name)
    grid = Grid.for_system(system)
    dims = [system.state_index(n) for n in system.gp_inputs]
    table = grid.section(system.gp_inputs)
    assert table.shape == tuple(system.grid_shape[i] for i in dims)
    np.testing.assert_allclose(
        table.points()[grid.section_index(system.gp_inputs)], grid.points()[:, dims]
    )


def test_a_warm_start_is_the_cold_kernel_only_where_the_box_grew() -> None:
    q = load_system("quadrotor")
    grid = Grid.for_system(q, (31, 31, 21))
    fast = SolverSettings.with_accuracy("fast")
    narrow, wide = DisturbanceBox.prior(q, 0.97), DisturbanceBox.prior(q, 1.0)
    assert wide.contains(narrow) and not narrow.contains(wide)
    v_narrow, v_wide = solve(q, grid, narrow, fast), solve(q, grid, wide, fast)
    # D grew: the narrow box's V is above the wide one's, a sound start
    warm = solve(q, grid, wide, fast, start=v_narrow.V)
    assert warm.converged and warm.iterations < v_wide.iterations
    both, either = (warm.V >= 0) & (v_wide.V >= 0), (warm.V >= 0) | (v_wide.V >= 0)
    assert both.sum() / either.sum() > 0.999  # measured 0.9996
    band = np.abs(v_wide.V) <= 0.1
    assert np.abs(warm.V - v_wide.V)[band].max() < 0.01  # measured 0.004
    # D narrowed: the wide box's V lies below the new solution, and the iteration, which
    # only lowers V, stops at once on a kernel that is too small
    wrong = solve(q, grid, narrow, fast, start=v_wide.V)
    assert wrong.volume_fraction < v_narrow.volume_fraction - 0.002  # 0.2451 against 0.2479


def test_the_audit_starts_a_kernel_from_the_one_before_only_if_its_box_contains_it(
    tmp_path,
) -> None:
    from reachaudit.audit import _warm_starts

    grid = _di_grid(41)
    xs = np.linspace(-1.2, 1.2, 13)
    tables = [
        _table(tmp_path / "a.npz", np.zeros(13), np.full(13, 0.10)),
        _table(tmp_path / "b.npz", np.zeros(13), np.full(13, 0.12)),  # wider: contains a
        _table(tmp_path / "c.npz", np.zeros(13), np.where(xs < 0, 0.2, 0.1)),  # narrower at x>0
        _table(tmp_path / "d.npz", np.zeros(13), np.full(13, 0.25)),  # wider than c and = D0
    ]
    # D0 (+/-0.5) contains nothing narrower; b contains a; c does not contain b; d = D0
    assert _warm_starts(DI, grid, [None, *tables]) == [None, None, 1, None, 3]
