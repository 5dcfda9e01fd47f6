"""Multilinear interpolation of fields on a uniform grid at off-grid states (Numba).

The replay engine asks for ``V``, ``dV/dx`` and ``u*`` at the current state every step:
:func:`interpolate` evaluates all stacked fields at once from the ``2^n`` surrounding
nodes. Periodic dimensions wrap; beyond a non-periodic face the state is clamped to it.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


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
    for i in range(n):
        s = (x[i] - lo[i]) / dx[i]
        if periodic[i]:
            s = s % shape[i]
            k = int(np.floor(s))
            base[i] = k
            frac[i] = s - k
        else:
            s = min(max(s, 0.0), shape[i] - 1.0)
            k = min(int(np.floor(s)), shape[i] - 2)
            base[i] = k
            frac[i] = s - k
    out = np.zeros(fields.shape[0])
    for corner in range(1 << n):
        weight = 1.0
        flat = 0
        for i in range(n):
            bit = (corner >> i) & 1
            k = base[i] + bit
            if periodic[i]:
                k = k % shape[i]
            weight *= frac[i] if bit else 1.0 - frac[i]
            flat = flat * shape[i] + k
        if weight != 0.0:
            for f in range(fields.shape[0]):
                out[f] += weight * fields[f, flat]
    return out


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
        out[j] = interpolate(fields, lo, dx, shape, periodic, X[j])
    return out
