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

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ..systems import System
from .controllers import linearise, wrap_angle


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
    """One horizon of H steps: states (H+1, n) with x_0 first, controls (H, m), features
    (H, k), and for the safety metric V (H+1,) and its gradient grad_v (H+1, n), with V_L."""

    x: np.ndarray
    u: np.ndarray
    phi: np.ndarray
    V: np.ndarray | None = None
    grad_v: np.ndarray | None = None
    V_L: float = 0.0


def pgsd_gradient(
    h: Horizon,
    S: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    x_star: np.ndarray,
    gamma: float = 0.0,
    periodic: np.ndarray | None = None,
) -> np.ndarray:
    """``grad_Theta J`` (m, k) of eqs. 14b-14c, with the barrier term of eq. 16 when
    ``gamma`` > 0. Errors on periodic states are wrapped to (-pi, pi]."""
    H = h.u.shape[0]
    err = h.x - x_star
    if periodic is not None:
        for i in np.flatnonzero(periodic):
            err[:, i] = (err[:, i] + np.pi) % (2 * np.pi) - np.pi
    # per step t' = 1..H: the cost's gradient through the signed derivative
    per_step = err[1:] @ Q @ S + np.vstack([h.u[1:], np.zeros((1, h.u.shape[1]))]) @ R
    if gamma > 0:
        if h.V is None or h.grad_v is None:
            raise ValueError("the safety metric needs V and dV along the horizon")
        gap = h.V[1:] - h.V_L
        if np.any(gap <= 0):
            raise ValueError("the state left the critical level set: the barrier is infinite")
        per_step = per_step - gamma * (h.grad_v[1:] / gap[:, None]) @ S
    # grad_{u_t} J = sum over t' > t: a reversed cumulative sum
    grad_u = np.cumsum(per_step[::-1], axis=0)[::-1]
    return grad_u.T @ h.phi / H
