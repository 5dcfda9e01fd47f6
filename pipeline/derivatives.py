"""Numerical differentiation of noisy, uniformly sampled signals (Gaussian derivative filters).

The smoothing filter L is a Gaussian of standard deviation ``s`` samples; the derivative
filters are the Gaussian's own derivatives, so that ``D(x) = L(x')``: differentiating
and smoothing commute, and the *same* low-pass acts on a state's derivative and on every
model term computed from the raw signals (see :mod:`reachaudit.pipeline.residuals`).
A Gaussian has no side lobes, so differentiating twice does not let noise through.

The bandwidth is chosen from the data by minimising the estimated mean squared error of
the ``nu``-th derivative:

* variance: the noise level sigma (from the median absolute third difference, robust to
  the signal) times the exact noise gain of the sampled derivative kernel;
* bias: the Gaussian's leading smoothing error ``(s dt)^2 / 2 * x^(nu + 2)``, with the RMS
  of that higher derivative estimated by a wide Savitzky-Golay pilot fit.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.ndimage import convolve1d, correlate1d
from scipy.signal import savgol_coeffs

TRUNCATE = 4.0
PILOT_SECONDS = 0.8
MIN_SIGMA = 1.0  # samples: a narrower sampled Gaussian has inaccurate derivatives


def noise_std(x: np.ndarray) -> float:
    """Robust white-noise standard deviation from third differences (var = 20 sigma^2)."""
    d3 = np.diff(np.asarray(x, dtype=np.float64), 3)
    if len(d3) < 4:
        return 0.0
    return float(1.4826 * np.median(np.abs(d3 - np.median(d3))) / np.sqrt(20.0))


@lru_cache(maxsize=512)
def kernel(sigma: float, deriv: int) -> np.ndarray:
    """Correlation weights of the Gaussian filter of ``sigma`` samples, order 0, 1 or 2.

    Built from the sampled Gaussian with the moments set exactly: order 0 sums to 1,
    order 1 is exact on a linear ramp, order 2 sums to 0 and is exact on a parabola.
    (A plainly sampled Gaussian's second derivative leaks the signal's level through,
    which divided by dt^2 swamps the answer.)
    """
    r = reach(sigma)
    m = np.arange(-r, r + 1, dtype=np.float64)  # (cached: treat the result as read-only)
    g = np.exp(-0.5 * (m / sigma) ** 2)
    if deriv == 0:
        return g / g.sum()
    if deriv == 1:
        return m * g / np.sum(m * m * g)
    if deriv == 2:
        s0, s2, s4 = g.sum(), np.sum(m**2 * g), np.sum(m**4 * g)
        a = 2.0 / (s4 - s2 * s2 / s0)
        return a * (m * m * g) - a * s2 / s0 * g
    raise ValueError("deriv must be 0, 1 or 2")


def filt(x: np.ndarray, sigma: float, dt: float, deriv: int = 0) -> np.ndarray:
    """The ``deriv``-th derivative of ``x`` (N,) or (N, k) smoothed by a Gaussian of
    ``sigma`` samples, in units per second^deriv; the ends repeat the edge value."""
    w = kernel(sigma, deriv)
    return correlate1d(np.asarray(x, dtype=np.float64), w, axis=0, mode="nearest") / dt**deriv


def reach(sigma: float) -> int:
    """Half-width of the filter in samples: outputs this close to an end are biased."""
    return int(np.ceil(TRUNCATE * sigma))


def noise_gain(sigma: float, dt: float, deriv: int) -> float:
    """Standard deviation of the filter's output per unit of white input noise."""
    w = kernel(sigma, deriv)
    return float(np.sqrt(w @ w)) / dt**deriv


@lru_cache(maxsize=64)
def _pilot(window: int, order: int, deriv: int, dt: float) -> np.ndarray:
    """Savitzky-Golay convolution weights of the pilot fit (scipy's, computed once)."""
    return savgol_coeffs(window, order, deriv=deriv, delta=dt)


@lru_cache(maxsize=64)
def _gains(candidates: tuple[float, ...], dt: float, deriv: int) -> np.ndarray:
    """:func:`noise_gain` of each candidate width."""
    return np.array([noise_gain(s, dt, deriv) for s in candidates])


def choose_sigma(x: np.ndarray, dt: float, deriv: int, max_s: float = 0.3) -> float:
    """The Gaussian width [samples] minimising the estimated MSE of the ``deriv``-th derivative."""
    n = len(x)
    candidates = np.geomspace(MIN_SIGMA, max(MIN_SIGMA, min(max_s / dt, n / 10)), 24).round(3)
    sigma_noise = noise_std(x)
    pilot = round(PILOT_SECONDS / dt) | 1
    order = deriv + 3
    if pilot >= n or pilot <= order + 1:
        return float(candidates[0])
    # savgol_filter(x, pilot, order, deriv + 2, delta=dt, mode="nearest"), its weights cached
    m = convolve1d(np.asarray(x, dtype=np.float64), _pilot(pilot, order, deriv + 2, dt),
                   mode="nearest")[pilot // 2 : -(pilot // 2) or None]  # fmt: skip
    moment = float(np.sqrt(np.mean(m**2)))
    gains = _gains(tuple(candidates.tolist()), dt, deriv)
    mse = (sigma_noise * gains) ** 2 + (0.5 * (candidates * dt) ** 2 * moment) ** 2
    return float(candidates[int(np.argmin(mse))])
