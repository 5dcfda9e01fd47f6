"""Conformal calibration of D(x) = mu(x) +/- m sigma(x) over whole flights.

The samples of one flight are not independent: the same wind, battery, payload and
trajectory act on all of them, so its residuals share a bias and are autocorrelated.
Flights are the exchangeable unit (each flown under the same conditions, drawn from the
same population of flights), and every statement here counts flights, not samples.

**Score.** For a learned channel, a sample's score is ``z = |d - mu(x)| / sigma(x)``:
the multiplier its residual ``d`` needs to lie inside D(x).

**Multiplier.** With ``F_j(m)`` the fraction of flight ``j``'s samples with ``z <= m``
(each flight weighs one, whatever its length), the calibrated multiplier of J held-out
flights is the least m with::

    sum_{j <= J} F_j(m) >= (1 - alpha) (J + 1).

*Guarantee.* For a new flight exchangeable with the J calibration flights (the GP fitted
on other flights), the expected fraction of its samples inside D(x) is at least
``1 - alpha``: ``E[F_{J+1}(m_hat)] >= 1 - alpha``.

*Proof.* Let ``m*`` be the least m with ``sum_{j <= J+1} F_j(m) >= (1 - alpha)(J + 1)``,
a symmetric function of all J + 1 flights. Every ``F_j`` is non-decreasing and
``sum_{j <= J+1} F_j(m_hat) >= sum_{j <= J} F_j(m_hat) >= (1 - alpha)(J + 1)``, so
``m* <= m_hat`` and ``F_{J+1}(m_hat) >= F_{J+1}(m*)``. By exchangeability,
``E[F_{J+1}(m*)] = E[sum_j F_j(m*)] / (J + 1) >= 1 - alpha``. QED.

The statement needs ``(1 - alpha)(J + 1) <= J``, that is ``J >= (1 - alpha) / alpha``
calibration flights (19 for a coverage of 0.95); with fewer, no finite multiplier has
the guarantee, and :func:`flight_multiplier` says so (``inf``) with the best coverage J
flights can support, ``J / (J + 1)``. It assumes only exchangeable flights, not a
correct GP, Gaussian noise or independent samples; it says nothing about one flight
chosen after the fact, or about flights from other conditions.

**Whole flights.** The guarantee of a safe set is about a flight's every moment: the
supervisor keeps a flight in K if the disturbance stays inside D(x) *throughout*
(:mod:`reachaudit.replay.supervisors`). A flight's whole-flight score is its largest
sample score, ``S_j = max_t z_j(t)`` (over every learned channel), so that the flight
stays inside ``mu +/- m sigma`` at every sample if and only if ``S_j <= m``. With ``S_(1)
<= ... <= S_(J)`` the sorted scores of J calibration flights and ``k = ceil((1 - alpha)(J +
1))``, the whole-flight multiplier is ``m = S_(k)`` (:func:`whole_flight_multiplier`),
and for a new exchangeable flight ``P(S_{J+1} <= S_(k)) >= k / (J + 1) >= 1 - alpha``
(the rank of ``S_{J+1}`` among J + 1 exchangeable scores is uniform; ties only help).
For a multiplier fixed before these flights were seen (the paper's m = 2), the same
argument gives ``P(S_{J+1} <= m) >= #{j : S_j <= m} / (J + 1)``
(:func:`probability_inside`): the fraction of calibration flights that stayed inside,
with one flight's worth of doubt.

**Coverage interval.** The held-out fraction inside D(x) is given with a Clopper-Pearson
interval on the *effective* number of independent samples: N samples over J flights of
mean length n, divided by the design effect ``1 + (n - 1) rho`` with ``rho`` the
intraclass correlation of the inside/outside indicators (one-way ANOVA estimate). It is
approximate: on ten simulated flights with biases of their own, the 95% interval held
the true coverage in 87% of trials; a Clopper-Pearson interval on N, as if the samples
were independent, in 16% (``tests/test_conformal.py``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import beta


def scores(d: np.ndarray, mu: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """``|d - mu| / sigma`` per sample (shapes (n,)); sigma must be positive."""
    sigma = np.asarray(sigma, dtype=float)
    if not np.all(sigma > 0):
        raise ValueError("sigma must be positive everywhere")
    return np.abs(np.asarray(d, dtype=float) - np.asarray(mu, dtype=float)) / sigma


def least_flights(coverage: float) -> int:
    """The fewest calibration flights for which a finite multiplier has ``coverage``."""
    _check_coverage(coverage)
    return math.ceil((coverage / (1.0 - coverage)) - 1e-9)


def flight_multiplier(by_flight: Sequence[np.ndarray], coverage: float) -> float:
    """The calibrated multiplier of the module's docstring from the scores of J held-out
    flights (one array each, any lengths > 0); ``inf`` when J is below
    :func:`least_flights`."""
    _check_coverage(coverage)
    flights = [np.sort(np.asarray(z, dtype=float)) for z in by_flight]
    if not flights or any(len(z) == 0 for z in flights):
        raise ValueError("every calibration flight needs at least one score")
    J = len(flights)
    need = coverage * (J + 1)
    if need > J + 1e-12:
        return math.inf
    # sum_j F_j(m) is a step function rising by 1/n_j at each of flight j's scores
    values = np.concatenate(flights)
    steps = np.concatenate([np.full(len(z), 1.0 / len(z)) for z in flights])
    order = np.argsort(values, kind="stable")
    reached = np.cumsum(steps[order])
    at = int(np.searchsorted(reached, need - 1e-12))
    return float(values[order][min(at, len(values) - 1)])


def whole_flight_scores(by_flight: Sequence[np.ndarray]) -> np.ndarray:
    """``S_j``, each flight's largest score (one array (n_j,) or (n_j, channels) each)."""
    return np.array([float(np.max(np.asarray(z, dtype=float))) for z in by_flight])


def whole_flight_multiplier(whole: np.ndarray, coverage: float) -> float:
    """``S_(k)``, ``k = ceil(coverage (J + 1))``, of J whole-flight scores: a new flight stays
    inside ``mu +/- m sigma`` throughout with probability at least ``coverage``; ``inf``
    when J is below :func:`least_flights`."""
    _check_coverage(coverage)
    S = np.sort(np.asarray(whole, dtype=float))
    k = math.ceil(coverage * (len(S) + 1) - 1e-9)
    return math.inf if k > len(S) else float(S[k - 1])


def probability_inside(whole: np.ndarray, m: float) -> float:
    """The lower bound ``#{j : S_j <= m} / (J + 1)`` on the probability that a new flight
    stays inside ``mu +/- m sigma`` throughout, for a multiplier ``m`` chosen without
    these J calibration flights."""
    S = np.asarray(whole, dtype=float)
    return float(np.sum(m >= S) / (len(S) + 1))


@dataclass(frozen=True)
class Coverage:
    """A held-out fraction inside D(x), counted in flights as well as samples.

    ``fraction``: of all samples; ``flights``, ``samples``: J and N; ``correlation``: of
    the inside indicators, intraclass over flights (:func:`coverage`) or lag-1 within one
    flight (:func:`serial_coverage`); ``effective_samples``: N / design effect;
    ``low``, ``high``: the Clopper-Pearson interval at ``confidence`` on the effective
    samples."""

    fraction: float
    flights: int
    samples: int
    correlation: float
    effective_samples: float
    low: float
    high: float
    confidence: float

    def as_dict(self) -> dict[str, float | int]:
        """JSON-able form, rounded to what the estimate supports."""
        return {"fraction": round(self.fraction, 4), "flights": self.flights,
                "samples": self.samples, "correlation": round(self.correlation, 4),
                "effective_samples": round(self.effective_samples, 1),
                "low": round(self.low, 4), "high": round(self.high, 4),
                "confidence": self.confidence}  # fmt: skip


def clopper_pearson(successes: float, trials: float, confidence: float) -> tuple[float, float]:
    """The exact binomial interval, with (possibly fractional) effective counts."""
    a = 1.0 - confidence
    low = 0.0 if successes <= 0 else float(beta.ppf(a / 2, successes, trials - successes + 1))
    high = (1.0 if successes >= trials
            else float(beta.ppf(1 - a / 2, successes + 1, trials - successes)))  # fmt: skip
    return low, high


def intraclass_correlation(by_flight: Sequence[np.ndarray]) -> float:
    """One-way ANOVA estimate of the intraclass correlation of 0/1 indicators grouped by
    flight, clipped to [0, 1]; 0 for a single flight."""
    groups = [np.asarray(g, dtype=float) for g in by_flight]
    J, N = len(groups), sum(len(g) for g in groups)
    if J < 2 or N <= J:
        return 0.0
    grand = np.concatenate(groups).mean()
    between = sum(len(g) * (g.mean() - grand) ** 2 for g in groups) / (J - 1)
    within = sum(((g - g.mean()) ** 2).sum() for g in groups) / (N - J)
    n0 = (N - sum(len(g) ** 2 for g in groups) / N) / (J - 1)
    denom = between + (n0 - 1) * within
    return float(np.clip((between - within) / denom, 0.0, 1.0)) if denom > 0 else 0.0


def coverage(inside_by_flight: Sequence[np.ndarray], confidence: float = 0.95) -> Coverage:
    """The fraction of held-out samples inside D(x) (one boolean array per flight) with
    its interval on the effective number of independent samples."""
    groups = [np.asarray(g, dtype=bool) for g in inside_by_flight]
    N = sum(len(g) for g in groups)
    if N == 0:
        raise ValueError("no held-out samples")
    fraction = float(sum(g.sum() for g in groups) / N)
    icc = intraclass_correlation(groups)
    n_mean = N / len(groups)
    effective = N / (1.0 + (n_mean - 1.0) * icc)
    low, high = clopper_pearson(fraction * effective, effective, confidence)
    return Coverage(fraction, len(groups), N, icc, effective, low, high, confidence)


def integrated_time(x: np.ndarray) -> float:
    """``1 + 2 sum_k rho_k`` of a series (n,): its autocorrelations summed over the lags
    before the first at or below 0 (Geyer's initial positive sequence, in its simplest
    form), up to n / 2; 1 for a constant or a short series. A mean over n correlated
    samples has the variance of one over ``n / integrated_time`` independent ones."""
    r = np.asarray(x, dtype=float)
    r = r - r.mean()
    if len(r) < 4 or not np.any(r):
        return 1.0
    n = len(r)
    f = np.fft.rfft(r, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[:n]
    acf /= acf[0]
    total = 1.0
    for k in range(1, n // 2):
        if acf[k] <= 0:
            break
        total += 2.0 * acf[k]
    return total


def serial_coverage(inside: np.ndarray, confidence: float = 0.95) -> Coverage:
    """The fraction of one flight's samples inside D(x) (booleans in time order) with its
    interval on the effective samples ``n / tau``, ``tau`` the indicator's
    :func:`integrated_time`: runs of samples inside or outside count as the fewer
    independent draws they are. ``correlation`` holds the lag-1 autocorrelation. With
    every sample inside (or outside) no correlation can be estimated and the samples
    count as independent: the interval is then optimistic."""
    x = np.asarray(inside, dtype=float)
    n = len(x)
    if n == 0:
        raise ValueError("no samples")
    fraction = float(x.mean())
    c = x - fraction
    r1 = float(np.dot(c[1:], c[:-1]) / np.dot(c, c)) if n > 2 and np.any(c) else 0.0
    effective = n / max(1.0, integrated_time(x))
    low, high = clopper_pearson(fraction * effective, effective, confidence)
    return Coverage(fraction, 1, n, r1, effective, low, high, confidence)


def _check_coverage(value: float) -> None:
    if not 0.0 < value < 1.0:
        raise ValueError(f"coverage {value}: give a number between 0 and 1")
