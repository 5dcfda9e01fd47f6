"""One Numba compilation per machine, not one per process that starts at the same time.

Numba's ``cache=True`` reuses a compiled function from disk, but two processes that call
it for the first time at once (the demo's cases side by side, a batch's workers, the test
processes) each compile it: the large kernels take 4 to 11 s each. :func:`compile_once`
(a decorator over ``@njit``) makes each compilation of a function hold a lock file beside
Numba's cache index, so that a second process waits and then loads what the first one
saved. It goes on the kernels that several processes need at once.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from collections.abc import Iterator
from typing import Any, TypeVar

D = TypeVar("D")

#: The longest wait for another process's compilation [s]; after it, compile here.
WAIT = 300.0


@contextlib.contextmanager
def _locked(path: str) -> Iterator[None]:
    """Hold an exclusive lock on ``path`` (created if needed, never through a link) for
    the block, or go on without it where it cannot be opened or after :data:`WAIT`
    seconds."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o600)
    except OSError:
        yield
        return
    try:
        deadline = time.monotonic() + WAIT
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    break
                time.sleep(0.05)
        yield
    finally:
        os.close(fd)  # closing releases the lock


def compile_once(dispatcher: D) -> D:
    """Decorator over ``@njit(cache=True)``: the dispatcher's compilations hold a lock file
    beside its cache index (one without a disk cache is returned as it is).

    Numba compiles only on a call with new argument types, so the lock costs nothing
    after the first call."""
    cache = getattr(dispatcher, "_cache", None)
    folder = getattr(cache, "_cache_path", None)
    index = getattr(getattr(cache, "_cache_file", None), "_index_name", None)
    if folder is None or index is None:
        return dispatcher
    lock = os.path.join(folder, f"{index}.lock")
    compile_here = dispatcher.compile  # type: ignore[attr-defined]

    def compile_locked(sig: Any) -> Any:
        with contextlib.suppress(OSError):
            os.makedirs(folder, exist_ok=True)
        with _locked(lock):
            return compile_here(sig)

    dispatcher.compile = compile_locked  # type: ignore[attr-defined]
    return dispatcher
