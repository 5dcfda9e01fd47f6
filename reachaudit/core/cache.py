"""A content-addressed cache of intermediate results (one folder per result).

A result's key is the SHA-256 of everything it depends on: input file hashes, settings,
the code version with the digest of the package's source (:func:`code_digest`) and the
system's digest. It is built in a temporary folder and renamed
into place when complete, so an interrupted run never leaves a result that looks done.
The folder's files are listed with their SHA-256 in :data:`INDEX`; a reused result is
checked against that list first, and a result that fails the check (a truncated, edited
or unreadable file) is reported and built again. This guards against damage and
accidental edits, not against someone who can rewrite both the files and the index.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import logging
import os
import shutil
import socket
import time
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path
from typing import Any

from .. import __version__
from .errors import OutputError
from .outputs import fsync_dir, fsync_tree, sha256_file, write_with

log = logging.getLogger("reachaudit")

#: The file in each result folder that lists its other files and their SHA-256.
INDEX = ".index.json"
#: A temporary build folder of another machine (a shared cache) counts as abandoned
#: after this many seconds; on this machine, as soon as its process has ended.
FOREIGN_TMP_AGE = 86_400.0


#: The packages whose source decides every result, and the files of theirs that count.
PACKAGES = ("reachaudit", "reachaudit.systems", "reachaudit.pipeline", "reachaudit.kernels",
            "reachaudit.replay", "reachaudit.reports")  # fmt: skip
SOURCES = ("*.py", "*.j2")


@lru_cache(maxsize=1)
def code_digest() -> str:
    """SHA-256 of the package's source files (path and bytes, in path order): the code
    version of a result, which ``__version__`` alone is not (it changes by hand, if at
    all), so a cache never serves a result computed by other code."""
    h = hashlib.sha256()
    for name in PACKAGES:
        spec = importlib.util.find_spec(name)
        for root in spec.submodule_search_locations if spec else ():
            files = sorted(f for pattern in SOURCES for f in Path(root).rglob(pattern))
            for f in files:
                h.update(f"{name}/{f.relative_to(root).as_posix()}\0".encode())
                h.update(hashlib.sha256(f.read_bytes()).digest())
    return h.hexdigest()


def digest(*parts: Any) -> str:
    """A stable key for JSON-able parts (plus the code version and its source digest)."""
    text = json.dumps([__version__, code_digest(), *parts], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def _remove(folder: Path, tries: int = 50) -> None:
    """Remove a build folder, retrying while a file is still being written into it (an
    interrupted build can leave a library's writer thread finishing one)."""
    for _ in range(tries):
        shutil.rmtree(folder, ignore_errors=True)
        if not folder.exists():
            return
        time.sleep(0.05)


def _index(folder: Path) -> dict[str, str]:
    """``{relative path: sha256}`` of the files of a result folder (the index excluded)."""
    return {
        p.relative_to(folder).as_posix(): sha256_file(p)
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != INDEX
    }


def check(folder: Path) -> str | None:
    """What is wrong with a finished result folder, or None if its files match its index."""
    try:
        recorded = json.loads((folder / INDEX).read_text())["files"]
        found = _index(folder)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return f"its index cannot be read ({type(exc).__name__}: {exc})"
    if found != recorded:
        bad = sorted(set(found) ^ set(recorded)) or sorted(
            k for k in found if found[k] != recorded.get(k)
        )
        return "files differ from the ones built: " + ", ".join(bad)
    return None


def copy_out(entry: Path, target: Path) -> Path:
    """Copy a cached file or folder to ``target`` (an output), atomically and without
    the cache's index."""

    def copy(tmp: Path) -> None:
        try:
            if entry.is_dir():
                shutil.copytree(entry, tmp, ignore=shutil.ignore_patterns(INDEX))
            else:
                shutil.copyfile(entry, tmp)
        except shutil.Error as exc:  # copytree's list of (source, target, why)
            first = exc.args[0][0] if exc.args and exc.args[0] else (entry, tmp, str(exc))
            raise OSError(f"cannot copy {first[0]} to {target}: {first[2]}") from None

    return write_with(target, copy)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


class Cache:
    """Results under ``root/<stage>/<key>/``; counts what it built and what it reused."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.built: dict[str, int] = {}
        self.reused: dict[str, int] = {}
        self.rejected: list[str] = []
        self._swept: set[str] = set()
        self._host = socket.gethostname().replace(".", "_")

    def find(self, stage: str, key: str) -> Path | None:
        """The finished folder of ``stage/key`` if it passes its check; None if it is not
        built yet, or was damaged (then it is removed and reported)."""
        final = self.root / stage / key
        if not final.is_dir():
            return None
        problem = check(final)
        if problem is None:
            return final
        message = f"cache entry {final} is damaged ({problem}): building it again"
        log.warning(message)
        self.rejected.append(message)
        aside = final.with_name(f".{key}.{self._host}.{os.getpid()}.bad")
        try:
            final.rename(aside)
        except OSError:  # another worker moved it first
            return None
        _remove(aside)
        return None

    def sweep(self, stage: str) -> None:
        """Remove the temporary folders of ``stage`` that killed runs left behind."""
        folder = self.root / stage
        if stage in self._swept or not folder.is_dir():
            return
        self._swept.add(stage)
        now = time.time()
        for tmp in folder.glob(".*"):
            parts = tmp.name[1:].split(".")  # key, host, pid, tmp|bad (older: key, pid, tmp)
            if len(parts) < 3 or parts[-1] not in ("tmp", "bad") or not parts[-2].isdigit():
                continue
            pid = int(parts[-2])
            here = len(parts) == 3 or parts[-3] == self._host
            try:
                age = now - tmp.stat().st_mtime
            except OSError:
                continue
            if pid != os.getpid() and ((here and not _alive(pid)) or age > FOREIGN_TMP_AGE):
                _remove(tmp)

    def get_or_build(self, stage: str, key: str, build: Callable[[Path], None]) -> Path:
        """The folder of ``stage/key``, built by ``build(tmp_folder)`` if missing."""
        self.sweep(stage)
        found = self.find(stage, key)
        if found is not None:
            self.count(stage, built=False)
            return found
        final = self.root / stage / key
        tmp = final.with_name(f".{key}.{self._host}.{os.getpid()}.tmp")
        try:  # the folder is made inside: an interrupt right after mkdir still removes it
            _remove(tmp)
            tmp.mkdir(parents=True)
            build(tmp)
            (tmp / INDEX).write_text(json.dumps({"files": _index(tmp)}, indent=1))
            fsync_tree(tmp)
            tmp.rename(final)
            fsync_dir(final.parent)
        except OSError as exc:
            _remove(tmp)
            if not final.is_dir():
                raise
            problem = check(final)  # another worker's finished build, or the damaged one
            if problem is not None:
                raise OutputError(
                    f"cache entry {final} is damaged ({problem}) and could not be built again "
                    f"({exc.strerror or exc}): make the cache writable or remove the entry; "
                    "no result is taken from it"
                ) from None
        except BaseException:
            _remove(tmp)
            raise
        self.count(stage, built=True)
        return final

    def count(self, stage: str, built: bool) -> None:
        """Count one result of ``stage`` as built here (or in a worker) or reused."""
        counts = self.built if built else self.reused
        counts[stage] = counts.get(stage, 0) + 1
