"""The effect library of the gap diagnosis: every effect of a system file as a candidate.

A candidate is the system's ``[effects.NAME]`` table (EFFECTS.md vocabulary): its channel,
its scalar parameters with physical bounds, and its compiled value function. What the
diagnoser compares with a residual is the candidate's **feature**: the effect's value
along the logged samples, put through the same smoothing kernel ``L`` as the residual's
model terms (``d = L(xdot) - L(h + g u)``, so an effect ``e`` shows up as ``L(e)``), with
delayed controls taken from the logged command. Registering an effect is adding a table
to the system file; nothing here names an effect.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import polars as pl

from ..systems import Effect, System
from . import derivatives
from .residuals import projection


def signal_matrix(system: System, table: pl.DataFrame, absent: float = np.nan) -> np.ndarray:
    """The system's signals (N, s) from a flight's table: a logged column by its name, a
    name ending in 0 as the take-off value of the signal without it (``v0``: the first
    ``v``), ``absent`` where the log has neither (a logged gap stays NaN)."""
    sig = np.full((table.height, len(system.signal_names)), absent)
    for j, name in enumerate(system.signal_names):
        if name in table.columns:
            sig[:, j] = table[name].cast(pl.Float64).fill_null(np.nan).to_numpy()
        elif name.endswith("0") and name[:-1] in table.columns:
            first = table[name[:-1]].drop_nulls().drop_nans()
            sig[:, j] = float(first[0]) if len(first) else np.nan
    return sig


@dataclass(frozen=True)
class FlightData:
    """The valid and invalid samples of one ingested flight, per segment, for features.

    ``t`` (N,), states ``X`` (N, n), controls ``U`` (N, m), signals ``SIG`` (N, s),
    residuals ``D`` (N, k), ``valid`` (N,), ``segment`` (N,) ids and the smoothing
    ``sigma`` (in samples) of each segment, sample period ``dt``, and ``B`` (N, k) the
    residuals' differentiation bias (:func:`~reachaudit.pipeline.residuals.
    differentiation_bias`; zero where the log measures every state); ``command_clock``
    whose clock stamps the commands: ``header`` (the sender's stamps) or ``log`` (the
    recorder's receive times, for any command without a header).
    """

    flight_id: str
    t: np.ndarray
    X: np.ndarray
    U: np.ndarray
    SIG: np.ndarray
    D: np.ndarray
    valid: np.ndarray
    segment: np.ndarray
    sigma: dict[int, float]
    dt: float
    B: np.ndarray | None = None
    command_clock: str = "log"

    @classmethod
    def from_tables(
        cls,
        system: System,
        flight_id: str,
        residuals: pl.DataFrame,
        signals: pl.DataFrame,
        report: dict,
    ) -> FlightData:
        """From ``residuals.parquet``, ``signals.parquet`` and the flight's ingest report."""
        table = (
            residuals.join(
                signals.select(["t", *[c for c in system.signal_names if c in signals.columns]]),
                on="t",
                how="left",
            )
            if system.signal_names
            else residuals
        )
        sig = signal_matrix(system, table, absent=0.0)
        D = np.column_stack(
            [
                table[f"d_{c}"].fill_null(np.nan).to_numpy()
                if f"d_{c}" in table.columns
                else np.full(table.height, np.nan)
                for c in system.channel_names
            ]
        )
        B = np.column_stack(
            [
                table[f"bias_{c}"].fill_null(0.0).to_numpy()
                if f"bias_{c}" in table.columns
                else np.zeros(table.height)
                for c in system.channel_names
            ]
        )
        rate = float(report.get("rate_hz", 100.0))
        sigma = {
            int(s["segment"]): float(s["filter_sigma_s"]) * rate
            for s in report.get("segments", [])
            if "filter_sigma_s" in s
        }
        clocks = {report.get("variables", {}).get(u, {}).get("time_source", "log")
                  for u in system.control_names}  # fmt: skip
        valid = table["valid"].to_numpy().astype(bool) & np.isfinite(D).all(axis=1)
        valid &= np.isfinite(sig).all(axis=1) if sig.size else valid
        return cls(
            flight_id,
            table["t"].to_numpy(),
            table.select(system.state_names).to_numpy().astype(np.float64),
            table.select(system.control_names).to_numpy().astype(np.float64),
            np.nan_to_num(sig),
            np.nan_to_num(D),
            valid,
            table["segment"].to_numpy()
            if "segment" in table.columns
            else np.zeros(table.height, int),
            sigma,
            1.0 / rate,
            np.nan_to_num(B),
            "header" if clocks == {"header"} else "log",
        )

    @cached_property
    def segments(self) -> tuple[tuple[int, slice | np.ndarray], ...]:
        """(id, rows) of each segment in id order: a slice where its samples are
        contiguous, else their indices (found once: the fit smooths hundreds of times)."""
        out = []
        for s in np.unique(self.segment):
            rows = np.flatnonzero(self.segment == s)
            contiguous = rows[-1] - rows[0] + 1 == len(rows)
            out.append((int(s), slice(int(rows[0]), int(rows[-1]) + 1) if contiguous else rows))
        return tuple(out)

    def smooth(self, value: np.ndarray) -> np.ndarray:
        """``value`` (N,) through the residual's kernel ``L``, segment by segment."""
        out = np.empty_like(value)
        for s, rows in self.segments:
            sigma = self.sigma.get(s)
            out[rows] = (
                value[rows] if not sigma else derivatives.filt(value[rows], sigma, self.dt, 0)
            )
        return out


@dataclass(frozen=True)
class Candidate:
    """One effect as the diagnoser sees it."""

    effect: Effect

    @property
    def name(self) -> str:
        """The vocabulary name."""
        return self.effect.name

    @property
    def channel(self) -> str:
        """The disturbance channel it acts on."""
        return self.effect.channel_name

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Physical lower and upper bounds of its parameters."""
        p = self.effect.params
        return np.array([q.lo for q in p]), np.array([q.hi for q in p])

    @property
    def param_names(self) -> tuple[str, ...]:
        """Its parameters, in order."""
        return tuple(q.name for q in self.effect.params)

    def defaults(self) -> np.ndarray:
        """The vocabulary's default parameters."""
        return self.effect.defaults()

    def raw(self, data: FlightData, p: np.ndarray) -> np.ndarray:
        """The effect's value (N,) at every sample with parameters ``p``, unsmoothed."""
        ulag = data.U
        if self.effect.delay_param is not None:
            tau = float(p[self.param_names.index(self.effect.delay_param)])
            ulag = np.empty_like(data.U)
            for _, rows in data.segments:
                for j in range(data.U.shape[1]):
                    # the command held over each sample (ZOH), looked up tau earlier
                    ulag[rows, j] = np.interp(data.t[rows] - tau, data.t[rows], data.U[rows, j])
        return self.effect.batch(
            np.ascontiguousarray(data.X),
            np.ascontiguousarray(data.U),
            np.ascontiguousarray(ulag),
            np.ascontiguousarray(data.SIG),
            np.asarray(p, dtype=np.float64),
        )

    def feature(self, data: FlightData, p: np.ndarray) -> np.ndarray:
        """``L(effect)``: the value smoothed segment by segment like the residual."""
        return data.smooth(self.raw(data, p))


def candidates(system: System) -> list[Candidate]:
    """Every effect of the system file, in the file's order."""
    return [Candidate(e) for e in system.effects.values()]


@dataclass(frozen=True)
class TimingShift:
    """A nuisance, not an effect: the logged command off in time by ``shift`` [s] against
    the states (a sample of transport latency, a clock offset). Its feature on a channel
    is what the mistimed command puts into the residual there,
    ``L(pinv(G_d) g(x) (u(t - shift) - u(t)))``; the diagnoser fits it before any effect,
    so that a timing error is not taken for actuator lag or delay."""

    system: System
    channel: str
    limit: float = 0.03
    # each flight's gain (it depends on the states only), with the flight kept alive so
    # that its id is not reused: the fit evaluates the feature hundreds of times
    _gains: dict[int, tuple[FlightData, np.ndarray]] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )

    name = "timing_shift"
    param_names = ("shift",)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The shift's range [s]."""
        return np.array([-self.limit]), np.array([self.limit])

    def defaults(self) -> np.ndarray:
        """No shift."""
        return np.zeros(1)

    def gain(self, data: FlightData) -> np.ndarray:
        """``pinv(G_d) g`` (N, m) on this channel: how the command enters it (the
        pseudo-inverse by :func:`~reachaudit.pipeline.residuals.projection`, unweighted);
        computed once per flight."""
        hit = self._gains.get(id(data))
        if hit is None or hit[0] is not data:
            _, g, gd = self.system.dynamics_batch(data.X)
            c = self.system.channel_index(self.channel)
            P = projection(gd, np.ones(self.system.nx))
            gain = np.einsum("nj,njm->nm", P[:, c, :], g)
            gain.flags.writeable = False  # shared by every evaluation
            hit = self._gains[id(data)] = (data, gain)
        return hit[1]

    def feature(self, data: FlightData, p: np.ndarray) -> np.ndarray:
        """The mistimed command's residual, smoothed like the residual."""
        shift = float(p[0])
        du = np.zeros_like(data.U)
        for _, rows in data.segments:
            for j in range(data.U.shape[1]):
                du[rows, j] = np.interp(data.t[rows] - shift, data.t[rows], data.U[rows, j])
        return data.smooth(np.einsum("nm,nm->n", self.gain(data), du - data.U))
