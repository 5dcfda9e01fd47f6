"""The HJI Hamiltonian of a control-affine game with box sets, and its Lax-Friedrichs form.

For ``f = h(x) + g(x) u + G_d(x) d``, ``u`` in a box (mid ``um``, half-width ``uh``) and
``d`` in a box ``D(x)`` (mid ``dm(x)``, half-width ``dh(x)``):

    H(x, p) = max_u min_d p.f = p.h + (g'p).um + |g'p|.uh + (G_d'p).dm - |G_d'p|.dh

The Lax-Friedrichs dissipation coefficient of dimension ``i`` is the exact maximum of
``|f_i|`` over both boxes, ``|h_i + g_i.um + G_di.dm| + |g_i|.uh + |G_di|.dh``: it depends
on the state only, and for a non-symmetric box (the quadrotor's U) it is far smaller
than the usual ``|f| + |g| max|u|``.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..core.compiling import compile_once

JIT = {"cache": True, "nogil": True, "error_model": "numpy", "fastmath": {"contract"}}


def dissipation(
    h: np.ndarray,
    g: np.ndarray,
    gd: np.ndarray,
    um: np.ndarray,
    uh: np.ndarray,
    dm: np.ndarray,
    dh: np.ndarray,
) -> np.ndarray:
    """Per-node LF coefficients alpha (N, n) from h (N, n), g (N, n, m), gd (N, n, k),
    control box mid/half (m,), disturbance box mid/half (N or 1, k)."""
    centre = (
        h + g @ um + np.einsum("nik,nk->ni", gd, np.broadcast_to(dm, (h.shape[0], dm.shape[1])))
    )
    spread = np.abs(g) @ uh + np.einsum(
        "nik,nk->ni", np.abs(gd), np.broadcast_to(dh, (h.shape[0], dh.shape[1]))
    )
    return np.abs(centre) + spread


BLOCK = 1024  # nodes per task: the temporaries of one block stay in L1/L2

ZERO, CONSTANT, VARYING = 0, 1, 2


def column_kinds(table: np.ndarray) -> np.ndarray:
    """For a node-last table (n, c, N or 1): each column's kind (n, c) int8, ZERO where it
    is 0 at every node, CONSTANT where it has one value (``table[i, j, 0]``), VARYING
    else. :func:`lax_friedrichs` skips a zero column and folds a constant one, so
    they cost no memory traffic (the cart-pole's g and G_d are 4 x 3 tables with 4
    columns that vary)."""
    first = table[:, :, :1]
    same = np.all(table == first, axis=2)
    kinds = np.where(same, CONSTANT, VARYING).astype(np.int8)
    kinds[same & (first[:, :, 0] == 0)] = ZERO
    return kinds


@njit(inline="always", **JIT)
def _column(table: np.ndarray, r: int, c: int, lo: int, hi: int, out: np.ndarray) -> None:
    """``table[r, c, lo:hi]`` into ``out``, or its single column broadcast."""
    if table.shape[2] == 1:
        v = table[r, c, 0]
        for t in range(hi - lo):
            out[t] = v
    else:
        for t in range(hi - lo):
            out[t] = table[r, c, lo + t]


@compile_once
@njit(parallel=True, **JIT)
def lax_friedrichs(
    Dm: np.ndarray,
    Dp: np.ndarray,
    h: np.ndarray,
    g: np.ndarray,
    gd: np.ndarray,
    um: np.ndarray,
    uh: np.ndarray,
    dm: np.ndarray,
    dh: np.ndarray,
    V: np.ndarray,
    V0: np.ndarray,
    a: float,
    b: float,
    dt: np.ndarray,
    floor: float,
    gkind: np.ndarray,
    gdkind: np.ndarray,
) -> np.ndarray:
    """The Runge-Kutta stage ``max(floor, a V0 + b (V + dt min(0, H_LF)))`` at every node.

    Node-last layout: Dm, Dp (n, N) left and right derivatives of V; h (n, N); g (n, m,
    N or 1); gd (n, k, N or 1); disturbance box mid/half dm, dh (1, k, N or 1), where a
    last axis of 1 is shared by every node; ``gkind`` (n, m), ``gdkind`` (n, k): the
    tables' :func:`column_kinds`. The dissipation coefficient is the tight
    bound of :func:`dissipation`, computed here from the same numbers. Blocks of nodes
    are processed with the node index innermost, so every loop vectorises.
    (``a = 0, b = 1, dt = 1, V = 0, floor = -inf`` gives the rate ``min(0, H_LF)``.)
    ``floor`` < 0 bounds V from below: that solves the same game for ``max(l, floor)``,
    whose kernel ``{V >= 0}`` is the same (see :mod:`reachaudit.kernels.solver`).
    """
    n, N = Dm.shape
    m, k = um.shape[0], dm.shape[1]
    ft = Dm.dtype
    F = type(Dm[0, 0])  # every constant in V's precision, float32 included
    half, zero = F(0.5), F(0.0)
    out = np.empty(N, dtype=ft)
    for block in prange((N + BLOCK - 1) // BLOCK):
        lo = block * BLOCK
        hi = min(N, lo + BLOCK)
        L = hi - lo
        scratch = np.empty((5, L), ft)
        value, p, w, centre, spread = scratch[0], scratch[1], scratch[2], scratch[3], scratch[4]
        value[:] = zero
        c = np.zeros((m, L), ft)
        e = np.zeros((k, L), ft)
        dmid, dhalf = np.empty((k, L), ft), np.empty((k, L), ft)
        for q in range(k):
            _column(dm, 0, q, lo, hi, dmid[q])
            _column(dh, 0, q, lo, hi, dhalf[q])
        for d in range(n):
            for t in range(L):
                p[t] = half * (Dm[d, lo + t] + Dp[d, lo + t])
                w[t] = half * (Dp[d, lo + t] - Dm[d, lo + t])
                centre[t] = h[d, lo + t]
                spread[t] = zero
            # a column shared by every node is a constant: no copy, two terms fold
            for j in range(m):
                if gkind[d, j] == ZERO:
                    continue
                if gkind[d, j] == CONSTANT:
                    v = g[d, j, 0]
                    shift, width = v * um[j], abs(v) * uh[j]
                    for t in range(L):
                        centre[t] += shift
                        spread[t] += width
                        c[j, t] += p[t] * v
                else:
                    for t in range(L):
                        v = g[d, j, lo + t]
                        centre[t] += v * um[j]
                        spread[t] += abs(v) * uh[j]
                        c[j, t] += p[t] * v
            for q in range(k):
                if gdkind[d, q] == ZERO:
                    continue
                if gdkind[d, q] == CONSTANT:
                    v = gd[d, q, 0]
                    for t in range(L):
                        centre[t] += v * dmid[q, t]
                        spread[t] += abs(v) * dhalf[q, t]
                        e[q, t] += p[t] * v
                else:
                    for t in range(L):
                        v = gd[d, q, lo + t]
                        centre[t] += v * dmid[q, t]
                        spread[t] += abs(v) * dhalf[q, t]
                        e[q, t] += p[t] * v
            for t in range(L):
                value[t] += p[t] * h[d, lo + t] + (abs(centre[t]) + spread[t]) * w[t]
        for j in range(m):
            for t in range(L):
                value[t] += c[j, t] * um[j] + abs(c[j, t]) * uh[j]
        for q in range(k):
            for t in range(L):
                value[t] += e[q, t] * dmid[q, t] - abs(e[q, t]) * dhalf[q, t]
        if dt.shape[0] == 1:
            step = dt[0]
            for t in range(L):
                i = lo + t
                out[i] = max(floor, a * V0[i] + b * (V[i] + step * min(zero, value[t])))
        else:
            for t in range(L):
                i = lo + t
                out[i] = max(floor, a * V0[i] + b * (V[i] + dt[i] * min(zero, value[t])))
    return out


@compile_once
@njit(parallel=True, **JIT)
def optimal_control(P: np.ndarray, g: np.ndarray, um: np.ndarray, uh: np.ndarray) -> np.ndarray:
    """The maximising control ``u* = um + uh sign(g'p)`` (N, m) for gradients P (n, N)."""
    n, N = P.shape
    m = um.shape[0]
    out = np.empty((N, m))
    for i in prange(N):
        for j in range(m):
            c = 0.0
            for a in range(n):
                c += P[a, i] * g[i, a, j]
            s = 1.0 if c > 0 else (-1.0 if c < 0 else 0.0)
            out[i, j] = um[j] + uh[j] * s
    return out
