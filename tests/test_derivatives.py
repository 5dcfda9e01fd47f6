"""Gaussian derivative filters against analytic signals, with and without noise."""

from __future__ import annotations

import numpy as np
import pytest

from reachaudit.pipeline.derivatives import choose_sigma, filt, kernel, noise_gain, noise_std

DT = 0.01
T = np.arange(0.0, 60.0, DT)
RNG = np.random.default_rng(7)


def _signal(f: float = 0.3, a: float = 0.8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    w = 2 * np.pi * f
    return 1.5 + a * np.sin(w * T), a * w * np.cos(w * T), -a * w * w * np.sin(w * T)


@pytest.mark.parametrize("sigma", [1.0, 2.5, 6.0])
def test_kernel_moments_are_exact(sigma: float) -> None:
    m = np.arange(len(kernel(sigma, 0))) - len(kernel(sigma, 0)) // 2
    k0, k1, k2 = (kernel(sigma, d) for d in (0, 1, 2))
    assert k0.sum() == pytest.approx(1.0)
    assert k1.sum() == pytest.approx(0.0, abs=1e-15) and k1 @ m == pytest.approx(1.0)
    assert k2.sum() == pytest.approx(0.0, abs=1e-13) and k2 @ m == pytest.approx(0.0, abs=1e-12)
    assert k2 @ (m * m) / 2 == pytest.approx(1.0)


def test_polynomials_are_differentiated_exactly() -> None:
    x = 0.3 + 2.0 * T - 0.7 * T**2
    for d, want in ((1, 2.0 - 1.4 * T), (2, np.full_like(T, -1.4))):
        got = filt(x, 3.0, DT, d)[20:-20]
        np.testing.assert_allclose(got, want[20:-20], atol=1e-8)


def test_differentiating_commutes_with_smoothing() -> None:
    """D(x) = L(x'): the property the residual relies on (away from the ends, which the
    ingestion flags as segment edges)."""
    x, x1, x2 = _signal()
    inner = slice(50, -50)
    for sigma in (1.0, 4.0):
        d1, l1 = filt(x, sigma, DT, 1)[inner], filt(x1, sigma, DT, 0)[inner]
        d2, l2 = filt(x, sigma, DT, 2)[inner], filt(x2, sigma, DT, 0)[inner]
        np.testing.assert_allclose(d1, l1, atol=2e-5)
        np.testing.assert_allclose(d2, l2, atol=2e-4)


def test_noise_level_is_estimated_robustly() -> None:
    x, _, _ = _signal()
    for s in (0.001, 0.01):
        assert noise_std(x + RNG.normal(0, s, len(T))) == pytest.approx(s, rel=0.08)
    assert noise_std(x) < 1e-5


def test_noise_gain_matches_monte_carlo() -> None:
    noise = RNG.normal(0, 1.0, 200_000)
    for d in (0, 1, 2):
        out = filt(noise, 3.0, DT, d)[50:-50]
        assert np.std(out) == pytest.approx(noise_gain(3.0, DT, d), rel=0.03)


# Achieved RMS errors of the chosen filter on a 0.3 Hz, 0.8 m sinusoid sampled at 100 Hz
# (first derivative RMS 1.07 m/s, second 2.01 m/s^2), measured with this test's seed:
#   noise 0      : 1st 1.9e-4 (0.02%), 2nd 1.2e-3 (0.06%)
#   noise 1 mm   : 1st 0.0055 (0.5%),  2nd 0.034 (1.7%)
#   noise 1 cm   : 1st 0.020 (1.9%),   2nd 0.11 (5.4%)
@pytest.mark.parametrize(
    ("noise", "tol1", "tol2"),
    [(0.0, 3e-4, 2e-3), (0.001, 0.008, 0.05), (0.01, 0.03, 0.16)],
)
def test_chosen_filter_accuracy_on_noisy_sinusoid(noise: float, tol1: float, tol2: float) -> None:
    x, x1, x2 = _signal()
    y = x + RNG.normal(0, noise, len(T))
    inner = slice(100, -100)
    for d, want, tol in ((1, x1, tol1), (2, x2, tol2)):
        sigma = choose_sigma(y, DT, d)
        err = filt(y, sigma, DT, d)[inner] - want[inner]
        assert np.sqrt(np.mean(err**2)) < tol, (d, noise, sigma)


def test_more_noise_means_a_wider_filter() -> None:
    x, _, _ = _signal()
    widths = [choose_sigma(x + RNG.normal(0, s, len(T)), DT, 2) for s in (0.0, 0.001, 0.01)]
    assert widths[0] < widths[1] < widths[2]
