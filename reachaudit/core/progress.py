"""Progress of a batch command's stages: a rich bar per stage, or JSON lines for machines.

A stage (``ingest``, ``learn``, ``kernels``, ``replay``, ``figures``) starts with its
number of items; every item done advances it, failed or not. :class:`Reporter` itself
says nothing (library use); :class:`RichReporter` draws a bar per stage with the count,
the rate and the time left; :class:`JsonReporter` writes one JSON object per event.
"""

from __future__ import annotations

import json
import logging
import math
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import IO, Any

from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    Task,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text


class Reporter:
    """Hears of every stage and item; says nothing. Use as a context manager."""

    def __enter__(self) -> Reporter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self, stage: str, total: int) -> None:
        """A stage of ``total`` items begins."""

    def advance(self, stage: str, item: str, ok: bool) -> None:
        """One item of ``stage`` is done (``ok`` False: it failed)."""

    def error(self, stage: str, item: str, message: str) -> None:
        """An item failed with ``message``."""

    def finish(self, stage: str) -> None:
        """The stage is over."""

    def close(self) -> None:
        """No more stages."""


class _Rate(ProgressColumn):
    """Items per second (per minute when slow)."""

    def render(self, task: Task) -> Text:
        speed = task.finished_speed or task.speed
        if not speed:
            return Text("-/s", style="progress.data.speed")
        text = f"{speed:.2f}/s" if speed >= 0.1 else f"{60 * speed:.1f}/min"
        return Text(text, style="progress.data.speed")


class RichReporter(Reporter):
    """A bar per stage on ``console`` (stderr by default)."""

    def __init__(self, console: Console | None = None) -> None:
        self.console = console or Console(stderr=True)
        self._progress = Progress(
            TextColumn("{task.description:<10}"), BarColumn(), MofNCompleteColumn(),
            _Rate(), TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn(),
            console=self.console,
        )  # fmt: skip
        self._tasks: dict[str, TaskID] = {}
        self._failed: dict[str, int] = {}
        self._progress.start()

    def start(self, stage: str, total: int) -> None:
        self._tasks[stage] = self._progress.add_task(stage, total=total)
        self._failed[stage] = 0

    def advance(self, stage: str, item: str, ok: bool) -> None:
        self._failed[stage] += not ok
        failed = self._failed[stage]
        label = f"{stage} ({failed} failed)" if failed else stage
        self._progress.update(self._tasks[stage], advance=1, description=label)

    def error(self, stage: str, item: str, message: str) -> None:
        self._progress.console.print(f"[red]failed[/] {escape(item)}: {escape(message)}")

    def close(self) -> None:
        self._progress.stop()


class JsonReporter(Reporter):
    """One JSON object per line on ``stream`` (stderr by default): ``start``, ``item``
    (with ``done``, ``total``, ``failed``, ``rate_per_s``, ``eta_s``), ``error``,
    ``finish`` (with ``seconds``)."""

    def __init__(self, stream: IO[str] | None = None) -> None:
        self.stream = stream or sys.stderr
        self._state: dict[str, dict[str, Any]] = {}

    def _emit(self, doc: dict[str, Any]) -> None:
        self.stream.write(json.dumps(doc) + "\n")
        self.stream.flush()

    def start(self, stage: str, total: int) -> None:
        self._state[stage] = {"total": total, "done": 0, "failed": 0, "t0": time.monotonic()}
        self._emit({"event": "start", "stage": stage, "total": total})

    def advance(self, stage: str, item: str, ok: bool) -> None:
        s = self._state[stage]
        s["done"] += 1
        s["failed"] += not ok
        elapsed = time.monotonic() - s["t0"]
        rate = s["done"] / elapsed if elapsed > 0 else None
        eta = (s["total"] - s["done"]) / rate if rate else None
        self._emit({"event": "item", "stage": stage, "item": item, "ok": ok,
                    "done": s["done"], "total": s["total"], "failed": s["failed"],
                    "rate_per_s": rate, "eta_s": eta})  # fmt: skip

    def error(self, stage: str, item: str, message: str) -> None:
        self._emit({"event": "error", "stage": stage, "item": item, "error": message})

    def finish(self, stage: str) -> None:
        s = self._state[stage]
        self._emit({"event": "finish", "stage": stage, "done": s["done"], "failed": s["failed"],
                    "seconds": round(time.monotonic() - s["t0"], 3)})  # fmt: skip


def reporter_for(as_json: bool, console: Console | None = None) -> Reporter:
    """Progress bars on ``console`` (stderr), or JSON lines on stderr with ``--json``."""
    return JsonReporter() if as_json else RichReporter(console)


@contextmanager
def solver_bar(label: str, tol: float, console: Console | None = None) -> Iterator[Any]:
    """A bar that fills as log10 of the solver's residual falls from 1 towards
    log10(tol); yields the solver's ``progress(tau, residual, steps)`` callback."""
    columns = (TextColumn("[progress.description]{task.description}"), BarColumn(),
               TextColumn("{task.fields[status]}"), TimeElapsedColumn())  # fmt: skip
    scale = math.log10(max(tol, 1e-300))
    with Progress(*columns, console=console or Console(stderr=True)) as bar:
        task = bar.add_task(label, total=1.0, status="")

        def progress(tau: float, residual: float, steps: int) -> None:
            done = (1 - math.log10(max(residual, tol))) / (1 - scale) if residual > 0 else 1
            status = f"tau {tau:5.2f} s  residual {residual:.2e}  steps {steps}"
            bar.update(task, completed=min(max(done, 0.0), 1.0), status=status)

        yield progress


@contextmanager
def solver_lines(label: str, stream: IO[str] | None = None) -> Iterator[Any]:
    """The solver's progress as JSON lines on ``stream`` (stderr by default), for
    ``--json``: ``start``, a ``progress`` event as the iteration begins and after each
    convergence check (``tau`` [s], ``residual``: null before the first check,
    ``steps``), ``finish`` with ``seconds``; yields the callback."""
    out = stream or sys.stderr
    t0 = time.monotonic()

    def emit(doc: dict[str, Any]) -> None:
        out.write(json.dumps(doc) + "\n")
        out.flush()

    def progress(tau: float, residual: float, steps: int) -> None:
        emit({"event": "progress", "stage": label, "tau": tau,
              "residual": residual if math.isfinite(residual) else None,
              "steps": steps})  # fmt: skip

    emit({"event": "start", "stage": label})
    yield progress
    emit({"event": "finish", "stage": label, "seconds": round(time.monotonic() - t0, 3)})


class _ConsoleWarnings(logging.Handler):
    """The library's warnings (a damaged cache entry rebuilt, ...) as one line each."""

    def __init__(self, console: Console) -> None:
        super().__init__(logging.WARNING)
        self.console = console

    def emit(self, record: logging.LogRecord) -> None:
        self.console.print(f"[yellow]warning:[/] {escape(record.getMessage())}")


def warnings_to(console: Console) -> None:
    """Send the ``reachaudit`` logger's warnings to ``console`` (once)."""
    log = logging.getLogger("reachaudit")
    if not any(isinstance(h, _ConsoleWarnings) for h in log.handlers):
        log.addHandler(_ConsoleWarnings(console))
