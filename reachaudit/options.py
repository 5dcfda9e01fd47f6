"""The command line's vocabulary: its choices as string Enums, the ``--grid`` parser and
the options that several commands share (CLI.md)."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer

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
LogsArg = Annotated[list[Path], typer.Argument(help="Log files or ROS 2 bag folders.")]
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
