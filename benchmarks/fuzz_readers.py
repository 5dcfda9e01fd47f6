"""Mutation fuzzing of the log readers: MCAP, ROS 1 bags, ROS 2 bag folders, PX4 ULog.

Each input is a seed log of ``tests/fuzz_corpus/`` changed by a few seeded mutations.
Half the inputs of a seed get byte mutations (bit flips, bytes set to boundary values,
32- and 64-bit fields overwritten with huge sizes, cuts, duplicated or deleted spans);
the other half, for every seed that carries schemas, a *structural* one: the log is
rewritten with one schema changed as a hostile file would change it (:data:`SCHEMA_KINDS`:
a fixed array of a huge declared size, a type that holds itself or holds a type that holds
it, a chain of nested types 20-60 deep, arrays of arrays of 65535, a subscription to a
format nobody defined, garbage in the definition), in the ULog's format definitions, in
the MCAP schema records (ROS 1 and ROS 2 message definitions) and in the ROS 1 bag's
connection headers. The ROS 2 ``.db3`` seed takes its types from the typestore and gets
byte mutations only. It is ingested as a
user's log would be (:func:`reachaudit.pipeline.ingest.ingest_one`: read, profile,
alignment, residuals) in a worker process that the harness kills after ``--timeout``
seconds. An input is fine if it is read or refused with a :class:`ReachauditError`; any
other exception is a crash, a timeout a hang. Peak memory is the workers' largest RSS.

Run: ``python benchmarks/fuzz_readers.py --inputs 10000 --workers 2`` (prints a JSON
summary; crashing inputs are written to ``--crashes``). ``tests/test_fuzz.py`` runs a
short slice in the default test run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import shutil
import struct
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CORPUS = Path(__file__).resolve().parents[1] / "tests" / "fuzz_corpus"
#: Seed logs, the system and the profile that reads them (``px4_hop.ulg``: the first
#: 300 kB of the real PX4 hop of ../shared/data/real, pyulog's BSD-3-Clause test log,
#: cut at a message boundary).
SEEDS = {
    "quad.mcap": ("quadrotor", "quadrotor"),
    "quad_ros1.mcap": ("quadrotor", "quadrotor"),
    "cart_lz4.bag": ("cartpole", "cartpole"),
    "cart_bz2.bag": ("cartpole", "cartpole"),
    "quad_db3": ("quadrotor", "quadrotor"),
    "quad_mcap": ("quadrotor", "quadrotor"),
    "px4_hop.ulg": ("quadrotor", "px4-quadrotor"),
}
HUGE = (0xFFFFFFFF, 0x7FFFFFFF, 0x80000000, 1 << 30, 0)
#: The structural mutations of a schema, by name.
SCHEMA_KINDS = ("huge_array", "self", "cycle", "deep", "nested_arrays", "undefined", "garbage")
_SEP = "\n" + "=" * 80 + "\n"


@dataclass(frozen=True)
class Case:
    """One fuzz input: the seed, the RNG seed of its mutations."""

    seed_log: str
    number: int


def _target(data: bytes, rng: np.random.Generator) -> bytes:
    """``data`` after 1-4 random mutations."""
    buf = bytearray(data)
    for _ in range(int(rng.integers(1, 5))):
        if not buf:
            break
        kind = int(rng.integers(0, 7))
        at = int(rng.integers(0, len(buf)))
        if kind == 0:  # bit flips
            for _ in range(int(rng.integers(1, 9))):
                i = int(rng.integers(0, len(buf)))
                buf[i] ^= 1 << int(rng.integers(0, 8))
        elif kind == 1:  # a byte to a boundary value
            buf[at] = int(rng.choice([0, 1, 0x7F, 0x80, 0xFF]))
        elif kind == 2 and at + 4 <= len(buf):  # a 32-bit field to a huge value
            buf[at : at + 4] = struct.pack("<I", int(rng.choice(HUGE)))
        elif kind == 3 and at + 8 <= len(buf):  # a 64-bit field to a huge value
            buf[at : at + 8] = struct.pack("<Q", int(rng.integers(1 << 31, 1 << 62)))
        elif kind == 4:  # cut
            del buf[at:]
        elif kind == 5:  # duplicate a span
            n = int(rng.integers(1, 4096))
            buf[at:at] = buf[at : at + n]
        else:  # delete a span
            del buf[at : at + int(rng.integers(1, 4096))]
    return bytes(buf)


def _msg_text(text: str, root: str, kind: str, rng: np.random.Generator) -> str:
    """A ROS message definition (the root's fields, then ``MSG: pkg/Type`` sections) with
    the structural mutation ``kind`` (``root``: the root type, ``pkg/Type``)."""
    head, sep, rest = text.partition(_SEP.strip("\n"))
    extra, sections = "", ""
    if kind == "huge_array":
        extra = f"float64[{int(rng.choice([1 << 16, 1 << 24, (1 << 31) - 1, 1 << 40]))}] fuzz_big"
    elif kind == "self":
        extra = f"{root}[] fuzz_self" if rng.random() < 0.5 else f"{root} fuzz_self"
    elif kind == "cycle":
        extra = "fuzz_msgs/A fuzz_a"
        sections = (
            _SEP + "MSG: fuzz_msgs/A\nfuzz_msgs/B[] b" + _SEP + "MSG: fuzz_msgs/B\nfuzz_msgs/A a"
        )
    elif kind == "deep":
        depth = int(rng.integers(20, 61))
        extra = "fuzz_msgs/T0 fuzz_deep"
        sections = "".join(
            f"{_SEP}MSG: fuzz_msgs/T{i}\nfuzz_msgs/T{i + 1}[4] t" for i in range(depth)
        )
        sections += f"{_SEP}MSG: fuzz_msgs/T{depth}\nfloat64 v"
    elif kind in ("nested_arrays", "undefined"):
        extra = "fuzz_msgs/Big[65535] fuzz_big" if kind == "nested_arrays" else "fuzz_msgs/Nobody x"
        sections = _SEP + "MSG: fuzz_msgs/Big\nfloat64[65535] v" if kind == "nested_arrays" else ""
    else:
        at = int(rng.integers(0, len(text) + 1))
        junk = bytes(rng.integers(32, 127, int(rng.integers(1, 64)), dtype=np.uint8)).decode()
        return text[:at] + junk + text[at:]
    return head.rstrip("\n") + "\n" + extra + "\n" + (sep + rest if sep else "") + sections


def _ulog_structural(data: bytes, kind: str, rng: np.random.Generator) -> bytes:
    """A ULog with the structural mutation ``kind`` of its format definitions."""
    pos, messages = 16, []
    while pos + 3 <= len(data):
        size, typ = struct.unpack_from("<HB", data, pos)
        messages.append([typ, data[pos + 3 : pos + 3 + size]])
        pos += 3 + size
    formats = [m for m in messages if m[0] == ord("F")]
    victim = formats[int(rng.integers(0, len(formats)))]
    name, _, fields = victim[1].decode().partition(":")
    added: list[bytes] = []
    if kind == "huge_array":
        extra = f"float[{int(rng.choice([65535, 65536, 1 << 31]))}] fuzz_big;"
    elif kind == "self":
        extra = f"{name} fuzz_self;"
    elif kind == "cycle":
        extra = "fuzz_a fz;"
        added = [b"fuzz_a:fuzz_b b;", b"fuzz_b:fuzz_a a;"]
    elif kind == "deep":
        depth = int(rng.integers(20, 61))
        extra = "fuzz_t0 fz;"
        added = [f"fuzz_t{i}:fuzz_t{i + 1}[4] t;".encode() for i in range(depth)]
        added.append(f"fuzz_t{depth}:float v;".encode())
    elif kind == "nested_arrays":
        extra = "fuzz_big[65535] fz;"
        added = [b"fuzz_big:float[65535] v;"]
    elif kind == "undefined":
        extra = "fuzz_nobody fz;"
    else:
        at = int(rng.integers(0, len(fields) + 1))
        junk = bytes(rng.integers(32, 127, int(rng.integers(1, 64)), dtype=np.uint8)).decode()
        extra, fields = "", fields[:at] + junk + fields[at:]
    victim[1] = f"{name}:{fields}{extra}".encode()[:65535]
    at = messages.index(victim)
    messages[at:at] = [[ord("F"), body] for body in added]
    out = [data[:16]] + [struct.pack("<HB", len(b), t) + b for t, b in messages]
    return b"".join(out) + data[pos:]


def _mcap_structural(src: Path, dst: Path, kind: str, rng: np.random.Generator) -> None:
    """The MCAP rewritten with one of its message schemas mutated (``kind``)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with src.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        victim = sorted(summary.schemas)[int(rng.integers(0, len(summary.schemas)))]
        with dst.open("wb") as out:
            writer = Writer(out)
            writer.start()
            ids: dict[int, int] = {}
            for sid, sch in sorted(summary.schemas.items()):
                data = sch.data
                if sid == victim:
                    data = _msg_text(data.decode(), sch.name, kind, rng).encode()
                ids[sid] = writer.register_schema(sch.name, sch.encoding, data)
            chans = {cid: writer.register_channel(ch.topic, ch.message_encoding,
                                                  ids.get(ch.schema_id, 0))
                     for cid, ch in sorted(summary.channels.items())}  # fmt: skip
            for _, channel, message in reader.iter_messages(log_time_order=False):
                writer.add_message(chans[channel.id], message.log_time, message.data,
                                   message.publish_time)  # fmt: skip
            writer.finish()


def _bag1_structural(src: Path, dst: Path, kind: str, rng: np.random.Generator) -> None:
    """The ROS 1 bag rewritten with one connection's message definition mutated."""
    from rosbags.rosbag1 import Reader, Writer

    with Reader(src) as reader:
        conns = list(reader.connections)
        victim = conns[int(rng.integers(0, len(conns)))]
        writer = Writer(dst)
        writer.set_compression(Writer.CompressionFormat.LZ4)
        with writer:
            new = {}
            for c in conns:
                msgdef = c.msgdef.data if hasattr(c.msgdef, "data") else c.msgdef
                if c is victim:
                    msgdef = _msg_text(msgdef, c.msgtype.replace("/msg/", "/"), kind, rng)
                new[c.id] = writer.add_connection(c.topic, c.msgtype, msgdef=msgdef,
                                                  md5sum=c.digest)  # fmt: skip
            for c, t, raw in reader.messages():
                writer.write(new[c.id], t, raw)


def structural(case: Case) -> str | None:
    """The structural mutation of ``case``, None for byte mutations: every other pass
    over the seeds, for the seeds that carry schemas."""
    if case.seed_log == "quad_db3" or (case.number // len(SEEDS)) % 2 == 0:
        return None
    return SCHEMA_KINDS[(case.number // (2 * len(SEEDS))) % len(SCHEMA_KINDS)]


def mutate(case: Case, folder: Path) -> Path:
    """Write the input of ``case`` under ``folder``; returns the log's path."""
    rng = np.random.default_rng([case.number, len(case.seed_log)])
    src = CORPUS / case.seed_log
    dst = folder / case.seed_log
    kind = structural(case)
    if kind is not None:
        if src.is_dir():  # the ROS 2 bag folder of an MCAP
            shutil.copytree(src, dst)
            inner = next(dst.glob("*.mcap"))
            inner.unlink()
            _mcap_structural(next(src.glob("*.mcap")), inner, kind, rng)
        elif src.suffix == ".ulg":
            dst.write_bytes(_ulog_structural(src.read_bytes(), kind, rng))
        elif src.suffix == ".mcap":
            _mcap_structural(src, dst, kind, rng)
        else:
            _bag1_structural(src, dst, kind, rng)
        return dst
    if src.is_dir():  # a bag folder: mutate its database or its metadata
        shutil.copytree(src, dst)
        files = sorted(p for p in dst.iterdir() if p.is_file())
        victim = files[int(rng.integers(0, len(files)))]
        victim.write_bytes(_target(victim.read_bytes(), rng))
    else:
        dst.write_bytes(_target(src.read_bytes(), rng))
    return dst


def peak_rss_mib() -> float:
    """This process's peak resident memory [MiB] since it started its program (VmHWM;
    ``ru_maxrss`` would count the parent's memory that a forked child inherited)."""
    with open("/proc/self/status") as f:
        line = next(x for x in f if x.startswith("VmHWM:"))
    return int(line.split()[1]) / 1024


def _worker(worker: int, tasks: mp.Queue, results: mp.Queue) -> None:
    """Read every seed log once (imports and compilation are not an input's time), say
    so (``(None, "ready", worker, 0)``), then ingest each input; report ok / refused /
    crash with the worker's peak RSS."""
    from reachaudit.core.errors import ReachauditError
    from reachaudit.pipeline.ingest import ingest_one
    from reachaudit.pipeline.profiles import load_profile
    from reachaudit.systems import load_system

    loaded = {k: (load_system(k[0]), load_profile(k[1])) for k in set(SEEDS.values())}
    for seed, key in SEEDS.items():
        with contextlib.suppress(ReachauditError):  # read or refused: compiled either way
            ingest_one(*loaded[key], CORPUS / seed)
    results.put((None, "ready", worker, 0.0))
    while (item := tasks.get()) is not None:
        case, path = item
        system, profile = loaded[SEEDS[case.seed_log]]
        try:
            ingest_one(system, profile, Path(path))
            outcome, detail = "read", ""
        except ReachauditError as exc:
            outcome, detail = "refused", str(exc)[:200]
        except Exception as exc:  # the harness's finding: a crash
            where = traceback.extract_tb(exc.__traceback__)[-1]
            outcome = "crash"
            detail = f"{type(exc).__name__}: {exc} ({Path(where.filename).name}:{where.lineno})"
        results.put((case, outcome, detail[:300], peak_rss_mib()))


#: The longest a worker may take to import and read the seed logs [s] (compiling them on
#: a machine that has not yet): longer is a broken harness, not a hang.
STARTUP_S = 600.0


def campaign(inputs: int, workers: int, timeout: float, crashes: Path | None) -> dict:
    """Fuzz ``inputs`` inputs over ``workers`` processes, each input's ``timeout`` [s]
    counted from when a ready worker takes it; the summary."""
    ctx = mp.get_context("spawn")
    seeds = sorted(SEEDS)
    cases = [Case(seeds[i % len(seeds)], i) for i in range(inputs)]
    counts = {"read": 0, "refused": 0, "crash": 0, "hang": 0}
    by_kind: dict[str, dict[str, int]] = {}
    found: list[dict[str, str]] = []
    peak = 0.0
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        results: mp.Queue = ctx.Queue()
        pool: list[tuple[mp.Process, mp.Queue]] = []

        def spawn(k: int) -> tuple[mp.Process, mp.Queue]:
            q: mp.Queue = ctx.Queue()
            p = ctx.Process(target=_worker, args=(k, q, results), daemon=True)
            p.start()
            starting[k] = time.monotonic()
            return p, q

        starting: dict[int, float] = {}  # worker -> when it was started, until it is ready
        pool = [spawn(k) for k in range(workers)]
        pending = list(reversed(cases))
        running: dict[int, tuple[Case, float, Path]] = {}

        def feed(k: int) -> None:
            if pending:
                case = pending.pop()
                folder = Path(tmp) / f"w{k}_{case.number}"
                folder.mkdir()
                path = mutate(case, folder)
                pool[k][1].put((case, str(path)))
                running[k] = (case, time.monotonic(), folder)

        while running or starting:
            try:
                case, outcome, detail, rss = results.get(timeout=0.5)
            except Exception:  # queue.Empty: look for hangs
                now = time.monotonic()
                for k, since in starting.items():
                    if now - since > STARTUP_S or not pool[k][0].is_alive():
                        message = f"fuzz worker {k} died or was not ready after {now - since:.0f} s"
                        raise RuntimeError(message) from None
                for k, (case, since, folder) in list(running.items()):
                    if now - since > timeout:
                        pool[k][0].kill()
                        counts["hang"] += 1
                        found.append({"input": f"{case.seed_log}#{case.number}", "hang": "yes"})
                        _keep(folder, crashes, case)
                        del running[k]
                        if pending:  # a fresh worker, fed once it is ready
                            pool[k] = spawn(k)
                continue
            if case is None:  # a worker has read the seeds: its inputs' clocks start now
                del starting[detail]
                feed(detail)
                continue
            k = next(k for k, (c, _, _) in running.items() if c == case)
            folder = running.pop(k)[2]
            counts[outcome] += 1
            kind = by_kind.setdefault(structural(case) or "bytes", {})
            kind[outcome] = kind.get(outcome, 0) + 1
            peak = max(peak, rss)
            if outcome == "crash":
                found.append({"input": f"{case.seed_log}#{case.number}", "error": detail})
                _keep(folder, crashes, case)
            shutil.rmtree(folder, ignore_errors=True)
            feed(k)
        for p, q in pool:
            q.put(None)
            p.join(timeout=10)
    return {
        "inputs": inputs,
        "seeds": seeds,
        "outcomes": counts,
        "outcomes_by_mutation": by_kind,
        "crashes": found,
        "peak_worker_rss_mib": round(peak, 1),
        "seconds": round(time.perf_counter() - start, 1),
        "timeout_s": timeout,
    }


def _keep(folder: Path, crashes: Path | None, case: Case) -> None:
    if crashes is not None and folder.exists():
        shutil.copytree(folder, crashes / f"{case.seed_log}_{case.number}", dirs_exist_ok=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--inputs", type=int, default=10_000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--timeout", type=float, default=10.0)
    parser.add_argument("--crashes", type=Path, default=None)
    args = parser.parse_args()
    summary = campaign(args.inputs, args.workers, args.timeout, args.crashes)
    json.dump(summary, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
