"""Figures and JSON of the paper's experiments (``reachaudit paper``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from ..core.outputs import finite, write_json
from ..replay.learning import moving_average
from ..systems import load_system
from .figures import save_figure, slices_figure, trajectory_figure

HOVER_W = 420.0  # rad/s: the section of Fig. 4


def write_fig34(result: dict[str, Any], out: Path) -> list[Path]:
    """fig3 (altitude of runs 1 and 2) and fig4 (sections of the kernels) with JSON."""
    q = load_system("quadrotor")
    run1, run2, _ = result["runs"]
    fig3 = trajectory_figure(
        q, {"recorded": run1.trace, "validated": run2.trace},
        "Fig. 3: run 1 (grey, under Omega0) and run 2 (blue, validated under Omega1); "
        "shading: run 2 under u*",
    )  # fmt: skip
    files = save_figure(fig3, out / "fig3")
    omega0, omega1, omega2 = result["sets"]
    fig4 = slices_figure(
        {"Omega0 (prior)": (omega0, 0.0), "Omega1 (GP, run 1)": (omega1, 0.0),
         f"Omega1 contracted (V >= {result['V_L']:.3f})": (omega1, result["V_L"]),
         "Omega2 (GP, runs 1+2)": (omega2, 0.0)},
        (0, 1), {2: HOVER_W}, f"Fig. 4: kernels at rotor speed {HOVER_W:g} rad/s",
    )  # fmt: skip
    files += save_figure(fig4, out / "fig4")
    doc = finite(result["doc"])
    write_json(out / "fig3.json", doc, sort_keys=True, strict=True)
    write_json(out / "fig4.json", doc, sort_keys=True, strict=True)
    return [*files, out / "fig3.json", out / "fig4.json"]


def write_fig5(result: dict[str, Any], out: Path) -> list[Path]:
    """fig5: experiment 2, standard against validated supervisor, with JSON."""
    q = load_system("quadrotor:experiment2")
    standard, validated = result["runs"]
    fig = trajectory_figure(
        q, {"standard": standard.trace, "validated": validated.trace},
        "Fig. 5: prior 10x too small; shading: validated supervisor's safe control",
        shade="validated",
    )  # fmt: skip
    files = save_figure(fig, out / "fig5")
    write_json(out / "fig5.json", finite(result["doc"]), sort_keys=True, strict=True)
    return [*files, out / "fig5.json"]


def learning_figure(result: dict[str, Any]) -> Figure:
    """Fig. 1: moving averages of the quadratic cost (top) and of the fraction of time the
    safe control is applied (bottom), mean over the seeds with their range shaded."""
    window = result["settings"].window
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for safety, colour, label in ((False, "tab:red", "PGSD"),
                                  (True, "tab:blue", "PGSD w/ V(x)")):  # fmt: skip
        runs = result["runs"][safety]
        t = runs[0].trace["t"].to_numpy()
        for ax, column in ((top, "cost"), (bottom, "safe")):
            series = np.array([moving_average(r.trace[column].to_numpy().astype(float), t,
                                              window) for r in runs])  # fmt: skip
            ax.fill_between(t, series.min(axis=0), series.max(axis=0), color=colour,
                            alpha=0.15, linewidth=0)  # fmt: skip
            ax.plot(t, series.mean(axis=0), color=colour,
                    label=f"{label} (mean of {len(runs)} seeds, range shaded)")  # fmt: skip
    top.set_ylabel("quadratic cost")
    top.set_title(f"Moving average ({window:g} s window) of the quadratic cost")
    bottom.set_ylabel("fraction")
    bottom.set_title("Fraction of time the safe control is applied")
    bottom.set_xlabel("time [s]")
    top.legend(loc="upper right")
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def write_fig1(result: dict[str, Any], out: Path) -> list[Path]:
    """fig1: PGSD learning with and without the safety metric, with JSON."""
    files = save_figure(learning_figure(result), out / "fig1")
    write_json(out / "fig1.json", finite(result["doc"]), sort_keys=True, strict=True)
    return [*files, out / "fig1.json"]
