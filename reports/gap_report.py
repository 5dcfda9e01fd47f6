"""``gap.html`` and ``gap.pdf``: the sim-to-real gap diagnosis for a person.

The verdict in one sentence, the ranking of every candidate with its held-out numbers,
per channel the residual map before and after the selected effects, each flight's
residual against the selected model, and the trajectory-level check. The HTML's maps
and flights are interactive (:mod:`.interactive`): the two maps of a channel zoom
together, and a flight's panels share one time axis.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
from bokeh.layouts import column, row
from bokeh.models import ColorBar, ColumnDataSource, HoverTool, LinearColorMapper, Range1d, Span
from bokeh.palettes import RdBu11
from bokeh.plotting import figure

from ..core.outputs import write_bytes
from ..pipeline.effects import FlightData
from ..pipeline.gap import EffectSelector
from ..systems import System
from .figures import png_bytes
from .interactive import Embedded, bokeh_js, embed, legend, time_figure
from .panels import decimate
from .pdf import FlowingPDF
from .render import Figure, latin1, templates


def _cells(
    system: System, flights: list[FlightData], selector: EffectSelector
) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, np.ndarray, float]:
    """The residual map of ``selector``'s channel: quantile bin edges of the first two GP
    inputs, the mean residual per cell before and after the selected effects (NaN in
    cells of fewer than 10 samples), the counts, and the colour scale's half range."""
    c = system.channel_index(selector.channel)
    dims = [system.state_index(n) for n in system.gp_inputs[:2]]
    X = np.concatenate([f.X[f.valid][:, dims] for f in flights])
    before = np.concatenate([f.D[f.valid, c] for f in flights])
    after = before - np.concatenate([selector.predict(f)[f.valid] for f in flights])
    edges = [np.quantile(X[:, j], np.linspace(0, 1, 13)) for j in range(2)]
    counts, _, _ = np.histogram2d(X[:, 0], X[:, 1], bins=edges)
    means = []
    for values in (before, after):
        sums, _, _ = np.histogram2d(X[:, 0], X[:, 1], bins=edges, weights=values)
        means.append(np.where(counts >= 10, sums / np.maximum(counts, 1), np.nan))
    vmax = float(np.quantile(np.abs(before), 0.95)) or 1.0
    return edges, means[0], means[1], counts, vmax


def _interactive_map(
    system: System, flights: list[FlightData], selector: EffectSelector, key: str
) -> Embedded:
    """The two residual maps of a channel, zooming together; hover: mean and count."""
    edges, before, after, counts, vmax = _cells(system, flights, selector)
    ex, ey = edges
    x = Range1d(float(ex[0]), float(ex[-1]))
    y = Range1d(float(ey[0]), float(ey[-1]))
    mapper = LinearColorMapper(
        palette=list(reversed(RdBu11)), low=-vmax, high=vmax, nan_color="white"
    )
    i, j = np.meshgrid(np.arange(12), np.arange(12), indexing="ij")
    plots = []
    for values, title in ((before, "nominal model"), (after, "with the selected effects")):
        source = ColumnDataSource(
            {
                "left": ex[i.ravel()],
                "right": ex[i.ravel() + 1],
                "bottom": ey[j.ravel()],
                "top": ey[j.ravel() + 1],
                "mean": values.ravel(),
                "count": counts.ravel(),
            }
        )
        p = figure(
            x_range=x,
            y_range=y,
            width=430,
            height=360,
            title=title,
            x_axis_label=system.gp_inputs[0],
            y_axis_label=system.gp_inputs[1],
            tools="box_zoom,pan,wheel_zoom,reset,save",
        )
        r = p.quad(
            left="left",
            right="right",
            bottom="bottom",
            top="top",
            source=source,
            fill_color={"field": "mean", "transform": mapper},
            line_color=None,
        )
        p.add_tools(
            HoverTool(
                renderers=[r],
                tooltips=[(f"mean d_{selector.channel}", "@mean{0.000}"), ("samples", "@count")],
            )
        )
        p.toolbar.logo = None
        plots.append(p)
    plots[1].add_layout(ColorBar(color_mapper=mapper, title=f"mean d_{selector.channel}"), "right")
    return embed(row(*plots), f"{key}-map", 380, packed=True)


def _interactive_flight(
    system: System, flight: FlightData, selectors: dict[str, EffectSelector], key: str
) -> Embedded:
    """One flight on one time axis: per channel its residual against the selected
    effects' prediction and what they leave; then the states the residuals are modelled
    on."""
    inputs = [system.state_index(n) for n in system.gp_inputs]
    cols: dict[str, np.ndarray] = {"t": flight.t}
    for ch, selector in selectors.items():
        d = np.where(flight.valid, flight.D[:, system.channel_index(ch)], np.nan)
        pred = selector.predict(flight)
        cols |= {f"d_{ch}": d, f"pred_{ch}": pred, f"left_{ch}": d - pred}
    cols |= {system.state_names[k]: flight.X[:, k] for k in inputs}
    idx = decimate([v for k, v in cols.items() if k != "t"])
    source = ColumnDataSource({k: np.asarray(v)[idx].astype(np.float32) for k, v in cols.items()})
    t0, t1 = float(flight.t[0]), float(flight.t[-1])
    x = Range1d(t0, t1, bounds=(t0, t1))
    cursor = Span(dimension="height", line_dash="dotted", line_color="#444444")
    plots = []
    for ch, selector in selectors.items():
        names = " + ".join(k.name for k in selector.selected_) or "no effect selected"
        top = time_figure(
            x,
            cursor,
            f"d_{ch}",
            f"{flight.flight_id}: residual d_{ch} against the selected effects ({names})",
        )
        items = [
            (
                "residual (valid samples)",
                [top.line("t", f"d_{ch}", source=source, line_color="#555555", line_width=0.8)],
            )
        ]
        if selector.selected_:
            items.append(
                (
                    names,
                    [
                        top.line(
                            "t", f"pred_{ch}", source=source, line_color="#D55E00", line_width=1.4
                        )
                    ],
                )
            )
        legend(top, items)
        rest = time_figure(
            x, cursor, f"d_{ch} - effects", f"What the selected effects leave of d_{ch}", height=150
        )
        rest.add_layout(Span(location=0.0, dimension="width", line_color="black"))
        rest.line("t", f"left_{ch}", source=source, line_color="#0072B2", line_width=0.8)
        plots += [top, rest]
    states = time_figure(x, cursor, "state", "The states the residuals are modelled on", height=160)
    palette = ("#0072B2", "#009E73", "#CC79A7", "#E69F00", "#56B4E9")
    legend(
        states,
        [
            (
                system.state_names[k],
                [
                    states.line(
                        "t",
                        system.state_names[k],
                        source=source,
                        line_color=palette[n % 5],
                        line_width=1.0,
                    )
                ],
            )
            for n, k in enumerate(inputs)
        ],
    )
    plots.append(states)
    for n, p in enumerate(plots):
        p.name = f"time-panel-{n}"
    height = (190 + 150 + 60) * len(selectors) + 160 + 40
    return embed(column(*plots, sizing_mode="stretch_width"), f"{key}-trace", height, packed=True)


def _map_figure(system: System, flights: list[FlightData], selector: EffectSelector) -> Figure:
    """Mean residual over the first two GP inputs, before and after the selected effects."""
    channel = selector.channel
    edges, before, after, _, vmax = _cells(system, flights, selector)
    fig, axes = plt.subplots(1, 2, figsize=(8.0, 3.2), sharey=True)  # fixed margins: fast
    fig.subplots_adjust(left=0.08, right=0.86, bottom=0.16, top=0.9, wspace=0.08)
    for ax, mean, title in zip(
        axes, (before, after), ("nominal model", "with the selected effects"), strict=True
    ):
        mesh = ax.pcolormesh(edges[0], edges[1], mean.T, cmap="RdBu_r", vmin=-vmax, vmax=vmax)
        ax.set_title(title)
        ax.set_xlabel(system.gp_inputs[0])
    axes[0].set_ylabel(system.gp_inputs[1])
    fig.colorbar(mesh, cax=fig.add_axes((0.88, 0.16, 0.02, 0.74)), label=f"mean d_{channel}")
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


#: How to read the interactive maps and flights of the HTML.
MAP_HOW = (
    "Each cell is the mean residual of the samples in it (quantile bins, cells with fewer "
    "than 10 samples blank; hover for the mean and the count): colour left of the selected "
    "effects, pale right of them, means the effects explain the gap there. The two maps "
    "zoom and pan together."
)
TRACE_HOW = (
    "On one time axis (drag to zoom; the panels follow each other): per channel the "
    "measured residual against the selected effects' prediction with the fitted "
    "parameters and what they leave; then the states the residuals are modelled on."
)


def _html_figures(
    system: System, flights: list[FlightData], selectors: dict[str, EffectSelector]
) -> tuple[list[dict[str, Any]], list[tuple[str, Embedded]]]:
    """Per channel its name and interactive map; per flight its interactive traces."""
    maps = [
        {"channel": ch, "map": _interactive_map(system, flights, sel, f"channel-{n}")}
        for n, (ch, sel) in enumerate(selectors.items(), start=1)
    ]
    traces = [
        (f.flight_id, _interactive_flight(system, f, selectors, f"flight-{k}"))
        for k, f in enumerate(flights, start=1)
    ]
    return maps, traces


def write_gap_reports(
    system: System,
    flights: list[FlightData],
    doc: dict[str, Any],
    selectors: dict[str, EffectSelector],
    out: Path,
) -> dict[str, Path]:
    """``gap.html`` and ``gap.pdf`` of ``doc`` (``gap.json``'s content) into ``out``,
    atomically; the figures draw each channel's fitted ``selectors``."""
    env = templates()
    maps, traces = _html_figures(system, flights, selectors)
    html = env.get_template("gap.html.j2").render(
        doc=doc,
        channels=maps,
        traces=traces,
        lazy=[c["map"] for c in maps] + [item for _, item in traces],
        map_how=MAP_HOW,
        trace_how=TRACE_HOW,
        bokeh=bokeh_js(),
        raw=json.dumps(doc, indent=2),
    )
    write_bytes(out / "gap.html", html.encode())

    pages = FlowingPDF(f"reachaudit gap diagnosis: {system.name}")
    pdf = pages.pdf
    pages.heading("Verdict")
    pages.para(doc["verdict"])
    pages.heading("Candidates")
    pages.table(
        ("effect", "channel", "selected", "excited", "held-out RMS before", "after", "explained"),
        [
            [
                str("-" if v is None else v)
                for v in (
                    e["name"],
                    e["channel"],
                    "yes" if e["selected"] else "",
                    "yes" if e["excited"] else "no",
                    e["heldout_rms_before"],
                    e["heldout_rms_after"],
                    e["explained_fraction"],
                )
            ]
            for e in doc["effects"]
        ],
        (30, 14, 12, 12, 16, 16, 16),
    )
    for selector in selectors.values():
        for fig in (
            _map_figure(system, flights, selector),
            _trace_figure(system, flights[0], selector),
        ):
            pages.heading(fig.caption, then=pages.figure_height(fig))
            pages.figure(Figure(fig.png, "", fig.how), caption=False)
            pages.para(fig.how)
    if "trajectory" in doc:
        pages.heading("Trajectories", then=30.0)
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
