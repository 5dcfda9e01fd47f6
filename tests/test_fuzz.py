"""A short slice of the readers' fuzz campaign (benchmarks/fuzz_readers.py): mutated
MCAP, ROS 1, ROS 2 and ULog inputs, byte mutations and structural ones of their schemas,
are read or refused with a clear error, never crash or hang."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from fuzz_readers import CORPUS, SCHEMA_KINDS, SEEDS, Case, campaign, mutate, structural


def test_a_slice_of_the_fuzz_campaign_finds_no_crash_and_no_hang(tmp_path: Path) -> None:
    summary = campaign(inputs=120, workers=2, timeout=10.0, crashes=tmp_path)
    assert summary["outcomes"]["crash"] == 0, summary["crashes"]
    assert summary["outcomes"]["hang"] == 0, summary["crashes"]
    assert summary["outcomes"]["read"] + summary["outcomes"]["refused"] == 120
    assert summary["peak_worker_rss_mib"] < 1024
    kinds = summary["outcomes_by_mutation"]
    assert {"bytes", "huge_array", "self", "cycle", "deep"} <= set(kinds), kinds
    structural = sum(sum(v.values()) for k, v in kinds.items() if k != "bytes")
    assert structural >= 40 and all(v.get("crash", 0) == 0 for v in kinds.values())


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


def test_every_schema_mutation_is_made_for_every_seed_with_schemas(tmp_path: Path) -> None:
    """Each structural kind rewrites each seed that carries schemas (and the log still
    differs from its seed)."""
    for kind in SCHEMA_KINDS:
        for k, name in enumerate(sorted(SEEDS)):
            case = next(Case(name, n) for n in range(k, 20000, len(SEEDS))
                        if structural(Case(name, n)) == kind or name == "quad_db3")  # fmt: skip
            if name == "quad_db3":
                assert structural(case) is None
                continue
            folder = tmp_path / f"{kind}_{k}"
            folder.mkdir()
            assert _contents(mutate(case, folder)) != _contents(CORPUS / name)
