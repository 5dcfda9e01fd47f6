"""``compare.html``: two or more flights (of one audit, or of several) on the same axes.

Time runs from each flight's start, so that flights recorded at different times line
up; colour tells the flights apart and the line style the run (recorded dotted, standard
dashed, validated solid). K is drawn as the first flight's system has it (variants of a
system may differ there). The panels share one time axis; the phase portrait overlays
each flight's validated re-run on the boundary of the safe set it was replayed under.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bokeh.layouts import column
from bokeh.models import ColumnDataSource, Range1d, Span
from bokeh.plotting import figure

from ..core.outputs import write_bytes
from ..kernels.safeset import SafeSet
from ..systems import System
from .audit_report import METRICS, SUPERVISOR_ORDER, fmt
from .interactive import bokeh_js, embed, legend, time_figure
from .panels import STYLE, FlightPanels, flight_panels
from .render import templates

#: One colour per flight (Okabe-Ito, colour-blind safe).
FLIGHT_COLOURS = (
    "#0072B2",
    "#D55E00",
    "#009E73",
    "#CC79A7",
    "#E69F00",
    "#56B4E9",
    "#000000",
    "#F0E442",
)
#: What each run's trace is drawn with, by run: the dash of :data:`STYLE`.
COMPARED_RUNS = ("recorded", "standard", "validated")


@dataclass
class Compared:
    """One flight to compare: its label, system, audited flight and safe set."""

    label: str
    system: System
    flight: Any  # reachaudit.audit.FlightAudit
    safe: SafeSet | None


def _shifted(panels: FlightPanels) -> dict[str, ColumnDataSource]:
    """Per run, its data with time from the flight's start."""
    t0 = panels.span[0]
    out = {}
    for kind, run in panels.runs.items():
        cols = {c: run.data[c].to_numpy() for c in run.data.columns}
        cols["t"] = cols["t"] - t0
        out[kind] = ColumnDataSource(cols)
    return out


def compare_figure(items: list[tuple[str, FlightPanels]]) -> Any:
    """The compared flights: tracked state, V, control and the first learned channel's
    measured disturbance on one time axis, and the phase portrait."""
    first = items[0][1]
    end = max(p.span[1] - p.span[0] for _, p in items)
    x = Range1d(0.0, end, bounds=(0.0, end))
    cursor = Span(dimension="height", line_dash="dotted", line_color="#444444")
    name, u = first.tracked, first.controls[0]
    channel = first.channels[0] if first.channels else None
    rows = [
        (
            "state",
            name,
            f"{name} from each flight's start (dotted: as recorded, dashed: "
            "standard, solid: validated)",
            COMPARED_RUNS,
        ),
        ("V", "V", "V of each re-run (0: the edge of its safe set)", ("standard", "validated")),
        ("u", u, f"Applied control {u}", ("validated",)),
    ]
    if channel is not None:
        rows.append(
            (
                "d",
                f"d_meas_{channel}",
                f"Measured disturbance d_{channel} (validated re-run)",
                ("validated",),
            )
        )
    plots = []
    for n, (_, col, title, _runs) in enumerate(rows):
        p = time_figure(x, cursor, col, title, height=230 if n == 0 else 190)
        p.xaxis.axis_label = "t from the flight's start [s]"
        p.name = f"time-panel-{n}"
        if col == "V":
            p.add_layout(Span(location=0.0, dimension="width", line_color="black"))
        if n == 0 and first.K is not None:
            for v in first.K:
                p.add_layout(
                    Span(location=v, dimension="width", line_color="black", line_dash="dashdot")
                )
        plots.append(p)
    portrait = figure(
        width=520,
        height=440,
        tools="box_zoom,pan,wheel_zoom,reset,save",
        title="Validated re-runs over the boundary of each flight's safe set",
        x_axis_label=first.section.names[0] if first.section else "",
        y_axis_label=first.section.names[1] if first.section else "",
    )
    portrait.toolbar.logo = None
    items_by_plot: list[list[tuple[str, list[Any]]]] = [[] for _ in plots] + [[]]
    for k, (label, panels) in enumerate(items):
        colour = FLIGHT_COLOURS[k % len(FLIGHT_COLOURS)]
        src = _shifted(panels)
        for n, (_, col, _, runs) in enumerate(rows):
            drawn = []
            for kind in runs:
                run = panels.runs.get(kind)
                if run is None or col not in run.data.columns:
                    continue
                _, dash, width = STYLE[kind]
                drawn.append(
                    plots[n].line(
                        "t",
                        col,
                        source=src[kind],
                        line_color=colour,
                        line_dash=dash,
                        line_width=width,
                    )
                )
            if drawn:
                items_by_plot[n].append((label, drawn))
        sec = panels.section
        val = panels.runs.get("validated")
        drawn = []
        if sec is not None:
            drawn.append(
                portrait.multi_line(
                    [ln[:, 0] for ln in sec.lines],
                    [ln[:, 1] for ln in sec.lines],
                    line_color=colour,
                    line_width=1.2,
                    line_dash="dashed",
                )
            )
            if val is not None:
                a, b = sec.names
                drawn.append(
                    portrait.line(a, b, source=src["validated"], line_color=colour, line_width=1.2)
                )
        if drawn:
            items_by_plot[-1].append((label, drawn))
    for p, entries in zip([*plots, portrait], items_by_plot, strict=True):
        legend(p, entries)
    return column(*plots, portrait, sizing_mode="stretch_width")


def write_compare(compared: list[Compared], path: Path) -> Path:
    """``compare.html``: the flights' verdicts and metrics side by side, and their panels
    on the same axes; written atomically."""
    items = [(c.label, flight_panels(c.system, c.flight, c.safe)) for c in compared]
    fig = embed(compare_figure(items), "compare-figure", 230 + 190 * 3 + 440 + 160)
    table = [
        {
            "label": c.label,
            "omega": c.flight.omega,
            "verdicts": [c.flight.verdicts.get(k, "-") for k in SUPERVISOR_ORDER],
            "values": [
                [fmt(c.flight.metrics.get(k, {}).get(key), spec) for k in SUPERVISOR_ORDER]
                for key, _, spec in METRICS
            ],
        }
        for c in compared
    ]
    html = (
        templates()
        .get_template("compare.html.j2")
        .render(
            bokeh=bokeh_js(),
            figure=fig,
            flights=table,
            metrics=[m[1] for m in METRICS],
            kinds=SUPERVISOR_ORDER,
            system=compared[0].system.name,
        )
    )
    write_bytes(path, html.encode())
    return path


def write_compare_pdf(compared: list[Compared], path: Path) -> Path:
    """``compare.pdf``: the compared flights' verdicts (coloured) and sentences, then per
    flight its static panels and metrics; written atomically."""
    from .audit_report import FLIGHT_HOW_PRINT, TERMS
    from .figures import flight_figure, png_bytes
    from .pdf import FlowingPDF
    from .render import Figure

    doc = FlowingPDF(f"reachaudit comparison: {compared[0].system.name}")
    doc.heading("Verdicts")
    doc.table(("flight", "safe set", *SUPERVISOR_ORDER),
              [[c.label, f"Omega_{c.flight.omega}",
                *(c.flight.verdicts.get(k, "-") for k in SUPERVISOR_ORDER)]
               for c in compared], (50, 14, 12, 12, 12))  # fmt: skip
    for c in compared:
        doc.para(f"{c.label}: {c.flight.sentence}")
    doc.para(TERMS)
    for c in compared:
        panels = flight_panels(c.system, c.flight, c.safe)
        png = png_bytes(flight_figure(panels, c.label))
        doc.heading(c.label, then=40.0)
        doc.para(c.flight.sentence)
        doc.figure(Figure(png, f"{c.label} along the flight", FLIGHT_HOW_PRINT))
        doc.table(("metric", *SUPERVISOR_ORDER),
                  [[name, *(fmt(c.flight.metrics.get(k, {}).get(key), spec)
                            for k in SUPERVISOR_ORDER)]
                   for key, name, spec in METRICS], (40, 20, 20, 20))  # fmt: skip
    write_bytes(path, bytes(doc.pdf.output()))
    return path
