"""Is what a channel's residual holds a gap, or its floor? The significance tests of the
gap diagnosis, on any axis the gap may live along.

A gap is systematic: the residual's mean is not zero somewhere. "Somewhere" is

* a **bin** along the GP's input states (joint bins, and bins along each alone), along
  every other state, every logged signal the system reads (a battery's voltage), the
  shape of each effect of the channel's library that does not read the command (its
  value at default parameters: a ground effect's, a battery sag's). Not the time into
  the flight: flights that share a task's schedule (set-points every 4 s) replicate its
  transients there (a no-effect cart-pole alarmed at 9.75-11.5 s, 0.8 floors, the same
  sign in 3 flights). Nothing that reads the command is an
  axis: in closed loop the command reacts to the disturbance, so a zero-mean turbulence
  is not zero-mean given the command (measured: +0.13 N at u in [0.57, 0.83] N on a
  no-effect cart-pole log, 0.7 floors, where a bin's threshold is 0.13 N). A bin is
  significant where ``|mean| > t SE + |b|`` (t: Student's on the degrees of freedom of
  the less certain of two error estimates, one from the *effective* sample count, one
  from the bin's own correlation; ``b`` the bin's mean differentiation bias, the
  pipeline's own error where a state is differentiated,
  :func:`~.residuals.differentiation_bias`), above the smallest size that counts (plus
  ``|b|``), and of the same sign in every flight that visits it;
* a **frequency**: a component periodic in time (a gust, a vibration) averages out in
  every bin of every axis above. Each flight's residual periodogram is compared with its
  own smooth background (the median of the neighbouring frequencies), under which
  each ordinate is the background times an Exp(1) variable (the median's own error
  counted, :func:`_tail`); a peak is significant when it exceeds that background
  beyond chance, and its fitted sinusoid's RMS exceeds half
  the floor (:data:`PERIODIC_SHARE`) plus the same frequency's share of the
  differentiation bias.

The level (5% per channel) is split between the bins and the frequencies, half each,
with a Bonferroni correction within each half. The **floor** against which a gap's size
is read is the residual's RMS less its centred 1 s moving mean (what varies faster than
any effect of a robot's model should: measurement noise, turbulence).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import polars as pl
import scipy.ndimage
import scipy.optimize
import scipy.special
import scipy.stats

from ..systems import System
from .batches import DETREND_S, correlation_lag
from .effects import Candidate, FlightData

#: Frequencies tested for a periodic gap [Hz]: at least two periods in the flight, at
#: most this (faster is measurement noise at a robot's scale) or a quarter of the rate.
MAX_FREQUENCY_HZ = 5.0
#: The periodogram's background at a frequency: the median of the ordinates between
#: these many (2x oversampled) bins away on either side, the peak's own leakage left out;
#: narrow enough to follow a spectrum that rises towards low frequencies (a flight's
#: manoeuvres put broadband power below 0.5 Hz), which a wider one mistakes for peaks.
BACKGROUND_BINS = (6, 48)
#: A periodic component counts from this share of the floor (RMS against RMS): one half
#: raises the residual's RMS by 12%, which a bound of 2 sigma absorbs. Below it, every
#: simulated no-effect flight shows low-frequency structure of 0.1-0.2 floors (a flight's
#: manoeuvres repeat every few seconds), significant against a flat background.
PERIODIC_SHARE = 0.5


@dataclass(frozen=True)
class Axis:
    """One axis the residual is binned along: ``name``, ``kind`` (``state``, ``signal``,
    ``effect``) and its value at every valid sample (pooled over
    the flights, in flight order)."""

    name: str
    kind: str
    values: np.ndarray

    def label(self, lo: float, hi: float) -> str:
        """The bin in words: ``z in [0.1, 0.4]``."""
        if self.kind == "effect":
            a, b = f"{lo:.3g}", f"{hi:.3g}"
            place = f"at {a}" if a == b else f"in [{a}, {b}]"
            return f"the shape of {self.name} {place}"
        return f"{self.name} in [{lo:.4g}, {hi:.4g}]"


@dataclass(frozen=True)
class Findings:
    """A channel's residual judged: its ``significant`` bins and periods (largest first),
    the test that came ``closest`` to significance (its size over its threshold in
    ``ratio``; None when nothing could be judged), the ``floor`` and the number of
    ``tests`` the Bonferroni correction covers; ``state_share``: the share of the
    residual's mean square its joint-bin means hold."""

    significant: list[dict[str, Any]]
    closest: dict[str, Any] | None
    floor: float
    tests: int
    #: the share of the residual's mean square that its mean in the joint GP bins holds
    #: (a gap along the state), against which a periodic finding's share is compared
    state_share: float = 0.0


def axes(
    system: System, flights: list[FlightData], library: list[Candidate] | None = None
) -> tuple[list[Axis], list[Axis]]:
    """(the GP's input axes, every other axis): other states, signals that vary, and the
    shapes (default parameters) of the library's effects that do not read the command;
    an axis that is constant or repeats one before it
    (|correlation| > 0.99: a shape smoothed like the residual against its state) is
    left out."""
    valid = [f.valid for f in flights]

    def pooled(get) -> np.ndarray:
        return np.concatenate([get(f)[v] for f, v in zip(flights, valid, strict=True)])

    gp = [Axis(n, "state", pooled(lambda f, i=i: f.X[:, i]))
          for i, n in enumerate(system.state_names) if n in system.gp_inputs]  # fmt: skip
    more = [Axis(n, "state", pooled(lambda f, i=i: f.X[:, i]))
            for i, n in enumerate(system.state_names) if n not in system.gp_inputs]  # fmt: skip
    more += [Axis(n, "signal", pooled(lambda f, i=i: f.SIG[:, i]))
             for i, n in enumerate(system.signal_names)]  # fmt: skip
    more += [Axis(c.name, "effect", pooled(lambda f, c=c: c.feature(f, c.defaults())))
             for c in library or [] if not _reads_command(c, flights[0])]  # fmt: skip
    kept: list[Axis] = list(gp)
    out = []
    for a in more:
        sd = float(a.values.std()) if a.values.size else 0.0
        if not np.isfinite(sd) or sd <= 1e-9 * max(float(np.abs(a.values).max()), 1e-300):
            continue
        if any(abs(float(np.corrcoef(a.values, k.values)[0, 1])) > 0.99 for k in kept):
            continue
        kept.append(a)
        out.append(a)
    return gp, out


def _reads_command(cand: Candidate, data: FlightData) -> bool:
    """Whether the effect's value changes with the command (or its delayed copy)."""
    p = cand.defaults()
    moved = dataclasses.replace(data, U=data.U + 1.0 + np.abs(data.U))
    return not np.allclose(cand.raw(data, p), cand.raw(moved, p))


def lag_of(flights: list[FlightData], residual: list[np.ndarray]) -> int:
    """Samples between effectively independent residuals (the largest over flights)."""
    lags = []
    for f, r in zip(flights, residual, strict=True):
        table = pl.DataFrame({"t": f.t, "segment": f.segment, "r": r})
        lags.append(correlation_lag(table.filter(pl.Series(f.valid)), ["r"], 1.0 / f.dt))
    return max(lags, default=1)


def floor(flights: list[FlightData], residual: list[np.ndarray]) -> float:
    """The residual's RMS less its centred ``DETREND_S`` moving mean, over the valid
    samples of every flight: what varies faster than a robot's model explains."""
    sq, n = 0.0, 0
    for f, r in zip(flights, residual, strict=True):
        width = max(3, round(DETREND_S / f.dt)) | 1
        v = f.valid.astype(float)
        y = np.where(f.valid, r, 0.0)
        mean = scipy.ndimage.uniform_filter1d(y, width, mode="nearest")
        count = scipy.ndimage.uniform_filter1d(v, width, mode="nearest")
        hp = (y - mean / np.maximum(count, 1e-12))[f.valid]
        sq += float(hp @ hp)
        n += hp.size
    return float(np.sqrt(sq / n)) if n else 0.0


def _places(flights: list[FlightData], window: int) -> np.ndarray:
    """Each valid sample's position in time, pooled over ``flights`` (distinct integers):
    neighbours in one flight and segment are 1 apart, samples of different segments or
    flights more than ``window`` apart (each segment of each flight has a block of its
    own)."""
    span = max(len(f.t) for f in flights) + window + 1
    first = np.cumsum([0] + [int(f.segment.max(initial=0)) + 2 for f in flights])
    return np.concatenate(
        [(first[i] + f.segment[f.valid]) * span + np.flatnonzero(f.valid)
         for i, f in enumerate(flights)]
    )  # fmt: skip


def _local_error(r: np.ndarray, place: np.ndarray, window: int) -> float:
    """Standard error of the mean of one bin's residuals ``r`` from their own correlation:
    the Bartlett-weighted sum of products of pairs ``k <= window`` samples apart that are
    both in the bin (``place``: each sample's position in time). Turbulence that grows
    near the floor is correlated for longer than the channel's measurement noise, so the
    channel's one correlation lag under-states the error of bins there."""
    order = np.argsort(place, kind="stable")
    e = r[order] - r.mean()
    p = place[order]
    n = len(e)
    v = float(e @ e)
    # j: the first sample at or after p + k. The places are distinct integers, so from
    # lag k - 1 to k it moves on by one exactly where it sat at p + k - 1
    ahead = np.append(p, p[-1] + window + 1)  # past the end: no sample there
    j = np.arange(n)
    for k in range(1, window + 1):
        j += ahead[j] == p + (k - 1)
        ok = ahead[j] == p + k
        v += 2.0 * (1.0 - k / (window + 1)) * float(e[ok] @ e[j[ok]])
    return float(np.sqrt(max(v, 0.0))) / n


def _replicates(r: np.ndarray, who: np.ndarray, mean: float, enough: float) -> tuple[bool, int]:
    """A systematic gap shows in every flight that visits the bin enough (``enough``
    samples): (each such flight's mean there has the sign of the pooled mean, how many
    such flights)."""
    signs = [np.sign(r[who == i].mean()) for i in np.unique(who) if (who == i).sum() >= enough]
    return len(signs) < 2 or all(sg == np.sign(mean) for sg in signs), len(signs)


def _regions(
    gp: list[Axis], more: list[Axis], cells: int, marginal: int
) -> list[tuple[list[tuple[Axis, float, float]], np.ndarray]]:
    """(the bin's intervals per axis, its mask over the pooled samples): about ``cells``
    joint bins over the GP inputs (8 x 8 over two, 3 x 3 x 3 x 3 over four) and
    ``marginal`` bins along each GP input (when more than one) and every other axis, by
    quantiles."""
    groups = [(gp, max(2, round(cells ** (1.0 / len(gp)))))] if gp else []
    if len(gp) > 1:
        groups += [([a], marginal) for a in gp]
    groups += [([a], marginal) for a in more]
    out = []
    for which, bins in groups:
        edges = [np.quantile(a.values, np.linspace(0, 1, bins + 1)) for a in which]
        idx = np.stack(
            [np.clip(np.searchsorted(e, a.values, side="right") - 1, 0, bins - 1)
             for a, e in zip(which, edges, strict=True)],
            axis=1,
        )  # fmt: skip
        for key in np.unique(idx, axis=0):
            box = [(a, float(e[k]), float(e[k + 1])) for a, e, k in zip(which, edges, key,
                                                                         strict=True)]  # fmt: skip
            out.append((box, np.all(idx == key, axis=1)))
    return out


@dataclass(frozen=True)
class _Periodogram:
    """One flight's residual periodogram over the tested band: frequencies [Hz], the
    ratio of each ordinate to its background, the chance of a ratio that large where
    nothing is periodic (:func:`_tail`), and the count of independent ordinates."""

    freqs: np.ndarray
    ratio: np.ndarray
    pvalue: np.ndarray
    independent: int


def _periodogram(f: FlightData, r: np.ndarray) -> _Periodogram | None:
    """The flight's periodogram against its running-median background (None for a
    flight too short to hold two periods of anything below the band's top)."""
    v = f.valid
    n, N = int(v.sum()), len(f.t)
    if n < 64:
        return None
    y = np.where(v, r - r[v].mean(), 0.0)
    power = np.abs(np.fft.rfft(y, 2 * N)) ** 2 / n
    freqs = np.fft.rfftfreq(2 * N, f.dt)
    span = N * f.dt
    band = (freqs >= 2.0 / span) & (freqs <= min(MAX_FREQUENCY_HZ, 0.25 / f.dt))
    if band.sum() < 8:
        return None
    near, far = BACKGROUND_BINS
    index = np.arange(len(power))
    background, pvalue = np.empty(int(band.sum())), np.empty(int(band.sum()))
    for j, k in enumerate(np.flatnonzero(band)):
        ring = (np.abs(index - k) >= near) & (np.abs(index - k) <= far) & (index > 0)
        background[j] = np.median(power[ring]) / np.log(2.0)
        pvalue[j] = _tail(power[k] / max(background[j], 1e-300), int(ring.sum()) // 2)
    ratio = power[band] / np.maximum(background, 1e-300)
    return _Periodogram(freqs[band], ratio, pvalue, max(1, int(band.sum()) // 2))


def _tail(ratio: float, m: int) -> float:
    """P(I / B > ratio) for an ordinate ``I`` ~ Exp(1) over the background ``B``, the
    median of ``m`` independent Exp(1) ordinates over ln 2: the background's own error
    counts. With ``U = 1 - exp(-median)`` ~ Beta(k, m - k + 1), k = (m + 1) / 2, the
    probability is E[(1 - U)^(ratio / ln 2)] = B(k, m - k + 1 + ratio / ln 2) / B(k, m - k + 1)."""
    k = 0.5 * (m + 1)
    a = ratio / np.log(2.0)
    log = scipy.special.betaln(k, m - k + 1 + a) - scipy.special.betaln(k, m - k + 1)
    return float(np.exp(log))


def _basis(t: np.ndarray, freq: float) -> np.ndarray:
    """The cosine and sine at ``freq`` [Hz] over times ``t`` [s] (N, 2)."""
    return np.column_stack([np.cos(2 * np.pi * freq * t), np.sin(2 * np.pi * freq * t)])


def _sinusoid(f: FlightData, y: np.ndarray, f0: float) -> tuple[float, float]:
    """(frequency [Hz], amplitude) of the least-squares sinusoid of ``y``'s valid samples
    near ``f0`` (within one frequency bin of the flight)."""
    t, yv = f.t[f.valid] - f.t[0], y[f.valid] - y[f.valid].mean()
    step = 1.0 / (len(f.t) * f.dt)

    def fit(freq: float) -> tuple[float, float]:
        basis = _basis(t, freq)
        coef, *_ = np.linalg.lstsq(basis, yv, rcond=None)
        return float(np.sum((yv - basis @ coef) ** 2)), float(np.hypot(*coef))

    best = scipy.optimize.minimize_scalar(
        lambda q: fit(q)[0], bounds=(max(f0 - step, 0.5 * step), f0 + step), method="bounded"
    )
    return float(best.x), fit(float(best.x))[1]


def sinusoids(
    flights: list[FlightData], residual: list[np.ndarray], frequency: float
) -> list[np.ndarray]:
    """Each flight's least-squares sinusoid of ``residual`` near ``frequency`` [Hz] (its
    own phase, amplitude and frequency within one bin), along the flight (N,)."""
    out = []
    for f, r in zip(flights, residual, strict=True):
        freq, _ = _sinusoid(f, r, frequency)
        basis = _basis(f.t - f.t[0], freq)
        y = r[f.valid] - r[f.valid].mean()
        coef, *_ = np.linalg.lstsq(basis[f.valid], y, rcond=None)
        out.append(basis @ coef)
    return out


def judge(
    system: System,
    flights: list[FlightData],
    channel: int,
    residual: list[np.ndarray],
    *,
    cells: int = 64,
    marginal: int = 16,
    min_effective: float = 5.0,
    local_lags: int = 8,
    alpha: float = 0.05,
    smallest: float | None = None,
    library: list[Candidate] | None = None,
) -> Findings:
    """Every bin and frequency of ``residual`` (one (N,) array per flight) on channel
    ``channel`` tested (see the module doc). ``smallest``: the least RMS a gap must have
    to count (default 10% of the residual's RMS); ``library``: the effects whose shapes
    are axes; the other arguments are :class:`~.gap.SelectionSettings`'."""
    r = np.concatenate([res[f.valid] for f, res in zip(flights, residual, strict=True)])
    level = floor(flights, residual)
    if r.size == 0:
        return Findings([], None, level, 0)
    name = system.channel_names[channel]
    # the numerics' own share: what differentiating a state puts into the residual there
    bias = [f.B[:, channel] if f.B is not None else np.zeros(len(f.t)) for f in flights]
    b = np.concatenate([x[f.valid] for f, x in zip(flights, bias, strict=True)])
    who = np.concatenate([np.full(int(f.valid.sum()), i) for i, f in enumerate(flights)])
    lag = lag_of(flights, residual)
    window = local_lags * lag
    place = _places(flights, window)
    smallest = max(0.1 * float(np.sqrt(np.mean(r**2))) if smallest is None else smallest, 1e-9)
    gp, more = axes(system, flights, library)
    regions = _regions(gp, more, cells, marginal)
    grams = [_periodogram(f, res) for f, res in zip(flights, residual, strict=True)]
    periods = sum(g.independent for g in grams if g is not None)
    tests = len(regions) + periods
    # half the level to the bins, half to the frequencies, Bonferroni within each: a long
    # log's thousands of frequencies do not blunt its bins
    bin_share = (alpha if not periods else 0.5 * alpha) / max(len(regions), 1)
    period_share = 0.5 * alpha / max(periods, 1)
    found, closest = [], None

    def consider(item: dict[str, Any], ratio: float, significant: bool) -> None:
        nonlocal closest
        item = {"channel": name, **item}
        if significant:
            found.append(item)
        if closest is None or ratio > closest["ratio"]:
            closest = {**item, "ratio": round(ratio, 3)}

    # Bins: two-sided at the Bonferroni share, Student's t: a bin's standard error is
    # itself estimated, and with a normal quantile a bin of a few dozen effective samples
    # would raise 5-10 times the alarms it should. Its degrees of freedom are those of
    # the less certain of the two error estimates: n_eff - 1 for the one from effective
    # samples, 3 n / window for the Bartlett-weighted one (the equivalent degrees of
    # freedom of a Bartlett lag window, Priestley 1981, 6.2.4)
    for box, m in regions:
        if m.sum() / lag < min_effective:
            continue
        mean, sd = float(r[m].mean()), float(r[m].std())
        se = max(sd / np.sqrt(m.sum() / lag), _local_error(r[m], place[m], window))
        n_eff = min(float(m.sum()) / lag, (sd / se) ** 2)
        df = max(min(n_eff - 1, 3.0 * float(m.sum()) / window), 1.0)
        z = float(scipy.stats.t.isf(0.5 * bin_share, df))
        numerics = abs(float(b[m].mean()))
        threshold = max(z * se, smallest) + numerics
        same, visits = _replicates(r[m], who[m], mean, min_effective / 2 * lag)
        item = {
            "axis": box[0][0].kind if len(box) == 1 else "state",
            "region": {a.name: [round(lo, 4), round(hi, 4)] for a, lo, hi in box},
            "text": " and ".join(a.label(lo, hi) for a, lo, hi in box),
            "mean": round(mean, 5),
            "size": round(abs(mean), 5),
            "threshold": round(threshold, 5),
            "standard_error": round(float(se), 5),
            "samples": int(m.sum()),
            "effective_samples": round(float(n_eff), 1),
            "differentiation_bias": round(numerics, 5),
            "flights": visits,
        }
        consider(item, abs(mean) / threshold, abs(mean) > threshold and same)
    joint = [m for box, m in regions if len(box) == len(gp)] if len(gp) > 1 else []
    total = float(np.mean(r**2))
    between = sum(float(m.sum()) * float(r[m].mean()) ** 2 for m in joint) / r.size
    # Frequencies: each ordinate over its background is Exp(1) where nothing is periodic
    for f, res, x, gram in zip(flights, residual, bias, grams, strict=True):
        if gram is None:
            continue
        k = int(np.argmin(gram.pvalue))
        freq, amplitude = _sinusoid(f, res, float(gram.freqs[k]))
        _, numerics = _sinusoid(f, x, freq) if np.any(x[f.valid]) else (freq, 0.0)
        rms = amplitude / np.sqrt(2.0)
        threshold = max(smallest, PERIODIC_SHARE * level) + numerics / np.sqrt(2.0)
        item = {
            "axis": "frequency",
            "flight": f.flight_id,
            "frequency_hz": round(freq, 4),
            "text": f"periodic in time, {freq:.3g} Hz (flight {f.flight_id})",
            "mean": round(amplitude, 5),
            "size": round(rms, 5),
            "threshold": round(threshold, 5),
            "power_ratio": round(float(gram.ratio[k]), 2),
            "p_value": float(f"{gram.pvalue[k]:.3g}"),
            "share": round(rms**2 / max(float(np.mean(res[f.valid] ** 2)), 1e-300), 4),
            "differentiation_bias": round(numerics / np.sqrt(2.0), 5),
        }
        chance = np.log(max(float(gram.pvalue[k]), 1e-300)) / np.log(period_share)
        significant = gram.pvalue[k] < period_share and rms > threshold
        consider(item, min(chance, rms / threshold), significant)
    found.sort(key=lambda item: -item["size"])
    return Findings(found, closest, level, tests, round(between / max(total, 1e-300), 4))
