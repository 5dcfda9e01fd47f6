"""The adversarial campaign of ``tests/test_adversarial.py`` under both rules, as a table.

Both systems, prior and learned kernels, the four adversaries inside D(x), ten seeds of
20 s, both supervisors, once under the sampled-data rule and once under the paper's
continuous-time rule: exits from K, collisions and the deepest exit per cell.

    .venv/bin/python benchmarks/adversarial.py [--seeds 10] [--duration 20]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from reachaudit.replay.adversaries import adversaries, stress, stress_kernels
from reachaudit.systems import load_system


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--duration", type=float, default=20.0)
    args = parser.parse_args()
    start = time.perf_counter()
    print("| system | kernel | adversary | supervisor | sampled: exits / collisions (deepest) "
          "| paper: exits / collisions (deepest) |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as root:
        for name in ("quadrotor", "cartpole"):
            system = load_system(name)
            for which, (safe, bound) in stress_kernels(system, Path(root) / name).items():
                for adversary, push in adversaries(system, safe, bound).items():
                    for kind in ("standard", "validated"):
                        cells = []
                        for rule in ("sampled", "paper"):
                            exits = hits = 0
                            deepest = 0.0
                            for seed in range(args.seeds):
                                m = stress(system, safe, bound, kind, rule, push, seed,
                                           args.duration)  # fmt: skip
                                exits += m["violations"]
                                hits += m["collisions"]
                                deepest = max(deepest, m["worst_depth"])
                            cells.append(f"{exits} / {hits} ({deepest:.3f})")
                        print(f"| {name} | {which} | {adversary} | {kind} | {cells[0]} | "
                              f"{cells[1]} |", flush=True)  # fmt: skip
    print(f"\n{time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
