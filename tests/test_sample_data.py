"""The bundled sample logs are what their documented commands produce: the same topics,
times and fields, the numbers equal to rounding: a numpy, scipy or LLVM release may move
the last bits of a computed number (with numpy 2.4.6 and numba 0.68.1 the cart-pole's
regenerated velocities differ from the bundled ones by up to 4e-15, the same code)."""

from __future__ import annotations

import dataclasses
import json
import re
import shlex
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from typer.testing import CliRunner

from reachaudit.cli import app

SAMPLE = Path(str(resources.files("reachaudit.data") / "sample"))


def _commands() -> dict[str, list[str]]:
    text = (SAMPLE / "README.md").read_text()
    lines = re.findall(r"^\s+reachaudit (simulate .*)$", text, flags=re.M)
    return {
        shlex.split(line)[shlex.split(line).index("--system") + 1]: shlex.split(line)
        for line in lines
    }


def _messages(path: Path) -> list[tuple[str, int, Any]]:
    with AnyReader([path]) as reader:
        return [(c.topic, t, reader.deserialize(raw, c.msgtype))
                for c, t, raw in reader.messages()]  # fmt: skip


def _same(a: Any, b: Any) -> bool:
    """Equal messages, floating-point numbers to 1e-12 (relative, or absolute near 0; NaN
    equal to NaN)."""
    if dataclasses.is_dataclass(a):
        return type(a).__name__ == type(b).__name__ and all(
            _same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
        )
    if isinstance(a, np.ndarray | float):
        a, b = np.asarray(a), np.asarray(b)
        if a.dtype.kind == "f":
            close = np.allclose(a, b, rtol=1e-12, atol=1e-12, equal_nan=True)
            return a.shape == b.shape and bool(close)
        return bool(np.array_equal(a, b))
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def _payloads_match(fresh: Path, bundled: Path) -> bool:
    a, b = _messages(fresh), _messages(bundled)
    return len(a) == len(b) and all(
        x[:2] == y[:2] and _same(x[2], y[2]) for x, y in zip(a, b, strict=True)
    )


@pytest.mark.parametrize("system", ["quadrotor", "cartpole", "quadrotor:experiment2"])
def test_sample_logs_regenerate_from_their_documented_command(tmp_path, system: str) -> None:
    args = _commands()[system]
    folder = SAMPLE / Path(args[args.index("--out") + 1]).name
    out = args.index("--out") + 1
    args[out] = str(tmp_path)
    flights = args.index("--flights") + 1
    count = int(args[flights])
    args[flights] = "1"  # the first flight alone has the same seed as in the full set
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    bundled = json.loads((folder / "truth.json").read_text())
    first = bundled["flights"][0]
    fresh = json.loads((tmp_path / "truth.json").read_text())["flights"][0]
    assert fresh["effects"] == first["effects"] and fresh["seed"] == first["seed"]
    assert _payloads_match(tmp_path / first["file"], folder / first["file"])
    assert len(bundled["flights"]) == count
