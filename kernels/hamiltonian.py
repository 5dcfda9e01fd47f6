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
    V: np.ndarray,
    V0: np.ndarray,
    a: float,
    b: float,
    dt: float,
    floor: float,
) -> np.ndarray:
    """The Runge-Kutta stage ``max(floor, a V0 + b (V + dt min(0, H_LF)))`` at every node.

    Dm, Dp (n, N): left and right derivatives of V; h (N, n). ``g``, ``gd`` and the
    disturbance box ``dm``, ``dh`` hold one row per node, or a single row shared by all
    (the memory traffic is what this kernel costs). The dissipation coefficient is the
    tight bound of :func:`dissipation`, computed here from the same numbers.
    (``a = 0, b = 1, dt = 1, V = 0, floor = -inf`` gives the rate ``min(0, H_LF)``.)
    ``floor`` < 0 bounds V from below: that solves the same game for ``max(l, floor)``,
    whose kernel ``{V >= 0}`` is the same (see :mod:`reachaudit.kernels.solver`).
    """
    n, N = Dm.shape
    m = um.shape[0]
    k = dm.shape[1]
    sg = 0 if g.shape[0] == 1 else 1  # row strides: 0 where one row serves every node
    sgd = 0 if gd.shape[0] == 1 else 1
    sd = 0 if dm.shape[0] == 1 else 1
    out = np.empty(N, dtype=Dm.dtype)
    for i in prange(N):
        ig, igd, idd = i * sg, i * sgd, i * sd
        value = 0.0
        for d in range(n):
            centre = h[i, d]
            spread = 0.0
            for j in range(m):
                centre += g[ig, d, j] * um[j]
                spread += abs(g[ig, d, j]) * uh[j]
            for q in range(k):
                centre += gd[igd, d, q] * dm[idd, q]
                spread += abs(gd[igd, d, q]) * dh[idd, q]
            alpha = abs(centre) + spread
            value += 0.5 * (Dm[d, i] + Dp[d, i]) * h[i, d] + 0.5 * alpha * (Dp[d, i] - Dm[d, i])
        for j in range(m):
            c = 0.0
            for d in range(n):
                c += 0.5 * (Dm[d, i] + Dp[d, i]) * g[ig, d, j]
            value += c * um[j] + abs(c) * uh[j]
        for q in range(k):
            e = 0.0
            for d in range(n):
                e += 0.5 * (Dm[d, i] + Dp[d, i]) * gd[igd, d, q]
            value += e * dm[idd, q] - abs(e) * dh[idd, q]
        out[i] = max(floor, a * V0[i] + b * (V[i] + dt * min(0.0, value)))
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
