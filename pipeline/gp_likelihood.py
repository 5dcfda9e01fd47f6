"""The log marginal likelihood of a squared-exponential ARD GP and its gradient.

The kernel is ``k(z, z') = sigma_f^2 exp(-|(z - z') / l|^2 / 2) + sigma_n^2 delta`` with
``theta = log(sigma_f^2, l_1..l_p, sigma_n^2)``, scikit-learn's ``ConstantKernel * RBF
+ WhiteKernel`` in its parameter order, so the value and gradient equal
``GaussianProcessRegressor.log_marginal_likelihood(theta, eval_gradient=True)``.
The gradient is ``tr((a a^T - K^-1) dK/dtheta) / 2`` (Rasmussen & Williams eq. 5.9).
scikit-learn forms the (n, n, p + 2) tensor dK/dtheta and contracts it; here the
LAPACK factorisation and inverse do the O(n^3) work and two fused Numba passes over the
lower triangle do the rest (building K; accumulating every gradient term at once), so an
evaluation costs about a Cholesky factorisation and an inverse.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange
from scipy.linalg import lapack

from ..core.compiling import compile_once

JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


@njit(inline="always", **JIT)
def _column(c: int, n: int) -> int:
    """The c-th column to visit: 0, n-1, 1, n-2, ..., so that each parallel chunk of
    the lower triangle holds about as many entries as any other."""
    return c // 2 if c % 2 == 0 else n - 1 - c // 2


@compile_once
@njit(parallel=True, **JIT)
def _covariance(a: np.ndarray, sf2: float, diag: float, R: np.ndarray, K: np.ndarray) -> None:
    """Lower triangles of R = sf2 exp(-|a_i - a_k|^2 / 2) and K = R + diag I (n, n,
    Fortran order, as LAPACK takes them: a column is contiguous)."""
    n, p = a.shape
    for c in prange(n):
        k = _column(c, n)
        for i in range(k, n):
            sq = 0.0
            for j in range(p):
                d = a[i, j] - a[k, j]
                sq += d * d
            r = sf2 * np.exp(-0.5 * sq)
            R[i, k] = r
            K[i, k] = r
        K[k, k] += diag


@compile_once
@njit(parallel=True, **JIT)
def _gradient_terms(
    a: np.ndarray, R: np.ndarray, Kinv: np.ndarray, alpha: np.ndarray
) -> np.ndarray:
    """Over the full symmetric matrices, with W = (alpha alpha^T - K^-1) o R: sum(W),
    sum_ik W_ik (a_ij - a_kj)^2 for each j, and tr(alpha alpha^T - K^-1); (p + 2,).

    Reads the lower triangles of R and of Kinv only (Fortran order).
    """
    n, p = a.shape
    cols = np.zeros((n, p + 2))
    for c in prange(n):
        k = _column(c, n)
        A = alpha[k] * alpha[k] - Kinv[k, k]
        cols[c, 0] += A * R[k, k]
        cols[c, p + 1] += A
        for i in range(k + 1, n):
            w = 2.0 * (alpha[i] * alpha[k] - Kinv[i, k]) * R[i, k]
            cols[c, 0] += w
            for j in range(p):
                d = a[i, j] - a[k, j]
                cols[c, 1 + j] += w * d * d
    # summed in a loop: ``cols.sum(axis=0)`` compiles numba's axis check and its
    # message formatting (about 3 s of a fresh compilation), to the same sums
    out = np.zeros(p + 2)
    for c in range(n):
        for j in range(p + 2):
            out[j] += cols[c, j]
    return out


class MarginalLikelihood:
    """log p(t | Z, theta) and its gradient for fixed Z (n, p) and t (n,), as a function
    of theta (p + 2,); the (n, n) work arrays are kept between calls (an optimiser
    calls it tens of times).

    ``jitter`` is added to K's diagonal and not differentiated (scikit-learn's
    ``alpha``). A call returns (-inf, 0) where K is not positive definite.
    """

    def __init__(self, Z: np.ndarray, t: np.ndarray, jitter: float = 1e-10) -> None:
        self.Z, self.t, self.jitter = np.asarray(Z, np.float64), np.asarray(t, np.float64), jitter
        n = len(self.t)
        self._R = np.empty((n, n), order="F")
        self._K = np.empty((n, n), order="F")

    def __call__(self, theta: np.ndarray) -> tuple[float, np.ndarray]:
        n, p = self.Z.shape
        sf2, ls, sn2 = np.exp(theta[0]), np.exp(theta[1 : 1 + p]), np.exp(theta[-1])
        a = np.ascontiguousarray(self.Z / ls)
        _covariance(a, sf2, sn2 + self.jitter, self._R, self._K)
        L, info = lapack.dpotrf(self._K, lower=1, overwrite_a=1, clean=0)
        if info != 0:
            return -np.inf, np.zeros_like(theta)
        alpha, _ = lapack.dpotrs(L, self.t, lower=1)
        lml = -0.5 * self.t @ alpha - np.log(np.diag(L)).sum() - 0.5 * n * np.log(2 * np.pi)
        Kinv, info = lapack.dpotri(L, lower=1, overwrite_c=1)
        if info != 0:
            return -np.inf, np.zeros_like(theta)
        terms = _gradient_terms(a, self._R, Kinv, alpha)
        grad = 0.5 * terms
        grad[-1] = 0.5 * sn2 * terms[-1]
        return float(lml), grad
