"""``gap.html`` and ``gap.pdf``: the sim-to-real gap diagnosis for a person.

The verdict in one sentence, the ranking of every candidate with its held-out numbers,
per channel the residual map before and after the selected effects, a flight's residual
against the selected model, and the trajectory-level check.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
from fpdf import FPDF

from ..core.outputs import write_bytes
from ..pipeline.effects import FlightData
from ..pipeline.gap import EffectSelector
from ..systems import System
from .figures import png_bytes
from .render import Figure, latin1, templates


def _map_figure(system: System, flights: list[FlightData], selector: EffectSelector) -> Figure:
    """Mean residual over the first two GP inputs, before and after the selected effects."""
    channel = selector.channel
    c = system.channel_index(channel)
    dims = [system.state_index(n) for n in system.gp_inputs[:2]]
    X = np.concatenate([f.X[f.valid][:, dims] for f in flights])
    before = np.concatenate([f.D[f.valid, c] for f in flights])
    after = before - np.concatenate([selector.predict(f)[f.valid] for f in flights])
    fig, axes = plt.subplots(1, 2, figsize=(8.0, 3.2), layout="constrained", sharey=True)
    edges = [np.quantile(X[:, j], np.linspace(0, 1, 13)) for j in range(2)]
    vmax = float(np.quantile(np.abs(before), 0.95)) or 1.0
    for ax, values, title in zip(
        axes, (before, after), ("nominal model", "with the selected effects"), strict=True
    ):
        sums, _, _ = np.histogram2d(X[:, 0], X[:, 1], bins=edges, weights=values)
        counts, _, _ = np.histogram2d(X[:, 0], X[:, 1], bins=edges)
        mean = np.where(counts >= 10, sums / np.maximum(counts, 1), np.nan)
        mesh = ax.pcolormesh(edges[0], edges[1], mean.T, cmap="RdBu_r", vmin=-vmax, vmax=vmax)
        ax.set_title(title)
        ax.set_xlabel(system.gp_inputs[0])
    axes[0].set_ylabel(system.gp_inputs[1])
    fig.colorbar(mesh, ax=axes, label=f"mean d_{channel}")
    return Figure(
        png_bytes(fig),
        f"Residual map of channel {channel}",
        "Each cell is the mean residual of the samples in it (quantile bins, cells "
        "with fewer than 10 samples blank): colour left of the selected effects, "
        "pale right of them means the effects explain the gap there.",
    )


def _trace_figure(system: System, flight: FlightData, selector: EffectSelector) -> Figure:
    """One flight's residual against the selected effects' prediction."""
    channel = selector.channel
    c = system.channel_index(channel)
    fig, ax = plt.subplots(figsize=(8.0, 2.8), layout="constrained")
    d = np.where(flight.valid, flight.D[:, c], np.nan)
    ax.plot(flight.t, d, lw=0.6, color="0.4", label="residual (valid samples)")
    if selector.selected_:
        names = " + ".join(k.name for k in selector.selected_)
        ax.plot(flight.t, selector.predict(flight), lw=1.0, color="tab:red", label=names)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"d_{channel}")
    ax.legend(loc="upper right", fontsize=7)
    return Figure(
        png_bytes(fig),
        f"Residual of {flight.flight_id}, channel {channel}",
        "The measured residual against the selected effects' prediction with the "
        "fitted parameters: where the red line follows the grey one, the effect "
        "accounts for the gap.",
    )


def write_gap_reports(
    system: System,
    flights: list[FlightData],
    doc: dict[str, Any],
    selectors: dict[str, EffectSelector],
    out: Path,
) -> dict[str, Path]:
    """``gap.html`` and ``gap.pdf`` of ``doc`` (``gap.json``'s content) into ``out``,
    atomically; the figures draw each channel's fitted ``selectors``."""
    figures = []
    for selector in selectors.values():
        figures.append(_map_figure(system, flights, selector))
        figures.append(_trace_figure(system, flights[0], selector))
    env = templates()
    html = env.get_template("gap.html.j2").render(
        doc=doc, figures=figures, raw=json.dumps(doc, indent=2)
    )
    write_bytes(out / "gap.html", html.encode())

    pdf = FPDF(orientation="P", unit="mm", format="A4")
    pdf.set_auto_page_break(True, margin=15)
    pdf.set_title(latin1(f"reachaudit gap diagnosis: {system.name}"))
    pdf.add_page()

    def heading(text: str) -> None:
        pdf.start_section(latin1(text))
        pdf.set_font("Helvetica", "B", 14)
        pdf.multi_cell(0, 7, latin1(text), new_x="LMARGIN", new_y="NEXT")
        pdf.set_font("Helvetica", "", 9)

    heading("Verdict")
    pdf.multi_cell(0, 5, latin1(doc["verdict"]), new_x="LMARGIN", new_y="NEXT")
    heading("Candidates")
    with pdf.table(text_align="LEFT", col_widths=(30, 14, 12, 12, 16, 16, 16)) as table:
        head = table.row()
        for h in (
            "effect",
            "channel",
            "selected",
            "excited",
            "held-out RMS before",
            "after",
            "explained",
        ):
            head.cell(h)
        for e in doc["effects"]:
            row = table.row()
            for v in (
                e["name"],
                e["channel"],
                "yes" if e["selected"] else "",
                "yes" if e["excited"] else "no",
                e["heldout_rms_before"],
                e["heldout_rms_after"],
                e["explained_fraction"],
            ):
                row.cell(latin1("-" if v is None else v))
    for fig in figures:
        pdf.add_page()
        heading(fig.caption)
        pdf.image(io.BytesIO(fig.png), w=180)
        pdf.set_font("Helvetica", "I", 8)
        pdf.multi_cell(0, 4, latin1(fig.how), new_x="LMARGIN", new_y="NEXT")
    if "trajectory" in doc:
        pdf.add_page()
        heading("Trajectories")
        pdf.set_font("Courier", "", 8)
        pdf.multi_cell(
            0, 3.5, latin1(json.dumps(doc["trajectory"], indent=1)), new_x="LMARGIN", new_y="NEXT"
        )
    write_bytes(out / "gap.pdf", bytes(pdf.output()))
    return {"html": out / "gap.html", "pdf": out / "gap.pdf"}


def write_validation_html(doc: dict[str, Any], out: Path) -> Path:
    """``validation.html``: the confusion table and every run of ``gap validate``."""
    env = templates()
    path = out / "validation.html"
    write_bytes(path, env.get_template("validation.html.j2").render(doc=doc).encode())
    return path
