"""System models: a TOML data file plus the Numba functions compiled from it.

A :class:`System` is what every stage asks for the dynamics
``xdot = h(x) + g(x) u + G_d(x) d``, the constraint ``l(x)``, the boxes ``U`` and ``D0``,
names, units, the default grid, rates and the vocabulary of unmodelled effects.
"""

from __future__ import annotations

import hashlib
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from ..core.errors import InputError
from . import codegen, expr
from .errors import SystemFileError

BUILTIN = ("quadrotor", "cartpole", "quadrotor_thrust")


@dataclass(frozen=True)
class Param:
    """A scalar effect parameter with its physical range."""

    name: str
    default: float
    lo: float
    hi: float
    unit: str


@dataclass(frozen=True)
class Effect:
    """One unmodelled effect: its residual on one disturbance channel.

    ``value(x, u, ulag, sig, p)`` is a Numba function of one state ``x`` (n,), control
    ``u`` (m,), control delayed by the delay parameter ``ulag`` (m,), signals ``sig`` and
    parameters ``p`` (in the order of ``params``); ``batch`` is its row-parallel form
    over arrays of shape (N, .).
    """

    name: str
    index: int
    channel: int
    channel_name: str
    description: str
    params: tuple[Param, ...]
    delay_param: str | None
    value: Any
    batch: Any

    def defaults(self) -> np.ndarray:
        """The default parameter vector."""
        return np.array([p.default for p in self.params], dtype=np.float64)


def _tracked(doc: dict[str, Any], states: tuple[str, ...], path: str) -> str | None:
    """``[task] tracked``: a state name, checked."""
    name = doc.get("task", {}).get("tracked")
    if name is not None and name not in states:
        raise SystemFileError(f"{path}: task.tracked = {name!r} is not a state")
    return name


@dataclass(frozen=True)
class System:
    """A control-affine system with box control, box disturbance prior and constraint."""

    name: str
    description: str
    source: str
    digest: str
    constants: dict[str, float]
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    periodic: np.ndarray
    control_names: tuple[str, ...]
    u_min: np.ndarray
    u_max: np.ndarray
    channel_names: tuple[str, ...]
    d_prior_lo: np.ndarray
    d_prior_hi: np.ndarray
    signal_names: tuple[str, ...]
    grid_min: np.ndarray
    grid_max: np.ndarray
    grid_shape: tuple[int, ...]
    gp_inputs: tuple[str, ...]
    lambda_L: float
    tracked: str | None  # the state the task's reference ``ref`` is for (cost, plots)
    rates: dict[str, float]
    effects: dict[str, Effect]
    simulator: dict[str, Any]
    module: ModuleType = field(repr=False)
    variant: str | None = None
    text: str = field(default="", repr=False)
    l_unit: str = ""  # the unit of l(x), so of a depth outside K ([constraint] unit)

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        """Pickled as its file's text (and its simulator settings, which a study may
        change): a worker process rebuilds and compiles it once."""
        return _unpickle, (self.text, self.source, self.variant, self.simulator)

    # The compiled dynamics; Numba functions usable inside other @njit code.
    @property
    def h(self) -> Any:
        """``h(x) -> (n,)`` drift."""
        return self.module.h

    @property
    def g(self) -> Any:
        """``g(x) -> (n, m)`` control matrix."""
        return self.module.g

    @property
    def gd(self) -> Any:
        """``gd(x) -> (n, k)`` disturbance channels G_d."""
        return self.module.gd

    @property
    def l(self) -> Any:
        """``l(x) -> float``, >= 0 inside K."""
        return self.module.l

    @property
    def f(self) -> Any:
        """``f(x, u, d) -> (n,)`` full vector field."""
        return self.module.f

    @property
    def nx(self) -> int:
        """Number of states n."""
        return len(self.state_names)

    @property
    def nu(self) -> int:
        """Number of controls m."""
        return len(self.control_names)

    @property
    def nd(self) -> int:
        """Number of disturbance channels k."""
        return len(self.channel_names)

    @property
    def learned_channels(self) -> tuple[str, ...]:
        """Channels whose prior box has width: the ones a GP learns (a zero-width prior is
        a channel the model says is exactly known)."""
        width = self.d_prior_hi - self.d_prior_lo
        return tuple(c for c, w in zip(self.channel_names, width, strict=True) if w > 0)

    def state_index(self, name: str) -> int:
        """Index of a state by name, with a clear error."""
        try:
            return self.state_names.index(name)
        except ValueError:
            raise InputError(f"system {self.name!r} has no state {name!r}") from None

    def channel_index(self, name: str) -> int:
        """Index of a disturbance channel by name, with a clear error."""
        try:
            return self.channel_names.index(name)
        except ValueError:
            raise InputError(f"system {self.name!r} has no channel {name!r}") from None

    def effect(self, name: str) -> Effect:
        """An effect of the vocabulary by name, with a clear error."""
        if name not in self.effects:
            known = ", ".join(self.effects)
            raise InputError(f"system {self.name!r} has no effect {name!r} (known: {known})")
        return self.effects[name]

    def dynamics_batch(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``h``, ``g``, ``G_d`` at states ``X`` (N, n): shapes (N, n), (N, n, m), (N, n, k)."""
        return self.module.hgd_batch(np.ascontiguousarray(X, dtype=np.float64))

    def l_batch(self, X: np.ndarray) -> np.ndarray:
        """The constraint function at states ``X`` (N, n), shape (N,)."""
        return self.module.l_batch(np.ascontiguousarray(X, dtype=np.float64))

    def contact_batch(self, X: np.ndarray) -> np.ndarray:
        """Whether each state of ``X`` (N, n) touches a wall (floor, ceiling, end stop)."""
        return self.module.contact_batch(np.ascontiguousarray(X, dtype=np.float64))

    def collision_batch(self, X: np.ndarray) -> np.ndarray:
        """Whether each state of ``X`` (N, n) is a physical collision, shape (N,)."""
        return self.module.collision_batch(np.ascontiguousarray(X, dtype=np.float64))

    def collision(self, x: np.ndarray) -> bool:
        """Whether state ``x`` is a physical collision (floor contact, end stop)."""
        return bool(self.module.collision(np.asarray(x, dtype=np.float64)))


def _require(table: dict[str, Any], key: str, where: str) -> Any:
    if key not in table:
        raise SystemFileError(f"{where}: missing required key {key!r}")
    return table[key]


def resolve_constants(raw: dict[str, Any], where: str) -> dict[str, float]:
    """The constants' values from the file's numbers and expressions, in file order."""
    values: dict[str, float] = {}
    for name, text in raw.items():
        codegen.check_identifier(name, f"{where}: constants")
        value = expr.evaluate(text, values, f"{where}: constants.{name}")
        values[name] = codegen.check_number(value, f"{where}: constants.{name}")
    return values


def _named_list(doc: dict[str, Any], key: str, where: str) -> list[dict[str, Any]]:
    items = _require(doc, key, where)
    if not isinstance(items, list) or not items:
        raise SystemFileError(f"{where}: {key!r} must be a non-empty list of tables")
    for i, item in enumerate(items):
        if not isinstance(item, dict) or "name" not in item:
            raise SystemFileError(f"{where}: {key}[{i}] needs a 'name'")
        codegen.check_identifier(item["name"], f"{where}: {key}[{i}]")
    return items


def _check_matrix(rows: Any, n: int, k: int, key: str, where: str) -> tuple[tuple[str, ...], ...]:
    if not isinstance(rows, list) or len(rows) != n or any(len(r) != k for r in rows):
        raise SystemFileError(f"{where}: {key} must be a {n} x {k} list of expressions")
    return tuple(tuple(str(v) for v in r) for r in rows)


def system_file_text(system: str | Path) -> tuple[str, str]:
    """The text of a built-in system (by name) or of a system file, and where it is from."""
    if isinstance(system, str) and system in BUILTIN:
        ref = resources.files("reachaudit.data") / "systems" / f"{system}.toml"
        return ref.read_text(), f"<builtin {system}>"
    path = Path(system)
    if not path.is_file():
        raise SystemFileError(
            f"system {str(system)!r} is neither a built-in ({', '.join(BUILTIN)}) nor a file"
        )
    try:
        return path.read_bytes().decode("utf-8"), str(path)
    except UnicodeDecodeError as exc:
        why = f"{path}: not UTF-8 text (byte {exc.start}): save it as UTF-8"
        raise SystemFileError(why) from None


def parse_system_spec(spec: str) -> tuple[str, str | None]:
    """Split ``"quadrotor:experiment2"`` into the system and the variant."""
    if ":" in spec and not Path(spec).exists():
        base, variant = spec.rsplit(":", 1)
        return base, variant or None
    return spec, None


def load_system(system: str | Path, variant: str | None = None) -> System:
    """Load a built-in system by name or a user's system file, and compile it.

    ``system`` may carry the variant after a colon (``"quadrotor:experiment2"``).
    """
    if variant is None and isinstance(system, str):
        system, variant = parse_system_spec(system)
    text, where = system_file_text(system)
    return system_from_text(text, where, variant)


#: Systems built in this process, by (text, where, variant): a worker that receives many
#: tasks of one system compiles it once.
_BUILT: dict[tuple[str, str, str | None], System] = {}


def system_from_text(text: str, where: str, variant: str | None = None) -> System:
    """The system of a system file's ``text`` (``where`` names it in errors)."""
    key = (text, where, variant)
    if key not in _BUILT:
        try:
            _BUILT[key] = _build(text, where, variant)
        except SystemFileError:
            raise
        except (TypeError, ValueError, KeyError, IndexError, AttributeError) as exc:
            # a value of the wrong kind (a string for a number, a table for a list)
            why = f"{type(exc).__name__}: {exc}"
            raise SystemFileError(f"{where}: a value has the wrong type or shape ({why})") from exc
    return _BUILT[key]


def _unpickle(text: str, where: str, variant: str | None, simulator: dict[str, Any]) -> System:
    system = system_from_text(text, where, variant)
    return system if simulator == system.simulator else replace(system, simulator=simulator)


def _build(text: str, where: str, variant: str | None) -> System:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SystemFileError(f"{where}: not valid TOML: {exc}") from None
    except RecursionError:
        raise SystemFileError(f"{where}: nested too deeply to be a system file") from None
    raw_constants = dict(doc.get("constants", {}))
    priors_override: dict[str, Any] = {}
    simulator = dict(doc.get("simulator", {}))
    if variant is not None:
        variants = doc.get("variants", {})
        if variant not in variants:
            known = ", ".join(variants) or "none"
            raise SystemFileError(f"{where}: no variant {variant!r} (known: {known})")
        raw_constants |= variants[variant].get("constants", {})
        priors_override = variants[variant].get("priors", {})
        for key, value in variants[variant].get("simulator", {}).items():
            old = simulator.get(key)
            both = isinstance(old, dict) and isinstance(value, dict)
            simulator[key] = {**old, **value} if both else value
    constants = resolve_constants(raw_constants, where)

    states = _named_list(doc, "states", where)
    controls = _named_list(doc, "controls", where)
    channels = _named_list(doc, "channels", where)
    signals = dict(doc.get("signals", {}))
    dyn = _require(doc, "dynamics", where)
    definitions = dict(dyn.get("definitions", {}))
    for n in signals:
        codegen.check_identifier(n, f"{where}: signals")
    for n in definitions:
        codegen.check_identifier(n, f"{where}: dynamics.definitions")
    names = [
        *constants,
        *(s["name"] for s in states),
        *(c["name"] for c in controls),
        *signals,
        *definitions,
    ]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise SystemFileError(f"{where}: names used twice: {', '.join(sorted(dup))}")
    n, m, k = len(states), len(controls), len(channels)

    h = _require(dyn, "h", where)
    if not isinstance(h, list) or len(h) != n:
        raise SystemFileError(f"{where}: dynamics.h must list {n} expressions, one per state")
    cons = _require(doc, "constraint", where)

    effect_sources: list[codegen.EffectSource] = []
    effect_meta: list[tuple[str, int, str, tuple[Param, ...]]] = []
    channel_names = tuple(c["name"] for c in channels)
    for ename, e in doc.get("effects", {}).items():
        codegen.check_identifier(ename, f"{where}: effects")
        ewhere = f"{where}: effects.{ename}"
        ch = _require(e, "channel", ewhere)
        if ch not in channel_names:
            raise SystemFileError(f"{ewhere}: unknown channel {ch!r}")
        params = tuple(
            Param(
                pn,
                float(_require(pv, "default", f"{ewhere}.params.{pn}")),
                float(pv.get("min", -np.inf)),
                float(pv.get("max", np.inf)),
                str(pv.get("unit", "")),
            )
            for pn, pv in e.get("params", {}).items()
        )
        clash = {p.name for p in params} & set(names)
        if clash:
            raise SystemFileError(f"{ewhere}: parameter names shadow system names: {clash}")
        body = expr.parse(_require(e, "expr", ewhere), f"{ewhere}.expr")
        delay = expr.delay_params(body)
        if len(set(delay)) > 1:
            raise SystemFileError(f"{ewhere}: at most one delay parameter per effect")
        effect_sources.append(
            codegen.EffectSource(
                ename,
                channel_names.index(ch),
                tuple(p.name for p in params),
                tuple((dn, str(dv)) for dn, dv in e.get("definitions", {}).items()),
                str(e["expr"]),
                delay[0] if delay else None,
            )
        )
        effect_meta.append((ename, channel_names.index(ch), str(e.get("description", "")), params))

    state_names = tuple(s["name"] for s in states)
    src = codegen.ModelSource(
        name=str(doc.get("name", Path(where).stem)),
        states=tuple(s["name"] for s in states),
        controls=tuple(c["name"] for c in controls),
        channels=channel_names,
        signals=tuple(signals),
        constants=tuple(constants.items()),
        definitions=tuple((dn, str(dv)) for dn, dv in definitions.items()),
        h=tuple(str(v) for v in h),
        g=_check_matrix(_require(dyn, "g", where), n, m, "dynamics.g", where),
        gd=_check_matrix(_require(dyn, "gd", where), n, k, "dynamics.gd", where),
        l=str(_require(cons, "l", where)),
        collision=str(cons.get("collision", "0 > 1")),
        contact=str(cons.get("contact", "0 > 1")),
        effects=tuple(effect_sources),
        turbulence_std=str(doc.get("simulator", {}).get("turbulence", {}).get("std", "0")),
        impact=tuple(
            (state_names.index(sn), str(sv))
            for sn, sv in doc.get("simulator", {}).get("contact", {}).get("on_impact", {}).items()
            if sn in state_names
        ),
        where=where,
    )
    module = codegen.load_module(codegen.generate(src))
    effects = {
        ename: Effect(
            ename,
            i,
            ch,
            channel_names[ch],
            desc,
            params,
            effect_sources[i].delay_param,
            getattr(module, f"effect_{i}"),
            getattr(module, f"effect_{i}_batch"),
        )
        for i, (ename, ch, desc, params) in enumerate(effect_meta)
    }

    def prior(c: dict[str, Any]) -> tuple[float, float]:
        lo, hi = priors_override.get(c["name"], _require(c, "prior", f"{where}: channel"))
        if lo > hi:
            raise SystemFileError(f"{where}: prior of channel {c['name']!r} has min > max")
        return float(lo), float(hi)

    for c in controls:
        if float(_require(c, "min", where)) > float(_require(c, "max", where)):
            raise SystemFileError(f"{where}: control {c['name']!r} has min > max")
    grid = _require(doc, "grid", where)
    grid_min = np.asarray(_require(grid, "min", where), dtype=np.float64)
    grid_max = np.asarray(_require(grid, "max", where), dtype=np.float64)
    shape = tuple(int(v) for v in _require(grid, "shape", where))
    if not (len(grid_min) == len(grid_max) == len(shape) == n) or np.any(grid_max <= grid_min):
        raise SystemFileError(f"{where}: grid min/max/shape must have {n} entries, min < max")
    gp_inputs = tuple(doc.get("gp", {}).get("inputs", [s["name"] for s in states]))
    unknown = set(gp_inputs) - set(src.states)
    if unknown:
        raise SystemFileError(f"{where}: gp.inputs names unknown states {sorted(unknown)}")

    return System(
        name=src.name,
        description=str(doc.get("description", "")),
        source=where,
        digest=hashlib.sha256((text + f"\n#variant={variant}").encode()).hexdigest(),
        constants=constants,
        state_names=src.states,
        state_units=tuple(str(s.get("unit", "")) for s in states),
        periodic=np.array([bool(s.get("periodic", False)) for s in states]),
        control_names=src.controls,
        u_min=np.array([float(c["min"]) for c in controls]),
        u_max=np.array([float(c["max"]) for c in controls]),
        channel_names=channel_names,
        d_prior_lo=np.array([prior(c)[0] for c in channels]),
        d_prior_hi=np.array([prior(c)[1] for c in channels]),
        signal_names=src.signals,
        grid_min=grid_min,
        grid_max=grid_max,
        grid_shape=shape,
        gp_inputs=gp_inputs,
        lambda_L=float(doc.get("supervisor", {}).get("lambda_L", 0.1)),
        l_unit=str(cons.get("unit", "")),
        tracked=_tracked(doc, src.states, where),
        rates={k2: float(v) for k2, v in doc.get("rates", {}).items()},
        effects=effects,
        simulator=simulator,
        module=module,
        variant=variant,
        text=text,
    )
