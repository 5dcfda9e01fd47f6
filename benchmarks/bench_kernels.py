"""The quadrotor discriminating kernel: reachaudit against hj_reachability, same run.

Run: .venv/bin/pip install -e '.[bench]' && cd benchmarks && ../.venv/bin/python
     bench_kernels.py [--sizes 41 61 81] [--ours fast accurate] [--dtypes float32 float64]

Both solve the SYSTEMS.md quadrotor at the prior D0 on the same n^3 grid, with the
same tight per-node Lax-Friedrichs bounds (hj_reachability's ``partial_max_magnitudes``
is overridden: its default ``|f| + |G_u| max|u|`` makes steps about 3x smaller here),
CFL 0.75 (reachaudit fast: 0.9) and the same convergence test (max |V(tau) -
V(tau - 0.1 s)| < 1e-4 on nodes with |V| <= 0.1, 4 cells from the faces).
hj_reachability runs WENO5 + TVD-RK3 in float32 (JAX's default); reachaudit runs
ENO2 + RK2 and WENO5 + RK3 in float32 (like for like) and float64 (its default), each
node at its own CFL step (``local_steps``, the solver's default). reachaudit's
``seconds`` is the solve as ``reachaudit kernel`` reports it (``Solution.seconds``:
the tables, the iteration and the convergence checks). Each solve runs in a fresh
subprocess so that
peak memory is its own; one-time compilation is timed apart. Agreement:
intersection-over-union of {V >= 0} and max |V difference| on the nodes near the zero
level, both against hj_reachability's solution.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

TOL, WINDOW, BAND, MARGIN, CFL, T_MAX = 1e-4, 0.1, 0.1, 4, 0.75, 30.0


def _converged(V: np.ndarray, before: np.ndarray, interior: np.ndarray) -> float:
    mask = interior & ((np.abs(V) <= BAND) | (np.abs(before) <= BAND))
    return float(np.abs(V - before)[mask].max()) if mask.any() else 0.0


def run_ours(n: int, accuracy: str, dtype: str, out: Path) -> dict:
    """reachaudit's solver; compilation happens on a small grid first."""
    from reachaudit.kernels.grid import Grid
    from reachaudit.kernels.solver import SolverSettings, solve
    from reachaudit.systems import load_system

    q = load_system("quadrotor")
    settings = SolverSettings.with_accuracy(
        accuracy, tol=TOL, window=WINDOW, band=BAND, dtype=dtype
    )
    t = time.perf_counter()
    solve(q, Grid.for_system(q, (9, 9, 9)), settings=replace(settings, t_max=0.1))
    compile_s = time.perf_counter() - t
    sol = solve(q, Grid.for_system(q, (n, n, n)), settings=settings)
    np.save(out, sol.V)
    return {
        "solver": f"reachaudit {accuracy} {dtype}", "n": n, "seconds": sol.seconds,
        "compile_seconds": compile_s, "steps": sol.iterations, "converged": sol.converged,
        "tau": sol.tau,
    }  # fmt: skip


def run_peer(n: int, out: Path) -> dict:
    """hj_reachability 0.7 with the same model, bounds and stopping rule."""
    import hj_reachability as hj
    import jax.numpy as jnp

    from reachaudit.kernels.grid import Grid
    from reachaudit.kernels.solver import DisturbanceBox, Problem
    from reachaudit.systems import load_system

    q = load_system("quadrotor")
    c = q.constants
    um, uh = 0.5 * (q.u_min + q.u_max), 0.5 * (q.u_max - q.u_min)
    dm, dh = 0.5 * (q.d_prior_lo + q.d_prior_hi), 0.5 * (q.d_prior_hi - q.d_prior_lo)

    class Quadrotor(hj.ControlAndDisturbanceAffineDynamics):
        def __init__(self) -> None:
            super().__init__(
                "max", "min", hj.sets.Box(jnp.array(q.u_min), jnp.array(q.u_max)),
                hj.sets.Box(jnp.array(q.d_prior_lo), jnp.array(q.d_prior_hi)),
            )  # fmt: skip

        def open_loop_dynamics(self, x, t):
            return jnp.array([x[1], c["kT"] * x[2] ** 2 + c["g"], -c["kp"] * x[2]])

        def control_jacobian(self, x, t):
            return jnp.array([[0.0], [0.0], [c["kp"]]])

        def disturbance_jacobian(self, x, t):
            return jnp.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])

        def partial_max_magnitudes(self, x, t, value, grad_value_box):
            gu, gd = self.control_jacobian(x, t), self.disturbance_jacobian(x, t)
            centre = self.open_loop_dynamics(x, t) + gu @ um + gd @ dm
            return jnp.abs(centre) + jnp.abs(gu) @ uh + jnp.abs(gd) @ dh

    dyn = Quadrotor()
    rng = np.random.default_rng(0)
    for _ in range(5):  # the peer's model is ours
        x, u, d = rng.uniform(q.grid_min, q.grid_max), rng.uniform(280, 580, 1), rng.normal(size=2)
        assert np.allclose(
            np.asarray(dyn(jnp.array(x), jnp.array(u), jnp.array(d), 0.0)), q.f(x, u, d), rtol=1e-5
        )
    mine = Grid.for_system(q, (n, n, n))
    grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(jnp.array(mine.lo), jnp.array(mine.hi)), (n, n, n)
    )
    settings = hj.SolverSettings.with_accuracy(
        "very_high", hamiltonian_postprocessor=hj.solver.backwards_reachable_tube, CFL_number=CFL
    )
    V = jnp.asarray(q.l_batch(mine.points()).reshape(mine.shape), dtype=jnp.float32)
    t0 = time.perf_counter()
    hj.step(settings, dyn, grid, 0.0, V, -1e-6, progress_bar=False).block_until_ready()
    compile_s = time.perf_counter() - t0
    interior = mine.interior(MARGIN)
    # the same bounds give the same CFL step as ours: count the peer's steps with it
    dt = Problem.build(q, mine, DisturbanceBox.prior(q)).stable_dt(CFL)
    start, tau, windows, converged = time.perf_counter(), 0.0, 0, False
    while tau < T_MAX - 1e-9:
        before = np.asarray(V)
        V = hj.step(settings, dyn, grid, -tau, V, -(tau + WINDOW), progress_bar=False)
        V.block_until_ready()
        tau += WINDOW
        windows += 1
        if _converged(np.asarray(V), before, interior) < TOL:
            converged = True
            break
    seconds = time.perf_counter() - start
    np.save(out, np.asarray(V, dtype=np.float64))
    return {
        "solver": "hj_reachability weno5", "n": n, "seconds": seconds,
        "compile_seconds": compile_s, "steps": windows * int(np.ceil(WINDOW / dt)),
        "converged": converged, "tau": tau,
    }  # fmt: skip


def _child(kind: str, n: int, out: Path, dtype: str = "float64") -> dict:
    """Run one solve in a fresh interpreter; add its peak memory."""
    code = (
        "import json, sys, resource; sys.path.insert(0, 'benchmarks'); import bench_kernels as b; "
        f"r = b.run_peer({n}, __import__('pathlib').Path('{out}')) if '{kind}' == 'peer' else "
        f"b.run_ours({n}, '{kind}', '{dtype}', __import__('pathlib').Path('{out}')); "
        "r['peak_mb'] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024; "
        "print(json.dumps(r))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(done.stderr[-2000:])
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[41, 61, 81])
    parser.add_argument("--ours", nargs="+", default=["fast", "accurate"])
    parser.add_argument("--dtypes", nargs="+", default=["float32", "float64"])
    args = parser.parse_args()
    print(f"{'solver':28} {'n':>4} {'seconds':>8} {'compile':>8} {'steps':>6} {'peak MB':>8} "
          f"{'speed-up':>8} {'IoU':>7} {'max|dV| band':>12} conv")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            peer_file = Path(tmp) / f"peer{n}.npy"
            peer = _child("peer", n, peer_file)
            Vp = np.load(peer_file)
            rows = [(peer, Vp)]
            for accuracy in args.ours:
                for dtype in args.dtypes:
                    f = Path(tmp) / f"{accuracy}{dtype}{n}.npy"
                    rows.append((_child(accuracy, n, f, dtype), np.load(f)))
            for r, V in rows:
                iou = np.sum((V >= 0) & (Vp >= 0)) / max(np.sum((V >= 0) | (Vp >= 0)), 1)
                band = (np.abs(Vp) <= BAND) | (np.abs(V) <= BAND)
                diff = float(np.abs(V - Vp)[band].max()) if band.any() else 0.0
                print(f"{r['solver']:28} {n:4d} {r['seconds']:8.1f} {r['compile_seconds']:8.1f} "
                      f"{r['steps']:6d} {r['peak_mb']:8.0f} {peer['seconds'] / r['seconds']:8.2f} "
                      f"{iou:7.4f} {diff:12.4f} {r['converged']}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
