"""Counterfactual replay: what a recorded flight would have done with a supervisor in it.

From a recorded flight take its initial state, its task (the logged reference) and its
commands, and fly the closed loop again under a supervisor. The plant that moves the
counterfactual state is explicit and named in every output:

* ``learned``: the nominal model plus the GP mean ``mu(x)`` of a disturbance table
  (the best model from all data), plus vocabulary effects if the gap diagnosis found
  any;
* ``recorded``: the nominal model plus the residual measured along the log, indexed by
  time (what the real plant did at that moment, wherever the state now is);
* ``truth``: the simulator's true plant of a simulated log (``truth.json``), to
  validate the replay itself.

The validated supervisor sees the disturbance the plant produced plus measurement
noise at the level of the log's own residuals, never a model's prediction.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from ..systems import System
from ..systems.tables import DisturbanceTable
from .controllers import CONTROLLERS, Controller
from .pgsd import LinearPolicy
from .simulator import Truth, simulate_flight
from .supervisors import Decision, Supervisor

PLANTS = ("learned", "recorded", "truth")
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

    @classmethod
    def from_tables(
        cls, system: System, flight_id: str, signals: pl.DataFrame, residuals: pl.DataFrame,
        log: str = "",
    ) -> RecordedFlight:  # fmt: skip
        """From an ingested flight's ``signals`` and ``residuals`` tables (CLI.md)."""
        missing = [c for c in ("t", *system.state_names, *system.control_names) if c not in signals]
        if missing:
            raise ValueError(f"{flight_id}: signals lack {missing}")
        x = signals.select(system.state_names).to_numpy().astype(np.float64)
        u = signals.select(system.control_names).to_numpy().astype(np.float64)
        rows = np.isfinite(x).all(axis=1) & np.isfinite(u).all(axis=1)  # dropouts left out
        if rows.sum() < 3:
            raise ValueError(f"{flight_id}: fewer than 3 samples with every state and control")
        t = signals["t"].to_numpy()[rows]
        ref = None
        if "ref" in signals.columns:
            r = signals["ref"].to_numpy().astype(np.float64)[rows]
            ok = np.isfinite(r)
            ref = np.interp(t, t[ok], r[ok]) if ok.sum() >= 3 else None
        d = np.zeros((residuals.height, system.nd))
        for k, c in enumerate(system.channel_names):
            if f"d_{c}" in residuals.columns:
                d[:, k] = residuals[f"d_{c}"].fill_null(np.nan).to_numpy()
        valid = residuals["valid"].to_numpy().astype(bool) & np.isfinite(d).all(axis=1)
        d[~np.isfinite(d)] = 0.0
        return cls(flight_id, t, x[rows], u[rows], ref, residuals["t"].to_numpy(), d, valid, log)

    @classmethod
    def load(cls, system: System, folder: Path, log: str = "") -> RecordedFlight:
        """From an ingest output folder ``<out>/<flight>/``."""
        folder = Path(folder)
        return cls.from_tables(
            system, folder.name, pl.read_parquet(folder / "signals.parquet"),
            pl.read_parquet(folder / "residuals.parquet"), log,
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

    def residual_at(self, t: np.ndarray) -> np.ndarray:
        """The recorded residual (len(t), k) at times ``t``, linear between valid samples
        (0 on a channel that has none)."""
        out = np.zeros((len(t), self.d_res.shape[1]))
        if self.valid.sum() >= 2:
            for k in range(self.d_res.shape[1]):
                out[:, k] = np.interp(t, self.t_res[self.valid], self.d_res[self.valid, k])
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

    def __post_init__(self) -> None:
        if self.name not in PLANTS:
            raise ValueError(f"plant {self.name!r}: use one of {', '.join(PLANTS)}")


def learned_plant(
    table: DisturbanceTable, effects: Mapping[str, Mapping[str, float] | float] | None = None
) -> Plant:
    """Nominal + the table's GP mean (+ diagnosed effects)."""
    return Plant("learned", dict(effects or {}), table, note=f"GP mean of {table.path}")


def truth_plant(truth_json: Path, flight_id: str) -> Plant:
    """The simulator's plant of one simulated flight, from the campaign's ``truth.json``."""
    doc = json.loads(Path(truth_json).read_text())
    for entry in doc.get("flights", []):
        if entry.get("flight_id") == flight_id or Path(entry.get("file", "")).stem == flight_id:
            return Plant(
                "truth", entry.get("effects", {}), seed=int(entry["seed"]),
                duration=float(entry["duration"]), note=str(truth_json),
            )  # fmt: skip
    raise KeyError(f"{truth_json}: no flight {flight_id!r} (the truth plant needs a simulated log)")


class _Recorded:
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


def _task_controller(system: System, flight: RecordedFlight, seed: int) -> Controller:
    """The system's task controller flying the flight's logged task."""
    cfg = system.simulator
    cls = CONTROLLERS[cfg["controller"]]
    reference = None if flight.ref is None else (flight.t, flight.ref)
    if reference is None and getattr(cls, "needs_reference", False):
        raise ValueError(
            f"{flight.flight_id}: the log has no 'ref' signal, so the task controller cannot "
            "be re-run; replay with the recorded commands (--desired recorded)"
        )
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
) -> Replay:
    """Fly ``flight`` again under ``supervisor`` (None: no supervisor) on ``plant``.

    ``desired``: ``controller`` (the task controller re-run on the counterfactual state,
    or ``policy``, a learned policy, in its place) or ``recorded`` (the logged
    commands). The truth plant replays with the flight's own seed, so without a
    supervisor or policy it reproduces a simulated flight.
    """
    if desired not in DESIRED:
        raise ValueError(f"desired {desired!r}: use one of {', '.join(DESIRED)}")
    if policy is not None and desired != "controller":
        raise ValueError("a learned policy replaces the task controller: desired 'controller'")
    rng = np.random.default_rng([seed, 3])
    noise = flight.measurement_noise()
    if plant.name == "truth":
        # the simulated flight itself: from its start state at time 0, for its duration
        controller = policy if desired == "controller" else _Recorded(flight, None)
        initial, start, duration = None, 0.0, plant.duration
    else:
        task = policy or _task_controller(system, flight, seed)
        controller = task if desired == "controller" else _Recorded(flight, task)
        initial, start, duration = flight.x[0], float(flight.t[0]), flight.duration
    if plant.name == "recorded":
        noise = np.zeros_like(noise)  # the recorded residual is already a measurement
    decisions: list[Decision] = []

    def supervise(t: float, x: np.ndarray, u: np.ndarray, d_last: np.ndarray) -> np.ndarray:
        assert supervisor is not None
        measured = d_last + rng.normal(0.0, 1.0, d_last.shape) * noise
        decision = supervisor.decide(x, u, measured, t)
        decisions.append(decision)
        return decision.u

    if supervisor is not None:
        supervisor.reset()
    truth = simulate_flight(
        system,
        plant.effects,
        duration=duration,
        start=start,
        seed=plant.seed if plant.seed is not None else seed,
        noise=plant.name == "truth",
        controller=controller,
        initial=initial,
        supervise=None if supervisor is None else supervise,
        extra=flight.residual_at if plant.name == "recorded" else None,
        table=plant.table,
    )
    trace = _trace(system, truth, decisions)
    name = "none" if supervisor is None else supervisor.kind
    return Replay(flight.flight_id, name, plant.name, trace, truth,
                  metrics(system, truth, trace, supervisor, plant.name))  # fmt: skip


def _trace(system: System, truth: Truth, decisions: list[Decision]) -> pl.DataFrame:
    """Per control tick: the true state at the tick, the controls and the supervisor."""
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
    return pl.DataFrame(cols)


#: Runs of an event closer than this [s] count as one (sensor noise at a wall).
MERGE_S = 0.1


def _episodes(mask: np.ndarray, t: np.ndarray) -> int:
    """Number of runs of True in ``mask`` along ``t``, runs less than MERGE_S apart merged."""
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        return 0
    starts = np.flatnonzero(mask & ~np.concatenate([[False], mask[:-1]]))
    ends = np.flatnonzero(mask & ~np.concatenate([mask[1:], [False]]))
    gaps = t[starts[1:]] - t[ends[:-1]]
    return int(1 + np.sum(gaps >= MERGE_S))


def outcome_metrics(
    system: System, t: np.ndarray, X: np.ndarray, V: np.ndarray | None
) -> dict[str, Any]:
    """Constraint and collision metrics of a trajectory ``X`` (N, n) at times ``t`` (N,).

    Violations count the entries into ``l < 0``; time outside K integrates the samples
    outside (each holds for its own step); collisions count entries into the system's
    collision set.
    """
    lv = system.l_batch(X)
    outside = lv < 0
    dt = np.diff(t, append=t[-1] + (t[-1] - t[-2] if len(t) > 1 else 0.0))
    hit = system.collision_batch(X)
    return {
        "violations": _episodes(outside, t),
        "time_outside_K": float(np.sum(dt[outside])),
        "worst_depth": float(max(0.0, -lv.min())) if lv.size else 0.0,
        "collisions": _episodes(hit, t),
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
        "contractions": _episodes(raised, trace["t"].to_numpy()) if raised.size else 0,
        "final_V_L": float(supervisor.V_L) if supervisor is not None else 0.0,
        "tracking_cost": tracking_cost(
            system, X, trace["ref"].to_numpy() if "ref" in trace.columns else None
        ),
        "plant": plant,
    }
    return out


def recorded_metrics(system: System, flight: RecordedFlight, safe_set: Any) -> dict[str, Any]:
    """The same metrics for the flight as logged (no counterfactual)."""
    V = safe_set.values(flight.x) if safe_set is not None else None
    out = outcome_metrics(system, flight.t, flight.x, V)
    out |= {
        "safe_control_fraction": 0.0, "switches": 0, "contractions": 0, "final_V_L": 0.0,
        "tracking_cost": tracking_cost(system, flight.x, flight.ref), "plant": "recorded",
    }  # fmt: skip
    return out
