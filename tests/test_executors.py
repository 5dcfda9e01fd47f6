"""Executors (serial, local processes, Dask): same results, failures isolated, dead
workers retried, interrupted campaigns resumed without redoing finished work."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from reachaudit.cli import app
from reachaudit.core.executors import ProcessExecutor, SerialExecutor, make_executor, run_stage
from reachaudit.core.progress import Reporter
from reachaudit.pipeline.containers import LogError

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def _square_or_fail(x: int) -> int:
    if x == 3:
        raise LogError(f"item {x}", "a corrupt log")
    if x == 4:
        raise TypeError("a bug")
    return x * x


def _die_once(task: tuple[str, int]) -> int:
    """Kill this worker the first time the marker is missing (a worker lost mid-task)."""
    marker, value = task
    if not Path(marker).exists():
        Path(marker).write_text("died")
        os.kill(os.getpid(), signal.SIGKILL)
    return value


def _always_die(_: int) -> int:
    os.kill(os.getpid(), signal.SIGKILL)
    return 0


def _collect(executor, fn, items) -> dict[int, tuple[object, str | None]]:
    return {d.index: (d.value, d.error) for d in executor.map(fn, items)}


@pytest.mark.parametrize("kind", ["serial", "processes"])
def test_every_item_comes_back_and_a_failing_one_does_not_stop_the_rest(kind: str) -> None:
    executor = make_executor(kind, jobs=2)
    try:
        got = _collect(executor, _square_or_fail, range(6))
    finally:
        executor.close()
    assert {i: v for i, (v, e) in got.items() if e is None} == {0: 0, 1: 1, 2: 4, 5: 25}
    assert got[3][1] == "item 3: a corrupt log"  # bad input: the message as it is
    assert got[4][1].startswith("TypeError: a bug (test_executors.py:")  # a bug: where


class _Heard(Reporter):
    def __init__(self) -> None:
        self.events: list[tuple[str, ...]] = []

    def start(self, stage: str, total: int) -> None:
        self.events.append(("start", stage, str(total)))

    def advance(self, stage: str, item: str, ok: bool) -> None:
        self.events.append(("advance", item, str(ok)))

    def error(self, stage: str, item: str, message: str) -> None:
        self.events.append(("error", item, message))

    def finish(self, stage: str) -> None:
        self.events.append(("finish", stage))


class _Counting(SerialExecutor):
    def __init__(self) -> None:
        super().__init__()
        self.ran: list[int] = []

    def map(self, fn, items):
        items = list(items)
        self.ran.extend(items)
        return super().map(fn, items)


def test_a_stage_takes_cache_hits_itself_and_returns_every_task_in_order() -> None:
    executor, heard = _Counting(), _Heard()
    hits = {1: -1, 5: -25}
    done = run_stage(executor, _square_or_fail, list(range(6)), "learn",
                     [f"item {i}" for i in range(6)], heard, hits.get)  # fmt: skip
    assert executor.ran == [0, 2, 3, 4]  # the hits never reach a worker
    assert [d.index for d in done] == list(range(6))
    assert [d.value for d in done if d.ok] == [0, -1, 4, -25]
    assert [d.error for d in done if not d.ok] == ["item 3: a corrupt log", done[4].error]
    assert heard.events[0] == ("start", "learn", "6") and heard.events[-1] == ("finish", "learn")
    advanced = [e[1] for e in heard.events if e[0] == "advance"]
    assert sorted(advanced) == [f"item {i}" for i in range(6)]
    errors = [e[1:] for e in heard.events if e[0] == "error"]
    assert errors[0] == ("item 3", "item 3: a corrupt log") and len(errors) == 2


def test_a_worker_killed_mid_task_is_replaced_and_the_task_retried(tmp_path: Path) -> None:
    executor = ProcessExecutor(2, retries=2)
    try:
        items = [(str(tmp_path / f"m{i}"), i) for i in range(4)]
        got = _collect(executor, _die_once, items)
        assert got == {i: (i, None) for i in range(4)}
        dead = _collect(executor, _always_die, [0])
    finally:
        executor.close()
    assert dead[0][1] == "its worker died 3 times"


_SLOW_CAMPAIGN = """
import sys, os, time
from pathlib import Path
from reachaudit.core.executors import ProcessExecutor
import polars as pl

pl.DataFrame({"a": [1.0]}).sum()  # polars' threads running: a blocked wait misses Ctrl-C

def slow(marker):
    Path(marker).write_text(str(os.getpid()))
    time.sleep(300)

if __name__ == "__main__":
    executor = ProcessExecutor(2)
    try:
        for _ in executor.map(slow, sys.argv[1:]):
            pass
    except KeyboardInterrupt:
        executor.close(abandon=True)
        sys.exit(130)
"""


def test_ctrl_c_stops_running_tasks_at_once_and_leaves_no_worker(tmp_path: Path) -> None:
    script = tmp_path / "slow_campaign.py"
    script.write_text(_SLOW_CAMPAIGN)
    markers = [tmp_path / f"started{i}" for i in range(2)]
    proc = subprocess.Popen([sys.executable, str(script), *map(str, markers)])
    deadline = time.monotonic() + 60
    while not all(m.exists() and m.read_text() for m in markers):
        assert time.monotonic() < deadline and proc.poll() is None, "the tasks never started"
        time.sleep(0.1)
    workers = [int(m.read_text()) for m in markers]
    start = time.monotonic()
    proc.send_signal(signal.SIGINT)  # the tasks would run for 5 more minutes
    assert proc.wait(timeout=30) == 130
    assert time.monotonic() - start < 10
    time.sleep(0.5)
    assert not [pid for pid in workers if Path(f"/proc/{pid}").exists()]


def test_serial_is_the_fallback_for_one_job() -> None:
    assert isinstance(make_executor("processes", jobs=1), SerialExecutor)
    with pytest.raises(ValueError, match="--scheduler needs --executor dask"):
        make_executor("processes", jobs=2, scheduler="tcp://localhost:8786")


def test_dask_local_cluster_runs_and_retries_a_killed_worker(tmp_path: Path) -> None:
    pytest.importorskip("distributed")
    executor = make_executor("dask", jobs=2)
    try:
        got = _collect(executor, _square_or_fail, range(6))
        assert got[2] == (4, None) and got[3][1] == "item 3: a corrupt log"
        # two deaths at most: Dask charges a death to every task its worker held, and
        # allows 2 per task (retries)
        items = [(str(tmp_path / f"m{i}"), i) for i in range(2)]
        assert _collect(executor, _die_once, items) == {i: (i, None) for i in range(2)}
    finally:
        executor.close()


# ---- a small campaign through the CLI ---------------------------------------------------

GRID = "31,31,15"


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Four short simulated quadrotor flights with drag, which the gap diagnosis names
    (so that its safety check has work)."""
    out = tmp_path_factory.mktemp("campaign")
    res = CliRunner().invoke(app, ["simulate", "--system", "quadrotor", "--flights", "4",
                                   "--duration", "12", "--seed", "11", "--effect",
                                   "linear_drag=0.5", "--out", str(out)])  # fmt: skip
    assert res.exit_code == 0, res.output
    return sorted(out.glob("*.mcap"))


def _cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "reachaudit", *args], capture_output=True,
                          text=True, env={**os.environ, **(env or {})})  # fmt: skip


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _arrays(path: Path) -> dict[str, str]:
    """The hash of every array of an ``.npz`` but its metadata (which holds timings)."""
    with np.load(path) as data:
        return {k: hashlib.sha256(data[k].tobytes()).hexdigest() for k in data.files
                if k != "meta"}  # fmt: skip


def _executor_args(kind: str) -> list[str]:
    return ["--executor", kind] + ([] if kind == "serial" else ["--jobs", "2"])


@pytest.fixture(scope="module")
def serial_audit(campaign: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("serial")  # in this process: the serial executor's place
    args = ["audit", *map(str, campaign), "--grid", GRID, "--out", str(out),
            *_executor_args("serial"), "--no-reports"]  # fmt: skip
    done = CliRunner().invoke(app, args)
    assert done.exit_code in (0, 1), done.output
    return out


@pytest.fixture(scope="module")
def serial_gaps(campaign: list[Path], tmp_path_factory: pytest.TempPathFactory):
    """The serial gap diagnosis of the campaign with its safety check (``True``) or
    without, each run once, when first asked for."""
    outs: dict[bool, Path] = {}

    def get(safety: bool) -> Path:
        if safety not in outs:
            out = tmp_path_factory.mktemp("serial_gap")
            extra = [] if safety else ["--no-safety"]
            done = _cli("gap", *map(str, campaign), "--out", str(out), *_executor_args("serial"),
                        *extra)  # fmt: skip
            assert done.returncode in (0, 1), done.stderr
            if safety:
                doc = json.loads((out / "gap.json").read_text())
                assert "linear_drag" in doc["selected"]
                assert doc["safety"]["accel"]["kernel_volume_after"]
            outs[safety] = out
        return outs[safety]

    return get


# the audit on the process pool in the default run; its gap diagnosis with the safety
# check (two GP fits, kernels and replays on the pool, about a minute with the serial one)
# and the in-process Dask run (52 s) are opt-in (`-m slow`): the audit on Dask is checked
# by the external-scheduler test below
@pytest.mark.parametrize(
    ("kind", "gap", "safety"),
    [
        ("processes", False, False),
        pytest.param("processes", True, True, marks=pytest.mark.slow),
        pytest.param("dask", True, False, marks=pytest.mark.slow),
    ],
)
def test_campaign_gives_the_same_replay_and_gap_on_every_executor(
    kind: str,
    gap: bool,
    safety: bool,
    campaign: list[Path],
    serial_audit: Path,
    serial_gaps: Callable[[bool], Path],
    tmp_path: Path,
) -> None:
    if kind == "dask":
        pytest.importorskip("distributed")
    out = tmp_path / kind
    done = _cli("audit", *map(str, campaign), "--grid", GRID, "--out", str(out),
                *_executor_args(kind), "--no-reports")  # fmt: skip
    assert done.returncode in (0, 1), done.stderr
    assert _sha(out / "replay.json") == _sha(serial_audit / "replay.json")
    for name in ("omega_1.npz", "omega_2.npz"):  # the GPs and kernels, to the bit
        assert _arrays(out / "kernels" / name) == _arrays(serial_audit / "kernels" / name)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["executor"] == {"kind": kind, "workers": 2}
    # --no-reports: the verdicts for a CI gate, no HTML or PDF drawn
    assert (out / "summary.json").is_file() and (out / "junit.xml").is_file()
    assert not (out / "report.html").exists() and not (out / "report.pdf").exists()
    if not gap:
        return
    done = _cli("gap", *map(str, campaign), "--out", str(tmp_path / "gap"),
                *_executor_args(kind), *([] if safety else ["--no-safety"]))  # fmt: skip
    assert done.returncode in (0, 1), done.stderr  # 1: a gap no effect explains
    assert _sha(tmp_path / "gap" / "gap.json") == _sha(serial_gaps(safety) / "gap.json")


@pytest.fixture
def dask_cluster(tmp_path: Path):
    """An external Dask scheduler and two single-threaded workers, as separate processes
    (``dask scheduler``, ``dask worker``); yields the scheduler's address."""
    pytest.importorskip("distributed")
    from distributed import Client

    info = tmp_path / "scheduler.json"
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    scheduler = subprocess.Popen(
        [sys.executable, "-m", "distributed.cli.dask_scheduler", "--port", "0",
         "--no-dashboard", "--scheduler-file", str(info)], **quiet,
    )  # fmt: skip
    worker = subprocess.Popen(
        [sys.executable, "-m", "distributed.cli.dask_worker", "--scheduler-file", str(info),
         "--nworkers", "2", "--nthreads", "1", "--no-dashboard"], **quiet,
    )  # fmt: skip
    try:
        with Client(scheduler_file=str(info), timeout="60s") as client:
            client.wait_for_workers(2, timeout=60)
            address = client.scheduler.address
        yield address
    finally:
        for proc in (worker, scheduler):
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()


# a campaign (opt-in): Dask's executor is checked in the default run by the local cluster
# test above
@pytest.mark.slow
def test_campaign_on_an_external_dask_scheduler_matches_serial(
    campaign: list[Path], serial_audit: Path, dask_cluster: str, tmp_path: Path
) -> None:
    out = tmp_path / "external"
    done = _cli("audit", *map(str, campaign), "--grid", GRID, "--out", str(out),
                "--executor", "dask", "--scheduler", dask_cluster)  # fmt: skip
    assert done.returncode in (0, 1), done.stderr
    assert _sha(out / "replay.json") == _sha(serial_audit / "replay.json")
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["executor"] == {"kind": "dask", "workers": 2}


def test_an_unreachable_scheduler_or_one_without_workers_is_a_clear_error() -> None:
    pytest.importorskip("distributed")
    from distributed import LocalCluster

    from reachaudit.core.executors import DaskExecutor, ExecutorError

    with pytest.raises(ExecutorError, match=r"cannot reach the Dask scheduler at tcp://127\."):
        DaskExecutor("tcp://127.0.0.1:9", connect_s=2)
    with (
        LocalCluster(n_workers=0, processes=False, dashboard_address=None) as empty,
        pytest.raises(ExecutorError, match="has no worker after 2 s; start some with"),
    ):
        DaskExecutor(empty.scheduler_address, connect_s=2)


def _children(pid: int) -> list[int]:
    """Process ids whose parent is ``pid`` (from /proc)."""
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids


def _run_until(args: list[str], stage: str, events: int) -> tuple[subprocess.Popen[str], list]:
    """Start the CLI with JSON progress; return once ``stage`` has reported ``events``
    finished items (the process still running)."""
    command = [sys.executable, "-m", "reachaudit", *args, "--json"]
    proc = subprocess.Popen(command, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    seen = []
    assert proc.stderr is not None
    for line in proc.stderr:
        if line.startswith("{"):
            seen.append(json.loads(line))
            if sum(e["event"] == "item" and e["stage"] == stage for e in seen) >= events:
                return proc, seen
    raise AssertionError(f"the run ended before {events} {stage} item(s): {seen}")


# a campaign (opt-in): a killed worker's retry is checked in the default run above
@pytest.mark.slow
def test_killing_a_worker_mid_campaign_still_completes(
    campaign: list[Path], serial_audit: Path, tmp_path: Path
) -> None:
    out = tmp_path / "killed"
    args = ["audit", *map(str, campaign), "--grid", GRID, "--out", str(out),
            *_executor_args("processes")]  # fmt: skip
    proc, _ = _run_until(args, "ingest", 1)  # the workers are busy with the logs
    workers = [p for p in _children(proc.pid) if "spawn" in Path(f"/proc/{p}/cmdline")
               .read_text(errors="replace")]  # fmt: skip
    assert workers, "no worker process found"
    os.kill(workers[0], signal.SIGKILL)
    assert proc.wait(timeout=600) in (0, 1), proc.stderr.read() if proc.stderr else ""
    assert _sha(out / "replay.json") == _sha(serial_audit / "replay.json")


# a campaign (opt-in): Ctrl-C's stop is checked in the default run above, a rerun's reuse of
# the cache in tests/test_audit.py
@pytest.mark.slow
def test_an_interrupted_campaign_resumes_and_redoes_nothing_finished(
    campaign: list[Path], serial_audit: Path, tmp_path: Path
) -> None:
    out = tmp_path / "resumed"
    args = ["audit", *map(str, campaign), "--grid", GRID, "--out", str(out),
            *_executor_args("serial")]  # fmt: skip
    proc, seen = _run_until(args, "replay", 1)
    proc.send_signal(signal.SIGINT)  # Ctrl-C during the replays
    assert proc.wait(timeout=120) != 0
    # nothing that looks finished: no report, no replay.json; a half-built cache entry is
    # a dot-folder named by the dead run's pid (its removal can lose the race with a
    # library's writer thread under load), which the next run sweeps
    assert not (out / "replay.json").exists() and not (out / "report.html").exists()
    left = list((out / "cache").rglob(".*.tmp"))
    assert all(p.name.split(".")[-2] == str(proc.pid) for p in left), left
    done_before = sum(e["event"] == "item" and e["stage"] == "replay" for e in seen)
    time.sleep(0.1)
    again = _cli(*args)
    assert again.returncode in (0, 1), again.stderr
    cache = json.loads((out / "manifest.json").read_text())["cache"]
    # every log, batch and kernel finished before the interrupt, and at least one replay
    assert "ingest" not in cache["built"] and "learn" not in cache["built"]
    assert "kernel" not in cache["built"]
    assert cache["built"]["replay"] <= len(campaign) - done_before
    assert cache["reused"]["replay"] >= done_before
    assert _sha(out / "replay.json") == _sha(serial_audit / "replay.json")
    assert not list((out / "cache").rglob(".*.tmp"))  # swept
