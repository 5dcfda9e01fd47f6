"""A content-addressed cache of intermediate results (one folder per result).

A result's key is the SHA-256 of everything it depends on: input file hashes, settings,
the code version and the system's digest. It is built in a temporary folder and renamed
into place when complete, so an interrupted run never leaves a result that looks done.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from . import __version__


def digest(*parts: Any) -> str:
    """A stable key for JSON-able parts (plus the code version)."""
    text = json.dumps([__version__, *parts], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def file_hash(path: Path) -> str:
    """SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _remove(folder: Path, tries: int = 50) -> None:
    """Remove a build folder, retrying while a file is still being written into it (an
    interrupted build can leave a library's writer thread finishing one)."""
    for _ in range(tries):
        shutil.rmtree(folder, ignore_errors=True)
        if not folder.exists():
            return
        time.sleep(0.05)


class Cache:
    """Results under ``root/<stage>/<key>/``; counts what it built and what it reused."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.built: dict[str, int] = {}
        self.reused: dict[str, int] = {}

    def find(self, stage: str, key: str) -> Path | None:
        """The finished folder of ``stage/key``, or None if it is not built (yet)."""
        final = self.root / stage / key
        return final if final.is_dir() else None

    def get_or_build(self, stage: str, key: str, build: Callable[[Path], None]) -> Path:
        """The folder of ``stage/key``, built by ``build(tmp_folder)`` if missing."""
        found = self.find(stage, key)
        if found is not None:
            self.count(stage, built=False)
            return found
        final = self.root / stage / key
        tmp = final.with_name(f".{key}.{os.getpid()}.tmp")
        try:  # the folder is made inside: an interrupt right after mkdir still removes it
            _remove(tmp)
            tmp.mkdir(parents=True)
            build(tmp)
            tmp.rename(final)
        except OSError:
            _remove(tmp)
            if not final.is_dir():
                raise
            # another worker finished it first
        except BaseException:
            _remove(tmp)
            raise
        self.count(stage, built=True)
        return final

    def count(self, stage: str, built: bool) -> None:
        """Count one result of ``stage`` as built here (or in a worker) or reused."""
        counts = self.built if built else self.reused
        counts[stage] = counts.get(stage, 0) + 1
