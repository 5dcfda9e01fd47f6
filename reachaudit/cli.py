"""The ``reachaudit`` command line (CLI.md): thin commands over the library.

Progress goes to stderr, results to files, and with ``--json`` a summary to stdout.
Exit codes: 0 done and nothing unsafe, 1 done with a safety finding (and nothing else),
2 bad usage, bad config or unreadable input, 3 an internal error (a bug: one line, the
traceback with ``--debug``), 130 interrupted.
"""

from __future__ import annotations

import json
import os
import sys
import time
import traceback
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from typer.core import TyperGroup
from typer.exceptions import TyperException

from . import __version__
from . import options as opt
from .core.errors import ReachauditError, UsageError
from .core.executors import open_executor
from .core.progress import reporter_for, warnings_to

# BLAS single-threaded here as in every worker, before numpy loads it. An OpenBLAS that
# starts with several threads gives GP fits that differ in the last bits from a worker's,
# even when capped to one thread around each task (measured on the demo: serial and worker
# runs then differed in W's volume in the fifth digit); the GP's matrices are too small to
# gain from threads. A user's own setting is kept.
for _name in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

# soft wrap: a long line is left to the terminal to wrap, never broken by a newline inside
# a path that a user copies (or a script greps)
err = Console(stderr=True, soft_wrap=True)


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


warnings_to(err)


#: Whether this invocation asked for ``--debug`` (for code that has no click context).
_DEBUG = {"on": False}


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


def _interrupted(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _terminate_as_interrupt() -> None:
    """SIGTERM (a scheduler's stop, ``kill``) ends a run as Ctrl-C does: workers stopped,
    nothing half-written left looking current, exit 130."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _interrupted)


def _adaptation(validation: str, alpha: float) -> Any:
    """The validated supervisor's adaptive validation (None: the paper's rule)."""
    if validation == "paper":
        return None
    from .replay.supervisors import Adaptation

    return Adaptation(alpha=alpha)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"reachaudit {__version__}")
        raise typer.Exit(0)


@app.callback()
def main(
    ctx: typer.Context,
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")
    ] = False,
    config: opt.ConfigOpt = None,
    debug: opt.DebugOpt = False,
) -> None:
    """reachaudit: was this flight safe, would it have been under a learned supervisor?"""
    ctx.meta["debug"] = ctx.meta.get("debug", False) or debug
    _DEBUG["on"] = bool(ctx.meta["debug"])
    _terminate_as_interrupt()
    if config is not None:
        doc = opt.load_config(config)
        opt.check_config(doc, ctx.command.commands, config)
        ctx.default_map = doc


def _run(
    fn: Any, out: Path | None = None, command: str = "", inputs: list[Path] | None = None
) -> int:
    """Run a command body and return its exit code; with ``out``, as the one run of
    ``command`` on ``inputs`` that owns that output folder
    (:func:`reachaudit.core.runs.run_folder`)."""
    from .core.executors import take_bugs

    take_bugs()
    try:
        if out is None:
            return _after_bugs(int(fn() or 0))
        from .core.runs import run_folder

        with run_folder(out, command, inputs or []) as outcome:
            outcome["exit_code"] = _after_bugs(int(fn() or 0))
        return outcome["exit_code"]
    except ReachauditError:
        if _after_bugs(0) == 3:  # a stage failed for want of a task that failed by a bug
            raise typer.Exit(3) from None
        raise


def _after_bugs(code: int) -> int:
    """``code``, or exit 3 when a task of the run failed by a bug (its traceback shown
    under ``--debug``); the other tasks' results are written as usual."""
    from .core.executors import take_bugs

    bugs = take_bugs()
    if not bugs:
        return code
    debug = _DEBUG["on"] or os.environ.get("REACHAUDIT_DEBUG", "") not in ("", "0")
    for stage, label, bug in bugs:
        if debug:
            err.print(escape(bug.trace))
        err.print(f"[red]internal error[/] in {stage} of {escape(label)}: {escape(str(bug))}")
    err.print(f"{len(bugs)} task(s) failed by a bug in reachaudit, not by their input"
              + ("" if debug else ": rerun with --debug for the tracebacks"))  # fmt: skip
    return 3


@contextmanager
def _engine(kind: str, jobs: int | None, scheduler: str | None, as_json: bool) -> Iterator[Any]:
    """The executor of a batch command and its progress reporter, both closed at the end."""
    with open_executor(kind, jobs, scheduler) as workers, reporter_for(as_json, err) as reporter:
        yield workers, reporter


@app.command()
def simulate(
    out: opt.SimOutOpt,
    system: opt.SystemOpt = "quadrotor",
    flights: Annotated[int, typer.Option(min=1, help="Number of flights.")] = 1,
    duration: opt.SimDurationOpt = None,
    effect: opt.EffectOpt = None,
    effects_from: opt.EffectsFromOpt = None,
    fmt: opt.FormatOpt = "mcap",
    seed: Annotated[int, typer.Option(help="Campaign seed; the same seed, the same logs.")] = 0,
    noise: Annotated[bool, typer.Option(help="Turbulence and estimation noise.")] = True,
    mocap_latency: opt.MocapLatencyOpt = None,
    bag_compression: opt.BagCompressionOpt = "lz4",
    as_json: opt.SummaryOpt = False,
) -> None:
    """Simulate flights of the true plant and write them as logs.

    Example: reachaudit simulate --system quadrotor --flights 3 --effect ground_effect=0.4
    --effect linear_drag=0.3 --format mcap --seed 7 --out logs/
    """
    from .jobs import SimulateSettings, run_simulate
    from .options import parse_effects

    def body() -> None:
        settings = SimulateSettings(flights, duration, parse_effects(effect or [], effects_from),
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
    logs: list[Path], system: str, profile: str | None, out: Path, executor: Any, reporter: Any
) -> tuple[Any, Any]:
    """Ingest ``logs`` into ``out`` with the default batches; the system and the result."""
    from .jobs import system_and_profile
    from .pipeline.ingest import ingest_logs

    model, prof = system_and_profile(system, profile)
    return model, ingest_logs(logs, model, prof, out, executor=executor, reporter=reporter)


@app.command()
def ingest(
    logs: opt.LogsArg,
    out: opt.OutOpt,
    system: opt.LogSystemOpt = None,
    profile: opt.ProfileOpt = None,
    batch_mode: opt.BatchModeOpt = "cumulative",
    batch_window: opt.BatchWindowOpt = 3,
    max_samples: opt.MaxSamplesOpt = 4000,
    seed: Annotated[int, typer.Option(help="Seed of the batch thinning.")] = 0,
    executor: opt.ExecutorOpt = opt.ExecutorKind.processes,
    jobs: opt.JobsOpt = None,
    scheduler: opt.SchedulerOpt = None,
    as_json: opt.JsonOpt = False,
) -> None:
    """Read logs, align, differentiate, compute residuals and GP training batches.

    Example: reachaudit ingest data/sample/quadrotor/*.mcap --system quadrotor --out ingested/

    Writes OUT/<flight>/signals.parquet, OUT/<flight>/residuals.parquet,
    OUT/batches/batch_<k>.parquet and OUT/ingest.json. A log that cannot be read is
    listed with the reason and the others go on; the exit code is then 2.
    """
    from .jobs import named_system, system_and_profile
    from .pipeline.batches import BatchSettings
    from .pipeline.ingest import ingest_logs

    def body() -> int:
        model, prof = system_and_profile(named_system(system, profile, logs), profile)
        batching = BatchSettings(batch_mode, batch_window, max_samples, seed)
        with _engine(executor, jobs, scheduler, as_json) as (workers, reporter):
            result = ingest_logs(logs, model, prof, out, batching, workers, reporter=reporter)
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

    raise typer.Exit(_run(body, out, "ingest", logs))


@app.command()
def identify(
    logs: opt.LogsArg,
    out: opt.OutOpt,
    system: opt.SystemOpt = "quadrotor_thrust",
    profile: opt.ProfileOpt = None,
    executor: opt.ExecutorOpt = opt.ExecutorKind.processes,
    jobs: opt.JobsOpt = None,
    scheduler: opt.SchedulerOpt = None,
    as_json: opt.JsonOpt = False,
) -> None:
    """Fit the nominal parameters a system file marks as identifiable to the logs.

    Example: reachaudit identify flight.ulg --profile px4-thrust --out id/

    Least squares on the residual equations (quadrotor_thrust: hover thrust, motor lag,
    drag), 95% intervals widened for the samples' correlation. Writes OUT/identify.json
    (values, intervals, fit quality, warnings), OUT/<system>.toml (the system file with
    the values, for --system of every other command) and OUT/ingest/. A parameter at its
    bound or that the flights do not excite is kept at its nominal value.
    """
    from .jobs import run_identify, system_and_profile

    def body() -> int:
        model, prof = system_and_profile(system, profile)
        with _engine(executor, jobs, scheduler, as_json) as (workers, reporter):
            result = run_identify(logs, model, prof, out, workers, reporter)
        fit = result.fit
        for name, v in fit.parameters.items():
            if v["identified"]:
                lo, hi = v["ci95"]
                err.print(f"{name} = {v['value']:.5g}  95% [{lo:.4g}, {hi:.4g}]  "
                          f"(nominal {v['nominal']:.4g})")  # fmt: skip
            else:
                err.print(f"{name} = {v['value']:.5g}  kept at the nominal (see the warnings)")
        for row, q in fit.quality["rows"].items():
            err.print(f"{row}: RMS {q['rms_nominal']:.4g} -> {q['rms_identified']:.4g} "
                      f"({fit.quality['samples']} samples, "
                      f"{fit.quality['effective_samples']:g} effective)")  # fmt: skip
        for w in fit.warnings:
            err.print(f"[yellow]warning:[/] {escape(w)}")
        err.print(f"system file: {result.system_file}\nreport: {result.report}")
        if as_json:
            typer.echo(json.dumps({"report": str(result.report),
                                   "system_file": str(result.system_file),
                                   **fit.as_dict()}, indent=2))  # fmt: skip
        return 2 if result.ingested.failures else 0

    raise typer.Exit(_run(body, out, "identify", logs))


@app.command()
def learn(
    logs: opt.OrderedLogsArg,
    out: opt.OutOpt,
    system: opt.LogSystemOpt = None,
    profile: opt.ProfileOpt = None,
    m: Annotated[float, typer.Option(min=0.0, help="D(x) = mu +/- m sigma.")] = 2.0,
    batch_mode: opt.BatchModeOpt = "cumulative",
    batch_window: opt.BatchWindowOpt = 3,
    max_samples: opt.MaxSamplesOpt = 4000,
    restarts: Annotated[int, typer.Option(min=0, help="Optimiser restarts per GP.")] = 2,
    seed: Annotated[int, typer.Option(help="Seed of thinning, k-means and restarts.")] = 0,
    fallback: opt.FallbackOpt = None,
    warm_start: opt.WarmStartOpt = True,
    coverage: opt.CoverageOpt = 0.95,
    bound: opt.MultiplierOpt = opt.Bound.fixed,
    executor: opt.ExecutorOpt = opt.ExecutorKind.processes,
    jobs: opt.JobsOpt = None,
    scheduler: opt.SchedulerOpt = None,
    as_json: opt.JsonOpt = False,
) -> None:
    """Fit GP disturbance models batch after batch and tabulate D(x) on the grid.

    Example: reachaudit learn data/sample/quadrotor/*.mcap --system quadrotor --out learned/

    Writes OUT/ingest/ (as reachaudit ingest), OUT/batch_<k>/gp.npz,
    OUT/batch_<k>/disturbance.npz and OUT/learn.json (hyperparameters, sample counts, the
    calibration of batch k on flight k + 1, and its conformal calibration on every flight
    after it: multipliers, coverage with its interval, whole-flight probability).
    """
    from .jobs import named_system, run_learn, system_and_profile
    from .pipeline.batches import BatchSettings
    from .pipeline.learn import LearnSettings
    from .reports.headlines import calibration_line

    def body() -> int:
        model, prof = system_and_profile(named_system(system, profile, logs), profile)
        batching = BatchSettings(batch_mode, batch_window, max_samples, seed)
        settings = LearnSettings(m, seed, restarts, fallback, warm_start, coverage, bound.value)
        with _engine(executor, jobs, scheduler, as_json) as (workers, reporter):
            done = run_learn(logs, model, prof, out, batching, settings, workers, reporter)
        result = done.ingested
        for b in done.models:
            err.print(f"batch {b.index} ({len(b.report['flights'])} flights): "
                      f"{escape(calibration_line(b.report))}")  # fmt: skip
        err.print(f"report: {out / 'learn.json'}")
        if as_json:
            typer.echo(json.dumps({
                "learn": str(out / "learn.json"), "failures": result.failures,
                "batches": [{"batch": b.index, "bound": b.report.get("bound"),
                             "multipliers": b.report.get("multipliers"),
                             "conformal": b.report.get("conformal")} for b in done.models],
            }, indent=2))  # fmt: skip
        return 2 if result.failures else 0

    raise typer.Exit(_run(body, out, "learn", logs))


@app.command()
def kernel(
    out: opt.SafeSetOutOpt,
    system: opt.SystemOpt = "quadrotor",
    disturbance: opt.TableOpt = None,
    prior_scale: opt.PriorScaleOpt = 1.0,
    grid: opt.KernelGridOpt = None,
    accuracy: opt.AccuracyOpt = opt.Accuracy.accurate,
    tol: Annotated[float, typer.Option(help="Convergence: max |dV| per 0.1 s of tau.")] = 1e-4,
    dtype: Annotated[
        opt.Precision, typer.Option(help="Floating-point precision.")
    ] = opt.Precision.float64,
    period: opt.PeriodOpt = None,
    keep_unusable: Annotated[
        bool,
        typer.Option(
            help="Write a safe set whose V or W is empty or unconverged (for a "
            "look: replay and audit refuse it) instead of exiting 2."
        ),
    ] = False,
    as_json: opt.JsonOpt = False,
) -> None:
    """Compute a discriminating kernel (HJI safe set) and write the safe-set file, with the
    sampled-data kernel for the system's control period. Exits 2, writing nothing, when V
    or W comes out empty or unconverged (the message says why and what to change).

    Example: reachaudit kernel --system quadrotor --grid 41,41,31 --out omega0.npz
    """
    from .core.progress import solver_bar, solver_lines
    from .jobs import KernelSettings, run_kernel

    def body() -> None:
        settings = KernelSettings(
            grid, accuracy, tol, dtype, period, disturbance, prior_scale, keep_unusable
        )
        label = f"kernel {system}"
        with solver_lines(label) if as_json else solver_bar(label, tol, err) as progress:
            done = run_kernel(system, out, settings, progress, err.status)
        sol, safe = done.solution, done.safe
        state = "converged" if sol.converged else "[yellow]NOT converged[/]"
        err.print(f"{state} after {sol.iterations} steps (tau {sol.tau:.2f} s, residual "
                  f"{sol.residual:.2e}) in {sol.seconds:.1f} s; kernel volume "
                  f"{safe.volume_fraction:.3f} of the grid; wrote {out}")  # fmt: skip
        if done.sampled is not None:
            info = safe.meta["sampled"]
            state = (
                ""
                if info["converged"]
                else f"[yellow]NOT converged[/] in {info['periods']} periods: "
            )
            err.print(
                f"{state}sampled-data kernel for a {done.sampled.period:.4g} s control period: "
                f"volume {info['volume_fraction']:.3f} of the grid (the eroded margin left out "
                f"{info['eroded_fraction']:.1%} of the kernel, the one-period game "
                f"{info['lowered_fraction']:.2%} more) in {info['seconds']:.1f} s"
            )
        if done.problem is not None:
            err.print(f"[yellow]warning:[/] kept although {escape(done.problem)}")
        if as_json:
            typer.echo(json.dumps(done.summary(out), indent=2))

    _run(body)


@app.command()
def replay(
    logs: opt.LogsArg,
    safe_set: opt.SafeSetOpt,
    out: opt.OutOpt,
    system: opt.LogSystemOpt = None,
    supervisor: opt.SupervisorOpt = opt.SupervisorChoice.both,
    plant: opt.PlantOpt = opt.PlantKind.learned,
    plant_model: opt.PlantModelOpt = None,
    disturbance: opt.BoundOpt = None,
    truth: opt.TruthOpt = None,
    desired: opt.DesiredOpt = opt.Desired.controller,
    policy: opt.PolicyOpt = None,
    rule: opt.RuleOpt = opt.Rule.sampled,
    threshold: opt.ThresholdOpt = 0.0,
    validation: opt.ValidationOpt = opt.Validation.paper,
    alpha: opt.AlphaOpt = 0.05,
    profile: opt.ProfileOpt = None,
    seed: Annotated[int, typer.Option(help="Seed of the replay's noise.")] = 0,
    executor: opt.ExecutorOpt = opt.ExecutorKind.processes,
    jobs: opt.JobsOpt = None,
    scheduler: opt.SchedulerOpt = None,
    as_json: opt.JsonOpt = False,
) -> None:
    """Replay flights counterfactually under the standard and online-validated supervisors.

    Example: reachaudit replay data/sample/quadrotor/*.mcap --system quadrotor
    --safe-set omega0.npz --plant truth --out replay/
    """
    from .counterfactuals import ReplayInputs, ReplaySettings, run_replay
    from .jobs import named_system
    from .replay.batch import SupervisionSettings, unsafe
    from .replay.supervisors import SUPERVISORS

    def body() -> int:
        _check_rule(rule, threshold)
        kinds = SUPERVISORS if supervisor == "both" else (str(supervisor),)
        supervision = SupervisionSettings(kinds, str(desired), seed, str(rule), threshold,
                                          _adaptation(validation, alpha))  # fmt: skip
        settings = ReplaySettings(str(plant), supervision)
        inputs = ReplayInputs(safe_set, disturbance, plant_model, truth, policy)
        inputs.check(settings)
        with _engine(executor, jobs, scheduler, as_json) as (workers, reporter):
            name = named_system(system, profile, logs)
            sys_model, result = _ingest(logs, name, profile, out / "ingest", workers, reporter)
            doc = run_replay(sys_model, result, out, inputs, settings, workers, reporter,
                             status=err.status)  # fmt: skip
        findings = unsafe(doc)
        _print_replay(doc)
        err.print(f"wrote {out / 'replay.json'} (plant {doc.get('plant', plant)})")
        if as_json:
            typer.echo(json.dumps({"replay": str(out / "replay.json"), "unsafe": findings,
                                   "failures": doc["failures"] + result.failures}))  # fmt: skip
        if findings:
            return 1
        return 2 if result.failures or doc["failures"] else 0

    raise typer.Exit(_run(body, out, "replay", logs))


def _print_replay(doc: dict[str, Any]) -> None:
    """Per flight and supervisor: violations, collisions and each exit with its cause."""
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


@app.command()
def paper(
    figure: opt.FigureArg,
    out: opt.OutOpt,
    grid: opt.PaperGridOpt = None,
    seed: Annotated[int | None, typer.Option(help="Seed of the flights (fig1: the first).")] = None,
    seeds: Annotated[int, typer.Option(min=1, help="fig1: number of seeds.")] = 5,
    duration: opt.PaperDurationOpt = None,
    rule: opt.RuleOpt = opt.Rule.sampled,
    threshold: opt.ThresholdOpt = 0.0,
    alpha: Annotated[float, typer.Option(min=0.0, help="fig1: PGSD step size.")] = 0.003,
    horizon: Annotated[int, typer.Option(min=1, help="fig1: PGSD horizon in control ticks.")] = 50,
    as_json: opt.SummaryOpt = False,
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
        if as_json:
            found = [Path(f) for f in files if str(f).endswith(".json")]
            doc = json.loads(found[0].read_text()) if found else {}
            typer.echo(json.dumps({"figure": str(figure), "files": [str(f) for f in files],
                                   "results": doc}, indent=2))  # fmt: skip
        return 0

    raise typer.Exit(_run(body, out, "paper"))


def _audit(
    logs: list[Path],
    system: str,
    profile: str | None,
    out: Path,
    settings: Any,
    executor: Any,
    reporter: Any,
    reports: bool = True,
) -> tuple[Any, dict[str, Path]]:
    """Run one audit on ``executor``, each stage heard by ``reporter``; write its reports
    (``reports`` False: summary.json and junit.xml only)."""
    from .audit import run_audit
    from .jobs import system_and_profile
    from .reports.audit_report import write_reports, write_summary

    sys_model, prof = system_and_profile(system, profile)
    start = time.perf_counter()
    result = run_audit(logs, sys_model, prof, out, settings, reporter, executor)
    if reports:
        files = write_reports(result, executor, reporter)
    else:
        files = dict(zip(("summary", "junit"), write_summary(result, out), strict=True))
    for fail in result.failures:
        where = str(fail.get("log", fail.get("flight")))
        err.print(f"[red]failed[/] {escape(where)}: {escape(fail['error'])}")
    colour = {"PASS": "green", "WARN": "yellow", "FAIL": "red"}
    for f in result.flights:
        cells = "  ".join(f"{k} [{colour[v]}]{v}[/]" for k, v in f.verdicts.items())
        err.print(f"{f.flight_id} (Omega_{f.omega})  {cells}")
    for u in result.unaudited:
        err.print(f"[yellow]not audited[/] {escape(u.flight_id)}: {escape(u.reason)}; "
                  f"as logged: {u.verdict} ({escape(u.verdict_reason)})")  # fmt: skip
    built, reused = result.manifest["cache"]["built"], result.manifest["cache"]["reused"]
    written = (f"report: {files['html']}, {files['pdf']}" if reports
               else f"no reports (--no-reports): {files['summary']}, {files['junit']}")  # fmt: skip
    err.print(f"audit in {time.perf_counter() - start:.0f} s (computed {built}, reused {reused}); "
              f"{written}")  # fmt: skip
    return result, files


def _audit_json(result: Any, files: dict[str, Path]) -> dict[str, Any]:
    """What ``audit --json`` prints: the files, the headline, and per flight its verdicts
    and its sentence (as summary.json)."""
    flights = {f.flight_id: {"name": f.name, "sentence": f.sentence, "verdicts": f.verdicts,
                             "guarantee": f.guarantee}
               for f in result.flights}  # fmt: skip
    flights |= {u.flight_id: {"name": u.name, "sentence": u.sentence,
                              "verdicts": {"recorded": u.verdict}, "not_replayed": u.reason}
                for u in result.unaudited}  # fmt: skip
    return {k: str(v) for k, v in files.items()} | {
        "headline": result.headline, "unsafe": result.unsafe,
        "recorded_unsafe": result.recorded_unsafe, "supervised_unsafe": result.supervised_unsafe,
        "flights_audited": result.flights_audited, "flights": flights,
        "failures": result.failures,
    }  # fmt: skip


@app.command()
def audit(
    logs: opt.LogsArg,
    out: opt.OutOpt,
    system: opt.LogSystemOpt = None,
    profile: opt.ProfileOpt = None,
    grid: opt.AuditGridOpt = None,
    accuracy: Annotated[
        opt.Accuracy,
        typer.Option(
            help="Kernels: fast (ENO2 + RK2; the default here, a kernel per "
            "batch) or accurate (WENO5 + RK3; the default of `reachaudit kernel`)."
        ),
    ] = opt.Accuracy.fast,
    desired: opt.DesiredOpt = opt.Desired.controller,
    rule: opt.RuleOpt = opt.Rule.sampled,
    threshold: opt.ThresholdOpt = 0.0,
    seed: Annotated[int, typer.Option(help="Seed of batching, GP fits and replay noise.")] = 0,
    warm_start: opt.WarmStartOpt = True,
    coverage: opt.CoverageOpt = 0.95,
    bound: opt.MultiplierOpt = opt.Bound.fixed,
    validation: opt.ValidationOpt = opt.Validation.paper,
    alpha: opt.AlphaOpt = 0.05,
    executor: opt.ExecutorOpt = opt.ExecutorKind.processes,
    jobs: opt.JobsOpt = None,
    scheduler: opt.SchedulerOpt = None,
    reports: Annotated[
        bool,
        typer.Option(
            help="The HTML and PDF reports (--no-reports: summary.json, junit.xml and "
            "replay.json only, for a CI gate over many logs; a later audit into the same "
            "folder draws them from the cache)."
        ),
    ] = True,
    as_json: opt.JsonOpt = False,
) -> None:
    """The main job: ingest, learn, kernels and counterfactual replays, then the reports.
    Exit code 1 when a recorded flight or a supervised replay FAILs, 2 when a log could not
    be read or a flight not replayed (and nothing FAILed), 0 otherwise.

    Example: reachaudit audit data/sample/quadrotor/*.mcap --system quadrotor --out audit/
    """
    from .audit import AuditSettings
    from .jobs import named_system

    def body() -> int:
        _check_rule(rule, threshold)
        settings = AuditSettings(accuracy=accuracy, grid=grid, seed=seed, desired=desired,
                                 rule=rule, threshold=threshold, warm_start=warm_start,
                                 coverage=coverage, bound=bound.value,
                                 adapt=_adaptation(validation, alpha))  # fmt: skip
        with _engine(executor, jobs, scheduler, as_json) as (workers, reporter):
            name = named_system(system, profile, logs)
            result, files = _audit(logs, name, profile, out, settings, workers, reporter,
                                   reports)  # fmt: skip
        if as_json:
            typer.echo(json.dumps(_audit_json(result, files), indent=2))
        colour = "red" if result.unsafe or result.flights_audited == 0 else "green"
        err.print(f"[{colour}]{escape(result.headline)}[/]")
        return _audit_exit_code(result)

    raise typer.Exit(_run(body, out, "audit", logs))


def _audit_exit_code(result: Any) -> int:
    """The audit's exit code (its ``--help``): 1 when a recorded flight or a supervised
    replay FAILs, 2 when no flight was audited, or a log could not be read or a flight not
    replayed and nothing FAILed, 0 otherwise."""
    if result.flights_audited == 0:
        return 2
    if result.unsafe:
        return 1
    return 2 if result.failures or result.unaudited else 0


def _demo_case(case: Any, out: Path, executor: Any, reporter: Any) -> dict[str, Any]:
    """One case of the demo: its audit, then its gap diagnosis where it has one, in its
    own output folder (a later ``audit --out`` there reuses its cache); its summary (as
    ``--json``)."""
    from .audit import AuditSettings
    from .core.runs import run_folder
    from .diagnosis import GapSettings, run_gap

    where = out / case.folder
    with run_folder(where, "demo", case.logs, nested=True) as outcome:
        result, files = _audit(case.logs, case.system, None, where, AuditSettings(), executor,
                               reporter)  # fmt: skip
        summary = _audit_json(result, files)
        if case.gap:
            diag = run_gap(result.system, result.ingested, where, GapSettings(case.safety),
                           executor, reporter)  # fmt: skip
            summary["gap"] = diag.doc["verdict"]
        outcome["exit_code"] = _audit_exit_code(result)
    return summary


def _demo_worker(item: tuple[Any, Path]) -> tuple[dict[str, Any], str]:
    """Worker: one demo case with its stages in this process, without progress bars; its
    summary and what it printed (for the parent to print whole, not interleaved)."""
    from .core.executors import SerialExecutor
    from .core.progress import Reporter

    with err.capture() as printed:
        summary = _demo_case(item[0], item[1], SerialExecutor(), Reporter())
    return summary, printed.get()


@app.command()
def demo(
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder.")] = Path(
        "reachaudit-demo"
    ),
    executor: Annotated[
        opt.ExecutorKind,
        typer.Option(
            "--executor",
            help="serial: the cases side by side (--jobs at once), each in one "
            "process, which compiles each kernel once; processes or dask: one case after "
            "another, its stages on that executor.",
        ),
    ] = opt.ExecutorKind.serial,
    jobs: Annotated[
        int | None,
        typer.Option(
            "--jobs",
            "-j",
            min=1,
            help="serial: cases at once (default: the usable "
            "cores, at most 3); processes, dask: workers.",
        ),
    ] = None,
    as_json: opt.JsonOpt = False,
) -> None:
    """Audit and gap-diagnose the bundled sample logs (3 quadrotor flights, 3 cart-pole
    runs; the cart-pole's gap without its safety check), and audit the paper's experiment
    2 (2 quadrotor flights under a prior ten times too small: the standard supervisor
    collides, the validated one does not). The sample
    flights are made to leave K: their FAILs are the demo's findings, printed as each
    audit's headline. Each case's folder is an audit's output folder: its complete.json
    holds the exit code `audit` would give it, and an `audit --out` there reuses its
    cache. Exit code 0 when every case ran (not 1 for those FAILs), 2 when one could not.

    Example: reachaudit demo --out reachaudit-demo
    """
    from .jobs import demo_cases

    def headline(folder: str, summary: dict[str, Any], printed: str) -> None:
        err.out(printed, end="", highlight=False)
        err.print(f"[bold]{escape(folder)}[/]: {escape(summary['headline'])}")
        if "gap" in summary:
            err.print(f"gap: {escape(summary['gap'])}")

    def body() -> int:
        cases = demo_cases()
        summary: dict[str, Any] = {}
        failed: list[str] = []
        cores = len(os.sched_getaffinity(0))
        side_by_side = min(jobs or cores, 3, len(cases)) if executor == "serial" else 1
        if side_by_side > 1:
            err.print(f"running the {len(cases)} cases, {side_by_side} at a time")
            threads = max(1, cores // side_by_side)
            with open_executor("processes", side_by_side, None, threads) as pool:
                for done in pool.map(_demo_worker, [(case, out) for case in cases]):
                    case = cases[done.index]
                    if done.ok:
                        summary[case.folder] = done.value[0]
                        headline(case.folder, *done.value)
                    else:
                        failed.append(f"{case.folder}: {done.error}")
        else:
            for case in cases:
                with _engine(executor, jobs, None, as_json) as (workers, reporter):
                    summary[case.folder] = _demo_case(case, out, workers, reporter)
                headline(case.folder, summary[case.folder], "")
        # in the cases' order, whichever finished first: the same inputs, the same output
        summary = {case.folder: summary[case.folder] for case in cases if case.folder in summary}
        for line in failed:
            err.print(f"[red]failed[/] {escape(line)}")
        reports = ", ".join(str(out / case.folder / "report.html") for case in cases)
        err.print(f"demo reports: {reports} (report.pdf beside each; gap.html and gap.pdf "
                  "beside the first two). The sample flights are made to leave K: their "
                  "FAILs are the findings, and the demo exits 0.")  # fmt: skip
        if as_json:
            typer.echo(json.dumps(summary, indent=2))
        failed += [k for k, doc in summary.items() if doc["flights_audited"] == 0]
        return 2 if failed else 0

    raise typer.Exit(_run(body, out, "demo"))


@app.command()
def gap(
    logs: opt.LogsArg,
    out: opt.OutOpt,
    system: opt.LogSystemOpt = None,
    profile: opt.ProfileOpt = None,
    safety: opt.SafetyOpt = True,
    executor: opt.ExecutorOpt = opt.ExecutorKind.processes,
    jobs: opt.JobsOpt = None,
    scheduler: opt.SchedulerOpt = None,
    as_json: opt.JsonOpt = False,
) -> None:
    """Diagnose the sim-to-real gap: where the nominal model fails and which effect explains it.

    Example: reachaudit gap data/sample/quadrotor/*.mcap --system quadrotor --out gap/

    `reachaudit gap validate --help`: the diagnosis judged on simulated flights.
    """
    from .diagnosis import GapSettings, run_gap
    from .jobs import named_system

    def body() -> int:
        with _engine(executor, jobs, scheduler, as_json) as (workers, reporter):
            name = named_system(system, profile, logs)
            sys_model, result = _ingest(logs, name, profile, out / "ingest", workers, reporter)
            if not result.flights:
                raise UsageError("no log could be read")
            diag = run_gap(sys_model, result, out, GapSettings(safety), workers, reporter)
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

    raise typer.Exit(_run(body, out, "gap", logs))


@app.command()
def compare(
    audits: Annotated[
        list[Path],
        typer.Argument(
            help="Output folders of `reachaudit audit` (one or more).", show_default=False
        ),
    ],
    out: opt.OutOpt,
    flight: Annotated[
        list[str] | None,
        typer.Option(
            "--flight",
            "-f",
            help="A flight to compare (repeat): its id, or "
            "<audit folder name>/<id>. Default: every flight of one audit, or the "
            "flights several audits share.",
        ),
    ] = None,
    as_json: opt.SummaryOpt = False,
) -> None:
    """Put two or more audited flights side by side on the same axes.

    Flights of one audit against each other, or one flight audited twice (another
    system variant, grid or rule) against itself: DIR/compare.html, DIR/compare.pdf and
    DIR/compare.json (each flight's verdicts and sentence).

    Example: reachaudit compare audit-a/ audit-b/ --flight quadrotor_s7_f002 --out cmp/
    """
    from .compare import run_compare

    def body() -> int:
        doc = run_compare(audits, flight or [], out)
        for label, f in doc["flights"].items():
            err.print(f"{escape(label)}: {escape(f['sentence'])}")
        err.print(f"wrote {doc['html']}, {doc['pdf']} and {doc['json']}")
        if as_json:
            typer.echo(json.dumps(doc, indent=2))
        return 0

    raise typer.Exit(_run(body, out, "compare"))


@app.command()
def export(
    audit: Annotated[
        Path, typer.Argument(help="The output folder of `reachaudit audit`.", show_default=False)
    ],
    out: opt.OutOpt,
    as_json: opt.SummaryOpt = False,
) -> None:
    """Write each audited flight as one MCAP file (DIR/<flight>.mcap) for Foxglove or
    PlotJuggler: the recorded flight and each counterfactual replay as topics
    (/recorded/..., /standard/..., /validated/...) of standard ROS 2 types (states,
    controls, W, V_L, D(x)'s bounds; exits and collisions as log messages), on the log's
    own clock.

    Example: reachaudit export reachaudit-demo/quadrotor --out replays/
    """
    from .export import run_export

    def body() -> int:
        written = run_export(audit, out)
        for fid, doc in written.items():
            err.print(f"{escape(fid)}: {doc['mcap']} ({len(doc['topics'])} topics, "
                      f"{doc['messages']} messages)")  # fmt: skip
        if as_json:
            typer.echo(json.dumps(written, indent=2))
        return 0

    raise typer.Exit(_run(body, out, "export", [audit]))


@app.command("gap-validate", hidden=True)
def gap_validate(
    out: opt.OutOpt,
    system: opt.SystemOpt = "quadrotor",
    seeds: Annotated[int, typer.Option(min=1, help="Seeds per case.")] = 5,
    flights: Annotated[int, typer.Option(min=1, help="Flights per run.")] = 3,
    duration: Annotated[float, typer.Option(min=5.0, help="Flight length in s.")] = 30.0,
    case: opt.CaseOpt = None,
    clean: Annotated[
        bool,
        typer.Option(
            "--clean",
            help="Every signal in its cleanest form and one container, instead of logs as "
            "real ones come (mixed containers; for the cart-pole, empty joint velocities "
            "and swing-up runs on some seeds).",
        ),
    ] = False,
    executor: opt.ExecutorOpt = opt.ExecutorKind.processes,
    jobs: opt.JobsOpt = None,
    scheduler: opt.SchedulerOpt = None,
    as_json: opt.JsonOpt = False,
) -> None:
    """Judge the gap diagnosis on simulated flights whose truth is known.

    Each effect of the library withheld from the model (and none, a pair,
    one outside the library, a gust periodic in time): per seed, simulated
    flights ingested and diagnosed; the confusion table, false alarms per
    channel and parameter errors in DIR/validation.json and
    DIR/validation.html.

    Example: reachaudit gap validate --system cartpole --seeds 20 --out validation/
    """
    from .gap_validate import ValidationSettings, run_gap_validation
    from .systems import load_system

    def body() -> int:
        with _engine(executor, jobs, scheduler, as_json) as (workers, reporter):
            settings = ValidationSettings(seeds, flights, duration, tuple(case) if case else None,
                                          as_logged=not clean)  # fmt: skip
            doc = run_gap_validation(load_system(system), out, settings, workers, reporter)
        for name, rate in doc["correct_fraction"].items():
            err.print(f"{name:20s} {100 * rate:5.0f}% right  {doc['confusion'][name]}")
        err.print(f"wrote {out / 'validation.json'}, {out / 'validation.html'}")
        return 0

    raise typer.Exit(_run(body, out, "gap validate"))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
