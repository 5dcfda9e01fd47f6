"""Where the per-log and per-grid work of a batch command runs.

One small interface, :class:`Executor`: ``map(fn, items)`` yields a :class:`Done` per
item as it finishes, with its value or the error it raised; a failing item never stops
the others. Three implementations:

* ``serial``: in this process, in order;
* ``processes`` (the default): ``jobs`` local worker processes (``spawn``);
* ``dask``: a Dask distributed cluster, an existing one (``scheduler`` address) or a
  ``LocalCluster`` started for the run (the optional ``distributed`` extra).

Workers run one task at a time with their thread pools (BLAS, OpenMP, polars, Numba)
capped at ``threads`` so that ``jobs`` workers do not oversubscribe the cores. They
inherit this process's environment, so they share its Numba cache (numba's default
places, or ``$NUMBA_CACHE_DIR``) and generated system modules (``$REACHAUDIT_CACHE``):
a worker compiles a kernel only if no process on the machine has before, and then once.
A worker that dies mid-task (killed, out of memory) is replaced and the task retried, up
to ``retries`` times. ``fn`` must be a module-level function and items picklable.
"""

from __future__ import annotations

import os
import signal
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Protocol

from .errors import InputError, ReachauditError, UsageError
from .progress import Reporter

EXECUTORS = ("serial", "processes", "dask")
#: Environment variables that size a worker's thread pools.
THREAD_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "POLARS_MAX_THREADS",
    "NUMBA_NUM_THREADS",
)


@dataclass(frozen=True)
class Done:
    """One finished item: its position in the input, and its value or its error."""

    index: int
    value: Any = None
    error: str | None = None

    @property
    def ok(self) -> bool:
        """Whether the task returned."""
        return self.error is None


def worker_env(threads: int) -> dict[str, str]:
    """The environment a worker adds to this one's: its thread caps."""
    return {name: str(threads) for name in THREAD_VARS}


#: Errors of bad input (a corrupt log, a missing topic, an unreadable file): their
#: message is for the user as it is. Any other exception is a bug, reported with its type
#: and where it was raised.
INPUT_ERRORS = (ReachauditError, OSError)


class Bug(str):
    """The message of a task that failed by a bug (not by its input), carrying the
    worker's traceback as ``trace``: the batch goes on, and the command exits 3."""

    trace: str = ""


#: The bugs the stages of this process met, as (stage, label, bug), for the command line.
_BUGS: list[tuple[str, str, Bug]] = []


def take_bugs() -> list[tuple[str, str, Bug]]:
    """The bugs met since the last call, and forget them."""
    out = list(_BUGS)
    _BUGS.clear()
    return out


def run_task(fn: Callable[[Any], Any], item: Any) -> tuple[bool, Any]:
    """Call ``fn(item)`` in a worker: ``(True, value)``, or ``(False, message)`` if it
    raised (a :class:`Bug` for anything but bad input)."""
    try:
        return True, fn(item)
    except INPUT_ERRORS as exc:
        return False, str(exc)
    except Exception as exc:  # a bug: still reported, never fatal to the other items
        where = traceback.extract_tb(exc.__traceback__)[-1]
        bug = Bug(f"{type(exc).__name__}: {exc} ({Path(where.filename).name}:{where.lineno})")
        bug.trace = traceback.format_exc()
        return False, bug


class ExecutorError(InputError):
    """An executor that cannot start (no scheduler, no worker, a missing extra)."""


class Executor(Protocol):
    """Runs independent tasks; see the module doc."""

    name: str
    workers: int

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Done]:
        """A :class:`Done` per item, in the order they finish."""
        ...

    def close(self, abandon: bool = False) -> None:
        """Release the workers; with ``abandon`` (an interrupted run) stop the tasks still
        running instead of waiting for them."""
        ...


class SerialExecutor:
    """Everything in this process, in order (BLAS capped like a worker's, so the results
    match the parallel executors' to the bit)."""

    name = "serial"
    workers = 1

    def __init__(self, threads: int = 1) -> None:
        self.threads = threads

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Done]:
        """Run each item now."""
        from threadpoolctl import threadpool_limits

        for i, item in enumerate(items):
            with threadpool_limits(self.threads):
                ok, value = run_task(fn, item)
            yield Done(i, value) if ok else Done(i, error=value)

    def close(self, abandon: bool = False) -> None:
        """Nothing to release."""


def _init_worker(threads: int) -> None:
    """Worker start: its thread caps go into its own environment before a task loads
    polars or Numba (never into the parent's: Numba rereads ``NUMBA_*`` variables and
    refuses a new thread count once its threads run), and the BLAS/OpenMP pools already
    loaded are capped."""
    from threadpoolctl import threadpool_limits

    os.environ.update(worker_env(threads))
    threadpool_limits(threads)


def _init_local_worker(threads: int) -> None:
    """Local worker start (:func:`_init_worker`). Ctrl-C is left to the parent, which
    stops the workers itself; a worker also exits when its parent is gone (killed with
    SIGKILL, which leaves no chance to stop the pool)."""
    _init_worker(threads)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


class ProcessExecutor:
    """``jobs`` local worker processes started with ``spawn`` (no inherited threads)."""

    name = "processes"

    def __init__(
        self,
        jobs: int,
        threads: int = 1,
        retries: int = 2,
    ) -> None:
        self.workers, self.threads, self.retries = jobs, threads, retries
        self._pool: ProcessPoolExecutor | None = None

    def _start(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            self.workers, get_context("spawn"), _init_local_worker, (self.threads,)
        )

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Done]:
        """Submit every item; a pool broken by a dead worker is restarted and the tasks
        it lost are resubmitted (each at most ``retries`` more times)."""
        items = list(items)
        # A dead worker breaks the whole pool and every task in it is lost, with no word
        # of which one killed it. The lost tasks are rerun one at a time: a death then is
        # that task's own, and counts against its retries.
        tries = [0] * len(items)
        queue, suspects = list(range(len(items))), []
        while queue or suspects:
            if self._pool is None:
                self._pool = self._start()
            isolated = bool(suspects)
            batch = suspects[:1] if isolated else queue
            pending: dict[Future[Any], int] = {}
            try:
                for i in batch:
                    pending[self._pool.submit(run_task, fn, items[i])] = i
            except BrokenProcessPool:
                self._restart()
                continue
            if not isolated:
                queue = []
            while pending:
                # short waits: with polars loaded, a blocked wait held Ctrl-C back until a
                # task ended
                finished, _ = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                broken = False
                for future in finished:
                    i = pending.pop(future)
                    try:
                        ok, value = future.result()
                    except BrokenProcessPool:
                        broken = True
                        if isolated:  # alone in the pool: it killed its worker
                            tries[i] += 1
                            if tries[i] > self.retries:
                                suspects.remove(i)
                                yield Done(i, error=f"its worker died {tries[i]} times")
                        else:
                            suspects.append(i)
                        continue
                    if i in suspects:
                        suspects.remove(i)
                    yield Done(i, value) if ok else Done(i, error=value)
                if broken:
                    suspects.extend(i for i in pending.values() if i not in suspects)
                    pending.clear()
                    self._restart()

    def _restart(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
        self._pool = None

    def _terminate(self) -> None:
        """Stop the pool and kill its workers mid-task."""
        if self._pool is None:
            return
        # the pool offers no public way to stop a running task before Python 3.14
        workers = list(getattr(self._pool, "_processes", {}).values())
        self._pool.shutdown(wait=False, cancel_futures=True)
        for proc in workers:
            proc.terminate()
        for proc in workers:
            proc.join(timeout=10)
        self._pool = None

    def close(self, abandon: bool = False) -> None:
        """Stop the workers, after their running tasks unless ``abandon``."""
        if abandon:
            self._terminate()
        elif self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


class DaskExecutor:
    """Tasks on a Dask distributed cluster: ``scheduler`` (``tcp://host:port``) or a
    ``LocalCluster`` of ``jobs`` single-threaded worker processes started here.

    An existing scheduler must be reachable within ``connect_s`` seconds and have a
    worker by then. The scheduler reruns a task whose worker died (up to ``retries`` + 1
    deaths, Dask's ``allowed-failures``). Every worker gets the thread caps of
    :func:`worker_env` on connection, which holds for polars and Numba if no task has
    loaded them yet; workers of an existing cluster need this package installed.
    """

    name = "dask"

    def __init__(
        self,
        scheduler: str | None = None,
        jobs: int = 2,
        threads: int = 1,
        retries: int = 2,
        connect_s: float = 30.0,
    ) -> None:
        try:
            import dask
            from distributed import Client, LocalCluster
        except ImportError:
            raise ExecutorError(
                "--executor dask needs the distributed extra: pip install 'reachaudit[distributed]'"
            ) from None
        # The caps are not put in Dask's pre-spawn environment: a LocalCluster's nannies
        # set that in this process, where Numba then refuses the changed thread count.
        dask.config.set({"distributed.scheduler.allowed-failures": retries})
        self._cluster = None
        if scheduler is None:
            self._cluster = LocalCluster(n_workers=jobs, threads_per_worker=threads,
                                         processes=True, dashboard_address=None)  # fmt: skip
            self._client = Client(self._cluster)
        else:
            try:
                self._client = Client(scheduler, timeout=connect_s)
            except (OSError, TimeoutError) as exc:
                raise ExecutorError(
                    f"cannot reach the Dask scheduler at {scheduler} ({exc}); is it running, "
                    "and is the address the one it printed?"
                ) from None
            try:
                self._client.wait_for_workers(1, timeout=connect_s)
            except (OSError, TimeoutError):
                self._client.close()
                raise ExecutorError(
                    f"the Dask scheduler at {scheduler} has no worker after {connect_s:g} s; "
                    "start some with: dask worker " + scheduler
                ) from None
        self._client.run(_init_worker, threads)
        self.workers = len(self._client.scheduler_info()["workers"])

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Done]:
        """Submit every item; yield as they complete."""
        from distributed import as_completed

        items = list(items)
        futures = {
            self._client.submit(run_task, fn, item, pure=False): i for i, item in enumerate(items)
        }
        for future in as_completed(futures):
            i = futures[future]
            try:
                ok, value = future.result()
            except Exception as exc:  # KilledWorker: it died more than allowed
                yield Done(i, error=f"{type(exc).__name__}: {exc}")
                continue
            yield Done(i, value) if ok else Done(i, error=value)

    def close(self, abandon: bool = False) -> None:
        """Disconnect (and stop the local cluster, whose workers stop mid-task); the
        scheduler drops the tasks of a disconnected client, so ``abandon`` needs no more."""
        self._client.close()
        if self._cluster is not None:
            self._cluster.close()


def run_stage(
    executor: Executor,
    fn: Callable[[Any], Any],
    tasks: Sequence[Any],
    stage: str,
    labels: Sequence[str],
    reporter: Reporter | None = None,
    cached: Callable[[int], Any] | None = None,
) -> list[Done]:
    """Run ``fn`` on every task as the stage ``stage`` of ``reporter`` (each task named by
    its label; failures reported as they happen): a :class:`Done` per task, in task order.

    ``cached(i)`` gives task ``i``'s value when it exists already (a cache hit), else
    None; those are taken here, and no worker starts for them.
    """
    reporter = reporter or Reporter()
    results: list[Done | None] = [None] * len(tasks)
    reporter.start(stage, len(tasks))
    todo = []
    for i in range(len(tasks)):
        value = None if cached is None else cached(i)
        if value is None:
            todo.append(i)
        else:
            results[i] = Done(i, value)
            reporter.advance(stage, labels[i], True)
    for ran in executor.map(fn, [tasks[i] for i in todo]):
        done = Done(todo[ran.index], ran.value, ran.error)
        results[done.index] = done
        if not done.ok:
            reporter.error(stage, labels[done.index], str(done.error))
            if isinstance(done.error, Bug):
                _BUGS.append((stage, labels[done.index], done.error))
        reporter.advance(stage, labels[done.index], done.ok)
    reporter.finish(stage)
    return [d for d in results if d is not None]


class StageError(InputError):
    """Tasks of a stage that needs every one of them failed (the message lists them)."""


def every_value(done: Sequence[Done], labels: Sequence[str], what: str) -> list[Any]:
    """The values of a stage whose every task must succeed, in task order; a
    :class:`StageError` naming each failed task (by its label) and its error otherwise."""
    failed = [f"{labels[d.index]}: {d.error}" for d in done if not d.ok]
    if failed:
        raise StageError(f"{what} failed for " + "; ".join(failed))
    return [d.value for d in done]


def make_executor(
    kind: str = "processes",
    jobs: int | None = None,
    scheduler: str | None = None,
    retries: int = 2,
    threads: int = 1,
) -> Executor:
    """The executor ``kind`` with ``jobs`` workers (default: the usable cores), each with
    ``threads`` threads."""
    if kind not in EXECUTORS:
        raise ExecutorError(f"executor {kind!r}: use one of {', '.join(EXECUTORS)}")
    if scheduler is not None and kind != "dask":
        raise ExecutorError("--scheduler needs --executor dask")
    jobs = jobs or len(os.sched_getaffinity(0))
    if kind == "serial" or (kind == "processes" and jobs == 1):
        return SerialExecutor()
    if kind == "processes":
        return ProcessExecutor(jobs, threads, retries)
    return DaskExecutor(scheduler, jobs, threads, retries)


@contextmanager
def open_executor(
    kind: str, jobs: int | None, scheduler: str | None, threads: int = 1
) -> Iterator[Executor]:
    """:func:`make_executor` for one command, closed at the end; on Ctrl-C or a failure
    the running tasks are abandoned, not waited for."""
    try:
        executor = make_executor(kind, jobs, scheduler, threads=threads)
    except (ValueError, RuntimeError, OSError) as exc:
        raise UsageError(str(exc)) from None
    try:
        yield executor
    except BaseException:
        executor.close(abandon=True)
        raise
    executor.close()
