"""Upwind one-sided derivatives along one axis: ENO2 and WENO5 (Osher & Fedkiw ch. 3).

An axis of a C-ordered N-D array is viewed as (outer, n, inner); the kernels return the
left (``D-``) and right (``D+``) derivatives at every node. Beyond the ends a periodic
axis wraps and any other axis is extrapolated linearly, so the stencil sees a smooth
continuation rather than a wall. Nodes whose stencil lies inside the axis take a
branch-free path that vectorises (see the flat sweeps below). Every constant is in the
array's precision, so a float32 array is computed in float32, eight lanes wide.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..core.compiling import compile_once

# contract: a product and a sum may fuse into one FMA (one rounding instead of two)
JIT = {"cache": True, "nogil": True, "error_model": "numpy", "fastmath": {"contract"}}


@njit(inline="always", **JIT)
def _at(V: np.ndarray, a: int, j: int, b: int, n: int, periodic: bool) -> float:
    """V[a, j, b] with j possibly outside [0, n): wrapped or extrapolated linearly."""
    if 0 <= j < n:
        return V[a, j, b]
    if periodic:
        return V[a, j % n, b]
    F = type(V[a, 0, b])
    if j < 0:
        return V[a, 0, b] + F(j) * (V[a, 1, b] - V[a, 0, b])
    return V[a, n - 1, b] + F(j - n + 1) * (V[a, n - 1, b] - V[a, n - 2, b])


@njit(inline="always", **JIT)
def _sq(x: float) -> float:
    """x squared, in x's precision (``x ** 2`` would be float64)."""
    return x * x


@njit(inline="always", **JIT)
def _eno2(vm2: float, vm1: float, v0: float, vp1: float, vp2: float, inv: float):
    """ENO2 left and right derivatives at the centre of five samples."""
    F = type(v0)  # every constant in the samples' precision, float32 included
    d2m = vm2 - F(2.0) * vm1 + v0  # second differences (times dx^2)
    d20 = vm1 - F(2.0) * v0 + vp1
    d2p = v0 - F(2.0) * vp1 + vp2
    cm = d2m if abs(d2m) <= abs(d20) else d20
    cp = d20 if abs(d20) <= abs(d2p) else d2p
    return (v0 - vm1 + F(0.5) * cm) * inv, (vp1 - v0 - F(0.5) * cp) * inv


@njit(inline="always", **JIT)
def _weno(v1: float, v2: float, v3: float, v4: float, v5: float) -> float:
    """Jiang-Peng WENO5 combination of five one-sided first differences."""
    F = type(v1)  # every constant in the samples' precision, float32 included
    # the three candidates times 6 (a constant divisor is a division: LLVM may not turn it
    # into a product without fast-math; the 6 comes out once, at the end)
    p1 = F(2.0) * v1 - F(7.0) * v2 + F(11.0) * v3
    p2 = -v2 + F(5.0) * v3 + F(2.0) * v4
    p3 = F(2.0) * v3 + F(5.0) * v4 - v5
    c, q = F(13.0 / 12.0), F(0.25)
    s1 = c * _sq(v1 - F(2.0) * v2 + v3) + q * _sq(v1 - F(4.0) * v2 + F(3.0) * v3)
    s2 = c * _sq(v2 - F(2.0) * v3 + v4) + q * _sq(v2 - v4)
    s3 = c * _sq(v3 - F(2.0) * v4 + v5) + q * _sq(F(3.0) * v3 - F(4.0) * v4 + v5)
    # epsilon scaled to the data (Osher & Fedkiw eq. 3.38), so flat regions stay 5th order;
    # the floor 1e-30 only keeps an all-zero stencil finite, in float32 too
    eps = F(1e-6) * max(v1 * v1, v2 * v2, v3 * v3, v4 * v4, v5 * v5) + F(1e-30)
    # the weights c_k / (s_k + eps)^2 times (s_1 + eps)^2 (s_2 + eps)^2 (s_3 + eps)^2 /
    # eps^6: two divisions in all instead of four; s_k <= 34 max v^2, so s_k / eps < 3.4e7
    # and every factor lies in [1, 1.2e15]: the weights stay below 1.5e30, and their
    # products with the candidates below float32's 3.4e38 for first differences up to 1e7
    inv = F(1.0) / eps
    q1 = _sq(F(1.0) + s1 * inv)
    q2 = _sq(F(1.0) + s2 * inv)
    q3 = _sq(F(1.0) + s3 * inv)
    a1 = F(0.1) * q2 * q3
    a2 = F(0.6) * q1 * q3
    a3 = F(0.3) * q1 * q2
    return (a1 * p1 + a2 * p2 + a3 * p3) / (F(6.0) * (a1 + a2 + a3))


@njit(inline="always", **JIT)
def _weno5(w0: float, w1: float, w2: float, w3: float, w4: float, w5: float, w6: float, inv: float):
    """WENO5 left and right derivatives at the centre of seven samples."""
    d0, d1, d2 = (w1 - w0) * inv, (w2 - w1) * inv, (w3 - w2) * inv
    d3, d4, d5 = (w4 - w3) * inv, (w5 - w4) * inv, (w6 - w5) * inv
    return _weno(d0, d1, d2, d3, d4), _weno(d5, d4, d3, d2, d1)


@njit(**JIT)
def _ghost_rows(V: np.ndarray, a: int, j0: int, n: int, periodic: bool, out: np.ndarray) -> None:
    """Rows ``V[a, j0 + k]`` (k < len(out)) into ``out`` (rows, inner), rows outside
    [0, n) wrapped or extrapolated linearly as in :func:`_at`, row by row so each
    vectorises."""
    F = type(V[a, 0, 0])
    for k in range(out.shape[0]):
        j = j0 + k
        if 0 <= j < n or periodic:
            for b in range(out.shape[1]):  # not out[k] = ...: no shape-error path to compile
                out[k, b] = V[a, j % n, b]
        elif j < 0:
            c = F(j)
            for b in range(out.shape[1]):
                out[k, b] = V[a, 0, b] + c * (V[a, 1, b] - V[a, 0, b])
        else:
            c = F(j - n + 1)
            for b in range(out.shape[1]):
                out[k, b] = V[a, n - 1, b] + c * (V[a, n - 1, b] - V[a, n - 2, b])


# The sweeps take the array flat with the axis's stride ``off``: one long unit-stride
# loop over one input and two outputs, which LLVM vectorises (short pencils and
# many-array loops it does not, or poorly). The flat sweep runs over every node whose
# stencil lies inside the array and writes wrong values where the stencil straddles two
# lines of the axis; those nodes, the first and last ``r`` of every line, are then
# recomputed from ghost rows.


@njit(**JIT)
def _eno2_flat(v: np.ndarray, off: int, lo: int, hi: int, inv: float, dm, dp) -> None:
    """ENO2 at flat nodes [lo, hi) of v with neighbours ``off`` apart, into dm, dp."""
    o1 = np.uint64(off)  # unsigned indices: no negative-index wrap-around to block SIMD
    o2 = o1 + o1
    for t in range(np.uint64(lo), np.uint64(hi)):
        x, y = _eno2(v[t - o2], v[t - o1], v[t], v[t + o1], v[t + o2], inv)
        dm[t] = x
        dp[t] = y


@njit(**JIT)
def _weno5_flat(v: np.ndarray, off: int, lo: int, hi: int, inv: float, dm, dp) -> None:
    """WENO5 at flat nodes [lo, hi) of v with neighbours ``off`` apart, into dm, dp."""
    o1 = np.uint64(off)  # unsigned indices: no negative-index wrap-around to block SIMD
    o2 = o1 + o1
    o3 = o2 + o1
    for t in range(np.uint64(lo), np.uint64(hi)):
        x, y = _weno5(v[t - o3], v[t - o2], v[t - o1], v[t], v[t + o1], v[t + o2], v[t + o3], inv)
        dm[t] = x
        dp[t] = y


@njit(**JIT)
def _eno2_rows(S: np.ndarray, inv: float, dm: np.ndarray, dp: np.ndarray) -> None:
    """ENO2 at the middle one of five rows S (5, inner) into dm, dp (inner,)."""
    for b in range(S.shape[1]):
        x, y = _eno2(S[0, b], S[1, b], S[2, b], S[3, b], S[4, b], inv)
        dm[b] = x
        dp[b] = y


@njit(**JIT)
def _weno5_rows(S: np.ndarray, inv: float, dm: np.ndarray, dp: np.ndarray) -> None:
    """WENO5 at the middle one of seven rows S (7, inner) into dm, dp (inner,)."""
    for b in range(S.shape[1]):
        x, y = _weno5(S[0, b], S[1, b], S[2, b], S[3, b], S[4, b], S[5, b], S[6, b], inv)
        dm[b] = x
        dp[b] = y


CHUNK = 8192  # flat nodes per task


@compile_once
@njit(parallel=True, **JIT)
def eno2(V: np.ndarray, dx: float, periodic: bool, Dm: np.ndarray, Dp: np.ndarray) -> None:
    """Second-order ENO left and right derivatives of V (outer, n, inner) into Dm, Dp."""
    A, n, B = V.shape
    inv = type(dx)(1.0) / dx
    v, dm, dp = V.reshape(-1), Dm.reshape(-1), Dp.reshape(-1)
    first, last = 2 * B, A * n * B - 2 * B
    for task in prange((last - first + CHUNK - 1) // CHUNK):
        lo = first + task * CHUNK
        _eno2_flat(v, B, lo, min(last, lo + CHUNK), inv, dm, dp)
    for t in prange(A * 4):
        a, e = t // 4, t % 4
        j = e if e < 2 else n - 4 + e
        if B == 1:  # one node: no ghost rows to allocate
            Dm[a, j, 0], Dp[a, j, 0] = _eno2(
                _at(V, a, j - 2, 0, n, periodic), _at(V, a, j - 1, 0, n, periodic), V[a, j, 0],
                _at(V, a, j + 1, 0, n, periodic), _at(V, a, j + 2, 0, n, periodic), inv,
            )  # fmt: skip
            continue
        S = np.empty((5, B), V.dtype)
        _ghost_rows(V, a, j - 2, n, periodic, S)
        _eno2_rows(S, inv, Dm[a, j], Dp[a, j])


@compile_once
@njit(parallel=True, **JIT)
def weno5(V: np.ndarray, dx: float, periodic: bool, Dm: np.ndarray, Dp: np.ndarray) -> None:
    """Fifth-order WENO left and right derivatives of V (outer, n, inner) into Dm, Dp."""
    A, n, B = V.shape
    inv = type(dx)(1.0) / dx
    v, dm, dp = V.reshape(-1), Dm.reshape(-1), Dp.reshape(-1)
    first, last = 3 * B, A * n * B - 3 * B
    for task in prange((last - first + CHUNK - 1) // CHUNK):
        lo = first + task * CHUNK
        _weno5_flat(v, B, lo, min(last, lo + CHUNK), inv, dm, dp)
    for t in prange(A * 6):
        a, e = t // 6, t % 6
        j = e if e < 3 else n - 6 + e
        if B == 1:  # one node: no ghost rows to allocate
            Dm[a, j, 0], Dp[a, j, 0] = _weno5(
                _at(V, a, j - 3, 0, n, periodic), _at(V, a, j - 2, 0, n, periodic),
                _at(V, a, j - 1, 0, n, periodic), V[a, j, 0], _at(V, a, j + 1, 0, n, periodic),
                _at(V, a, j + 2, 0, n, periodic), _at(V, a, j + 3, 0, n, periodic), inv,
            )  # fmt: skip
            continue
        S = np.empty((7, B), V.dtype)
        _ghost_rows(V, a, j - 3, n, periodic, S)
        _weno5_rows(S, inv, Dm[a, j], Dp[a, j])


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
            V.reshape(view), V.dtype.type(dx[i]), bool(periodic[i]),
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
