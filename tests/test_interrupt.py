"""Ctrl-C stops a test run within seconds, also while a test runs a command in-process
(where the CLI turns the interrupt into exit code 130, which CliRunner would return as a
result and pytest would go on)."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from typer.testing import CliRunner

from reachaudit.cli import app

INNER = """
import time
from pathlib import Path

from typer.testing import CliRunner

from reachaudit.cli import app


def test_a_long_kernel(tmp_path):
    Path("started").write_text("")
    CliRunner().invoke(app, ["kernel", "--system", "quadrotor", "--grid", "101,101,81",
                             "--out", str(tmp_path / "k.npz")])


def test_the_next_one():
    time.sleep(120)
"""


def test_ctrl_c_during_an_in_process_command_stops_the_run(tmp_path: Path) -> None:
    # compile the kernel first: Numba's compilation cannot be interrupted
    warm = CliRunner().invoke(app, ["kernel", "--system", "quadrotor", "--grid", "11,11,11",
                                    "--out", str(tmp_path / "warm.npz")])  # fmt: skip
    assert warm.exit_code in (0, 2), warm.output
    (tmp_path / "test_inner.py").write_text(INNER)
    shutil.copy(Path(__file__).with_name("conftest.py"), tmp_path / "conftest.py")
    proc = subprocess.Popen(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:randomly", "-p", "no:cacheprovider",
         "test_inner.py"], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not (tmp_path / "started").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(1.0)
    sent = time.monotonic()
    proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=30)
    finally:
        proc.kill()
    took = time.monotonic() - sent
    # pytest's "interrupted" status, 2, or the SIGINT itself after pytest had reported the
    # interruption (seen once in CI: CPython ends with the signal at exit when it believes
    # a KeyboardInterrupt went unhandled); both are Ctrl-C stopping the run
    assert proc.returncode in (2, -signal.SIGINT), out
    assert "KeyboardInterrupt" in out and "no tests ran" in out, out  # the next one did not
    assert took < 15, took
