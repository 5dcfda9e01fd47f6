"""What the sampled-data supervisor costs: replays of 60 s quadrotor flights on one core.

Replays the bundled quadrotor flights (60 s each, 1800 control ticks) on their true
plant (``truth.json``) under both supervisors, each flight under the sampled-data rule and
under the paper's continuous-time rule, in the same run; each replay timed after a
warm-up, best of ``--repeat``. Run it from outside the repository with another checkout
on ``PYTHONPATH`` to time that version too (one that predates the rules replays with the
paper's rule only):

    NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/bench_replay.py
"""

from __future__ import annotations

import argparse
import json
import os
import time
from importlib import resources
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from reachaudit.kernels.grid import Grid
from reachaudit.kernels.safeset import SafeSet
from reachaudit.kernels.solver import SolverSettings, solve
from reachaudit.pipeline.ingest import ingest_logs
from reachaudit.pipeline.profiles import load_profile
from reachaudit.replay.counterfactual import RecordedFlight, replay_flight, truth_plant
from reachaudit.replay.supervisors import DisturbanceBound, Supervisor
from reachaudit.systems import load_system


def _both(q, flight, plant, safe, bound, rule_args: dict) -> float:
    """Seconds to replay ``flight`` under the standard and the validated supervisor."""
    start = time.perf_counter()
    for kind in ("standard", "validated"):
        replay_flight(q, flight, plant, Supervisor(kind, q, safe, bound, **rule_args))
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--out", type=Path, default=Path("/tmp/bench-replay"))
    args = parser.parse_args()
    q = load_system("quadrotor")
    sample = Path(str(resources.files("reachaudit.data") / "sample" / "quadrotor"))
    logs = sorted(sample.glob("*.mcap"))
    result = ingest_logs(logs, q, load_profile("quadrotor"), args.out / "ingest")
    sol = solve(q, Grid.for_system(q), settings=SolverSettings.with_accuracy("fast"))
    rules = ["paper"]
    if hasattr(SafeSet, "with_sampled"):
        from reachaudit.kernels.sampled import SampledSettings

        safe = SafeSet.from_solution(q, sol, sampled=SampledSettings.for_system(q))
        rules.insert(0, "sampled")
    else:  # a version without the sampled-data rule
        safe = SafeSet.from_solution(q, sol)
    bound = DisturbanceBound(q)
    rows: dict[str, list[float]] = {rule: [] for rule in rules}
    for f in result.flights:
        flight = RecordedFlight.load(q, f.folder, str(f.log))
        plant = truth_plant(sample / "truth.json", flight.flight_id)
        for rule in rules:
            extra = {} if rule == "paper" and len(rules) == 1 else {"rule": rule}
            both = (q, flight, plant, safe, bound, extra)
            _both(*both)  # warm-up: compilation, caches
            rows[rule].append(min(_both(*both) for _ in range(args.repeat)))
    doc = {rule: {"seconds_per_flight_both_supervisors": times} for rule, times in rows.items()}
    if "sampled" in rows:
        doc["ratio_sampled_over_paper"] = [
            s / p for s, p in zip(rows["sampled"], rows["paper"], strict=True)
        ]
    print(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
