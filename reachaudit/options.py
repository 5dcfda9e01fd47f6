"""The command line's vocabulary: its choices as string Enums, the ``--grid`` parser and
the options that several commands share (CLI.md)."""

from __future__ import annotations

import math
import tomllib
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer

from .core.errors import UsageError

# The choices, as the library names them (tests/test_cli.py checks them against
# EXECUTORS, RULES, SUPERVISORS, PLANTS, DESIRED and the solver's presets).
ExecutorKind = StrEnum("ExecutorKind", [(v, v) for v in ("processes", "serial", "dask")])
Rule = StrEnum("Rule", [(v, v) for v in ("sampled", "paper")])
SupervisorChoice = StrEnum("SupervisorChoice", [(v, v) for v in ("standard", "validated", "both")])
PlantKind = StrEnum(
    "PlantKind",
    [(v.replace("-", "_"), v) for v in ("learned", "learned-mean", "recorded", "truth")],
)
Desired = StrEnum("Desired", [(v, v) for v in ("controller", "recorded")])
Accuracy = StrEnum("Accuracy", [(v, v) for v in ("fast", "accurate")])
Precision = StrEnum("Precision", [(v, v) for v in ("float64", "float32")])
BatchMode = StrEnum("BatchMode", [(v, v) for v in ("cumulative", "sliding")])
#: The multiplier of D(x) = mu +/- m sigma that each batch's table holds.
_BOUNDS = ("fixed", "per-sample", "whole-flight")
Bound = StrEnum("Bound", [(v.replace("-", "_"), v) for v in _BOUNDS])


class GridShape(tuple[int, ...]):
    """Nodes per dimension of a grid (one value on the command line, ``N,N,...``)."""


def grid_shape(text: str) -> GridShape:
    """``--grid N,N,...``: nodes per dimension (at least 3 each)."""
    try:
        shape = GridShape(int(v) for v in text.split(","))
    except ValueError:
        raise typer.BadParameter(f"{text!r}: write N,N,... with one integer per state") from None
    if any(n < 3 for n in shape):
        raise typer.BadParameter(f"{text!r}: at least 3 nodes per dimension")
    return shape


def grid_option(help_text: str) -> Any:
    """A ``--grid`` option with its own help."""
    return typer.Option(parser=grid_shape, metavar="N,N,...", help=help_text)


SystemOpt = Annotated[
    str,
    typer.Option(
        "--system",
        "-s",
        help="quadrotor, cartpole, a variant such as quadrotor:experiment2, or a system file.",
    ),
]
LogSystemOpt = Annotated[
    str | None,
    typer.Option(
        "--system",
        "-s",
        help="quadrotor, cartpole, a variant such as quadrotor:experiment2, or a system file "
        "(default: the one the --profile or the logs' metadata names; required otherwise).",
        show_default=False,
    ),
]
LogsArg = Annotated[
    list[Path], typer.Argument(help="Log files (MCAP, ROS 1 bag, PX4 ULog) or ROS 2 bag folders.")
]
OutOpt = Annotated[Path, typer.Option("--out", "-o", help="Output folder.")]
ProfileOpt = Annotated[
    str | None,
    typer.Option(help="Profile file mapping topics to variables (default: the system's)."),
]
ExecutorOpt = Annotated[
    ExecutorKind,
    typer.Option(
        "--executor",
        envvar="REACHAUDIT_EXECUTOR",
        help="Where the per-log and per-grid work runs: processes, serial or dask.",
    ),
]
JobsOpt = Annotated[
    int | None,
    typer.Option(
        "--jobs", "-j", min=1, envvar="REACHAUDIT_JOBS",
        help="Worker processes (default: the usable cores).",
    ),
]  # fmt: skip
SchedulerOpt = Annotated[
    str | None,
    typer.Option(
        help="A Dask scheduler, tcp://host:port (--executor dask; default: a LocalCluster)."
    ),
]
JsonOpt = Annotated[
    bool, typer.Option("--json", help="JSON summary on stdout, progress as JSON lines.")
]
RuleOpt = Annotated[
    Rule,
    typer.Option(
        help="How the supervisors decide: sampled (for the control period, the default) or "
        "paper (the continuous-time rule of eqs. 4, 10-11)."
    ),
]
ThresholdOpt = Annotated[
    float, typer.Option(help="--rule paper: apply u* once V - V_L <= threshold (0: as written).")
]
Validation = StrEnum("Validation", [(v, v) for v in ("paper", "adaptive")])
ValidationOpt = Annotated[
    Validation,
    typer.Option(
        help="The validated supervisor's critical level: paper (raised when a measurement "
        "comes within lambda_L of D(x)'s edge, never lowered) or adaptive (follows W up "
        "while the measurements leave D(x) more often than --alpha, released when not: "
        "adaptive conformal inference, docs/calibration.md)."
    ),
]
AlphaOpt = Annotated[
    float,
    typer.Option(
        min=0.0, max=1.0, clamp=False,
        help="--validation adaptive: the long-run rate of measurements outside the "
        "adapted D(x) it aims at.",
    ),
]  # fmt: skip
DesiredOpt = Annotated[
    Desired, typer.Option(help="controller (re-run on the new state) or recorded (commands).")
]
BatchModeOpt = Annotated[
    BatchMode, typer.Option(help="Batches of flights: cumulative (the paper) or sliding.")
]
BatchWindowOpt = Annotated[int, typer.Option(min=1, help="Flights per sliding batch.")]
MaxSamplesOpt = Annotated[
    int, typer.Option(min=10, help="Samples per GP batch after grid thinning.")
]
SummaryOpt = Annotated[bool, typer.Option("--json", help="JSON summary on stdout.")]

# simulate
SimOutOpt = Annotated[Path, typer.Option("--out", "-o", help="Folder for the logs and truth.json.")]
SimDurationOpt = Annotated[
    float | None, typer.Option(min=0.1, help="Flight length in s (default: system file).")
]
EffectOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--effect", "-e",
        help="Unmodelled effect of EFFECTS.md: NAME=VALUE or NAME.PARAM=VALUE; repeatable.",
    ),
]  # fmt: skip
EffectsFromOpt = Annotated[
    Path | None, typer.Option(help="Add the effects selected in a gap.json.")
]
FormatOpt = Annotated[
    str,
    typer.Option("--format", "-f", help="mcap, mcap-ros1, mcap-json, bag, ros2-db3 or ros2-mcap."),
]
MocapLatencyOpt = Annotated[
    float | None,
    typer.Option(min=0.0, help="Motion-capture latency in s (quadrotor pose; e.g. 0.007)."),
]
BagCompressionOpt = Annotated[
    str, typer.Option(help="Chunk compression of ROS 1 bags: none, lz4 or bz2.")
]

# learn
OrderedLogsArg = Annotated[
    list[Path],
    typer.Argument(
        help="Log files (MCAP, ROS 1 bag, PX4 ULog) or ROS 2 bag folders, in flight order."
    ),
]
WarmStartOpt = Annotated[
    bool,
    typer.Option(
        "--warm-start/--cold-start",
        help="GP hyperparameters: each batch's search starts from the batch before's (a "
        "likelihood-ratio test sends it back to a search from scratch), or every batch "
        "searches from scratch.",
    ),
]
FallbackOpt = Annotated[
    float | None,
    typer.Option(
        help="Use the prior D0 where the GP's latent sigma exceeds this fraction of sigma_f "
        "(it knows nothing there), e.g. 0.9; default: the paper's plain rule."
    ),
]

CoverageOpt = Annotated[
    float,
    typer.Option(
        min=0.0, max=1.0, clamp=False,
        help="The level of the conformal calibration over whole flights that each batch "
        "reports on the flights after it (at least 19 of them for 0.95).",
    ),
]  # fmt: skip


MultiplierOpt = Annotated[
    Bound,
    typer.Option(
        help="fixed: --m (the paper's); per-sample: each channel's calibrated multiplier "
        "(a new flight's expected fraction of samples inside D(x) is at least --coverage); "
        "whole-flight: one multiplier with which a new flight stays inside D(x) throughout "
        "with probability at least --coverage. A batch with too few later flights keeps "
        "--m and says so.",
    ),
]

# kernel
SafeSetOutOpt = Annotated[Path, typer.Option("--out", "-o", help="The safe-set file (.npz).")]
TableOpt = Annotated[
    Path | None, typer.Option(help="A disturbance table (disturbance.npz): D = mu +/- m sigma.")
]
PriorScaleOpt = Annotated[
    float, typer.Option(min=0.0, help="Scale the width of the prior D0 about its centre.")
]
KernelGridOpt = Annotated[
    GridShape | None,
    grid_option("Nodes per dimension, e.g. 61,61,41 (default: the system file's)."),
]
AccuracyOpt = Annotated[
    Accuracy,
    typer.Option(
        help="fast (ENO2 + RK2) or accurate (WENO5 + RK3). One kernel defaults to accurate; "
        "audit, which solves a kernel per batch, defaults to fast (on the quadrotor's default "
        "grid its kernel holds 0.242 of the grid, accurate's 0.245)."
    ),
]
PeriodOpt = Annotated[
    float | None,
    typer.Option(
        min=0.0,
        help="Control period [s] of the sampled-data kernel the supervisors decide with "
        "(default: the system's command rate; 0: none).",
    ),
]

# replay
SafeSetOpt = Annotated[Path, typer.Option("--safe-set", help="A safe-set file (.npz).")]
SupervisorOpt = Annotated[
    SupervisorChoice, typer.Option(help="Which supervisors replay the flights.")
]
PlantOpt = Annotated[
    PlantKind,
    typer.Option(
        help="What moves the counterfactual state: learned (GP mean + the flight's innovation; "
        "without a model the recorded residual), learned-mean, recorded or truth."
    ),
]
PlantModelOpt = Annotated[
    Path | None,
    typer.Option(
        help="The learned plant's disturbance table (its GP mean; default: --disturbance's)."
    ),
]
BoundOpt = Annotated[
    Path | None,
    typer.Option(help="D(x) of the safe set, for the validated supervisor (default: prior)."),
]
TruthOpt = Annotated[
    Path | None,
    typer.Option(help="truth.json of simulated logs (default: beside each log); --plant truth."),
]
PolicyOpt = Annotated[
    Path | None,
    typer.Option(
        help="A learned PGSD policy (paper fig1's policies/*.json) as the desired controller, "
        "in place of the task controller."
    ),
]

# paper, audit, gap
FigureArg = Annotated[
    str, typer.Argument(help="fig1 (cart-pole PGSD), fig3, fig4 (one experiment: both), fig5.")
]
PaperGridOpt = Annotated[
    GridShape | None, grid_option("Kernel grid (default 41^3; cart-pole: 21^4).")
]
PaperDurationOpt = Annotated[
    float | None, typer.Option(min=5.0, help="Flight length in s (default 60; fig1: 100).")
]
AuditGridOpt = Annotated[GridShape | None, grid_option("Kernel grid (default: the system file's).")]
SafetyOpt = Annotated[
    bool, typer.Option(help="Compare D(x) and the kernel with and without the effects.")
]
CaseOpt = Annotated[
    list[str] | None,
    typer.Option(help="Only these cases (an effect, none, pair, outside_library, periodic_gust)."),
]

# the application's own options
ConfigOpt = Annotated[
    Path | None,
    typer.Option(
        "--config", help="TOML file of options, one table per command (\\[simulate] seed = 3)."
    ),
]
DebugOpt = Annotated[
    bool,
    typer.Option(
        "--debug",
        help="Show the traceback of an error (also after the command, or REACHAUDIT_DEBUG=1).",
    ),
]


def parse_effects(items: list[str], gap_file: Path | None) -> dict[str, Any]:
    """``--effect NAME=VALUE`` or ``NAME.PARAM=VALUE`` items over the effects a gap.json
    selected (``--effects-from``)."""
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


def load_config(path: Path) -> dict[str, Any]:
    """``--config``: options from a TOML file, one table per command (``[simulate]
    seed = 3``), as typer's default map."""
    try:
        doc = tomllib.loads(path.read_bytes().decode("utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise UsageError(f"cannot read config {path}: {exc}") from None
    except UnicodeDecodeError as exc:
        raise UsageError(f"config {path}: not UTF-8 text (byte {exc.start})") from None
    except RecursionError:
        raise UsageError(f"config {path}: nested too deeply to be a config") from None
    for name, table in doc.items():
        if not isinstance(table, dict):
            raise UsageError(f"config {path}: {name} = {table!r}: each command's options go "
                             f"in a table of its own ([{name}])")  # fmt: skip
    return {k.replace("-", "_"): {o.replace("-", "_"): v for o, v in t.items()}
            for k, t in doc.items()}  # fmt: skip


def check_config(doc: dict[str, Any], commands: dict[str, Any], path: Path) -> None:
    """Refuse, naming the table and key, a ``--config`` entry that names no command or
    option of ``commands`` (click commands by name), or whose TOML type cannot be the
    option's: a flag takes true or false, and nothing else takes true or false."""
    names = {n.replace("-", "_"): c for n, c in commands.items()}
    for command, table in doc.items():
        if command not in names:
            raise UsageError(f"config {path}: [{command}] is not a command "
                             f"({', '.join(sorted(names))})")  # fmt: skip
        params = {p.name: p for p in names[command].params if p.name}
        for key, value in table.items():
            param = params.get(key)
            if param is None:
                raise UsageError(f"config {path}: [{command}] {key}: no such option of "
                                 f"{command} (see reachaudit {command} --help)")  # fmt: skip
            flag = bool(getattr(param, "is_flag", False))
            if flag != isinstance(value, bool):
                want = "true or false" if flag else f"a value for --{key.replace('_', '-')}"
                raise UsageError(f"config {path}: [{command}] {key} = {value!r}: must be "
                                 f"{want}")  # fmt: skip
            if isinstance(value, float) and not math.isfinite(value):
                raise UsageError(f"config {path}: [{command}] {key} = {value!r}: must be "
                                 "finite")  # fmt: skip
