"""Exit codes by kind: bad input (a malformed profile or config value, a full disk, a rate
that leaves no rows) is exit 2 with one line naming the file and the key; a bug inside a
task is exit 3 with its traceback under ``--debug``, the other tasks' results kept;
SIGTERM is an interruption (130)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from importlib import resources
from pathlib import Path

import polars as pl
import pytest
from typer.testing import CliRunner

from reachaudit.cli import app

DATA = Path(__file__).resolve().parents[1] / "data" / "sample" / "quadrotor"
LOGS = sorted(DATA.glob("*.mcap"))
BASE = (resources.files("reachaudit.data") / "profiles" / "quadrotor.toml").read_text()
runner = CliRunner()


def _said(res) -> str:
    return " ".join(res.output.split())


def _ingest(tmp_path: Path, *extra: str, logs: list[Path] = LOGS[:1]) -> object:
    return runner.invoke(app, ["ingest", *map(str, logs), "--system", "quadrotor",
                               "--out", str(tmp_path / "out"), "--executor", "serial",
                               *extra])  # fmt: skip


def _variable(text: str, name: str, line: str) -> str:
    """The base profile with ``line`` added to variable ``name``'s table."""
    head = f"[variables.{name}]\n"
    assert head in text
    return text.replace(head, head + line + "\n", 1)


@pytest.mark.parametrize(
    "edit, said",
    [
        (lambda t: _variable(t, "z", 'scale = "abc"'), "variables.z.scale = 'abc': must be"),
        (lambda t: _variable(t, "z", 'hold = "false"'), "hold = 'false': must be true or false"),
        (lambda t: _variable(t, "z", 'optional = "no"'), "optional = 'no': must be true or"),
        (lambda t: _variable(t, "z", "offset = inf"), "offset = inf: must be finite"),
        (lambda t: t + "\n[limits]\nlog_mib = inf\n", "limits.log_mib = inf: must be"),
        (lambda t: t + "\n[limits]\nschema_depth = 2.5\n", "must be a positive whole number"),
        (lambda t: _variable(t, "z", 'derivative_of = "z"'), "(z -> z)"),
        (
            lambda t: (
                t + '\n[variables.a]\nderivative_of = "b"\n[variables.b]\nderivative_of = "a"\n'
            ),
            "(a -> b -> a)",
        ),
        (lambda t: "a = " + "[" * 5000 + "]" * 5000 + "\n" + t, "nested too deeply"),
    ],
)
def test_a_malformed_profile_value_is_exit_2_naming_the_file_and_key(tmp_path, edit, said):
    profile = tmp_path / "p.toml"
    profile.write_text(edit(BASE))
    res = _ingest(tmp_path, "--profile", str(profile))
    assert res.exit_code == 2 and said in _said(res) and str(profile) in _said(res), res.output
    assert "internal error" not in res.output


def test_a_profile_that_is_not_utf8_is_exit_2(tmp_path: Path) -> None:
    profile = tmp_path / "p.toml"
    profile.write_bytes(b"\xff\xfe" + BASE.encode("utf-16-le"))
    res = _ingest(tmp_path, "--profile", str(profile))
    assert res.exit_code == 2 and "not UTF-8" in _said(res), res.output


@pytest.mark.parametrize(
    "config, said",
    [
        ("kernel = 5\n", "each command's options go in a table"),
        ('[kernel]\nkeep_unusable = "no"\n', "keep_unusable = 'no': must be true or false"),
        ("[kernel]\ntol = true\n", "tol = True: must be a value for --tol"),
        ("[kernel]\ntolerance = 1e-3\n", "no such option of kernel"),
        ("[kernal]\ntol = 1e-3\n", "[kernal] is not a command"),
        ("[kernel]\ntol = nan\n", "must be finite"),
    ],
)
def test_a_malformed_config_value_is_exit_2(tmp_path: Path, config: str, said: str) -> None:
    path = tmp_path / "run.toml"
    path.write_text(config)
    res = runner.invoke(app, ["--config", str(path), "kernel", "--out", str(tmp_path / "k.npz")])
    assert res.exit_code == 2 and said in _said(res), res.output


def test_a_rate_that_leaves_a_handful_of_rows_is_an_error(tmp_path: Path) -> None:
    profile = tmp_path / "p.toml"
    profile.write_text(BASE.replace("rate = 100.0 ", "rate = 0.001 "))
    assert "rate = 0.001" in profile.read_text()
    res = _ingest(tmp_path, "--profile", str(profile))
    assert res.exit_code == 2 and "fewer than the 20 an analysis needs" in _said(res), res.output


def test_a_full_disk_while_polars_writes_is_exit_2(tmp_path: Path, monkeypatch) -> None:
    """polars reports ENOSPC as a ComputeError ("(os error 28)"): told as the OS error."""

    def full(self, path, *args, **kwargs):
        raise pl.exceptions.ComputeError(
            "parquet: File out of specification: underlying IO error: No space left on "
            "device (os error 28)"
        )

    monkeypatch.setattr(pl.DataFrame, "write_parquet", full)
    res = _ingest(tmp_path)
    assert res.exit_code == 2 and "No space left on device" in _said(res), res.output
    assert "internal error" not in res.output


def test_a_bug_inside_a_task_is_exit_3_the_other_logs_kept(tmp_path: Path, monkeypatch) -> None:
    import reachaudit.pipeline.ingest as ingest

    real = ingest.ingest_one

    def buggy(system, profile, path):
        if path == LOGS[1]:
            return {}["timestamp"]  # a reader's KeyError: a bug, not the log's fault
        return real(system, profile, path)

    monkeypatch.setattr(ingest, "ingest_one", buggy)
    res = _ingest(tmp_path, logs=LOGS[:2])
    said = _said(res)
    assert res.exit_code == 3 and "internal error in ingest of" in said, res.output
    assert "--debug" in said and "Traceback" not in res.output
    doc = json.loads((tmp_path / "out" / "ingest.json").read_text())
    assert len(doc["flights"]) == 1 and "KeyError" in doc["failures"][0]["error"]
    res = runner.invoke(app, ["--debug", "ingest", *map(str, LOGS[:2]), "--system",
                              "quadrotor", "--out", str(tmp_path / "out"), "--executor",
                              "serial"])  # fmt: skip
    assert res.exit_code == 3 and "Traceback" in res.output and "buggy" in res.output


def test_sigterm_is_an_interruption(tmp_path: Path) -> None:
    """A kernel long enough to be stopped: SIGTERM during the solve (once its first
    ``progress`` line says the iteration began) ends it with 130, as Ctrl-C does. A
    small kernel first compiles what the large one runs: on a machine with nothing
    compiled yet, a SIGTERM during Numba's first compilation was not acted on (a known
    gap, in the issue's note)."""
    # in this process: Numba's disk cache is what the stopped one shares
    small = ["kernel", "--grid", "11,11,11", "--out", str(tmp_path / "warm.npz"), "--keep-unusable"]
    warm = runner.invoke(app, small)
    assert warm.exit_code == 0, warm.output
    proc = subprocess.Popen(
        [sys.executable, "-m", "reachaudit", "kernel", "--grid", "101,101,81", "--out",
         str(tmp_path / "k.npz"), "--json"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    assert proc.stderr is not None
    seen = []
    for line in proc.stderr:
        seen.append(line)
        if line.startswith("{") and json.loads(line)["event"] == "progress":
            break
    assert proc.poll() is None, "the kernel finished before it could be stopped: " + "".join(seen)
    proc.send_signal(signal.SIGTERM)
    _, rest = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "interrupted" in rest, "".join(seen) + rest
    assert not (tmp_path / "k.npz").exists()


@pytest.mark.parametrize("damage", ["deep", "utf16"])
def test_a_malformed_system_file_is_exit_2(tmp_path: Path, damage: str) -> None:
    text = (resources.files("reachaudit.data") / "systems" / "quadrotor.toml").read_text()
    path = tmp_path / "sys.toml"
    if damage == "deep":
        path.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n" + text)
    else:
        path.write_bytes(b"\xff\xfe" + text.encode("utf-16-le"))
    res = runner.invoke(app, ["kernel", "--system", str(path), "--out", str(tmp_path / "k.npz")])
    said = _said(res)
    assert res.exit_code == 2 and str(path) in said and "internal error" not in said, said
