"""The sampled-data kernel: safe sets for a supervisor that decides every control period.

The discriminating kernel ``{V >= 0}`` of :mod:`reachaudit.kernels.solver` is a
continuous-time object: paper eq. 4 switches to ``u*`` the instant ``V`` reaches 0.
A supervisor that decides every ``period`` seconds and holds its control in between
(zero-order hold) may let the state cross ``V = 0`` between two decisions, and from
outside the kernel staying in K is no longer guaranteed. This module computes what such
a supervisor decides with instead.

**The decision function W.** With ``Phi(x, u, d)`` the state one period after ``x``
with ``u`` and ``d`` held (RK4, the system's own ``f``) and ``lmin(x, u, d)`` the least
``l`` along the way, ``W`` is the fixed point below ``W0`` of the one-tick game

    W(x) = min( W(x), max_{u in U_c} min_{d in corners D(x)} min(W(Phi(x, u, d)), lmin(x, u, d)) )

on the grid, ``W(Phi)`` interpolated multilinearly, ``U_c`` every combination of each
control's lower bound, mid-point and upper bound. At the fixed point every node with
``W(x) >= c`` has a held control that keeps ``W >= c`` one period later and ``l >= c``
throughout, for every level ``c``: each superlevel set is invariant under zero-order
hold, which is what the standard (``c = 0``) and the validated (``c = V_L``) supervisors
need. The iteration only lowers values, starting from

    W0 = V - erosion * || (dx_i dV/dx_i)_i ||_2

that is V less its change over ``erosion`` cells (default half a cell) in grid units, so
that ``{W0 >= 0}`` is the kernel eroded by half a cell along its normal. The scheme
places the kernel's boundary to within a fraction of a cell but not exactly, and errs
outwards near the corners of K (on the double integrator at 101^2, 16 nodes of the ENO2
kernel lie outside the exact one, by up to 0.31 of a cell); eroded by half a cell, none
does, for either scheme, at 51^2, 101^2 and 201^2 (``tests/test_sampled.py``).

**What is and is not proved.** The invariance holds exactly at the grid's nodes for the
interpolated ``W``, with ``d`` constant over a period at a corner of ``D(x)`` at the
period's start. A disturbance that varies within a period, a ``D`` that changes along the
period's path and an off-grid state differ from that by terms of second order in the
period or of the order of the interpolation error, which the half-cell erosion covers
in the tests (``tests/test_adversarial.py`` drives the supervisors with the worst case
``d*(x)`` updated eight times a period, bias at 80% of the bound and bang-bang switching).

The iteration stops when ``max |W(tau) - W(tau - window)|`` over the nodes with
``|W| <= band`` has stayed below ``tol`` (the solver's own test) for ``confirm`` seconds,
and for at least as long again as it took to get there, with no node leaving ``{W >= 0}``
meanwhile.

**Why a coarse grid can empty W.** Interpolating W between nodes loses value wherever W
is concave, and the one-tick game takes that loss every period: W drains from its top
downwards (numerical diffusion of a semi-Lagrangian step much shorter than a cell's
crossing time). On the quadrotor at 41x41x31 the top loses 0.4 in 100 s while the zero
level stays put; at 21^3 the drain reaches the zero level within 40 s and W empties, for
either solver preset. A single window below ``tol`` can be a pause of the drain (21^3,
``fast``: quiet at 12 periods, draining again at 30), hence the confirmation. When W does
not settle, :func:`diagnose` says how far one period moves the state in cells.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit, prange

from ..core.compiling import compile_once
from ..core.errors import InputError
from ..systems import System
from ..systems.tables import interpolate_many, value_at
from .grid import Grid
from .stencils import gradients

JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


@dataclass(frozen=True)
class SampledSettings:
    """How the sampled-data kernel is computed: the control ``period`` [s]; the RK4
    ``substep`` [s] of the one-period flow; ``erosion`` [cells] of the starting set;
    ``tol`` [units of V] per ``window`` [s] on the nodes with ``|W| <= band``, held for
    ``confirm`` [s] (module doc); at most ``max_periods`` periods of iteration."""

    period: float
    substep: float = 0.005
    erosion: float = 0.5
    tol: float = 1e-4
    window: float = 0.1
    band: float = 0.1
    max_periods: int = 3000
    confirm: float = 1.0

    def __post_init__(self) -> None:
        if not self.period > 0:
            raise InputError(f"control period {self.period!r} s: must be positive")
        if not self.substep > 0 or self.erosion < 0:
            raise InputError("substep must be positive and erosion non-negative")

    @property
    def steps(self) -> int:
        """RK4 steps per period."""
        return max(1, int(np.ceil(self.period / self.substep - 1e-9)))

    def as_dict(self) -> dict[str, float | int]:
        """JSON-able form."""
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    @classmethod
    def for_system(cls, system: System, **changes: float) -> SampledSettings:
        """The settings for ``system``'s command period (``[rates] cmd``)."""
        rate = system.rates.get("cmd")
        if not rate:
            raise InputError(f"system {system.name!r} has no command rate ([rates] cmd)")
        return cls(period=1.0 / float(rate), **changes)  # type: ignore[arg-type]


def control_candidates(system: System) -> np.ndarray:
    """Every combination (3^m, m) of each control's lower bound, mid-point and upper bound:
    the held controls the one-tick game chooses from."""
    levels = [(lo, 0.5 * (lo + hi), hi) for lo, hi in zip(system.u_min, system.u_max, strict=True)]
    return np.array(list(itertools.product(*levels)), dtype=np.float64)


def corner_masks(width: np.ndarray) -> list[np.ndarray]:
    """The corners of a box as masks (k,) of channels at their upper bound; channels of
    zero width (``width`` (k,) False) stay at their lower bound, so no corner repeats."""
    free = np.flatnonzero(width)
    masks = []
    for bits in itertools.product((False, True), repeat=len(free)):
        mask = np.zeros(len(width), dtype=bool)
        mask[free] = bits
        masks.append(mask)
    return masks


def erosion_margin(V: np.ndarray, grid: Grid, scheme: str, cells: float) -> np.ndarray:
    """``cells * || (dx_i |dV/dx_i|)_i ||_2`` on the grid, with ``|dV/dx_i|`` the larger of
    the two upwind derivatives: V's change over ``cells`` cells along its gradient."""
    left, right = gradients(V, grid.dx, grid.periodic, scheme)
    total = np.zeros(grid.shape)
    for i, (a, b) in enumerate(zip(left, right, strict=True)):
        total += (np.maximum(np.abs(a), np.abs(b)) * grid.dx[i]) ** 2
    return cells * np.sqrt(total)


@dataclass
class Successors:
    """Where one period leads from each of M states, as cells of the grid padded by one
    layer along its periodic axes (:func:`padded`): for every candidate control and
    corner of D (c q, control-major), the flat index of the cell's lower node ``base``
    (c q, M) and the fractions along each axis ``frac`` (c q, M, n), float32; the least l
    along the way ``L`` (c q, M), float32 rounded down, so never above the float64 value.
    Interpolating W at a successor is then 2^n gathers and 2^n - 1 lerps, with no
    division or wrap-around, and 16 bytes less per successor than its coordinates."""

    base: np.ndarray
    frac: np.ndarray
    L: np.ndarray
    q: int

    @classmethod
    def locate(cls, Y: np.ndarray, L: np.ndarray, q: int, grid: Grid) -> Successors:
        """From successor states Y (c q, M, n) and least l L (c q, M)."""
        strides = padded_layout(grid)[1]
        index = np.int32 if padded_size(grid) < 2**31 else np.int64
        base = np.zeros(Y.shape[:2], index)
        frac = np.empty(Y.shape, np.float32)
        for i in range(grid.ndim):
            t = (Y[..., i] - grid.lo[i]) / grid.dx[i]
            if grid.periodic[i]:
                t = np.mod(t, grid.shape[i])
                k = np.minimum(np.floor(t), grid.shape[i] - 1)
            else:
                t = np.clip(t, 0.0, grid.shape[i] - 1.0)
                k = np.minimum(np.floor(t), grid.shape[i] - 2)
            base += (k.astype(index) * index(strides[i])).astype(index)
            frac[..., i] = t - k
        low = L.astype(np.float32)
        above = low > L
        low[above] = np.nextafter(low[above], np.float32(-np.inf))
        return cls(base, frac, low, q)


def padded_layout(grid: Grid) -> tuple[tuple[int, ...], np.ndarray]:
    """Shape and C-order strides (in elements) of the grid with one more layer along each
    periodic axis."""
    shape = tuple(n + int(p) for n, p in zip(grid.shape, grid.periodic, strict=True))
    strides = np.array([int(np.prod(shape[i + 1 :])) for i in range(len(shape))], np.int64)
    return shape, strides


def padded_size(grid: Grid) -> int:
    """Nodes of the padded grid."""
    return int(np.prod(padded_layout(grid)[0]))


def padded(W: np.ndarray, grid: Grid) -> np.ndarray:
    """W (N,) on the padded grid (flat): each periodic axis repeats its first layer."""
    pad = [(0, 1) if p else (0, 0) for p in grid.periodic]
    return np.pad(W.reshape(grid.shape), pad, mode="wrap").ravel()


def corner_offsets(grid: Grid) -> np.ndarray:
    """Flat offsets (2^n,) of a cell's corners on the padded grid, bit i: upper along i."""
    strides = padded_layout(grid)[1]
    return np.array([sum(strides[i] for i in range(grid.ndim) if c >> i & 1)
                     for c in range(1 << grid.ndim)], np.int64)  # fmt: skip


BLOCK = 2048  # states per task


@compile_once
@njit(parallel=True, **JIT)
def best_worst(
    Wp: np.ndarray,
    base: np.ndarray,
    frac: np.ndarray,
    L: np.ndarray,
    q: int,
    offsets: np.ndarray,
    first: np.ndarray,
) -> np.ndarray:
    """Per start state (M,): ``max_u min_d min(W(y), L)`` over its :class:`Successors`
    (``base``, ``frac``, ``L``, control-major in groups of ``q``), with ``Wp`` W on the
    padded grid and ``offsets`` its :func:`corner_offsets`.

    Each state tries the control ``first`` (M,) names (updated in place to its best),
    then the others; a control's remaining corners are skipped once its worst so far is
    no better than the best control's. Neither changes the result, the full max-min's
    bit for bit; on the bundled cart-pole audit the game took 43% less time."""
    cq, M = base.shape
    n = frac.shape[2]
    c = cq // q
    out = np.empty(M)
    for block in prange((M + BLOCK - 1) // BLOCK):
        vals = np.empty(offsets.shape[0])
        for i in range(block * BLOCK, min(M, (block + 1) * BLOCK)):
            best = -np.inf
            arg = first[i]
            for k in range(c):
                a = (first[i] + k) % c
                worst = np.inf
                for b in range(q):
                    j = a * q + b
                    if L[j, i] <= best:  # this control cannot beat the best one
                        worst = np.float64(L[j, i])
                        break
                    at = base[j, i]
                    for corner in range(offsets.shape[0]):
                        vals[corner] = Wp[at + offsets[corner]]
                    for d in range(n - 1, -1, -1):  # lerp out the highest axis first
                        half = 1 << d
                        f = np.float64(frac[j, i, d])
                        for corner in range(half):
                            vals[corner] += f * (vals[corner + half] - vals[corner])
                    worst = min(worst, vals[0], np.float64(L[j, i]))
                    if worst <= best:
                        break
                if worst > best:
                    best, arg = worst, a
            first[i] = arg
            out[i] = best
    return out


@compile_once
@njit(**JIT)
def worst_per_control(
    W: np.ndarray,
    lo: np.ndarray,
    dx: np.ndarray,
    shape: np.ndarray,
    periodic: np.ndarray,
    Y: np.ndarray,
    L: np.ndarray,
    q: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Per control (c,), over its q successors of Y (c q, n): the least
    ``min(W(y), lmin)`` and the least ``lmin`` alone (which still ranks the controls where
    ``W`` is flat at its floor, far outside the set)."""
    c = Y.shape[0] // q
    n = Y.shape[1]
    base = np.empty(n, np.int64)
    frac = np.empty(n)
    value = np.empty(c)
    least = np.empty(c)
    for a in range(c):
        worst = np.inf
        low = np.inf
        for b in range(q):
            j = a * q + b
            v = value_at(W, lo, dx, shape, periodic, Y[j], base, frac)
            worst = min(worst, min(v, L[j]))
            low = min(low, L[j])
        value[a] = worst
        least[a] = low
    return value, least


@dataclass
class SampledKernel:
    """``W`` on the grid (see the module doc) and how its iteration went."""

    W: np.ndarray
    settings: SampledSettings
    converged: bool
    periods: int
    residual: float
    seconds: float
    eroded_fraction: float  # of the kernel {V >= 0}'s nodes, left out by the erosion
    lowered_fraction: float  # of the eroded set's nodes, left out by the one-tick game
    defect: float  # the most one period can lower W off the nodes (module doc)
    history: list[tuple[int, float, float]]  # (periods, volume fraction, top of W)
    motion: list[float]  # median cells one period moves the kernel's nodes, per axis

    @property
    def volume_fraction(self) -> float:
        """The fraction of grid nodes with ``W >= 0``."""
        return float(np.mean(self.W >= 0))

    def meta(self) -> dict[str, object]:
        """What the safe-set file records of it."""
        return {
            **self.settings.as_dict(),
            "converged": self.converged,
            "periods": self.periods,
            "residual": self.residual,
            "seconds": round(self.seconds, 3),
            "volume_fraction": self.volume_fraction,
            "eroded_fraction": self.eroded_fraction,
            "lowered_fraction": self.lowered_fraction,
            "defect": self.defect,
            "history": [list(h) for h in self.history],
            "motion_cells": self.motion,
        }

    def problem(self) -> str | None:
        """Why this W cannot be used (:func:`diagnose`), None if it can."""
        return diagnose(self.meta())


def diagnose(info: dict[str, Any]) -> str | None:
    """Why a sampled-data kernel recorded as ``info`` (:meth:`SampledKernel.meta`) cannot
    be switched on, with the remedy; None where it is converged and not empty."""
    empty = not info.get("volume_fraction", 0.0) > 0
    if info.get("converged") and not empty:
        return None
    history = info.get("history") or []
    trend = ", ".join(f"{v:.3f} after {p}" for p, v, _ in history[-4:])
    motion = info.get("motion_cells")
    moves = (
        "" if not motion
        else " One control period moves the state a median "
        + "/".join(f"{m:.2g}" for m in motion) + " cells along the grid's axes, so "
        "interpolating W between nodes loses more per period than the motion gains."
    )  # fmt: skip
    state = "is empty" if empty else f"did not settle in {info.get('periods')} periods"
    return (
        f"the sampled-data kernel W {state} (volume fraction {trend or 'unknown'} periods): "
        f"W drains from its top down to its zero level on a grid this coarse.{moves} "
        "Use a finer --grid, above all along the axes one period moves the state least "
        "(the quadrotor's W settles from 31,31,15), or a kernel without a control period "
        "(--period 0) for the continuous-time rule."
    )


def _successors(
    system: System,
    X: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    settings: SampledSettings,
    grid: Grid,
) -> Successors:
    """One period from each state of ``X`` (M, n) under every candidate control and every
    corner of the box ``lo``, ``hi`` (M or 1, k), located on ``grid``; one control and
    corner at a time, so only one block of coordinates is held."""
    dt, steps = settings.period / settings.steps, settings.steps
    masks = corner_masks(np.any(hi > lo, axis=0))
    pairs = list(itertools.product(control_candidates(system), masks))
    out: Successors | None = None
    M, size = X.shape[0], 1 << 18
    out = Successors(np.empty((len(pairs), M), np.int32 if padded_size(grid) < 2**31 else np.int64),
                     np.empty((len(pairs), M, X.shape[1]), np.float32),
                     np.empty((len(pairs), M), np.float32), len(masks))  # fmt: skip
    for j, (u, mask) in enumerate(pairs):
        D = np.ascontiguousarray(np.where(mask[None, :], hi, lo), dtype=np.float64)
        for a in range(0, M, size):  # one block of coordinates at a time
            b = min(M, a + size)
            box = D[a:b] if D.shape[0] > 1 else D
            Y, L = system.module.flow_batch(np.ascontiguousarray(X[a:b]), u, box, dt, steps)
            block = Successors.locate(Y[None], L[None], len(masks), grid)
            out.base[j, a:b], out.frac[j, a:b], out.L[j, a:b] = block.base, block.frac, block.L
    return out


#: Off-grid states sampled to measure W's off-grid defect.
DEFECT_SAMPLES = 20000


def sampled_kernel(
    system: System,
    grid: Grid,
    V: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    scheme: str,
    settings: SampledSettings,
) -> SampledKernel:
    """``W`` for the kernel ``V`` (grid shape) computed under the disturbance box ``lo``,
    ``hi`` (N or 1, k) with the stencil ``scheme``; its off-grid defect measured at
    random states of ``{W >= 0}`` (seeded: the same inputs give the same ``W``)."""
    start = time.perf_counter()
    X = grid.points()
    eps = erosion_margin(V, grid, scheme, settings.erosion)
    lo, hi = np.atleast_2d(lo), np.atleast_2d(hi)
    succ = _successors(system, X, lo, hi, settings, grid)
    offsets = corner_offsets(grid)
    first = np.zeros(X.shape[0], np.int16)
    low = float(system.l_batch(X).min())
    floor = low if low < 0 else -np.inf
    W0 = np.ascontiguousarray((V - eps).ravel(), dtype=np.float64)
    W = W0
    per_window = max(1, int(np.ceil(settings.window / settings.period - 1e-9)))
    confirm = int(np.ceil(settings.confirm / settings.period - 1e-9))
    periods, residual, converged = 0, np.inf, False
    quiet: tuple[int, int] | None = None  # (period, nodes in {W >= 0}) when it went quiet
    history: list[tuple[int, int, float]] = []  # (period, nodes in {W >= 0}, top of W)
    while periods < settings.max_periods:
        before = W
        for _ in range(per_window):
            game = best_worst(padded(W, grid), succ.base, succ.frac, succ.L, succ.q, offsets, first)
            W = np.maximum(floor, np.minimum(W, game))
        inside = int(np.count_nonzero(W >= 0))
        if not history or periods + per_window >= 2 * history[-1][0]:
            history.append((periods + per_window, inside, float(W.max())))
        band = (np.abs(before) <= settings.band) | (np.abs(W) <= settings.band)
        residual = float(np.max(before[band] - W[band])) if band.any() else 0.0
        if residual >= settings.tol or (quiet is not None and inside != quiet[1]):
            quiet = None
        elif quiet is None:
            quiet = (periods, inside)
        periods += per_window
        if quiet is not None and periods - quiet[0] >= max(quiet[0], confirm):
            converged = True
            break
        if inside == 0:  # W only falls: an empty {W >= 0} stays empty
            break
    history.append((periods, int(np.count_nonzero(W >= 0)), float(W.max())))
    del succ
    kernel = V.ravel() >= 0
    eroded = W0 >= 0
    return SampledKernel(
        W.reshape(grid.shape), settings, converged, periods, residual,
        time.perf_counter() - start,
        float(np.sum(kernel & ~eroded) / max(kernel.sum(), 1)),
        float(np.sum(eroded & (W < 0)) / max(eroded.sum(), 1)),
        _defect(system, grid, W, lo, hi, settings),
        [(p, n / grid.size, top) for p, n, top in history],
        _motion(system, grid, V, lo, hi, settings),
    )  # fmt: skip


def _motion(
    system: System,
    grid: Grid,
    V: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    settings: SampledSettings,
) -> list[float]:
    """Median over the kernel's nodes of how many cells one period moves the state along
    each axis, at the controls' mid-point and the disturbance box's centre (n,)."""
    X = grid.points()[V.ravel() >= 0]
    if not len(X):
        return [0.0] * grid.ndim
    X = np.ascontiguousarray(X[:: max(1, len(X) // 2000)])
    u = 0.5 * (system.u_min + system.u_max)
    mid = np.ascontiguousarray((0.5 * (lo + hi)).mean(axis=0, keepdims=True))
    Y, _ = system.module.flow_batch(X, u, mid, settings.period / settings.steps, settings.steps)
    return [float(v) for v in np.median(np.abs(Y - X) / grid.dx, axis=0)]


def _defect(
    system: System,
    grid: Grid,
    W: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    settings: SampledSettings,
) -> float:
    """The largest ``W(x) - max_u min_d min(W(Phi), lmin)`` over random off-grid states
    with ``W >= 0`` (0 if none falls short): how much one period can cost off the nodes."""
    rng = np.random.default_rng(0)
    X = rng.uniform(grid.lo, grid.lo + grid.dx * (np.asarray(grid.shape) - 1),
                    (DEFECT_SAMPLES, grid.ndim))  # fmt: skip
    per_node = lo.shape[0] > 1
    rows = [W[None, :], lo.T, hi.T] if per_node else [W[None, :]]
    args = (
        np.asarray(grid.lo, np.float64), np.asarray(grid.dx, np.float64),
        np.asarray(grid.shape, np.int64), np.asarray(grid.periodic, np.bool_),
    )  # fmt: skip
    at = interpolate_many(np.ascontiguousarray(np.vstack(rows)), *args, X)
    value = at[:, 0]
    keep = value >= 0
    if not keep.any():
        return 0.0
    X = np.ascontiguousarray(X[keep])
    k = lo.shape[1]
    lo_x = np.ascontiguousarray(at[keep, 1 : 1 + k]) if per_node else lo
    hi_x = np.ascontiguousarray(at[keep, 1 + k :]) if per_node else hi
    succ = _successors(system, X, lo_x, hi_x, settings, grid)
    game = best_worst(padded(W, grid), succ.base, succ.frac, succ.L, succ.q,
                      corner_offsets(grid), np.zeros(len(X), np.int16))  # fmt: skip
    return float(max(0.0, np.max(value[keep] - game)))
