"""The ``reachaudit`` command line (CLI.md): thin commands over the library.

Progress goes to stderr, results to files, and with ``--json`` a summary to stdout.
Exit codes: 0 done and nothing unsafe, 1 done with a safety finding (and nothing else),
2 bad usage, bad config or unreadable input, 3 an internal error (a bug: one line, the
traceback with ``--debug``), 130 interrupted.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
import tomllib
import traceback
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from typer.core import TyperGroup
from typer.exceptions import TyperException

from . import __version__
from .core.errors import ReachauditError, UsageError
from .options import (
    Accuracy,
    BatchModeOpt,
    BatchWindowOpt,
    Desired,
    ExecutorKind,
    ExecutorOpt,
    GridShape,
    JobsOpt,
    JsonOpt,
    LogsArg,
    MaxSamplesOpt,
    OutOpt,
    PlantKind,
    Precision,
    ProfileOpt,
    Rule,
    RuleOpt,
    SchedulerOpt,
    SupervisorChoice,
    SystemOpt,
    ThresholdOpt,
    grid_option,
)  # fmt: skip

err = Console(stderr=True)


class _Guarded(TyperGroup):
    """The command group: takes ``--debug`` anywhere on the line, and turns every error
    into its exit code (2 expected or an OS error on the user's files, 3 a bug, 130
    interrupted) with one line on stderr."""

    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:
        end = args.index("--") if "--" in args else len(args)
        if "--debug" in args[:end]:
            ctx.meta["debug"] = True
            args = [a for a in args[:end] if a != "--debug"] + args[end:]
        return super().parse_args(ctx, args)

    def resolve_command(self, ctx: Any, args: list[str]) -> tuple[Any, Any, list[str]]:
        """``gap validate`` is a command of its own (its own options and help)."""
        if args[:2] == ["gap", "validate"]:
            return "gap validate", self.get_command(ctx, "gap-validate"), args[2:]
        return super().resolve_command(ctx, args)

    def invoke(self, ctx: Any) -> Any:
        try:
            return super().invoke(ctx)
        except (typer.Exit, typer.Abort, TyperException):
            raise
        except ReachauditError as exc:
            _fail(ctx, f"[red]error:[/] {escape(str(exc))}", 2)
        except OSError as exc:  # the user's files: not there, not writable, disk full
            where = f"{exc.filename}: " if exc.filename else ""
            _fail(ctx, f"[red]error:[/] {escape(where)}{escape(exc.strerror or str(exc))}", 2)
        except KeyboardInterrupt:
            err.print("[yellow]interrupted[/]")
            raise typer.Exit(130) from None
        except Exception as exc:
            where = traceback.extract_tb(exc.__traceback__)[-1]
            _fail(
                ctx,
                f"[red]internal error:[/] {type(exc).__name__}: {escape(str(exc))} "
                f"({Path(where.filename).name}:{where.lineno}); this is a bug in reachaudit"
                + ("" if _debug(ctx) else ": rerun with --debug for the traceback"),
                3,
            )


def _fail(ctx: Any, line: str, code: int) -> None:
    """Print the traceback under ``--debug``, then ``line``; exit with ``code``."""
    if _debug(ctx):
        err.print(escape(traceback.format_exc()))
    err.print(line)
    raise typer.Exit(code) from None


class _Warnings(logging.Handler):
    """The library's warnings (a damaged cache entry rebuilt, ...) as one line on stderr."""

    def emit(self, record: logging.LogRecord) -> None:
        err.print(f"[yellow]warning:[/] {escape(record.getMessage())}")


_LOG = logging.getLogger("reachaudit")
if not any(isinstance(h, _Warnings) for h in _LOG.handlers):
    _LOG.addHandler(_Warnings(logging.WARNING))


def _debug(ctx: Any) -> bool:
    return bool(ctx.meta.get("debug")) or os.environ.get("REACHAUDIT_DEBUG", "") not in ("", "0")


app = typer.Typer(
    cls=_Guarded,
    name="reachaudit",
    help=(
        "Reachability-based safety audits of robot flight logs: ingest MCAP and ROS bags, "
        "learn GP disturbance models, compute HJI safe sets, replay flights under safety "
        "supervisors, and diagnose the sim-to-real gap."
    ),
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"reachaudit {__version__}")
        raise typer.Exit(0)


def _load_config(ctx: typer.Context, path: Path | None) -> None:
    """Options from a TOML file: top-level keys per command, e.g. ``[simulate] seed = 3``."""
    if path is None:
        return
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        err.print(f"[red]error:[/] cannot read config {escape(str(path))}: {escape(str(exc))}")
        raise typer.Exit(2) from None
    ctx.default_map = {k.replace("-", "_"): v for k, v in doc.items()}


@app.callback()
def main(
    ctx: typer.Context,
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="Print the version."),
    ] = False,
    config: Annotated[
        Path | None,
        typer.Option(
            "--config",
            help="TOML file of options, one table per command (\\[simulate] seed = 3).",
            exists=False,
        ),
    ] = None,
    debug: Annotated[
        bool,
        typer.Option(
            "--debug",
            help="Show the traceback of an error (also after the command, or REACHAUDIT_DEBUG=1).",
        ),
    ] = False,
) -> None:
    """reachaudit: was this flight safe, would it have been under a learned supervisor?"""
    ctx.meta["debug"] = ctx.meta.get("debug", False) or debug
    _load_config(ctx, config)


def _parse_effects(items: list[str], gap_file: Path | None) -> dict[str, dict[str, float] | float]:
    """``NAME=VALUE`` or ``NAME.PARAM=VALUE`` items, plus the effects a gap.json selected."""
    from .jobs import selected_effects

    effects: dict[str, Any] = dict(selected_effects(gap_file)) if gap_file is not None else {}
    for item in items:
        if "=" not in item:
            raise UsageError(f"--effect {item!r}: write NAME=VALUE or NAME.PARAM=VALUE")
        key, raw = item.split("=", 1)
        try:
            value = float(raw)
        except ValueError:
            raise UsageError(f"--effect {item!r}: {raw!r} is not a number") from None
        if "." in key:
            name, param = key.split(".", 1)
            current = effects.get(name)
            effects[name] = (current if isinstance(current, dict) else {}) | {param: value}
        else:
            effects[key] = value
    return effects


def _run(fn: Any, out: Path | None = None, command: str = "") -> int:
    """Run a command body and return its exit code; with ``out``, as the one run of
    ``command`` that owns that output folder (:func:`reachaudit.core.runs.run_folder`)."""
    if out is None:
        return int(fn() or 0)
    from .core.runs import run_folder

    with run_folder(out, command) as outcome:
        outcome["exit_code"] = int(fn() or 0)
    return outcome["exit_code"]


@contextmanager
def _workers(kind: str, jobs: int | None, scheduler: str | None) -> Iterator[Any]:
    """The executor of a batch command, closed at the end (Ctrl-C included)."""
    from .core.executors import make_executor

    try:
        executor = make_executor(kind, jobs, scheduler)
    except (ValueError, RuntimeError, OSError) as exc:
        raise UsageError(str(exc)) from None
    try:
        yield executor
    except BaseException:  # Ctrl-C or a failure: the running tasks are not waited for
        executor.close(abandon=True)
        raise
    executor.close()


def _reporter(as_json: bool) -> Any:
    """Progress bars on stderr, or JSON lines there with ``--json``."""
    from .core.progress import JsonReporter, RichReporter

    return JsonReporter() if as_json else RichReporter(err)


@app.command()
def simulate(
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for the logs and truth.json.")],
    system: SystemOpt = "quadrotor",
    flights: Annotated[int, typer.Option(min=1, help="Number of flights.")] = 1,
    duration: Annotated[
        float | None, typer.Option(min=0.1, help="Flight length in s (default: system file).")
    ] = None,
    effect: Annotated[
        list[str] | None,
        typer.Option(
            "--effect",
            "-e",
            help="Unmodelled effect of EFFECTS.md: NAME=VALUE or NAME.PARAM=VALUE; repeatable.",
        ),
    ] = None,
    effects_from: Annotated[
        Path | None, typer.Option(help="Add the effects selected in a gap.json.")
    ] = None,
    fmt: Annotated[
        str,
        typer.Option(
            "--format", "-f", help="mcap, mcap-ros1, mcap-json, bag, ros2-db3 or ros2-mcap."
        ),
    ] = "mcap",
    seed: Annotated[int, typer.Option(help="Campaign seed; the same seed, the same logs.")] = 0,
    noise: Annotated[bool, typer.Option(help="Turbulence and estimation noise.")] = True,
    mocap_latency: Annotated[
        float | None,
        typer.Option(min=0.0, help="Motion-capture latency in s (quadrotor pose; e.g. 0.007)."),
    ] = None,
    bag_compression: Annotated[
        str, typer.Option(help="Chunk compression of ROS 1 bags: none, lz4 or bz2.")
    ] = "lz4",
    as_json: Annotated[bool, typer.Option("--json", help="JSON summary on stdout.")] = False,
) -> None:
    """Simulate flights of the true plant and write them as logs.

    Example: reachaudit simulate --system quadrotor --flights 3 --effect ground_effect=0.4
    --effect linear_drag=0.3 --format mcap --seed 7 --out logs/
    """
    from .jobs import SimulateSettings, run_simulate

    def body() -> None:
        settings = SimulateSettings(flights, duration, _parse_effects(effect or [], effects_from),
                                    fmt, seed, noise, mocap_latency, bag_compression)  # fmt: skip
        start = time.perf_counter()
        with err.status(f"simulating {flights} {system} flight(s)") as status:

            def wrote(i: int, fid: str) -> None:
                status.update(f"wrote {fid} ({i}/{flights})")

            done = run_simulate(system, out, settings, wrote)
        seconds, logs = time.perf_counter() - start, [str(r.path) for r in done.records]
        for log in logs:
            err.print(f"wrote [bold]{log}[/]")
        err.print(f"{len(logs)} flight(s) in {seconds:.1f} s; truth in {out / 'truth.json'}")
        if as_json:
            summary = {"system": done.system.name, "format": fmt, "logs": logs,
                       "truth": str(out / "truth.json"), "seconds": round(seconds, 3)}  # fmt: skip
            typer.echo(json.dumps(summary, indent=2))

    _run(body, out, "simulate")


def _check_rule(rule: str, threshold: float) -> None:
    """``--threshold`` belongs to ``--rule paper``."""
    if rule == "sampled" and threshold != 0:
        raise UsageError("--threshold is for --rule paper: the sampled rule needs none")


def _ingest(
    logs: list[Path], system: str, profile: str | None, out: Path, executor: Any, as_json: bool
) -> tuple[Any, Any]:
    """Ingest ``logs`` into ``out`` with the default batches and a progress bar; the
    system and the ingest result."""
    from .jobs import run_ingest, system_and_profile

    model, prof = system_and_profile(system, profile)
    with _reporter(as_json) as reporter:
        return model, run_ingest(logs, model, prof, out, executor=executor, reporter=reporter)


@app.command()
def ingest(
    logs: LogsArg,
    out: OutOpt,
    system: SystemOpt = "quadrotor",
    profile: ProfileOpt = None,
    batch_mode: BatchModeOpt = "cumulative",
    batch_window: BatchWindowOpt = 3,
    max_samples: MaxSamplesOpt = 4000,
    seed: Annotated[int, typer.Option(help="Seed of the batch thinning.")] = 0,
    executor: ExecutorOpt = ExecutorKind.processes,
    jobs: JobsOpt = None,
    scheduler: SchedulerOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Read logs, align, differentiate, compute residuals and GP training batches.

    Example: reachaudit ingest data/sample/quadrotor/*.mcap --system quadrotor --out ingested/

    Writes OUT/<flight>/signals.parquet, OUT/<flight>/residuals.parquet,
    OUT/batches/batch_<k>.parquet and OUT/ingest.json. A log that cannot be read is
    listed with the reason and the others go on; the exit code is then 2.
    """

    from .jobs import run_ingest, system_and_profile
    from .pipeline.batches import BatchSettings

    def body() -> int:
        model, prof = system_and_profile(system, profile)
        batching = BatchSettings(batch_mode, batch_window, max_samples, seed)
        with _workers(executor, jobs, scheduler) as workers, _reporter(as_json) as reporter:
            result = run_ingest(logs, model, prof, out, batching, workers, reporter)
        for f in result.flights:
            rows = f.report["rows"]
            nwarn = len(f.report["warnings"])
            err.print(f"[green]ok[/] {f.log} -> {f.folder} ({rows} rows, {nwarn} warnings)")
        err.print(f"report: {out / 'ingest.json'}")
        if as_json:
            summary = {
                "ingested": [str(f.folder) for f in result.flights],
                "failures": result.failures,
                "report": str(out / "ingest.json"),
            }
            typer.echo(json.dumps(summary, indent=2))
        return 2 if result.failures else 0

    raise typer.Exit(_run(body, out, "ingest"))


@app.command()
def learn(
    logs: Annotated[
        list[Path], typer.Argument(help="Log files or ROS 2 bag folders, in flight order.")
    ],
    out: OutOpt,
    system: SystemOpt = "quadrotor",
    profile: ProfileOpt = None,
    m: Annotated[float, typer.Option(min=0.0, help="D(x) = mu +/- m sigma.")] = 2.0,
    batch_mode: BatchModeOpt = "cumulative",
    batch_window: BatchWindowOpt = 3,
    max_samples: MaxSamplesOpt = 4000,
    restarts: Annotated[int, typer.Option(min=0, help="Optimiser restarts per GP.")] = 2,
    seed: Annotated[int, typer.Option(help="Seed of thinning, k-means and restarts.")] = 0,
    fallback: Annotated[
        float | None,
        typer.Option(
            help="Use the prior D0 where the GP's latent sigma exceeds this fraction of "
            "sigma_f (it knows nothing there), e.g. 0.9; default: the paper's plain rule."
        ),
    ] = None,
    executor: ExecutorOpt = ExecutorKind.processes,
    jobs: JobsOpt = None,
    scheduler: SchedulerOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Fit GP disturbance models batch after batch and tabulate D(x) on the grid.

    Example: reachaudit learn data/sample/quadrotor/*.mcap --system quadrotor --out learned/

    Writes OUT/ingest/ (as reachaudit ingest), OUT/batch_<k>/gp.npz,
    OUT/batch_<k>/disturbance.npz and OUT/learn.json (hyperparameters, sample counts and
    the calibration of batch k on flight k + 1).
    """
    from .jobs import run_learn, system_and_profile
    from .pipeline.batches import BatchSettings
    from .pipeline.learn import LearnSettings

    def body() -> int:
        model, prof = system_and_profile(system, profile)
        batching = BatchSettings(batch_mode, batch_window, max_samples, seed)
        settings = LearnSettings(m, seed, restarts, fallback)
        with _workers(executor, jobs, scheduler) as workers, _reporter(as_json) as reporter:
            done = run_learn(logs, model, prof, out, batching, settings, workers, reporter)
        result = done.ingested
        for b in done.models:
            cal = b.report.get("calibration")
            text = ", ".join(
                f"{c}: {v['inside_m_sigma']:.0%} of {cal['flight']} inside mu +/- {m:g} sigma"
                for c, v in (cal or {}).get("channels", {}).items()
            )
            err.print(f"batch {b.index} ({len(b.report['flights'])} flights) {text}")
        err.print(f"report: {out / 'learn.json'}")
        if as_json:
            typer.echo(json.dumps({"learn": str(out / "learn.json"), "failures": result.failures}))
        return 2 if result.failures else 0

    raise typer.Exit(_run(body, out, "learn"))


@app.command()
def kernel(
    out: Annotated[Path, typer.Option("--out", "-o", help="The safe-set file (.npz).")],
    system: SystemOpt = "quadrotor",
    disturbance: Annotated[
        Path | None, typer.Option(help="A disturbance table (disturbance.npz): D = mu +/- m sigma.")
    ] = None,
    prior_scale: Annotated[
        float, typer.Option(min=0.0, help="Scale the width of the prior D0 about its centre.")
    ] = 1.0,
    grid: Annotated[
        GridShape | None,
        grid_option("Nodes per dimension, e.g. 61,61,41 (default: the system file's)."),
    ] = None,
    accuracy: Annotated[
        Accuracy, typer.Option(help="fast (ENO2 + RK2) or accurate (WENO5 + RK3).")
    ] = Accuracy.accurate,
    tol: Annotated[float, typer.Option(help="Convergence: max |dV| per 0.1 s of tau.")] = 1e-4,
    dtype: Annotated[Precision, typer.Option(help="Floating-point precision.")] = Precision.float64,
    period: Annotated[
        float | None,
        typer.Option(
            min=0.0,
            help="Control period [s] of the sampled-data kernel the supervisors decide with "
            "(default: the system's command rate; 0: none).",
        ),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="JSON summary on stdout.")] = False,
) -> None:
    """Compute a discriminating kernel (HJI safe set) and write the safe-set file, with the
    sampled-data kernel for the system's control period.

    Example: reachaudit kernel --system quadrotor --grid 41,41,31 --out omega0.npz
    """
    from .jobs import KernelSettings, run_kernel

    def body() -> None:
        settings = KernelSettings(grid, accuracy, tol, dtype, period, disturbance, prior_scale)
        with _solve_bar(f"kernel {system}", tol) as progress:
            done = run_kernel(system, out, settings, progress, err.status)
        sol, safe = done.solution, done.safe
        state = "converged" if sol.converged else "[yellow]NOT converged[/]"
        err.print(f"{state} after {sol.iterations} steps (tau {sol.tau:.2f} s, residual "
                  f"{sol.residual:.2e}) in {sol.seconds:.1f} s; kernel volume "
                  f"{safe.volume_fraction:.3f} of the grid; wrote {out}")  # fmt: skip
        if done.sampled is not None:
            info = safe.meta["sampled"]
            err.print(
                f"sampled-data kernel for a {done.sampled.period:.4g} s control period: volume "
                f"{info['volume_fraction']:.3f} of the grid (the eroded margin left out "
                f"{info['eroded_fraction']:.1%} of the kernel, the one-period game "
                f"{info['lowered_fraction']:.2%} more) in {info['seconds']:.1f} s"
            )
        if as_json:
            typer.echo(json.dumps(done.summary(out), indent=2))

    _run(body)


@contextmanager
def _solve_bar(label: str, tol: float) -> Iterator[Any]:
    """A progress bar that fills as log10(residual) falls from 1 towards log10(tol);
    yields the solver's progress callback."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (TextColumn("[progress.description]{task.description}"), BarColumn(),
               TextColumn("{task.fields[status]}"), TimeElapsedColumn())  # fmt: skip
    scale = np.log10(max(tol, 1e-300))
    with Progress(*columns, console=err) as bar:
        task = bar.add_task(label, total=1.0, status="")

        def progress(tau: float, residual: float, iterations: int) -> None:
            done = (1 - np.log10(max(residual, tol))) / (1 - scale) if residual > 0 else 1
            status = f"tau {tau:5.2f} s  residual {residual:.2e}  steps {iterations}"
            bar.update(task, completed=min(max(done, 0.0), 1.0), status=status)

        yield progress


@app.command()
def replay(
    logs: LogsArg,
    safe_set: Annotated[Path, typer.Option("--safe-set", help="A safe-set file (.npz).")],
    out: OutOpt,
    system: SystemOpt = "quadrotor",
    supervisor: Annotated[
        SupervisorChoice, typer.Option(help="Which supervisors replay the flights.")
    ] = SupervisorChoice.both,
    plant: Annotated[
        PlantKind,
        typer.Option(
            help="What moves the counterfactual state: learned (GP mean + the flight's "
            "innovation; without a model the recorded residual), learned-mean, recorded or "
            "truth."
        ),
    ] = PlantKind.learned,
    plant_model: Annotated[
        Path | None,
        typer.Option(
            help="The learned plant's disturbance table (its GP mean; default: --disturbance's)."
        ),
    ] = None,
    disturbance: Annotated[
        Path | None,
        typer.Option(help="D(x) of the safe set, for the validated supervisor (default: prior)."),
    ] = None,
    truth: Annotated[
        Path | None,
        typer.Option(
            help="truth.json of simulated logs (default: beside each log); --plant truth."
        ),
    ] = None,
    desired: Annotated[
        Desired, typer.Option(help="controller (re-run on the new state) or recorded (commands).")
    ] = Desired.controller,
    policy: Annotated[
        Path | None,
        typer.Option(
            help="A learned PGSD policy (paper fig1's policies/*.json) as the desired "
            "controller, in place of the task controller."
        ),
    ] = None,
    rule: RuleOpt = Rule.sampled,
    threshold: ThresholdOpt = 0.0,
    profile: ProfileOpt = None,
    seed: Annotated[int, typer.Option(help="Seed of the replay's noise.")] = 0,
    executor: ExecutorOpt = ExecutorKind.processes,
    jobs: JobsOpt = None,
    scheduler: SchedulerOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Replay flights counterfactually under the standard and online-validated supervisors.

    Example: reachaudit replay data/sample/quadrotor/*.mcap --system quadrotor
    --safe-set omega0.npz --plant truth --out replay/
    """
    from .counterfactuals import ReplayInputs, ReplaySettings, run_replay
    from .replay.batch import unsafe
    from .replay.supervisors import SUPERVISORS

    def body() -> int:
        _check_rule(rule, threshold)
        kinds = SUPERVISORS if supervisor == "both" else (str(supervisor),)
        settings = ReplaySettings(kinds, str(plant), str(desired), str(rule), threshold, seed)
        inputs = ReplayInputs(safe_set, disturbance, plant_model, truth, policy)
        inputs.check(settings)
        with _workers(executor, jobs, scheduler) as workers:
            sys_model, result = _ingest(logs, system, profile, out / "ingest", workers, as_json)
            with _reporter(as_json) as reporter:
                doc = run_replay(sys_model, result, out, inputs, settings, workers, reporter,
                                 status=err.status)  # fmt: skip
        findings = unsafe(doc)
        for fail in doc["failures"]:
            err.print(f"[red]failed[/] {escape(fail['flight'])}: {escape(fail['error'])}")
        for fid, per in doc["flights"].items():
            line = "  ".join(
                f"{k}: {m['violations']} violations, {m['collisions']} collisions"
                for k, m in per.items()
            )
            err.print(f"{escape(fid)}  {line}")
            for kind, m in per.items():
                for e in m["events"] if kind != "recorded" else []:
                    err.print(f"  {kind} {e['kind']} at {e['t']:.2f} s: {e['cause']}: "
                              f"{escape(e['detail'])}")  # fmt: skip
        err.print(f"wrote {out / 'replay.json'} (plant {doc.get('plant', plant)})")
        if as_json:
            typer.echo(json.dumps({"replay": str(out / "replay.json"), "unsafe": findings,
                                   "failures": doc["failures"] + result.failures}))  # fmt: skip
        if findings:
            return 1
        return 2 if result.failures or doc["failures"] else 0

    raise typer.Exit(_run(body, out, "replay"))


@app.command()
def paper(
    figure: Annotated[
        str, typer.Argument(help="fig1 (cart-pole PGSD), fig3, fig4 (one experiment: both), fig5.")
    ],
    out: OutOpt,
    grid: Annotated[
        GridShape | None, grid_option("Kernel grid (default 41^3; cart-pole: 21^4).")
    ] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of the flights (fig1: the first).")] = None,
    seeds: Annotated[int, typer.Option(min=1, help="fig1: number of seeds.")] = 5,
    duration: Annotated[
        float | None, typer.Option(min=5.0, help="Flight length in s (default 60; fig1: 100).")
    ] = None,
    rule: RuleOpt = Rule.sampled,
    threshold: ThresholdOpt = 0.0,
    alpha: Annotated[float, typer.Option(min=0.0, help="fig1: PGSD step size.")] = 0.003,
    horizon: Annotated[int, typer.Option(min=1, help="fig1: PGSD horizon in control ticks.")] = 50,
) -> None:
    """Re-run the paper's experiments, simulated end to end: the cart-pole learning of
    section V-A (fig1) and the quadrotor flights of V-B (fig3-fig5).

    Example: reachaudit paper fig5 --out paper/
    """
    from .jobs import PaperSettings, run_paper

    def body() -> int:
        _check_rule(rule, threshold)
        settings = PaperSettings(grid, seed, seeds, duration, rule, threshold, alpha, horizon)
        start = time.perf_counter()
        with err.status(f"paper {figure}: flights, GPs and kernels"):
            files = run_paper(figure, out, settings)
        err.print(f"paper {figure} in {time.perf_counter() - start:.0f} s: "
                  + ", ".join(str(f) for f in files))  # fmt: skip
        return 0

    raise typer.Exit(_run(body, out, "paper"))


def _audit(
    logs: list[Path],
    system: str,
    profile: str | None,
    out: Path,
    settings: Any,
    executor: Any,
    as_json: bool = False,
) -> tuple[Any, dict[str, Path]]:
    """Run one audit on ``executor`` with a progress bar per stage; write its reports."""
    from .audit import run_audit
    from .jobs import system_and_profile
    from .reports.audit_report import write_reports

    sys_model, prof = system_and_profile(system, profile)
    start = time.perf_counter()
    with _reporter(as_json) as reporter:
        result = run_audit(logs, sys_model, prof, out, settings, reporter, executor)
        files = write_reports(result, executor, reporter)
    for fail in result.failures:
        where = str(fail.get("log", fail.get("flight")))
        err.print(f"[red]failed[/] {escape(where)}: {escape(fail['error'])}")
    colour = {"PASS": "green", "WARN": "yellow", "FAIL": "red"}
    for f in result.flights:
        cells = "  ".join(f"{k} [{colour[v]}]{v}[/]" for k, v in f.verdicts.items())
        err.print(f"{f.flight_id} (Omega_{f.omega})  {cells}")
    built, reused = result.manifest["cache"]["built"], result.manifest["cache"]["reused"]
    err.print(f"audit in {time.perf_counter() - start:.0f} s (computed {built}, reused {reused}); "
              f"report: {files['html']}, {files['pdf']}")  # fmt: skip
    return result, files


@app.command()
def audit(
    logs: LogsArg,
    out: OutOpt,
    system: SystemOpt = "quadrotor",
    profile: ProfileOpt = None,
    grid: Annotated[
        GridShape | None, grid_option("Kernel grid (default: the system file's).")
    ] = None,
    accuracy: Annotated[Accuracy, typer.Option(help="Kernels: fast or accurate.")] = Accuracy.fast,
    desired: Annotated[
        Desired, typer.Option(help="controller (re-run on the new state) or recorded (commands).")
    ] = Desired.controller,
    rule: RuleOpt = Rule.sampled,
    threshold: ThresholdOpt = 0.0,
    seed: Annotated[int, typer.Option(help="Seed of batching, GP fits and replay noise.")] = 0,
    executor: ExecutorOpt = ExecutorKind.processes,
    jobs: JobsOpt = None,
    scheduler: SchedulerOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """The main job: ingest, learn, kernels and counterfactual replays, then the reports.

    Example: reachaudit audit data/sample/quadrotor/*.mcap --system quadrotor --out audit/
    """
    from .audit import AuditSettings

    def body() -> int:
        _check_rule(rule, threshold)
        settings = AuditSettings(accuracy=accuracy, grid=grid, seed=seed, desired=desired,
                                 rule=rule, threshold=threshold)  # fmt: skip
        with _workers(executor, jobs, scheduler) as workers:
            result, files = _audit(logs, system, profile, out, settings, workers, as_json)
        if as_json:
            typer.echo(
                json.dumps({k: str(v) for k, v in files.items()} | {"unsafe": result.unsafe})
            )
        if result.unsafe:
            return 1
        return 2 if result.failures else 0

    raise typer.Exit(_run(body, out, "audit"))


@app.command()
def demo(
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder.")] = Path(
        "reachaudit-demo"
    ),
    executor: ExecutorOpt = ExecutorKind.processes,
    jobs: JobsOpt = None,
) -> None:
    """Audit and gap-diagnose the bundled sample logs (3 quadrotor flights, 3 cart-pole
    runs), and audit the paper's experiment 2 (2 quadrotor flights under a prior ten times
    too small: the standard supervisor collides, the validated one does not).

    Example: reachaudit demo --out reachaudit-demo
    """
    from . import data
    from .audit import AuditSettings

    cases = (("quadrotor", "quadrotor", "*.mcap", True), ("cartpole", "cartpole", "*.bag", True),
             ("quadrotor:experiment2", "quadrotor_experiment2", "*.mcap", False))  # fmt: skip

    def body() -> int:
        from .core.runs import set_aside

        sample = Path(data.__file__).parent / "sample"
        for _, folder, _, _ in cases:
            if (out / folder).is_dir():
                set_aside(out / folder)
        for system, folder, pattern, gap in cases:
            logs = sorted((sample / folder).glob(pattern))
            if not logs:
                raise UsageError(f"no sample logs in {sample / folder}: reinstall reachaudit")
            with _workers(executor, jobs, None) as workers:
                result, _ = _audit(logs, system, None, out / folder, AuditSettings(), workers)
                if gap:
                    from .diagnosis import run_gap

                    with _reporter(False) as reporter:
                        diag = run_gap(result.system, out / folder / "ingest", out / folder,
                                       executor=workers, reporter=reporter)  # fmt: skip
                    err.print(f"gap: {diag.doc['verdict']}")
        err.print(
            "demo reports: "
            + ", ".join(str(out / folder / "report.html") for _, folder, _, _ in cases)
            + " (report.pdf beside each; gap.html and gap.pdf beside the first two)"
        )
        return 0

    raise typer.Exit(_run(body, out, "demo"))


@app.command()
def gap(
    logs: LogsArg,
    out: OutOpt,
    system: SystemOpt = "quadrotor",
    profile: ProfileOpt = None,
    safety: Annotated[
        bool, typer.Option(help="Compare D(x) and the kernel with and without the effects.")
    ] = True,
    executor: ExecutorOpt = ExecutorKind.processes,
    jobs: JobsOpt = None,
    scheduler: SchedulerOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Diagnose the sim-to-real gap: where the nominal model fails and which effect explains it.

    Example: reachaudit gap data/sample/quadrotor/*.mcap --system quadrotor --out gap/

    `reachaudit gap validate --help`: the diagnosis judged on simulated flights.
    """

    from .diagnosis import GapSettings, run_gap

    def body() -> int:
        with _workers(executor, jobs, scheduler) as workers:
            sys_model, result = _ingest(logs, system, profile, out / "ingest", workers, as_json)
            if not result.flights:
                raise UsageError("no log could be read")
            with _reporter(as_json) as reporter:
                diag = run_gap(sys_model, out / "ingest", out, GapSettings(safety), workers,
                               reporter)  # fmt: skip
        err.print(diag.doc["verdict"])
        err.print(f"wrote {', '.join(map(str, diag.files))}")
        for fail in result.failures:
            err.print(f"[red]failed[/] {escape(fail['log'])}: {escape(fail['error'])}")
        if as_json:
            typer.echo(json.dumps({"gap": str(out / "gap.json"), "selected": diag.doc["selected"],
                                   "verdict": diag.doc["verdict"]}))  # fmt: skip
        if diag.alarm:
            return 1
        return 2 if result.failures else 0

    raise typer.Exit(_run(body, out, "gap"))


@app.command("gap-validate", hidden=True)
def gap_validate(
    out: OutOpt,
    system: SystemOpt = "quadrotor",
    seeds: Annotated[int, typer.Option(min=1, help="Seeds per case.")] = 5,
    flights: Annotated[int, typer.Option(min=1, help="Flights per run.")] = 3,
    duration: Annotated[float, typer.Option(min=5.0, help="Flight length in s.")] = 30.0,
    case: Annotated[
        list[str] | None,
        typer.Option(help="Only these cases (an effect, none, pair, outside_library)."),
    ] = None,
    executor: ExecutorOpt = ExecutorKind.processes,
    jobs: JobsOpt = None,
    scheduler: SchedulerOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Judge the gap diagnosis on simulated flights whose truth is known.

    Each effect of the library withheld from the model (and none, a pair,
    one outside the library): per seed, simulated flights ingested and
    diagnosed; the confusion table, false alarms per channel and parameter
    errors in DIR/validation.json and DIR/validation.html.

    Example: reachaudit gap validate --system cartpole --seeds 20 --out validation/
    """
    from .gap_validate import run_gap_validation
    from .systems import load_system

    def body() -> int:
        with _workers(executor, jobs, scheduler) as workers, _reporter(as_json) as reporter:
            doc = run_gap_validation(load_system(system), out, seeds, flights, duration, case,
                                     workers, reporter)  # fmt: skip
        for name, rate in doc["correct_fraction"].items():
            err.print(f"{name:20s} {100 * rate:5.0f}% right  {doc['confusion'][name]}")
        err.print(f"wrote {out / 'validation.json'}, {out / 'validation.html'}")
        return 0

    raise typer.Exit(_run(body, out, "gap validate"))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
