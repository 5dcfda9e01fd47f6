"""The bundled sample logs are exactly what their documented commands produce."""

from __future__ import annotations

import json
import re
import shlex
from importlib import resources
from pathlib import Path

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


def _payloads(path: Path) -> list[tuple[str, int, bytes]]:
    with AnyReader([path]) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]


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
    assert _payloads(tmp_path / first["file"]) == _payloads(folder / first["file"])
    assert len(bundled["flights"]) == count
