"""The true plant: the nominal model plus chosen effects, noise and contact, in closed loop.

The controller runs at the command rate with its output held (zero-order hold); between
commands the system module's ``plant_segment`` integrates the plant with RK4 at the fine
step ``dt`` (default 1 ms for the quadrotor, 0.5 ms for the cart-pole, well below the
10 ms sensor period). The result is the dense true trajectory; sensors sample it later.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import scipy.signal

from ..core.errors import InputError
from ..systems import System
from ..systems.expr import evaluate
from ..systems.tables import DisturbanceTable
from .controllers import CONTROLLERS, Controller

#: ``supervise(t, x_est, u_desired, d_last) -> u``: what a supervisor in the loop does with
#: the task controller's command, given the plant's disturbance at the end of the last tick
#: (NaN at the first tick: nothing measured yet).
Supervise = Callable[[float, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
#: ``extra(t_steps) -> (steps, k)``: an additive disturbance along time (a recorded residual).
Extra = Callable[[np.ndarray], np.ndarray]


class Adversary(Protocol):
    """A disturbance (k,) of its own choosing at time ``t`` [s] and true state ``x``,
    added to the plant and held for ``1 / updates_per_tick`` of a control period."""

    updates_per_tick: int

    def __call__(self, t: float, x: np.ndarray) -> np.ndarray: ...


@dataclass
class Truth:
    """A simulated flight as it really happened.

    ``t`` (N,) fine-step times [s]; ``x`` (N, n) states at those times; ``d`` (N, k) the
    true disturbance (effects plus turbulence) there; ``contact`` (N,) whether the step
    ended in contact; ``cmd_t`` (K,) command times and ``cmd_u`` (K, m) the commands
    (clipped to U) held from each; ``signals`` per name (K,) at command times;
    ``reference`` per name (K,) at command times.
    """

    system: str
    t: np.ndarray
    x: np.ndarray
    d: np.ndarray
    contact: np.ndarray
    cmd_t: np.ndarray
    cmd_u: np.ndarray
    signals: dict[str, np.ndarray]
    reference: dict[str, np.ndarray]
    effects: dict[str, dict[str, float]]
    settings: dict[str, Any] = field(default_factory=dict)


def effect_parameters(
    system: System, effects: Mapping[str, Mapping[str, float] | float]
) -> tuple[np.ndarray, np.ndarray, dict[str, dict[str, float]]]:
    """Active mask (E,), parameter matrix (E, pmax) and the resolved settings.

    ``effects`` maps an effect name to its parameters (a dict, or a bare number for a
    one-parameter effect); missing parameters take their defaults. Values outside the
    physical range of the vocabulary are allowed (a user may test an extreme plant).
    """
    names = list(system.effects)
    pmax = max((len(e.params) for e in system.effects.values()), default=0)
    active = np.zeros(len(names), dtype=np.bool_)
    P = np.zeros((len(names), max(pmax, 1)))
    resolved: dict[str, dict[str, float]] = {}
    for name, given in effects.items():
        eff = system.effect(name)
        values = {p.name: p.default for p in eff.params}
        if isinstance(given, Mapping):
            unknown = set(given) - set(values)
            if unknown:
                raise InputError(f"effect {name!r} has no parameter(s) {sorted(unknown)}")
            values |= {k: float(v) for k, v in given.items()}
        else:
            if len(eff.params) != 1:
                raise InputError(f"effect {name!r} needs named parameters")
            values[eff.params[0].name] = float(given)
        active[eff.index] = True
        P[eff.index, : len(values)] = [values[p.name] for p in eff.params]
        resolved[name] = values
    return active, P, resolved


def with_simulator_settings(system: System, updates: Mapping[str, Any]) -> System:
    """A copy of ``system`` whose ``[simulator]`` tables are updated (one level deep).

    ``{"latency": {"pose": 0.007}}`` changes the mocap latency and keeps the other
    latency settings.
    """
    merged = dict(system.simulator)
    for key, value in updates.items():
        old = merged.get(key)
        merged[key] = (
            {**old, **value} if isinstance(old, dict) and isinstance(value, Mapping) else value
        )
    return dataclasses.replace(system, simulator=merged)


def _unit_ou(n: int, dt: float, tau: float, rng: np.random.Generator) -> np.ndarray:
    """A stationary unit-variance Ornstein-Uhlenbeck sequence with correlation time tau."""
    a = np.exp(-dt / tau)
    white = rng.standard_normal(n)
    white[0] /= np.sqrt(1 - a * a)
    return scipy.signal.lfilter([np.sqrt(1 - a * a)], [1.0, -a], white)


def _constant(system: System, value: Any) -> float:
    return evaluate(value, system.constants, f"{system.source}: simulator")


def _check_signals(
    system: System, active: np.ndarray, P: np.ndarray, x: np.ndarray, u: np.ndarray,
    sig: np.ndarray,
) -> None:  # fmt: skip
    """An active effect that reads a signal with no value (the log lacks it and the
    simulator does not make it) is an error naming both, not a NaN plant."""
    missing = [j for j in range(len(sig)) if not np.isfinite(sig[j])]
    if not missing:
        return
    filled = np.where(np.isfinite(sig), sig, 1.0)
    for e in (e for i, e in enumerate(system.effects.values()) if active[i]):
        base = e.value(x, u, u, filled, P[e.index])
        for j in missing:
            probe = filled.copy()
            probe[j] = np.nan
            if np.isfinite(base) and not np.isfinite(e.value(x, u, u, probe, P[e.index])):
                raise InputError(
                    f"effect {e.name!r} reads the signal {system.signal_names[j]!r}, which "
                    "the log does not carry and the simulator does not make (it makes the "
                    "battery's v and v0): log it, or leave the effect out"
                )


def simulate_flight(
    system: System,
    effects: Mapping[str, Mapping[str, float] | float] | None = None,
    duration: float | None = None,
    seed: int = 0,
    noise: bool = True,
    controller: Controller | None = None,
    initial: np.ndarray | None = None,
    supervise: Supervise | None = None,
    extra: Extra | None = None,
    table: DisturbanceTable | None = None,
    start: float = 0.0,
    adversary: Adversary | None = None,
    signals: Callable[[float], np.ndarray] | None = None,
) -> Truth:
    """Fly the true plant of ``system`` with its task controller.

    ``noise=False`` switches off turbulence and the controller's estimation noise (an
    exact run of the deterministic plant). The seed fixes everything random, whichever
    ``controller`` flies (default: the system's task controller). The plant
    may carry more disturbance than its effects: ``extra`` along time, ``table``'s mean
    ``mu(x)`` along the state, ``adversary``'s choice along the true state.
    ``supervise`` sits between controller and plant. The flight starts at time ``start``
    [s] (a replay starts where its log does). ``signals(t)`` gives the system's signals
    (s,) as a log recorded them (NaN where it has none); they take the place of the
    simulated battery's, and an effect that reads a signal neither gives is an
    :class:`InputError` naming both.
    """
    cfg = system.simulator
    if not cfg:
        raise InputError(f"system {system.name!r} has no [simulator] section")
    rng = np.random.default_rng(seed)
    duration = float(duration if duration is not None else cfg.get("duration", 60.0))
    active, P, resolved = effect_parameters(system, effects or {})
    # The task controller is built (drawing its task from rng) even when another one
    # flies, so that the seed gives the same turbulence and noise whatever flies.
    name = cfg["controller"]
    if name not in CONTROLLERS:
        raise InputError(f"unknown controller {name!r} (known: {', '.join(CONTROLLERS)})")
    task = CONTROLLERS[name](system, cfg.get("gains", {}), rng, duration)
    controller = task if controller is None else controller
    rate = system.rates["cmd"]
    period = 1.0 / rate
    per_tick = max(1, round(period / float(cfg.get("dt", 0.001))))
    dt = period / per_tick
    ticks = int(np.ceil(duration * rate - 1e-9))
    steps = ticks * per_tick

    turb = cfg.get("turbulence", {})
    ou_channel = system.channel_index(turb["channel"]) if noise and turb else -1
    ou = (
        _unit_ou(steps, dt, float(turb.get("tau", 0.05)), rng)
        if ou_channel >= 0
        else np.zeros(steps)
    )
    contact_cfg = cfg.get("contact", {})
    if contact_cfg:
        ci = system.state_index(contact_cfg["state"])
        vi = system.state_index(contact_cfg["velocity"])
        lower = _constant(system, contact_cfg["lower"])
        upper = _constant(system, contact_cfg["upper"])
    else:
        ci = vi = -1
        lower = upper = 0.0
    est_std = np.asarray(cfg.get("estimate_noise", np.zeros(system.nx)), dtype=float)

    battery = cfg.get("battery")
    if battery is not None:
        v0 = float(battery["v0"])
        decay = resolved.get("battery_sag", {}).get("decay", float(battery.get("decay", 0.0)))

    x = np.asarray(initial if initial is not None else cfg["initial"], dtype=np.float64).copy()
    X = np.empty((steps, system.nx))
    D = np.empty((steps, system.nd))
    C = np.zeros(steps, dtype=np.bool_)
    cmd_t = start + np.arange(ticks) * period
    cmd_u = np.empty((ticks, system.nu))
    sig = np.zeros((ticks, len(system.signal_names)))
    refs: dict[str, list[float]] = {}
    delays = np.array(
        [
            resolved[e.name][e.delay_param] if e.delay_param and e.name in resolved else 0.0
            for e in system.effects.values()
        ]
    )
    ulag = np.empty((per_tick, len(system.effects), system.nu))
    no_extra = np.zeros((0, system.nd))
    if table is not None:
        k_tab = len(table.channels)
        tab = (
            np.ascontiguousarray(table.fields[:k_tab]), table.lo, table.dx, table.shape,
            table.periodic, table.dims, table.channel_indices(system),
        )  # fmt: skip
    else:
        tab = (
            np.zeros((0, 1)), np.zeros(1), np.ones(1), np.ones(1, np.int64),
            np.zeros(1, np.bool_), np.zeros(1, np.int64), np.zeros(0, np.int64),
        )  # fmt: skip
    d_last = np.full(system.nd, np.nan)  # nothing measured before the first step
    u_min, u_max = system.u_min, system.u_max
    offsets = np.arange(per_tick) * dt
    delayed = bool(delays.any())
    for k in range(ticks):
        t = start + k * period
        x_est = x + (rng.normal(0.0, est_std) if noise and est_std.any() else 0.0)
        u = np.minimum(np.maximum(controller.command(t, x_est), u_min), u_max)
        if supervise is not None:
            u = np.minimum(np.maximum(supervise(t, x_est, u, d_last), u_min), u_max)
        cmd_u[k] = u
        for name, value in controller.reference(t).items():
            refs.setdefault(name, []).append(value)
        if battery is not None or signals is not None:
            values = {"v": v0 - decay * t / 60.0, "v0": v0} if battery is not None else {}
            logged = signals(t) if signals is not None else np.full(len(system.signal_names),
                                                                    np.nan)  # fmt: skip
            sig[k] = [logged[j] if np.isfinite(logged[j]) else values.get(n, np.nan)
                      for j, n in enumerate(system.signal_names)]  # fmt: skip
            if k == 0:
                _check_signals(system, active, P, x, u, sig[0])
        # The command in force at t_i - tau, for each fine step and each delayed effect
        # (without a delay, this tick's).
        t_steps = t + offsets
        if delayed:
            idx = np.floor((t_steps[:, None] - start - delays[None, :]) / period + 1e-9)
            ulag[:] = cmd_u[np.clip(idx.astype(int), 0, k)]
        else:
            ulag[:] = u
        rows = no_extra if extra is None else np.ascontiguousarray(extra(t_steps), dtype=float)
        # one segment per tick, or per adversary update with its choice held over it
        chunk = per_tick if adversary is None else -(-per_tick // adversary.updates_per_tick)
        for a in range(0, per_tick, chunk):
            b = min(per_tick, a + chunk)
            part = rows[a:b] if rows.shape[0] else rows
            if adversary is not None:
                base = part if part.shape[0] else np.zeros((b - a, system.nd))
                push = np.asarray(adversary(float(t_steps[a]), x), dtype=float)
                part = np.ascontiguousarray(base + push[None, :])
            sl = slice(k * per_tick + a, k * per_tick + b)
            x, X[sl], D[sl], C[sl] = system.module.plant_segment(
                x, u, ulag[a:b], sig[k], P, active, ou[sl], ou_channel, part, *tab, dt,
                lower, upper, ci, vi,
            )  # fmt: skip
        d_last = D[(k + 1) * per_tick - 1]
    return Truth(
        system=system.name,
        t=start + np.arange(steps) * dt,
        x=X,
        d=D,
        contact=C,
        cmd_t=cmd_t,
        cmd_u=cmd_u,
        signals={n: sig[:, i] for i, n in enumerate(system.signal_names)},
        reference={n: np.asarray(v) for n, v in refs.items()},
        effects=resolved,
        settings={"dt": dt, "duration": duration, "seed": seed, "noise": noise},
    )
