"""GP fit and grid prediction at N = 20,000 against scikit-learn's exact GP, same run.

Run: .venv/bin/python benchmarks/bench_gp.py [--exact-sizes 1000 2000] [--n 20000]

Residual samples come from simulated quadrotor flights (ground effect + linear drag,
the bundled sample's effects), ingested as usual but without thinning, so that N is
the raw sample count. reachaudit's ``DisturbanceGP`` (hyperparameters on 1500
space-covering samples, then the sparse DTC posterior on 400 k-means centres) is timed
end to end: fit, then mean and sigma at all 61^3 grid nodes (the GP's inputs are z and
vz). The peer is scikit-learn's ``GaussianProcessRegressor`` with the same kernel form
(constant * ARD RBF + white), fitted with its optimiser on N samples and predicting at
the same nodes. Agreement: the sparse posterior against scikit-learn's exact posterior
with the same hyperparameters, on held-out states.
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import polars as pl
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

from reachaudit.pipeline.gp import DisturbanceGP
from reachaudit.pipeline.ingest import ingest_logs
from reachaudit.pipeline.profiles import load_profile
from reachaudit.replay.campaign import simulate_campaign
from reachaudit.systems import load_system


def residuals(n: int, tmp: Path) -> tuple[np.ndarray, np.ndarray]:
    """At least n valid (z, vz) -> d_accel samples from simulated flights."""
    q = load_system("quadrotor")
    flights = int(np.ceil(n / 4000)) + 1
    recs = simulate_campaign(
        q, tmp / "logs", flights, 60.0, {"ground_effect": 0.4, "linear_drag": 0.3}, seed=11
    )
    result = ingest_logs([r.path for r in recs], q, load_profile("quadrotor"), tmp / "ing")
    table = pl.concat([f.residuals.filter(pl.col("valid")) for f in result.flights])
    return table.select(["z", "vz"]).to_numpy(), table["d_accel"].to_numpy()


def grid_nodes(n: int = 61) -> np.ndarray:
    """The (z, vz) of every node of the n^3 quadrotor grid (w does not enter the GP)."""
    q = load_system("quadrotor")
    axes = [np.linspace(lo, hi, n) for lo, hi in zip(q.grid_min, q.grid_max, strict=True)]
    Z, VZ, _ = np.meshgrid(*axes, indexing="ij")
    return np.c_[Z.ravel(), VZ.ravel()]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=20_000)
    parser.add_argument("--exact-sizes", type=int, nargs="+", default=[1000, 2000])
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        X, y = residuals(max(args.n, max(args.exact_sizes)) + 2000, Path(tmp))
    rng = np.random.default_rng(0)
    order = rng.permutation(len(y))
    held = order[:2000]
    nodes = grid_nodes()
    print(f"{len(y)} residual samples; predicting at {len(nodes)} grid nodes")
    train = order[2000 : 2000 + args.n]
    t = time.perf_counter()
    gp = DisturbanceGP((False, False), max_exact=3000).fit(X[train], y[train])
    fit_s = time.perf_counter() - t
    t = time.perf_counter()
    gp.predict(nodes)
    pred_s = time.perf_counter() - t
    print(f"reachaudit {gp.method_:10} N {len(train):6d}: fit {fit_s:6.1f} s, "
          f"predict {pred_s:5.1f} s, total {fit_s + pred_s:6.1f} s")  # fmt: skip
    for n in args.exact_sizes:
        idx = order[2000 : 2000 + n]
        kernel = ConstantKernel(1.0, (1e-3, 1e3)) * RBF(np.ones(2), (1e-2, 1e2)) + WhiteKernel(0.1)
        Zs = (X[idx] - X[idx].mean(0)) / X[idx].std(0)
        t = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            model = GaussianProcessRegressor(
                kernel, normalize_y=True, n_restarts_optimizer=2, random_state=0
            )
            model.fit(Zs, y[idx])
        fit_s = time.perf_counter() - t
        t = time.perf_counter()
        model.predict((nodes - X[idx].mean(0)) / X[idx].std(0), return_std=True)
        pred_s = time.perf_counter() - t
        print(f"scikit-learn exact     N {n:6d}: fit {fit_s:6.1f} s, predict {pred_s:5.1f} s, "
              f"total {fit_s + pred_s:6.1f} s")  # fmt: skip
    # the approximation against the exact posterior, same data and hyperparameters
    n = max(args.exact_sizes)
    idx = order[2000 : 2000 + n]
    exact = DisturbanceGP((False, False), max_exact=10**9).fit(X[idx], y[idx])
    sparse = DisturbanceGP((False, False), max_exact=10).fit(X[idx], y[idx])
    (m1, s1), (m2, s2) = exact.predict(X[held]), sparse.predict(X[held])
    dm, ds = m1 - m2, s1 - s2
    print(
        f"sparse (400 inducing) vs exact at N {n} on {len(held)} held-out states: "
        f"mean diff RMS {np.sqrt(np.mean(dm**2)):.4f}, max {np.abs(dm).max():.4f}; "
        f"sigma diff RMS {np.sqrt(np.mean(ds**2)):.4f}, max {np.abs(ds).max():.4f}; "
        f"residual RMS {np.std(y):.3f}"
    )


if __name__ == "__main__":
    main()
