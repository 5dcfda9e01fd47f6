"""The PGSD study of the README: paper fig1 over many seeds and settings, as a table.

Each row runs ``reachaudit paper fig1 --seeds N`` with one change from the default and
reports, over the seeds, the mean and SD of the safe-control fraction and the final cost
without and with the safety metric, their paired difference (with minus without, with
its standard error), how many runs balanced (final 10 s cost below 0.05) and how many
left K (|p| > 0.5 at any time).

    .venv/bin/python benchmarks/fig1_study.py [--seeds 12]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from reachaudit.replay.learning import LearningSettings, fig1

ROWS = {
    "default (sampled rule, alpha 0.003, H 50)": {},
    "--alpha 0.001": {"alpha": 0.001},
    "--alpha 0.01": {"alpha": 0.01},
    "--alpha 0.03": {"alpha": 0.03},
    "--horizon 25": {"horizon": 25},
    "--horizon 100": {"horizon": 100},
    "--rule paper --threshold 0.05": {"rule": "paper", "threshold": 0.05},
    "--rule paper --threshold 0.02": {"rule": "paper", "threshold": 0.02},
}
BALANCED = 0.05  # final 10 s cost below which a run counts as balanced


def _row(name: str, doc: dict, seconds: float) -> str:
    without, with_ = doc["without_safety"], doc["with_safety"]

    def spread(values: list[float]) -> str:
        return f"{np.mean(values):.3f} ± {np.std(values):.3f}"

    sf0, sf1 = (np.array(d["safe_control_fraction"]) for d in (without, with_))
    fc0, fc1 = (np.array(d["final_cost"]) for d in (without, with_))
    diff = sf1 - sf0
    paired = f"{diff.mean():+.3f} ± {diff.std(ddof=1) / np.sqrt(len(diff)):.3f}"
    left = [sum(r["max_abs_position"] > 0.5 for r in d["runs"]) for d in (without, with_)]
    n = len(sf0)
    return (f"| {name} | {spread(sf0)} | {spread(sf1)} | {paired} | {fc0.mean():.2f} ± "
            f"{fc0.std():.2f} | {fc1.mean():.2f} ± {fc1.std():.2f} | "
            f"{int(np.sum(fc0 < BALANCED))}/{n} vs {int(np.sum(fc1 < BALANCED))}/{n} | "
            f"{left[0]} / {left[1]} | {seconds:.0f} s |")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=12)
    args = parser.parse_args()
    print("| setting | safe-control fraction without | with | paired difference | final "
          "cost without | with | balanced without vs with | runs leaving K (without / "
          "with) | wall |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for name, change in ROWS.items():
        with tempfile.TemporaryDirectory() as out:
            start = time.perf_counter()
            result = fig1(Path(out), list(range(args.seeds)), None, LearningSettings(**change))
            print(_row(name, result["doc"], time.perf_counter() - start), flush=True)


if __name__ == "__main__":
    main()
