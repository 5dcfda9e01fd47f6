"""compile_once: two processes that first call a kernel at the same moment compile it once."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

KERNEL = """
import numpy as np
from numba import njit

from reachaudit.core.compiling import compile_once


def _sum(x):
    total = 0.0
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            total += np.sin(x[i, j]) * np.cos(x[i, j])
    return total


locked = compile_once(njit(cache=True)(_sum))
"""

CALLER = """
import json, sys, time
from pathlib import Path
sys.path.insert(0, sys.argv[1])
import numpy as np
import kernel
f = getattr(kernel, sys.argv[2])
print("ready", flush=True)
go = Path(sys.argv[1]) / "go"
while not go.exists():
    time.sleep(0.01)
f(np.ones((3, 3)))
print(json.dumps({"misses": sum(f.stats.cache_misses.values()),
                  "hits": sum(f.stats.cache_hits.values())}), flush=True)
"""


def _race(folder: Path, name: str) -> list[dict[str, int]]:
    """Two processes that call ``kernel.<name>`` for the first time at the same moment:
    their cache misses (compilations) and hits."""
    (folder / "kernel.py").write_text(textwrap.dedent(KERNEL))
    (folder / "caller.py").write_text(textwrap.dedent(CALLER))
    env_cache = {"NUMBA_CACHE_DIR": str(folder / "cache")}
    procs = [
        subprocess.Popen([sys.executable, str(folder / "caller.py"), str(folder), name],
                         stdout=subprocess.PIPE, text=True, env=os.environ | env_cache)
        for _ in range(2)
    ]  # fmt: skip
    for p in procs:
        assert p.stdout is not None and p.stdout.readline().strip() == "ready"
    (folder / "go").touch()
    out = []
    for p in procs:
        stdout, _ = p.communicate(timeout=300)
        assert p.returncode == 0
        out.append(json.loads(stdout.strip().splitlines()[-1]))
    return out


def test_two_processes_compile_a_kernel_once(tmp_path: Path) -> None:
    """Both start together: one compiles, the other waits and loads its cache (with
    Numba's cache alone, and without the decorator, both compile: 2 misses)."""
    runs = _race(tmp_path, "locked")
    assert sorted(r["misses"] for r in runs) == [0, 1], runs
    assert sorted(r["hits"] for r in runs) == [0, 1], runs
