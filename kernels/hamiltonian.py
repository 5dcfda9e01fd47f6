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

JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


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
    alpha: np.ndarray,
) -> np.ndarray:
    """``min(0, H_LF)`` at every node: the right-hand side of ``dV/dtau``.

    Dm, Dp (n, N): left and right derivatives; alpha (N, n). A disturbance box table with
    one row is the same at every node.
    """
    n, N = Dm.shape
    m = um.shape[0]
    k = dm.shape[1]
    stride = 0 if dm.shape[0] == 1 else 1  # one row shared by every node, or one per node
    out = np.empty(N, dtype=Dm.dtype)
    for i in prange(N):
        row = i * stride
        value = 0.0
        for a in range(n):
            p = 0.5 * (Dm[a, i] + Dp[a, i])
            value += p * h[i, a] + 0.5 * alpha[i, a] * (Dp[a, i] - Dm[a, i])
        for j in range(m):
            c = 0.0
            for a in range(n):
                c += 0.5 * (Dm[a, i] + Dp[a, i]) * g[i, a, j]
            value += c * um[j] + abs(c) * uh[j]
        for q in range(k):
            e = 0.0
            for a in range(n):
                e += 0.5 * (Dm[a, i] + Dp[a, i]) * gd[i, a, q]
            value += e * dm[row, q] - abs(e) * dh[row, q]
        out[i] = min(0.0, value)
    return out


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
