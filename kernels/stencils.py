"""Upwind one-sided derivatives along one axis: ENO2 and WENO5 (Osher & Fedkiw ch. 3).

An axis of a C-ordered N-D array is viewed as (outer, n, inner); the kernels return the
left (``D-``) and right (``D+``) derivatives at every node. Beyond the ends a periodic
axis wraps and any other axis is extrapolated linearly, so the stencil sees a smooth
continuation rather than a wall. Nodes whose stencil lies inside the axis take a
branch-free path that vectorises: over the inner index, or along the axis itself when
the axis is the last one (inner = 1).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


@njit(inline="always", **JIT)
def _at(V: np.ndarray, a: int, j: int, b: int, n: int, periodic: bool) -> float:
    """V[a, j, b] with j possibly outside [0, n): wrapped or extrapolated linearly."""
    if 0 <= j < n:
        return V[a, j, b]
    if periodic:
        return V[a, j % n, b]
    if j < 0:
        return V[a, 0, b] + j * (V[a, 1, b] - V[a, 0, b])
    return V[a, n - 1, b] + (j - n + 1) * (V[a, n - 1, b] - V[a, n - 2, b])


@njit(inline="always", **JIT)
def _eno2(vm2: float, vm1: float, v0: float, vp1: float, vp2: float, inv: float):
    """ENO2 left and right derivatives at the centre of five samples."""
    d2m = vm2 - 2.0 * vm1 + v0  # second differences (times dx^2)
    d20 = vm1 - 2.0 * v0 + vp1
    d2p = v0 - 2.0 * vp1 + vp2
    cm = d2m if abs(d2m) <= abs(d20) else d20
    cp = d20 if abs(d20) <= abs(d2p) else d2p
    return (v0 - vm1 + 0.5 * cm) * inv, (vp1 - v0 - 0.5 * cp) * inv


@njit(inline="always", **JIT)
def _weno(v1: float, v2: float, v3: float, v4: float, v5: float) -> float:
    """Jiang-Peng WENO5 combination of five one-sided first differences."""
    # the three candidates times 6 (a constant divisor is a division: LLVM may not turn it
    # into a product without fast-math; the 6 comes out once, at the end)
    p1 = 2.0 * v1 - 7.0 * v2 + 11.0 * v3
    p2 = -v2 + 5.0 * v3 + 2.0 * v4
    p3 = 2.0 * v3 + 5.0 * v4 - v5
    s1 = 13.0 / 12.0 * (v1 - 2.0 * v2 + v3) ** 2 + 0.25 * (v1 - 4.0 * v2 + 3.0 * v3) ** 2
    s2 = 13.0 / 12.0 * (v2 - 2.0 * v3 + v4) ** 2 + 0.25 * (v2 - v4) ** 2
    s3 = 13.0 / 12.0 * (v3 - 2.0 * v4 + v5) ** 2 + 0.25 * (3.0 * v3 - 4.0 * v4 + v5) ** 2
    # epsilon scaled to the data (Osher & Fedkiw eq. 3.38), so flat regions stay 5th order
    eps = 1e-6 * max(v1 * v1, v2 * v2, v3 * v3, v4 * v4, v5 * v5) + 1e-99
    # the weights c_k / (s_k + eps)^2 times (s_1 + eps)^2 (s_2 + eps)^2 (s_3 + eps)^2 /
    # eps^6: two divisions in all instead of four; s_k <= 34 max v^2, so s_k / eps < 3.4e7
    # and every factor lies in [1, 1.2e15]: nothing underflows or overflows
    inv = 1.0 / eps
    q1 = (1.0 + s1 * inv) ** 2
    q2 = (1.0 + s2 * inv) ** 2
    q3 = (1.0 + s3 * inv) ** 2
    a1 = 0.1 * q2 * q3
    a2 = 0.6 * q1 * q3
    a3 = 0.3 * q1 * q2
    return (a1 * p1 + a2 * p2 + a3 * p3) / (6.0 * (a1 + a2 + a3))


@njit(inline="always", **JIT)
def _weno5(w0: float, w1: float, w2: float, w3: float, w4: float, w5: float, w6: float, inv: float):
    """WENO5 left and right derivatives at the centre of seven samples."""
    d0, d1, d2 = (w1 - w0) * inv, (w2 - w1) * inv, (w3 - w2) * inv
    d3, d4, d5 = (w4 - w3) * inv, (w5 - w4) * inv, (w6 - w5) * inv
    return _weno(d0, d1, d2, d3, d4), _weno(d5, d4, d3, d2, d1)


@njit(parallel=True, **JIT)
def eno2(V: np.ndarray, dx: float, periodic: bool, Dm: np.ndarray, Dp: np.ndarray) -> None:
    """Second-order ENO left and right derivatives of V (outer, n, inner) into Dm, Dp."""
    A, n, B = V.shape
    inv = 1.0 / dx
    if B == 1:  # along the contiguous axis: one row per task
        for a in prange(A):
            for j in range(2, n - 2):
                Dm[a, j, 0], Dp[a, j, 0] = _eno2(
                    V[a, j - 2, 0], V[a, j - 1, 0], V[a, j, 0], V[a, j + 1, 0], V[a, j + 2, 0], inv
                )
            for j in (0, 1, n - 2, n - 1):
                Dm[a, j, 0], Dp[a, j, 0] = _eno2(
                    _at(V, a, j - 2, 0, n, periodic), _at(V, a, j - 1, 0, n, periodic), V[a, j, 0],
                    _at(V, a, j + 1, 0, n, periodic), _at(V, a, j + 2, 0, n, periodic), inv,
                )  # fmt: skip
        return
    for t in prange(A * n):
        a, j = t // n, t % n
        if 2 <= j < n - 2:
            for b in range(B):
                Dm[a, j, b], Dp[a, j, b] = _eno2(
                    V[a, j - 2, b], V[a, j - 1, b], V[a, j, b], V[a, j + 1, b], V[a, j + 2, b], inv
                )
        else:
            for b in range(B):
                Dm[a, j, b], Dp[a, j, b] = _eno2(
                    _at(V, a, j - 2, b, n, periodic), _at(V, a, j - 1, b, n, periodic), V[a, j, b],
                    _at(V, a, j + 1, b, n, periodic), _at(V, a, j + 2, b, n, periodic), inv,
                )  # fmt: skip


@njit(parallel=True, **JIT)
def weno5(V: np.ndarray, dx: float, periodic: bool, Dm: np.ndarray, Dp: np.ndarray) -> None:
    """Fifth-order WENO left and right derivatives of V (outer, n, inner) into Dm, Dp."""
    A, n, B = V.shape
    inv = 1.0 / dx
    if B == 1:
        for a in prange(A):
            for j in range(3, n - 3):
                Dm[a, j, 0], Dp[a, j, 0] = _weno5(
                    V[a, j - 3, 0], V[a, j - 2, 0], V[a, j - 1, 0], V[a, j, 0],
                    V[a, j + 1, 0], V[a, j + 2, 0], V[a, j + 3, 0], inv,
                )  # fmt: skip
            for j in (0, 1, 2, n - 3, n - 2, n - 1):
                Dm[a, j, 0], Dp[a, j, 0] = _weno5(
                    _at(V, a, j - 3, 0, n, periodic), _at(V, a, j - 2, 0, n, periodic),
                    _at(V, a, j - 1, 0, n, periodic), V[a, j, 0], _at(V, a, j + 1, 0, n, periodic),
                    _at(V, a, j + 2, 0, n, periodic), _at(V, a, j + 3, 0, n, periodic), inv,
                )  # fmt: skip
        return
    for t in prange(A * n):
        a, j = t // n, t % n
        if 3 <= j < n - 3:
            for b in range(B):
                Dm[a, j, b], Dp[a, j, b] = _weno5(
                    V[a, j - 3, b], V[a, j - 2, b], V[a, j - 1, b], V[a, j, b],
                    V[a, j + 1, b], V[a, j + 2, b], V[a, j + 3, b], inv,
                )  # fmt: skip
        else:
            for b in range(B):
                Dm[a, j, b], Dp[a, j, b] = _weno5(
                    _at(V, a, j - 3, b, n, periodic), _at(V, a, j - 2, b, n, periodic),
                    _at(V, a, j - 1, b, n, periodic), V[a, j, b], _at(V, a, j + 1, b, n, periodic),
                    _at(V, a, j + 2, b, n, periodic), _at(V, a, j + 3, b, n, periodic), inv,
                )  # fmt: skip


SCHEMES = {"eno2": eno2, "weno5": weno5}


def gradients_into(
    V: np.ndarray, dx: np.ndarray, periodic: np.ndarray, scheme: str, Dm: np.ndarray, Dp: np.ndarray
) -> None:
    """Left and right derivatives of V (grid shape) along every axis into Dm, Dp (n, N)."""
    kernel = SCHEMES[scheme]
    shape = V.shape
    for i in range(V.ndim):
        view = (int(np.prod(shape[:i])), shape[i], int(np.prod(shape[i + 1 :])))
        kernel(
            V.reshape(view), float(dx[i]), bool(periodic[i]),
            Dm[i].reshape(view), Dp[i].reshape(view),
        )  # fmt: skip


def gradients(
    V: np.ndarray, dx: np.ndarray, periodic: np.ndarray, scheme: str
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Left and right derivatives of V (grid shape) along every axis, each of V's shape."""
    Dm = np.empty((V.ndim, V.size), dtype=V.dtype)
    Dp = np.empty_like(Dm)
    gradients_into(np.ascontiguousarray(V), dx, periodic, scheme, Dm, Dp)
    return [d.reshape(V.shape) for d in Dm], [d.reshape(V.shape) for d in Dp]
