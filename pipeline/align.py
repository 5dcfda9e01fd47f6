"""Alignment: clean each variable's series, find gaps, resample onto a common time base.

Each series is sorted, de-duplicated and cleared of NaN and absurd values (all counted);
a gap is a step longer than ``max_gap_periods`` nominal periods. Contiguous segments are
the stretches where every required variable is present and has no gap; each segment is
resampled onto a uniform grid ``k / rate``: linear interpolation for measured signals,
zero-order hold for commands. Nothing is ever interpolated across a gap.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from .profiles import Series


@dataclass
class Clean:
    """A cleaned series: ``t`` [s from the flight's start], ``v``, and what was removed."""

    name: str
    t: np.ndarray
    v: np.ndarray
    period: float
    gaps: list[tuple[float, float]]
    hold: bool
    report: dict[str, object] = field(default_factory=dict)


def clean(
    series: Series,
    t0_ns: int,
    valid: tuple[float, float],
    max_gap_periods: float = 3.0,
    periodic: bool = False,
) -> Clean:
    """Sort, de-duplicate, drop NaN and values outside ``valid``; find gaps.

    ``periodic`` values (angles) are unwrapped after sorting so that they can be
    interpolated and differentiated.
    """
    t = (series.t_ns - t0_ns).astype(np.float64) / 1e9
    v = np.asarray(series.values, dtype=np.float64)
    report: dict[str, object] = {"topic": series.topic, "time_source": series.time_source}
    steps = np.diff(t)
    report["out_of_order"] = int(np.sum(steps < 0))
    backwards = steps < -0.5
    report["clock_jumps_backward"] = [round(float(t[i]), 6) for i in np.flatnonzero(backwards)]
    order = np.argsort(series.t_ns, kind="stable")
    t, v, t_ns = t[order], v[order], series.t_ns[order]
    dup = np.r_[False, np.diff(t_ns) == 0]
    report["duplicates"] = int(dup.sum())
    t, v = t[~dup], v[~dup]
    bad = ~np.isfinite(v)
    report["nan"] = int(bad.sum())
    absurd = np.isfinite(v) & ((v < valid[0]) | (v > valid[1]))
    report["absurd"] = int(absurd.sum())
    keep = ~(bad | absurd)
    t, v = t[keep], v[keep]
    if periodic and len(v):
        v = np.unwrap(v)
    period = float(np.median(np.diff(t))) if len(t) > 1 else float("nan")
    gaps: list[tuple[float, float]] = []
    if len(t) > 1:
        big = np.flatnonzero(np.diff(t) > max_gap_periods * period)
        gaps = [(float(t[i]), float(t[i + 1])) for i in big]
    report |= {
        "messages": len(series.t_ns),
        "kept": len(t),
        "rate_hz": round(1.0 / period, 3) if period > 0 else None,
        "gaps": [[round(a, 6), round(b, 6)] for a, b in gaps],
        "start_s": round(float(t[0]), 6) if len(t) else None,
        "end_s": round(float(t[-1]), 6) if len(t) else None,
    }
    return Clean(series.name, t, v, period, gaps, series.hold, report)


def segments(series: list[Clean], min_length: float) -> list[tuple[float, float]]:
    """Stretches where every series is present and none has a gap, at least ``min_length``."""
    if not series or any(len(s.t) < 2 for s in series):
        return []
    start = max(s.t[0] for s in series)
    end = min(s.t[-1] for s in series)
    pieces = [(start, end)] if end > start else []
    return cut(pieces, [g for s in series for g in s.gaps], min_length)


def grid(segment: tuple[float, float], rate: float) -> np.ndarray:
    """The common time base ``k / rate`` inside a segment [s]."""
    k0 = int(np.ceil(segment[0] * rate - 1e-9))
    k1 = int(np.floor(segment[1] * rate + 1e-9))
    return np.arange(k0, k1 + 1) / rate


def resample(series: Clean, t: np.ndarray) -> np.ndarray:
    """Values at ``t``: linear interpolation, or zero-order hold for commands.

    Inside the series' own gaps and outside its span the value is NaN: an optional
    signal (which does not split segments) is never bridged across a gap either.
    """
    if series.hold:
        idx = np.searchsorted(series.t, t, side="right") - 1
        out = series.v[np.clip(idx, 0, len(series.v) - 1)].astype(np.float64)
    else:
        out = np.interp(t, series.t, series.v)
    outside = (t < series.t[0]) | (t > series.t[-1])
    for a, b in series.gaps:
        outside |= (t > a) & (t < b)
    out[outside] = np.nan
    return out


def bin_average(series: Clean, t: np.ndarray, dt: float) -> np.ndarray:
    """A held command averaged exactly over each sample's bin ``[t - dt/2, t + dt/2]``.

    The plant integrates the command between samples; its steps fall between grid
    points, and the bin average keeps their timing where a point sample would move each
    step by up to half a sample.
    """
    tk, vk = series.t, series.v
    cumulative = np.r_[0.0, np.cumsum(vk[:-1] * np.diff(tk))]

    def integral(x: np.ndarray) -> np.ndarray:
        i = np.clip(np.searchsorted(tk, x, side="right") - 1, 0, len(tk) - 1)
        return cumulative[i] + vk[i] * (x - tk[i])

    return (integral(t + dt / 2) - integral(t - dt / 2)) / dt


@njit(cache=True)
def _lag_at_steps(tk: np.ndarray, vk: np.ndarray, tau: float) -> np.ndarray:
    """The first-order lag ``y' = (v - y) / tau`` of the held command ``vk`` (from times
    ``tk``) at those times, exactly, starting at rest on the first command."""
    y = np.empty(len(vk))
    y[0] = vk[0]
    for i in range(len(vk) - 1):
        a = np.exp(-(tk[i + 1] - tk[i]) / tau)
        y[i + 1] = vk[i] + (y[i] - vk[i]) * a
    return y


@njit(cache=True)
def lag_of_samples(t: np.ndarray, u: np.ndarray, tau: float) -> np.ndarray:
    """The first-order lag ``y' = (u - y) / tau`` of a smooth signal sampled at ``t``
    (linear between samples, exact for that), starting at rest on ``u[0]``: a sampled
    signal held instead would lag by half a sample more."""
    y = np.empty(len(u))
    y[0] = u[0]
    for i in range(len(u) - 1):
        h = t[i + 1] - t[i]
        a = np.exp(-h / tau)
        slope = (u[i + 1] - u[i]) / h if h > 0 else 0.0
        y[i + 1] = u[i + 1] - tau * slope + (y[i] - u[i] + tau * slope) * a
    return y


def lag(series: Clean, t: np.ndarray, tau: float) -> np.ndarray:
    """What a first-order lag with time constant ``tau`` [s] makes of a held command,
    at ``t`` (exact between the command's steps): the motors' response to a thrust
    command that the log does not record. NaN outside the command's span and gaps."""
    tk, vk = series.t, series.v
    yk = _lag_at_steps(tk, vk, float(tau))
    i = np.clip(np.searchsorted(tk, t, side="right") - 1, 0, len(tk) - 1)
    out = vk[i] + (yk[i] - vk[i]) * np.exp(-np.maximum(t - tk[i], 0.0) / tau)
    outside = (t < tk[0]) | (t > tk[-1])
    for a, b in series.gaps:
        outside |= (t > a) & (t < b)
    out[outside] = np.nan
    return out


def held_intervals(series: Clean, end: float) -> list[tuple[float, float]]:
    """Where a held 0/1 series is 1: ``[t_i, t_(i+1))`` for each message that says 1,
    the last one up to ``end`` [s], merged."""
    out: list[tuple[float, float]] = []
    stops = np.r_[series.t[1:], max(end, series.t[-1])] if len(series.t) else np.empty(0)
    for a, b, on in zip(series.t, stops, series.v, strict=True):
        if on < 0.5:
            continue
        if out and a <= out[-1][1]:
            out[-1] = (out[-1][0], float(b))
        else:
            out.append((float(a), float(b)))
    return out


def cut(pieces: list[tuple[float, float]], holes: list[tuple[float, float]],
        min_length: float) -> list[tuple[float, float]]:  # fmt: skip
    """``pieces`` less ``holes`` (both lists of [a, b] in s), keeping pieces of at least
    ``min_length``."""
    for h0, h1 in sorted(holes):
        nxt = []
        for a, b in pieces:
            if h1 <= a or h0 >= b:
                nxt.append((a, b))
                continue
            if h0 > a:
                nxt.append((a, h0))
            if h1 < b:
                nxt.append((h1, b))
        pieces = nxt
    return [(a, b) for a, b in pieces if b - a >= min_length]
