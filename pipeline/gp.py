"""Gaussian-process models of one disturbance channel (paper section IV-A, eq. 8).

Zero prior mean, a squared-exponential ARD kernel plus white noise, on standardised
inputs (a periodic state enters as its sine and cosine, so that -pi and pi are one
place). Hyperparameters maximise the marginal likelihood (scikit-learn, with restarts)
on a space-covering subsample of at most ``max_hyper`` points. The posterior is exact up
to ``max_exact`` samples; beyond, a sparse inducing-point posterior (DTC / VFE
predictive equations, Quinonero-Candela & Rasmussen 2005) on ``inducing`` k-means
centres of all the samples, so a fit costs O(N M^2) instead of O(N^3).

``predict`` returns the mean and the standard deviation of a new *measurement* of the
disturbance (latent plus noise, what the plant feels and the residual shows); the latent
part alone is ``predict(..., latent=True)``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import polars as pl
import scipy.linalg
from sklearn.cluster import KMeans, MiniBatchKMeans
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

from ..core.errors import InputError
from .batches import thin_by_bins

MIN_SAMPLES = 20


class GPError(InputError):
    """A batch the GP cannot learn from (too few samples, no variance, numerical failure)."""


@dataclass(frozen=True)
class Features:
    """How states become GP inputs: chosen dimensions, periodic ones as (sin, cos)."""

    dims: tuple[int, ...]
    periodic: tuple[bool, ...]

    def __call__(self, X: np.ndarray) -> np.ndarray:
        """Inputs (N, p) from states' chosen columns X (N, len(dims))."""
        cols = []
        for j, per in enumerate(self.periodic):
            if per:
                cols += [np.sin(X[:, j]), np.cos(X[:, j])]
            else:
                cols.append(X[:, j])
        return np.column_stack(cols)


class DisturbanceGP:
    """A GP regression of one channel's residuals on chosen state dimensions.

    Settings are constructor arguments; ``fit`` learns, ``predict`` answers; fitted
    state ends in ``_`` (scikit-learn's conventions).
    """

    def __init__(
        self,
        periodic: tuple[bool, ...],
        max_hyper: int = 1500,
        max_exact: int = 3000,
        inducing: int = 400,
        restarts: int = 2,
        noise_floor: float = 1e-6,
        seed: int = 0,
    ) -> None:
        self.features = Features(tuple(range(len(periodic))), tuple(periodic))
        self.max_hyper, self.max_exact, self.inducing = max_hyper, max_exact, inducing
        self.restarts, self.noise_floor, self.seed = restarts, noise_floor, seed

    # ---- fitting ----------------------------------------------------------------
    def _standardise(self, X: np.ndarray) -> np.ndarray:
        return (self.features(X) - self.x_mean_) / self.x_scale_

    def fit(self, X: np.ndarray, y: np.ndarray) -> DisturbanceGP:
        """Learn from states X (N, d) and residuals y (N,)."""
        X, y = np.asarray(X, dtype=np.float64), np.asarray(y, dtype=np.float64)
        keep = np.all(np.isfinite(X), axis=1) & np.isfinite(y)
        X, y = X[keep], y[keep]
        if len(y) < MIN_SAMPLES:
            raise GPError(f"only {len(y)} valid samples; a GP needs at least {MIN_SAMPLES}")
        if np.std(y) == 0:
            raise GPError("the residuals do not vary: nothing to learn")
        F = self.features(X)
        self.x_mean_, self.x_scale_ = (
            F.mean(axis=0),
            np.where(F.std(axis=0) > 0, F.std(axis=0), 1.0),
        )
        self.y_mean_, self.y_scale_ = float(y.mean()), float(y.std())
        Z = (F - self.x_mean_) / self.x_scale_
        t = (y - self.y_mean_) / self.y_scale_
        self._fit_hyperparameters(Z, t)
        self.n_samples_ = len(t)
        if len(t) <= self.max_exact:
            self._fit_exact(Z, t)
        else:
            self._fit_sparse(Z, t)
        return self

    def _fit_hyperparameters(self, Z: np.ndarray, t: np.ndarray) -> None:
        p = Z.shape[1]
        kernel = ConstantKernel(1.0, (1e-3, 1e3)) * RBF(np.ones(p), (1e-2, 1e2)) + WhiteKernel(
            0.1, (max(self.noise_floor, 1e-10), 1e1)
        )
        table = pl.DataFrame(Z, schema=[f"z{i}" for i in range(p)]).with_row_index("i")
        sub = thin_by_bins(
            table, [f"z{i}" for i in range(min(p, 3))], self.max_hyper, seed=self.seed
        )
        idx = sub["i"].to_numpy()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            model = self._robust(
                lambda alpha: GaussianProcessRegressor(
                    kernel, alpha=alpha, n_restarts_optimizer=self.restarts,
                    random_state=self.seed,
                ).fit(Z[idx], t[idx])
            )  # fmt: skip
        k = model.kernel_
        self.signal_var_ = float(k.k1.k1.constant_value)
        self.length_scales_ = np.atleast_1d(k.k1.k2.length_scale).astype(np.float64)
        self.noise_var_ = max(float(k.k2.noise_level), self.noise_floor)
        self.hyper_samples_ = len(idx)
        self.log_marginal_likelihood_ = float(model.log_marginal_likelihood_value_)

    @staticmethod
    def _robust(fit):
        """Fit, adding jitter to the diagonal when the Cholesky factorisation fails."""
        alpha = 1e-10
        for _ in range(5):
            try:
                return fit(alpha)
            except (np.linalg.LinAlgError, ValueError) as exc:
                last, alpha = exc, alpha * 100
        raise GPError(f"the GP could not be factorised even with jitter {alpha:g}: {last}")

    def _k(self, A: np.ndarray, B: np.ndarray) -> np.ndarray:
        a, b = A / self.length_scales_, B / self.length_scales_
        sq = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2 * a @ b.T
        return self.signal_var_ * np.exp(-0.5 * np.maximum(sq, 0.0))

    def _fit_exact(self, Z: np.ndarray, t: np.ndarray) -> None:
        self.method_ = "exact"
        self.basis_ = Z
        K = self._k(Z, Z)
        K[np.diag_indices_from(K)] += self.noise_var_
        L = self._cholesky(K)
        self.alpha_ = scipy.linalg.cho_solve((L, True), t)
        self.chol_ = L

    def _fit_sparse(self, Z: np.ndarray, t: np.ndarray) -> None:
        self.method_ = "sparse-dtc"
        M = min(self.inducing, len(t))
        # exact k-means where it is cheap, mini-batch k-means for large N
        if len(t) * M <= 5_000_000:
            km = KMeans(M, random_state=self.seed, n_init=1).fit(Z)
        else:
            km = MiniBatchKMeans(M, random_state=self.seed, n_init=3, batch_size=4096).fit(Z)
        U = km.cluster_centers_
        self.basis_ = U
        Kuu = self._k(U, U)
        Kuf = self._k(U, Z)
        # Sigma = Kuu + Kuf Kfu / s2; mean weights Sigma^-1 Kuf y / s2
        Sigma = Kuu + Kuf @ Kuf.T / self.noise_var_
        Ls = self._cholesky(Sigma)
        self.alpha_ = scipy.linalg.cho_solve((Ls, True), Kuf @ t) / self.noise_var_
        self.chol_ = Ls
        self.chol_uu_ = self._cholesky(Kuu)

    def _cholesky(self, K: np.ndarray) -> np.ndarray:
        jitter = 1e-10 * float(np.mean(np.diag(K)))
        for _ in range(6):
            try:
                return np.linalg.cholesky(K + jitter * np.eye(len(K)))
            except np.linalg.LinAlgError:
                jitter *= 100
        raise GPError("the kernel matrix is not positive definite even with jitter")

    # ---- prediction -------------------------------------------------------------
    def predict(
        self, X: np.ndarray, latent: bool = False, chunk: int = 20_000
    ) -> tuple[np.ndarray, np.ndarray]:
        """Mean and standard deviation (N,) at states X (N, d), in residual units."""
        X = np.asarray(X, dtype=np.float64)
        if not np.isfinite(X).all():
            raise GPError("GP prediction asked at states with NaN or inf")
        mean = np.empty(len(X))
        std = np.empty(len(X))
        for s in range(0, len(X), chunk):
            Z = self._standardise(X[s : s + chunk])
            Ks = self._k(Z, self.basis_)
            mu = Ks @ self.alpha_
            if self.method_ == "exact":
                v = scipy.linalg.solve_triangular(self.chol_, Ks.T, lower=True, check_finite=False)
                var = self.signal_var_ - (v * v).sum(0)
            else:
                vu = scipy.linalg.solve_triangular(
                    self.chol_uu_, Ks.T, lower=True, check_finite=False
                )
                vs = scipy.linalg.solve_triangular(self.chol_, Ks.T, lower=True, check_finite=False)
                var = self.signal_var_ - (vu * vu).sum(0) + (vs * vs).sum(0)
            var = np.maximum(var, 0.0) + (0.0 if latent else self.noise_var_)
            mean[s : s + chunk] = self.y_mean_ + self.y_scale_ * mu
            std[s : s + chunk] = self.y_scale_ * np.sqrt(var)
        return mean, std

    _STATE = (
        "x_mean_", "x_scale_", "length_scales_", "basis_", "alpha_", "chol_",
    )  # fmt: skip

    def to_arrays(self, prefix: str) -> dict[str, np.ndarray]:
        """The fitted model as named arrays (for ``np.savez``; no pickles)."""
        out = {f"{prefix}{k.rstrip('_')}": np.asarray(getattr(self, k)) for k in self._STATE}
        if self.method_ != "exact":
            out[f"{prefix}chol_uu"] = self.chol_uu_
        scalars = [self.y_mean_, self.y_scale_, self.signal_var_, self.noise_var_]
        out[f"{prefix}scalars"] = np.asarray(scalars)
        out[f"{prefix}periodic"] = np.asarray(self.features.periodic)
        out[f"{prefix}method"] = np.asarray(self.method_)
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], prefix: str) -> DisturbanceGP:
        """A fitted model back from :meth:`to_arrays`."""
        gp = cls(tuple(bool(v) for v in arrays[f"{prefix}periodic"]))
        for k in cls._STATE:
            setattr(gp, k, np.asarray(arrays[f"{prefix}{k.rstrip('_')}"]))
        gp.method_ = str(arrays[f"{prefix}method"])
        if gp.method_ != "exact":
            gp.chol_uu_ = np.asarray(arrays[f"{prefix}chol_uu"])
        gp.y_mean_, gp.y_scale_, gp.signal_var_, gp.noise_var_ = (
            float(v) for v in arrays[f"{prefix}scalars"]
        )
        return gp

    def hyperparameters(self) -> dict[str, float | list[float]]:
        """``sigma_f^2``, ``sigma_n^2`` (residual units squared), ARD lengthscales."""
        return {
            "sigma_f2": self.signal_var_ * self.y_scale_**2,
            "sigma_n2": self.noise_var_ * self.y_scale_**2,
            "lengthscales_standardised": self.length_scales_.tolist(),
        }
