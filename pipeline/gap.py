"""Sim-to-real gap diagnosis: where the nominal model fails, which effect explains it.

Per disturbance channel, on the valid residual samples of every ingested flight:

* **where**: every bin along the states, commands, signals, effect shapes and time, and
  every frequency of the residual, tested against its error and the pipeline's own
  differentiation error (:mod:`.significance`), judged once the log's command timing is
  corrected (always, selected or not); and the stretches of time where the
  online-validation margin would fall below ``lambda_L`` under the prior D0;
* **which**: forward selection over the effect library (:mod:`.effects`), each
  candidate's parameters fitted by bounded least squares on the training flights and
  judged by its error on the **held-out** flight (leave one flight out; a single flight
  is cut into four time blocks). A candidate enters if it lowers the pooled held-out
  mean squared residual by 5% of what is left and 2% of the nominal model's, and in
  every fold; candidates that
  fit the data as well as a selected one are reported as indistinguishable from it;
  a candidate whose feature barely varies over these flights is "not excited";
* **how far it shrinks**: held-out RMS before and after, the explained fraction, and
  whether a significant gap remains once the selected effects are in the model.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import polars as pl
import scipy.optimize

from ..core.errors import InputError
from ..core.executors import Executor, SerialExecutor, every_value, run_stage
from ..core.progress import Reporter
from ..systems import System
from .effects import Candidate, FlightData, TimingShift, candidates
from .ingest import IngestResult
from .significance import Findings, judge, sinusoids

#: A fitted effect parameter within this fraction of its range from a bound is at it.
AT_BOUND = 1e-3


@dataclass(frozen=True)
class SelectionSettings:
    """The thresholds of the effect selection and of the gap test; recorded whole in
    ``gap.json`` (``settings``) and ``validation.json``."""

    #: a candidate must lower the pooled held-out MSE by this fraction ...
    min_gain: float = 0.05
    #: ... and by this fraction of the nominal model's held-out MSE: an effect must
    #: explain a share of the gap, not a sliver of what the effects before it left
    min_share: float = 0.02
    #: held-out MSE within this fraction of a selected model's: indistinguishable
    tie: float = 0.02
    #: an actuator delay whose held-out MSE is within this fraction of the command's
    #: logging offset's is a second reading of the same log
    ambiguous: float = 0.05
    #: effects that take less than this share of the gap above the floor, a significant
    #: gap remaining, are partial fits, not its cause
    partial: float = 0.5
    #: a leftover bin mean counts as unexplained above this fraction of the nominal RMS
    remaining: float = 0.2
    #: bins need this many effective samples to be judged
    min_effective: float = 5.0
    #: a bin's own error sums the correlation of its samples out to this many lags
    local_lags: int = 8
    #: joint bins over the GP inputs, and bins along each input alone
    cells: int = 64
    marginal: int = 16
    #: two-sided level of the gap test over all bins of a channel (Bonferroni)
    alpha: float = 0.05

    def as_dict(self) -> dict[str, float]:
        """JSON-able form."""
        return dict(self.__dict__)


def load_flights(system: System, ingested: IngestResult) -> list[FlightData]:
    """Every ingested flight with residuals, in flight order (its signals table read
    from the ingest folder)."""
    out = []
    for f in ingested.flights:
        if f.residuals is not None:
            signals = pl.read_parquet(f.folder / "signals.parquet")
            out.append(FlightData.from_tables(system, f.flight_id, f.residuals, signals, f.report))
    return out


class Featured(Protocol):
    """Anything with a feature along a flight: a candidate effect, a timing shift."""

    def feature(self, data: FlightData, p: np.ndarray) -> np.ndarray: ...


def prediction(model: Sequence[Featured], params: list[np.ndarray], data: FlightData) -> np.ndarray:
    """The features of ``model`` with ``params`` summed along the flight (N,)."""
    out = np.zeros(len(data.t))
    for cand, p in zip(model, params, strict=True):
        out += cand.feature(data, p)
    return out


class _KeptFeatures:
    """A candidate whose last few features per flight are kept by their parameters' bytes:
    a finite-difference column of a fit moves one candidate's parameters, and the other
    candidates' features are the ones just computed."""

    def __init__(self, candidate: Featured, keep: int = 4) -> None:
        self.candidate, self.keep = candidate, keep
        self._kept: dict[int, dict[bytes, np.ndarray]] = {}

    def feature(self, data: FlightData, p: np.ndarray) -> np.ndarray:
        """The candidate's feature on ``data`` (N,), computed once per parameter value."""
        mine = self._kept.setdefault(id(data), {})
        key = p.tobytes()
        if key not in mine:
            if len(mine) >= self.keep:
                del mine[next(iter(mine))]
            mine[key] = self.candidate.feature(data, p)
        return mine[key]


def fit(
    model: list[Candidate], flights: list[FlightData], channel: int, rows: list[np.ndarray]
) -> list[np.ndarray]:
    """Bounded least-squares parameters of ``model`` on the samples ``rows`` of each flight."""
    if not model:
        return []
    sizes = [len(c.param_names) for c in model]
    lo = np.concatenate([c.bounds[0] for c in model])
    hi = np.concatenate([c.bounds[1] for c in model])
    x0 = np.clip(np.concatenate([c.defaults() for c in model]), lo, hi)

    def split(x: np.ndarray) -> list[np.ndarray]:
        return np.split(x, np.cumsum(sizes)[:-1])

    kept = [_KeptFeatures(c) for c in model]

    def residual(x: np.ndarray) -> np.ndarray:
        ps = split(x)
        return np.concatenate(
            [
                (f.D[:, channel] - prediction(kept, ps, f))[r]
                for f, r in zip(flights, rows, strict=True)
            ]
        )

    scale = np.maximum(hi - lo, 1e-9)
    sol = scipy.optimize.least_squares(
        residual, x0, bounds=(lo, hi), x_scale=scale, diff_step=1e-4, max_nfev=200
    )
    return split(sol.x)


def _folds(flights: list[FlightData]) -> list[tuple[list[np.ndarray], list[np.ndarray]]]:
    """(train rows, test rows) per flight of each fold: leave one flight out, or four
    time blocks of a single flight."""
    valid = [f.valid for f in flights]
    if len(flights) >= 2:
        return [
            (
                [v if j != i else np.zeros_like(v) for j, v in enumerate(valid)],
                [v if j == i else np.zeros_like(v) for j, v in enumerate(valid)],
            )
            for i in range(len(flights))
        ]
    (v,) = valid
    block = np.minimum((np.arange(len(v)) * 4) // max(len(v), 1), 3)
    return [([v & (block != b)], [v & (block == b)]) for b in range(4)]


def heldout(
    model: list[Candidate], flights: list[FlightData], channel: int
) -> tuple[float, np.ndarray, list[list[np.ndarray]]]:
    """Pooled held-out MSE, per-fold MSE and the parameters fitted in each fold."""
    sq, n, per_fold, params = 0.0, 0, [], []
    for train, test in _folds(flights):
        ps = fit(model, flights, channel, train)
        err = np.concatenate(
            [
                (f.D[:, channel] - prediction(model, ps, f))[r]
                for f, r in zip(flights, test, strict=True)
            ]
        )
        sq += float(np.sum(err**2))
        n += err.size
        per_fold.append(float(np.mean(err**2)) if err.size else np.nan)
        params.append(ps)
    return sq / max(n, 1), np.asarray(per_fold), params


def _excited(cand: Candidate, flights: list[FlightData], noise: float) -> tuple[bool, float]:
    """Whether these flights let the effect be judged: at either end of its physical
    range its feature must *vary* by more than half the residual noise (its standard
    deviation over the valid samples); a feature that is constant by construction (a
    bias) is judged by its size instead. A ground effect never flown near the ground is
    a near-constant offset, which cannot be told from a bias."""
    lo, hi = cand.bounds
    spread = 0.0
    for p in (lo, hi):
        values = np.concatenate([cand.feature(f, p)[f.valid] for f in flights])
        if values.size == 0:
            continue
        size = float(np.sqrt(np.mean(values**2)))
        varies = float(values.std())
        constant = varies <= 1e-9 * max(size, 1e-300)
        spread = max(spread, size if constant else varies)
    return spread > 0.5 * noise, spread


def noise_level(flights: list[FlightData], channel: int) -> float:
    """The residual's sample-to-sample noise (robust spread of differences / sqrt 2),
    the floor below which nothing is resolvable."""
    steps = np.concatenate([np.diff(f.D[f.valid, channel]) for f in flights])
    if steps.size < 10:
        return 0.0
    return float(1.4826 * np.median(np.abs(steps - np.median(steps))) / np.sqrt(2.0))


def time_segments(
    system: System, flights: list[FlightData], channel: int, min_s: float = 0.2
) -> list[dict[str, Any]]:
    """Stretches of at least ``min_s`` where the residual's reliability margin in the prior
    box of its channel is at or below ``lambda_L`` (the validated supervisor would contract)."""
    lo, hi = system.d_prior_lo[channel], system.d_prior_hi[channel]
    if hi <= lo:
        return []
    out = []
    for f in flights:
        d = f.D[:, channel]
        margin = np.minimum(d - lo, hi - d) / (0.5 * (hi - lo))
        low = (margin <= system.lambda_L) & f.valid
        edges = np.diff(np.concatenate([[0], low.astype(np.int8), [0]]))
        for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True):
            if f.t[b - 1] - f.t[a] >= min_s:
                out.append(
                    {
                        "channel": system.channel_names[channel],
                        "flight": f.flight_id,
                        "t": [round(float(f.t[a]), 3), round(float(f.t[b - 1]), 3)],
                        "min_margin": round(float(margin[a:b].min()), 3),
                    }
                )
    return out


class EffectSelector:
    """Forward selection of one channel's effects, in the shape of scikit-learn's
    ``SequentialFeatureSelector``: the library and settings in the constructor, then
    :meth:`fit` on flights; ``selected_`` (the chosen candidates), ``params_`` (their
    fitted parameter vectors), ``timing_shift_`` [s] (the command's logging offset, or
    None), :meth:`predict` and :meth:`to_json` (the channel's entry of ``gap.json``)."""

    def __init__(
        self,
        system: System,
        channel: str,
        library: list[Candidate] | None = None,
        settings: SelectionSettings = SelectionSettings(),
    ) -> None:
        self.system = system
        self.channel = channel
        self.library = [k for k in (library or candidates(system)) if k.channel == channel]
        self.settings = settings

    def fit(self, flights: list[FlightData]) -> EffectSelector:
        """Select and fit the effects on ``flights``; every candidate's held-out numbers
        and the significant regions before and after go into :meth:`to_json`."""
        s, c, pool = self.settings, self.system.channel_index(self.channel), self.library
        noise = noise_level(flights, c)
        base, base_folds, _ = heldout([], flights, c)
        report: dict[str, dict[str, Any]] = {}
        excited = {}
        for cand in pool:
            ok, rms = _excited(cand, flights, noise)
            excited[cand.name] = ok
            err, folds, params = heldout([cand], flights, c) if ok else (np.nan, None, None)
            report[cand.name] = {
                "name": cand.name,
                "channel": self.channel,
                "excited": ok,
                "feature_spread_at_bounds": round(rms, 5),
                "heldout_rms_alone": None if not ok else round(float(np.sqrt(err)), 5),
            }
        # the command's timing first: a shift that explains the residual is a logging fault
        nuisance: list[Any] = []
        timing = TimingShift(self.system, self.channel)
        timed = bool(np.any(timing.gain(flights[0]) != 0))  # the command enters this channel
        nominal = base
        if timed:
            err, folds, _ = heldout([timing], flights, c)
            # a delay clearly better than any shift in the timing's range is the robot's
            delays = [report[k.name]["heldout_rms_alone"] for k in pool if k.effect.delay_param]
            beaten = any(d is not None and d**2 < (1 - s.min_gain) * err for d in delays)
            if err < (1 - s.min_gain) * base and np.all(folds < base_folds) and not beaten:
                nuisance = [timing]
                base, base_folds = err, folds
        # A command that reaches the plant late reads, from a log, exactly like one logged
        # late, where the delay is inside the timing's range: both readings are kept.
        self.timing_readings_ = (
            self._readings(flights, nuisance, base, report) if nuisance else None
        )
        # Then a disturbance periodic in time (a gust): no effect of a robot's model is a
        # function of time, but one that correlates with the flight's response to it would
        # be fitted to it. Where the residual holds a significant periodic component that
        # explains more than any one effect does, the effects are selected on what it
        # leaves; it is judged with the rest of the gap (it stays in the residual judged).
        judged = [timing] if timed else []
        shift = fit(judged, flights, c, [f.valid for f in flights])
        timed_residual = [f.D[:, c] - prediction(judged, shift, f) for f in flights]
        before = self._judge(flights, timed_residual)
        work, timing_corrected = flights, base
        stripped, self.periodic_ = self._periodic(flights, before, timed_residual, report, excited)
        if stripped is not None:
            work = stripped
            base, base_folds, _ = heldout(nuisance, work, c)
        selected: list[Any] = list(nuisance)
        current, current_folds = base, base_folds
        while True:
            trials = []
            for cand in pool:
                if cand in selected or not excited[cand.name]:
                    continue
                err, folds, _ = heldout([*selected, cand], work, c)
                trials.append((err, folds, cand))
            if not trials:
                break
            err, folds, cand = min(trials, key=lambda x: x[0])
            needed = max(s.min_gain * current, s.min_share * nominal)
            if not (err < current - needed and np.all(folds < current_folds)):
                break
            ties = [k.name for e, _, k in trials if k is not cand and e <= err * (1 + s.tie)]
            selected.append(cand)
            report[cand.name]["tied_with"] = ties
            current, current_folds = err, folds
        # A delay beyond the timing's range takes the effect's place: the timing fitted
        # first at its bound is then dropped if the model does as well without it
        if nuisance and any(k.effect.delay_param for k in selected if k not in nuisance):
            bare = [k for k in selected if k not in nuisance]
            err, folds, _ = heldout(bare, work, c)
            if err <= (1 + s.tie) * current:
                selected, nuisance, current, current_folds = bare, [], err, folds
                self.timing_readings_ = None
        if work is not flights:  # the final figures on the residual as logged
            current, current_folds, _ = heldout(selected, flights, c)
        all_rows = [f.valid for f in flights]
        params = fit(selected, work, c, all_rows)
        self.timing_shift_ = None
        for cand, p in zip(selected, params, strict=True):
            if cand in nuisance:
                self.timing_shift_ = round(float(p[0]), 5)
                continue
            # a parameter the feature does not depend on (a battery's decay, when the
            # residual is a function of the logged voltage) cannot be estimated from it
            lo, hi = cand.bounds
            fixed = np.allclose(cand.feature(flights[0], lo), cand.feature(flights[0], hi))
            report[cand.name]["identifiable"] = not fixed
            report[cand.name]["params"] = (
                {}
                if fixed
                else {n: round(float(v), 5) for n, v in zip(cand.param_names, p, strict=True)}
            )
            span = hi - lo
            report[cand.name]["at_bound"] = [] if fixed else [
                n for n, v, a, b, w in zip(cand.param_names, p, lo, hi, span, strict=True)
                if np.isfinite(w) and min(v - a, b - v) <= AT_BOUND * w
            ]  # fmt: skip
            alone, _, _ = heldout([k for k in selected if k is not cand], work, c)
            report[cand.name]["heldout_rms_without_it"] = round(float(np.sqrt(alone)), 5)
        self.selected_ = [k for k in selected if k not in nuisance]
        self.params_ = [p for k, p in zip(selected, params, strict=True) if k not in nuisance]
        # Gaps are judged once the log's command timing is corrected, whether or not the
        # correction earned a place in the model: a header-less command is stamped when it
        # is received, a millisecond or two late, and where the turbulence dominates the
        # error a timing error too small to select still leaves significant bins (where
        # the command changes fast). A timing offset is the recorder's, not the robot's.
        model = [*judged, *self.selected_]
        p = params if model == selected else fit(model, work, c, all_rows)
        # what is left counts if it is systematic and a fifth of the gap there was at first
        smallest = s.remaining * float(np.sqrt(nominal))
        after = self._judge(flights, [f.D[:, c] - prediction(model, p, f) for f in flights],
                            smallest)  # fmt: skip
        # Effects that take under half of the gap (what lies above the floor) while a
        # significant gap remains are not named as its cause: a gap of a shape no library
        # effect has still projects a share onto some of them
        self.partial_ = None
        gap = nominal - after.floor**2
        if self.selected_ and after.significant and gap > 0:
            share = (nominal - current) / gap
            if share < s.partial:
                self.partial_ = {
                    "effects": [k.name for k in self.selected_],
                    "share_of_gap": round(float(share), 3),
                    "heldout_rms_with_them": round(float(np.sqrt(current)), 5),
                    "params": {k.name: report[k.name]["params"] for k in self.selected_},
                    "at_bound": {k.name: report[k.name]["at_bound"] for k in self.selected_
                                 if report[k.name].get("at_bound")},
                }  # fmt: skip
                self.selected_, self.params_ = [], []
                current = timing_corrected
        groups = []
        for cand in self.selected_:
            group = [cand.name, *report[cand.name].get("tied_with", [])]
            if len(group) > 1:
                groups.append(sorted(group))
        self.report_ = {
            "selected": [k.name for k in self.selected_],
            "params": {k.name: report[k.name]["params"] for k in self.selected_},
            "effects": report,
            "timing_shift_s": self.timing_shift_,
            "periodic": self.periodic_,
            "timing_or_delay": self.timing_readings_,
            "partial": self.partial_,
            "at_bound": {
                k.name: report[k.name]["at_bound"]
                for k in self.selected_
                if report[k.name].get("at_bound")
            },
            "heldout_rms_nominal": round(float(np.sqrt(nominal)), 5),
            "heldout_rms_timing_corrected": round(float(np.sqrt(timing_corrected)), 5),
            "heldout_rms_final": round(float(np.sqrt(current)), 5),
            "explained_fraction": round(1.0 - current / nominal, 4) if nominal > 0 else 0.0,
            "noise_level": round(noise, 5),
            "floor": round(after.floor, 5),
            "tests": before.tests,
            # an effect selected on flights it was not fitted to is itself the evidence
            "significant_gap": bool(before.significant or self.selected_ or self.partial_),
            "unexplained_significant": bool(after.significant),
            "indistinguishable": groups,
            "where": before.significant,
            "where_after": after.significant,
            "closest": before.closest,
            "closest_after": after.closest,
            "state_share": before.state_share,
            "state_share_after": after.state_share,
            "time_segments": time_segments(self.system, flights, c),
        }
        self.report_["reason"] = reason(self.channel, self.report_)
        return self

    def _readings(
        self,
        flights: list[FlightData],
        nuisance: list[Any],
        base: float,
        report: dict[str, dict[str, Any]],
    ) -> dict[str, Any] | None:
        """The timing's reading and every delay effect that fits within ``ambiguous`` of
        its held-out MSE ``base`` (None when no delay does), and the command's clock."""
        s, c = self.settings, self.system.channel_index(self.channel)
        rows = [f.valid for f in flights]
        delays = []
        for cand in self.library:
            alone = report[cand.name]["heldout_rms_alone"]
            if cand.effect.delay_param is None or alone is None:
                continue
            if abs(alone**2 - base) <= s.ambiguous * base:
                (p,) = fit([cand], flights, c, rows)
                tau = float(p[cand.param_names.index(cand.effect.delay_param)])
                delays.append({"effect": cand.name, "delay_s": round(tau, 5),
                               "heldout_rms": alone})  # fmt: skip
        if not delays:
            return None
        (p,) = fit(nuisance, flights, c, rows)
        clock = {f.command_clock for f in flights}
        return {
            "command_clock": "header" if clock == {"header"} else "log",
            "logging_offset_s": round(float(p[0]), 5),
            "heldout_rms": round(float(np.sqrt(base)), 5),
            "delays": delays,
        }

    def _periodic(
        self,
        flights: list[FlightData],
        before: Findings,
        residual: list[np.ndarray],
        report: dict[str, dict[str, Any]],
        excited: dict[str, bool],
    ) -> tuple[list[FlightData] | None, dict[str, Any] | None]:
        """(the flights less the largest significant periodic component of ``residual``,
        its figures), where that component explains more than any one excited effect does
        alone (in-sample against held-out); (None, None) otherwise."""
        c = self.system.channel_index(self.channel)
        periodic = [x for x in before.significant if x["axis"] == "frequency"]
        if not periodic:
            return None, None
        top = max(periodic, key=lambda x: x["size"])
        waves = sinusoids(flights, residual, top["frequency_hz"])
        pairs = zip(flights, residual, waves, strict=True)
        left = np.concatenate([(r - w)[f.valid] for f, r, w in pairs])
        err = float(np.mean(left**2))
        alone = [report[k.name]["heldout_rms_alone"] for k in self.library if excited[k.name]]
        if err >= min([float(a) ** 2 for a in alone if a is not None], default=np.inf):
            return None, None
        stripped = [dataclasses.replace(f, D=f.D.copy()) for f in flights]
        for f, w in zip(stripped, waves, strict=True):
            f.D[:, c] -= w
        waved = np.concatenate([w[f.valid] for f, w in zip(flights, waves, strict=True)])
        return stripped, {
            "frequency_hz": top["frequency_hz"],
            "rms": round(float(np.sqrt(np.mean(waved**2))), 5),
            "rms_without_it": round(float(np.sqrt(err)), 5),
        }

    def _judge(
        self, flights: list[FlightData], residual: list[np.ndarray], smallest: float | None = None
    ) -> Findings:
        """The significance tests of :mod:`.significance` on ``residual`` with these
        settings, the channel's library giving the effect-shape axes."""
        s = self.settings
        return judge(
            self.system, flights, self.system.channel_index(self.channel), residual,
            cells=s.cells, marginal=s.marginal, min_effective=s.min_effective,
            local_lags=s.local_lags, alpha=s.alpha, smallest=smallest, library=self.library,
        )  # fmt: skip

    def fitted(self) -> list[tuple[Candidate, np.ndarray]]:
        """The selected effects with their fitted parameter vectors."""
        return list(zip(self.selected_, self.params_, strict=True))

    def predict(self, data: FlightData) -> np.ndarray:
        """The selected effects' value on this channel along a flight (N,)."""
        return prediction(self.selected_, self.params_, data)

    def effect_params(self) -> dict[str, dict[str, float]]:
        """The selected effects by name with their parameters by name, as the simulator
        takes them; a parameter the residual cannot identify is left to its default."""
        out = {}
        for cand, p in self.fitted():
            known = self.report_["effects"][cand.name]["identifiable"]
            out[cand.name] = (
                dict(zip(cand.param_names, map(float, p), strict=True)) if known else {}
            )
        return out

    def to_json(self) -> dict[str, Any]:
        """The channel's diagnosis (``gap.json``'s ``channels[channel]`` plus every
        candidate's numbers under ``effects``)."""
        return self.report_


@dataclass(frozen=True)
class ChannelTask:
    """One channel's diagnosis over these flights."""

    system: System
    flights: list[FlightData]
    channel: str
    settings: SelectionSettings


def _channel_task(task: ChannelTask) -> EffectSelector:
    """Worker: one channel's selector, fitted over the whole library."""
    selector = EffectSelector(task.system, task.channel, settings=task.settings)
    return selector.fit(task.flights)


@dataclass(frozen=True)
class Diagnosis:
    """The diagnosis of a set of flights: ``doc`` is ``gap.json``'s diagnosis part, and
    each measured channel's fitted :class:`EffectSelector`."""

    doc: dict[str, Any]
    selectors: dict[str, EffectSelector]

    def effect_params(self) -> dict[str, dict[str, float]]:
        """Every channel's selected effects (:meth:`EffectSelector.effect_params`)."""
        return {k: v for sel in self.selectors.values() for k, v in sel.effect_params().items()}

    @property
    def alarm(self) -> bool:
        """Whether a channel holds a significant gap that no selected effect explains."""
        return any(alarm(c) for c in self.doc["channels"].values())


def diagnose(
    system: System,
    flights: list[FlightData],
    settings: SelectionSettings = SelectionSettings(),
    executor: Executor | None = None,
    reporter: Reporter | None = None,
) -> Diagnosis:
    """The whole diagnosis (``gap.json``, CLI.md), every channel with residuals; one
    task per channel on ``executor`` (default: here, in order)."""
    if not flights:
        raise InputError("no flight with residuals to diagnose")
    measured = [
        c
        for k, c in enumerate(system.channel_names)
        if any(np.any(f.D[f.valid, k] != 0) for f in flights)
    ]
    tasks = [ChannelTask(system, flights, ch, settings) for ch in measured]
    done = run_stage(executor or SerialExecutor(), _channel_task, tasks, "diagnose", measured,
                     reporter)  # fmt: skip
    selectors = dict(zip(measured, every_value(done, measured, "the diagnosis"), strict=True))
    channels = {ch: sel.to_json() for ch, sel in selectors.items()}
    effects = []
    for ch, rep in channels.items():
        base = rep["heldout_rms_nominal"]
        for name, e in rep["effects"].items():
            alone = e.get("heldout_rms_alone")
            effects.append(
                {
                    "name": name,
                    "channel": ch,
                    "selected": name in rep["selected"],
                    "params": e.get("params", {}),
                    "excited": e["excited"],
                    "heldout_rms_before": base,
                    "heldout_rms_after": alone,
                    "explained_fraction": None
                    if alone is None or base == 0
                    else round(1 - (alone / base) ** 2, 4),
                    "tied_with": e.get("tied_with", []),
                }
            )
    effects.sort(key=lambda e: (not e["selected"], e["heldout_rms_after"] or np.inf))
    selected = [n for rep in channels.values() for n in rep["selected"]]
    doc = {
        "system": system.name,
        "logs": [f.flight_id for f in flights],
        "selected": selected,
        "verdict": _verdict(channels, selected),
        "effects": effects,
        "channels": {
            ch: {k: v for k, v in rep.items() if k not in ("effects",)}
            for ch, rep in channels.items()
        },
        "where": [b for rep in channels.values() for b in rep["where"]]
        + [s for rep in channels.values() for s in rep["time_segments"]],
    }
    return Diagnosis(doc, selectors)


def alarm(report: dict[str, Any]) -> bool:
    """Whether a channel's diagnosis raises the alarm of a safety finding: a significant
    gap that no selected effect explains, or one that remains once they are in."""
    return bool(
        report["unexplained_significant"] or (report["significant_gap"] and not report["selected"])
    )


def _verdict(channels: dict[str, dict[str, Any]], selected: list[str]) -> str:
    """The diagnosis in one sentence: per channel "no significant gap", "explained by
    ...", or "an unexplained gap" with its size against the noise floor and where."""
    parts = []
    for ch, rep in channels.items():
        timing = rep.get("timing_shift_s")
        note = f" (the command is logged {1000 * timing:+.1f} ms off)" if timing else ""
        if rep.get("timing_or_delay"):
            note = " " + _two_readings(rep["timing_or_delay"])
        if rep["selected"]:
            text = f"{ch}: explained by {' + '.join(rep['selected'])} "
            text += f"({100 * rep['explained_fraction']:.0f}% of the held-out residual variance"
            if rep["indistinguishable"]:
                text += ", indistinguishable here from " + "; ".join(
                    " / ".join(g) for g in rep["indistinguishable"]
                )
            text += ")"
            bound = [
                f"{name}.{q} = {rep['params'][name][q]:g}"
                for name, qs in rep.get("at_bound", {}).items() for q in qs
            ]  # fmt: skip
            if bound:
                one = len(bound) == 1
                text += (f" with {', '.join(bound)} at the end of "
                         + ("its physical range (the data pull it further: its size is a "
                            "bound, not an estimate)" if one else
                            "their physical ranges (the data pull them further: their sizes "
                            "are bounds, not estimates)"))  # fmt: skip
            if rep["unexplained_significant"]:
                after = _gap_text(rep["where_after"], rep["floor"], rep["state_share_after"])
                text += "; and " + after
        elif rep["significant_gap"]:
            found = rep["where"] or rep["where_after"]
            text = f"{ch}: " + _gap_text(found, rep["floor"], rep["state_share"])
            text += ", which no effect of the library explains"
            if rep.get("partial"):
                part = rep["partial"]
                text += (f" ({' + '.join(part['effects'])} would take "
                         f"{100 * part['share_of_gap']:.0f}% of it: not its shape)")  # fmt: skip
        elif rep.get("timing_or_delay"):
            share = 1 - (rep["heldout_rms_timing_corrected"] / rep["heldout_rms_nominal"]) ** 2
            text = (f"{ch}: explained by the command's timing or by an actuator delay, which "
                    f"this log cannot tell apart ({100 * share:.0f}% of the held-out residual "
                    f"variance)")  # fmt: skip
        else:
            text = f"{ch}: no significant gap"
        parts.append(text + note)
    return "; ".join(parts) + "."


def _two_readings(readings: dict[str, Any]) -> str:
    """A re-timed command that an actuator delay explains as well, in words."""
    delays = " or ".join(
        f"{d['effect']} of {1000 * d['delay_s']:.1f} ms (held-out RMS {d['heldout_rms']:.3g})"
        for d in readings["delays"]
    )
    evidence = (
        "the command carries its sender's stamps, so no recorder offset is in it: it is "
        "the delay, or the sender's clock off the states'"
        if readings["command_clock"] == "header"
        else "the command has no send stamps, its times are the recorder's: its send "
        "stamps logged beside its receive times would tell the two apart"
    )
    return (f"(this log reads two ways: the command logged "
            f"{1000 * readings['logging_offset_s']:+.1f} ms off (held-out RMS "
            f"{readings['heldout_rms']:.3g}), or {delays}; {evidence})")  # fmt: skip


def _gap_text(bins: list[dict[str, Any]], floor: float, state_share: float) -> str:
    """``an unexplained gap of ... (k x the floor) at ...`` for the finding that
    describes it best (:func:`_top`)."""
    top = _top(bins, state_share)
    ratio = f" ({top['size'] / floor:.1f} x the floor of {floor:.3g})" if floor > 0 else ""
    periodic = top["axis"] == "frequency"
    size = f"RMS {top['size']:.3g}" if periodic else f"{top['mean']:+.3g}"
    more = f" and {len(bins) - 1} more region(s)" if len(bins) > 1 else ""
    place = top["text"] if periodic else "at " + top["text"]
    return f"an unexplained gap of {size}{ratio} {place}{more}"


def _top(findings: list[dict[str, Any]], state_share: float) -> dict[str, Any]:
    """The finding that describes a gap best: a periodic one where it holds more of the
    residual than its means along the state do (a time-periodic gap also leaves bins
    along time and the states; a gap along a state flown back and forth is periodic in
    time too), else the largest."""
    periodic = [b for b in findings if b["axis"] == "frequency" and b["share"] > state_share]
    return max(periodic or findings, key=lambda b: b["size"])


def _finding(item: dict[str, Any], floor: float) -> str:
    """One finding with its figures: where, its size against the floor and threshold."""
    size = f"{item['size']:.3g} RMS" if item["axis"] == "frequency" else f"{item['mean']:+.3g}"
    times = f", {item['size'] / floor:.1f} x the floor ({floor:.3g})" if floor > 0 else ""
    return f"{item['text']}: {size}{times}"


def reason(channel: str, rep: dict[str, Any]) -> str:
    """Why the channel is or is not a gap, in one sentence with its figures."""
    floor, tests = rep["floor"], rep["tests"]
    chance = f"chance at 5% over its {tests} tests"
    if rep["significant_gap"] and not rep["selected"]:
        top = _top(rep["where"] or rep["where_after"], rep["state_share"])
        why = [f"{channel} holds a gap: {_finding(top, floor)}, beyond its threshold "
               f"{top['threshold']:.3g} ({chance}"]  # fmt: skip
        if top.get("differentiation_bias"):
            why.append(f", the differentiation error there {top['differentiation_bias']:.2g}")
        why.append(")")
        if top.get("flights", 0) > 1:
            why.append(f", with the same sign in each of the {top['flights']} flights")
        return "".join(why) + "."
    if rep["selected"] and rep["unexplained_significant"]:
        top = _top(rep["where_after"], rep["state_share_after"])
        return (f"{channel}: {' + '.join(rep['selected'])} explain part of the gap; what "
                f"remains is one: {_finding(top, floor)}, beyond its threshold "
                f"{top['threshold']:.3g}.")  # fmt: skip
    near = rep["closest_after"] if rep["selected"] else rep["closest"]
    if rep["selected"]:
        head = f"{channel}: {' + '.join(rep['selected'])} leave no significant gap"
    elif rep.get("timing_or_delay"):
        head = (
            f"{channel}: the command re-timed, or delayed at the actuator, takes the "
            f"held-out RMS from {rep['heldout_rms_nominal']:.3g} to "
            f"{rep['heldout_rms_timing_corrected']:.3g} and leaves no significant gap"
        )
    else:
        head = f"{channel}: no significant gap"
    if near is None:
        return head + " (too few samples to judge)."
    return (f"{head}: no bin along the states, signals or effect shapes and "
            f"no frequency differs from zero beyond {chance}; the closest, "
            f"{_finding(near, floor)}, is {near['ratio']:.2f} of its threshold.")  # fmt: skip
