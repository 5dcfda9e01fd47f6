"""A short slice of the readers' fuzz campaign (benchmarks/fuzz_readers.py): mutated
MCAP, ROS 1 and ROS 2 inputs are read or refused with a clear error, never crash or hang."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from fuzz_readers import CORPUS, SEEDS, Case, campaign, mutate


def test_a_slice_of_the_fuzz_campaign_finds_no_crash_and_no_hang(tmp_path: Path) -> None:
    summary = campaign(inputs=120, workers=2, timeout=10.0, crashes=tmp_path)
    assert summary["outcomes"]["crash"] == 0, summary["crashes"]
    assert summary["outcomes"]["hang"] == 0, summary["crashes"]
    assert summary["outcomes"]["read"] + summary["outcomes"]["refused"] == 120
    assert summary["peak_worker_rss_mib"] < 1024


def _contents(path: Path) -> list[bytes]:
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    return [f.read_bytes() for f in files]


def test_mutations_are_seeded_and_change_every_seed_log(tmp_path: Path) -> None:
    for k, name in enumerate(SEEDS):
        folders = [tmp_path / f"{k}a", tmp_path / f"{k}b"]
        for f in folders:
            f.mkdir()
        a, b = (mutate(Case(name, 7), f) for f in folders)
        assert _contents(a) == _contents(b)
        assert _contents(a) != _contents(CORPUS / name)
