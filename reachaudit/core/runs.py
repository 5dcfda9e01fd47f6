"""An output folder owned by one run at a time.

A run takes ``out/.lock`` (an advisory ``flock``; a second run on the same folder is told
which run holds it), moves the previous run's verdict files (summaries, JUnit, reports)
into ``out/.previous/`` so that nothing stale looks current, and writes
``out/complete.json`` last, when it has finished: a folder without it holds an unfinished
or failed run. Flight folders never take a name that a command writes at the top of an
output folder (:data:`RESERVED`).

The folder stays the user's: nothing in it is followed (the lock is opened with
``O_NOFOLLOW``, ``.previous`` must be a real folder), a run refuses a folder holding
entries no reachaudit run wrote (the lock records what the last run left at the top), and
``--out`` may not lie inside an input (a bag folder's hash would take in the outputs).
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import socket
import stat
import sys
import time
from collections.abc import Iterable, Iterator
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
#: The temporary names of :mod:`reachaudit.core.outputs` (left by a killed run).
_TEMPORARY = re.compile(r"^\..+\.\d+\.(tmp|old)$")


def check_outside(out: Path, inputs: list[Path]) -> None:
    """Refuse an ``out`` that is an input or lies inside an input folder."""
    where = Path(out).resolve()
    for path in inputs:
        source = Path(path).resolve()
        if where == source or (source.is_dir() and where.is_relative_to(source)):
            raise OutputError(f"--out {out} lies inside the input {path}: its outputs would "
                              "become part of the input; choose a folder outside it")  # fmt: skip


def _open_lock(out: Path) -> tuple[int, set[str] | None]:
    """The lock's descriptor, never through a link, and the top-level names the last run
    left (None: a folder without a lock, or a lock that does not record them)."""
    path = out / LOCK
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        if os.path.islink(path):
            raise OutputError(f"{path} is a symbolic link, which reachaudit does not follow: "
                              "remove it, or choose another --out") from None  # fmt: skip
        raise OutputError(f"cannot write to --out {out}: {exc.strerror}") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise OutputError(f"{path} is not a regular file: remove it, or choose another --out")
    text = os.pread(fd, 1 << 20, 0).decode(errors="replace").splitlines()
    owned = None
    if len(text) > 1:
        try:
            owned = set(json.loads(text[1]).get("owned", []))
        except (ValueError, AttributeError):
            owned = None
    return fd, owned


def _foreign(out: Path, owned: set[str] | None) -> list[str]:
    """Top-level entries of ``out`` that are not in ``owned``, what the last run left
    (None: a lock of an older reachaudit, which did not record it: none)."""
    if owned is None:
        return []
    names = {os.fsdecode(n) for n in os.listdir(out)} - {LOCK, PREVIOUS, COMPLETE}
    return sorted(n for n in names - owned if not _TEMPORARY.match(n))


def _record(fd: int, note: str, out: Path) -> None:
    """Rewrite the lock: who holds it, and the top-level names now in ``out``."""
    owned = sorted(os.fsdecode(n) for n in os.listdir(out) if os.fsdecode(n) != LOCK)
    os.ftruncate(fd, 0)
    os.pwrite(fd, (note + "\n" + json.dumps({"owned": owned}) + "\n").encode(), 0)


@contextmanager
def run_folder(
    out: Path, command: str, inputs: Iterable[Path] = (), nested: bool = False
) -> Iterator[dict[str, int]]:
    """Own ``out`` for one run of ``command`` on ``inputs``: lock it, move the previous
    run's verdict files aside and, when the body finishes, write :data:`COMPLETE` with the
    exit code the body stores in the yielded dict (``outcome["exit_code"]``). Raises
    :class:`OutputError` if ``out`` is a file, holds entries no run wrote, lies inside an
    input, or another run holds it. ``nested``: ``out`` is a folder of an output folder
    this run already owns (a demo's case), so what it holds without a lock of its own
    was written by an earlier run (a demo of a reachaudit that did not lock its cases)."""
    out = Path(out)
    if out.is_symlink() and not out.is_dir():
        raise OutputError(f"--out {out} is a link to no folder: choose a folder")
    if out.exists() and not out.is_dir():
        raise OutputError(f"--out {out} is a file, not a folder: choose a folder")
    check_outside(out, list(inputs))
    created = not out.exists()
    existed = False
    if not created:
        with os.scandir(out) as entries:
            existed = any(True for _ in entries)
    had_lock = os.path.lexists(out / LOCK)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot write to --out {out}: {exc.strerror}") from None
    fd, owned = _open_lock(out)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 4096, 0).decode(errors="replace").splitlines()
            raise OutputError(
                f"{out} is in use by another reachaudit run ({holder[0] if holder else '?'}): "
                "wait for it to finish or choose another --out"
            ) from None
        foreign = _foreign(out, owned if had_lock else set()) if existed and not (
            nested and not had_lock) else []  # fmt: skip
        if foreign:
            if not had_lock:
                os.close(fd)
                fd = -1
                (out / LOCK).unlink(missing_ok=True)
            shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if
                                              len(foreign) > 5 else "")  # fmt: skip
            raise OutputError(
                f"--out {out} holds entries no reachaudit run wrote ({shown}), which a run "
                "could replace: choose a new or empty folder, or move them out"
            )
        started = time.strftime("%Y-%m-%dT%H:%M:%S")
        note = f"pid {os.getpid()} on {socket.gethostname()}, `{command}`, since {started}"
        _record(fd, note, out)
        set_aside(out)
        outcome = {"exit_code": 0}
        try:
            yield outcome
        except BaseException:
            if created and {p.name for p in out.iterdir()} <= {LOCK}:
                remove_tree(out)  # a run that failed before writing leaves no folder
                raise
            _record(fd, note, out)
            raise
        write_json(
            out / COMPLETE,
            {"reachaudit": __version__, "command": command, "argv": sys.argv[1:],
             "exit_code": outcome["exit_code"], "finished_unix": round(time.time(), 3)},
        )  # fmt: skip
        remove_tree(out / PREVIOUS)
        _record(fd, note, out)
    finally:
        if fd >= 0:
            os.close(fd)  # releases the lock


def set_aside(out: Path) -> None:
    """Move the last run's completion marker and verdict files in ``out`` into
    ``out/.previous`` (a run that writes into sub-folders calls it for each); a
    ``.previous`` that is a link or not a folder is refused, never followed."""
    (out / COMPLETE).unlink(missing_ok=True)
    found = [out / n for n in VERDICT_FILES if os.path.lexists(out / n)]
    if not found:
        return
    previous = out / PREVIOUS
    if os.path.lexists(previous) and not stat.S_ISDIR(os.lstat(previous).st_mode):
        raise OutputError(f"{previous} is not a folder (a link?), which reachaudit does not "
                          "follow: remove it, or choose another --out")  # fmt: skip
    previous.mkdir(exist_ok=True)
    for path in found:
        path.replace(previous / path.name)
