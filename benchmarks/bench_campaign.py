"""An audit campaign of many simulated flights: serial against local worker processes.

Run: .venv/bin/python benchmarks/bench_campaign.py [--flights 40] [--duration 30]
     [--jobs 2] [--system quadrotor] [--grid 31,31,21]

Simulates the flights once (seeded), then audits them twice from scratch, each in its
own output folder and a fresh process: ``--executor serial`` and ``--executor processes
--jobs N``. The Numba cache is warmed by a small audit first, so neither run pays for
compilation. Reports the wall time of each, the speed-up, the per-flight cost of each
stage (stage wall time over flights, from ``manifest.json``) and whether both runs wrote
the same ``replay.json``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _cli(*args: str) -> float:
    """Run the CLI; its wall time [s]."""
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "reachaudit", *args], capture_output=True,
                          text=True)  # fmt: skip
    if done.returncode not in (0, 1):
        raise RuntimeError(done.stderr[-2000:])
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flights", type=int, default=40)
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--system", default="quadrotor")
    parser.add_argument("--grid", default=None)
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench_campaign_"))
    logs_dir = root / "logs"
    _cli("simulate", "--system", args.system, "--flights", str(args.flights), "--duration",
         str(args.duration), "--seed", "21", "--out", str(logs_dir))  # fmt: skip
    logs = sorted(str(p) for p in logs_dir.iterdir() if p.suffix in (".mcap", ".bag", ""))
    logs = [p for p in logs if not p.endswith(".json")]
    grid = ["--grid", args.grid] if args.grid else []
    base = ["audit", *logs, "--system", args.system, *grid]
    _cli("audit", *logs[:2], "--system", args.system, *grid, "--out", str(root / "warm"),
         "--executor", "processes", "--jobs", str(args.jobs))  # fmt: skip
    runs = {}
    for name, extra in (("serial", ["--executor", "serial"]),
                        (f"jobs{args.jobs}", ["--executor", "processes", "--jobs",
                                              str(args.jobs)])):  # fmt: skip
        out = root / name
        wall = _cli(*base, "--out", str(out), *extra)
        manifest = json.loads((out / "manifest.json").read_text())
        runs[name] = {
            "wall_s": round(wall, 1),
            "stages_s": manifest["timings_s"],
            "per_flight_s": {
                k: round(v / args.flights, 2) for k, v in manifest["timings_s"].items()
            },
            "replay_sha256": hashlib.sha256((out / "replay.json").read_bytes()).hexdigest(),
        }
    serial, parallel = runs["serial"], runs[f"jobs{args.jobs}"]
    doc = {
        "flights": args.flights,
        "duration_s": args.duration,
        "system": args.system,
        "runs": runs,
        "speedup": round(serial["wall_s"] / parallel["wall_s"], 2),
        "same_replay_json": serial["replay_sha256"] == parallel["replay_sha256"],
        "folder": str(root),
    }
    print(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
