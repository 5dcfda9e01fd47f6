"""An output folder stays the user's: nothing in it is followed, nothing reachaudit did not
write is replaced, and ``--out`` never lies inside an input."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from reachaudit.cli import app
from reachaudit.core.errors import OutputError
from reachaudit.core.runs import LOCK, PREVIOUS, run_folder

DATA = Path(__file__).resolve().parents[1] / "data" / "sample"
GOOD = sorted((DATA / "quadrotor").glob("*.mcap"))[0]
BAG2 = Path(__file__).resolve().parent / "fuzz_corpus" / "quad_db3"  # a ROS 2 bag folder
runner = CliRunner()


def _ingest(log: Path, out: Path) -> tuple[int, str]:
    res = runner.invoke(app, ["ingest", str(log), "--system", "quadrotor", "--out", str(out)])
    return res.exit_code, res.output


def test_a_linked_lock_is_not_followed_and_the_users_file_is_untouched(tmp_path: Path) -> None:
    victim = tmp_path / "precious.txt"
    victim.write_text("the user's words")
    out = tmp_path / "out"
    out.mkdir()
    (out / LOCK).symlink_to(victim)
    with pytest.raises(OutputError, match="symbolic link"), run_folder(out, "test"):
        pass
    assert victim.read_text() == "the user's words"


def test_a_linked_previous_folder_is_refused_and_nothing_moves_out(tmp_path: Path) -> None:
    out, elsewhere = tmp_path / "out", tmp_path / "elsewhere"
    elsewhere.mkdir()
    code, said = _ingest(GOOD, out)
    assert code == 0, said
    (out / PREVIOUS).symlink_to(elsewhere)
    code, said = _ingest(GOOD, out)
    assert code == 2 and "not a folder" in said, said
    assert list(elsewhere.iterdir()) == [] and (out / "ingest.json").is_file()


@pytest.mark.parametrize("planted", ["summary.json", "report.html", "batches", "quad_s1_f001"])
def test_an_entry_the_user_put_in_out_is_never_replaced(tmp_path: Path, planted: str) -> None:
    """A fresh folder holding the user's file, and a folder an ingest wrote to which the
    user added an entry it did not write: both refused by name, the entry untouched."""
    for first_run in (False, True):
        out = tmp_path / f"out{int(first_run)}"
        out.mkdir()
        if first_run:
            assert _ingest(GOOD, out)[0] == 0
        target = out / planted
        if target.exists():  # the ingest wrote it itself: not the user's
            continue
        if "." in planted:
            target.write_text("mine")
        else:
            target.mkdir()
            (target / "notes.txt").write_text("mine")
        code, said = _ingest(GOOD, out)
        assert code == 2 and planted in said and "no reachaudit run wrote" in said, said
        kept = target if "." in planted else target / "notes.txt"
        assert kept.read_text() == "mine"


def test_a_folder_reachaudit_wrote_is_reused_run_after_run(tmp_path: Path) -> None:
    out = tmp_path / "out"
    for _ in range(3):
        code, said = _ingest(GOOD, out)
        assert code == 0, said


def test_a_demo_case_folder_without_a_lock_of_its_own_is_the_demos(tmp_path: Path) -> None:
    """A case folder of a demo whose cases had no lock (an older reachaudit's): the
    demo, which owns the folder above it, runs there again; a command given that folder
    as ``--out`` refuses it; once the demo has run there, it is an output folder like any
    other, and its verdicts are set aside and replaced."""
    case = tmp_path / "demo" / "quadrotor"
    case.mkdir(parents=True)
    (case / "summary.json").write_text("{}")
    (case / "ingest").mkdir()
    with pytest.raises(OutputError, match="no reachaudit run wrote"), run_folder(case, "audit"):
        pass
    with run_folder(case, "demo", nested=True) as outcome:
        assert not (case / "summary.json").exists()  # the earlier verdict, set aside
        (case / "summary.json").write_text('{"new": true}')
        outcome["exit_code"] = 1
    assert '"exit_code": 1' in (case / "complete.json").read_text()
    with run_folder(case, "audit"):
        assert (case / "ingest").is_dir() and not (case / "summary.json").exists()


def test_out_inside_a_bag_folder_is_refused(tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    shutil.copytree(BAG2, bag)
    before = sorted(p.name for p in bag.rglob("*"))
    code, said = _ingest(bag, bag / "out")
    assert code == 2 and "inside the input" in said, said
    assert sorted(p.name for p in bag.rglob("*")) == before


def test_a_link_inside_a_bag_folder_is_refused_before_anything_reads_it(tmp_path: Path) -> None:
    """A link to a file that never ends (``/dev/zero``; ``/proc/self/pagemap`` in the
    report) would hang the folder's hash: refused by lstat at once."""
    bag = tmp_path / "bag"
    shutil.copytree(BAG2, bag)
    (bag / "extra.db3").symlink_to("/dev/zero")
    code, said = _ingest(bag, tmp_path / "out")
    assert code == 2 and "symbolic link" in said and "extra.db3" in said, said
    os.unlink(bag / "extra.db3")
    (bag / "notes").symlink_to(tmp_path)  # a folder link: not followed either
    code, said = _ingest(bag, tmp_path / "out2")
    assert code == 2 and "symbolic link" in said, said
