"""Profiles: which topic and field of a log is each variable of a system.

A profile is a small TOML file (``data/profiles/quadrotor.toml`` documents the keys).
Applying it to what :func:`~reachaudit.pipeline.containers.read_log` read gives one time
series per variable, in seconds and the system's units, with the time source reported.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import InputError
from .containers import LogContents, LogError
from .limits import MiB, ReadLimits

_KEYS = {
    "topic", "field", "reduce", "index", "select", "scale", "offset", "time", "hold",
    "optional", "derivative_of", "use", "unit", "lag_of", "time_constant",
}  # fmt: skip
_EXCLUDE_KEYS = {"topic", "field", "equals", "not_equals", "reason", "time"}
#: The highest resampling rate a profile may ask for [Hz].
MAX_RATE = 10_000.0
#: A header stamp further than this from the log time is not the recorder's clock.
MAX_STAMP_OFFSET_S = 1.0


class ProfileError(InputError):
    """A malformed profile: names the file, the variable and the problem."""


@dataclass(frozen=True)
class Variable:
    """How one variable is read: see ``data/profiles/quadrotor.toml`` for the keys."""

    name: str
    topic: str | None = None
    field: str | None = None
    reduce: str | None = None
    index: tuple[int | None, int | None] | None = None
    select: tuple[str, str] | None = None
    scale: float = 1.0
    offset: float = 0.0
    time: str = "auto"
    hold: bool = False
    optional: bool = False
    derivative_of: str | None = None
    use: str = "log"  # with both a topic and derivative_of: which one the residuals take
    lag_of: str | None = None  # a state estimated from a command through a first-order lag
    time_constant: str | None = None  # the system constant [s] of that lag

    def fields(self) -> list[str]:
        """Field paths to read from the topic."""
        if self.field is None:
            return []
        if self.select is None:
            return [self.field]
        parent = self.field.rsplit(".", 1)[0] if "." in self.field else ""
        return [self.field, f"{parent}.{self.select[0]}" if parent else self.select[0]]


@dataclass(frozen=True)
class Exclusion:
    """A rule that takes time out of the audited flight (landed, disarmed): where the
    ``topic``'s ``field`` equals ``equals`` (or differs from ``not_equals``), held from
    each message to the next, the flight is not flight; ``reason`` names it."""

    topic: str
    field: str
    reason: str
    equals: float | None = None
    not_equals: float | None = None
    time: str = "auto"

    def excluded(self, values: np.ndarray) -> np.ndarray:
        """Whether each message's value (N,) puts the vehicle out of flight."""
        if self.equals is not None:
            return values == self.equals
        return values != self.not_equals


@dataclass(frozen=True)
class Profile:
    """A mapping from topics to the variables of one system."""

    name: str
    system: str
    rate: float
    variables: dict[str, Variable]
    source: str
    text: str = field(repr=False, default="")
    exclusions: tuple[Exclusion, ...] = ()
    limits: ReadLimits = field(default_factory=ReadLimits)

    def requests(self) -> dict[str, list[str]]:
        """``{topic: [field paths]}`` to read."""
        out: dict[str, list[str]] = {}
        for v in self.variables.values():
            if v.topic is not None:
                out.setdefault(v.topic, [])
                out[v.topic] += [f for f in v.fields() if f not in out[v.topic]]
        for e in self.exclusions:
            out.setdefault(e.topic, [])
            if e.field not in out[e.topic]:
                out[e.topic].append(e.field)
        return out


def _parse_index(text: str, where: str) -> tuple[int | None, int | None]:
    """``"0:4"`` -> (0, 4), ``"2"`` -> (2, 3), ``":3"`` -> (None, 3)."""
    try:
        if ":" not in text:
            return int(text), int(text) + 1
        lo, hi = text.split(":", 1)
        return (int(lo) if lo else None, int(hi) if hi else None)
    except ValueError:
        raise ProfileError(f"{where}: index {text!r} is not 'a:b' or 'k'") from None


#: The TOML types each key of a variable takes (a string is never a boolean or a number).
_TYPES: dict[str, tuple[type, ...]] = {
    "topic": (str,), "field": (str,), "reduce": (str,), "index": (str, int),
    "select": (dict,), "scale": (int, float), "offset": (int, float), "time": (str,),
    "hold": (bool,), "optional": (bool,), "derivative_of": (str,), "use": (str,),
    "unit": (str,), "lag_of": (str,), "time_constant": (str,),
}  # fmt: skip
#: The largest profile read [bytes].
MAX_PROFILE_BYTES = 1 << 20


def _typed(spec: dict[str, Any], where: str) -> None:
    """Refuse a value of the wrong TOML type, naming the key and what it takes."""
    for key, value in spec.items():
        kinds = _TYPES[key]
        wrong = isinstance(value, bool) and bool not in kinds
        if wrong or not isinstance(value, kinds):
            names = " or ".join(
                {
                    str: "a string",
                    int: "an integer",
                    float: "a number",
                    bool: "true or false",
                    dict: "a table",
                }[k]
                for k in kinds
            )
            raise ProfileError(f"{where}.{key} = {value!r}: must be {names}")  # fmt: skip
        if isinstance(value, float) and not np.isfinite(value):
            raise ProfileError(f"{where}.{key} = {value!r}: must be finite")


def _read_text(read: Any, where: str) -> str:
    """A profile's text (UTF-8, at most :data:`MAX_PROFILE_BYTES`)."""
    data = read()
    if len(data) > MAX_PROFILE_BYTES:
        raise ProfileError(f"{where}: {len(data)} bytes, more than a profile may hold "
                           f"({MAX_PROFILE_BYTES})")  # fmt: skip
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProfileError(
            f"{where}: not UTF-8 text (byte {exc.start}): save it as UTF-8"
        ) from None


def _cycle(variables: dict[str, Variable], name: str) -> list[str] | None:
    """The chain of ``derivative_of`` from ``name`` if it comes back on itself."""
    chain = [name]
    while (up := variables[chain[-1]].derivative_of) is not None and up in variables:
        if up in chain:
            return [*chain[chain.index(up) :], up]
        chain.append(up)
    return None


def load_profile(profile: str | Path) -> Profile:
    """A built-in profile by system name (``quadrotor``) or a profile file."""
    if isinstance(profile, str) and not Path(profile).exists() and "/" not in profile:
        ref = resources.files("reachaudit.data") / "profiles" / f"{profile}.toml"
        if not ref.is_file():
            raise ProfileError(f"no built-in profile {profile!r} and no such file")
        where = f"<builtin profile {profile}>"
        text = _read_text(ref.read_bytes, where)
    else:
        path = Path(profile)
        if not path.is_file():
            raise ProfileError(f"profile {str(profile)!r}: no such file")
        text, where = _read_text(path.read_bytes, str(path)), str(path)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"{where}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ProfileError(f"{where}: nested too deeply to be a profile") from None
    tables = doc.get("variables", {})
    if not isinstance(tables, dict):
        raise ProfileError(f"{where}: variables must be a table ([variables.NAME])")
    for key in ("name", "system"):
        if key in doc and not isinstance(doc[key], str):
            raise ProfileError(f"{where}: {key} = {doc[key]!r}: must be a string")
    variables: dict[str, Variable] = {}
    for name, spec in tables.items():
        vwhere = f"{where}: variables.{name}"
        if not isinstance(spec, dict):
            raise ProfileError(f"{vwhere}: must be a table of keys")
        unknown = set(spec) - _KEYS
        if unknown:
            raise ProfileError(f"{vwhere}: unknown keys {sorted(unknown)}")
        _typed(spec, vwhere)
        if ("topic" in spec) != ("field" in spec):
            raise ProfileError(f"{vwhere}: give both topic and field, or neither")
        if "topic" not in spec and "derivative_of" not in spec and "lag_of" not in spec:
            raise ProfileError(f"{vwhere}: needs a topic and field, derivative_of or lag_of")
        lag = "lag_of" in spec
        if lag != ("time_constant" in spec) or (lag and "topic" in spec):
            raise ProfileError(
                f"{vwhere}: lag_of (the command) and time_constant (the system constant of "
                "the lag [s]) go together, without a topic"
            )
        reduce = spec.get("reduce")
        if reduce not in (None, "mean", "select", "index"):
            raise ProfileError(f"{vwhere}: reduce must be mean, select or index")
        select = spec.get("select")
        if reduce == "select" and (
            not isinstance(select, dict) or set(select) != {"by", "equals"}
            or not all(isinstance(x, str | int) and not isinstance(x, bool)
                       for x in select.values())
        ):  # fmt: skip
            raise ProfileError(f'{vwhere}: reduce = "select" needs select = {{by, equals}}, '
                               "strings")  # fmt: skip
        if spec.get("time", "auto") not in ("auto", "header", "log"):
            raise ProfileError(f"{vwhere}: time must be auto, header or log")
        if spec.get("use", "log") not in ("log", "derivative"):
            raise ProfileError(f'{vwhere}: use must be "log" or "derivative"')
        variables[name] = Variable(
            name=name,
            topic=spec.get("topic"),
            field=spec.get("field"),
            reduce=reduce,
            index=_parse_index(str(spec["index"]), vwhere) if "index" in spec else None,
            select=(str(select["by"]), str(select["equals"])) if reduce == "select" else None,
            scale=float(spec.get("scale", 1.0)),
            offset=float(spec.get("offset", 0.0)),
            time=spec.get("time", "auto"),
            hold=bool(spec.get("hold", False)),
            optional=bool(spec.get("optional", False)),
            derivative_of=spec.get("derivative_of"),
            use=spec.get("use", "log"),
            lag_of=spec.get("lag_of"),
            time_constant=spec.get("time_constant"),
        )
    for v in variables.values():
        if v.derivative_of is not None and v.derivative_of not in variables:
            raise ProfileError(f"{where}: {v.name} is the derivative of unknown {v.derivative_of}")
        if v.derivative_of is not None and (loop := _cycle(variables, v.name)) is not None:
            raise ProfileError(f"{where}: derivative_of goes round in a circle "
                               f"({' -> '.join(loop)}): a variable is the derivative of "
                               "another, never of itself")  # fmt: skip
        if v.lag_of is not None and variables.get(v.lag_of, v).topic is None:
            raise ProfileError(f"{where}: {v.name} lags {v.lag_of}, which no topic gives")
    if "system" not in doc:
        raise ProfileError(f"{where}: missing 'system'")
    rate = doc.get("rate", 100.0)
    if isinstance(rate, bool) or not isinstance(rate, int | float) or not 0 < rate <= MAX_RATE:
        raise ProfileError(f"{where}: rate = {rate!r} Hz: must be a number in (0, {MAX_RATE:g}]")
    return Profile(
        name=str(doc.get("name", Path(where).stem)),
        system=str(doc["system"]),
        rate=float(rate),
        variables=variables,
        source=where,
        text=text,
        limits=_limits(doc.get("limits", {}), where),
        exclusions=_exclusions(doc.get("exclude", []), where),
    )


def _exclusions(items: Any, where: str) -> tuple[Exclusion, ...]:
    """``[[exclude]]`` tables: topic, field, equals or not_equals, reason, time."""
    if not isinstance(items, list):
        raise ProfileError(f"{where}: exclude must be an array of tables ([[exclude]])")
    out = []
    for i, e in enumerate(items):
        ewhere = f"{where}: exclude[{i}]"
        if not isinstance(e, dict) or set(e) - _EXCLUDE_KEYS:
            raise ProfileError(f"{ewhere}: keys are {sorted(_EXCLUDE_KEYS)}")
        if not {"topic", "field", "reason"} <= set(e) or ("equals" in e) == ("not_equals" in e):
            raise ProfileError(f"{ewhere}: needs topic, field, reason and equals or not_equals")
        if e.get("time", "auto") not in ("auto", "header", "log"):
            raise ProfileError(f"{ewhere}: time must be auto, header or log")
        out.append(
            Exclusion(
                str(e["topic"]),
                str(e["field"]),
                str(e["reason"]),
                float(e["equals"]) if "equals" in e else None,
                float(e["not_equals"]) if "not_equals" in e else None,
                str(e.get("time", "auto")),
            )
        )
    return tuple(out)


def _limits(table: Any, where: str) -> ReadLimits:
    """``[limits] chunk_mib = ..., log_mib = ...`` (what a log may decompress to, MiB),
    ``schema_depth``, ``schema_fields`` (how far its schemas may nest and flatten)."""
    counts = {"schema_depth", "schema_fields"}
    if not isinstance(table, dict) or set(table) - {"chunk_mib", "log_mib", *counts}:
        raise ProfileError(f"{where}: [limits] takes chunk_mib and log_mib (MiB), "
                           "schema_depth and schema_fields")  # fmt: skip
    sizes = {}
    for key, value in table.items():
        whole = key in counts
        kinds = int if whole else int | float
        if isinstance(value, bool) or not isinstance(value, kinds) or not 0 < value < 2**53:
            raise ProfileError(f"{where}: limits.{key} = {value!r}: must be a positive "
                               + ("whole number" if whole else "number"))  # fmt: skip
        if whole:
            sizes[key] = int(value)
        else:
            sizes[key.removesuffix("_mib") + "_bytes"] = int(value * MiB)
    return ReadLimits(**sizes)


@dataclass
class Series:
    """One variable read from a log: times in ns since the epoch, values as floats."""

    name: str
    topic: str
    t_ns: np.ndarray
    values: np.ndarray
    time_source: str
    hold: bool
    warnings: list[str] = field(default_factory=list)


def _reduce(var: Variable, raw: list[Any], names: list[Any] | None, where: str) -> np.ndarray:
    """One number per message from the field's value (a number or an array)."""
    if var.reduce is None:
        try:
            return np.asarray(raw, dtype=np.float64)
        except (TypeError, ValueError):
            raise LogError(where, f"field {var.field!r} is not a number; use reduce") from None
    lo, hi = var.index if var.index is not None else (None, None)
    lengths = set(map(len, raw))
    if len(lengths) == 1 and (names is None or names.count(names[0]) == len(names)):
        # every message alike (the usual case): one vectorised step
        arr = np.asarray(raw, dtype=np.float64).reshape(len(raw), -1)
        if var.reduce == "select":
            assert names is not None and var.select is not None
            labels = list(names[0]) if names else []
            if var.select[1] not in labels or labels.index(var.select[1]) >= arr.shape[1]:
                return np.full(len(raw), np.nan)
            return arr[:, labels.index(var.select[1])]
        part = arr[:, lo:hi]
        if part.shape[1] == 0:
            return np.full(len(raw), np.nan)
        return part.mean(axis=1) if var.reduce == "mean" else part[:, 0]
    out = np.full(len(raw), np.nan)
    for i, value in enumerate(raw):
        arr = np.asarray(value, dtype=np.float64).ravel()
        if var.reduce == "select":
            assert names is not None and var.select is not None
            labels = list(names[i])
            if var.select[1] in labels and labels.index(var.select[1]) < len(arr):
                out[i] = arr[labels.index(var.select[1])]
            continue
        part = arr[lo:hi]
        if len(part):
            out[i] = part.mean() if var.reduce == "mean" else part[0]
    return out


def _times(var: Variable, data: Any, path: Path) -> tuple[np.ndarray, str, list[str]]:
    """Which clock to use for this topic, following the variable's ``time`` setting."""
    warnings: list[str] = []
    if var.time == "log" or data.stamp_ns is None:
        if var.time == "header":
            raise LogError(path, "time = 'header' but the type has no header", var.topic)
        return data.log_ns, "log", warnings
    stamp = data.stamp_ns
    offset = np.median((data.log_ns - stamp) / 1e9) if len(stamp) else 0.0
    if var.time == "auto":
        if np.all(stamp == 0):
            warnings.append(f"{var.topic}: header stamps are all zero; using log time")
            return data.log_ns, "log", warnings
        if abs(offset) > MAX_STAMP_OFFSET_S:
            warnings.append(
                f"{var.topic}: header stamps are {offset:.3g} s from the log time "
                "(another clock, e.g. simulation time); using log time"
            )
            return data.log_ns, "log", warnings
        if np.any(stamp == 0):
            warnings.append(f"{var.topic}: {int(np.sum(stamp == 0))} zero header stamps dropped")
    return stamp, "header", warnings


def apply_exclusions(profile: Profile, contents: LogContents) -> list[Series]:
    """Per exclusion rule whose topic the log has, a held series that is 1 where the
    vehicle is out of flight (landed, disarmed) and 0 in flight; ``name`` is the reason."""
    out = []
    for e in profile.exclusions:
        data = contents.topics.get(e.topic)
        if data is None or len(data.log_ns) == 0 or e.field not in data.fields:
            continue
        var = Variable(e.reason, e.topic, e.field, time=e.time)
        values = _reduce(var, data.fields[e.field], None, str(contents.path))
        t_ns, source, warnings = _times(var, data, contents.path)
        flags = e.excluded(values).astype(np.float64)
        out.append(Series(e.reason, e.topic, t_ns, flags, source, True, warnings))
    return out


def apply_profile(profile: Profile, contents: LogContents) -> dict[str, Series]:
    """One :class:`Series` per variable found (derived variables are not included).

    Raises :class:`LogError` naming the file and topic when a required topic is missing.
    """
    out: dict[str, Series] = {}
    for var in profile.variables.values():
        if var.topic is None:
            continue
        data = contents.topics.get(var.topic)
        if data is None or len(data.log_ns) == 0:
            if var.optional or var.derivative_of is not None:
                continue
            present = ", ".join(f"{t} ({m})" for t, m in sorted(contents.available.items()))
            raise LogError(
                contents.path,
                f"required topic {var.topic} (variable {var.name}) is not in the log; "
                f"topics present: {present or 'none'}. Map your topics with --profile FILE"
                + (
                    " (the built-in profile for PX4 ULog files: px4-quadrotor)."
                    if contents.container == "PX4 ULog"
                    else "."
                ),
            )
        names = data.fields.get(var.fields()[1]) if var.select else None
        values = _reduce(var, data.fields[var.field], names, str(contents.path))
        values = values * var.scale + var.offset
        t_ns, source, warnings = _times(var, data, contents.path)
        keep = ~((t_ns == 0) & (source == "header"))
        if np.all(np.isnan(values)):
            if var.derivative_of is not None:
                continue  # e.g. empty velocity arrays: differentiate instead
            if not var.optional:
                raise LogError(
                    contents.path,
                    f"variable {var.name}: field {var.field} holds no values",
                    var.topic,
                )
            continue
        out[var.name] = Series(
            var.name, var.topic, t_ns[keep], values[keep], source, var.hold, warnings
        )
    return out
