"""Task controllers that fly the simulated plants and make realistic logs.

A controller sees a state estimate and returns the command; it knows only the nominal
model of the :class:`~reachaudit.systems.System`, never the true plant's effects.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import scipy.linalg

from ..systems import System
from .references import MinJerkPath, SampledPath, altitude_reference

#: A logged reference: sample times [s] and values.
Reference = tuple[np.ndarray, np.ndarray]


class Controller(Protocol):
    """What the simulator needs of a task controller."""

    def command(self, t: float, x: np.ndarray) -> np.ndarray:
        """Control (m,) at time ``t`` [s] from state estimate ``x`` (n,), before clipping."""
        ...

    def reference(self, t: float) -> dict[str, float]:
        """Named reference signals at ``t`` (logged by the sensors when they have a topic)."""
        ...


class AltitudeTracking:
    """PD tracking of a reference altitude with hover feed-forward (quadrotor).

    ``a = z_ref'' + kz (z_ref - z) + kv (z_ref' - vz)``, ``u = sqrt((a - g) / kT)``. The
    reference is drawn from ``rng`` (a new flight; its dives and dashes go to the ranges
    ``dive_min``-``dive_max`` and ``dash_min``-``dash_max`` [m] of ``gains``) or given (a
    logged one, replayed).
    """

    needs_reference = True

    def __init__(
        self,
        system: System,
        gains: dict[str, float],
        rng: np.random.Generator,
        duration: float,
        reference: Reference | None = None,
    ) -> None:
        self.kz, self.kv = float(gains["kz"]), float(gains["kv"])
        self.g, self.kT = system.constants["g"], system.constants["kT"]
        lows = (float(gains.get("dive_min", 0.25)), float(gains.get("dive_max", 0.4)))
        highs = (float(gains.get("dash_min", 2.85)), float(gains.get("dash_max", 3.05)))
        drawn = altitude_reference(duration, rng, lows=lows, highs=highs)
        self.path: MinJerkPath | SampledPath = (
            drawn if reference is None else SampledPath(*reference)
        )

    def command(self, t: float, x: np.ndarray) -> np.ndarray:
        """Commanded mean rotor speed [rad/s]."""
        r, rd, rdd = self.path(t)
        a = rdd + self.kz * (r - x[0]) + self.kv * (rd - x[1])
        return np.array([np.sqrt(max(a - self.g, 0.0) / self.kT)])

    def reference(self, t: float) -> dict[str, float]:
        """The reference altitude [m]."""
        return {"ref": self.path(t)[0]}


class ThrustTracking(AltitudeTracking):
    """:class:`AltitudeTracking` for a vehicle commanded in normalised collective thrust
    (``quadrotor_thrust``): ``u = (a - g) / kT``, the thrust that gives acceleration ``a``
    in steady state (the motors' lag is left to the feedback)."""

    def command(self, t: float, x: np.ndarray) -> np.ndarray:
        """Normalised thrust command."""
        r, rd, rdd = self.path(t)
        a = rdd + self.kz * (r - x[0]) + self.kv * (rd - x[1])
        return np.array([(a - self.g) / self.kT])


def linearise(system: System, x0: np.ndarray, u0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians ``A = df/dx``, ``B = df/du`` of the nominal model at (x0, u0), d = 0."""
    d0 = np.zeros(system.nd)
    n, eps = system.nx, 1e-6
    A = np.empty((n, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = eps
        A[:, i] = (system.f(x0 + e, u0, d0) - system.f(x0 - e, u0, d0)) / (2 * eps)
    B = system.g(x0)
    return A, B


def lqr_gain(
    system: System, Q: np.ndarray, R: np.ndarray, x0: np.ndarray | None = None
) -> np.ndarray:
    """Continuous-time LQR gain ``K`` (m, n) of the nominal model linearised at ``x0``
    (default the origin) with ``u = 0``: the control ``u = -K (x - x0)``."""
    x0 = np.zeros(system.nx) if x0 is None else np.asarray(x0, dtype=np.float64)
    A, B = linearise(system, x0, np.zeros(system.nu))
    P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    return np.linalg.solve(R, B.T @ P)


#: The LQR weights of the cart-pole's upright balance (SwingUpExploration, PGSD's start).
UPRIGHT_Q, UPRIGHT_R = np.diag([8.0, 1.0, 60.0, 3.0]), np.array([[0.05]])


def wrap_angle(a: float) -> float:
    """Angle in [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


class SwingUpExploration:
    """Cart-pole: energy swing-up, LQR catch at the top, exploration along the track.

    Swing-up pumps the pole's energy towards upright with a cart acceleration
    ``a = -sat(k (E_top - E)/(m g l)) sign(thetadot cos theta)`` plus a centering
    spring, turned into thrust by the nominal model. Near the top an LQR on the nominal
    linearisation balances the pole about a cart set-point that jumps to a new random
    place on the track every few seconds; an Ornstein-Uhlenbeck force explores. A
    logged reference, if given, replaces the drawn set-points (held between samples).
    """

    needs_reference = False

    def __init__(
        self,
        system: System,
        gains: dict[str, float],
        rng: np.random.Generator,
        duration: float,
        reference: Reference | None = None,
    ) -> None:
        c = system.constants
        self.c = c
        self.gains = gains
        self.rng = rng
        self.K = lqr_gain(system, UPRIGHT_Q, UPRIGHT_R)
        n_refs = int(duration / gains["ref_step_s"]) + 2
        self.refs = rng.uniform(-gains["ref_max"], gains["ref_max"], n_refs)
        self.refs[0] = 0.0
        self.logged = reference
        self.explore = 0.0
        self.last_t = 0.0
        self.balancing = False

    def reference(self, t: float) -> dict[str, float]:
        """The cart set-point [m] used while balancing."""
        if self.logged is not None:
            ts, ys = self.logged
            return {"ref": float(ys[max(int(np.searchsorted(ts, t, side="right")) - 1, 0)])}
        return {"ref": float(self.refs[int(t / self.gains["ref_step_s"])])}

    def command(self, t: float, x: np.ndarray) -> np.ndarray:
        """Cart thrust [N]."""
        g, c = self.gains, self.c
        dt, self.last_t = t - self.last_t, t
        a = np.exp(-max(dt, 0.0) / g["explore_tau"])
        self.explore = a * self.explore + np.sqrt(1 - a * a) * self.rng.normal(
            0.0, g["explore_std"]
        )
        p, pdot, th, thd = x[0], x[1], wrap_angle(x[2]), x[3]
        if abs(th) < g["catch_angle"] and abs(thd) < 4.0:
            self.balancing = True
        elif abs(th) > 0.8:
            self.balancing = False
        if self.balancing:
            err = np.array([p - self.reference(t)["ref"], pdot, th, thd])
            return -(self.K @ err) + self.explore
        m, grav, ell = c["m"], c["grav"], c["l"]
        energy = 0.5 * m * ell**2 * thd**2 + m * grav * ell * np.cos(th)
        top = m * grav * ell
        pump = np.clip(g["swing"] * (top - energy) / top, -1.0, 1.0) * g["accel_max"]
        acc = -pump * np.sign(thd * np.cos(th)) - g["center_p"] * p - g["center_v"] * pdot
        cs, sn = np.cos(th), np.sin(th)
        force = acc * (c["h3"] + c["h4"] * cs**2) - c["h1"] * cs * sn - c["h2"] * sn * thd**2
        return np.array([force + self.explore])


CONTROLLERS: dict[str, Callable[..., Any]] = {
    "altitude_tracking": AltitudeTracking,
    "swingup_exploration": SwingUpExploration,
    "thrust_tracking": ThrustTracking,
}
