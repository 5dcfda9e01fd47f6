"""Where the kernel solver stands against this machine: a roofline table, one run.

Run: .venv/bin/python benchmarks/roofline.py [--repeat 30]

For the quadrotor at 61^3 and the cart-pole at 31^4 (prior D0; float64 and float32), times each part
of one Runge-Kutta stage (median of the repeats): the upwind derivatives along every
axis (ENO2, WENO5) and the Lax-Friedrichs Hamiltonian with the stage's combination.
Each part's floating-point operations per node are counted from the source
(``kernels/stencils.py``, ``kernels/hamiltonian.py``; abs, min and max not counted) and
its bytes per node are the least it must move (the derivative kernels read V and write
the two derivatives per axis; the Hamiltonian reads those, the dynamics tables that
vary from node to node, V and V0, and writes the stage). The machine's side, measured in
the same run: a two-thread STREAM triad (``a = b + s c`` on 3 x 64 MiB, Numba), and the
double-precision peak from the clock (``/proc/cpuinfo``) x 16 flops per cycle per core
(two 4-wide FMA pipes, AVX2) x the usable cores; single precision twice that (8 lanes).
Bytes scale with the precision; the Hamiltonian's also count the per-node step
(``local_steps``).
"""

from __future__ import annotations

import argparse
import os
from functools import partial

import numpy as np
from numba import njit, prange
from timing import median_seconds

from reachaudit.kernels.grid import Grid
from reachaudit.kernels.hamiltonian import lax_friedrichs
from reachaudit.kernels.solver import DisturbanceBox, Problem
from reachaudit.kernels.stencils import SCHEMES
from reachaudit.systems import load_system

#: Flops per node and axis of one derivative pair (left and right).
STENCIL_FLOPS = {"eno2": 17, "weno5": 168}


def lf_flops(n: int, m: int, k: int) -> int:
    """Flops per node of the Lax-Friedrichs stage (see kernels/hamiltonian.py)."""
    return n * (4 + 6 * m + 6 * k + 5) + 4 * m + 4 * k + 5


@njit(parallel=True, cache=True)
def _triad(a: np.ndarray, b: np.ndarray, c: np.ndarray, s: float) -> None:
    for i in prange(a.shape[0]):
        a[i] = b[i] + s * c[i]


def _clock_ghz() -> float:
    with open("/proc/cpuinfo") as f:
        mhz = [float(line.split(":")[1]) for line in f if line.startswith("cpu MHz")]
    return max(mhz) / 1000.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=30)
    args = parser.parse_args()
    cores = len(os.sched_getaffinity(0))
    n = 8 << 20
    a, b, c = np.zeros(n), np.ones(n), np.ones(n)
    triad = 24 * n / median_seconds(lambda: _triad(a, b, c, 3.0), args.repeat) / 1e9
    peak = _clock_ghz() * 16 * cores
    print(f"machine: {cores} cores, peak {peak:.1f} GFlop/s (double; float32 twice), "
          f"STREAM triad {triad:.1f} GB/s; ridge {peak / triad:.1f} flops/byte")  # fmt: skip
    print(f"{'system':9} {'grid':9} {'dtype':7} {'part':16} {'ms':>7} {'ns/node':>8} "
          f"{'flop/node':>9} {'B/node':>7} {'GFlop/s':>8} {'% peak':>7} {'GB/s':>6} "
          f"{'% triad':>8}")  # fmt: skip
    for name, shape in (("quadrotor", (61, 61, 61)), ("cartpole", (31, 31, 31, 31))):
        for dtype in ("float64", "float32"):
            scale = 2 if dtype == "float32" else 1
            _case(name, shape, dtype, args.repeat, peak * scale, triad)


def _case(
    name: str, shape: tuple[int, ...], dtype: str, repeat: int, peak: float, triad: float
) -> None:
    """The table's rows of one system, grid and precision."""
    system = load_system(name)
    grid = Grid.for_system(system, shape)
    pr = Problem.build(system, grid, DisturbanceBox.prior(system), dtype)
    N, nd, F = grid.size, grid.ndim, np.dtype(dtype).type
    w = np.dtype(dtype).itemsize
    V = (pr.l.ravel() + 0.05 * np.random.default_rng(0).normal(size=N)).astype(dtype)
    Dm, Dp = np.empty((nd, N), dtype), np.empty((nd, N), dtype)
    steps = (pr.stable_dt(0.75) * pr.step_scale(4.0)).astype(dtype)

    def gradients(scheme: str) -> None:
        for i in range(nd):
            view = (int(np.prod(shape[:i])), shape[i], int(np.prod(shape[i + 1 :])))
            SCHEMES[scheme](V.reshape(view), F(grid.dx[i]), bool(grid.periodic[i]),
                            Dm[i].reshape(view), Dp[i].reshape(view))  # fmt: skip

    def hamiltonian() -> None:
        lax_friedrichs(Dm, Dp, pr.h, pr.g, pr.gd, pr.um, pr.uh, pr.dm, pr.dh, V, V, F(0.5),
                       F(0.5), steps, F(pr.floor), pr.gkind, pr.gdkind)  # fmt: skip

    # per node: Dm, Dp, h, the varying columns of g and G_d, a per-node box, V, V0, the
    # step, out
    varying = int(np.sum(pr.gkind == 2) + np.sum(pr.gdkind == 2))
    box = 2 * w * pr.dm.shape[1] if pr.dm.shape[-1] == N else 0
    lf_bytes = 2 * w * nd + w * nd + w * varying + box + 4 * w
    parts = [(f"{s} derivatives", partial(gradients, s), STENCIL_FLOPS[s] * nd, 3 * w * nd)
             for s in ("eno2", "weno5")]  # fmt: skip
    parts.append(("Lax-Friedrichs", hamiltonian, lf_flops(nd, len(pr.um), pr.dm.shape[1]),
                  lf_bytes))  # fmt: skip
    for label, fn, flops, nbytes in parts:
        t = median_seconds(fn, repeat)
        gflops, gbs = flops * N / t / 1e9, nbytes * N / t / 1e9
        print(f"{name:9} {'x'.join(map(str, shape)):9} {dtype:7} {label:16} {t * 1e3:7.2f} "
              f"{t / N * 1e9:8.2f} {flops:9d} {nbytes:7.0f} {gflops:8.1f} "
              f"{gflops / peak:7.1%} {gbs:6.1f} {gbs / triad:8.1%}")  # fmt: skip


if __name__ == "__main__":
    main()
