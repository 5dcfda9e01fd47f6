"""Safety supervisors (paper eqs. 4, 10-11): when to override the task's control.

Both supervisors are pure functions of (value at the state, desired control, safe
control, measured disturbance, their own state). :class:`Supervisor` wraps them with
the safe set and the disturbance bound for the replay loop.

* standard (eq. 4): the desired control while ``V(x) > threshold``, else ``u*(x)``;
* validated (eqs. 10-11): the model reliability margin ``lambda`` of the measured
  disturbance in ``D(x)``; whenever ``lambda <= lambda_L`` the critical level
  ``V_L := max(V_L, V(x))`` (the safe set contracts to ``{V >= V_L}``); ``u*(x)``
  whenever ``V(x) - V_L <= threshold``. ``V_L`` starts at 0 and is reset to 0 when a new
  disturbance model arrives.

The validated supervisor judges the measured disturbance after a first-order low-pass
of time constant ``filter_s`` on its innovation, the measurement minus the centre of
``D(x)`` at the current state: ``D(x) = mu +/- m sigma`` bounds single residual
samples, so sample noise alone would put a raw measurement within 10% of the box's
edge about 7% of the time (at m = 2, lambda_L = 0.1), and every such sample raises
``V_L``; the paper reacts to a *persistent* inconsistency, which survives the filter.
Filtering the innovation rather than the measurement keeps a fast-moving state from
looking inconsistent through the filter's lag alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..kernels.safeset import SafeSet
from ..systems import System
from ..systems.tables import DisturbanceTable

SUPERVISORS = ("standard", "validated")


def reliability_margin(d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Normalised signed distance of ``d`` (k,) in the box ``[lo, hi]`` (SYSTEMS.md).

    ``dist(d, complement of D) / max_{delta in D} dist(delta, complement of D)``: 1 at
    the centre, 0 on the boundary, and outside minus the Euclidean distance to the box
    over the same normaliser. Channels of zero width (known exactly) are left out;
    with none left the margin is ``inf`` (nothing to validate).
    """
    d, lo, hi = (np.asarray(a, dtype=np.float64) for a in (d, lo, hi))
    keep = hi > lo
    if not keep.any():
        return float("inf")
    d, lo, hi = d[keep], lo[keep], hi[keep]
    depth = float(np.min(np.minimum(d - lo, hi - d)))
    scale = float(np.min(0.5 * (hi - lo)))
    if depth >= 0:
        return depth / scale
    return -float(np.linalg.norm(d - np.clip(d, lo, hi))) / scale


def standard_rule(V: float, threshold: float = 0.0) -> bool:
    """Eq. 4: whether the safe control must be applied at value ``V``."""
    return V <= threshold  # noqa: SIM300 (V is a value, not a constant)


def validated_rule(
    V: float, V_L: float, margin: float, lambda_L: float, threshold: float = 0.0
) -> tuple[bool, float]:
    """Eqs. 10-11: (apply the safe control?, new critical level) at value ``V``.

    A margin at or below ``lambda_L`` raises ``V_L`` to ``V`` (never lowers it); the safe
    control applies while ``V - V_L <= threshold``.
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

    @property
    def source(self) -> str:
        """Where the bound comes from, for reports."""
        return "prior D0" if self.table is None else f"table {self.table.path}"


@dataclass(frozen=True)
class Decision:
    """What a supervisor did at one control tick: the control, whether it was ``u*``,
    ``V`` and ``dV/dx`` (n,) at the state, the critical level and the margin."""

    u: np.ndarray
    safe: bool
    V: float
    dV: np.ndarray
    V_L: float
    margin: float
    raised: bool


@dataclass
class Supervisor:
    """A supervisor in the loop: ``kind`` standard or validated, over ``safe_set`` with the
    bound ``bound``; ``threshold`` [units of V] switches to ``u*`` slightly before the
    boundary (0: the paper's rule); ``filter_s`` [s] the low-pass on the measured
    disturbance (0: none)."""

    kind: str
    system: System
    safe_set: SafeSet
    bound: DisturbanceBound
    threshold: float = 0.0
    filter_s: float = 0.2
    V_L: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in SUPERVISORS:
            raise ValueError(f"supervisor {self.kind!r}: use one of {', '.join(SUPERVISORS)}")
        self._um = 0.5 * (self.system.u_min + self.system.u_max)
        self._uh = 0.5 * (self.system.u_max - self.system.u_min)
        self.reset()

    def reset(self) -> None:
        """A new disturbance model arrived (or a new flight): ``V_L`` back to 0."""
        self.V_L = 0.0
        self._d: np.ndarray | None = None
        self._t = 0.0

    def _filtered(self, d: np.ndarray, centre: np.ndarray, t: float | None) -> np.ndarray:
        """``centre`` plus the low-passed innovation ``d - centre``; the first measurement
        (or ``t`` None) passes as it is."""
        e = np.asarray(d, dtype=np.float64) - centre
        if self._d is None or t is None or self.filter_s <= 0:
            self._d = e
        else:
            a = 1.0 - np.exp(-max(t - self._t, 0.0) / self.filter_s)
            self._d = self._d + a * (e - self._d)
        self._t = self._t if t is None else t
        return centre + self._d

    def safe_control(self, x: np.ndarray, dV: np.ndarray) -> np.ndarray:
        """``u*(x) = argmax_u dV/dx . g(x) u``: the box corner (mid-box where flat)."""
        c = dV @ self.system.g(x)
        return self._um + self._uh * np.sign(c)

    def decide(
        self, x: np.ndarray, u_desired: np.ndarray, d_measured: np.ndarray, t: float | None = None
    ) -> Decision:
        """The control to apply at the state ``x`` at time ``t`` [s] given the measured
        disturbance (``t`` None: no filtering)."""
        V, dV, _ = self.safe_set.at(x)
        if self.kind == "standard" or not np.all(np.isfinite(d_measured)):
            # the standard rule; or nothing measured yet, so nothing to validate
            margin, raised = float("nan"), False
            safe = standard_rule(V - (0.0 if self.kind == "standard" else self.V_L), self.threshold)
        else:
            lo, hi = self.bound.at(x)
            d = self._filtered(d_measured, 0.5 * (lo + hi), t)
            margin = reliability_margin(d, lo, hi)
            safe, V_L = validated_rule(V, self.V_L, margin, self.system.lambda_L, self.threshold)
            raised, self.V_L = V_L > self.V_L, V_L
        u = self.safe_control(x, dV) if safe else np.asarray(u_desired, dtype=np.float64)
        return Decision(u, safe, V, dV, self.V_L, margin, raised)
