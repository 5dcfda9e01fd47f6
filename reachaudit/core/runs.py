"""An output folder owned by one run at a time.

A run takes ``out/.lock`` (an advisory ``flock``; a second run on the same folder is told
which run holds it), moves the previous run's verdict files (summaries, JUnit, reports)
into ``out/.previous/`` so that nothing stale looks current, and writes
``out/complete.json`` last, when it has finished: a folder without it holds an unfinished
or failed run. Flight folders never take a name that a command writes at the top of an
output folder (:data:`RESERVED`).
"""

from __future__ import annotations

import fcntl
import os
import socket
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from .. import __version__
from .errors import OutputError
from .outputs import remove_tree, write_json

#: What a command writes at the top of an output folder (and of ``ingest/``, ``replay/``).
VERDICT_FILES = (
    "summary.json", "junit.xml", "report.html", "report.pdf", "manifest.json", "replay.json",
    "gap.json", "gap.html", "gap.pdf", "validation.json", "validation.html", "learn.json",
    "ingest.json",
)  # fmt: skip
#: Names a flight's folder may not take.
RESERVED = frozenset(
    {"batches", "cache", "ingest", "learn", "kernels", "replay", "policies", "truth.json",
     "complete.json", ".lock", ".previous", *VERDICT_FILES}
)  # fmt: skip
COMPLETE = "complete.json"
LOCK = ".lock"
PREVIOUS = ".previous"


@contextmanager
def run_folder(out: Path, command: str) -> Iterator[dict[str, int]]:
    """Own ``out`` for one run of ``command``: lock it, move the previous run's verdict
    files aside and, when the body finishes, write :data:`COMPLETE` with the exit code
    the body stores in the yielded dict (``outcome["exit_code"]``). Raises
    :class:`OutputError` if ``out`` is a file or another run holds it."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"--out {out} is a file, not a folder: choose a folder")
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd = os.open(out / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise OutputError(f"cannot write to --out {out}: {exc.strerror}") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "unknown"
            raise OutputError(
                f"{out} is in use by another reachaudit run ({holder}): wait for it to "
                "finish or choose another --out"
            ) from None
        started = time.strftime("%Y-%m-%dT%H:%M:%S")
        note = f"pid {os.getpid()} on {socket.gethostname()}, `{command}`, since {started}"
        os.ftruncate(fd, 0)
        os.pwrite(fd, note.encode() + b"\n", 0)
        set_aside(out)
        outcome = {"exit_code": 0}
        try:
            yield outcome
        except BaseException:
            if created and {p.name for p in out.iterdir()} <= {LOCK}:
                remove_tree(out)  # a run that failed before writing leaves no folder
            raise
        write_json(
            out / COMPLETE,
            {"reachaudit": __version__, "command": command, "argv": sys.argv[1:],
             "exit_code": outcome["exit_code"], "finished_unix": round(time.time(), 3)},
        )  # fmt: skip
        remove_tree(out / PREVIOUS)
    finally:
        os.close(fd)  # releases the lock


def set_aside(out: Path) -> None:
    """Move the last run's completion marker and verdict files in ``out`` into
    ``out/.previous`` (a run that writes into sub-folders calls it for each)."""
    (out / COMPLETE).unlink(missing_ok=True)
    found = [out / n for n in VERDICT_FILES if (out / n).is_file()]
    if not found:
        return
    previous = out / PREVIOUS
    previous.mkdir(exist_ok=True)
    for path in found:
        path.replace(previous / path.name)
