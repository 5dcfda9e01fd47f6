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

from dataclasses import dataclass

import numpy as np
from numba import njit

from ..core.errors import InputError
from ..kernels.safeset import SafeSet
from ..kernels.sampled import control_candidates, corner_masks
from ..systems import System
from ..systems.tables import DisturbanceTable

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
        lo, hi = self.system.d_prior_lo.copy(), self.system.d_prior_hi.copy()
        if self.table is not None:
            mu, sigma = self.table.at(x)
            lo[self._idx], hi[self._idx] = mu - self.table.m * sigma, mu + self.table.m * sigma
        return lo, hi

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
class Decision:
    """What a supervisor did at one control tick: the control, whether it overrode the
    desired one, the value it decided with (``W`` for the sampled rule, ``V`` for the
    paper's) and its gradient (n,), the critical level, the margin, whether the level
    rose, and the least value one period ahead under the applied control (sampled rule;
    NaN for the paper's)."""

    u: np.ndarray
    safe: bool
    V: float
    dV: np.ndarray
    V_L: float
    margin: float
    raised: bool
    predicted: float = float("nan")


@dataclass
class Supervisor:
    """A supervisor in the loop: ``kind`` standard or validated, over ``safe_set`` with the
    bound ``bound``, deciding by ``rule`` (sampled or paper, see the module doc);
    ``threshold`` [units of V] makes the paper's rule switch slightly before the boundary
    (0: as written; not used by the sampled rule)."""

    kind: str
    system: System
    safe_set: SafeSet
    bound: DisturbanceBound
    rule: str = "sampled"
    threshold: float = 0.0
    V_L: float = 0.0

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
        """A new disturbance model arrived (or a new flight): ``V_L`` back to 0."""
        self.V_L = 0.0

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
        if not margin <= self.system.lambda_L or level <= self.V_L:
            return margin, False  # (NaN: nothing measured yet, nothing to validate)
        self.V_L = level
        return margin, True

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
            return Decision(u, safe, V, dV, self.V_L, margin, raised)
        W, dW = self.safe_set.sampled_at(x)
        margin, raised = self._validate(W, measured)
        corners = self._corners(lo, hi)
        worst = float(self.safe_set.worst_after(self.system, x, u_desired[None, :], corners)[0][0])
        if worst >= self.V_L:
            return Decision(u_desired, False, W, dW, self.V_L, margin, raised, worst)
        values, least = self.safe_set.worst_after(self.system, x, self._U, corners)
        best = int(np.lexsort((least, values))[-1])  # the best value, then the highest l
        return Decision(self._U[best].copy(), True, W, dW, self.V_L, margin, raised,
                        float(values[best]))  # fmt: skip
