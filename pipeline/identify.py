"""Nominal parameters from the logs: least squares on the residual equations.

A real vehicle's nominal model is not known in advance. The system file marks the
constants a fit may change (``[identify] name = { min, max }``); with ``theta`` those
constants and every constant derived from them re-resolved, the rows of the dynamics that
a disturbance channel acts on are compared with the ingested derivatives,

    r_i(theta) = (xdot_i - h_i(x; theta) - g_i(x; theta) u) / s_i

on every valid sample of every flight (``s_i`` the robust spread of the nominal residual
of row ``i``, so rows of different units weigh alike), and ``theta`` minimises
``sum r^2`` within its bounds (:func:`scipy.optimize.least_squares`, trust region). A
state the profile estimates from a command (``lag_of``) is recomputed from the filtered
command with each ``theta``'s time constant (the filter and the lag are both linear and
time-invariant, so they commute). The model is evaluated at the smoothed states: exact
for terms linear in them (quadrotor_thrust's), an approximation of the residual's
filtered terms (:mod:`.residuals`) for the others.

The samples are correlated (every sample is a smoothed estimate, and the disturbance
left over is coloured), so the Gauss-Newton covariance ``s^2 (J^T J)^-1`` is widened by
the residuals' integrated autocorrelation time ``t_int = 1 + 2 sum_k rho_k`` (summed over
the initial positive sequence): ``N / t_int`` is the effective number of independent
samples, never more than the slowest logged state's own samples (a position logged at
10 Hz and resampled at 100 Hz holds a tenth of what its rows suggest). Intervals are
``theta +/- 1.96 sigma``; derived constants get theirs by the delta method. A parameter
that ends at its bound, or whose 95% half-width is more than a tenth of its range (the
flights do not excite it), is kept at its nominal value and the others are fitted again
without it, until every free parameter is determined: the system file written never
carries a value the data did not support. Two parameters correlated above 0.95 in the
first fit (the data cannot tell them apart) are warned about.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import polars as pl
import scipy.optimize

from ..core.errors import InputError
from ..systems import System
from ..systems.expr import vectorised
from ..systems.model import resolve_constants
from . import align
from .conformal import integrated_time
from .profiles import Profile

#: Two-sided 95% normal quantile.
Z95 = 1.959963984540054
#: A parameter whose 95% half-width is above this fraction of its range is not excited.
EXCITED = 0.1
#: Above this |correlation| two parameters are reported as not separable.
CORRELATED = 0.95


@dataclass(frozen=True)
class Bound:
    """The range an identifiable constant is searched in."""

    name: str
    lo: float
    hi: float


@dataclass
class Identification:
    """What a fit found: per parameter the value, sigma and 95% interval (or, where the
    data do not determine it, ``identified: false``, the nominal and ``when_free``: what
    the fit gave with it free), derived constants, fit quality and warnings."""

    parameters: dict[str, dict[str, Any]]
    derived: dict[str, dict[str, float]]
    quality: dict[str, Any]
    warnings: list[str] = field(default_factory=list)

    def values(self) -> dict[str, float]:
        """Each parameter's value in the system file written: identified, or nominal."""
        return {k: float(v["value"]) for k, v in self.parameters.items()}

    def as_dict(self) -> dict[str, Any]:
        """JSON-able form (identify.json)."""
        return {
            "parameters": self.parameters,
            "derived": self.derived,
            "quality": self.quality,
            "warnings": self.warnings,
        }


def _document(system: System) -> dict[str, Any]:
    return tomllib.loads(system.text) if system.text else {}


def raw_constants(system: System) -> dict[str, Any]:
    """The system file's constants as written (numbers and expressions), variant applied."""
    doc = _document(system)
    raw = dict(doc.get("constants", {}))
    if system.variant is not None:
        raw |= doc.get("variants", {}).get(system.variant, {}).get("constants", {})
    return raw


def identifiable(system: System) -> list[Bound]:
    """The constants ``[identify]`` lets a fit change, with their ranges."""
    table = _document(system).get("identify", {})
    out = []
    for name, spec in table.items():
        if name not in system.constants:
            raise InputError(f"{system.source}: [identify] names {name!r}, not a constant")
        if not isinstance(spec, dict) or not {"min", "max"} <= set(spec):
            raise InputError(f"{system.source}: [identify] {name} needs min and max")
        lo, hi = float(spec["min"]), float(spec["max"])
        if not lo < hi:
            raise InputError(f"{system.source}: [identify] {name}: min must be below max")
        out.append(Bound(name, lo, hi))
    if not out:
        raise InputError(
            f"system {system.name!r} marks no constant as identifiable: add an [identify] "
            "table (name = { min = ..., max = ... }) to its system file"
        )
    return out


class _Model:
    """The rows of ``h + g u`` that a channel acts on, as array functions of the states,
    controls and constants."""

    def __init__(self, system: System) -> None:
        doc = _document(system)
        dyn = doc["dynamics"]
        self.system = system
        names = [*system.constants, *system.state_names, *system.control_names]
        self.definitions = []
        for dn, text in dyn.get("definitions", {}).items():
            self.definitions.append((dn, vectorised(str(text), names, f"definitions.{dn}")))
            names.append(dn)
        gd = np.array([[str(v) != "0" for v in row] for row in dyn["gd"]])
        self.rows = [i for i in range(system.nx) if gd[i].any()]
        self.h = {i: vectorised(str(dyn["h"][i]), names, f"h[{i}]") for i in self.rows}
        self.g = {i: [vectorised(str(v), names, f"g[{i}]") for v in dyn["g"][i]] for i in self.rows}

    def rates(self, constants: dict[str, float], X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """``h_i + g_i u`` (N, len(rows)) of the channel rows at states X and controls U."""
        values: dict[str, Any] = dict(constants)
        values |= {n: X[:, i] for i, n in enumerate(self.system.state_names)}
        values |= {n: U[:, j] for j, n in enumerate(self.system.control_names)}
        for dn, fn in self.definitions:
            values[dn] = fn(values)
        out = np.empty((len(X), len(self.rows)))
        for k, i in enumerate(self.rows):
            rate = self.h[i](values) + sum(g(values) * U[:, j] for j, g in enumerate(self.g[i]))
            out[:, k] = np.broadcast_to(rate, len(X))
        return out


@dataclass
class _Data:
    """The fit's samples: per flight and segment the filtered states, controls and
    derivatives, with the times and validity."""

    pieces: list[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]

    @classmethod
    def from_tables(cls, system: System, tables: list[tuple[str, pl.DataFrame]]) -> _Data:
        pieces = []
        for fid, res in tables:
            for _, seg in res.group_by("segment", maintain_order=True):
                pieces.append(
                    (
                        fid,
                        seg["t"].to_numpy(),
                        seg.select(system.state_names).to_numpy().astype(np.float64),
                        seg.select(system.control_names).to_numpy().astype(np.float64),
                        seg.select([f"xdot_{n}" for n in system.state_names])
                        .to_numpy()
                        .astype(np.float64),
                        seg["valid"].to_numpy().astype(bool),
                    )
                )
        return cls(pieces)


def fit_parameters(
    system: System,
    profile: Profile,
    tables: list[tuple[str, pl.DataFrame]],
    logged_samples: int | None = None,
) -> Identification:
    """Fit ``system``'s identifiable constants to ingested flights' residual tables
    (``(flight id, residuals)``, as ingest writes them with ``profile``).
    ``logged_samples``: how many samples the slowest logged state had in all; the
    effective sample count never exceeds it (a 10 Hz position resampled at 100 Hz holds
    a tenth of the information its samples suggest)."""
    bounds = identifiable(system)
    model = _Model(system)
    data = _Data.from_tables(system, tables)
    raw = raw_constants(system)
    names = [b.name for b in bounds]
    lo = np.array([b.lo for b in bounds])
    hi = np.array([b.hi for b in bounds])
    theta0 = np.array([system.constants[n] for n in names])
    lags = [
        (system.state_index(v.name), v.time_constant, system.control_names.index(v.lag_of))
        for v in profile.variables.values()
        if v.lag_of is not None and v.name in system.state_names
    ]
    valid = sum(int(p[5].sum()) for p in data.pieces)
    if valid < 10 * len(names):
        raise InputError(
            f"{valid} valid residual samples in all: too few to fit {len(names)} parameters "
            "(the flights are too short, or mostly flagged: see ingest.json)"
        )

    def constants(theta: np.ndarray) -> dict[str, float]:
        over = dict(raw) | {n: float(v) for n, v in zip(names, theta, strict=True)}
        return resolve_constants(over, system.source)

    def errors(theta: np.ndarray) -> list[np.ndarray]:
        """Per piece the (valid samples, rows) error ``xdot - h - g u``."""
        c = constants(theta)
        out = []
        for _, t, X, U, Xdot, ok in data.pieces:
            if lags:
                X = X.copy()
                for i, tc, j in lags:
                    X[:, i] = align.lag_of_samples(t, U[:, j], c[tc])
            rate = model.rates(c, X, U)
            out.append((Xdot[:, model.rows] - rate)[ok])
        return out

    nominal = np.concatenate(errors(theta0))
    med = np.median(nominal, axis=0)
    scale = 1.4826 * np.median(np.abs(nominal - med), axis=0)
    scale = np.where(scale > 0, scale, 1.0)

    def solve(free: list[int]) -> tuple[np.ndarray, np.ndarray, float, Any]:
        """Least squares over the ``free`` parameters, the others at their nominal: the
        full parameter vector, the free ones' covariance (widened) and the fit."""

        def fun(part: np.ndarray) -> np.ndarray:
            theta = theta0.copy()
            theta[free] = part
            return (np.concatenate(errors(theta)) / scale).ravel()

        flo, fhi = lo[free], hi[free]
        start = np.clip(theta0[free], flo + 1e-9 * (fhi - flo), fhi - 1e-9 * (fhi - flo))
        sol = scipy.optimize.least_squares(fun, start, bounds=(flo, fhi), x_scale="jac")
        theta = theta0.copy()
        theta[free] = sol.x
        per_piece = [e / scale for e in errors(theta)]
        t_int = float(np.mean([integrated_time(e[:, k]) for e in per_piece if len(e) > 8
                               for k in range(e.shape[1])] or [1.0]))  # fmt: skip
        rows = sum(len(e) for e in per_piece)
        if logged_samples:
            t_int = max(t_int, rows / logged_samples)
        s2 = float(sol.fun @ sol.fun) / max(len(sol.fun) - len(free), 1)
        try:
            cov = np.linalg.inv(sol.jac.T @ sol.jac) * s2 * t_int
        except np.linalg.LinAlgError:
            cov = np.full((len(free), len(free)), np.inf)
        return theta, cov, t_int, sol

    def judged(k: int, value: float, sd: float) -> dict[str, Any]:
        b = bounds[k]
        half = Z95 * sd
        return {
            "value": value,
            "sigma": sd,
            "ci95": [value - half, value + half],
            "at_bound": bool(min(value - b.lo, b.hi - value) <= 1e-3 * (b.hi - b.lo)),
            "excited": bool(np.isfinite(half) and half <= EXCITED * (b.hi - b.lo)),
        }

    # Fit all; fix at the nominal every parameter that ends at a bound or is not excited,
    # and refit the others, until every free one is determined (or none is left).
    free = list(range(len(names)))
    warnings: list[str] = []
    params: dict[str, dict[str, Any]] = {}
    first_corr: np.ndarray | None = None
    while True:
        theta, cov, t_int, sol = solve(free)
        sigma = np.sqrt(np.clip(np.diag(cov), 0.0, np.inf))
        if first_corr is None:
            with np.errstate(invalid="ignore", divide="ignore"):
                first_corr = cov / np.outer(sigma, sigma)
        verdicts = {k: judged(k, float(theta[k]), float(sigma[i])) for i, k in enumerate(free)}
        bad = [k for k, v in verdicts.items() if v["at_bound"] or not v["excited"]]
        for k in bad:
            b, v = bounds[k], verdicts[k]
            lo95, hi95 = v["ci95"]
            why = (
                f"ends at its bound ({v['value']:.4g} in [{b.lo:g}, {b.hi:g}]: the flights pull "
                "it further than the model allows)" if v["at_bound"] else
                f"is not excited by these flights (its 95% interval [{lo95:.4g}, {hi95:.4g}] "
                f"is wider than a fifth of its search range [{b.lo:g}, {b.hi:g}])"
            )  # fmt: skip
            warnings.append(f"{b.name} {why}: kept at its nominal {theta0[k]:.4g}; fly a "
                            "manoeuvre that moves it to identify it")  # fmt: skip
            params[b.name] = {
                "value": float(theta0[k]), "identified": False, "sigma": None,
                "ci95": None, "nominal": float(theta0[k]), "min": b.lo, "max": b.hi,
                "at_bound": v["at_bound"], "excited": v["excited"], "when_free": v,
            }  # fmt: skip
        if not bad or len(bad) == len(free):
            break
        free = [k for k in free if k not in bad]
    for k, v in verdicts.items():
        if k not in bad:
            b = bounds[k]
            params[b.name] = {**v, "identified": True, "nominal": float(theta0[k]),
                              "min": b.lo, "max": b.hi}  # fmt: skip
    params = {n: params[n] for n in names}
    assert first_corr is not None
    for a in range(len(names)):
        for c in range(a + 1, len(names)):
            rho = first_corr[a, c]
            if np.isfinite(rho) and abs(rho) > CORRELATED:
                warnings.append(
                    f"{names[a]} and {names[c]} are correlated {rho:+.3f}: these flights "
                    "cannot tell them apart"
                )
    fixed = [k for k in range(len(names)) if not params[names[k]]["identified"]]
    cov_full = np.zeros((len(names), len(names)))
    kept = [k for k in range(len(names)) if k not in fixed]
    if kept:  # the last fit's free parameters are exactly the identified ones
        cov_full[np.ix_(kept, kept)] = cov
    n, p = len(sol.fun), len(names)
    theta = np.array([params[nm]["value"] for nm in names])
    derived = _derived(system, raw, names, theta, cov_full)
    fitted = np.concatenate(errors(theta))
    xdot = np.concatenate([Xdot[ok][:, model.rows] for *_, Xdot, ok in data.pieces])
    quality: dict[str, Any] = {
        "samples": int(n // len(model.rows)),
        "effective_samples": round(n / len(model.rows) / t_int, 1),
        "integrated_autocorrelation_time": round(t_int, 2),
        "flights": sorted({piece[0] for piece in data.pieces}),
        "rows": {},
        "correlation": {
            f"{names[a]}~{names[c]}": round(float(first_corr[a, c]), 4)
            for a in range(p)
            for c in range(a + 1, p)
        },
        "optimizer": {
            "status": int(sol.status),
            "message": str(sol.message),
            "evaluations": int(sol.nfev),
        },
    }
    for k, i in enumerate(model.rows):
        name = system.state_names[i]
        spread = float(np.var(xdot[:, k]))
        rms0 = float(np.sqrt(np.mean(nominal[:, k] ** 2)))
        rms1 = float(np.sqrt(np.mean(fitted[:, k] ** 2)))
        quality["rows"][f"xdot_{name}"] = {
            "rms_nominal": rms0,
            "rms_identified": rms1,
            "r2_nominal": 1 - rms0**2 / spread if spread > 0 else None,
            "r2_identified": 1 - rms1**2 / spread if spread > 0 else None,
        }
    return Identification(params, derived, quality, warnings)


def _derived(
    system: System, raw: dict[str, Any], names: list[str], theta: np.ndarray, cov: np.ndarray
) -> dict[str, dict[str, float]]:
    """Constants that depend on the fitted ones, with sigma by the delta method."""

    def resolved(th: np.ndarray) -> dict[str, float]:
        over = dict(raw) | {n: float(v) for n, v in zip(names, th, strict=True)}
        return resolve_constants(over, system.source)

    base = resolved(theta)
    nominal = system.constants
    out = {}
    grads: dict[str, np.ndarray] = {}
    for k in range(len(theta)):
        step = 1e-6 * max(abs(theta[k]), 1e-3)
        up, down = theta.copy(), theta.copy()
        up[k] += step
        down[k] -= step
        hi_c, lo_c = resolved(up), resolved(down)
        for c in base:
            grads.setdefault(c, np.zeros(len(theta)))[k] = (hi_c[c] - lo_c[c]) / (2 * step)
    for c, grad in grads.items():
        if c in names or not np.any(grad):
            continue
        sd = float(np.sqrt(max(grad @ cov @ grad, 0.0)))
        out[c] = {"value": base[c], "sigma": sd, "nominal": nominal[c],
                  "ci95": [base[c] - Z95 * sd, base[c] + Z95 * sd]}  # fmt: skip
    return out


def identified_system_text(system: System, values: dict[str, float], note: str) -> str:
    """The system file with ``values`` in place of its constants, and ``note`` (comment
    lines) at the top saying where they came from."""
    lines = system.text.splitlines()
    section = None
    done = set()
    for k, line in enumerate(lines):
        head = re.match(r"\s*\[([^\]]+)\]", line)
        if head:
            section = head.group(1).strip()
            continue
        if section != "constants":
            continue
        m = re.match(r"(\s*)([A-Za-z_][A-Za-z0-9_]*)(\s*=\s*)([^#]*?)(\s*(#.*)?)$", line)
        if m and m.group(2) in values:
            comment = m.group(6) or ""
            value = f"{values[m.group(2)]:.6g}"
            lines[k] = f"{m.group(1)}{m.group(2)} = {value}" + (f"  {comment}" if comment else "")
            done.add(m.group(2))
    missing = set(values) - done
    if missing:
        raise InputError(f"{system.source}: constants {sorted(missing)} not found to rewrite")
    header = [f"# {line}" if line else "#" for line in note.splitlines()]
    return "\n".join([*header, *lines]) + "\n"
