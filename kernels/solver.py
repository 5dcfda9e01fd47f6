"""The discriminating kernel: the converged solution of the HJI variational inequality.

    dV/dtau = min(0, max_u min_{d in D(x)} dV/dx . f(x, u, d)),   V(x, 0) = l(x)

(paper eq. 2 in reversed time tau = T - t), on a uniform grid, with Lax-Friedrichs
dissipation from the tight per-node bounds, upwind ENO2 or WENO5 derivatives and TVD
Runge-Kutta steps at a fixed CFL number. The kernel is ``{V >= 0}``; the iteration
stops when ``max |V(tau) - V(tau - window)|`` over the nodes away from the outer faces
(and, optionally, near the zero level) falls below ``tol``.

Outside the kernel V falls for as long as one iterates (trajectories leave K for good),
so the jump across K's boundary grows and the scheme's dissipation erodes the kernel from
outside, the more the wider D(x) is there. V is therefore bounded below by
``c = min l < 0`` over the grid: that is the exact solution for the constraint
``max(l, c)``, and as ``max(., c)`` commutes with the minimum of ``l`` along trajectories,
``max(V, c)`` has the same kernel ``{V >= 0}`` and the same values where ``V >= c``.

**Warm starts.** The iteration only lowers V, and from any start ``W0`` with
``V* <= W0 <= l`` it converges to the same ``V*``: it stays below the iteration from
``l`` (it is monotone in its start) and above ``V*`` (a fixed point). A start is
therefore sound exactly when it over-approximates the new solution. The converged ``V``
under a disturbance box ``D'`` is one for a box ``D`` that contains ``D'`` at every node
(a wider D never gives a larger V), so a batch whose D(x) contains the previous batch's
may start from that batch's V (:meth:`DisturbanceBox.contains`); one whose D narrows
anywhere may not (the start would lie below the new solution, and the iteration could
never rise to it), and starts from ``l``.

**Local steps.** The kernel is the iteration's limit, not V at some tau, so each node
may advance at its own CFL step ``cfl / sum_i alpha_i(x) / dx_i`` (local time stepping,
as steady-state flow solvers do) instead of the grid's smallest. The fixed points do not
depend on the steps (``min(0, H) = 0`` or V at the floor, whatever the step), the
update of each node stays monotone under its own CFL condition, and the iteration still
only lowers V from ``l``: for a monotone scheme it converges to the largest fixed point
below ``l``, the same as with one step. Where the dynamics are slow the steps are up
to ``local_steps`` times longer, so information crosses those regions in fewer steps.
The high-order schemes are not monotone and may stop at a neighbouring fixed point:
measured on the quadrotor at 61^3, IoU 0.9993 between local and global steps, the local
kernel the smaller (see ``benchmarks/bench_kernels.py`` for the peer's).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..systems import System
from ..systems.tables import DisturbanceTable
from .grid import Grid
from .hamiltonian import column_kinds, dissipation, lax_friedrichs
from .stencils import SCHEMES, gradients_into

INTEGRATORS = ("rk1", "rk2", "rk3")


@dataclass(frozen=True)
class SolverSettings:
    """How the kernel is computed.

    ``scheme``: eno2 or weno5; ``integrator``: rk1, rk2 or rk3 (TVD); ``cfl``: fraction of
    the stable step; ``tol`` [units of V] and ``window`` [s of tau]: the convergence test;
    ``margin``: outer cells per face left out of it; ``band``: if set, only nodes with
    ``|V| <= band`` count; ``t_max`` [s]: give up (not converged) after this much tau;
    ``dtype``: float64 or float32; ``local_steps``: each node advances at its own CFL
    step, at most this many times the grid's smallest (1: one step for every node, the
    time-accurate scheme; see the module doc).
    """

    scheme: str = "weno5"
    integrator: str = "rk3"
    cfl: float = 0.75
    tol: float = 1e-4
    window: float = 0.1
    margin: int = 4
    band: float | None = 0.1
    t_max: float = 30.0
    dtype: str = "float64"
    local_steps: float = 4.0

    def __post_init__(self) -> None:
        if self.scheme not in SCHEMES:
            raise InputError(f"scheme {self.scheme!r}: use one of {', '.join(SCHEMES)}")
        if self.integrator not in INTEGRATORS:
            raise InputError(f"integrator {self.integrator!r}: use one of {INTEGRATORS}")
        if not 0 < self.cfl <= 1:
            raise InputError("cfl must be in (0, 1]")
        if self.dtype not in ("float64", "float32"):
            raise InputError("dtype must be float64 or float32")
        if not self.local_steps >= 1:
            raise InputError("local_steps must be at least 1")

    @classmethod
    def with_accuracy(cls, accuracy: str, **changes: object) -> SolverSettings:
        """``fast`` (ENO2, TVD-RK2 at CFL 0.9: its SSP limit is 1) or ``accurate`` (WENO5,
        TVD-RK3 at CFL 0.75), with further changes."""
        presets = {
            "fast": cls(scheme="eno2", integrator="rk2", cfl=0.9),
            "accurate": cls(scheme="weno5", integrator="rk3"),
        }
        if accuracy not in presets:
            raise InputError(f"accuracy {accuracy!r}: use fast or accurate")
        return replace(presets[accuracy], **changes)  # type: ignore[arg-type]


@dataclass(frozen=True)
class DisturbanceBox:
    """``D(x)`` per channel: ``lo``, ``hi`` of shape (N, k) on the grid's nodes, or (1, k)."""

    lo: np.ndarray
    hi: np.ndarray
    source: str

    @classmethod
    def from_table(
        cls, path: Path, system: System, grid: Grid, prior_scale: float = 1.0
    ) -> DisturbanceBox:
        """``mu +/- m sigma`` from a disturbance table (CLI.md ``disturbance.npz``).

        The table lives on a grid over some state dimensions (``dim_names``); it is
        interpolated multilinearly at every node of ``grid`` and broadcast along the
        other dimensions. A channel without ``mu_<c>`` keeps the (scaled) prior.
        """
        base = cls.prior(system, prior_scale)
        lo = np.repeat(base.lo, grid.size, axis=0)
        hi = np.repeat(base.hi, grid.size, axis=0)
        table = DisturbanceTable.load(path, system)
        mu, sigma = table.at_many(grid.points())
        k = table.channel_indices(system)
        lo[:, k], hi[:, k] = mu - table.m * sigma, mu + table.m * sigma
        m = ", ".join(f"m = {v:.4g}" for v in table.m)
        return cls(lo, hi, f"table {Path(path).name} ({', '.join(table.channels)}; {m})")

    def contains(self, other: DisturbanceBox) -> bool:
        """Whether this box holds ``other`` at every node (both on the same grid)."""
        return bool(np.all(self.lo <= other.lo) and np.all(self.hi >= other.hi))

    @classmethod
    def prior(cls, system: System, scale: float = 1.0) -> DisturbanceBox:
        """The system's constant prior D0, its width scaled about its centre."""
        mid = 0.5 * (system.d_prior_lo + system.d_prior_hi)
        half = 0.5 * (system.d_prior_hi - system.d_prior_lo) * scale
        return cls((mid - half)[None, :], (mid + half)[None, :], f"prior x {scale:g}")


@dataclass
class Solution:
    """A computed kernel: ``V`` on the grid and how the iteration went."""

    grid: Grid
    V: np.ndarray
    converged: bool
    iterations: int
    tau: float
    residual: float
    seconds: float
    settings: SolverSettings
    disturbance: str
    dt: float
    box: DisturbanceBox | None = None  # the D(x) it was computed under

    @property
    def volume_fraction(self) -> float:
        """The fraction of grid nodes in the kernel ``{V >= 0}``."""
        return float(np.mean(self.V >= 0))


def _shared(table: np.ndarray) -> np.ndarray:
    """A node-last table (..., N) as (..., 1) when every node has the same values: the
    layout :func:`lax_friedrichs` reads."""
    return np.ascontiguousarray(table[..., :1]) if np.all(table == table[..., :1]) else table


@dataclass
class Problem:
    """What one time step needs, node index last: h (n, N), g (n, m, N), gd (n, k, N),
    disturbance box dm, dh (1, k, N), where a table that is the same at every node keeps
    a last axis of 1; the control box um, uh (m,); and the LF bound for the time step."""

    grid: Grid
    h: np.ndarray
    g: np.ndarray
    gd: np.ndarray
    um: np.ndarray
    uh: np.ndarray
    dm: np.ndarray
    dh: np.ndarray
    l: np.ndarray
    max_rate: float  # max over nodes of sum_i alpha_i(x) / dx_i, for the CFL step
    gkind: np.ndarray  # column_kinds of g and gd: which columns are zero or constant
    gdkind: np.ndarray
    rates: np.ndarray  # sum_i alpha_i(x) / dx_i at every node (N,): its CFL rate
    _buffers: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    @classmethod
    def build(
        cls, system: System, grid: Grid, disturbance: DisturbanceBox, dtype: str = "float64"
    ) -> Problem:
        """Evaluate the system's dynamics and constraint at every node of the grid."""
        if disturbance.lo.shape[0] not in (1, grid.size) or disturbance.lo.shape[1] != system.nd:
            raise InputError(f"disturbance box of shape {disturbance.lo.shape}: need (1 or N, k)")
        if np.any(disturbance.hi < disturbance.lo):
            raise InputError("disturbance box with hi < lo")
        N, t = grid.size, np.dtype(dtype)
        um = 0.5 * (system.u_min + system.u_max)
        uh = 0.5 * (system.u_max - system.u_min)
        dm = 0.5 * (disturbance.lo + disturbance.hi)
        dh = 0.5 * (disturbance.hi - disturbance.lo)
        h = np.empty((system.nx, N), t)
        g = np.empty((system.nx, system.nu, N), t)
        gd = np.empty((system.nx, system.nd, N), t)
        l, rates = np.empty(N, t), np.empty(N)
        for a, b in grid.chunks():  # one block of float64 temporaries at a time
            X = grid.points(a, b)
            hc, gc, gdc = system.dynamics_batch(X)
            box = slice(a, b) if dm.shape[0] > 1 else slice(0, 1)
            # the kernel recomputes alpha per node; only its CFL rate is kept here
            rates[a:b] = dissipation(hc, gc, gdc, um, uh, dm[box], dh[box]) @ (1.0 / grid.dx)
            h[:, a:b], l[a:b] = hc.T, system.l_batch(X)
            g[:, :, a:b], gd[:, :, a:b] = np.moveaxis(gc, 0, -1), np.moveaxis(gdc, 0, -1)
        g, gd = _shared(g), _shared(gd)
        dm, dh = (_shared(np.ascontiguousarray(np.moveaxis(a[:, None], 0, -1), dtype=t))
                  for a in (dm, dh))  # fmt: skip
        return cls(grid, h, g, gd, um.astype(t), uh.astype(t), dm, dh, l.reshape(grid.shape),
                   float(np.max(rates)), column_kinds(g), column_kinds(gd), rates)  # fmt: skip

    def stable_dt(self, cfl: float) -> float:
        """The CFL time step: ``cfl / max_x sum_i alpha_i(x) / dx_i``."""
        return cfl / self.max_rate if self.max_rate > 0 else np.inf

    def step_scale(self, cap: float) -> np.ndarray:
        """Each node's CFL step over :meth:`stable_dt`, ``max_rate / rate(x)``, capped at
        ``cap`` (N,); shape (1,) of ones where ``cap`` is 1 (one step for every node)."""
        if cap <= 1:
            return np.ones(1)
        return np.minimum(cap, self.max_rate / np.maximum(self.rates, self.max_rate / cap))

    def rate(self, V: np.ndarray, scheme: str) -> np.ndarray:
        """``dV/dtau`` on the grid."""
        zero = np.zeros(self.grid.size, dtype=V.dtype)
        return self.stage(V, zero, 0.0, 1.0, 1.0, scheme, zero, -np.inf).reshape(self.grid.shape)

    def stage(
        self,
        V: np.ndarray,
        V0: np.ndarray,
        a: float,
        b: float,
        dt: float | np.ndarray,
        scheme: str,
        base: np.ndarray | None = None,
        floor: float | None = None,
    ) -> np.ndarray:
        """One Runge-Kutta stage ``max(floor, a V0 + b (base + dt dV/dtau(V)))``, flat (N,);
        ``base`` defaults to V, ``floor`` to ``min(l)`` (or -inf where ``l >= 0``)."""
        N = self.grid.size
        if self._buffers is None or self._buffers[0].dtype != V.dtype:
            self._buffers = (
                np.empty((self.grid.ndim, N), V.dtype),
                np.empty((self.grid.ndim, N), V.dtype),
            )
        Dm, Dp = self._buffers
        F = V.dtype.type  # the scalars in V's precision: float32 stays float32
        gradients_into(V.reshape(self.grid.shape), self.grid.dx, self.grid.periodic, scheme, Dm, Dp)
        return lax_friedrichs(
            Dm, Dp, self.h, self.g, self.gd, self.um, self.uh, self.dm, self.dh,
            (V if base is None else base).ravel(), V0.ravel(), F(a), F(b),
            np.atleast_1d(np.asarray(dt, V.dtype)),
            F(self.floor if floor is None else floor), self.gkind, self.gdkind,
        )  # fmt: skip

    @property
    def floor(self) -> float:
        """The lower bound of V: ``min l`` where it is negative (see the module doc)."""
        low = float(self.l.min())
        return low if low < 0 else -np.inf


#: (a, b) of each TVD Runge-Kutta stage: V_s = a V_n + b (V_{s-1} + dt L(V_{s-1})).
_STAGES = {
    "rk1": ((0.0, 1.0),),
    "rk2": ((0.0, 1.0), (0.5, 0.5)),
    "rk3": ((0.0, 1.0), (0.75, 0.25), (1.0 / 3.0, 2.0 / 3.0)),
}


def _step(problem: Problem, V: np.ndarray, dt: float, settings: SolverSettings) -> np.ndarray:
    """One TVD Runge-Kutta step on the flat value array."""
    W = V
    for a, b in _STAGES[settings.integrator]:
        W = problem.stage(W, V, a, b, dt, settings.scheme)
    return W


def solve(
    system: System,
    grid: Grid,
    disturbance: DisturbanceBox | None = None,
    settings: SolverSettings | None = None,
    progress: Callable[[float, float, int], None] | None = None,
    start: np.ndarray | None = None,
) -> Solution:
    """Compute the discriminating kernel of ``system``'s K under ``disturbance``.

    ``progress(tau, residual, iterations)`` is called once as the iteration begins (0,
    inf, 0) and after every convergence check; tau is the pseudo-time of the nodes that
    step slowest, the residual each node's change over ``window`` of its own pseudo-time.
    ``start`` (grid shape): iterate from ``min(start, l)`` instead of ``l``; sound only
    where it is at least the solution (see the module's docstring on warm starts).
    """
    settings = settings or SolverSettings()
    disturbance = disturbance or DisturbanceBox.prior(system)
    began = time.perf_counter()
    problem = Problem.build(system, grid, disturbance, settings.dtype)
    dt = problem.stable_dt(settings.cfl)
    per_window = max(1, int(np.ceil(settings.window / dt)))
    dt = settings.window / per_window
    scale = problem.step_scale(settings.local_steps)
    steps = (dt * scale).astype(problem.l.dtype)
    interior = grid.interior(settings.margin).ravel()
    V = problem.l.ravel().copy()
    if start is not None:
        if start.shape != grid.shape or not np.all(np.isfinite(start)):
            raise InputError(f"a warm start of shape {start.shape} for a {grid.shape} grid, "
                             "or with NaN: start from l")  # fmt: skip
        V = np.minimum(V, start.ravel().astype(V.dtype))
    tau, iterations, residual, converged = 0.0, 0, np.inf, False
    if progress is not None:
        progress(tau, residual, iterations)
    while tau < settings.t_max - 1e-12:
        before = V
        for _ in range(per_window):
            V = _step(problem, V, steps, settings)
        iterations += per_window
        tau += settings.window
        mask = interior
        if settings.band is not None:
            mask = interior & ((np.abs(V) <= settings.band) | (np.abs(before) <= settings.band))
        change = (np.abs(V - before) / scale)[mask]
        residual = float(change.max()) if change.size else 0.0
        if progress is not None:
            progress(tau, residual, iterations)
        if residual < settings.tol:
            converged = True
            break
    return Solution(
        grid, V.reshape(grid.shape), converged, iterations, tau, residual,
        time.perf_counter() - began,
        settings, disturbance.source, dt, disturbance,
    )  # fmt: skip
