"""The disturbance as an online supervisor measures it: causally, from the states it saw.

Paper eq. 7 online, in integral form over one control period: with ``x_j`` the state
the supervisor saw at tick ``j``, ``u_j`` the control it applied and held, and
``Phi(x, u, d)`` the nominal model's state one period later with ``d`` held (RK4),

    e_j = pinv_R(S_j) (x_j - Phi(x_{j-1}, u_{j-1}, 0)),   S_j = dPhi/dd at x_{j-1}

is the constant disturbance that best explains the last period (rows weighted by the
inverse variance ``R`` of the supervisor's state noise; equal weights when its states are
exact). The estimate is the mean of the last ``N = ceil(window / period)`` of them: the
mean disturbance over the last ``window`` seconds, so it lags a changing disturbance by
about ``window / 2`` (0.1 s by default) and needs ``N`` periods after a reset. It uses
only the model's terms and the states already seen: no smoothing across the present.

Its noise, which the validated supervisor allows for: state noise ``R`` enters each
``e_j`` twice, as ``n_j - A n_{j-1}`` (``A = dPhi/dx``), so the window mean has
covariance ``(P R P' + P A R A' P' + (N - 1) P (I - A) R (I - A)' P') / N^2`` with
``P = pinv_R(S)``, evaluated at the first full window of a flight (on the quadrotor with
the simulator's estimation noise: 0.22 m/s^2 on the accel channel, within 20% of the
spread measured over a flight, ``tests/test_supervision.py``).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ..core.compiling import compile_once
from ..systems import System

#: Finite-difference step of the sensitivities: a disturbance of this size [channel
#: units], a state perturbation of this size [state units].
STEP = 1e-3


@compile_once
@njit(cache=True, nogil=True, error_model="numpy")
def one_period(Y: np.ndarray, x: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The one-period estimate ``e`` (k,) and its weighted pseudo-inverse ``P`` (k, n),
    from the predictions ``Y`` (k + 1, n) without a disturbance and with ``STEP`` on each
    channel, the state ``x`` (n,) reached and the row weights ``w`` (n,)."""
    k = Y.shape[0] - 1
    S = np.empty((Y.shape[1], k))
    for j in range(k):  # element by element: a column assignment compiles numpy's
        for r in range(Y.shape[1]):  # shape-error path and its formatting (about 3 s)
            S[r, j] = (Y[j + 1, r] - Y[0, r]) / STEP
    SW = S.T * w
    P = np.linalg.pinv(SW @ S) @ SW
    return P @ (x - Y[0]), P


@dataclass
class CausalEstimate:
    """The window estimator of the module doc for ``system`` acting every ``period`` [s].

    ``state_noise`` (n,): the standard deviation of the noise on the states the supervisor
    is given (zeros: exact states). ``substep`` [s]: RK4 step of the prediction.
    """

    system: System
    period: float
    window: float = 0.2
    state_noise: np.ndarray | None = None
    substep: float = 0.005
    _x: np.ndarray | None = field(default=None, init=False, repr=False)
    _sigma: np.ndarray | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        n, k = self.system.nx, self.system.nd
        noise = np.zeros(n) if self.state_noise is None else np.asarray(self.state_noise, float)
        self.state_noise = noise
        self.ticks = max(1, int(np.ceil(self.window / self.period - 1e-9)))
        self._steps = max(1, int(np.ceil(self.period / self.substep - 1e-9)))
        self._dt = self.period / self._steps
        # rows with no noise get the weight of the least noisy row that has some
        var = noise**2
        floor = var[var > 0].min() if np.any(var > 0) else 1.0
        self._w = 1.0 / np.where(var > 0, var, floor)
        self._probe = np.vstack([np.zeros(k), STEP * np.eye(k)])
        self.reset()

    @property
    def lag(self) -> float:
        """How far the estimate lags a changing disturbance [s]: half its window."""
        return 0.5 * self.ticks * self.period

    def reset(self) -> None:
        """A new flight: no states seen yet."""
        self._x = None
        self._u: np.ndarray | None = None
        self._e: deque[np.ndarray] = deque()
        self._sum = np.zeros(self.system.nd)
        self._sigma = None

    def observe(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """See the state ``x`` (n,) of this tick: the estimate (k,) and its noise standard
        deviation (k,), NaN until a window has been seen. Call :meth:`hold` with the
        control applied from here before the next tick."""
        x = np.asarray(x, dtype=np.float64)
        if self._x is not None and self._u is not None:
            Y, _ = self.system.module.successors(
                self._x, self._u[None, :], self._probe, self._dt, self._steps
            )
            e, P = one_period(Y, x, self._w)
            self._e.append(e)
            self._sum += e
            if len(self._e) > self.ticks:
                self._sum -= self._e.popleft()
            if len(self._e) == self.ticks and self._sigma is None:
                self._sigma = self._noise(P)
        self._x, self._u = x, None
        if self._sigma is None:
            nan = np.full(self.system.nd, np.nan)
            return nan, nan
        return self._sum / self.ticks, self._sigma

    def hold(self, u: np.ndarray) -> None:
        """The control (m,) applied and held from the state last observed."""
        self._u = np.asarray(u, dtype=np.float64)

    def _noise(self, P: np.ndarray) -> np.ndarray:
        """Standard deviation (k,) of the window mean under the state noise (module doc)."""
        n = self.system.nx
        assert self._x is not None and self._u is not None and self.state_noise is not None
        R = np.diag(self.state_noise**2)
        starts = np.vstack([self._x, self._x + STEP * np.eye(n)])
        ends = np.array(
            [self.system.module.flow(s, self._u, np.zeros(self.system.nd), self._dt,
                                     self._steps)[0] for s in starts]
        )  # fmt: skip
        A = (ends[1:] - ends[0]).T / STEP
        B = np.eye(n) - A
        N = self.ticks
        cov = P @ R @ P.T + P @ A @ R @ A.T @ P.T + (N - 1) * (P @ B @ R @ B.T @ P.T)
        return np.sqrt(np.maximum(np.diag(cov), 0.0)) / N
