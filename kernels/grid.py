"""Uniform grids of 2 to 5 dimensions, with periodic dimensions (CLI.md convention).

Node ``i`` of a dimension is ``lo + i (hi - lo) / (n - 1)``, or ``lo + i (hi - lo) / n``
for a periodic one (whose last node is one step before ``hi`` = ``lo`` again).
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from ..core.errors import InputError, LimitError
from ..systems import System

#: Peak memory of a kernel solve with its sampled-data kernel, per node and dimension
#: plus one [bytes]: measured 580 B/node in 3-D (quadrotor, 41^3 against 81^3) and 715
#: in 4-D (cart-pole, 21^4 against 31^4), ``fast``, with ``/usr/bin/time -f %M``.
BYTES_PER_NODE_AND_DIM = 150
#: ... plus what the process holds before the solve [bytes].
BASE_BYTES = 300 << 20


def memory_needed(shape: tuple[int, ...]) -> int:
    """Estimated peak memory [bytes] of solving a kernel on a grid of ``shape``."""
    return BASE_BYTES + BYTES_PER_NODE_AND_DIM * (len(shape) + 1) * int(np.prod(shape))


def check_memory(shape: tuple[int, ...]) -> None:
    """Refuse a grid whose kernel would not fit in this machine's memory."""
    total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    need = memory_needed(shape)
    if need > total:
        raise LimitError(
            f"grid {'x'.join(map(str, shape))} ({np.prod(shape):.3g} nodes) needs about "
            f"{need / 2**30:.1f} GiB for its kernel; this machine has {total / 2**30:.1f} "
            "GiB: choose a coarser --grid"
        )


@dataclass(frozen=True)
class Grid:
    """A uniform grid: ``lo``, ``hi`` (n,), ``shape``, ``periodic`` (n,) bools, names."""

    lo: np.ndarray
    hi: np.ndarray
    shape: tuple[int, ...]
    periodic: np.ndarray
    names: tuple[str, ...]

    def __post_init__(self) -> None:
        if not (len(self.lo) == len(self.hi) == len(self.shape) == len(self.periodic)):
            raise InputError("grid: lo, hi, shape and periodic need one entry per dimension")
        if min(self.shape) < 5:
            raise InputError(f"grid: at least 5 nodes per dimension, not {self.shape}")
        if np.any(self.hi <= self.lo):
            raise InputError("grid: every dimension needs lo < hi")

    @classmethod
    def for_system(cls, system: System, shape: tuple[int, ...] | None = None) -> Grid:
        """The system file's default grid, optionally at another resolution."""
        shape = tuple(shape) if shape is not None else system.grid_shape
        if len(shape) != system.nx:
            raise InputError(f"grid: {system.name} has {system.nx} states, not {len(shape)}")
        check_memory(shape)
        return cls(
            system.grid_min.copy(), system.grid_max.copy(), shape, system.periodic.copy(),
            system.state_names,
        )  # fmt: skip

    @property
    def ndim(self) -> int:
        """Number of dimensions."""
        return len(self.shape)

    @property
    def size(self) -> int:
        """Number of nodes."""
        return int(np.prod(self.shape))

    @property
    def dx(self) -> np.ndarray:
        """Spacing per dimension (n,)."""
        n = np.asarray(self.shape, dtype=np.float64)
        return (self.hi - self.lo) / np.where(self.periodic, n, n - 1)

    def axis(self, i: int) -> np.ndarray:
        """The node coordinates of dimension ``i``."""
        return self.lo[i] + np.arange(self.shape[i]) * self.dx[i]

    def points(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """The nodes ``start:stop`` in C order (all by default), shape (count, ndim)."""
        flat = np.arange(start, self.size if stop is None else min(stop, self.size))
        index = np.unravel_index(flat, self.shape)
        out = np.empty((flat.size, self.ndim))
        for i in range(self.ndim):
            out[:, i] = self.axis(i)[index[i]]
        return out

    def chunks(self, size: int = 1 << 18) -> Iterator[tuple[int, int]]:
        """``(start, stop)`` of consecutive blocks of at most ``size`` nodes: for passes
        over a large grid that hold one block of temporaries at a time."""
        for start in range(0, self.size, size):
            yield start, min(self.size, start + size)

    def section(self, names: Sequence[str]) -> Grid:
        """The grid over the named dimensions alone (a disturbance table's grid is the
        system grid over the GP's input states)."""
        dims = [self.names.index(n) for n in names]
        return Grid(
            self.lo[dims], self.hi[dims], tuple(self.shape[i] for i in dims),
            self.periodic[dims], tuple(names),
        )  # fmt: skip

    def section_index(self, names: Sequence[str]) -> np.ndarray:
        """For each node (size,), in C order, the flat index of the node of
        ``section(names)`` at its coordinates in those dimensions."""
        dims = [self.names.index(n) for n in names]
        idx = np.indices(self.shape).reshape(self.ndim, -1)[dims]
        return np.ravel_multi_index(idx, tuple(self.shape[i] for i in dims))

    def interior(self, margin: int) -> np.ndarray:
        """Mask (shape) of nodes at least ``margin`` cells from a non-periodic face.

        The margin shrinks on coarse axes (at most an eighth of the nodes per face), so
        that the mask never hides the middle three quarters of a dimension.
        """
        mask = np.ones(self.shape, dtype=bool)
        for i, n in enumerate(self.shape):
            cut = min(margin, n // 8)
            if self.periodic[i] or cut <= 0:
                continue
            index = [slice(None)] * self.ndim
            index[i] = np.r_[0:cut, n - cut : n]
            mask[tuple(index)] = False
        return mask
