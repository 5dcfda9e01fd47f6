"""GP training batches: the paper's iterations over flights, subsampled to a budget.

Batch k holds the valid residual samples of flights 1..k (``cumulative``, the paper's
rule) or of the last ``window`` flights (``sliding``).

Neighbouring residual samples are not independent: the differentiation filter and the
turbulence correlate them over about a tenth of a second, and a GP that takes them as
independent learns too little noise and too short lengthscales (on the bundled flights,
held-out 2-sigma coverage 0.84 instead of 0.96). So each flight is first thinned in time
to its correlation lag: the first lag at which the autocorrelation of the residual,
less its 1 s moving average, falls below ``ACF_THRESHOLD``.

A batch larger than ``max_samples`` is then thinned by grid binning over the GP's input
dimensions: each occupied bin keeps an equal share, so rarely visited regions (the
floor, the ceiling) keep their few samples while the crowded cruise region is thinned.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import polars as pl

from ..core.errors import InputError

ACF_THRESHOLD = 0.2
DETREND_S = 1.0


@dataclass(frozen=True)
class Batch:
    """One GP training batch and where its samples came from."""

    index: int
    flights: tuple[str, ...]
    table: pl.DataFrame
    samples_before_thinning: int
    lags: tuple[int, ...]


def correlation_lag(table: pl.DataFrame, columns: Sequence[str], rate: float) -> int:
    """Samples between effectively independent residuals of one flight (>= 1).

    Per segment and column: the residual less its centred ``DETREND_S`` moving average,
    the first lag with autocorrelation below ``ACF_THRESHOLD``; the median over segments,
    the largest over columns.
    """
    width = max(3, round(DETREND_S * rate)) | 1
    lags = []
    for column in columns:
        per_segment = []
        for _, seg in table.group_by("segment", maintain_order=True):
            d = seg[column].to_numpy()
            d = d[np.isfinite(d)]
            if len(d) < 3 * width:
                continue
            r = (d - np.convolve(d, np.ones(width) / width, mode="same"))[width:-width]
            r = r - r.mean()
            denom = float(r @ r)
            if denom == 0:
                continue
            acf = [float(r[:-k] @ r[k:]) / denom for k in range(1, min(len(r) // 4, width))]
            below = [k for k, a in enumerate(acf, start=1) if a < ACF_THRESHOLD]
            per_segment.append(below[0] if below else len(acf))
        if per_segment:
            lags.append(int(np.median(per_segment)))
    return max(lags, default=1)


def thin_in_time(table: pl.DataFrame, lag: int) -> pl.DataFrame:
    """Every ``lag``-th sample of each segment."""
    if lag <= 1:
        return table
    return table.filter((pl.int_range(pl.len()).over("segment") % lag) == 0)


def thin_by_bins(
    table: pl.DataFrame,
    inputs: Sequence[str],
    max_samples: int,
    bins: int = 24,
    seed: int = 0,
) -> pl.DataFrame:
    """At most ``max_samples`` rows, spread evenly over a ``bins``-per-dimension grid.

    Each occupied bin keeps at most ``q`` rows, ``q`` the largest share that fits the
    budget; rows within a bin are drawn at random with ``seed`` (reproducible).
    """
    n = table.height
    if n <= max_samples:
        return table
    X = table.select(inputs).to_numpy()
    lo, hi = X.min(axis=0), X.max(axis=0)
    span = np.where(hi > lo, hi - lo, 1.0)
    cell = np.minimum(((X - lo) / span * bins).astype(np.int64), bins - 1)
    key = np.ravel_multi_index(cell.T, (bins,) * len(inputs))
    order = np.random.default_rng(seed).permutation(n)
    key_perm = key[order]
    # rank of each row within its bin, in the random order
    sort = np.argsort(key_perm, kind="stable")
    sorted_keys = key_perm[sort]
    starts = np.r_[0, np.flatnonzero(np.diff(sorted_keys)) + 1]
    counts = np.diff(np.r_[starts, n])
    rank = np.empty(n, dtype=np.int64)
    rank[sort] = np.arange(n) - np.repeat(starts, counts)
    # the largest per-bin quota q with sum(min(count, q)) <= max_samples
    lo_q, hi_q = 0, int(counts.max())
    while lo_q < hi_q:
        mid = (lo_q + hi_q + 1) // 2
        if np.minimum(counts, mid).sum() <= max_samples:
            lo_q = mid
        else:
            hi_q = mid - 1
    keep = np.sort(order[rank < max(lo_q, 1)])
    return table[keep]


@dataclass(frozen=True)
class BatchSettings:
    """How flights become GP training batches (recorded in ``ingest.json``'s
    ``batches``): ``mode`` cumulative (the paper: flights 1..k) or sliding (the last
    ``window`` flights), at most ``max_samples`` per batch after grid thinning, drawn with
    ``seed``."""

    mode: str = "cumulative"
    window: int = 3
    max_samples: int = 4000
    seed: int = 0


def make_batches(
    flights: Sequence[tuple[str, pl.DataFrame]],
    inputs: Sequence[str],
    mode: str = "cumulative",
    window: int = 3,
    max_samples: int = 4000,
    seed: int = 0,
    channels: Sequence[str] = (),
    rate: float = 100.0,
) -> list[Batch]:
    """Batches over ``flights`` (id, residual table) in flight order.

    Each flight is thinned in time to the correlation lag of its ``channels``'
    residuals (``d_<channel>`` columns; none given: no thinning in time). Only valid
    samples enter; each row keeps its ``flight`` id for provenance.
    """
    if mode not in ("cumulative", "sliding"):
        raise InputError(f"batch mode {mode!r}: use cumulative or sliding")
    columns = [f"d_{c}" for c in channels]
    lags = [correlation_lag(t, columns, rate) if columns else 1 for _, t in flights]
    valid = [
        (
            fid,
            thin_in_time(t, lag).filter(pl.col("valid")).with_columns(pl.lit(fid).alias("flight")),
        )
        for (fid, t), lag in zip(flights, lags, strict=True)
    ]
    out = []
    for k in range(1, len(valid) + 1):
        first = 0 if mode == "cumulative" else max(0, k - window)
        members = valid[first:k]
        table = pl.concat([t for _, t in members], how="diagonal_relaxed")
        thinned = thin_by_bins(table, inputs, max_samples, seed=seed + k)
        out.append(
            Batch(k, tuple(f for f, _ in members), thinned, table.height, tuple(lags[first:k]))
        )
    return out
