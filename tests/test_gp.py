"""The GP disturbance model against independent computations."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

from reachaudit.pipeline import gp as gp_module
from reachaudit.pipeline.gp import DisturbanceGP, GPError, Hyperparameters
from reachaudit.pipeline.gp_likelihood import MarginalLikelihood
from reachaudit.pipeline.learn import fresh_searches

RNG = np.random.default_rng(3)


@pytest.fixture(autouse=True)
def _same_draws() -> None:
    """Every test draws from a generator of its own, seeded alike: the draws (and so the
    data each test checks) do not depend on the order in which the tests run."""
    global RNG
    RNG = np.random.default_rng(3)


def _data(n: int, noise: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    X = RNG.uniform([0.2, -3.0], [3.0, 3.0], (n, 2))
    f = 0.5 * np.exp(-X[:, 0]) * 4 - 0.2 * X[:, 1]
    return X, f + RNG.normal(0, noise, n), f


def test_exact_posterior_equals_scikit_learn_with_the_same_hyperparameters() -> None:
    X, y, _ = _data(300)
    gp = DisturbanceGP((False, False), restarts=0).fit(X, y)
    Z = (X - gp.x_mean_) / gp.x_scale_
    t = (y - gp.y_mean_) / gp.y_scale_
    kernel = ConstantKernel(gp.signal_var_) * RBF(gp.length_scales_) + WhiteKernel(gp.noise_var_)
    ref = GaussianProcessRegressor(kernel, optimizer=None, alpha=1e-10).fit(Z, t)
    Xq = RNG.uniform([0.2, -3.0], [3.0, 3.0], (50, 2))
    mu_ref, sd_ref = ref.predict((Xq - gp.x_mean_) / gp.x_scale_, return_std=True)
    mu, sd = gp.predict(Xq)
    np.testing.assert_allclose(mu, gp.y_mean_ + gp.y_scale_ * mu_ref, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(sd, gp.y_scale_ * sd_ref, rtol=1e-5, atol=1e-8)


def test_sparse_posterior_with_every_point_inducing_is_the_exact_one() -> None:
    X, y, _ = _data(250)
    exact = DisturbanceGP((False, False), restarts=0, seed=1).fit(X, y)
    sparse = DisturbanceGP((False, False), restarts=0, seed=1, max_exact=10, inducing=250)
    sparse.fit(X, y)
    assert sparse.method_ == "sparse-dtc" and exact.method_ == "exact"
    Xq = RNG.uniform([0.2, -3.0], [3.0, 3.0], (40, 2))
    (m1, s1), (m2, s2) = exact.predict(Xq, latent=True), sparse.predict(Xq, latent=True)
    # k-means with k = N puts a centre on every point, and DTC then equals the exact GP
    # in exact arithmetic; K_uu and Sigma are then nearly singular, and the jitter their
    # Cholesky factors need leaves differences of about 0.1% (measured 1.2e-3 at most)
    np.testing.assert_allclose(m2, m1, rtol=3e-3, atol=3e-3)
    np.testing.assert_allclose(s2, s1, rtol=3e-3, atol=3e-3)


def test_recovers_a_smooth_function_and_covers_fresh_samples() -> None:
    X, y, _ = _data(800, noise=0.1)
    gp = DisturbanceGP((False, False)).fit(X, y)
    Xq, yq, fq = _data(2000, noise=0.1)
    mu, sd = gp.predict(Xq)
    assert np.sqrt(np.mean((mu - fq) ** 2)) < 0.03  # against a noise of 0.1
    coverage = np.mean(np.abs(yq - mu) <= 2 * sd)
    assert 0.92 < coverage < 0.98
    assert gp.hyperparameters()["sigma_n2"] == pytest.approx(0.01, rel=0.3)


def test_periodic_inputs_join_at_plus_minus_pi() -> None:
    th = RNG.uniform(-np.pi, np.pi, 400)
    y = np.cos(th) + RNG.normal(0, 0.05, 400)
    gp = DisturbanceGP((True,)).fit(th[:, None], y)
    a, _ = gp.predict(np.array([[np.pi - 1e-3]]))
    b, _ = gp.predict(np.array([[-np.pi + 1e-3]]))
    assert a[0] == pytest.approx(b[0], abs=1e-3) and a[0] == pytest.approx(-1.0, abs=0.05)


def test_bad_batches_are_clear_errors() -> None:
    X, y, _ = _data(10)
    with pytest.raises(GPError, match="only 10 valid samples"):
        DisturbanceGP((False, False)).fit(X, y)
    X, _, _ = _data(100)
    with pytest.raises(GPError, match="do not vary"):
        DisturbanceGP((False, False)).fit(X, np.full(100, 0.3))
    y = RNG.normal(size=100)
    y[:85] = np.nan  # NaN residuals are dropped before counting
    with pytest.raises(GPError, match="only 15 valid"):
        DisturbanceGP((False, False)).fit(X, y)


def _kernel() -> ConstantKernel:
    return ConstantKernel(1.0, (1e-3, 1e3)) * RBF(np.ones(3), (1e-2, 1e2)) + WhiteKernel(
        0.1, (1e-6, 1e1)
    )


def test_the_likelihood_and_its_gradient_are_scikit_learn_s() -> None:
    Z = RNG.normal(size=(250, 3))
    t = np.sin(2 * Z[:, 0]) * Z[:, 2] + RNG.normal(0, 0.2, 250)
    ref = GaussianProcessRegressor(_kernel(), alpha=1e-10, optimizer=None).fit(Z, t)
    lml = MarginalLikelihood(Z, t)
    for theta in RNG.normal(0.0, 1.5, (5, 5)):
        value, grad = lml(theta)
        want, want_grad = ref.log_marginal_likelihood(theta, eval_gradient=True)
        assert value == pytest.approx(want, rel=1e-10, abs=1e-8)
        np.testing.assert_allclose(grad, want_grad, rtol=1e-8, atol=1e-8)


def test_a_search_from_scratch_finds_scikit_learn_s_optimum() -> None:
    X, y, _ = _data(300)
    gp = DisturbanceGP((False, False), restarts=1, seed=4).fit(X, y)
    Z = (X - gp.x_mean_) / gp.x_scale_
    t = (y - gp.y_mean_) / gp.y_scale_
    kernel = ConstantKernel(1.0, (1e-3, 1e3)) * RBF(np.ones(2), (1e-2, 1e2)) + WhiteKernel(
        0.1, (1e-6, 1e1)
    )
    ref = GaussianProcessRegressor(kernel, alpha=1e-10, n_restarts_optimizer=1, random_state=4)
    ref.fit(Z, t)
    assert gp.hyper_fit_.start == "cold" and gp.hyper_fit_.samples == 300
    assert gp.log_marginal_likelihood_ == pytest.approx(ref.log_marginal_likelihood_value_,
                                                        rel=1e-9)  # fmt: skip
    theta = np.log(np.r_[gp.signal_var_, gp.length_scales_, gp.noise_var_])
    np.testing.assert_allclose(theta, ref.kernel_.theta, atol=1e-4)


def test_a_warm_start_at_the_optimum_stays_there_in_a_few_evaluations() -> None:
    rng = np.random.default_rng(0)
    X = rng.uniform([0.2, -3.0], [3.0, 3.0], (400, 2))
    y = 2 * np.exp(-X[:, 0]) - 0.2 * X[:, 1] + rng.normal(0, 0.1, 400)
    cold = DisturbanceGP((False, False), restarts=1).fit(X, y)
    warm = DisturbanceGP((False, False), restarts=1).fit(X, y, start=cold.hyper_fit_.hyper)
    assert warm.hyper_fit_.start == "warm"
    # measured: 10 evaluations (3 of them the search's starts, probed) with multi-threaded
    # BLAS, 16 with one thread (the optimiser's path moves with the last bits), against 48
    assert warm.hyper_fit_.evaluations < cold.hyper_fit_.evaluations / 2
    assert warm.log_marginal_likelihood_ == pytest.approx(cold.log_marginal_likelihood_,
                                                          abs=1e-6)  # fmt: skip
    np.testing.assert_allclose(warm.predict(X[:50])[0], cold.predict(X[:50])[0], atol=1e-5)


def test_a_warm_start_the_data_reject_is_searched_again_from_scratch(monkeypatch) -> None:
    rng = np.random.default_rng(5)
    X = rng.uniform([0.2, -3.0], [3.0, 3.0], (400, 2))
    y = 0.5 * np.sin(6 * X[:, 0]) + rng.normal(0, 0.3, 400)
    s = X.std(axis=0)
    # lengthscales 90 and 0.3 times the spread: the climb from here ends in a worse mode
    bad = Hyperparameters(0.074 * y.var(), 0.35 * y.var(), (93 * s[0], 0.29 * s[1]))
    cold = DisturbanceGP((False, False), restarts=1).fit_hyperparameters(X, y)
    warm = DisturbanceGP((False, False), restarts=1).fit_hyperparameters(X, y, start=bad)
    assert warm.start == "warm, refit" and warm.ratio > warm.critical
    assert warm.log_marginal_likelihood == pytest.approx(cold.log_marginal_likelihood, abs=1e-6)
    monkeypatch.setattr(gp_module, "REFIT_LEVEL", 1e-300)  # the test switched off
    stuck = DisturbanceGP((False, False), restarts=1).fit_hyperparameters(X, y, start=bad)
    assert stuck.start == "warm"
    assert stuck.log_marginal_likelihood < cold.log_marginal_likelihood - 100


def test_a_warm_chain_searches_from_scratch_each_time_the_data_double() -> None:
    flights = [f"f{i}" for i in range(1, 41)]
    cumulative = [{"flights": flights[:k]} for k in range(1, 41)]
    fresh = [k + 1 for k, f in enumerate(fresh_searches(cumulative)) if f]
    assert fresh == [1, 2, 4, 8, 16, 32]
    sliding = [{"flights": flights[max(0, k - 4) : k]} for k in range(1, 13)]
    fresh = [k + 1 for k, f in enumerate(fresh_searches(sliding)) if f]
    assert fresh == [1, 2, 4, 6, 8, 10, 12]
