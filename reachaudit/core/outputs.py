"""The output layer: every file reachaudit writes goes through here.

A file is written to a temporary name in its own folder, flushed and fsynced, then
renamed over the target, and the folder is fsynced: a reader (or a rerun after a crash
or a power cut) sees the old file or the new one, never half of one. A folder of several
files is built the same way under a staging name (:func:`staged_folder`). File names
made from user strings go through :func:`safe_name`; digests are the files' true SHA-256.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import stat
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from .errors import InputError

#: Characters allowed in a file or folder name made from a user's string.
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]")
#: Longest such name, in characters (far below every file system's 255 bytes).
NAME_MAX = 96


def safe_name(text: str, fallback: str = "flight", reserved: frozenset[str] = frozenset()) -> str:
    """``text`` as a file name: each character other than letters, digits, ``.``, ``_``
    and ``-`` replaced by ``_``, no leading dot, at most :data:`NAME_MAX` characters (a
    longer one is cut and ends in 8 hex digits of its SHA-256, so distinct long names stay
    distinct). A name in ``reserved`` (or empty) gets a ``_`` appended (or is ``fallback``).
    """
    base = _UNSAFE.sub("_", text).lstrip(".") or fallback
    if len(base) > NAME_MAX:
        tag = hashlib.sha256(text.encode("utf-8", "surrogateescape")).hexdigest()[:8]
        base = f"{base[: NAME_MAX - 9]}-{tag}"
    while base in reserved:
        base += "_"
    return base


def sha256_file(path: Path) -> str:
    """SHA-256 of a file's bytes (what ``sha256sum`` prints)."""
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def npz_digest(path: Path, skip: tuple[str, ...] = ("meta",)) -> str:
    """SHA-256 of an ``.npz`` file's arrays (names, dtypes, shapes, bytes) but ``skip``:
    the content a computation reads, not its notes (a table's report)."""
    h = hashlib.sha256()
    with np.load(path, allow_pickle=False) as f:
        for name in sorted(k for k in f.files if k not in skip):
            a = np.ascontiguousarray(f[name])
            h.update(f"{name}:{a.dtype.str}:{a.shape}:".encode())
            h.update(a.tobytes())
    return h.hexdigest()


def walk_tree(folder: Path) -> list[Path]:
    """Every entry below ``folder`` (files, folders, links and the rest), without
    following a symbolic link anywhere."""
    out = []
    for root, dirs, files in os.walk(folder, followlinks=False):
        out += [Path(root) / name for name in (*dirs, *files)]
    return out


def sha256_tree(folder: Path) -> str:
    """SHA-256 of a folder: of the lines ``<sha256>  <relative path>`` of its files in
    path order, which is what ``cd F && find . -type f -printf '%P\\n' | LC_ALL=C sort |
    xargs -d '\\n' sha256sum | sha256sum`` prints. Refuses a folder holding a link or
    anything but files and folders (nothing outside it is read)."""
    folder = Path(folder)
    names = []
    for p in walk_tree(folder):
        mode = os.lstat(p).st_mode
        if stat.S_ISREG(mode):
            names.append(_relative(p, folder))
        elif not stat.S_ISDIR(mode):
            raise InputError(f"{p}: a link or special file inside a folder: not read")
    names.sort()
    lines = b"".join(
        sha256_file(folder / os.fsdecode(n)).encode() + b"  " + n + b"\n" for n in names
    )
    return hashlib.sha256(lines).hexdigest()


def _relative(path: Path, root: Path) -> bytes:
    """``path`` relative to ``root`` as the file system's bytes (POSIX separators)."""
    return os.fsencode(path.relative_to(root).as_posix())


def sha256_log(path: Path) -> str:
    """SHA-256 of a log: of the file, or of a bag folder by :func:`sha256_tree`."""
    return sha256_tree(path) if Path(path).is_dir() else sha256_file(path)


def fsync_dir(folder: Path) -> None:
    """Make a rename or a new entry in ``folder`` durable."""
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(folder: Path) -> None:
    """fsync every file and folder under ``folder``, and ``folder`` itself."""
    for sub in sorted(folder.rglob("*"), reverse=True):  # files before their folders
        if sub.is_file():
            _fsync_file(sub)
        elif sub.is_dir():
            fsync_dir(sub)
    fsync_dir(folder)


def _tmp_name(path: Path, tag: str = "tmp") -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.{tag}")


def _install(tmp: Path, final: Path) -> None:
    """Make the finished ``tmp`` (a file or a folder) durable and rename it to ``final``;
    an older ``final`` folder is moved aside first and removed after."""
    if tmp.is_dir():
        fsync_tree(tmp)
    else:
        _fsync_file(tmp)
    old = _tmp_name(final, "old")
    if final.is_dir() and not final.is_symlink():
        remove_tree(old)
        final.rename(old)
    tmp.replace(final)
    fsync_dir(final.parent)
    remove_tree(old)


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A fresh temporary path beside ``path`` to write the new content to, a file or a
    folder; on success it replaces ``path`` (:func:`_install`), on failure it is
    removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_name(path)
    remove_tree(tmp)
    try:
        yield tmp
        _install(tmp, path)
    finally:
        remove_tree(tmp)


def write_bytes(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return path


def write_text(path: Path, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return write_bytes(path, text.encode())


def write_json(path: Path, doc: Any, sort_keys: bool = False, strict: bool = False) -> Path:
    """Write ``doc`` to ``path`` atomically in the house JSON format: 2-space indent, a
    final newline; ``strict`` refuses NaN and infinities (pass the document through
    :func:`finite` first)."""
    text = json.dumps(doc, indent=2, sort_keys=sort_keys, allow_nan=not strict, default=str)
    return write_text(path, text + "\n")


def finite(value: Any) -> Any:
    """``value`` with NaN and infinities as null, so its JSON is strict."""
    if isinstance(value, float):
        return value if value == value and abs(value) != float("inf") else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [finite(v) for v in value]
    return value


_OS_ERROR = re.compile(r"\(os error (\d+)\)")


def save_parquet(frame: pl.DataFrame, path: Path) -> Path:
    """Write a table to ``path`` (in a folder being staged); an I/O failure inside
    polars (a full disk) is raised as the :class:`OSError` it was, naming ``path``."""
    try:
        frame.write_parquet(path)
    except pl.exceptions.PolarsError as exc:
        found = _OS_ERROR.search(str(exc))
        if found is None:
            raise
        code = int(found[1])
        raise OSError(code, os.strerror(code), str(path)) from None
    return path


def write_parquet(path: Path, frame: pl.DataFrame) -> Path:
    """Write a table to ``path`` atomically."""
    with atomic_path(path) as tmp:
        save_parquet(frame, tmp)
    return path


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> Path:
    """Write named arrays as a compressed ``.npz`` (no pickles) to ``path`` atomically."""
    with atomic_path(path) as tmp, tmp.open("wb") as f:
        np.savez_compressed(f, **arrays)
    return path


def write_with(path: Path, writer: Callable[[Path], object]) -> Path:
    """Let ``writer(tmp)`` create ``path``'s new content (a library's own save; a file or
    a folder) at a fresh temporary path, then install it atomically."""
    with atomic_path(path) as tmp:
        writer(tmp)
    return path


def remove_tree(path: Path) -> None:
    """Remove a file or folder if it exists."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


@contextmanager
def staged_folder(final: Path) -> Iterator[Path]:
    """An empty staging folder whose files become the folder ``final`` at once, when the
    block ends without an error (an older ``final`` is replaced); on an error it is
    removed."""
    with atomic_path(final) as staging:
        staging.mkdir()
        yield staging
