"""Safe sets: V, its gradient and the safe control on the grid; the safe-set file (CLI.md).

The file is an ``.npz`` without pickles: ``V`` (grid shape), ``grid_min``, ``grid_max``,
``periodic``, ``dim_names``, ``converged``, ``iterations``, ``meta`` (JSON), and
``dV`` (n, *grid) and ``u_star`` (m, *grid); with a sampled-data kernel
(:mod:`reachaudit.kernels.sampled`) also ``V_sampled`` (grid shape), its settings and
iteration in ``meta["sampled"]``. It is written to a temporary name and renamed when
complete.

Every file carries its own validity: V's convergence and volume, W's (``meta["sampled"]``:
``converged``, ``volume_fraction``, ``period``, its history), the grid and the digest of
the system it was computed for. :meth:`SafeSet.problem` reads them, and every command
that switches on a safe set refuses one it names a problem for.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..core.errors import InputError
from ..core.outputs import write_npz
from ..systems import System
from ..systems.tables import interpolate, interpolate_many
from .grid import Grid
from .hamiltonian import optimal_control
from .sampled import (
    SampledKernel,
    SampledSettings,
    diagnose,
    sampled_kernel,
    worst_per_control,
)
from .solver import DisturbanceBox, Solution
from .stencils import gradients


def _mean_gradient(V: np.ndarray, grid: Grid, scheme: str) -> np.ndarray:
    """The mean of the upwind derivatives (n, *grid)."""
    left, right = gradients(V, grid.dx, grid.periodic, scheme)
    return np.stack([0.5 * (a + b) for a, b in zip(left, right, strict=True)])


@dataclass
class SafeSet:
    """A discriminating kernel ``{V >= 0}`` with gradient ``dV`` and safe control ``u_star``;
    optionally the sampled-data decision function ``W`` (``meta["sampled"]`` its
    settings), whose gradient is ``dW``."""

    grid: Grid
    V: np.ndarray
    dV: np.ndarray
    u_star: np.ndarray
    converged: bool
    iterations: int
    meta: dict[str, Any]
    W: np.ndarray | None = None

    def __post_init__(self) -> None:
        parts = [self.V.reshape(1, -1), self.dV.reshape(self.grid.ndim, -1),
                 self.u_star.reshape(self.u_star.shape[0], -1)]  # fmt: skip
        self.dW: np.ndarray | None = None
        if self.W is not None:
            self.dW = _mean_gradient(self.W, self.grid, str(self.meta.get("scheme", "eno2")))
            parts += [self.W.reshape(1, -1), self.dW.reshape(self.grid.ndim, -1)]
        self._fields = np.ascontiguousarray(np.concatenate(parts), dtype=np.float64)
        self._w_row = 1 + self.grid.ndim + self.u_star.shape[0]
        doc = self.meta.get("sampled")
        keys = SampledSettings.__dataclass_fields__
        self._sampled = (
            None if self.W is None or doc is None
            else SampledSettings(**{k: v for k, v in doc.items() if k in keys})
        )  # fmt: skip
        self._args = (
            np.asarray(self.grid.lo, dtype=np.float64),
            np.asarray(self.grid.dx, dtype=np.float64),
            np.asarray(self.grid.shape, dtype=np.int64),
            np.asarray(self.grid.periodic, dtype=np.bool_),
        )

    @classmethod
    def from_solution(
        cls,
        system: System,
        solution: Solution,
        scheme: str | None = None,
        sampled: SampledSettings | None = None,
    ) -> SafeSet:
        """Gradient (mean of the upwind derivatives) and maximising control of a solution;
        with ``sampled``, also the sampled-data kernel ``W`` under the solution's own
        disturbance box."""
        grid = solution.grid
        V = solution.V.astype(np.float64)
        dV = _mean_gradient(V, grid, scheme or solution.settings.scheme)
        um = 0.5 * (system.u_min + system.u_max)
        uh = 0.5 * (system.u_max - system.u_min)
        P, u = dV.reshape(grid.ndim, -1), np.empty((grid.size, system.nu))
        for a, b in grid.chunks():
            _, g, _ = system.dynamics_batch(grid.points(a, b))
            u[a:b] = optimal_control(np.ascontiguousarray(P[:, a:b]), g, um, uh)
        meta = {
            "system": system.name,
            "variant": system.variant,
            "system_digest": system.digest,
            "disturbance": solution.disturbance,
            "scheme": solution.settings.scheme,
            "integrator": solution.settings.integrator,
            "cfl": solution.settings.cfl,
            "tolerance": solution.settings.tol,
            "window": solution.settings.window,
            "band": solution.settings.band,
            "dtype": solution.settings.dtype,
            "local_steps": solution.settings.local_steps,
            "dt": solution.dt,
            "tau": solution.tau,
            "residual": solution.residual,
            "volume_fraction": float(np.mean(V >= 0)),
            "seconds": round(solution.seconds, 3),
            "control_names": list(system.control_names),
            "reachaudit": __version__,
        }
        safe = cls(
            grid, V, dV, u.T.reshape((system.nu, *grid.shape)), solution.converged,
            solution.iterations, meta,
        )  # fmt: skip
        if sampled is None:
            return safe
        box = solution.box or DisturbanceBox.prior(system)
        return safe.with_sampled(system, box.lo, box.hi, sampled)

    def with_sampled(
        self, system: System, lo: np.ndarray, hi: np.ndarray, settings: SampledSettings
    ) -> SafeSet:
        """This safe set with the sampled-data kernel ``W`` for the disturbance box ``lo``,
        ``hi`` (N or 1, k) and ``settings`` (:mod:`reachaudit.kernels.sampled`)."""
        scheme = str(self.meta.get("scheme", "eno2"))
        kernel: SampledKernel = sampled_kernel(system, self.grid, self.V, lo, hi, scheme, settings)
        meta = {**self.meta, "sampled": kernel.meta()}
        return SafeSet(self.grid, self.V, self.dV, self.u_star, self.converged, self.iterations,
                       meta, kernel.W)  # fmt: skip

    @property
    def volume_fraction(self) -> float:
        """Fraction of grid nodes inside the kernel."""
        return float(np.mean(self.V >= 0))

    @property
    def sampled_volume(self) -> float | None:
        """Fraction of grid nodes with ``W >= 0``; None without W."""
        return None if self.W is None else float(np.mean(self.W >= 0))

    def validity(self) -> dict[str, Any]:
        """What a consumer records of this safe set: V's and W's convergence and volume,
        the grid, the control period and the system's digest."""
        info = self.meta.get("sampled") or {}
        return {
            "system": self.meta.get("system"),
            "variant": self.meta.get("variant"),
            "system_digest": self.meta.get("system_digest"),
            "disturbance": self.meta.get("disturbance"),
            "grid": list(self.grid.shape),
            "V": {"converged": self.converged, "iterations": self.iterations,
                  "volume_fraction": self.volume_fraction},
            "W": None if self.W is None else {
                "converged": bool(info.get("converged")), "periods": info.get("periods"),
                "period": info.get("period"), "volume_fraction": self.sampled_volume,
            },
        }  # fmt: skip

    def problem(self, system: System | None = None, sampled: bool = True) -> str | None:
        """Why this safe set cannot be switched on for ``system`` (None: any), with the
        remedy; None if it can. ``sampled``: the supervisors decide per control period and
        need a converged, non-empty W."""
        meta = self.meta
        if system is not None and meta.get("system_digest") != system.digest:
            name = f"{meta.get('system', '?')}" + (f":{meta['variant']}" if meta.get("variant")
                                                    else "")  # fmt: skip
            want = system.name + (f":{system.variant}" if system.variant else "")
            return (f"it was computed for the system {name} (digest "
                    f"{str(meta.get('system_digest'))[:12]}), not for {want} (digest "
                    f"{system.digest[:12]}): compute one with reachaudit kernel --system "
                    f"{want}")  # fmt: skip
        if system is not None and tuple(self.grid.names) != tuple(system.state_names):
            return f"its grid's axes {self.grid.names} are not {system.name}'s states"
        if not self.volume_fraction > 0:
            return "its kernel V >= 0 is empty: no state of the grid can be kept in K"
        if not self.converged:
            return (f"its kernel V did not converge in {self.iterations} steps (residual "
                    f"{meta.get('residual', float('nan')):.2g}): recompute it with a "
                    "looser --tol or the other --accuracy")  # fmt: skip
        if not sampled:
            return None
        info = meta.get("sampled")
        if self.W is None or info is None:
            return ("it has no sampled-data kernel W, which the per-period supervisors switch "
                    "on: recompute it with reachaudit kernel (without --period 0)")  # fmt: skip
        if "confirm" not in info:
            return (
                "its W was written by a reachaudit whose convergence test could stop "
                "during a pause of W's drain: recompute it with reachaudit kernel"
            )
        return diagnose(info)

    @property
    def sampled(self) -> SampledSettings | None:
        """The settings of the sampled-data kernel ``W``, None without one."""
        return self._sampled

    def sampled_at(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """``W`` and ``dW/dx`` (n,) at a state ``x`` (n,), interpolated."""
        if self.W is None:
            raise InputError("this safe set has no sampled-data kernel")
        rows = self._fields[self._w_row :]
        out = interpolate(rows, *self._args, np.asarray(x, dtype=np.float64))
        return float(out[0]), out[1:]

    def values_and_gradients(
        self, X: np.ndarray, sampled: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """``V`` (M,) and ``dV/dx`` (M, n) at states ``X`` (M, n); ``W`` and ``dW/dx`` with
        ``sampled``."""
        n = self.grid.ndim
        if sampled:
            if self.W is None:
                raise InputError("this safe set has no sampled-data kernel")
            rows = self._fields[self._w_row :]
        else:
            rows = self._fields[: 1 + n]
        out = interpolate_many(rows, *self._args, np.ascontiguousarray(X, dtype=np.float64))
        return out[:, 0], out[:, 1:]

    def worst_after(
        self, system: System, x: np.ndarray, U: np.ndarray, corners: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per held control of ``U`` (c, m), over the held disturbances ``corners`` (q, k):
        the least of ``W`` one control period after ``x`` (n,) and ``l`` on the way, and the
        least ``l`` on the way alone."""
        settings = self.sampled
        if settings is None:
            raise InputError("this safe set has no sampled-data kernel")
        steps = settings.steps
        Y, L = system.module.successors(
            np.asarray(x, dtype=np.float64), U, corners, settings.period / steps, steps
        )
        return worst_per_control(self._fields[self._w_row], *self._args, Y, L, corners.shape[0])

    def at(self, x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """``V``, ``dV/dx`` (n,) and ``u*`` (m,) at a state ``x`` (n,), interpolated."""
        out = interpolate(self._fields[: self._w_row], *self._args, np.asarray(x, dtype=np.float64))
        n = self.grid.ndim
        return float(out[0]), out[1 : 1 + n], out[1 + n :]

    def values(self, X: np.ndarray) -> np.ndarray:
        """``V`` at states ``X`` (M, n)."""
        X = np.ascontiguousarray(X, dtype=np.float64)
        return interpolate_many(self._fields[:1], *self._args, X)[:, 0]

    def slice2d(
        self, dims: tuple[int, int], fixed: dict[int, float], resolution: int = 200
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A 2-D section of V: axes (resolution,) of ``dims`` and V (resolution, resolution),
        the other states held at ``fixed`` (default: mid-grid)."""
        a, b = dims
        xa = np.linspace(self.grid.lo[a], self.grid.hi[a], resolution)
        xb = np.linspace(self.grid.lo[b], self.grid.hi[b], resolution)
        base = 0.5 * (self.grid.lo + self.grid.hi)
        for i, v in fixed.items():
            base[i] = v
        A, B = np.meshgrid(xa, xb, indexing="ij")
        X = np.tile(base, (A.size, 1))
        X[:, a], X[:, b] = A.ravel(), B.ravel()
        return xa, xb, self.values(X).reshape(A.shape)

    def save(self, path: Path) -> Path:
        """Write the safe-set file atomically."""
        arrays = dict(
            V=self.V,
            grid_min=self.grid.lo,
            grid_max=self.grid.hi,
            shape=np.asarray(self.grid.shape),
            periodic=self.grid.periodic,
            dim_names=np.asarray(self.grid.names),
            converged=np.asarray(self.converged),
            iterations=np.asarray(self.iterations),
            meta=np.asarray(json.dumps(self.meta)),
            dV=self.dV,
            u_star=self.u_star,
            **({} if self.W is None else {"V_sampled": self.W}),
        )
        return write_npz(Path(path), arrays)

    @classmethod
    def load(cls, path: Path) -> SafeSet:
        """Read a safe-set file (without ``u_star``/``dV`` they are zeros)."""
        with np.load(path, allow_pickle=False) as f:
            V = f["V"]
            grid = Grid(
                f["grid_min"], f["grid_max"], V.shape, f["periodic"].astype(bool),
                tuple(str(s) for s in f["dim_names"]),
            )  # fmt: skip
            dV = f["dV"] if "dV" in f else np.zeros((grid.ndim, *V.shape))
            u = f["u_star"] if "u_star" in f else np.zeros((1, *V.shape))
            W = f.get("V_sampled")
            return cls(
                grid, V, dV, u, bool(f["converged"]), int(f["iterations"]),
                json.loads(str(f["meta"])), W,
            )  # fmt: skip
