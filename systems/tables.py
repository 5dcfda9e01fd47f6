"""Fields on uniform grids: multilinear lookup (Numba) and the disturbance table D(x).

Every stage reads gridded fields at off-grid states: the replay engine asks for ``V``,
``dV/dx`` and ``u*`` every step, the kernel solver and the supervisors for the GP's
``mu +/- m sigma``, the counterfactual plant for the GP mean. :func:`interpolate`
evaluates all stacked fields at once from the ``2^n`` surrounding nodes. Periodic
dimensions wrap; beyond a non-periodic face the state is clamped to it.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numba import njit, prange

from ..core.errors import InputError

if TYPE_CHECKING:
    from .model import System

JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


@njit(inline="always", **JIT)
def locate(
    lo: np.ndarray,
    dx: np.ndarray,
    shape: np.ndarray,
    periodic: np.ndarray,
    x: np.ndarray,
    base: np.ndarray,
    frac: np.ndarray,
) -> None:
    """The cell of ``x`` (n,): its lower node ``base`` and the fractions ``frac`` along
    each dimension, written into those arrays (n,)."""
    for i in range(x.shape[0]):
        s = (x[i] - lo[i]) / dx[i]
        if periodic[i]:
            s = s % shape[i]
            k = int(np.floor(s))
        else:
            s = min(max(s, 0.0), shape[i] - 1.0)
            k = min(int(np.floor(s)), shape[i] - 2)
        base[i] = k
        frac[i] = s - k


@njit(inline="always", **JIT)
def corner(
    c: int, base: np.ndarray, frac: np.ndarray, shape: np.ndarray, periodic: np.ndarray
) -> tuple[float, int]:
    """Weight and flat C-order index of corner ``c`` (bit i: upper node along i) of the
    cell found by :func:`locate`."""
    weight = 1.0
    flat = 0
    for i in range(base.shape[0]):
        bit = (c >> i) & 1
        k = base[i] + bit
        if periodic[i]:
            k = k % shape[i]
        weight *= frac[i] if bit else 1.0 - frac[i]
        flat = flat * shape[i] + k
    return weight, flat


@njit(**JIT)
def interpolate(
    fields: np.ndarray,
    lo: np.ndarray,
    dx: np.ndarray,
    shape: np.ndarray,
    periodic: np.ndarray,
    x: np.ndarray,
) -> np.ndarray:
    """Values (F,) of ``fields`` (F, N), N = prod(shape) in C order, at the state ``x``."""
    n = x.shape[0]
    base = np.empty(n, dtype=np.int64)
    frac = np.empty(n)
    locate(lo, dx, shape, periodic, x, base, frac)
    out = np.zeros(fields.shape[0])
    for c in range(1 << n):
        weight, flat = corner(c, base, frac, shape, periodic)
        if weight != 0.0:
            for f in range(fields.shape[0]):
                out[f] += weight * fields[f, flat]
    return out


@njit(**JIT)
def value_at(
    field: np.ndarray,
    lo: np.ndarray,
    dx: np.ndarray,
    shape: np.ndarray,
    periodic: np.ndarray,
    x: np.ndarray,
    base: np.ndarray,
    frac: np.ndarray,
) -> float:
    """One field (N,) at ``x`` (n,), with scratch ``base``, ``frac`` (n,): the lookup of
    :func:`interpolate` without its allocations, for loops that call it millions of times."""
    locate(lo, dx, shape, periodic, x, base, frac)
    out = 0.0
    for c in range(1 << x.shape[0]):
        weight, flat = corner(c, base, frac, shape, periodic)
        if weight != 0.0:
            out += weight * field[flat]
    return out


@njit(**JIT)
def box_at(
    fields: np.ndarray,
    lo: np.ndarray,
    dx: np.ndarray,
    shape: np.ndarray,
    periodic: np.ndarray,
    dims: np.ndarray,
    channels: np.ndarray,
    m: np.ndarray,
    prior_lo: np.ndarray,
    prior_hi: np.ndarray,
    x: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The box ``lo``, ``hi`` (k,) at the state ``x`` (n,): ``prior_lo``, ``prior_hi``
    (k,) with ``mu -/+ m sigma`` of ``fields`` (2 c, N: mu then sigma per table channel,
    read at ``x[dims]``) on the system channels ``channels`` (c,), ``m`` (c,)."""
    v = interpolate(fields, lo, dx, shape, periodic, x[dims])
    out_lo, out_hi = prior_lo.copy(), prior_hi.copy()
    c = channels.shape[0]
    for j in range(c):
        out_lo[channels[j]] = v[j] - m[j] * v[c + j]
        out_hi[channels[j]] = v[j] + m[j] * v[c + j]
    return out_lo, out_hi


@njit(parallel=True, **JIT)
def interpolate_many(
    fields: np.ndarray,
    lo: np.ndarray,
    dx: np.ndarray,
    shape: np.ndarray,
    periodic: np.ndarray,
    X: np.ndarray,
) -> np.ndarray:
    """Values (M, F) at M states ``X`` (M, n)."""
    out = np.empty((X.shape[0], fields.shape[0]))
    for j in prange(X.shape[0]):
        row = interpolate(fields, lo, dx, shape, periodic, X[j])
        for f in range(fields.shape[0]):  # not out[j] = row: no shape-error path to compile
            out[j, f] = row[f]
    return out


@dataclass(frozen=True)
class DisturbanceTable:
    """A disturbance table (CLI.md ``disturbance.npz``) over some state dimensions.

    ``fields`` (2 k, M): ``mu`` then ``sigma`` per channel of ``channels``, on the grid
    ``lo``, ``dx``, ``shape``, ``periodic`` over the states ``dims`` (indices into the
    system's state vector); ``m`` (k,) the bound's width in sigmas per channel: the
    table's ``m_<c>`` where it has one (a calibrated multiplier), else its ``m``.
    """

    path: str
    channels: tuple[str, ...]
    dims: np.ndarray
    lo: np.ndarray
    dx: np.ndarray
    shape: np.ndarray
    periodic: np.ndarray
    fields: np.ndarray
    m: np.ndarray
    meta: dict

    @classmethod
    def load(cls, path: Path, system: System) -> DisturbanceTable:
        """Read a table; its dimensions must be states of ``system`` (by name), and take
        the system's periodicity."""
        with np.load(path, allow_pickle=False) as f:
            return cls.from_arrays({k: f[k] for k in f.files}, system, str(path))

    @classmethod
    def from_arrays(
        cls, f: Mapping[str, np.ndarray], system: System, path: str = "(in memory)"
    ) -> DisturbanceTable:
        """A table from its named arrays (the ``disturbance.npz`` layout), ``path`` naming
        it in errors and reports."""
        names = [str(n) for n in f["dim_names"]]
        unknown = [n for n in names if n not in system.state_names]
        if unknown:
            raise InputError(f"{path}: table dimensions {unknown} are not states")
        dims = np.array([system.state_index(n) for n in names], dtype=np.int64)
        shape = np.asarray(f["shape"], dtype=np.int64)
        lo = np.asarray(f["grid_min"], dtype=np.float64)
        hi = np.asarray(f["grid_max"], dtype=np.float64)
        periodic = np.asarray(system.periodic, dtype=np.bool_)[dims]
        dx = np.where(periodic, (hi - lo) / shape, (hi - lo) / np.maximum(shape - 1, 1))
        channels = tuple(k[3:] for k in f if k.startswith("mu_"))
        mus = [np.ravel(f[f"mu_{c}"]) for c in channels]
        fields = np.stack(mus + [np.ravel(f[f"sigma_{c}"]) for c in channels])
        meta = json.loads(str(f["meta"])) if "meta" in f else {}
        m = np.array([float(f[f"m_{c}"] if f"m_{c}" in f else f["m"]) for c in channels])
        if np.any(fields[len(channels) :] < 0):
            raise InputError(f"{path}: negative sigma")
        fields = fields.astype(np.float64)
        return cls(path, channels, dims, lo, dx, shape, periodic, fields, m, meta)

    def channel_indices(self, system: System) -> np.ndarray:
        """Index of each table channel among the system's channels."""
        return np.array([system.channel_index(c) for c in self.channels], dtype=np.int64)

    def at_many(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``mu`` and ``sigma`` (M, k) at the states ``X`` (M, n)."""
        v = interpolate_many(
            self.fields, self.lo, self.dx, self.shape, self.periodic,
            np.ascontiguousarray(X[:, self.dims]),
        )  # fmt: skip
        k = len(self.channels)
        return v[:, :k], v[:, k:]

    def at(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``mu`` and ``sigma`` (k,) per table channel at the state ``x`` (n,)."""
        v = interpolate(self.fields, self.lo, self.dx, self.shape, self.periodic, x[self.dims])
        k = len(self.channels)
        return v[:k], v[k:]
