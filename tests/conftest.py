"""Test-wide settings: batch commands run in-process unless a test asks for workers
(tests/test_executors.py), so that the suite does not start a pool per command; under
pytest-xdist (the default run: one test process per core) each test process's Numba and
BLAS run on one thread, so that the processes do not oversubscribe the cores."""

import fcntl
import json
import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

os.environ.setdefault("REACHAUDIT_EXECUTOR", "serial")
if os.environ.get("PYTEST_XDIST_WORKER"):
    for _name in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(_name, "1")

_invoke = CliRunner.invoke


def _invoke_stopping_on_ctrl_c(self: CliRunner, *args, **kwargs):
    """``CliRunner.invoke``, except that a command stopped by Ctrl-C (which the CLI turns
    into exit code 130) stops the test run, as Ctrl-C means, instead of failing one test
    and going on to the next."""
    result = _invoke(self, *args, **kwargs)
    if result.exit_code == 130:
        raise KeyboardInterrupt
    return result


CliRunner.invoke = _invoke_stopping_on_ctrl_c


@pytest.fixture(scope="session")
def demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """README command 1, ``reachaudit demo``, run once for the tests that read the
    bundled cases (``tests/test_demo.py``), its quadrotor audit (``tests/test_audit.py``)
    and its kernels (``tests/test_adversarial.py``), under a lock that pytest-xdist
    processes share: the first to ask runs it, the other waits for it; its output folder
    and its ``--json`` summary. The tests read it and copy what they change."""
    from reachaudit.cli import app

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # shared by the test processes of this run
    out, summary = root / "demo", root / "demo.json"
    with open(root / "demo.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not summary.exists():
            res = CliRunner().invoke(app, ["demo", "--out", str(out), "--json"])
            assert res.exit_code == 0, res.output
            summary.write_text(res.stdout[res.stdout.index("{") :])
    return out, json.loads(summary.read_text())


#: The longest modules, first (seconds of one test process each, measured with everything
#: compiled, 2026-12-21: the demo 109, the gap 62, the executors 41; the adversarial and
#: audit modules read the demo's output, so they come after the gap and the executors,
#: which take about as long as the demo on the other core). pytest-xdist hands out
#: whole modules in collection order (``--no-loadscope-reorder`` in pyproject.toml: by
#: default it puts the modules with the most tests first, which sent the demo's five
#: tests, its longest, near the end); one of these reached last keeps one core busy alone
#: for a minute or more at the end of the run, so they go first, and the shorter modules
#: fill in around them. The order within each module and among the others stays
#: pytest-randomly's.
LONGEST = ("test_demo.py", "test_gap.py", "test_executors.py", "test_adversarial.py",
           "test_audit.py", "test_real_cases.py")  # fmt: skip


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The :data:`LONGEST` modules first, in that order (after pytest-randomly's shuffle,
    which runs before this hook)."""
    rank = {name: i for i, name in enumerate(LONGEST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONGEST)))
