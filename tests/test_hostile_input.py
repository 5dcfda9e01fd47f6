"""Hostile and damaged input, and outputs that can be trusted (issue 17).

Every case gives a clear exit 2 (or succeeds correctly): no traceback, no code run from
data, no file outside --out, no data lost, memory bounded; exit 1 only for a safety
finding, 3 for a bug. Each test is written so that it fails with its guard removed.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import subprocess
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
from hostile import bag1_bomb, mcap_bomb, ulog_broken_definitions, ulog_cyclic, ulog_nested
from typer.testing import CliRunner

from reachaudit.cli import app
from reachaudit.core.cache import INDEX, Cache
from reachaudit.core.errors import LimitError, OutputError
from reachaudit.pipeline.containers import LogError, read_log
from reachaudit.pipeline.limits import MiB, ReadLimits
from reachaudit.pipeline.profiles import ProfileError, load_profile
from reachaudit.systems import SystemFileError, load_system
from reachaudit.systems.codegen import cache_dir

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"
BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
GOOD = SAMPLE / "quadrotor" / "quadrotor_s7_f001.mcap"
BAG = SAMPLE / "cartpole" / "cartpole_s7_f001.bag"
QUAD_TEXT = (resources.files("reachaudit.data") / "systems" / "quadrotor.toml").read_text()
runner = CliRunner()


def _said(res) -> str:
    """What a command printed, with rich's line wrapping undone."""
    return " ".join(res.output.split())


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "reachaudit", *args], capture_output=True,
                          text=True, timeout=300, env=os.environ | {"COLUMNS": "200"})  # fmt: skip


# --- a system file is data -------------------------------------------------------------


def test_a_system_name_with_quotes_runs_no_code(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    name = f'x"""\nimport pathlib; pathlib.Path({str(marker)!r}).touch()\n"""'
    text = QUAD_TEXT.replace('name = "quadrotor"', f"name = {json.dumps(name)}", 1)
    (tmp_path / "evil.toml").write_text(text)
    system = load_system(str(tmp_path / "evil.toml"))
    assert system.name == name and not marker.exists()
    source = Path(system.module.__file__).read_text()
    assert "pathlib" not in source and name not in source


@pytest.mark.parametrize(
    ("old", "new", "what"),
    [
        ("definitions = { T = ", 'definitions = { "T\\nimport os" = "1.0", T = ', "name"),
        ('name = "vz"', 'name = "v z"', "name"),
        ("[constants]", '[constants]\nhuge = "1e999"', "finite"),
        ('definitions = { T = "kT*w**2" }', 'definitions = { T = "kT*w**2 + 1e999" }', "finite"),
        ('name = "vz"', 'name = "lambda"', "keyword"),
        ('name = "vz"', 'name = "vż"', "name"),
    ],
)
def test_names_and_numbers_that_could_reach_the_source_are_refused(
    tmp_path: Path, old: str, new: str, what: str
) -> None:
    assert old in QUAD_TEXT
    (tmp_path / "bad.toml").write_text(QUAD_TEXT.replace(old, new, 1))
    with pytest.raises(SystemFileError, match=what):
        load_system(str(tmp_path / "bad.toml"))


def test_a_value_of_the_wrong_type_is_a_system_file_error(tmp_path: Path) -> None:
    text = QUAD_TEXT.replace("lambda_L = ", 'lambda_L = "high" # ', 1)
    assert text != QUAD_TEXT
    (tmp_path / "bad.toml").write_text(text)
    res = runner.invoke(app, ["kernel", "--system", str(tmp_path / "bad.toml"),
                              "--out", str(tmp_path / "k.npz")])  # fmt: skip
    assert res.exit_code == 2 and "bad.toml" in _said(res) and "Traceback" not in _said(res)


def test_the_module_cache_is_private_to_the_user(monkeypatch, tmp_path: Path) -> None:
    monkeypatch.delenv("REACHAUDIT_CACHE", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    path = cache_dir()
    assert path == tmp_path / ".cache" / "reachaudit" / "systems"
    assert path.stat().st_mode & 0o077 == 0
    path.chmod(0o777)  # someone else could plant a module there: not used
    other = cache_dir()
    assert other != path and other.stat().st_mode & 0o077 == 0


def test_a_system_name_cannot_walk_out_of_out(tmp_path: Path) -> None:
    text = QUAD_TEXT.replace('name = "quadrotor"', 'name = "../../escaped"', 1)
    (tmp_path / "walk.toml").write_text(text)
    out = tmp_path / "a" / "b" / "logs"
    res = runner.invoke(app, ["simulate", "--system", str(tmp_path / "walk.toml"),
                              "--duration", "2", "--out", str(out)])  # fmt: skip
    assert res.exit_code == 0, res.output
    logs = sorted(p for p in tmp_path.rglob("*.mcap"))
    assert len(logs) == 1 and logs[0].parent == out and "/" not in logs[0].name


# --- bounded memory ---------------------------------------------------------------------


def _peak_rss_mib_of(code: str) -> tuple[float, str]:
    """Run ``code`` in a fresh interpreter after the reader's imports: its peak RSS [MiB]
    less that of the imports alone, and what it printed."""

    def peak(body: str) -> tuple[float, str]:
        script = (
            "import numpy as np\nfrom reachaudit.pipeline.containers import read_log\n"
            f"{body}\n"
            "from fuzz_readers import peak_rss_mib\nprint('peak', peak_rss_mib())\n"
        )
        done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                              timeout=300, env=os.environ | {"PYTHONPATH": str(BENCH)})  # fmt: skip
        line = [x for x in done.stdout.splitlines() if x.startswith("peak")][-1]
        return float(line.split()[1]), done.stdout + done.stderr

    base, _ = peak("pass")
    used, said = peak(code)
    return used - base, said


@pytest.mark.parametrize("lie", [False, True])
def test_an_mcap_bomb_is_refused_within_bounded_memory(tmp_path: Path, lie: bool) -> None:
    """A 1 GiB message in a small file: refused by its claimed size or, when the chunk
    lies about it, while decompressing; memory stays far below the message."""
    bomb = mcap_bomb(tmp_path / "bomb.mcap", 1024 * MiB, lie=lie)
    assert bomb.stat().st_size < 2 * MiB
    code = (
        f"try:\n    read_log({str(bomb)!r}, {{'/quad/pose': ['pose.position.z']}})\n"
        "except Exception as exc:\n    print(type(exc).__name__, exc)\n"
    )
    peak, out = _peak_rss_mib_of(code)
    assert "LimitError" in out and str(bomb) in out, out
    assert peak < 4 * 256 + 64, out  # 4x the largest chunk the limits allow


def test_a_bomb_after_the_summary_is_cut_is_refused_too(tmp_path: Path) -> None:
    bomb = mcap_bomb(tmp_path / "bomb.mcap", 64 * MiB, lie=True, cut=True)
    with pytest.raises(LimitError, match="decompresses to more than"):
        read_log(bomb, {"/quad/pose": ["pose.position.z"]}, ReadLimits(chunk_bytes=8 * MiB))


@pytest.mark.parametrize("outer, inner", [(65535, 65535), (1000, 1000), (50, 1001)])
def test_a_ulog_format_bomb_is_refused_before_pyulog_flattens_it(
    tmp_path: Path, outer: int, inner: int
) -> None:
    """Formats of ``outer`` structs of ``inner`` floats in about 170 bytes: pyulog would
    build one Python object per scalar (1 GB in 120 s at 65535^2, 740 MiB in 41 s at
    1000^2); counted from the definitions first and refused in bounded memory and time."""
    bomb = ulog_nested(tmp_path / "bomb.ulg", outer, inner)
    assert bomb.stat().st_size < 200
    code = (
        f"try:\n    read_log({str(bomb)!r}, {{'outer': ['timestamp']}})\n"
        "except Exception as exc:\n    print(type(exc).__name__, exc)\n"
    )
    peak, out = _peak_rss_mib_of(code)
    assert "LimitError" in out and "flatten to more than" in out and str(bomb) in out, out
    assert peak < 64, out


def test_a_self_nesting_ulog_format_is_bad_input_not_a_recursion(tmp_path: Path) -> None:
    bomb = ulog_cyclic(tmp_path / "cycle.ulg")
    res = runner.invoke(app, ["ingest", str(bomb), "--system", "quadrotor", "--profile",
                              "px4-quadrotor", "--out", str(tmp_path / "o")])  # fmt: skip
    assert res.exit_code == 2 and "nests itself (a -> b -> a)" in _said(res), res.output


def test_a_ulog_whose_definitions_break_is_refused_not_looped_over(tmp_path: Path) -> None:
    """pyulog, given this file, seeks back and forth over the broken message for ever
    (found by the fuzz campaign: 13 of 10,000 inputs); refused here from the header walk."""
    import time

    bad = ulog_broken_definitions(tmp_path / "broken.ulg")
    start = time.perf_counter()
    with pytest.raises(LogError, match="definitions section breaks at byte"):
        read_log(bad, {"pad0": ["timestamp"]})
    assert time.perf_counter() - start < 5


def test_a_real_ulog_is_far_below_the_format_limits() -> None:
    """The bundled PX4 hop: every subscription flattened, against the limit."""
    from reachaudit.pipeline.ulog import check_layout, walk

    log = Path(__file__).parent / "fuzz_corpus" / "px4_hop.ulg"
    layout = walk(log.read_bytes())
    check_layout(log, layout, ReadLimits())
    with pytest.raises(LimitError, match="flatten"):
        check_layout(log, layout, ReadLimits(schema_fields=100))


@pytest.mark.parametrize("lie", [False, True])
def test_a_ros1_bag_bomb_is_refused(tmp_path: Path, lie: bool) -> None:
    bomb = bag1_bomb(tmp_path / "bomb.bag", 64 * MiB, lie=lie)
    assert bomb.stat().st_size < MiB
    with pytest.raises(LimitError):
        read_log(bomb, {"/bomb": ["data"]}, ReadLimits(chunk_bytes=8 * MiB))


def test_a_profile_sets_the_limits(tmp_path: Path) -> None:
    base = (resources.files("reachaudit.data") / "profiles" / "quadrotor.toml").read_text()
    (tmp_path / "p.toml").write_text(base + "\n[limits]\nlog_mib = 0.05\n")
    res = runner.invoke(app, ["ingest", str(GOOD), "--profile", str(tmp_path / "p.toml"),
                              "--out", str(tmp_path / "o")])  # fmt: skip
    assert res.exit_code == 2 and "log_mib" in _said(res)
    (tmp_path / "q.toml").write_text(base + "\n[limits]\nchunk_mb = 1\n")
    with pytest.raises(ProfileError, match="chunk_mib"):
        load_profile(str(tmp_path / "q.toml"))


def test_the_total_per_log_is_bounded(tmp_path: Path) -> None:
    with pytest.raises(LimitError, match="per log"):
        read_log(GOOD, {"/quad/pose": ["pose.position.z"]}, ReadLimits(log_bytes=100_000))
    assert read_log(GOOD, {"/quad/pose": ["pose.position.z"]}).topics["/quad/pose"]


def test_a_grid_beyond_the_machines_memory_is_refused(tmp_path: Path) -> None:
    res = runner.invoke(app, ["kernel", "--grid", "2001,2001,2001",
                              "--out", str(tmp_path / "k.npz")])  # fmt: skip
    assert res.exit_code == 2 and "choose a coarser --grid" in _said(res)
    res = runner.invoke(app, ["audit", str(GOOD), "--grid", "2001,2001,2001",
                              "--out", str(tmp_path / "a")])  # fmt: skip
    assert res.exit_code == 2 and "GiB" in _said(res)


# --- crashes that were ----------------------------------------------------------------


@pytest.mark.parametrize("rate", ["1e7", "0", "-5", '"fast"'])
def test_profile_rates_outside_0_10khz_are_refused(tmp_path: Path, rate: str) -> None:
    base = (resources.files("reachaudit.data") / "profiles" / "quadrotor.toml").read_text()
    text = "\n".join(x for x in base.splitlines() if not x.startswith("rate"))
    (tmp_path / "p.toml").write_text(f"rate = {rate}\n{text}")
    with pytest.raises(ProfileError, match="rate"):
        load_profile(str(tmp_path / "p.toml"))
    res = runner.invoke(app, ["ingest", str(GOOD), "--profile", str(tmp_path / "p.toml"),
                              "--out", str(tmp_path / "o")])  # fmt: skip
    assert res.exit_code == 2 and "rate" in _said(res) and "Traceback" not in _said(res)


def test_a_fifo_and_dev_zero_are_refused_without_hanging(tmp_path: Path) -> None:
    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    done = _cli("ingest", str(fifo), "/dev/zero", str(GOOD), "--out", str(tmp_path / "o"))
    assert done.returncode == 2, done.stderr
    doc = json.loads((tmp_path / "o" / "ingest.json").read_text())
    assert {f["log"] for f in doc["failures"]} == {str(fifo), "/dev/zero"}
    assert all("regular file" in f["error"] for f in doc["failures"])
    assert len(doc["flights"]) == 1


def test_a_non_utf8_file_name_is_read(tmp_path: Path) -> None:
    odd = Path(os.fsdecode(bytes(tmp_path) + b"/vol\xe9.mcap"))
    odd.write_bytes(GOOD.read_bytes())
    done = _cli("ingest", os.fsdecode(os.fsencode(odd)), "--out", str(tmp_path / "o"))
    assert done.returncode == 0, done.stderr
    doc = json.loads((tmp_path / "o" / "ingest.json").read_text())
    assert len(doc["flights"]) == 1 and not doc["failures"]


def test_out_naming_a_file_is_a_usage_error(tmp_path: Path) -> None:
    (tmp_path / "taken").write_text("x")
    res = runner.invoke(app, ["ingest", str(GOOD), "--out", str(tmp_path / "taken")])
    assert res.exit_code == 2 and "is a file" in _said(res)
    res = runner.invoke(app, ["kernel", "--grid", "21,21,21", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "is a folder" in _said(res)


def _renamed(tmp_path: Path, flight_id: str) -> Path:
    from reachaudit.pipeline.logwriters import write_log
    from reachaudit.replay.campaign import EPOCH_NS
    from reachaudit.replay.sensors import quadrotor_default
    from reachaudit.replay.simulator import simulate_flight

    system = load_system("quadrotor")
    truth = simulate_flight(system, {}, duration=6.0, seed=3)
    messages = quadrotor_default(system, truth, np.random.default_rng(3), EPOCH_NS)
    return write_log(messages, tmp_path / "f.mcap", "mcap",
                     {"flight_id": flight_id, "system": "quadrotor"})  # fmt: skip


@pytest.mark.parametrize("flight_id", ["batches", "ingest.json", "x" * 5000, "../../up"])
def test_a_flight_named_like_an_output_loses_nothing(tmp_path: Path, flight_id: str) -> None:
    log = _renamed(tmp_path, flight_id)
    out = tmp_path / "o"
    res = runner.invoke(app, ["ingest", str(log), "--out", str(out)])
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "ingest.json").read_text())
    (flight,) = doc["flights"]
    folder = out / flight["flight_id"]
    assert folder.parent == out and len(flight["flight_id"]) <= 96
    assert (folder / "signals.parquet").is_file() and (folder / "residuals.parquet").is_file()
    assert (out / "batches" / "batch_1.parquet").is_file()
    assert flight["flight_name"] == flight_id


# --- honest exit codes ----------------------------------------------------------------


def test_a_bug_exits_3_with_one_line_and_debug_shows_the_traceback(monkeypatch) -> None:
    import reachaudit.pipeline.ingest as ingest

    def broken(*args, **kwargs):
        raise KeyError("decay")

    monkeypatch.setattr(ingest, "ingest_logs", broken)
    res = runner.invoke(app, ["ingest", str(GOOD), "--out", "/tmp/unused-out"])
    assert res.exit_code == 3, res.output
    assert "internal error" in _said(res) and "--debug" in _said(res)
    assert "Traceback" not in _said(res)
    res = runner.invoke(app, ["ingest", str(GOOD), "--out", "/tmp/unused-out", "--debug"])
    assert res.exit_code == 3 and "Traceback" in _said(res)


def test_an_output_that_cannot_be_written_exits_2() -> None:
    res = runner.invoke(app, ["kernel", "--grid", "21,21,21", "--out", "/dev/null/k.npz"])
    assert res.exit_code == 2 and "/dev/null" in _said(res) and "Traceback" not in res.output


def test_bad_input_exits_2_and_never_1() -> None:
    res = runner.invoke(app, ["kernel", "--system", "nosuch", "--out", "/tmp/x.npz"])
    assert res.exit_code == 2 and "nosuch" in _said(res)
    res = runner.invoke(app, ["audit", "/nonexistent.mcap", "--out", "/tmp/unused-audit"])
    assert res.exit_code == 2 and "no such file" in _said(res)


# --- output folders ---------------------------------------------------------------------


def test_a_second_run_on_a_locked_out_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "o"
    out.mkdir()
    fd = os.open(out / ".lock", os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    os.write(fd, b"pid 1 on elsewhere, `audit`")
    try:
        res = runner.invoke(app, ["ingest", str(GOOD), "--out", str(out)])
    finally:
        os.close(fd)
    assert res.exit_code == 2 and "in use by another reachaudit run" in _said(res)
    assert "pid 1 on elsewhere" in _said(res) and not (out / "ingest.json").exists()


def test_a_failed_run_leaves_nothing_that_looks_current(tmp_path: Path) -> None:
    out = tmp_path / "o"
    assert runner.invoke(app, ["ingest", str(GOOD), "--out", str(out)]).exit_code == 0
    assert json.loads((out / "complete.json").read_text())["exit_code"] == 0
    res = runner.invoke(app, ["ingest", str(GOOD), "--profile", "/nonexistent.toml",
                              "--out", str(out)])  # fmt: skip
    assert res.exit_code == 2
    assert not (out / "complete.json").exists() and not (out / "ingest.json").exists()
    assert (out / ".previous" / "ingest.json").exists()  # the last run's, set aside
    assert runner.invoke(app, ["ingest", str(GOOD), "--out", str(out)]).exit_code == 0
    assert (out / "complete.json").exists() and not (out / ".previous").exists()


# --- provenance and the cache -----------------------------------------------------------


def test_sha256_is_the_files_sha256(tmp_path: Path) -> None:
    from reachaudit.pipeline.logwriters import write_log
    from reachaudit.pipeline.messages import Message

    bag = tmp_path / "bag2"
    msgs = [Message("/x", "std_msgs/msg/Float64", 10**18 + i, None, {"data": float(i)})
            for i in range(3)]  # fmt: skip
    write_log(msgs, bag, "ros2-db3")
    out = tmp_path / "o"
    runner.invoke(app, ["ingest", str(GOOD), str(bag), "--out", str(out)])
    doc = json.loads((out / "ingest.json").read_text())
    assert doc["flights"][0]["sha256"] == hashlib.sha256(GOOD.read_bytes()).hexdigest()
    shell = ("find . -type f -printf '%P\\n' | LC_ALL=C sort | xargs -d '\\n' sha256sum "
             "| sha256sum")  # fmt: skip
    expected = subprocess.run(shell, shell=True, cwd=bag, capture_output=True, text=True)
    from reachaudit.core.outputs import sha256_log

    assert sha256_log(bag) == expected.stdout.split()[0]


def _build(folder: Path) -> None:
    (folder / "a.json").write_text('{"verdict": "FAIL"}')
    np.savez(folder / "v.npz", V=np.arange(10.0))


@pytest.mark.parametrize("damage", ["edit", "truncate", "delete", "index"])
def test_a_damaged_cache_entry_is_reported_and_rebuilt(tmp_path: Path, damage: str, caplog):
    cache = Cache(tmp_path)
    first = cache.get_or_build("s", "k", _build)
    clean = {p.name: p.read_bytes() for p in first.iterdir() if p.name != INDEX}
    if damage == "edit":
        (first / "a.json").write_text('{"verdict": "PASS"}')
    elif damage == "truncate":
        data = (first / "v.npz").read_bytes()
        (first / "v.npz").write_bytes(data[: len(data) // 2])
    elif damage == "delete":
        (first / "v.npz").unlink()
    else:
        (first / INDEX).write_text("{")
    again = Cache(tmp_path)
    folder = again.get_or_build("s", "k", _build)
    assert again.built == {"s": 1} and len(again.rejected) == 1
    assert "damaged" in caplog.text
    assert json.loads((folder / "a.json").read_text()) == {"verdict": "FAIL"}
    with np.load(folder / "v.npz") as f, np.load(io_bytes(clean["v.npz"])) as g:
        assert np.array_equal(f["V"], g["V"])
    assert Cache(tmp_path).find("s", "k") == folder  # whole again


def test_a_damaged_entry_in_a_read_only_cache_is_never_a_result(tmp_path: Path, monkeypatch):
    """The cache cannot move the damaged entry aside nor build a new one (read-only; the
    tests run as root, where chmod stops nothing, so the file system's refusals are
    stood in for): an error naming the entry, never its content."""
    first = Cache(tmp_path).get_or_build("s", "k", _build)
    (first / "a.json").write_text('{"verdict": "PASS", "violations": 987654}')

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Read-only file system")

    monkeypatch.setattr(Path, "rename", refuse)
    monkeypatch.setattr(Path, "mkdir", refuse)
    with pytest.raises(OutputError, match=r"damaged .* no result is taken from it"):
        Cache(tmp_path).get_or_build("s", "k", _build)


def io_bytes(data: bytes):
    import io

    return io.BytesIO(data)


def test_stale_build_folders_of_dead_runs_are_swept(tmp_path: Path) -> None:
    cache = Cache(tmp_path)
    cache.get_or_build("s", "k1", _build)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / "s" / f".k2.{cache._host}.{dead.pid}.tmp"
    stale.mkdir()
    alive = tmp_path / "s" / f".k3.{cache._host}.{os.getppid()}.tmp"
    alive.mkdir()
    Cache(tmp_path).get_or_build("s", "k4", _build)
    assert not stale.exists() and alive.exists()


def test_peak_rss_helper_measures(tmp_path: Path) -> None:
    """The memory assertions above can fail: a 300 MiB allocation is seen."""
    peak, out = _peak_rss_mib_of("x = np.ones(300 << 20, np.uint8)")
    assert peak > 250, out


def test_a_run_that_fails_at_once_leaves_no_new_folder(tmp_path: Path) -> None:
    out = tmp_path / "new"
    res = runner.invoke(app, ["paper", "fig2", "--out", str(out)])
    assert res.exit_code == 2 and not out.exists()


def test_a_cache_key_follows_the_source_code(tmp_path: Path, monkeypatch) -> None:
    """Results are keyed by a digest of the package's source, not only by its version
    string (which has not changed since the first commit): editing one source file gives
    every result a new key, restoring it the old one."""
    import sys

    from reachaudit.core import cache

    pkg = tmp_path / "fakepkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "page.html.j2").write_text("<p>{{ x }}</p>")
    (pkg / "sub" / "mod.py").write_text("A = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(cache, "PACKAGES", ("fakepkg",))
    keys = []
    for text in ("A = 1\n", "A = 2\n", "A = 1\n"):
        (pkg / "sub" / "mod.py").write_text(text)
        cache.code_digest.cache_clear()
        keys.append((cache.code_digest(), cache.digest("ingest", "abc")))
    cache.code_digest.cache_clear()
    sys.modules.pop("fakepkg", None)
    assert keys[0] == keys[2] and keys[0][0] != keys[1][0] and keys[0][1] != keys[1][1]
