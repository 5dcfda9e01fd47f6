"""Conformal calibration over whole flights (reachaudit.pipeline.conformal), checked where
it can fail: flights with their own bias and autocorrelated residuals, of unequal lengths,
the calm ones long; against the same calibration with the samples treated as
independent, which fails there."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import lfilter

from reachaudit.pipeline.conformal import (
    clopper_pearson,
    coverage,
    flight_multiplier,
    least_flights,
    probability_inside,
    scores,
    serial_coverage,
    whole_flight_multiplier,
    whole_flight_scores,
)
from reachaudit.replay.guarantee import probability_in_k

ALPHA = 0.05
TRIALS = 400


def _flight(rng: np.random.Generator, n: int, bias_sd: float) -> np.ndarray:
    """Scores |d - mu| / sigma of one flight with sigma = 1: a bias of the flight's own
    (its wind, its battery) plus AR(1) noise (phi 0.95, standard deviation 0.5)."""
    phi, sd = 0.95, 0.5
    shocks = rng.normal(0, sd * math.sqrt(1 - phi**2), n)
    shocks[0] = rng.normal(0, sd)  # the process starts stationary
    e = lfilter([1.0], [1.0, -phi], shocks)
    return np.abs(rng.normal(0, bias_sd) + e)


def _campaign(rng: np.random.Generator, flights: int) -> list[np.ndarray]:
    """Half short rough flights (60 samples, bias sd 1.2), half long calm ones (600, 0.3)."""
    rough = rng.random(flights) < 0.5
    return [_flight(rng, 60, 1.2) if r else _flight(rng, 600, 0.3) for r in rough]


def _iid_multiplier(by_flight: list[np.ndarray], cover: float) -> float:
    """Split conformal over samples, as if every sample were an independent draw."""
    z = np.sort(np.concatenate(by_flight))
    k = math.ceil(cover * (len(z) + 1))
    return float(z[min(k, len(z)) - 1])


def test_the_multiplier_is_the_least_that_reaches_the_level_on_a_hand_case() -> None:
    # 19 flights, flight j holding the scores j and j + 0.5: sum_j F_j(m) steps by 1/2
    flights = [np.array([j, j + 0.5]) for j in range(1, 20)]
    # need 0.95 * 20 = 19 = every score of every flight: the largest, 19.5
    assert flight_multiplier(flights, 0.95) == 19.5
    # at 0.9: need 18 halves... 0.9 * 20 = 18, reached at the second score of flight 18
    assert flight_multiplier(flights, 0.9) == 18.5
    assert least_flights(0.95) == 19 and least_flights(0.9) == 9
    assert flight_multiplier(flights[:18], 0.95) == math.inf  # too few flights
    assert scores(np.array([1.0, -3.0]), np.zeros(2), np.array([0.5, 2.0])).tolist() == [2, 1.5]


def test_a_new_flight_is_covered_on_average_and_not_when_samples_are_taken_as_independent() -> None:
    rng = np.random.default_rng(7)
    by_flight, by_sample = [], []
    for _ in range(TRIALS):
        calib = _campaign(rng, least_flights(1 - ALPHA))
        (new,) = _campaign(rng, 1)
        by_flight.append(np.mean(new <= flight_multiplier(calib, 1 - ALPHA)))
        by_sample.append(np.mean(new <= _iid_multiplier(calib, 1 - ALPHA)))
    tolerance = 3 * np.std(by_flight) / math.sqrt(TRIALS)
    assert np.mean(by_flight) >= 1 - ALPHA - tolerance, np.mean(by_flight)
    # measured: 0.983 on average against 0.839 for the samples taken as independent (the
    # long calm flights outweigh the rough ones sample by sample, and the new flight,
    # rough half the time, is covered far less than promised)
    assert np.mean(by_sample) < 1 - ALPHA - 5 * tolerance, np.mean(by_sample)


def test_the_interval_counts_flights_and_the_independent_samples_one_misses() -> None:
    """Held-out coverage at m = 1.5 on 10 flights of 200 samples: the 95% interval on the
    effective samples holds the true coverage in most trials (measured: 87%; it is
    approximate with ten strongly biased flights), the Clopper-Pearson interval on all
    2000 samples, as if independent, in few (measured: 16%)."""
    rng = np.random.default_rng(11)
    truth = np.mean([np.mean(_flight(rng, 200, 0.8) <= 1.5) for _ in range(4000)])
    held_effective = held_naive = 0
    effective = []
    for _ in range(TRIALS):
        inside = [_flight(rng, 200, 0.8) <= 1.5 for _ in range(10)]
        cov = coverage(inside, 0.95)
        held_effective += cov.low <= truth <= cov.high
        k = sum(int(g.sum()) for g in inside)
        low, high = clopper_pearson(k, 2000, 0.95)
        held_naive += low <= truth <= high
        effective.append(cov.effective_samples)
    assert np.median(effective) < 0.25 * 2000, np.median(effective)  # the flights' biases
    assert held_effective / TRIALS >= 0.82, held_effective / TRIALS
    assert held_naive / TRIALS <= 0.3, held_naive / TRIALS


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="between 0 and 1"):
        flight_multiplier([np.ones(3)], 1.0)
    with pytest.raises(ValueError, match="at least one score"):
        flight_multiplier([np.ones(3), np.array([])], 0.5)
    with pytest.raises(ValueError, match="positive"):
        scores(np.ones(2), np.zeros(2), np.array([1.0, 0.0]))


def test_whole_flight_multiplier_and_probability_on_hand_cases() -> None:
    S = whole_flight_scores([np.array([0.5, float(j)]) for j in range(1, 20)])
    assert S.tolist() == list(range(1, 20))
    # J = 19 at 0.95: q = ceil(0.95 * 20) = 19, the largest
    assert whole_flight_multiplier(S, 0.95) == 19.0
    assert whole_flight_multiplier(S, 0.5) == 10.0  # q = ceil(0.5 * 20) = 10
    assert whole_flight_multiplier(S[:18], 0.95) == math.inf
    assert probability_inside(S, 4.0) == 4 / 20  # 4 of 19 inside, one flight's doubt
    batch = {"bound": "whole-flight", "conformal": {
        "flights": [f"f{j}" for j in range(19)], "whole_flight_scores": S.tolist(),
        "coverage": 0.95, "whole_flight_multiplier": 19.0, "m": 2.0}}  # fmt: skip
    assert probability_in_k("f3", batch)[0] == 1.0  # q / J, this one among them
    assert probability_in_k("new", batch)[0] == 19 / 20
    fixed = batch | {"bound": "fixed"}
    # the others of f0 (score 1): scores 2..19, of which 1 (the 2) is <= m = 2
    assert probability_in_k("f0", fixed)[0] == 1 / 19
    assert probability_in_k("f0", fixed | {"bound": "per-sample"})[0] is None
    assert probability_in_k("f0", None)[0] is None


def test_a_new_flight_stays_inside_throughout_as_often_as_stated() -> None:
    """Whole-flight multiplier on 39 rough-or-calm flights; the next flight stays inside
    throughout in at least 95% of trials, not with the per-sample multiplier of the same
    flights, which covers samples, not whole flights."""
    rng = np.random.default_rng(3)
    whole = per_sample = 0
    for _ in range(TRIALS):
        calib = _campaign(rng, 39)
        (new,) = _campaign(rng, 1)
        whole += new.max() <= whole_flight_multiplier(whole_flight_scores(calib), 0.95)
        per_sample += new.max() <= flight_multiplier(calib, 0.95)
    tolerance = 3 * math.sqrt(0.95 * 0.05 / TRIALS)
    # measured: 95.5% against 89.5% with the per-sample multiplier
    assert whole / TRIALS >= 0.95 - tolerance, whole / TRIALS
    assert per_sample / TRIALS < 0.95 - tolerance, per_sample / TRIALS


def test_one_flight_s_interval_counts_runs_not_samples() -> None:
    """An indicator of an AR(1) process (phi 0.98) over 2000 samples: the effective
    samples are a few dozen (measured median 49), and the 95% interval holds the true
    fraction in most trials (measured 91%), one on 2000 independent samples in few (23%)."""
    rng = np.random.default_rng(5)
    held = naive = 0
    for _ in range(400):
        e = lfilter([1.0], [1.0, -0.98], rng.normal(0, math.sqrt(1 - 0.98**2), 2000))
        cov = serial_coverage(e <= 1.0)  # true fraction: Phi(1) = 0.841
        held += cov.low <= 0.8413 <= cov.high
        low, high = clopper_pearson(cov.fraction * 2000, 2000, 0.95)
        naive += low <= 0.8413 <= high
    assert held / 400 >= 0.86 and naive / 400 < 0.4, (held, naive)
