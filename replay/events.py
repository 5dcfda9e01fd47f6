"""Exits from K and collisions of a replayed flight, each with the time and its cause.

A supervisor keeps the state where its value ``V`` (``W`` for the sampled rule) is at
least its level (0, or ``V_L``) as long as the disturbance stays in ``D(x)``
(:mod:`reachaudit.replay.supervisors`). So for each event, with ``t_k`` the last control
tick before it at which that held:

* **started_outside**: there is no such tick: the replay starts outside the set and
  never entered it;
* **disturbance_outside_D**: between ``t_k`` and the event the plant's disturbance left
  ``D(x)`` and the part outside it lowered ``V`` by at least ``EXPLAINS`` of its fall:
  the model was wrong (the detail names the channel, how far outside and how much of the
  fall it accounts for);
* **late_switch** (paper rule only): the disturbance stayed in ``D(x)``: the
  continuous-time rule switched a control period too late;
* **other**: inside ``D(x)`` from inside the set under the sampled rule: what is left
  is the grid's resolution and the state estimate, and the detail says how far ``W``
  fell.

The recorded flight has no supervisor: its events are ``as_flown``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import polars as pl

from ..systems import System

if TYPE_CHECKING:
    from .simulator import Truth
    from .supervisors import Supervisor

#: Runs of an event closer than this [s] count as one (sensor noise at a wall).
MERGE_S = 0.1
#: The share of V's fall that the disturbance outside D(x) must account for to be named
#: the cause.
EXPLAINS = 0.1


def outside_K(system: System, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``l`` (N,) at the states ``X`` (N, n), whether each is outside K, and whether each
    is a collision. A state held at K's boundary by a wall (the floor at K's lower edge,
    ``l == 0`` in contact) counts as outside as well as a collision."""
    lv = system.l_batch(X)
    hit = system.collision_batch(X)
    return lv, (lv < 0) | (hit & (lv <= 0)), hit


def episodes(mask: np.ndarray, t: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) sample index of each run of True in ``mask`` along ``t``, runs less
    than MERGE_S apart merged."""
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        return []
    starts = np.flatnonzero(mask & ~np.concatenate([[False], mask[:-1]]))
    ends = np.flatnonzero(mask & ~np.concatenate([mask[1:], [False]]))
    keep = np.concatenate([[True], t[starts[1:]] - t[ends[:-1]] >= MERGE_S])
    firsts = starts[keep]
    lasts = np.concatenate([ends[:-1][keep[1:]], ends[-1:]])
    return [(int(a), int(b)) for a, b in zip(firsts, lasts, strict=True)]


def _event_list(system: System, t: np.ndarray, X: np.ndarray) -> list[tuple[str, int, int, float]]:
    """(kind, first, last, depth) of every exit and collision, in time order."""
    lv, outside, hit = outside_K(system, X)
    found = []
    for kind, mask in (("exit", outside), ("collision", hit)):
        for a, b in episodes(mask, t):
            found.append((kind, a, b, float(max(0.0, -lv[a : b + 1].min()))))
    return sorted(found, key=lambda e: (e[1], e[0]))


def _record(kind: str, t: np.ndarray, a: int, b: int, depth: float, cause: str,
            detail: str) -> dict[str, Any]:  # fmt: skip
    step = t[1] - t[0] if len(t) > 1 else 0.0
    return {"kind": kind, "t": round(float(t[a]), 3), "duration": round(float(t[b] - t[a] + step),
            3), "depth": round(depth, 4), "cause": cause, "detail": detail}  # fmt: skip


def recorded_events(system: System, t: np.ndarray, X: np.ndarray) -> list[dict[str, Any]]:
    """The events of a flight as logged."""
    return [_record(kind, t, a, b, depth, "as_flown", "the logged flight, no supervisor")
            for kind, a, b, depth in _event_list(system, t, X)]  # fmt: skip


def events(
    system: System, truth: Truth, trace: pl.DataFrame, supervisor: Supervisor | None
) -> list[dict[str, Any]]:
    """Every exit from K and collision of a replay, with its cause (module doc)."""
    found = _event_list(system, truth.t, truth.x)
    if supervisor is None or "V" not in trace.columns:
        return [_record(kind, truth.t, a, b, depth, "no_supervisor", "no supervisor in the loop")
                for kind, a, b, depth in found]  # fmt: skip
    ticks = trace["t"].to_numpy()
    V, level = trace["V"].to_numpy(), trace["V_L"].to_numpy()
    inside = level <= V
    return [_record(kind, truth.t, a, b, depth,
                    *_cause(system, truth, supervisor, ticks, V, level, inside, a))
            for kind, a, b, depth in found]  # fmt: skip


def _cause(
    system: System,
    truth: Truth,
    supervisor: Supervisor,
    ticks: np.ndarray,
    V: np.ndarray,
    level: np.ndarray,
    inside: np.ndarray,
    first: int,
) -> tuple[str, str]:
    """The cause and its detail of the event starting at fine step ``first``."""
    when = truth.t[first]
    name = "W" if supervisor.rule == "sampled" else "V"
    before = np.flatnonzero((ticks <= when) & inside)
    if not before.size:
        return "started_outside", (
            f"the replay starts with {name} = {V[0]:.3f} below its level {level[0]:.3f} and "
            "never entered the safe set"
        )
    k = int(before[-1])
    steps = (truth.t >= ticks[k]) & (truth.t <= when)
    X, d = truth.x[steps], truth.d[steps]
    lo, hi = supervisor.bound.at_many(X)
    beyond = d - np.clip(d, lo, hi)  # (M, k): the part of d outside D(x)
    dt = truth.t[1] - truth.t[0]
    value, grad = supervisor.safe_set.values_and_gradients(X, supervisor.rule == "sampled")
    _, _, gd = system.dynamics_batch(X)
    effect = np.einsum("mi,mik,mk->mk", grad, gd, beyond) * dt  # on V, per channel
    fall = max(float(V[k] - value[-1]), 1e-12)
    lost = -effect.sum(axis=0)
    c = int(np.argmax(lost))
    if lost[c] >= EXPLAINS * fall:
        j = int(np.argmax(np.abs(beyond[:, c])))
        return "disturbance_outside_D", (
            f"{system.channel_names[c]}: up to {abs(beyond[j, c]):.3g} beyond D(x) at "
            f"{truth.t[steps][j]:.2f} s; that part alone lowered {name} by {lost[c]:.3g} since "
            f"{ticks[k]:.2f} s, when {name} was {V[k]:.3f} (it fell by {fall:.3g})"
        )
    if supervisor.rule == "paper":
        return "late_switch", (
            f"the disturbance stayed in D(x): V was {V[k]:.3f} at the tick at {ticks[k]:.2f} s "
            f"and the continuous-time rule waited for the next tick, {1 / system.rates['cmd']:.3f}"
            " s later"
        )
    return "other", (
        f"the disturbance stayed in D(x) and W was {V[k]:.3f} >= {level[k]:.3f} at "
        f"{ticks[k]:.2f} s: the grid's resolution or the state estimate"
    )
