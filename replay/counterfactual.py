"""Counterfactual replay: what a recorded flight would have done with a supervisor in it.

From a recorded flight take its initial state, its task (the logged reference) and its
commands, and fly the closed loop again under a supervisor. The plant that moves the
counterfactual state is explicit and named in every output:

* ``learned`` (the default for recorded logs): the nominal model plus the GP mean
  ``mu(x)`` of a disturbance table at the counterfactual state, plus the flight's own
  innovation along time, ``r(t) - mu(x_rec(t))`` (the recorded residual less the mean at
  the recorded state), plus vocabulary effects if the gap diagnosis found any. Where the
  counterfactual state is the recorded one this is the recorded residual; elsewhere the
  mean follows the state and the flight's turbulence, noise and unmodelled remainder
  stay. The realised disturbance of the flight, not an idealised mean, meets the
  supervisor. With no table (``mu = 0``) it is the ``recorded`` plant;
* ``learned-mean``: the GP mean alone (the model's idealised flight: it never leaves its
  own ``mu +/- m sigma``, so a validated supervisor has nothing to detect);
* ``recorded``: the nominal model plus the residual measured along the log, indexed by
  time (what the real plant did at that moment, wherever the state now is);
* ``truth``: the simulator's true plant of a simulated log (``truth.json``), with the
  noise setting it was simulated with, to validate the replay itself.

The supervisor estimates the disturbance causally from the states it is given
(:mod:`reachaudit.replay.loop`); on the truth plant those carry the simulator's state
estimation noise, on the others they are exact.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from ..core.errors import InputError
from ..pipeline.effects import signal_matrix
from ..systems import System
from ..systems.tables import DisturbanceTable
from .controllers import CONTROLLERS, Controller
from .events import episodes, events, outside_K, recorded_events
from .loop import Observation, SupervisedLoop, state_noise
from .pgsd import LinearPolicy
from .simulator import Adversary, Extra, Truth, simulate_flight
from .supervisors import Decision, Supervisor

PLANTS = ("learned", "learned-mean", "recorded", "truth")
DESIRED = ("controller", "recorded")


@dataclass(frozen=True)
class RecordedFlight:
    """The logged flight a replay starts from: ``t`` (N,) [s] of the log's samples with
    every state and control (log time, as ``signals.parquet``), states ``x`` (N, n),
    commands ``u`` (N, m), the reference ``ref`` (N,) if logged (gaps filled linearly),
    the residuals (``d_<channel>``, ``valid``) at their own times ``t_res``."""

    flight_id: str
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    ref: np.ndarray | None
    t_res: np.ndarray
    d_res: np.ndarray
    valid: np.ndarray
    log: str = ""
    #: The system's signals (N, s) at ``t`` as logged, NaN where the log has none.
    sig: np.ndarray | None = None

    @classmethod
    def from_tables(
        cls, system: System, flight_id: str, signals: pl.DataFrame,
        residuals: pl.DataFrame | None, log: str = "",
    ) -> RecordedFlight:  # fmt: skip
        """From an ingested flight's ``signals`` and ``residuals`` tables (CLI.md); without
        residuals the flight has no measured disturbance (it can be judged, not replayed)."""
        missing = [c for c in ("t", *system.state_names, *system.control_names) if c not in signals]
        if missing:
            raise InputError(f"{flight_id}: signals lack {missing}")
        x = signals.select(system.state_names).to_numpy().astype(np.float64)
        u = signals.select(system.control_names).to_numpy().astype(np.float64)
        rows = np.isfinite(x).all(axis=1) & np.isfinite(u).all(axis=1)  # dropouts left out
        if rows.sum() < 3:
            raise InputError(f"{flight_id}: fewer than 3 samples with every state and control")
        t = signals["t"].to_numpy()[rows]
        ref = None
        if "ref" in signals.columns:
            r = signals["ref"].to_numpy().astype(np.float64)[rows]
            ok = np.isfinite(r)
            ref = np.interp(t, t[ok], r[ok]) if ok.sum() >= 3 else None
        if residuals is None:
            residuals = pl.DataFrame(schema={"t": pl.Float64, "valid": pl.Boolean})
        d = np.zeros((residuals.height, system.nd))
        for k, c in enumerate(system.channel_names):
            if f"d_{c}" in residuals.columns:
                d[:, k] = residuals[f"d_{c}"].fill_null(np.nan).to_numpy()
        valid = residuals["valid"].to_numpy().astype(bool) & np.isfinite(d).all(axis=1)
        d[~np.isfinite(d)] = 0.0
        sig = signal_matrix(system, signals)[rows]
        return cls(flight_id, t, x[rows], u[rows], ref, residuals["t"].to_numpy(), d, valid, log,
                   sig)  # fmt: skip

    @classmethod
    def load(cls, system: System, folder: Path, log: str = "") -> RecordedFlight:
        """From an ingest output folder ``<out>/<flight>/``."""
        folder = Path(folder)
        residuals = folder / "residuals.parquet"
        return cls.from_tables(
            system, folder.name, pl.read_parquet(folder / "signals.parquet"),
            pl.read_parquet(residuals) if residuals.exists() else None, log,
        )  # fmt: skip

    @property
    def duration(self) -> float:
        """Length of the log [s]."""
        return float(self.t[-1] - self.t[0])

    def measurement_noise(self) -> np.ndarray:
        """Per channel, the noise of the residual (k,): the robust spread of its sample
        to sample differences over sqrt 2 (a smooth disturbance barely moves between
        samples, the noise does)."""
        out = np.zeros(self.d_res.shape[1])
        for k in range(self.d_res.shape[1]):
            d = self.d_res[self.valid, k]
            if d.size > 10:
                step = np.diff(d)
                out[k] = 1.4826 * np.median(np.abs(step - np.median(step))) / np.sqrt(2.0)
        return out

    def signals_at(self, t: float) -> np.ndarray:
        """The logged signals (s,) in force at time ``t`` [s] (held; NaN where none)."""
        assert self.sig is not None
        i = max(int(np.searchsorted(self.t, t, side="right")) - 1, 0)
        return self.sig[i]

    def residual_at(self, t: np.ndarray) -> np.ndarray:
        """The recorded residual (len(t), k) at times ``t``, linear between valid samples
        (0 on a channel that has none)."""
        return _along_time(t, self.t_res[self.valid], self.d_res[self.valid])

    def innovation(self, system: System, table: DisturbanceTable) -> Extra:
        """The flight's innovation against ``table``'s mean as a function of time:
        ``r(t) - mu(x_rec(t))`` (len(t), k) on the table's channels, ``r(t)`` elsewhere."""
        t = self.t_res[self.valid]
        X = np.column_stack([np.interp(t, self.t, self.x[:, i]) for i in range(system.nx)])
        e = self.d_res[self.valid].copy()
        if len(t):
            mu, _ = table.at_many(X)
            e[:, table.channel_indices(system)] -= mu
        return lambda times: _along_time(times, t, e)


def _along_time(t: np.ndarray, at: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``values`` (M, k) sampled at ``at`` (M,), linear in between, at times ``t``; zeros
    with fewer than two samples."""
    out = np.zeros((len(t), values.shape[1]))
    if len(at) >= 2:
        for k in range(values.shape[1]):
            out[:, k] = np.interp(t, at, values[:, k])
    return out


@dataclass(frozen=True)
class Plant:
    """What moves the counterfactual state (see the module doc)."""

    name: str
    effects: Mapping[str, Mapping[str, float] | float] = field(default_factory=dict)
    table: DisturbanceTable | None = None
    seed: int | None = None
    duration: float | None = None
    note: str = ""
    noise: bool = True  # truth plant: simulated with turbulence and estimation noise

    def __post_init__(self) -> None:
        if self.name not in PLANTS:
            raise InputError(f"plant {self.name!r}: use one of {', '.join(PLANTS)}")


def learned_plant(
    table: DisturbanceTable | None,
    effects: Mapping[str, Mapping[str, float] | float] | None = None,
    innovation: bool = True,
) -> Plant:
    """Nominal + the table's GP mean (+ diagnosed effects), and with ``innovation`` the
    flight's own innovation (the default; see the module doc). No table: the recorded
    plant."""
    if table is None:
        return Plant("recorded", dict(effects or {}), note="recorded residual by time")
    if innovation:
        note = f"GP mean of {table.path} plus the flight's innovation"
        return Plant("learned", dict(effects or {}), table, note=note)
    return Plant("learned-mean", dict(effects or {}), table, note=f"GP mean of {table.path}")


def truth_plant(truth_json: Path, flight_id: str) -> Plant:
    """The simulator's plant of one simulated flight, from the campaign's ``truth.json``."""
    doc = json.loads(Path(truth_json).read_text())
    for entry in doc.get("flights", []):
        if entry.get("flight_id") == flight_id or Path(entry.get("file", "")).stem == flight_id:
            return Plant(
                "truth", entry.get("effects", {}), seed=int(entry["seed"]),
                duration=float(entry["duration"]), note=str(truth_json),
                noise=bool(doc.get("noise", True)),
            )  # fmt: skip
    raise InputError(
        f"{truth_json}: no flight {flight_id!r} (the truth plant needs a simulated log)"
    )


class RecordedCommands:
    """The recorded commands as the desired control (zero-order hold)."""

    def __init__(self, flight: RecordedFlight, reference: Controller | None) -> None:
        self.flight, self.task = flight, reference

    def command(self, t: float, x: np.ndarray) -> np.ndarray:
        i = max(int(np.searchsorted(self.flight.t, t, side="right")) - 1, 0)
        return self.flight.u[i]

    def reference(self, t: float) -> dict[str, float]:
        if self.flight.ref is not None:
            return {"ref": float(np.interp(t, self.flight.t, self.flight.ref))}
        return {} if self.task is None else self.task.reference(t)


#: What a replay that was asked to re-run the task controller says when the log has no
#: reference for it.
NO_REFERENCE = (
    "the log has no reference ('ref'), so the task controller could not be re-run: the "
    "recorded commands were replayed as the desired control"
)


def _can_rerun(system: System, flight: RecordedFlight) -> bool:
    """Whether the system's task controller can fly this flight's task: it needs no
    reference, or the log has one."""
    cls = CONTROLLERS[system.simulator["controller"]]
    return flight.ref is not None or not getattr(cls, "needs_reference", False)


def _task_controller(system: System, flight: RecordedFlight, seed: int) -> Controller:
    """The system's task controller flying the flight's logged task (where
    :func:`_can_rerun`)."""
    cfg = system.simulator
    cls = CONTROLLERS[cfg["controller"]]
    reference = None if flight.ref is None else (flight.t, flight.ref)
    rng = np.random.default_rng([seed, 2])
    return cls(system, cfg.get("gains", {}), rng, float(flight.t[-1]), reference=reference)


@dataclass
class Replay:
    """One counterfactual flight: per control tick ``trace`` (t, true states, desired and
    applied control, safe, V, V_L, margin, raised, ref), the dense ``truth`` trajectory,
    and its ``metrics`` (CLI.md)."""

    flight_id: str
    supervisor: str
    plant: str
    trace: pl.DataFrame
    truth: Truth
    metrics: dict[str, Any]


def replay_flight(
    system: System,
    flight: RecordedFlight,
    plant: Plant,
    supervisor: Supervisor | None,
    desired: str = "controller",
    seed: int = 0,
    policy: LinearPolicy | None = None,
    adversary: Adversary | None = None,
) -> Replay:
    """Fly ``flight`` again under ``supervisor`` (None: no supervisor) on ``plant``.

    ``desired``: ``controller`` (the task controller re-run on the counterfactual state,
    or ``policy``, a learned policy, in its place) or ``recorded`` (the logged
    commands). The truth plant replays with the flight's own seed, so without a
    supervisor or policy it reproduces a simulated flight. ``adversary`` adds a
    disturbance of its choosing to the plant (a stress test).
    """
    if desired not in DESIRED:
        raise InputError(f"desired {desired!r}: use one of {', '.join(DESIRED)}")
    requested = desired
    if policy is not None and desired != "controller":
        raise InputError("a learned policy replaces the task controller: desired 'controller'")
    if plant.name == "truth":
        # the simulated flight itself: from its start state at time 0, for its duration
        controller = policy if desired == "controller" else RecordedCommands(flight, None)
        initial, start, duration = None, 0.0, plant.duration
    else:
        rerun = _can_rerun(system, flight)
        if policy is None and desired == "controller" and not rerun:
            desired = "recorded"  # no task to re-run: said in the metrics
        task = policy or (_task_controller(system, flight, seed) if rerun else None)
        controller = task if desired == "controller" else RecordedCommands(flight, task)
        initial, start, duration = flight.x[0], float(flight.t[0]), flight.duration
    noisy = plant.name == "truth" and plant.noise
    loop = None
    if supervisor is not None:
        loop = SupervisedLoop(supervisor, state_noise(system, noisy), flight.measurement_noise())
        loop.reset()
    extra = None
    if plant.name == "recorded":
        extra = flight.residual_at
    elif plant.name == "learned" and plant.table is not None:
        extra = flight.innovation(system, plant.table)
    truth = simulate_flight(
        system,
        plant.effects,
        duration=duration,
        start=start,
        seed=plant.seed if plant.seed is not None else seed,
        noise=noisy,
        controller=controller,
        initial=initial,
        supervise=loop,
        extra=extra,
        table=plant.table if plant.name in ("learned", "learned-mean") else None,
        adversary=adversary,
        signals=None if plant.name == "truth" else flight.signals_at,
    )
    trace = tick_trace(
        system, truth, *(([], None) if loop is None else (loop.decisions, loop.observations))
    )
    name = "none" if supervisor is None else supervisor.kind
    out = metrics(system, truth, trace, supervisor, plant.name)
    out["desired"] = desired
    if desired != requested:
        out["desired_note"] = NO_REFERENCE
    return Replay(flight.flight_id, name, plant.name, trace, truth, out)


def tick_trace(
    system: System,
    truth: Truth,
    decisions: list[Decision],
    observations: list[Observation] | None = None,
) -> pl.DataFrame:
    """Per control tick: the true state at the tick, the applied controls, the
    supervisor's ``decisions`` (``safe``, ``V``, ``V_L``, ``margin``, ``raised``,
    ``predicted``, and ``scale`` under adaptive validation) and, with ``observations``,
    what it was given: ``<u>_desired``, ``d_meas_<c>`` (its causal estimate),
    ``D_lo_<c>`` and ``D_hi_<c>`` (the bound it judged that estimate against)."""
    per_tick = len(truth.t) // len(truth.cmd_t)
    X = truth.x[::per_tick][: len(truth.cmd_t)]
    cols: dict[str, Any] = {"t": truth.cmd_t}
    cols |= {n: X[:, i] for i, n in enumerate(system.state_names)}
    cols |= {n: truth.cmd_u[:, i] for i, n in enumerate(system.control_names)}
    if "ref" in truth.reference:
        cols["ref"] = truth.reference["ref"]
    if decisions:
        cols["safe"] = np.array([d.safe for d in decisions])
        cols["V"] = np.array([d.V for d in decisions])
        cols["V_L"] = np.array([d.V_L for d in decisions])
        cols["margin"] = np.array([d.margin for d in decisions])
        cols["raised"] = np.array([d.raised for d in decisions])
        cols["predicted"] = np.array([d.predicted for d in decisions])
        scale = np.array([d.scale for d in decisions])
        if np.any(np.isfinite(scale)):
            cols["scale"] = scale
    if observations:
        for i, n in enumerate(system.control_names):
            cols[f"{n}_desired"] = np.array([o.desired[i] for o in observations])
        for j, c in enumerate(system.channel_names):
            cols[f"d_meas_{c}"] = np.array([o.d[j] for o in observations])
            cols[f"D_lo_{c}"] = np.array([o.lo[j] for o in observations])
            cols[f"D_hi_{c}"] = np.array([o.hi[j] for o in observations])
    return pl.DataFrame(cols)


def outcome_metrics(
    system: System, t: np.ndarray, X: np.ndarray, V: np.ndarray | None
) -> dict[str, Any]:
    """Constraint and collision metrics of a trajectory ``X`` (N, n) at times ``t`` (N,).

    Violations count the entries into the outside of K (:func:`outside_K`); time outside
    K integrates the samples outside (each holds for its own step); collisions count
    entries into the system's collision set.
    """
    lv, outside, hit = outside_K(system, X)
    dt = np.diff(t, append=t[-1] + (t[-1] - t[-2] if len(t) > 1 else 0.0))
    return {
        "violations": len(episodes(outside, t)),
        "time_outside_K": float(np.sum(dt[outside])),
        "worst_depth": float(max(0.0, -lv.min())) if lv.size else 0.0,
        "collisions": len(episodes(hit, t)),
        "min_V": None if V is None or not V.size else float(np.min(V)),
    }


def tracking_cost(system: System, X: np.ndarray, ref: np.ndarray | None) -> float | None:
    """Mean squared error [unit^2] of the tracked state against the reference."""
    if ref is None or system.tracked is None:
        return None
    return float(np.mean((X[:, system.state_index(system.tracked)] - ref) ** 2))


def metrics(
    system: System, truth: Truth, trace: pl.DataFrame, supervisor: Supervisor | None, plant: str
) -> dict[str, Any]:
    """The replay metrics of CLI.md for one counterfactual flight."""
    V = trace["V"].to_numpy() if "V" in trace.columns else None
    out = outcome_metrics(system, truth.t, truth.x, V)
    safe = trace["safe"].to_numpy() if "safe" in trace.columns else np.zeros(trace.height, bool)
    raised = trace["raised"].to_numpy() if "raised" in trace.columns else np.zeros(0, bool)
    X = trace.select(system.state_names).to_numpy()
    out |= {
        "safe_control_fraction": float(np.mean(safe)) if safe.size else 0.0,
        "switches": int(np.sum(safe[1:] != safe[:-1])),
        "contractions": len(episodes(raised, trace["t"].to_numpy())) if raised.size else 0,
        "final_V_L": float(supervisor.V_L) if supervisor is not None else 0.0,
        "tracking_cost": tracking_cost(
            system, X, trace["ref"].to_numpy() if "ref" in trace.columns else None
        ),
        "plant": plant,
        "events": events(system, truth, trace, supervisor),
    }
    adaptive = None if supervisor is None else supervisor.adaptation_report()
    if adaptive is not None:
        out["adaptive"] = adaptive
    return out


def constraint_states(system: System, signals: pl.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Times (N,) and states (N, n) of a logged flight for judging it against K from its
    states alone. A state the log lacks is set to its grid's centre where neither ``l``
    nor the collision set depends on it (the quadrotor's K is on z only, so a log
    without rotor speeds is still judged); otherwise :class:`InputError` names it."""
    t = signals["t"].to_numpy()
    X = np.empty((len(t), system.nx))
    absent = []
    for i, n in enumerate(system.state_names):
        if n in signals.columns:
            X[:, i] = signals[n].to_numpy().astype(np.float64)
        else:
            X[:, i] = 0.5 * (system.grid_min[i] + system.grid_max[i])
            absent.append(i)
    rows = np.isfinite(X).all(axis=1)
    t, X = t[rows], X[rows]
    for i in absent:
        for end in (system.grid_min[i], system.grid_max[i]):
            moved = X.copy()
            moved[:, i] = end
            if not (np.array_equal(system.l_batch(moved), system.l_batch(X))
                    and np.array_equal(system.collision_batch(moved),
                                       system.collision_batch(X))):  # fmt: skip
                raise InputError(
                    f"the log has no {system.state_names[i]!r}, on which system "
                    f"{system.name!r}'s constraint depends"
                )
    if len(t) < 3:
        raise InputError("fewer than 3 samples with the states the constraint needs")
    return t, X


def recorded_metrics(system: System, flight: RecordedFlight, safe_set: Any) -> dict[str, Any]:
    """The same metrics for the flight as logged (no counterfactual)."""
    V = safe_set.values(flight.x) if safe_set is not None else None
    return logged_metrics(system, flight.t, flight.x, V, flight.ref)


def logged_metrics(
    system: System,
    t: np.ndarray,
    X: np.ndarray,
    V: np.ndarray | None = None,
    ref: np.ndarray | None = None,
) -> dict[str, Any]:
    """The replay metrics of a logged trajectory ``X`` (N, n) at times ``t``: its exits
    and collisions as flown, no supervisor; V and the tracking cost where given."""
    out = outcome_metrics(system, t, X, V)
    out |= {
        "safe_control_fraction": 0.0, "switches": 0, "contractions": 0, "final_V_L": 0.0,
        "tracking_cost": tracking_cost(system, X, ref), "plant": "recorded",
        "events": recorded_events(system, t, X),
    }  # fmt: skip
    return out
