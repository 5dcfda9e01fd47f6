"""Ingestion throughput against a plain rosbags AnyReader deserialise-everything loop.

Run: .venv/bin/python benchmarks/bench_ingest.py [--repeat 3]
Both sides read the same bundled logs in the same run; the peer only deserialises every
message, while reachaudit's ingest also aligns, differentiates, computes residuals and
batches and writes its Parquet and JSON outputs. Reports the median of the repeats.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from importlib import resources
from pathlib import Path

from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from reachaudit.pipeline.containers import read_log
from reachaudit.pipeline.ingest import ingest_logs
from reachaudit.pipeline.profiles import load_profile
from reachaudit.systems import load_system


def anyreader_all(files: list[Path]) -> int:
    """The peer: open each log with AnyReader and deserialise every message."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    n = 0
    for f in files:
        with AnyReader([f], default_typestore=store) as reader:
            for conn, _, raw in reader.messages():
                reader.deserialize(raw, conn.msgtype)
                n += 1
    return n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    sample = Path(str(resources.files("reachaudit.data") / "sample"))
    sets = {
        "quadrotor (3 x MCAP ROS 2)": ("quadrotor", sorted((sample / "quadrotor").glob("*.mcap"))),
        "cartpole (3 x ROS 1 bag)": ("cartpole", sorted((sample / "cartpole").glob("*.bag"))),
    }
    columns = ("messages", "AnyReader", "read only", "ingest", "ratio")
    widths = (8, 12, 12, 12, 6)
    print(f"{'logs':28} " + " ".join(f"{c:>{w}}" for c, w in zip(columns, widths, strict=True)))
    for label, (name, files) in sets.items():
        system, profile = load_system(name), load_profile(name)
        with tempfile.TemporaryDirectory() as tmp:
            ingest_logs(files[:1], system, profile, Path(tmp) / "warm")  # JIT and caches
            peer, read, full = [], [], []
            for k in range(args.repeat):
                t = time.perf_counter()
                n = anyreader_all(files)
                peer.append(time.perf_counter() - t)
                t = time.perf_counter()
                for f in files:
                    read_log(f, profile.requests())
                read.append(time.perf_counter() - t)
                t = time.perf_counter()
                ingest_logs(files, system, profile, Path(tmp) / f"run{k}")
                full.append(time.perf_counter() - t)
        p, r, i = (statistics.median(v) for v in (peer, read, full))
        print(f"{label:28} {n:8d} {n / p:10.0f}/s {n / r:10.0f}/s {n / i:10.0f}/s {p / i:6.2f}")
    print("ratio = AnyReader time / reachaudit ingest time (end to end); > 1 is faster")


if __name__ == "__main__":
    main()
