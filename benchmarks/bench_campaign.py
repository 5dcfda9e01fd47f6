"""Audit campaigns of many simulated flights: cost per flight against campaign length.

Run: .venv/bin/python benchmarks/bench_campaign.py [--flights 10 20 40 80]
     [--duration 30] [--jobs 2] [--system quadrotor] [--grid 31,31,21] [--cold]
     [--plot campaign_cost.png]

Simulates the longest campaign once (seeded); a campaign of n flights audits its first
n logs. Each campaign is audited from scratch, in its own output folder and a fresh
process, with ``--executor serial`` and with ``--executor processes --jobs N``; with
``--cold`` also serially with ``--cold-start`` (every batch's GP hyperparameters
searched from scratch), the reference the warm-started chain is checked against. The
Numba cache is warmed by a small audit first, so no run pays for compilation.

Prints, per campaign and run, the wall time, seconds per flight, each stage's seconds per
flight (``manifest.json``), whether the 2-process run wrote the serial run's
``replay.json`` byte for byte, and how many of the flights' verdicts (recorded,
standard, validated) differ from the cold run's. ``--plot`` draws seconds per flight
against flights.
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


def _verdicts(out: Path) -> dict[tuple[str, str], str]:
    """(flight, replay) -> PASS/FAIL from an audit's ``summary.json``."""
    doc = json.loads((out / "summary.json").read_text())
    return {(f, mode): v["verdict"] for f, modes in doc["flights"].items()
            for mode, v in modes.items()}  # fmt: skip


def _audit(logs: list[str], base: list[str], out: Path, extra: list[str]) -> dict:
    wall = _cli("audit", *logs, *base, "--out", str(out), *extra)
    timings = json.loads((out / "manifest.json").read_text())["timings_s"]
    n = len(logs)
    return {
        "wall_s": round(wall, 1),
        "per_flight_s": round(wall / n, 2),
        "stages_per_flight_s": {k: round(v / n, 2) for k, v in timings.items()},
        "replay_sha256": hashlib.sha256((out / "replay.json").read_bytes()).hexdigest(),
    }


def _plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6), constrained_layout=True)
    flights = [r["flights"] for r in rows]
    for name, style in (("serial", "o-"), ("processes", "s--"), ("cold", "^:")):
        if name in rows[0]["runs"]:
            ax.plot(flights, [r["runs"][name]["per_flight_s"] for r in rows], style, label=name)
    ax.set_xscale("log", base=2)
    ax.set_xticks(flights, [str(n) for n in flights])
    ax.set_ylim(bottom=0)
    ax.set_xlabel("flights in the campaign (30 s each)")
    ax.set_ylabel("audit wall time per flight [s]")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flights", type=int, nargs="+", default=[10, 20, 40, 80])
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--system", default="quadrotor")
    parser.add_argument("--grid", default=None)
    parser.add_argument("--cold", action="store_true")
    parser.add_argument("--plot", type=Path, default=None)
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench_campaign_"))
    logs_dir = root / "logs"
    _cli("simulate", "--system", args.system, "--flights", str(max(args.flights)),
         "--duration", str(args.duration), "--seed", "21", "--out", str(logs_dir))  # fmt: skip
    every = sorted(str(p) for p in logs_dir.iterdir()
                   if p.suffix in (".mcap", ".bag") and not p.name.startswith("."))  # fmt: skip
    base = ["--system", args.system, *(["--grid", args.grid] if args.grid else [])]
    _cli("audit", *every[:2], *base, "--out", str(root / "warm"), "--executor", "processes",
         "--jobs", str(args.jobs))  # fmt: skip
    rows = []
    for n in args.flights:
        logs = every[:n]
        runs = {
            "serial": _audit(logs, base, root / f"n{n}_serial", ["--executor", "serial"]),
            "processes": _audit(logs, base, root / f"n{n}_processes",
                                ["--executor", "processes", "--jobs", str(args.jobs)]),
        }  # fmt: skip
        row = {
            "flights": n,
            "runs": runs,
            "same_replay_json": runs["serial"]["replay_sha256"]
            == runs["processes"]["replay_sha256"],
        }
        if args.cold:
            out = root / f"n{n}_cold"
            runs["cold"] = _audit(logs, base, out, ["--executor", "serial", "--cold-start"])
            warm, cold = _verdicts(root / f"n{n}_serial"), _verdicts(out)
            row["verdicts"] = len(cold)
            row["verdicts_differing_from_cold"] = sum(warm[k] != v for k, v in cold.items())
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.plot is not None:
        _plot(rows, args.plot)
    print(json.dumps({"system": args.system, "duration_s": args.duration, "jobs": args.jobs,
                      "folder": str(root), "campaigns": rows}, indent=2))  # fmt: skip


if __name__ == "__main__":
    main()
