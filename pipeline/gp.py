"""Gaussian-process models of one disturbance channel (paper section IV-A, eq. 8).

Zero prior mean, a squared-exponential ARD kernel plus white noise, on standardised
inputs (a periodic state enters as its sine and cosine, so that -pi and pi are one
place). Hyperparameters maximise the marginal likelihood on a space-covering subsample
of at most ``max_hyper`` points: from scratch with restarts, or warm from another
batch's hyperparameters (:class:`Hyperparameters`) with a likelihood-ratio test that
decides whether to search from scratch after all. The posterior is exact up
to ``max_exact`` samples; beyond, a sparse inducing-point posterior (DTC / VFE
predictive equations, Quinonero-Candela & Rasmussen 2005) on ``inducing`` k-means
centres of all the samples, so a fit costs O(N M^2) instead of O(N^3).

``predict`` returns the mean and the standard deviation of a new *measurement* of the
disturbance (latent plus noise, what the plant feels and the residual shows); the latent
part alone is ``predict(..., latent=True)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import polars as pl
import scipy.linalg
import scipy.optimize
import scipy.stats
from sklearn.cluster import KMeans, MiniBatchKMeans

from ..core.errors import InputError
from .batches import thin_by_bins
from .gp_likelihood import MarginalLikelihood

MIN_SAMPLES = 20
#: Significance of the likelihood-ratio test that sends a warm start back to a search
#: from scratch.
REFIT_LEVEL = 0.01
#: A warm climb stops once an iteration gains less than this many nats of likelihood: a
#: hyperparameter's standard error moves it by half a nat, and in the flat landscapes of
#: noisy residuals scipy's default stop (relative 2e-9) costs twice the evaluations.
WARM_GAIN = 0.01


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


@dataclass(frozen=True)
class Hyperparameters:
    """A GP's hyperparameters in its data's units: ``signal_var`` and ``noise_var``
    (sigma_f^2, sigma_n^2 [residual units^2]) and one lengthscale per input column
    (feature units; a periodic state's sine and cosine are two columns)."""

    signal_var: float
    noise_var: float
    length_scales: tuple[float, ...]

    def as_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return {"sigma_f2": self.signal_var, "sigma_n2": self.noise_var,
                "lengthscales": list(self.length_scales)}  # fmt: skip

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> Hyperparameters:
        """Back from :meth:`as_dict` (or a ``learn.json`` channel's ``hyperparameters``)."""
        return cls(float(doc["sigma_f2"]), float(doc["sigma_n2"]),
                   tuple(float(v) for v in doc["lengthscales"]))  # fmt: skip


@dataclass(frozen=True)
class HyperparameterFit:
    """Hyperparameters maximising the marginal likelihood of one batch, and how found.

    ``start``: ``cold`` (from the default and ``restarts`` random points), ``warm``
    (from another batch's), ``warm, refit`` (warm, then from scratch as well, see
    :meth:`DisturbanceGP.fit_hyperparameters`). ``ratio``: the likelihood-ratio
    statistic ``2 (L(warm optimum) - L(start))``, ``critical`` its chi-square critical
    value. ``evaluations`` of the likelihood.
    """

    hyper: Hyperparameters
    log_marginal_likelihood: float
    samples: int
    start: str
    evaluations: int
    ratio: float | None = None
    critical: float | None = None

    def report(self) -> dict[str, Any]:
        """JSON-able summary for ``learn.json``."""
        out: dict[str, Any] = {"start": self.start, "evaluations": self.evaluations,
                               "log_marginal_likelihood": self.log_marginal_likelihood}  # fmt: skip
        if self.ratio is not None:
            out |= {"likelihood_ratio": self.ratio, "critical": self.critical}
        return out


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

    def _prepare(self, X: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The valid samples' standardised inputs Z (N, p) and targets t (N,); sets the
        standardisation."""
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
        return (F - self.x_mean_) / self.x_scale_, (y - self.y_mean_) / self.y_scale_

    def fit(
        self, X: np.ndarray, y: np.ndarray, start: Hyperparameters | None = None
    ) -> DisturbanceGP:
        """Learn from states X (N, d) and residuals y (N,): the hyperparameters (from
        scratch, or warm from ``start``: see :meth:`fit_hyperparameters`), then the
        posterior. The search's record is ``hyper_fit_``."""
        Z, t = self._prepare(X, y)
        return self._posterior(Z, t, self._search(Z, t, start))

    def fit_posterior(self, X: np.ndarray, y: np.ndarray, fit: HyperparameterFit) -> DisturbanceGP:
        """The posterior on X (N, d), y (N,) under hyperparameters found before (``fit``,
        from :meth:`fit_hyperparameters` on the same data and settings)."""
        return self._posterior(*self._prepare(X, y), fit)

    def fit_hyperparameters(
        self, X: np.ndarray, y: np.ndarray, start: Hyperparameters | None = None
    ) -> HyperparameterFit:
        """The hyperparameters only (no posterior), from scratch or warm from ``start``.

        A warm start climbs to the nearest optimum. The search from scratch runs as well,
        the better optimum winning, when the likelihood says the warm one may be wrong:
        one of that search's starting points is already more likely than the warm
        optimum (so it is not the highest mode: a start stuck in a flat "all noise" mode
        climbs nowhere), or the likelihood-ratio statistic of the warm optimum against
        the start exceeds the chi-square critical value at ``REFIT_LEVEL`` (p + 2 degrees
        of freedom: the data reject the start's hyperparameters, so the landscape has
        changed).
        """
        return self._search(*self._prepare(X, y), start)

    def _posterior(self, Z: np.ndarray, t: np.ndarray, fit: HyperparameterFit) -> DisturbanceGP:
        self._set(fit)
        self.n_samples_ = len(t)
        if len(t) <= self.max_exact:
            self._fit_exact(Z, t)
        else:
            self._fit_sparse(Z, t)
        return self

    def _set(self, fit: HyperparameterFit) -> None:
        h = fit.hyper
        self.hyper_fit_ = fit
        self.signal_var_ = h.signal_var / self.y_scale_**2
        self.noise_var_ = max(h.noise_var / self.y_scale_**2, self.noise_floor)
        self.length_scales_ = np.asarray(h.length_scales, dtype=np.float64) / self.x_scale_
        self.hyper_samples_ = fit.samples
        self.log_marginal_likelihood_ = fit.log_marginal_likelihood

    def _bounds(self, p: int) -> np.ndarray:
        """Log-bounds (p + 2, 2) of (sigma_f^2, lengthscales, sigma_n^2), standardised."""
        noise = [max(self.noise_floor, 1e-10), 1e1]
        return np.log(np.array([[1e-3, 1e3], *([[1e-2, 1e2]] * p), noise]))

    def _search(
        self, Z: np.ndarray, t: np.ndarray, start: Hyperparameters | None
    ) -> HyperparameterFit:
        """Maximise the likelihood on a space-covering subsample (L-BFGS-B in log space)."""
        p = Z.shape[1]
        table = pl.DataFrame(Z, schema=[f"z{i}" for i in range(p)]).with_row_index("i")
        sub = thin_by_bins(
            table, [f"z{i}" for i in range(min(p, 3))], self.max_hyper, seed=self.seed
        )
        idx = sub["i"].to_numpy()
        Zh, th = Z[idx], t[idx]
        bounds = self._bounds(p)
        evaluations = 0

        def climb(
            lml: MarginalLikelihood, theta0: np.ndarray, ftol: float | None = None
        ) -> tuple[np.ndarray, float]:
            """L-BFGS-B from theta0: scipy's default stop (scikit-learn's), or its
            relative ``ftol``."""
            nonlocal evaluations

            def objective(theta: np.ndarray) -> tuple[float, np.ndarray]:
                value, grad = lml(theta)
                return -value, -grad

            options = {} if ftol is None else {"ftol": ftol}
            res = scipy.optimize.minimize(objective, theta0, jac=True, method="L-BFGS-B",
                                          bounds=bounds, options=options)  # fmt: skip
            evaluations += int(res.nfev)
            return res.x, -float(res.fun)

        rng = np.random.RandomState(self.seed)
        starts = [np.log(np.r_[1.0, np.ones(p), 0.1])]
        starts += [rng.uniform(bounds[:, 0], bounds[:, 1]) for _ in range(self.restarts)]
        jitter = 1e-10
        for _ in range(5):
            lml = MarginalLikelihood(Zh, th, jitter)
            how, ratio, critical = "cold", None, None
            if start is None:
                optima = [climb(lml, theta0) for theta0 in starts]
            else:
                theta_s = np.clip(self._theta(start), bounds[:, 0], bounds[:, 1])
                at_start = lml(theta_s)[0]
                # stop once an iteration gains less than WARM_GAIN nats
                optima = [climb(lml, theta_s, WARM_GAIN / max(1.0, abs(at_start)))]
                how, critical = "warm", float(scipy.stats.chi2.ppf(1 - REFIT_LEVEL, p + 2))
                ratio = float(2 * (optima[0][1] - at_start))
                evaluations += len(starts) + 1
                # a start of the search from scratch already above the warm optimum
                # shows it is not the highest mode
                better = max(lml(theta0)[0] for theta0 in starts) > optima[0][1]
                if better or not np.isfinite(ratio) or ratio > critical:
                    how = "warm, refit"
                    optima += [climb(lml, theta0) for theta0 in starts]
            theta, best = max(optima, key=lambda o: o[1])
            if np.isfinite(best):
                break
            jitter *= 100
        else:
            raise GPError(f"the GP could not be factorised even with jitter {jitter:g}")
        return HyperparameterFit(self._hyper(theta), best, len(idx), how, evaluations,
                                 ratio, critical)  # fmt: skip

    def _theta(self, h: Hyperparameters) -> np.ndarray:
        """Standardised log-hyperparameters of physical ``h``."""
        ls = np.asarray(h.length_scales, dtype=np.float64)
        if ls.shape != self.x_scale_.shape:
            raise GPError(f"{len(ls)} lengthscales given for {len(self.x_scale_)} inputs")
        return np.log(np.r_[h.signal_var / self.y_scale_**2, ls / self.x_scale_,
                            h.noise_var / self.y_scale_**2])  # fmt: skip

    def _hyper(self, theta: np.ndarray) -> Hyperparameters:
        """Physical hyperparameters of standardised log-hyperparameters ``theta``."""
        v = np.exp(theta)
        return Hyperparameters(float(v[0] * self.y_scale_**2), float(v[-1] * self.y_scale_**2),
                               tuple(float(x) for x in v[1:-1] * self.x_scale_))  # fmt: skip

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

    def measurement_std(self, latent_std: np.ndarray) -> np.ndarray:
        """The standard deviation of a new measurement from the latent one (N,)
        (``predict``'s two answers; both in residual units)."""
        return np.sqrt(np.asarray(latent_std) ** 2 + self.noise_var_ * self.y_scale_**2)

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
        """``sigma_f^2``, ``sigma_n^2`` (residual units squared), ARD lengthscales in
        feature units and standardised."""
        return {
            "sigma_f2": self.signal_var_ * self.y_scale_**2,
            "sigma_n2": self.noise_var_ * self.y_scale_**2,
            "lengthscales": (self.length_scales_ * self.x_scale_).tolist(),
            "lengthscales_standardised": self.length_scales_.tolist(),
        }
