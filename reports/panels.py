"""What a flight's panels show, whoever draws them (Bokeh in the HTML, matplotlib in the
PDF): per run (the recorded flight and its supervised re-runs) the decimated series, the
stretches where the safe control ``u*`` acted, the contractions, and every exit and
collision with its cause; and the safe set's section for the phase portrait.

Display decimation keeps, per bucket of consecutive samples, the first sample and the
least and greatest of every drawn column, and every sample an event, a contraction or a
switch of the safe control falls on: a one-tick exit survives any decimation.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import contourpy
import numpy as np
import polars as pl

from ..kernels.safeset import SafeSet
from ..systems import System
from .figures import constraint_interval, section_point

#: The runs of a flight, in drawing order.
RUNS = ("recorded", "standard", "validated")
#: Per run: colour, line dash and width, the same in every renderer (colour-blind safe
#: Okabe-Ito colours; the dashes tell the runs apart in grey print too).
STYLE: dict[str, tuple[str, str, float]] = {
    "recorded": ("#555555", "dotted", 1.6),
    "standard": ("#D55E00", "dashed", 1.8),
    "validated": ("#0072B2", "solid", 1.5),
}
#: Display samples per drawn series (before the forced ones are added).
MOST_SAMPLES = 1500


def decimate(
    columns: Sequence[np.ndarray], most: int = MOST_SAMPLES, keep: np.ndarray | None = None
) -> np.ndarray:
    """Sorted indices of the samples of the (N,) ``columns`` to draw: every one when
    N <= ``most``, else per bucket (``most // 2`` of them, about one per pixel of a wide
    panel) the first sample and the argmin and argmax of every column (NaN ignored),
    plus ``keep``."""
    n = len(columns[0])
    if n <= most:
        return np.arange(n)
    buckets = max(1, most // 2)
    edges = np.linspace(0, n, buckets + 1).astype(np.int64)
    bucket = np.repeat(np.arange(buckets), np.diff(edges))
    picked = [edges[:-1], np.array([n - 1])]
    for y in columns:
        y = np.asarray(y, dtype=np.float64)
        for fill, first in ((np.inf, True), (-np.inf, False)):
            order = np.lexsort((np.where(np.isnan(y), fill, y), bucket))
            ends = np.searchsorted(
                bucket[order], np.arange(buckets), side="left" if first else "right"
            )
            picked.append(order[ends if first else ends - 1])
    if keep is not None and keep.size:
        picked.append(keep.astype(np.int64))
    return np.unique(np.concatenate(picked))


def intervals(t: np.ndarray, mask: np.ndarray) -> list[tuple[float, float]]:
    """The time intervals [s] where ``mask`` (N,) holds, each to the next sample."""
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        return []
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [(float(t[a]), float(t[min(b, len(t) - 1)])) for a, b in zip(starts, ends, strict=True)]


@dataclass
class Run:
    """One run of a flight for display: the decimated table (``t``, the states, the
    controls, and for a supervised run ``V``, ``V_L``, ``<u>_desired``, ``d_meas_<c>``,
    ``D_lo_<c>``, ``D_hi_<c>``, as present), the ``u*`` stretches [s], the contraction
    times [s] and the events (exits and collisions: ``t``, ``kind``, ``cause``,
    ``depth``, ``detail``, and ``value``, the tracked state at ``t``)."""

    kind: str
    data: pl.DataFrame
    safe: list[tuple[float, float]] = field(default_factory=list)
    raised: np.ndarray = field(default_factory=lambda: np.zeros(0))
    events: list[dict[str, Any]] = field(default_factory=list)

    @property
    def supervised(self) -> bool:
        """Whether a supervisor decided this run (it has a value function trace)."""
        return "V" in self.data.columns


@dataclass
class Section:
    """The phase portrait's backdrop: the safe set's boundary {V = 0} on the 2-D section
    of states ``names`` (the others at ``fixed``), as closed or open polylines."""

    names: tuple[str, str]
    fixed: dict[str, float]
    lines: list[np.ndarray]  # each (M, 2)
    extent: tuple[float, float, float, float]  # xmin, xmax, ymin, ymax


@dataclass
class FlightPanels:
    """Everything drawn for one flight: its runs, the tracked state and K's interval on
    it, the learned channels, the control bounds and the safe set's section."""

    flight_id: str
    name: str
    omega: int
    tracked: str
    K: tuple[float, float] | None
    controls: tuple[str, ...]
    u_bounds: tuple[float, float]
    channels: tuple[str, ...]
    runs: dict[str, Run]
    section: Section | None
    verdicts: dict[str, str]
    plane: tuple[str, str] = ("", "")  # the phase portrait's states

    @property
    def span(self) -> tuple[float, float]:
        """The time axis [s] every panel shares: the runs' first to last sample."""
        t = [r.data["t"] for r in self.runs.values() if r.data.height]
        return (float(min(x.min() for x in t)), float(max(x.max() for x in t)))


def _columns(system: System, kind: str, trace: pl.DataFrame) -> list[str]:
    """The columns of run ``kind``'s trace that a panel draws: the reference from the
    recorded and the validated run only, the disturbance and its bound from the validated
    run only."""
    names = [system.tracked or system.state_names[0], *system.state_names[:2]]
    names += [*system.control_names, "V", "V_L"]
    names += [f"{u}_desired" for u in system.control_names]
    if kind != "standard":
        names.append("ref")
    if kind == "validated":
        for c in system.learned_channels:
            names += [f"d_meas_{c}", f"D_lo_{c}", f"D_hi_{c}"]
    return list(dict.fromkeys(n for n in names if n in trace.columns))


def run_panels(
    system: System, kind: str, trace: pl.DataFrame, metrics: Mapping[str, Any], most: int
) -> Run:
    """One run's display data from its tick (or log) ``trace`` and its ``metrics``."""
    t = trace["t"].to_numpy()
    tracked = system.tracked or system.state_names[0]
    events = [dict(e) for e in metrics.get("events", [])]
    ticks = np.clip(np.searchsorted(t, [e["t"] for e in events]), 0, max(len(t) - 1, 0))
    forced = [ticks.astype(np.int64)]
    raised = np.zeros(0)
    if "raised" in trace.columns:
        up = trace["raised"].to_numpy().astype(bool)
        raised = t[up]
        forced.append(np.flatnonzero(up))
    safe: list[tuple[float, float]] = []
    if "safe" in trace.columns:
        on = trace["safe"].to_numpy().astype(bool)
        safe = intervals(t, on)
        forced.append(np.flatnonzero(np.diff(on.astype(np.int8))) + np.array([[0], [1]]))
    names = _columns(system, kind, trace)
    keep = np.concatenate([f.ravel() for f in forced]) if forced else None
    idx = decimate([trace[n].to_numpy() for n in names], most, keep)
    idx = idx[idx < len(t)]
    data = trace.select(["t", *names])[idx].with_columns(pl.col(pl.Float64).cast(pl.Float32))
    x = trace[tracked].to_numpy()
    for e, k in zip(events, ticks, strict=True):
        e["value"] = float(x[k]) if len(x) else float("nan")
    return Run(kind, data, safe, raised, events)


def section(system: System, safe: SafeSet, resolution: int = 161) -> Section:
    """The boundary of ``safe`` on the section of the first two states."""
    dims = (0, 1)
    fixed = section_point(system, safe, dims)
    xa, xb, V = safe.slice2d(dims, fixed, resolution=resolution)
    gen = contourpy.contour_generator(xa, xb, V.T)
    names = safe.grid.names
    return Section(
        (names[0], names[1]),
        {names[i]: float(v) for i, v in fixed.items()},
        [np.asarray(line) for line in gen.lines(0.0)],
        (float(xa[0]), float(xa[-1]), float(xb[0]), float(xb[-1])),
    )


def flight_panels(
    system: System,
    flight: Any,
    safe: SafeSet | None = None,
    most: int = MOST_SAMPLES,
) -> FlightPanels:
    """The panels of one audited ``flight`` (:class:`reachaudit.audit.FlightAudit`),
    over the section of the safe set it was replayed under."""
    runs = {
        k: run_panels(system, k, flight.traces[k], flight.metrics.get(k, {}), most)
        for k in RUNS
        if k in flight.traces
    }
    return FlightPanels(
        flight.flight_id,
        flight.name,
        flight.omega,
        system.tracked or system.state_names[0],
        constraint_interval(system),
        tuple(system.control_names),
        (float(np.min(system.u_min)), float(np.max(system.u_max))),
        tuple(system.learned_channels),
        runs,
        None if safe is None else section(system, safe),
        dict(flight.verdicts),
        (system.state_names[0], system.state_names[1]),
    )
