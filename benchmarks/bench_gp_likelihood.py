"""The GP's marginal likelihood and hyperparameter search against scikit-learn, same run.

Run: .venv/bin/python benchmarks/bench_gp_likelihood.py [--sizes 500 1000 1500]
     [--repeat 5]

Residuals of simulated quadrotor flights (bench_gp.py's), standardised as the GP does.
For each size n: one evaluation of the log marginal likelihood with its gradient,
reachaudit's ``MarginalLikelihood`` against scikit-learn's
``GaussianProcessRegressor.log_marginal_likelihood(theta, eval_gradient=True)`` at the
same theta (median of the repeats; the values must agree). At the largest size: a
hyperparameter search from scratch (default start + 1 restart) by each, and
reachaudit's warm search from a batch with 10% fewer samples.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from functools import partial
from pathlib import Path

import numpy as np
from bench_gp import residuals
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel
from timing import median_seconds

from reachaudit.pipeline.gp import DisturbanceGP
from reachaudit.pipeline.gp_likelihood import MarginalLikelihood


def _kernel(p: int) -> ConstantKernel:
    return ConstantKernel(1.0, (1e-3, 1e3)) * RBF(np.ones(p), (1e-2, 1e2)) + WhiteKernel(
        0.1, (1e-6, 1e1)
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[500, 1000, 1500])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        X, y = residuals(2 * max(args.sizes), Path(tmp))
    rng = np.random.default_rng(0)
    order = rng.permutation(len(y))
    Z = (X - X.mean(0)) / X.std(0)
    t = (y - y.mean()) / y.std()
    theta = np.log([0.5, 0.8, 1.2, 0.3])
    print(f"{'n':>6} {'scikit-learn [s]':>17} {'reachaudit [s]':>15} {'ratio':>6} {'|dL|':>8}")
    for n in args.sizes:
        idx = order[:n]
        peer = GaussianProcessRegressor(_kernel(2), alpha=1e-10, optimizer=None)
        peer.fit(Z[idx], t[idx])
        ours = MarginalLikelihood(Z[idx], t[idx])
        a = median_seconds(partial(peer.log_marginal_likelihood, theta, eval_gradient=True),
                         args.repeat)  # fmt: skip
        b = median_seconds(partial(ours, theta), args.repeat)
        diff = abs(peer.log_marginal_likelihood(theta) - ours(theta)[0])
        print(f"{n:6d} {a:17.4f} {b:15.4f} {a / b:6.2f} {diff:8.1e}")
    n = max(args.sizes)
    idx = order[:n]
    Zi = (X[idx] - X[idx].mean(0)) / X[idx].std(0)  # the GP's own standardisation
    ti = (y[idx] - y[idx].mean()) / y[idx].std()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        start = time.perf_counter()
        peer = GaussianProcessRegressor(_kernel(2), alpha=1e-10, n_restarts_optimizer=1,
                                        random_state=0).fit(Zi, ti)  # fmt: skip
        peer_s = time.perf_counter() - start
    gp = DisturbanceGP((False, False), restarts=1, max_hyper=n)
    start = time.perf_counter()
    cold = gp.fit_hyperparameters(X[idx], y[idx])
    cold_s = time.perf_counter() - start
    before = gp.fit_hyperparameters(X[order[: int(0.9 * n)]], y[order[: int(0.9 * n)]])
    start = time.perf_counter()
    warm = gp.fit_hyperparameters(X[idx], y[idx], start=before.hyper)
    warm_s = time.perf_counter() - start
    print(f"search from scratch at n {n}: scikit-learn {peer_s:.1f} s "
          f"(log-likelihood {peer.log_marginal_likelihood_value_:.3f}), reachaudit "
          f"{cold_s:.1f} s ({cold.evaluations} evaluations, {cold.log_marginal_likelihood:.3f}),"
          f" {peer_s / cold_s:.1f}x; warm from 90% of the samples: {warm_s:.2f} s "
          f"({warm.evaluations} evaluations, {warm.start}, "
          f"{warm.log_marginal_likelihood:.3f})")  # fmt: skip


if __name__ == "__main__":
    main()
