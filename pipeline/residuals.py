"""From one log's variables to aligned signals and residual disturbances.

Per contiguous segment: resample onto the common time base, filter every signal of the
residual with one Savitzky-Golay window, and measure the disturbance

    d_hat = argmin_d || W^(1/2) (xdot_hat - h(x) - g(x) u - G_d(x) d) ||

(the weighted pseudo-inverse of SYSTEMS.md, rows weighted by the inverse noise variance
of their derivative estimate) at the filtered state. Samples at contact, at command
saturation and at segment edges are flagged, not dropped.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import cast

import numpy as np
import polars as pl
import scipy.interpolate
from numba import njit

from ..core.compiling import compile_once
from ..core.errors import LimitError
from ..systems import System
from . import align, derivatives
from .containers import LogError
from .profiles import Profile, ProfileError, Series

#: Samples within this many seconds of a saturated command are flagged.
SATURATION_MARGIN_S = 0.05
#: Above this fraction of a channel's residual RMS, a differentiation bias is warned of.
BIAS_WARNING = 0.25
#: Above this fraction of a flight's samples outside the system's grid or at contact,
#: ingestion warns: the system file does not describe the vehicle's envelope.
ENVELOPE_WARNING = 0.02


@dataclass
class FlightTables:
    """The tables of one flight and what happened on the way."""

    signals: pl.DataFrame
    residuals: pl.DataFrame | None
    report: dict[str, object] = field(default_factory=dict)


#: The most resampled samples one log may give (14 h at 100 Hz, 83 min at 1 kHz; the
#: tables and filters of that many take about 2 GB).
MAX_SAMPLES = 5_000_000
#: The fewest resampled rows a flight may have.
MIN_ROWS = 20


def _valid_range(system: System, name: str) -> tuple[float, float]:
    """Values outside this range are absurd (a sensor glitch), not physics."""
    if name in system.state_names:
        i = system.state_index(name)
        lo, hi = system.grid_min[i], system.grid_max[i]
    elif name in system.control_names:
        i = system.control_names.index(name)
        lo, hi = system.u_min[i], system.u_max[i]
    else:
        return (-np.inf, np.inf)
    span = hi - lo
    if name in system.state_names and system.periodic[system.state_index(name)]:
        return (-np.inf, np.inf)  # encoders count turns
    return (lo - span, hi + span)


def _dilate(mask: np.ndarray, half: int) -> np.ndarray:
    if half <= 0 or not mask.any():
        return mask
    kernel = np.ones(2 * half + 1)
    return np.convolve(mask.astype(float), kernel, mode="same") > 0


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


@compile_once  # the ingest of a batch's first logs, on several workers at once
@njit(cache=True, nogil=True)
def _normal_equations(GD: np.ndarray, weight: np.ndarray, out: np.ndarray) -> np.ndarray:
    """:func:`projection` by the normal equations, sample by sample: Gaussian elimination
    with partial pivoting of the k x k system, its determinant from the pivots. Writes
    ``out`` (N, k, n) where ``W G_d`` has full column rank and returns that mask (N,)."""
    N, n, k = GD.shape
    good = np.zeros(N, np.bool_)
    A, B = np.empty((k, k)), np.empty((k, n))
    for s in range(N):
        for a in range(k):
            for i in range(n):
                B[a, i] = GD[s, i, a] * weight[i]
        diagonal = 1.0
        for a in range(k):
            for b in range(k):
                A[a, b] = 0.0
                for i in range(n):
                    A[a, b] += B[a, i] * B[b, i]
            diagonal *= A[a, a]
        det = 1.0
        for c in range(k):
            p = c
            for r in range(c + 1, k):
                if abs(A[r, c]) > abs(A[p, c]):
                    p = r
            if p != c:
                det = -det
                for j in range(k):
                    A[c, j], A[p, j] = A[p, j], A[c, j]
                for j in range(n):
                    B[c, j], B[p, j] = B[p, j], B[c, j]
            det *= A[c, c]
            if A[c, c] == 0.0:
                break
            for r in range(c + 1, k):
                f = A[r, c] / A[c, c]
                for j in range(c, k):
                    A[r, j] -= f * A[c, j]
                for j in range(n):
                    B[r, j] -= f * B[c, j]
        # Hadamard: det A <= prod diag A, with equality for orthogonal columns
        if not det > 1e-10 * diagonal:
            continue
        good[s] = True
        for c in range(k - 1, -1, -1):
            for j in range(n):
                v = B[c, j]
                for q in range(c + 1, k):
                    v -= A[c, q] * B[q, j]
                B[c, j] = v / A[c, c]
        for a in range(k):
            for i in range(n):
                out[s, a, i] = B[a, i] * weight[i]
    return good


def projection(GD: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """The weighted pseudo-inverse ``P`` (N, k, n) of ``G_d`` (N, n, k): ``P G_d = I``.

    Where ``W G_d`` has full column rank, by the normal equations ``(G^T W^2 G)^-1 G^T W^2``
    (a k x k solve per sample, in Numba); at the other samples (a channel that acts on no
    state there) by the SVD pseudo-inverse."""
    GD = np.ascontiguousarray(GD, dtype=np.float64)
    weight = np.ascontiguousarray(weight, dtype=np.float64)
    out = np.empty((GD.shape[0], GD.shape[2], GD.shape[1]))
    good = _normal_equations(GD, weight, out)
    if not good.all():
        bad = ~good
        out[bad] = np.linalg.pinv(GD[bad] * weight[None, :, None]) * weight[None, None, :]
    return out


#: Below this correlation a logged derivative and its variable's derivative disagree.
CONSISTENT = 0.9


def consistency(rate: np.ndarray, value: np.ndarray, dt: float) -> dict[str, float]:
    """How well a logged rate (N,) matches the derivative of the logged ``value`` (N,) on
    one segment sampled every ``dt`` s: both smoothed by the filter chosen for the
    derivative, compared away from the ends (correlation, RMS difference, the rate's
    RMS)."""
    sigma = derivatives.choose_sigma(value, dt, 1)
    half = derivatives.reach(sigma)
    a = derivatives.filt(rate, sigma, dt, 0)
    b = derivatives.filt(value, sigma, dt, 1)
    if len(a) > 4 * half:
        a, b = a[half:-half], b[half:-half]
    r = float(np.corrcoef(a, b)[0, 1]) if np.std(a) > 0 and np.std(b) > 0 else 0.0
    return {
        "correlation": round(r, 4),
        "rms_difference": round(float(np.sqrt(np.mean((a - b) ** 2))), 6),
        "rms": round(float(np.sqrt(np.mean(a**2))), 6),
        "filter_sigma_s": round(sigma * dt, 5),
    }


def _measure(
    system: System,
    raw: dict[str, np.ndarray],
    derived: dict[str, str],
    u_bin: np.ndarray,
    sigma: float,
    dt: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Raw and filtered states (N, n), derivatives, filtered controls (N, m), residuals (N, k).

    The residual is the smoothed disturbance itself, ``L d`` with one kernel L, for
    ``d = P(x) (xdot - h(x) - g(x) u)`` at every raw sample. The model terms are smoothed
    after they are computed, ``L(P (h + g u))``, so nonlinear terms create no residual; the
    unmeasured ``L(P xdot)`` is taken by the product rule, ``D L(P x) - L(Pdot x)``, so a
    state-dependent ``G_d`` does not mix the channels where ``d`` changes fast within the
    window (dry friction's switching under a spinning pole: ``G_d(Lx) L d`` differs from
    ``L(G_d d)`` by the covariance of the two within the window). A state differentiated
    from another (no raw samples of its own) enters as ``P(Lx) D^2 L x``.
    """
    filt = derivatives.filt
    n = system.nx
    X_raw, X, Xdot = (np.empty((len(u_bin), n)) for _ in range(3))
    var = np.empty(n)
    for i, name in enumerate(system.state_names):
        src = derived.get(name)
        if src is None:
            X_raw[:, i] = raw[name]
            X[:, i] = filt(raw[name], sigma, dt, 0)
            Xdot[:, i] = filt(raw[name], sigma, dt, 1)
            noise, nu = derivatives.noise_std(raw[name]), 1
        else:
            X_raw[:, i] = X[:, i] = filt(raw[src], sigma, dt, 1)
            Xdot[:, i] = filt(raw[src], sigma, dt, 2)
            noise, nu = derivatives.noise_std(raw[src]), 2
        var[i] = (noise * derivatives.noise_gain(sigma, dt, nu)) ** 2
    for i in np.flatnonzero(system.periodic):
        X_raw[:, i], X[:, i] = _wrap(X_raw[:, i]), _wrap(X[:, i])
    weight = 1.0 / np.sqrt(var + 1e-12 * (1.0 + var.max()))
    H, G, GD = system.dynamics_batch(X_raw)
    model = H + np.einsum("nij,nj->ni", G, u_bin)
    # A state no disturbance acts on (a position) follows the model exactly; the others'
    # rates are the filtered estimates.
    rate = np.where(np.any(GD != 0.0, axis=2), Xdot, model)
    P = projection(GD, weight)
    # Pdot = sum_k dP/dx_k xdot_k, the partial derivatives by central differences.
    Pdot = np.zeros_like(P)
    constant = bool(np.all(P[0] == P))
    for k in () if constant else range(n):
        step = 1e-6 * (1.0 + np.abs(X_raw[:, k]))
        up, down = X_raw.copy(), X_raw.copy()
        up[:, k] += step
        down[:, k] -= step
        dP = (projection(system.dynamics_batch(up)[2], weight)
              - projection(system.dynamics_batch(down)[2], weight))  # fmt: skip
        if np.any(dP):
            Pdot += dP * (rate[:, k] / (2.0 * step))[:, None, None]
    # The product rule needs the raw state; a differentiated state (D L x) has none, and
    # its rows are taken as P(Lx) D^2 L x, exact where P is constant.
    measured = np.array([name not in derived for name in system.state_names])
    Xm = np.where(measured, X_raw, 0.0)
    px = np.einsum("nji,ni->nj", P, Xm)
    inner = np.einsum("nji,ni->nj", Pdot, Xm) + np.einsum("nji,ni->nj", P, model)
    d = filt(px, sigma, dt, 1) - filt(inner, sigma, dt, 0)
    if not measured.all():
        P_filtered = projection(system.dynamics_batch(X)[2], weight)
        d += np.einsum("nji,ni->nj", P_filtered, np.where(measured, 0.0, Xdot))
    return X_raw, X, Xdot, filt(u_bin, sigma, dt, 0), d


def _exclude(
    segs: list[tuple[float, float]],
    exclusions: list[Series],
    t0_ns: int,
    min_segment_s: float,
    report: dict[str, object],
    path: str,
) -> list[tuple[float, float]]:
    """``segs`` less the time out of flight; the excluded stretches go into ``report``."""
    end = max(b for _, b in segs)
    holes: list[tuple[float, float, str]] = []
    for e in exclusions:
        c = align.clean(e, t0_ns, (-np.inf, np.inf))
        holes += [(a, b, e.name) for a, b in align.held_intervals(c, end)]
    report["excluded"] = [
        {"reason": r, "start_s": round(a, 6), "end_s": round(b, 6)} for a, b, r in sorted(holes)
    ]
    if not holes:
        return segs
    kept = align.cut(segs, [(a, b) for a, b, _ in holes], min_segment_s)
    why = ", ".join(sorted({r for *_, r in holes}))
    if not kept:
        raise LogError(
            path,
            f"no stretch of at least {min_segment_s} s in flight: the profile's exclude "
            f"rules ({why}) cover the rest of the log",
        )
    seconds = sum(b - a for a, b in segs) - sum(b - a for a, b in kept)
    cast(list, report["warnings"]).append(
        f"{seconds:.1f} s taken out of the audited flight ({why}; the profile's exclude "
        f"rules): {sum(b - a for a, b in kept):.1f} s of flight remain"
    )
    return kept


def _envelope(system: System, signals: pl.DataFrame) -> dict[str, object]:
    """Where the flight went against the system: per state the fraction of samples
    outside the grid and its range; the fraction at contact (floor, ceiling, end stop)."""
    if any(n not in signals.columns for n in system.state_names):
        return {}
    X = signals.select(system.state_names).to_numpy().astype(np.float64)
    X = X[np.isfinite(X).all(axis=1)]
    if not len(X):
        return {}
    out: dict[str, object] = {"samples": len(X)}
    for i, n in enumerate(system.state_names):
        if system.periodic[i]:
            continue
        lo, hi = system.grid_min[i], system.grid_max[i]
        out[n] = {
            "outside_grid_fraction": round(float(np.mean((X[:, i] < lo) | (X[:, i] > hi))), 4),
            "min": round(float(X[:, i].min()), 6),
            "max": round(float(X[:, i].max()), 6),
            "grid": [float(lo), float(hi)],
        }
    out["contact_fraction"] = round(float(np.mean(system.contact_batch(X))), 4)
    return out


def _envelope_warnings(system: System, env: dict[str, object]) -> list[str]:
    """A warning per state the flight leaves the grid along, and for contact, above
    :data:`ENVELOPE_WARNING` of its samples: the figure and the remedy."""
    remedy = (
        f"describe the vehicle with its own bounds: copy the system file ({system.source}) "
        "and change [grid] and [constraint] (see docs/systems.md)"
    )
    out = []
    for n in system.state_names:
        info = env.get(n)
        if isinstance(info, dict) and info["outside_grid_fraction"] > ENVELOPE_WARNING:
            out.append(
                f"{100 * info['outside_grid_fraction']:.0f}% of the flight's samples are "
                f"outside system {system.name!r}'s grid in {n} (the flight spans "
                f"{info['min']:.3g} to {info['max']:.3g}, the grid {info['grid'][0]:g} to "
                f"{info['grid'][1]:g}): {remedy}"
            )
    contact = env.get("contact_fraction", 0.0)
    if isinstance(contact, float) and contact > ENVELOPE_WARNING:
        out.append(
            f"{100 * contact:.0f}% of the flight's samples are at contact with a wall of "
            f"system {system.name!r} (its [constraint] contact rule) and their residuals are "
            f"masked: if the vehicle flew there freely, {remedy}"
        )
    return out


def _bias_report(
    system: System, d: np.ndarray, bias: np.ndarray, valid: np.ndarray
) -> dict[str, dict[str, float]]:
    """Per channel the differentiation bias's RMS and largest size on the valid samples,
    beside the residual's RMS."""
    out = {}
    for j, c in enumerate(system.channel_names):
        b, r = bias[valid, j], d[valid, j]
        if b.size:
            out[c] = {"rms": round(float(np.sqrt(np.mean(b**2))), 6),
                      "max": round(float(np.abs(b).max()), 6),
                      "residual_rms": round(float(np.sqrt(np.mean(r**2))), 6)}  # fmt: skip
    return out


def _bias_possible(
    system: System, raw: dict[str, np.ndarray], derived: dict[str, str], u_bin: np.ndarray
) -> bool:
    """Whether differentiating can bias the residual at all: the projection varies along
    the flight, or the channels' rows of the model depend on a differentiated state (the
    paper's quadrotor: neither, so its differentiated climb rate costs nothing)."""
    X = np.column_stack([raw[n] if n in raw else np.zeros(len(u_bin)) for n in system.state_names])
    X[:, [system.state_index(n) for n in derived]] = 0.0
    H, G, GD = system.dynamics_batch(X)
    P = projection(GD, np.ones(system.nx))
    if not np.allclose(P, P[:1]):
        return True
    moved = X.copy()
    moved[:, [system.state_index(n) for n in derived]] = 1.0
    H1, G1, GD1 = system.dynamics_batch(moved)
    rows = np.any(P[0] != 0.0, axis=0)  # the rows a channel reads
    return not (np.array_equal(GD1, GD) and np.array_equal(H1[:, rows], H[:, rows])
                and np.array_equal(G1[:, rows], G[:, rows]))  # fmt: skip


def differentiation_bias(
    system: System,
    raw: dict[str, np.ndarray],
    derived: dict[str, str],
    u_bin: np.ndarray,
    sigma: float,
    dt: float,
) -> np.ndarray:
    """The residual's error (N, k) that differentiating states creates, signed, in the
    channels' units: measured on a trajectory like the flight's, whose derivatives are
    known exactly.

    A state the log measures creates none (the model's terms are filtered with the
    derivative's own kernel). A state differentiated from another (an empty velocity
    array) does: the model's nonlinear terms are evaluated at a smoothed velocity (a
    pole's ``thetadot^2`` in a fast swing), and a state-dependent projection meets a
    smoothed acceleration. To measure it, each differentiated state's source is replaced
    by a cubic spline through its smoothed samples, whose derivatives are exact; the
    residual computed with those derivatives given as measured is the reference, the one
    computed by differentiating the spline (as the flight was) differs from it by the
    pipeline's own error on this flight's motion. Zero where nothing is differentiated.
    """
    if not derived or not _bias_possible(system, raw, derived, u_bin):
        return np.zeros((len(u_bin), system.nd))
    t = np.arange(len(u_bin)) * dt
    smooth = dict(raw)
    exact = dict(raw)
    for name, src in derived.items():
        spline = scipy.interpolate.CubicSpline(t, derivatives.filt(raw[src], sigma, dt, 0))
        smooth[src] = exact[src] = spline(t)
        exact[name] = spline(t, 1)
    reference = _measure(system, exact, {}, u_bin, sigma, dt)[4]
    as_flown = _measure(system, {n: v for n, v in smooth.items() if n not in derived}, derived,
                        u_bin, sigma, dt)[4]  # fmt: skip
    return as_flown - reference


def flight_tables(
    system: System,
    profile: Profile,
    series: dict[str, Series],
    path: str,
    max_gap_periods: float = 3.0,
    min_segment_s: float = 1.0,
    exclusions: list[Series] | None = None,
) -> FlightTables:
    """Signals and residuals of one flight from its variables' series.

    ``exclusions`` (from :func:`~reachaudit.pipeline.profiles.apply_exclusions`) take the
    time the vehicle was out of flight (landed, disarmed) out of every segment.
    """
    report: dict[str, object] = {"warnings": []}
    warnings: list[str] = report["warnings"]  # type: ignore[assignment]
    t0_ns = int(min(s.t_ns.min() for s in series.values() if len(s.t_ns)))
    periodic = {n: bool(system.periodic[i]) for i, n in enumerate(system.state_names)}
    cleaned = {
        name: align.clean(
            s, t0_ns, _valid_range(system, name), max_gap_periods, periodic.get(name, False)
        )
        for name, s in series.items()
    }
    report["start_ns"] = t0_ns
    report["variables"] = {n: c.report for n, c in cleaned.items()}
    for name, c in cleaned.items():
        for key in ("duplicates", "nan", "absurd", "out_of_order"):
            if c.report[key]:
                warnings.append(f"{c.report['topic']} ({name}): {c.report[key]} {key} samples")
        if c.report["clock_jumps_backward"]:
            warnings.append(
                f"{c.report['topic']} ({name}): clock jumped backwards at "
                f"t = {c.report['clock_jumps_backward']} s"
            )
        warnings += series[name].warnings

    derived = {
        v.name: v.derivative_of
        for v in profile.variables.values()
        if v.derivative_of is not None and (v.name not in series or v.use == "derivative")
    }
    # a variable logged beside the one it is the derivative of: checked against it
    pairs = [
        v for v in profile.variables.values()
        if v.derivative_of is not None and v.name in series and v.derivative_of in series
    ]  # fmt: skip
    lagged = {
        v.name: v for v in profile.variables.values()
        if v.lag_of is not None and v.name not in series and v.lag_of in series
    }  # fmt: skip
    for v in lagged.values():
        if v.time_constant not in system.constants:
            raise ProfileError(
                f"{profile.source}: {v.name}: time_constant {v.time_constant!r} is not a "
                f"constant of system {system.name!r}"
            )
    needed = [*system.state_names, *system.control_names]
    missing = [n for n in needed if n not in series and n not in derived and n not in lagged]
    required = [n for n, v in profile.variables.items() if n in series and not v.optional]
    segs = align.segments([cleaned[n] for n in required], min_segment_s)
    if not segs:
        raise LogError(
            path,
            "no stretch of at least "
            f"{min_segment_s} s where every required variable ({', '.join(required)}) "
            "is present without gaps",
        )
    segs = _exclude(segs, exclusions or [], t0_ns, min_segment_s, report, path)
    rate = profile.rate
    dt = 1.0 / rate
    samples = sum((b - a) * rate for a, b in segs)
    if samples < MIN_ROWS:
        seconds = sum(b - a for a, b in segs)
        raise LogError(
            path,
            f"{seconds:.1f} s of flight at the profile's rate of {rate:g} Hz is {samples:.0f} "
            f"rows, fewer than the {MIN_ROWS} an analysis needs: raise the profile's rate "
            "(about that of the logged states)",
        )
    if samples > MAX_SAMPLES:
        seconds = sum(b - a for a, b in segs)
        raise LimitError(
            f"{path}: {seconds:.0f} s at the profile's {rate:g} Hz would be {samples:.3g} "
            f"samples, more than the limit of {MAX_SAMPLES:.0e} per log: check the log's "
            "time stamps, or lower the profile's rate, or split the log"
        )
    sig_frames, res_frames, seg_reports = [], [], []
    for k, seg in enumerate(segs):
        t = align.grid(seg, rate)
        raw = {n: align.resample(c, t) for n, c in cleaned.items()}
        for n, v in lagged.items():
            raw[n] = align.lag(cleaned[v.lag_of], t, system.constants[v.time_constant])
        sig = {"t": t, "segment": np.full(len(t), k, dtype=np.int32)}
        seg_report: dict[str, object] = {
            "segment": k,
            "start_s": round(float(seg[0]), 6),
            "end_s": round(float(seg[1]), 6),
        }
        for v in pairs:
            check = consistency(raw[v.name], raw[v.derivative_of], dt)
            seg_report.setdefault("consistency", {})[v.name] = check
            if check["correlation"] < CONSISTENT:
                taken = f"the logged {v.name}" if v.use == "log" else f"d{v.derivative_of}/dt"
                warnings.append(
                    f"segment {k}: the logged {v.name} and the derivative of the logged "
                    f"{v.derivative_of} disagree (correlation {check['correlation']:.2f}, RMS "
                    f"difference {check['rms_difference']:.3g} against an RMS of "
                    f"{check['rms']:.3g} over {len(t) * dt:.1f} s): the estimator's two "
                    f"outputs are inconsistent; the residuals use {taken} (the profile's "
                    f'use = "{v.use}")'
                )
        if missing:
            for n, v in raw.items():
                sig[n] = _wrap(v) if periodic.get(n) else v
            sig_frames.append(pl.DataFrame(sig))
            seg_reports.append(seg_report | {"rows": len(t)})
            continue
        # One filter for every signal of the residual: the widest any of them needs.
        orders = {n: (2 if n in derived.values() else 1) for n in system.state_names if n in raw}
        sigma = max(derivatives.choose_sigma(raw[n], dt, nu) for n, nu in orders.items())
        half = derivatives.reach(sigma)
        if len(t) <= 4 * half:
            warnings.append(f"segment {k} ({len(t)} samples) too short to differentiate; skipped")
            continue
        u_bin = np.column_stack(
            [align.bin_average(cleaned[n], t, dt) for n in system.control_names]
        )
        X_raw, Xm, Xdot, U, d = _measure(system, raw, derived, u_bin, sigma, dt)
        bias = differentiation_bias(system, raw, derived, u_bin, sigma, dt)

        flags: dict[str, np.ndarray] = {}
        # Impacts last a sample or two: test the raw samples, not the smoothed state.
        flags["contact"] = _dilate(system.contact_batch(X_raw), half)
        raw_u = np.column_stack([raw[n] for n in system.control_names])
        at_bound = np.any((raw_u <= system.u_min + 1e-9) | (raw_u >= system.u_max - 1e-9), axis=1)
        flags["saturation"] = _dilate(at_bound, half + round(SATURATION_MARGIN_S * rate))
        edge = np.zeros(len(t), dtype=bool)
        edge[:half] = edge[-half:] = True
        flags["edge"] = edge
        flags["nan"] = ~np.all(np.isfinite(d), axis=1)
        causes = ("nan", "contact", "saturation", "edge")  # the first that applies
        code = np.zeros(len(t), dtype=np.int8)
        for number, name in enumerate(causes, start=1):
            code[flags[name] & (code == 0)] = number

        for i, n in enumerate(system.state_names):
            sig[n] = Xm[:, i] if n in derived else (_wrap(raw[n]) if periodic[n] else raw[n])
        for n in raw:
            if n not in sig:
                sig[n] = raw[n]
        sig_frames.append(pl.DataFrame(sig))
        res = {"t": t, "segment": sig["segment"]}
        res |= {n: Xm[:, i] for i, n in enumerate(system.state_names)}
        res |= {n: U[:, j] for j, n in enumerate(system.control_names)}
        res |= {f"xdot_{n}": Xdot[:, i] for i, n in enumerate(system.state_names)}
        res |= {f"d_{c}": d[:, j] for j, c in enumerate(system.channel_names)}
        res |= {f"bias_{c}": bias[:, j] for j, c in enumerate(system.channel_names)}
        res["valid"] = code == 0
        res["flag"] = pl.Series(["", *causes]).gather(code)
        res_frames.append(pl.DataFrame(res))
        seg_reports.append(
            seg_report
            | {
                "rows": len(t),
                "filter_sigma_s": round(sigma * dt, 5),
                "valid_fraction": round(float(np.mean(code == 0)), 4),
                "flagged": {n: int(m.sum()) for n, m in flags.items()},
                "differentiation_bias": _bias_report(system, d, bias, code == 0),
            }
        )
        for c, b in seg_reports[-1]["differentiation_bias"].items():  # type: ignore[union-attr]
            if derived and b["rms"] > BIAS_WARNING * b["residual_rms"]:
                warnings.append(
                    f"segment {k}: differentiating {', '.join(derived)} biases the {c} "
                    f"residual by {b['rms']:.3g} RMS (up to {b['max']:.3g}, against its RMS "
                    f"of {b['residual_rms']:.3g}) where the log is fast: the gap diagnosis "
                    "counts it as the numerics' own; log the velocities to remove it"
                )
    report["segments"] = seg_reports
    report["rate_hz"] = rate
    report["lagged"] = {
        n: {"of": v.lag_of, "time_constant": v.time_constant,
            "seconds": system.constants[v.time_constant]}
        for n, v in lagged.items()
    }  # fmt: skip
    report["rows"] = int(sum(f.height for f in sig_frames))
    report["residuals_missing"] = missing
    if missing:
        warnings.append(f"residuals not computed: the profile maps no {', '.join(missing)}")
    if not sig_frames:
        raise LogError(path, "every stretch of the flight is too short to differentiate")
    signals = pl.concat(sig_frames, how="diagonal_relaxed")
    report["envelope"] = _envelope(system, signals)
    warnings += _envelope_warnings(system, report["envelope"])
    residuals = pl.concat(res_frames) if res_frames else None
    return FlightTables(signals, residuals, report)
