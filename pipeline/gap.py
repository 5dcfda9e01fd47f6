"""Sim-to-real gap diagnosis: where the nominal model fails, which effect explains it.

Per disturbance channel, on the valid residual samples of every ingested flight:

* **where**: the residual binned over the GP's input states, each bin's mean with a
  standard error, the larger of the one from the *effective* sample count (samples over
  the residual's correlation lag) and the bin's own (its samples' correlation within the
  bin), significant where ``|mean| > t SE + |b|`` (t: Student's, on the degrees of freedom
  of the less certain error estimate, 5% two-sided over all bins, Bonferroni; ``b`` the
  bin's mean differentiation bias, the pipeline's own error where a state is
  differentiated, :func:`~.residuals.differentiation_bias`), above 10% of the residual's
  RMS (plus ``|b|``), and of the same sign in every flight that visits the bin (a
  systematic gap replicates; a chance one does not), judged once the log's command
  timing is corrected (always, selected or not); and the stretches of time where the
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

from dataclasses import dataclass
from typing import Any

import numpy as np
import polars as pl
import scipy.optimize
import scipy.stats

from ..core.errors import InputError
from ..core.executors import Executor, SerialExecutor, every_value, run_stage
from ..core.progress import Reporter
from ..systems import System
from .batches import correlation_lag
from .effects import Candidate, FlightData, TimingShift, candidates
from .ingest import IngestResult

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


def prediction(model: list[Candidate], params: list[np.ndarray], data: FlightData) -> np.ndarray:
    """The features of ``model`` with ``params`` summed along the flight (N,)."""
    out = np.zeros(len(data.t))
    for cand, p in zip(model, params, strict=True):
        out += cand.feature(data, p)
    return out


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

    def residual(x: np.ndarray) -> np.ndarray:
        ps = split(x)
        return np.concatenate(
            [
                (f.D[:, channel] - prediction(model, ps, f))[r]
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


def _lag(flight: FlightData, values: np.ndarray) -> int:
    table = pl.DataFrame({"t": flight.t, "segment": flight.segment, "r": values})
    return correlation_lag(table.filter(pl.Series(flight.valid)), ["r"], 1.0 / flight.dt)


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
    for k in range(1, window + 1):
        j = np.searchsorted(p, p + k)
        ok = j < n
        ok[ok] = p[j[ok]] == p[ok] + k
        v += 2.0 * (1.0 - k / (window + 1)) * float(e[ok] @ e[j[ok]])
    return float(np.sqrt(max(v, 0.0))) / n


def where(
    system: System,
    flights: list[FlightData],
    channel: int,
    residual: list[np.ndarray],
    settings: SelectionSettings,
    floor: float | None = None,
) -> list[dict[str, Any]]:
    """Significant bins of the residual over the GP's input states (see the module doc):
    about ``settings.cells`` joint bins (8 x 8 over two states, 3 x 3 x 3 x 3 over four)
    and ``settings.marginal`` bins along each state alone (a gap that varies quickly along
    one state averages out in coarse joint bins), by quantiles, Bonferroni over all of
    them; ``floor``: the smallest bin mean that counts (default 10% of the RMS)."""
    dims = [system.state_index(n) for n in system.gp_inputs]
    X = np.concatenate([f.X[f.valid][:, dims] for f in flights])
    r = np.concatenate([res[f.valid] for f, res in zip(flights, residual, strict=True)])
    # the numerics' own share: what differentiating a state puts into the residual there
    b = np.concatenate([
        f.B[f.valid, channel] if f.B is not None else np.zeros(int(f.valid.sum()))
        for f in flights
    ])  # fmt: skip
    who = np.concatenate([np.full(int(f.valid.sum()), i) for i, f in enumerate(flights)])
    if r.size == 0:
        return []
    lag = max(_lag(f, res) for f, res in zip(flights, residual, strict=True))
    window = settings.local_lags * lag
    span = max(len(f.t) for f in flights) + window + 1
    place = np.concatenate(  # in time: neighbours in one flight and segment are 1 apart
        [
            (i * (int(f.segment.max(initial=0)) + 2) + f.segment[f.valid]) * span
            + np.flatnonzero(f.valid)
            for i, f in enumerate(flights)
        ]
    )
    floor = max(0.1 * float(np.sqrt(np.mean(r**2))) if floor is None else floor, 1e-9)
    groups = [(list(range(len(dims))), max(2, round(settings.cells ** (1.0 / len(dims)))))]
    if len(dims) > 1:
        groups += [([j], settings.marginal) for j in range(len(dims))]
    regions = []
    for which, bins in groups:
        edges = [np.quantile(X[:, j], np.linspace(0, 1, bins + 1)) for j in which]
        idx = np.stack(
            [
                np.clip(np.searchsorted(e, X[:, j], side="right") - 1, 0, bins - 1)
                for j, e in zip(which, edges, strict=True)
            ],
            axis=1,
        )
        for key in np.unique(idx, axis=0):
            box = {
                system.gp_inputs[j]: [round(float(e[k]), 4), round(float(e[k + 1]), 4)]
                for j, e, k in zip(which, edges, key, strict=True)
            }
            regions.append((box, np.all(idx == key, axis=1)))
    # two-sided 5% over all bins at once (Bonferroni), Student's t: a bin's standard
    # error is itself estimated, and with a normal quantile a bin of a few dozen
    # effective samples would raise 5-10 times the alarms it should. Its degrees of
    # freedom are those of the less certain of the two error estimates: n_eff - 1 for
    # the one from effective samples, 3 n / window for the Bartlett-weighted one (the
    # equivalent degrees of freedom of a Bartlett lag window, Priestley 1981, 6.2.4)
    alpha = 0.5 * settings.alpha / max(len(regions), 1)
    out = []
    for box, m in regions:
        if m.sum() / lag < settings.min_effective:
            continue
        mean, sd = float(r[m].mean()), float(r[m].std())
        se = max(sd / np.sqrt(m.sum() / lag), _local_error(r[m], place[m], window))
        n_eff = min(float(m.sum()) / lag, (sd / se) ** 2)
        df = max(min(n_eff - 1, 3.0 * float(m.sum()) / window), 1.0)
        z = float(scipy.stats.t.isf(alpha, df))
        enough = settings.min_effective / 2 * lag
        numerics = abs(float(b[m].mean()))
        beyond = abs(mean) > z * se + numerics and abs(mean) > floor + numerics
        if beyond and _replicates(r[m], who[m], mean, enough):
            out.append(
                {
                    "channel": system.channel_names[channel],
                    "region": box,
                    "mean": round(mean, 5),
                    "standard_error": round(float(se), 5),
                    "samples": int(m.sum()),
                    "effective_samples": round(float(n_eff), 1),
                    "differentiation_bias": round(numerics, 5),
                }
            )
    out.sort(key=lambda b: -abs(b["mean"]))
    return out


def _replicates(r: np.ndarray, who: np.ndarray, mean: float, enough: float) -> bool:
    """A systematic gap shows in every flight that visits the bin enough (``enough``
    samples): each such flight's mean there has the sign of the pooled mean (with one
    flight: True)."""
    signs = [np.sign(r[who == i].mean()) for i in np.unique(who) if (who == i).sum() >= enough]
    return len(signs) < 2 or all(sg == np.sign(mean) for sg in signs)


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
            if err < (1 - s.min_gain) * base and np.all(folds < base_folds):
                nuisance = [timing]
                base, base_folds = err, folds
        selected: list[Any] = list(nuisance)
        current, current_folds = base, base_folds
        while True:
            trials = []
            for cand in pool:
                if cand in selected or not excited[cand.name]:
                    continue
                err, folds, _ = heldout([*selected, cand], flights, c)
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
        all_rows = [f.valid for f in flights]
        params = fit(selected, flights, c, all_rows)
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
            alone, _, _ = heldout([k for k in selected if k is not cand], flights, c)
            report[cand.name]["heldout_rms_without_it"] = round(float(np.sqrt(alone)), 5)
        self.selected_ = [k for k in selected if k not in nuisance]
        self.params_ = [p for k, p in zip(selected, params, strict=True) if k not in nuisance]
        # Gaps are judged once the log's command timing is corrected, whether or not the
        # correction earned a place in the model: a header-less command is stamped when it
        # is received, a millisecond or two late, and where the turbulence dominates the
        # error a timing error too small to select still leaves significant bins (where
        # the command changes fast). A timing offset is the recorder's, not the robot's.
        judged = [timing] if timed else []

        def left(model: list[Any]) -> list[np.ndarray]:
            p = params if model == selected else fit(model, flights, c, all_rows)
            return [f.D[:, c] - prediction(model, p, f) for f in flights]

        # what is left counts if it is systematic and a fifth of the gap there was at first
        floor = s.remaining * float(np.sqrt(nominal))
        remaining = where(self.system, flights, c, left([*judged, *self.selected_]), s, floor)
        nominal_where = where(self.system, flights, c, left(judged), s)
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
            "at_bound": {
                k.name: report[k.name]["at_bound"]
                for k in self.selected_
                if report[k.name].get("at_bound")
            },
            "heldout_rms_nominal": round(float(np.sqrt(nominal)), 5),
            "heldout_rms_timing_corrected": round(float(np.sqrt(base)), 5),
            "heldout_rms_final": round(float(np.sqrt(current)), 5),
            "explained_fraction": round(1.0 - current / nominal, 4) if nominal > 0 else 0.0,
            "noise_level": round(noise, 5),
            "significant_gap": bool(nominal_where),
            "unexplained_significant": bool(remaining),
            "indistinguishable": groups,
            "where": nominal_where,
            "where_after": remaining,
            "time_segments": time_segments(self.system, flights, c),
        }
        return self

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
                text += "; and " + _gap_text(rep["where_after"], rep["noise_level"])
        elif rep["significant_gap"]:
            text = f"{ch}: " + _gap_text(rep["where"], rep["noise_level"])
            text += ", which no effect of the library explains"
        else:
            text = f"{ch}: no significant gap"
        parts.append(text + note)
    return "; ".join(parts) + "."


def _gap_text(bins: list[dict[str, Any]], noise: float) -> str:
    """``an unexplained gap of ... (k x the noise floor) at ...`` for the largest bin."""
    top = max(bins, key=lambda b: abs(b["mean"]))
    ratio = f" ({abs(top['mean']) / noise:.1f} x the noise floor)" if noise > 0 else ""
    region = ", ".join(f"{k} in [{a:g}, {b:g}]" for k, (a, b) in top["region"].items())
    more = f" and {len(bins) - 1} more region(s)" if len(bins) > 1 else ""
    return f"an unexplained gap of {top['mean']:+.3g}{ratio} at {region}{more}"
