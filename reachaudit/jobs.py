"""The command line's single-stage jobs and compositions: simulate, ingest, learn, a
kernel, the paper's experiments and the demo.

Each takes typed settings and returns a typed result; :mod:`reachaudit.cli` parses the
line, calls one of these (or :func:`~reachaudit.audit.run_audit`,
:func:`~reachaudit.diagnosis.run_gap`, :func:`~reachaudit.counterfactuals.run_replay`,
:func:`~reachaudit.gap_validate.validate`) and prints what it returns.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .core.errors import InputError, UsageError
from .core.executors import Executor
from .core.progress import Reporter
from .kernels.grid import Grid
from .kernels.safeset import SafeSet
from .kernels.sampled import SampledSettings
from .kernels.solver import DisturbanceBox, Solution, SolverSettings, solve
from .pipeline.batches import BatchSettings
from .pipeline.ingest import IngestResult, ingest_logs
from .pipeline.learn import BatchModel, LearnSettings, learn
from .pipeline.profiles import Profile, ProfileError, load_profile
from .systems import System, load_system


def named_system(system: str | None, profile: str | None, logs: Sequence[Path] = ()) -> str:
    """The system a command reads its logs with: ``--system``; else the one the profile
    names; else the one the first log whose metadata names one gives (an MCAP metadata
    record, a ROS 2 bag's custom data, a ROS 1 bag's ``/reachaudit/metadata``); else a
    usage error. A log is never read as a system by default."""
    if system:
        return system
    if profile:
        try:
            return load_profile(profile).system
        except ProfileError as exc:
            raise UsageError(str(exc)) from None
    from .pipeline.containers import LogError, read_log

    unread = []
    for path in logs:
        try:
            contents = read_log(path, {"/reachaudit/metadata": ["data"]})
        except (LogError, OSError, ValueError) as exc:
            unread.append(str(exc))  # the ingest says it too, where a system is given
            continue
        meta = dict(contents.metadata)
        topic = contents.topics.get("/reachaudit/metadata")
        if topic is not None and topic.fields.get("data"):
            with contextlib.suppress(ValueError, TypeError):
                meta |= json.loads(topic.fields["data"][0])
        if meta.get("system"):
            return str(meta["system"])  # the first log that names one
    why = f"; and of the logs, {'; '.join(unread[:5])}" if unread else ""
    raise UsageError(
        "give --system (quadrotor, cartpole, quadrotor_thrust, a variant such as "
        "quadrotor:experiment2, or a system file): neither a --profile nor the logs name "
        f"the system{why}"
    )


def system_and_profile(system: str, profile: str | None) -> tuple[System, Profile]:
    """The system model and its profile (the named file, or the system's default)."""
    model = load_system(system)
    try:
        return model, load_profile(profile or model.name)
    except ProfileError as exc:
        raise UsageError(str(exc)) from None


@dataclass(frozen=True)
class SimulateSettings:
    """A simulated campaign: ``flights`` of ``duration`` s (None: the system file's) with
    the unmodelled ``effects`` (name to value, or to values by parameter), written in
    ``fmt`` with ``seed``; ``noise`` turbulence and estimation noise; the quadrotor's
    motion-capture latency [s] (None: the system file's); ROS 1 chunk compression."""

    flights: int = 1
    duration: float | None = None
    effects: Mapping[str, Mapping[str, float] | float] = field(default_factory=dict)
    fmt: str = "mcap"
    seed: int = 0
    noise: bool = True
    mocap_latency: float | None = None
    bag_compression: str = "lz4"


@dataclass(frozen=True)
class SimulateResult:
    """A simulated campaign: the system flown and a record per flight written."""

    system: System
    records: list[Any]


def run_simulate(
    system: str, out: Path, settings: SimulateSettings, progress: Callable[[int, str], None]
) -> SimulateResult:
    """Simulate and write the campaign into ``out`` (logs and ``truth.json``).
    ``progress(i, flight_id)`` hears of each flight written."""
    from .replay.campaign import simulate_campaign
    from .replay.simulator import with_simulator_settings

    s = settings
    if s.bag_compression not in ("none", "lz4", "bz2"):
        raise UsageError(f"--bag-compression {s.bag_compression!r}: use none, lz4 or bz2")
    model = load_system(system)
    if s.mocap_latency is not None:
        model = with_simulator_settings(model, {"latency": {"pose": s.mocap_latency}})
    records = simulate_campaign(model, out, s.flights, s.duration, s.effects, s.fmt, s.seed,
                                s.noise, progress, s.bag_compression)  # fmt: skip
    return SimulateResult(model, records)


def selected_effects(gap_file: Path) -> dict[str, dict[str, float]]:
    """The effects a ``gap.json`` selected, with their fitted parameters by name."""
    try:
        doc = json.loads(gap_file.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise UsageError(f"cannot read {gap_file}: {exc}") from None
    by_name = {e["name"]: e for e in doc.get("effects", [])}
    return {n: dict(by_name.get(n, {}).get("params", {})) for n in doc.get("selected", [])}


@dataclass(frozen=True)
class LearnResult:
    """A learn run: what was ingested and each batch's GPs."""

    ingested: IngestResult
    models: list[BatchModel]


def run_learn(
    logs: list[Path],
    system: System,
    profile: Profile,
    out: Path,
    batching: BatchSettings = BatchSettings(),
    settings: LearnSettings = LearnSettings(),
    executor: Executor | None = None,
    reporter: Reporter | None = None,
) -> LearnResult:
    """Ingest ``logs`` into ``out/ingest`` and fit every batch into ``out``."""
    ingested = ingest_logs(logs, system, profile, out / "ingest", batching, executor,
                           reporter=reporter)  # fmt: skip
    return LearnResult(ingested, learn(system, ingested, out, settings, executor, reporter))


@dataclass(frozen=True)
class IdentifyResult:
    """An identify run: what was ingested, the fit, and the files written."""

    ingested: IngestResult
    fit: Any  # pipeline.identify.Identification
    report: Path
    system_file: Path


def run_identify(
    logs: list[Path],
    system: System,
    profile: Profile,
    out: Path,
    executor: Executor | None = None,
    reporter: Reporter | None = None,
) -> IdentifyResult:
    """Ingest ``logs`` into ``out/ingest`` with the nominal ``system``, fit its
    identifiable constants (:mod:`reachaudit.pipeline.identify`) and write
    ``out/identify.json`` and ``out/<system>.toml`` (the system file with them)."""
    import hashlib

    from . import __version__
    from .core.outputs import write_json, write_text
    from .pipeline.identify import fit_parameters, identified_system_text

    ingested = ingest_logs(logs, system, profile, out / "ingest", executor=executor,
                           reporter=reporter)  # fmt: skip
    tables = ingested.residual_tables()
    if not tables:
        raise UsageError("no flight with residuals to identify from: "
                         + ingested.why_no_residuals(system))  # fmt: skip
    logged = sum(
        min(v["kept"] for n, v in f.report["variables"].items() if n in system.state_names)
        for f in ingested.flights if f.residuals is not None
    )  # fmt: skip
    fit = fit_parameters(system, profile, tables, logged)
    inputs = [{"log": str(f.log), "sha256": f.report["sha256"]} for f in ingested.flights
              if f.residuals is not None]  # fmt: skip
    doc = {
        "reachaudit": __version__,
        "system": system.name,
        "system_source": system.source,
        "system_digest": system.digest,
        "profile": profile.name,
        "inputs": inputs,
        "failures": ingested.failures,
        **fit.as_dict(),
    }
    report = write_json(out / "identify.json", doc, sort_keys=False)
    lines = [
        f"Identified by reachaudit {__version__} identify from {system.source} on:",
        *(f"  {i['log']} (sha256 {i['sha256'][:16]})" for i in inputs),
        "Values, 95% intervals, fit quality and warnings: identify.json beside this file.",
        *(f"  {k} = {v['value']:.6g} in [{v['ci95'][0]:.4g}, {v['ci95'][1]:.4g}]"
          if v["identified"] else f"  {k} = {v['value']:.6g}: nominal, not identified"
          for k, v in fit.parameters.items()),
    ]  # fmt: skip
    text = identified_system_text(system, fit.values(), "\n".join(lines))
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    system_file = write_text(out / f"{system.name}.toml", text)
    doc["system_file"] = {"path": system_file.name, "sha256_16": digest}
    write_json(out / "identify.json", doc, sort_keys=False)
    return IdentifyResult(ingested, fit, report, system_file)


@dataclass(frozen=True)
class KernelSettings:
    """One kernel: the grid (None: the system file's), the solver's preset (``fast`` or
    ``accurate``), tolerance and precision; the control period [s] of the sampled-data
    kernel (None: the system's command rate; 0: none); D from a ``disturbance`` table, or
    the prior D0 with its width scaled by ``prior_scale``; ``keep_unusable``: write a safe
    set that no supervisor can switch on (:meth:`SafeSet.problem`) instead of refusing."""

    grid: tuple[int, ...] | None = None
    accuracy: str = "accurate"
    tol: float = 1e-4
    dtype: str = "float64"
    period: float | None = None
    disturbance: Path | None = None
    prior_scale: float = 1.0
    keep_unusable: bool = False


@dataclass(frozen=True)
class KernelResult:
    """A computed kernel, its safe set (written), the box it was computed under and the
    sampled-data settings (None: no sampled-data kernel)."""

    solution: Solution
    safe: SafeSet
    box: DisturbanceBox
    sampled: SampledSettings | None
    problem: str | None = None

    def summary(self, out: Path) -> dict[str, Any]:
        """The ``--json`` summary."""
        sol = self.solution
        doc = {
            "safe_set": str(out), "converged": sol.converged, "iterations": sol.iterations,
            "residual": sol.residual, "volume_fraction": self.safe.volume_fraction,
            "seconds": sol.seconds, "disturbance": self.box.source,
            "usable": self.problem is None, "problem": self.problem,
        }  # fmt: skip
        return doc | ({"sampled": self.safe.meta["sampled"]} if self.sampled else {})


def run_kernel(
    system: str,
    out: Path,
    settings: KernelSettings,
    progress: Callable[[float, float, int], None] | None = None,
    status: Callable[[str], Any] | None = None,
) -> KernelResult:
    """Solve the kernel and write its safe-set file ``out`` (with the sampled-data kernel).
    ``progress(tau, residual, steps)`` hears of the iteration; ``status(text)`` is a
    context manager around the sampled-data step."""
    from contextlib import nullcontext

    s = settings
    if out.is_dir():
        raise UsageError(f"--out {out} is a folder: name the safe-set file (omega.npz)")
    out.parent.mkdir(parents=True, exist_ok=True)  # before the solve: fail fast
    model = load_system(system)
    if s.period is None and "cmd" not in model.rates:
        raise UsageError(f"{model.name} has no command rate: give --period (0: none)")
    sampled = (SampledSettings.for_system(model) if s.period is None
               else SampledSettings(s.period) if s.period > 0 else None)  # fmt: skip
    grid = Grid.for_system(model, s.grid)
    if s.disturbance is not None:
        box = DisturbanceBox.from_table(s.disturbance, model, grid, s.prior_scale)
    else:
        box = DisturbanceBox.prior(model, s.prior_scale)
    solver = SolverSettings.with_accuracy(s.accuracy, tol=s.tol, dtype=s.dtype)
    solution = solve(model, grid, box, solver, progress)
    with (status or (lambda _: nullcontext()))("sampled-data kernel"):
        safe = SafeSet.from_solution(model, solution, sampled=sampled)
    problem = safe.problem(model, sampled=sampled is not None)
    if problem is not None and not s.keep_unusable:
        raise InputError(f"{out} not written: {problem} (--keep-unusable writes it anyway, "
                         "for a look; replay and audit refuse it)")  # fmt: skip
    safe.save(out)
    return KernelResult(solution, safe, box, sampled, problem)


@dataclass(frozen=True)
class PaperSettings:
    """A paper experiment: the kernel grid, the first seed, seeds (fig1), the flight
    length [s], the supervisors' rule and threshold, PGSD's step size and horizon (fig1);
    None takes the figure's own default."""

    grid: tuple[int, ...] | None = None
    seed: int | None = None
    seeds: int = 5
    duration: float | None = None
    rule: str = "sampled"
    threshold: float = 0.0
    alpha: float = 0.003
    horizon: int = 50


#: Each figure's first seed when none is given.
FIRST_SEED = {"fig1": 0, "fig3": 3, "fig4": 3, "fig5": 5}


def run_paper(figure: str, out: Path, settings: PaperSettings) -> list[Path]:
    """Re-run one of the paper's experiments into ``out``; the files written."""
    from .replay import paper as experiments
    from .replay.learning import LearningSettings
    from .replay.learning import fig1 as learning_fig1
    from .reports.paper import write_fig1, write_fig5, write_fig34

    s = settings
    if figure not in FIRST_SEED:
        raise UsageError(f"unknown figure {figure!r}: use fig1, fig3, fig4 or fig5")
    first = FIRST_SEED[figure] if s.seed is None else s.seed
    if figure == "fig1":
        chosen = {} if s.duration is None else {"duration": s.duration}
        learning = LearningSettings(alpha=s.alpha, horizon=s.horizon, rule=s.rule,
                                    threshold=s.threshold, **chosen)  # fmt: skip
        result = learning_fig1(out, list(range(first, first + s.seeds)), s.grid, learning)
        return write_fig1(result, out)
    run, write = ((experiments.fig5, write_fig5) if figure == "fig5"
                  else (experiments.fig34, write_fig34))  # fmt: skip
    result = run(out, s.grid or (41, 41, 41), first, s.duration or 60.0, rule=s.rule,
                 threshold=s.threshold)  # fmt: skip
    return write(result, out)


@dataclass(frozen=True)
class DemoCase:
    """One audit of the demo: the system, its output folder's name, the bundled logs,
    whether the gap diagnosis runs too, and whether with its safety check."""

    system: str
    folder: str
    logs: list[Path]
    gap: bool
    safety: bool = True


def demo_cases() -> list[DemoCase]:
    """The demo's audits of the bundled sample logs (3 quadrotor flights, 3 cart-pole
    runs, the paper's experiment 2)."""
    from . import data

    sample = Path(data.__file__).parent / "sample"
    cases = []
    # the cart-pole's gap without its safety check (kernels on its 4-D grid with and
    # without the effect: half a minute of a first run); `reachaudit gap` adds it
    for system, folder, pattern, gap, safety in (
        ("quadrotor", "quadrotor", "*.mcap", True, True),
        ("cartpole", "cartpole", "*.bag", True, False),
        ("quadrotor:experiment2", "quadrotor_experiment2", "*.mcap", False, False),
    ):
        logs = sorted((sample / folder).glob(pattern))
        if not logs:
            raise UsageError(f"no sample logs in {sample / folder}: reinstall reachaudit")
        cases.append(DemoCase(system, folder, logs, gap, safety))
    return cases
