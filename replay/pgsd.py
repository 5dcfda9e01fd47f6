"""Policy Gradient via the Signed Derivative (PGSD, Kolter and Ng; paper eqs. 12-16).

A linear policy ``u = Theta phi(x)`` on state features; after each horizon of H steps,

    Theta <- Theta - alpha grad J,   grad J = 1/H sum_t (grad_{u_t} J) phi(x_t)^T,
    grad_{u_t} J ~ sum_{t' > t} S^T Q (x_t' - x*) + R u_t'                       (14c)
                   - gamma S^T grad V(x_t') / (V(x_t') - V_L)          (with safety, 16)

``S`` (n, m) holds the sign of ``d x_i / d u_j`` for the control with the largest effect
on each state, zero elsewhere. The safety term is the gradient of the log barrier
``-gamma log(V - V_L)`` of eq. 15.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.linalg

from ..core.errors import InputError
from ..systems import System
from .controllers import UPRIGHT_Q, UPRIGHT_R, linearise, lqr_gain, wrap_angle
from .supervisors import Decision


def signed_derivative(
    system: System, x0: np.ndarray, u0: np.ndarray, tau: float = 0.1
) -> np.ndarray:
    """``S`` (n, m): per state, the sign of its response after ``tau`` [s] to the control
    that moves it most (from the nominal linearisation at (x0, u0)), zeros elsewhere."""
    A, B = linearise(system, x0, u0)
    n, m = B.shape
    # response of x(tau) to a unit step of u_j held from 0: int_0^tau e^{A s} ds B
    M = scipy.linalg.expm(np.block([[A, B], [np.zeros((m, n + m))]]) * tau)[:n, n:]
    S = np.zeros((n, m))
    for i in range(n):
        j = int(np.argmax(np.abs(M[i])))
        if M[i, j] != 0:
            S[i, j] = np.sign(M[i, j])
    return S


def barrier(V: float, V_L: float, gamma: float) -> float:
    """The safety cost ``-gamma log(V - V_L)`` of eq. 15 (inf at or beyond the boundary)."""
    gap = V - V_L
    return -gamma * np.log(gap) if gap > 0 else np.inf


def barrier_gradient(V: float, dV: np.ndarray, V_L: float, gamma: float) -> np.ndarray:
    """Its gradient in x: ``-gamma dV/dx / (V - V_L)`` (n,)."""
    return -gamma * np.asarray(dV) / (V - V_L)


def cartpole_features(x: np.ndarray, x_star: np.ndarray) -> np.ndarray:
    """The paper's cart-pole features (V-A), 10 of them: two sets of five, one active with
    the pole above the horizon (|theta| < pi/2), the other below it.

    Above: the error in each state and the absolute position. Below: the position and
    velocity errors, the absolute position, and the angle error split into two features
    by whether the angular velocity has the same sign as the angle error.
    """
    e = np.asarray(x, dtype=np.float64) - x_star
    e[2] = wrap_angle(x[2] - x_star[2])
    phi = np.zeros(10)
    if abs(wrap_angle(x[2])) < np.pi / 2:
        phi[:5] = [e[0], e[1], e[2], e[3], abs(x[0])]
    else:
        same = np.sign(x[3]) == np.sign(e[2])
        phi[5:] = [e[0], e[1], abs(x[0]), e[2] if same else 0.0, 0.0 if same else e[2]]
    return phi


@dataclass
class Horizon:
    """One horizon of H control ticks: states (H+1, n) with x_0 first, the policy's
    controls (H, m) and features (H, k); for the safety metric V (H+1,), its gradient
    grad_v (H+1, n) and the critical level V_L (scalar or (H+1,)); ``applied`` (H,) False
    where the supervisor overrode the policy (its control then had no effect)."""

    x: np.ndarray
    u: np.ndarray
    phi: np.ndarray
    V: np.ndarray | None = None
    grad_v: np.ndarray | None = None
    V_L: float | np.ndarray = 0.0
    applied: np.ndarray | None = None


def pgsd_gradient(
    h: Horizon,
    S: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    x_star: np.ndarray,
    gamma: float = 0.0,
    periodic: np.ndarray | None = None,
    gap_floor: float = 0.0,
) -> np.ndarray:
    """``grad_Theta J`` (m, k) of eqs. 14b-14c, with the barrier term of eq. 16 when
    ``gamma`` > 0.

    ``S`` is the signed derivative, (n, m) for the whole horizon or (H, n, m) per control
    tick. Errors on ``periodic`` states are wrapped to (-pi, pi]. ``V - V_L`` below
    ``gap_floor`` counts as ``gap_floor`` (0: such a state is an error): a sampled
    supervisor lets the state dip just past the critical level before ``u*`` acts.
    """
    H = h.u.shape[0]
    err = h.x - x_star
    if periodic is not None:
        for i in np.flatnonzero(periodic):
            err[:, i] = (err[:, i] + np.pi) % (2 * np.pi) - np.pi
    # per step t' = 1..H: the state cost's gradient (n,), then the barrier's
    w = err[1:] @ Q
    if gamma > 0:
        if h.V is None or h.grad_v is None:
            raise ValueError("the safety metric needs V and dV along the horizon")
        gap = (h.V - h.V_L)[1:]
        if gap_floor > 0:
            gap = np.maximum(gap, gap_floor)
        elif np.any(gap <= 0):
            raise ValueError("the state left the critical level set: the barrier is infinite")
        w = w - gamma * h.grad_v[1:] / gap[:, None]
    # sums over t' > t: reversed cumulative sums; then through S_t
    W = np.cumsum(w[::-1], axis=0)[::-1]
    Ru = np.cumsum((np.vstack([h.u[1:], np.zeros((1, h.u.shape[1]))]) @ R)[::-1], axis=0)[::-1]
    grad_u = (W @ S if S.ndim == 2 else np.einsum("tn,tnm->tm", W, S)) + Ru
    if h.applied is not None:
        grad_u = grad_u * h.applied[:, None]
    return grad_u.T @ h.phi / H


#: Feature maps by name (a policy file names its features): ``phi(x, x_star)`` (k,).
FEATURES: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "cartpole": cartpole_features,
}
POLICY_FORMAT = "reachaudit.pgsd_policy/1"


def cartpole_initial_theta(system: System) -> np.ndarray:
    """A starting ``Theta`` (1, 10) for the cart-pole: the nominal model's upright LQR
    (the balance of the task controller) on the above-horizon error features, zeros on
    the rest: PGSD learns the swing-up and refines the balance."""
    theta = np.zeros((1, 10))
    theta[0, :4] = -lqr_gain(system, UPRIGHT_Q, UPRIGHT_R)[0]
    return theta


class LinearPolicy:
    """``u = Theta phi(x)``: the controller protocol of the simulator (no reference).

    ``features`` names a map of :data:`FEATURES`; ``x_star`` (n,) is its target and
    ``theta`` (m, k) the weights.
    """

    needs_reference = False

    def __init__(self, system: System, features: str, x_star: np.ndarray, theta: np.ndarray):
        if features not in FEATURES:
            raise InputError(f"unknown features {features!r} (known: {', '.join(FEATURES)})")
        self.system, self.features = system, features
        self.x_star = np.asarray(x_star, dtype=np.float64)
        self.theta = np.array(theta, dtype=np.float64)
        self._phi = FEATURES[features]
        k = len(self._phi(np.zeros(system.nx), self.x_star))
        if self.theta.shape != (system.nu, k):
            raise InputError(f"theta has shape {self.theta.shape}, the features need "
                             f"{(system.nu, k)}")  # fmt: skip

    def phi(self, x: np.ndarray) -> np.ndarray:
        """Features (k,) at ``x``."""
        return self._phi(x, self.x_star)

    def reference(self, t: float) -> dict[str, float]:
        """No logged reference: the target is fixed."""
        return {}

    def command(self, t: float, x: np.ndarray) -> np.ndarray:
        """The policy's control (m,) at the state estimate ``x`` (before clipping)."""
        return self.theta @ self.phi(x)

    def to_dict(self, **trained: object) -> dict[str, object]:
        """The policy file's content; ``trained`` records how it was learned."""
        return {"format": POLICY_FORMAT, "system": self.system.name,
                "features": self.features, "x_star": self.x_star.tolist(),
                "theta": self.theta.tolist(), "trained": trained}  # fmt: skip

    @classmethod
    def load(cls, path: Path, system: System) -> LinearPolicy:
        """Read a policy file (:meth:`to_dict` as JSON) for ``system``."""
        try:
            doc = json.loads(Path(path).read_text())
            if doc.get("format") != POLICY_FORMAT:
                raise InputError(f"not a policy file (format {doc.get('format')!r})")
            if doc["system"] != system.name:
                raise InputError(f"the policy is for {doc['system']!r}, not {system.name!r}")
            return cls(system, doc["features"], doc["x_star"], doc["theta"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise InputError(f"{path}: {exc}") from exc


@dataclass
class PGSDSettings:
    """Learning settings: ``horizon`` H [control ticks] between updates, step size
    ``alpha``, safety weight ``gamma`` (0: the plain quadratic cost of eq. 12), the floor
    of ``V - V_L`` in the barrier, and the cost ``Q`` (n, n), ``R`` (m, m)."""

    Q: np.ndarray
    R: np.ndarray
    horizon: int = 50
    alpha: float = 0.003
    gamma: float = 0.0
    gap_floor: float = 1e-3


class PGSDLearner(LinearPolicy):
    """A :class:`LinearPolicy` updated online by PGSD towards its ``x_star``.

    After every horizon of H ticks it takes the step of eq. 14a. With a supervisor in the
    loop it reads the supervisor's decisions (``decisions``, appended once per tick after
    each command): ``V``, ``dV/dx`` and ``V_L`` for the barrier, and where ``u*``
    overrode the policy (those ticks carry no gradient: the policy's control had no
    effect). ``S`` at each tick is the signed derivative of the nominal model linearised
    there (the pole's response to the cart flips sign at the horizon). The update uses
    the horizon that ended a tick earlier, whose last decision is then known.

    A supervisor that switches at ``V - V_L <= threshold`` has its critical level at
    ``V_L + threshold``: the barrier is ``-gamma log(V - V_L - threshold)`` (the paper's
    supervisor has threshold 0).
    """

    def __init__(
        self,
        policy: LinearPolicy,
        settings: PGSDSettings,
        decisions: list[Decision] | None = None,
        threshold: float = 0.0,
    ) -> None:
        super().__init__(policy.system, policy.features, policy.x_star, policy.theta)
        if settings.gamma > 0 and decisions is None:
            raise ValueError("the safety metric needs a supervisor's decisions")
        self.settings = settings
        self.decisions = decisions
        self.threshold = threshold
        self._x: list[np.ndarray] = []
        self._u: list[np.ndarray] = []
        self._f: list[np.ndarray] = []
        self._S: list[np.ndarray] = []
        self.history: list[np.ndarray] = [self.theta.copy()]
        self._periodic = np.asarray(self.system.periodic, dtype=np.bool_)

    def command(self, t: float, x: np.ndarray) -> np.ndarray:
        """The policy's control (m,) at the state estimate ``x``, after any update due."""
        k = len(self._x)
        H = self.settings.horizon
        self._x.append(np.array(x, dtype=np.float64))
        if k > H and (k - 1) % H == 0:
            self._update(k - 1 - H, k)
        phi = self.phi(x)
        u = self.theta @ phi
        self._f.append(phi)
        self._u.append(u)
        sys_ = self.system
        self._S.append(signed_derivative(sys_, x, np.clip(u, sys_.u_min, sys_.u_max)))
        return u

    def _update(self, s: int, k: int) -> None:
        """Eq. 14a over the horizon of ticks ``s`` .. ``k - 1`` (states through ``k - 1``)."""
        cfg = self.settings
        h = Horizon(np.array(self._x[s:k]), np.array(self._u[s : k - 1]),
                    np.array(self._f[s : k - 1]))  # fmt: skip
        if self.decisions is not None:
            done = self.decisions[s:k]
            h.V = np.array([d.V for d in done])
            h.grad_v = np.array([d.dV for d in done])
            h.V_L = np.array([d.V_L for d in done]) + self.threshold
            h.applied = np.array([not d.safe for d in done[:-1]])
        grad = pgsd_gradient(h, np.array(self._S[s : k - 1]), cfg.Q, cfg.R, self.x_star,
                             cfg.gamma, self._periodic, cfg.gap_floor)  # fmt: skip
        self.theta = self.theta - cfg.alpha * grad
        self.history.append(self.theta.copy())
