"""Safety supervisors (paper eqs. 4, 10-11): when to override the task's control.

Two kinds, as in the paper:

* **standard** (eq. 4): the desired control unless it could leave the safe set;
* **validated** (eqs. 10-11): the same against the critical level ``V_L``, which rises to
  the current value whenever the measured disturbance comes within ``lambda_L`` of the
  edge of ``D(x)`` (the reliability margin): the safe set contracts to ``{V >= V_L}``.
  ``V_L`` starts at 0 and is reset to 0 when a new disturbance model arrives.

and two rules for "could leave":

* **sampled** (the default) decides as a supervisor that acts every control period
  ``T`` and holds its control in between. With ``W`` the sampled-data kernel of
  :mod:`reachaudit.kernels.sampled`, ``c`` the level (0, or ``V_L``), ``Phi(x, u, d)``
  the nominal state one period after ``x`` with ``u`` and ``d`` held and ``lmin`` the
  least ``l`` on the way: at each tick the desired control ``u_d`` is applied if

      min over the corners d of D(x):  min(W(Phi(x, u_d, d)), lmin(x, u_d, d)) >= c,

  else the held control of ``U_c`` (each control's bounds and mid-point) with the
  largest such value (ties, where ``W`` is flat at its floor far outside the set, go to
  the control that keeps ``l`` highest over the period).

  *Argument.* Suppose ``W(x_k) >= c``. If ``u_d`` passes the check,
  ``W(x_{k+1}) >= c`` and ``l >= c >= 0`` until then, by the check itself. If it fails,
  ``W`` is a fixed point of the one-period game, so some held ``u`` in ``U_c`` keeps
  ``W >= W(x_k) >= c`` and ``l >= c`` over the period for every corner, and the fallback
  is at least as good. By induction a flight that starts with ``W >= c`` keeps it, and
  never leaves K, whatever disturbance in D(x) (held over a period) acts. Raising ``V_L``
  to ``W(x_k)`` keeps the invariant (with equality). The margin is not a tuned
  threshold: it is the plant's own motion over one period under the worst corner of
  D(x), plus the half-cell erosion of ``W`` (the grid's resolution). Where the invariant
  is broken (the flight starts outside, or the disturbance leaves D(x)) the fallback is
  the best effort: it maximises the worst value one period ahead. Off the grid's nodes
  the fixed point holds up to the kernel's measured off-grid defect (at most 0.005 per
  period on the bundled systems' default grids, against a half-cell erosion of several
  hundredths); the validated supervisor contracts to ``W(x) - defect`` so that the
  state where it contracts is inside its new set.
* **paper**: eqs. 4 and 10-11 as written, for a supervisor that switches in continuous
  time: ``u*(x)`` (the kernel's bang-bang control) once ``V(x) - V_L <= threshold``,
  the desired control otherwise. At a logged rate it acts a period late; kept for the
  paper's figures and as the contrast (the README gives its exits).

**Adaptive validation** (an option of the validated supervisor, :class:`Adaptation`),
in the manner of adaptive conformal inference (Gibbs and Candes, 2021): beside D(x) the
supervisor keeps a scale ``s_t`` (1 at the start) of D(x)'s half-width about its
centre (widened, as the margin is, by the estimate's noise tolerance: a channel of no
width is scaled by its tolerance), and after each measurement updates it as

    s_{t+1} = max(0, s_t + eta (err_t - alpha)),    err_t = 1 if the estimate lies
                                                    outside s_t D(x), else 0,

with ``alpha`` the long-run rate of measurements outside the scaled box it aims at and
``eta`` the step. While ``s_t > 1`` (D(x) would have to widen to hold the measurements
at that rate: the model is too narrow here and now) the critical level follows ``W(x)``
up, as the paper's rule raises it; once ``s_t <= 1`` again it is released to 0. Both
keep the sampled supervisor's invariant (``W >= V_L >= 0``); releasing only gives back
the set the kernel was computed for.

*Long-run bound.* Since ``max(0, y) >= y``, summing the update gives
``eta sum_{t <= T} (err_t - alpha) <= s_{T+1} - s_1``, so over any T measurements

    (1 / T) sum_t err_t <= alpha + (s_{T+1} - 1) / (eta T).

If the estimates stay within ``S >= 1`` half-widths of D(x)'s centre (after the noise
tolerance), ``s_t`` never exceeds ``S + eta`` (at or above ``S`` no measurement is
outside, and ``s`` falls), and the rate of measurements outside the scaled box is at
most ``alpha + (S + eta - 1) / (eta T)``: it tends to ``alpha`` whatever the
disturbance does. No distributional assumption; the
bound is on the adapted box, not on D(x) itself. Each replay reports the rate, the final
scale and the bound it attained.

The reliability margin judges a :class:`Measurement`: the disturbance the supervisor
estimated causally (:mod:`reachaudit.replay.estimation`: the mean over a trailing
window) against the bound it should lie in, ``D`` averaged along the same window (if
``d(t)`` stays in ``D(x(t))`` its mean stays in the mean box, so a state-dependent bound
raises no false alarm through the estimate's lag), widened by ``NOISE_SIGMAS`` standard
deviations of the estimate's own noise (the noise of the states the supervisor is
given: none on exact states), every channel normalised by its own half-width. A
channel the model says is known exactly (``D`` of zero width) takes part with the
tolerance of ``ZERO_WIDTH_SIGMAS`` times the larger of that noise and one residual
sample's error (at least ``SIGMA_FLOOR``): an unmodelled effect there is seen, noise is
not.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ..core.errors import InputError
from ..kernels.safeset import SafeSet
from ..kernels.sampled import control_candidates, corner_masks
from ..systems import System
from ..systems.tables import DisturbanceTable, box_at

SUPERVISORS = ("standard", "validated")
RULES = ("sampled", "paper")

#: A bound is widened by this many noise standard deviations of the estimate (the noise
#: of the states the supervisor is given): with the disturbance at its centre, noise
#: alone then reaches lambda_L = 0.1 of the edge in fewer than one window in 2000.
NOISE_SIGMAS = 3.0
#: A channel whose bound has no width is judged against this many standard deviations:
#: it has no width of its own to absorb noise (fewer than one window in 10^5).
ZERO_WIDTH_SIGMAS = 5.0
#: The least noise standard deviation credited to an estimate [channel units]: the
#: estimator's numerical resolution when its states are exact.
SIGMA_FLOOR = 1e-3


def reliability_margin(
    d: np.ndarray, lo: np.ndarray, hi: np.ndarray, tolerance: np.ndarray | None = None
) -> float:
    """Normalised signed distance of ``d`` (k,) in the box ``[lo, hi]`` (SYSTEMS.md).

    Inside: the least distance to a face, each channel in units of its own half-width
    (1 at the centre, 0 on the boundary). Outside: minus the Euclidean distance to the
    box in those units. Each channel is first widened by ``tolerance`` (k,) on both sides;
    a channel still of zero width is left out; with no channel left the margin is ``inf``
    (nothing to validate).
    """
    d, lo, hi = (np.asarray(a, dtype=np.float64) for a in (d, lo, hi))
    tol = np.zeros_like(d) if tolerance is None else np.asarray(tolerance, dtype=np.float64)
    return _margin(d, lo, hi, tol)


@njit(cache=True, nogil=True, error_model="numpy")
def _margin(d: np.ndarray, lo: np.ndarray, hi: np.ndarray, tol: np.ndarray) -> float:
    """:func:`reliability_margin` on arrays (k,)."""
    inside = np.inf
    outside = 0.0
    kept = 0
    for i in range(d.shape[0]):
        a, b = lo[i] - tol[i], hi[i] + tol[i]
        if b <= a:
            continue  # no width and no tolerance: not validated
        kept += 1
        half = 0.5 * (b - a)
        depth = min(d[i] - a, b - d[i]) / half
        inside = min(inside, depth)
        if depth < 0:
            outside += (-depth) ** 2
    if kept == 0:
        return np.inf
    return inside if outside == 0.0 else -np.sqrt(outside)


def standard_rule(V: float, threshold: float = 0.0) -> bool:
    """Eq. 4: whether the safe control must be applied at value ``V`` (paper rule)."""
    return V <= threshold  # noqa: SIM300 (V is a value, not a constant)


def validated_rule(
    V: float, V_L: float, margin: float, lambda_L: float, threshold: float = 0.0
) -> tuple[bool, float]:
    """Eqs. 10-11: (apply the safe control?, new critical level) at value ``V``.

    A margin at or below ``lambda_L`` raises ``V_L`` to ``V`` (never lowers it); the safe
    control applies while ``V - V_L <= threshold`` (paper rule).
    """
    if margin <= lambda_L:
        V_L = max(V_L, V)
    return V - V_L <= threshold, V_L  # noqa: SIM300


@dataclass
class DisturbanceBound:
    """``D(x)``: the system's prior, with the table's ``mu +/- m sigma`` on its channels."""

    system: System
    table: DisturbanceTable | None = None

    def __post_init__(self) -> None:
        self._idx = None if self.table is None else self.table.channel_indices(self.system)

    def at(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``lo``, ``hi`` (k,) at the state ``x``."""
        if self.table is None:
            return self.system.d_prior_lo.copy(), self.system.d_prior_hi.copy()
        t = self.table
        return box_at(t.fields, t.lo, t.dx, t.shape, t.periodic, t.dims, self._idx, t.m,
                      self.system.d_prior_lo, self.system.d_prior_hi,
                      np.asarray(x, dtype=np.float64))  # fmt: skip

    def at_many(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``lo``, ``hi`` (M, k) at the states ``X`` (M, n)."""
        lo = np.repeat(self.system.d_prior_lo[None, :], len(X), axis=0)
        hi = np.repeat(self.system.d_prior_hi[None, :], len(X), axis=0)
        if self.table is not None:
            mu, sigma = self.table.at_many(X)
            lo[:, self._idx] = mu - self.table.m * sigma
            hi[:, self._idx] = mu + self.table.m * sigma
        return lo, hi

    @property
    def source(self) -> str:
        """Where the bound comes from, for reports."""
        return "prior D0" if self.table is None else f"table {self.table.path}"


@dataclass(frozen=True)
class Measurement:
    """A disturbance estimate ``d`` (k,) to validate, the box ``lo``, ``hi`` (k,) it is
    judged against and the ``tolerance`` (k,) it is widened by for the estimate's noise."""

    d: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    tolerance: np.ndarray | None = None

    @property
    def margin(self) -> float:
        """The reliability margin (NaN while nothing is measured)."""
        if not np.all(np.isfinite(self.d)):
            return float("nan")
        return reliability_margin(self.d, self.lo, self.hi, self.tolerance)


@dataclass(frozen=True)
class Adaptation:
    """The adaptive validation of the module's docstring: ``alpha`` the long-run rate of
    measurements outside the scaled D(x) it aims at, ``eta`` the step of the scale (in
    half-widths per measurement)."""

    alpha: float = 0.05
    eta: float = 0.05

    def __post_init__(self) -> None:
        if not 0.0 < self.alpha < 1.0:
            raise InputError(f"alpha {self.alpha}: give a number between 0 and 1")
        if not self.eta > 0.0:
            raise InputError(f"eta {self.eta}: give a positive step")

    def as_dict(self) -> dict[str, float]:
        """JSON-able form."""
        return {"alpha": self.alpha, "eta": self.eta}


def _scalable(measured: Measurement) -> tuple[np.ndarray, np.ndarray]:
    """The box's centre and its half-widths widened by the tolerance (k,): what the
    adaptive scale multiplies (a channel of no width is scaled by its tolerance)."""
    centre, half = 0.5 * (measured.lo + measured.hi), 0.5 * (measured.hi - measured.lo)
    tol = np.zeros_like(half) if measured.tolerance is None else measured.tolerance
    return centre, half + tol


def needed_scale(measured: Measurement) -> float:
    """The least scale of the widened box about its centre that holds ``measured`` (its
    widest channel; NaN while nothing is measured, 0 with no channel to judge)."""
    if not np.all(np.isfinite(measured.d)):
        return float("nan")
    centre, half = _scalable(measured)
    wide = half > 0
    if not np.any(wide):
        return 0.0
    return float(np.max(np.abs(measured.d - centre)[wide] / half[wide]))


def scaled_margin(measured: Measurement, scale: float) -> float:
    """The reliability margin of ``measured`` against its widened box scaled by ``scale``
    about its centre (at scale 1, :attr:`Measurement.margin`; NaN while nothing is
    measured)."""
    if not np.all(np.isfinite(measured.d)):
        return float("nan")
    centre, half = _scalable(measured)
    return reliability_margin(measured.d, centre - scale * half, centre + scale * half)


@dataclass(frozen=True)
class Decision:
    """What a supervisor did at one control tick: the control, whether it overrode the
    desired one, the value it decided with (``W`` for the sampled rule, ``V`` for the
    paper's) and its gradient (n,), the critical level, the margin, whether the level
    rose, the least value one period ahead under the applied control (sampled rule;
    NaN for the paper's) and the adaptive validation's scale."""

    u: np.ndarray
    safe: bool
    V: float
    dV: np.ndarray
    V_L: float
    margin: float
    raised: bool
    predicted: float = float("nan")
    scale: float = float("nan")  # the adaptive validation's s_t (NaN without it)


@dataclass
class Supervisor:
    """A supervisor in the loop: ``kind`` standard or validated, over ``safe_set`` with the
    bound ``bound``, deciding by ``rule`` (sampled or paper, see the module doc);
    ``threshold`` [units of V] makes the paper's rule switch slightly before the boundary
    (0: as written; not used by the sampled rule); ``adapt`` makes a validated
    supervisor's level adaptive (see the module doc)."""

    kind: str
    system: System
    safe_set: SafeSet
    bound: DisturbanceBound
    rule: str = "sampled"
    threshold: float = 0.0
    V_L: float = 0.0
    adapt: Adaptation | None = None
    scale: float = field(default=1.0, init=False)  # the adaptive validation's state
    measured: int = field(default=0, init=False)
    outside: int = field(default=0, init=False)
    widest: float = field(default=0.0, init=False)  # S: the largest needed_scale seen

    def __post_init__(self) -> None:
        if self.kind not in SUPERVISORS:
            raise InputError(f"supervisor {self.kind!r}: use one of {', '.join(SUPERVISORS)}")
        if self.rule not in RULES:
            raise InputError(f"rule {self.rule!r}: use one of {', '.join(RULES)}")
        if self.rule == "sampled":
            if self.threshold != 0:
                raise InputError("the sampled rule computes its own margin: no threshold")
            settings = self.safe_set.sampled
            if settings is None:
                raise InputError(
                    "the sampled rule needs the safe set's sampled-data kernel "
                    "(reachaudit kernel writes it; SafeSet.with_sampled adds it)"
                )
            period = 1.0 / self.system.rates["cmd"]
            if abs(settings.period - period) > 1e-9 * period:
                raise InputError(
                    f"the safe set's sampled-data kernel is for a period of "
                    f"{settings.period:g} s, the system commands every {period:g} s"
                )
        self._um = 0.5 * (self.system.u_min + self.system.u_max)
        self._uh = 0.5 * (self.system.u_max - self.system.u_min)
        self._U = control_candidates(self.system)
        sampled = self.safe_set.meta.get("sampled", {})
        self._defect = float(sampled.get("defect", 0.0)) if self.rule == "sampled" else 0.0
        self._masks: dict[bytes, np.ndarray] = {}
        self.reset()

    def reset(self) -> None:
        """A new disturbance model arrived (or a new flight): ``V_L`` back to 0 (and the
        adaptive scale back to 1, its measurements to none)."""
        self.V_L = 0.0
        self.scale, self.widest = 1.0, 0.0
        self.measured = self.outside = 0

    def _corners(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """The distinct corners (q, k) of the box ``[lo, hi]``, the masks of each pattern
        of widths computed once."""
        width = hi > lo
        key = width.tobytes()
        masks = self._masks.get(key)
        if masks is None:
            masks = self._masks[key] = np.array(corner_masks(width))
        return np.where(masks, hi, lo)

    def safe_control(self, x: np.ndarray, dV: np.ndarray) -> np.ndarray:
        """``u*(x) = argmax_u dV/dx . g(x) u``: the box corner (mid-box where flat)."""
        c = dV @ self.system.g(x)
        return self._um + self._uh * np.sign(c)

    def _validate(self, V: float, measured: Measurement | None) -> tuple[float, bool]:
        """Eq. 10: the margin of the measurement and whether ``V_L`` rose to ``V`` (less
        the sampled-data kernel's off-grid defect, so that the state it contracts at is
        inside its contracted set by what one period can cost off the nodes)."""
        if self.kind == "standard" or measured is None:
            return float("nan"), False
        margin = measured.margin
        level = V - self._defect
        if self.adapt is not None:
            return margin, self._adapt(measured, level)
        if not margin <= self.system.lambda_L or level <= self.V_L:
            return margin, False  # (NaN: nothing measured yet, nothing to validate)
        self.V_L = level
        return margin, True

    def _adapt(self, measured: Measurement, level: float) -> bool:
        """The adaptive validation's step: update the scale from this measurement, then
        raise ``V_L`` to ``level`` while it exceeds 1 or release it to 0; whether it
        rose."""
        scaled = scaled_margin(measured, self.scale)
        if np.isfinite(scaled):
            err = float(scaled < 0.0)
            self.measured += 1
            self.outside += int(err)
            self.widest = max(self.widest, needed_scale(measured))
            self.scale = max(0.0, self.scale + self.adapt.eta * (err - self.adapt.alpha))
        if self.scale <= 1.0:
            self.V_L = 0.0
            return False
        if level > self.V_L:
            self.V_L = level
            return True
        return False

    def adaptation_report(self) -> dict[str, float | int] | None:
        """The adaptive validation's record of a flight: its settings, the measurements
        T, the rate outside the scaled box, the final scale, the widest measurement S (in
        half-widths) and the module doc's long-run bound ``alpha + (max(S, 1) + eta - 1)
        / (eta T)`` for estimates within S (None without adaptation)."""
        if self.adapt is None or not self.adaptive:
            return None
        T, a = self.measured, self.adapt
        rate = self.outside / T if T else None
        bound = a.alpha + (max(self.widest, 1.0) + a.eta - 1.0) / (a.eta * T) if T else None
        return a.as_dict() | {"measurements": T, "outside_rate": rate, "final_scale": self.scale,
                              "widest": self.widest, "rate_bound": bound}  # fmt: skip

    def decide(
        self, x: np.ndarray, u_desired: np.ndarray, measured: Measurement | None = None
    ) -> Decision:
        """The control to apply at the state ``x`` given the measurement (None: nothing
        measured yet)."""
        u_desired = np.asarray(u_desired, dtype=np.float64)
        lo, hi = self.bound.at(x)
        if self.rule == "paper":
            V, dV, _ = self.safe_set.at(x)
            margin, raised = self._validate(V, measured)
            safe = standard_rule(V - self.V_L, self.threshold)
            u = self.safe_control(x, dV) if safe else u_desired
            return Decision(u, safe, V, dV, self.V_L, margin, raised, scale=self._scale())
        W, dW = self.safe_set.sampled_at(x)
        margin, raised = self._validate(W, measured)
        corners = self._corners(lo, hi)
        worst = float(self.safe_set.worst_after(self.system, x, u_desired[None, :], corners)[0][0])
        if worst >= self.V_L:
            return Decision(u_desired, False, W, dW, self.V_L, margin, raised, worst,
                            self._scale())  # fmt: skip
        values, least = self.safe_set.worst_after(self.system, x, self._U, corners)
        best = int(np.lexsort((least, values))[-1])  # the best value, then the highest l
        return Decision(self._U[best].copy(), True, W, dW, self.V_L, margin, raised,
                        float(values[best]), self._scale())  # fmt: skip

    @property
    def adaptive(self) -> bool:
        """Whether this supervisor validates adaptively (a validated one with ``adapt``)."""
        return self.adapt is not None and self.kind == "validated"

    def _scale(self) -> float:
        """The adaptive scale for the trace (NaN without adaptation)."""
        return self.scale if self.adaptive else np.nan
