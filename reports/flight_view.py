"""A flight's interactive figure (Bokeh): the linked time panels (the constrained state
with K and every exit and collision, V with V_L, the measured disturbance against D(x),
the desired against the applied control) and the phase portrait, from the
:class:`~.panels.FlightPanels` that the PDF's figure draws too."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from bokeh.layouts import column
from bokeh.models import BoxAnnotation, ColumnDataSource, HoverTool, Range1d, Span
from bokeh.plotting import figure

from .interactive import legend, time_figure
from .panels import STYLE, FlightPanels, Run


def sources(panels: FlightPanels) -> dict[str, ColumnDataSource]:
    """One data source per run (every glyph of a run shares its columns, ``t`` once)."""
    return {
        k: ColumnDataSource({c: r.data[c].to_numpy() for c in r.data.columns})
        for k, r in panels.runs.items()
    }


def _line(p: Any, run: Run, src: ColumnDataSource, x: str, y: str, **kw: Any) -> Any:
    colour, dash, width = STYLE[run.kind]
    args = dict(line_color=colour, line_dash=dash, line_width=width)
    return p.line(x, y, source=src, **(args | kw))


def _event_source(panels: FlightPanels) -> ColumnDataSource:
    rows = [(k, e) for k, r in panels.runs.items() for e in r.events]
    return ColumnDataSource(
        {
            "t": [e["t"] for _, e in rows],
            "value": [e["value"] for _, e in rows],
            "run": [k for k, _ in rows],
            "event": [e["kind"] for _, e in rows],
            "cause": [e["cause"] for _, e in rows],
            "depth": [e["depth"] for _, e in rows],
            "detail": [e["detail"] for _, e in rows],
            "colour": [STYLE[k][0] for k, _ in rows],
            "marker": ["x" if e["kind"] == "exit" else "square_x" for _, e in rows],
        }
    )


EVENT_TIPS = [
    ("run", "@run"),
    ("event", "@event at @t{0.00} s"),
    ("depth", "@depth{0.000}"),
    ("cause", "@cause"),
    ("detail", "@detail"),
]


def _state_panel(
    panels: FlightPanels, src: dict[str, ColumnDataSource], x: Range1d, cursor: Span
) -> Any:
    name = panels.tracked
    p = time_figure(
        x, cursor, name, f"{name}: the recorded flight and its re-runs, with K", height=230
    )
    items: list[tuple[str, list[Any]]] = []
    if panels.K is not None:
        lo, hi = panels.K
        p.add_layout(BoxAnnotation(top=lo, fill_color="#d62728", fill_alpha=0.07))
        p.add_layout(BoxAnnotation(bottom=hi, fill_color="#d62728", fill_alpha=0.07))
        k_lines = [
            p.line([x.start, x.end], [v, v], line_color="black", line_width=1, line_dash="dashdot")
            for v in (lo, hi)
        ]
        items.append(("K", k_lines))
    ref = next((r for r in panels.runs.values() if "ref" in r.data.columns), None)
    if ref is not None:
        items.append(
            (
                "reference",
                [
                    p.line(
                        "t",
                        "ref",
                        source=src[ref.kind],
                        line_color="#009E73",
                        line_width=1.0,
                        line_alpha=0.8,
                    )
                ],
            )
        )
    for run in panels.runs.values():
        items.append((run.kind, [_line(p, run, src[run.kind], "t", name)]))
        if run.raised.size:
            tr = run.data
            at = np.searchsorted(tr["t"].to_numpy(), run.raised).clip(0, tr.height - 1)
            items.append(
                (
                    f"{run.kind}: contraction",
                    [
                        p.scatter(
                            run.raised,
                            tr[name].to_numpy()[at],
                            marker="inverted_triangle",
                            size=8,
                            color=STYLE[run.kind][0],
                        )
                    ],
                )
            )
    events = _event_source(panels)
    if events.data["t"]:
        marks = p.scatter(
            "t", "value", marker="marker", size=11, line_width=2, color="colour", source=events
        )
        p.add_tools(HoverTool(renderers=[marks], tooltips=EVENT_TIPS))
        items.append(("exit / collision (hover: cause)", [marks]))
    legend(p, items)
    return p


def _value_panel(
    panels: FlightPanels, src: dict[str, ColumnDataSource], x: Range1d, cursor: Span
) -> Any:
    p = time_figure(
        x,
        cursor,
        "V",
        "Value of the state in the safe set it was judged against "
        "(V < 0: outside); the validated supervisor's critical level V_L",
    )
    p.add_layout(Span(location=0.0, dimension="width", line_color="black", line_width=1))
    items = []
    for run in panels.runs.values():
        if run.supervised:
            items.append((f"{run.kind}: V", [_line(p, run, src[run.kind], "t", "V")]))
            items.append(
                (
                    f"{run.kind}: V_L (switching level)",
                    [
                        _line(
                            p,
                            run,
                            src[run.kind],
                            "t",
                            "V_L",
                            line_width=1.0,
                            line_alpha=0.7,
                            line_dash="dotdash",
                        )
                    ],
                )
            )
    legend(p, items)
    return p


def _disturbance_panels(
    panels: FlightPanels, src: dict[str, ColumnDataSource], x: Range1d, cursor: Span
) -> list[Any]:
    run = panels.runs.get("validated")
    out = []
    for c in panels.channels:
        col = f"d_meas_{c}"
        if run is None or col not in run.data.columns or run.data[col].is_nan().all():
            continue
        tr = run.data
        t = tr["t"].to_numpy()
        p = time_figure(
            x,
            cursor,
            f"d_{c}",
            f"Measured disturbance d_{c} against the bound "
            "D(x) the validated supervisor judged it with",
        )
        colour = STYLE["validated"][0]
        band = p.varea(
            "t",
            f"D_lo_{c}",
            f"D_hi_{c}",
            source=src["validated"],
            fill_color=colour,
            fill_alpha=0.18,
        )
        meas = p.line("t", col, source=src["validated"], line_color="#333333", line_width=1.0)
        items = [("D(x) = mu +/- m sigma", [band]), ("measured d (causal)", [meas])]
        if run.raised.size:
            at = np.searchsorted(t, run.raised).clip(0, len(t) - 1)
            items.append(
                (
                    "contraction",
                    [
                        p.scatter(
                            run.raised,
                            tr[col].to_numpy()[at],
                            marker="inverted_triangle",
                            size=8,
                            color="#e7298a",
                        )
                    ],
                )
            )
        legend(p, items)
        out.append(p)
    return out


def _control_panel(
    panels: FlightPanels, src: dict[str, ColumnDataSource], x: Range1d, cursor: Span
) -> Any:
    u = panels.controls[0]
    p = time_figure(
        x,
        cursor,
        u,
        f"Control {u}: desired (thin) against applied; shaded where the safe control u* acted",
    )
    lo, hi = panels.u_bounds
    items = []
    for run in panels.runs.values():
        if not run.supervised:
            continue
        colour = STYLE[run.kind][0]
        if run.safe:
            left, right = zip(*run.safe, strict=True)
            q = p.quad(
                left=list(left),
                right=list(right),
                bottom=lo,
                top=hi,
                fill_color=colour,
                fill_alpha=0.12,
                line_alpha=0,
            )
            items.append((f"{run.kind}: u* acted", [q]))
        if f"{u}_desired" in run.data.columns:
            items.append(
                (
                    f"{run.kind}: desired",
                    [
                        _line(
                            p,
                            run,
                            src[run.kind],
                            "t",
                            f"{u}_desired",
                            line_width=0.8,
                            line_alpha=0.6,
                            line_dash="solid",
                        )
                    ],
                )
            )
        items.append((f"{run.kind}: applied", [_line(p, run, src[run.kind], "t", u)]))
    legend(p, items)
    return p


def _event_spans(panels: FlightPanels, plots: Sequence[Any]) -> None:
    """A vertical line at every exit and collision of a supervised re-run, on every
    time panel: the moment that decides the verdict is visible wherever one looks."""
    for run in panels.runs.values():
        if run.supervised:
            for e in run.events:
                for p in plots:
                    p.add_layout(
                        Span(
                            location=e["t"],
                            dimension="height",
                            line_width=1.5,
                            line_color=STYLE[run.kind][0],
                            line_dash="dashed",
                        )
                    )


def phase_portrait(panels: FlightPanels, src: dict[str, ColumnDataSource]) -> Any:
    """The runs in the plane of the first two states over the safe set's boundary."""
    sec = panels.section
    a, b = panels.plane
    where = ", ".join(f"{k} = {v:g}" for k, v in sec.fixed.items()) if sec else ""
    title = f"Phase portrait over Omega_{panels.omega} at {where}" if sec else "Phase portrait"
    p = figure(
        width=480,
        height=420,
        tools="box_zoom,pan,wheel_zoom,reset,save",
        title=title,
        x_axis_label=a,
        y_axis_label=b,
    )
    p.toolbar.logo = None
    p.title.text_font_size = "11px"
    items = []
    if sec is not None and sec.lines:
        r = p.multi_line(
            [ln[:, 0] for ln in sec.lines],
            [ln[:, 1] for ln in sec.lines],
            line_color="black",
            line_width=1.5,
        )
        items.append(("boundary V = 0", [r]))
    for run in panels.runs.values():
        if a in run.data.columns and b in run.data.columns:
            items.append((run.kind, [_line(p, run, src[run.kind], a, b)]))
    legend(p, items)
    return p


def flight_figure(panels: FlightPanels) -> Any:
    """One flight: the linked time panels (state, V, disturbance against D(x), control)
    and the phase portrait."""
    t0, t1 = panels.span
    x = Range1d(t0, t1, bounds=(t0, t1), name="time")
    cursor = Span(dimension="height", line_dash="dotted", line_width=1, line_color="#444444")
    src = sources(panels)
    plots = [_state_panel(panels, src, x, cursor), _value_panel(panels, src, x, cursor)]
    plots += _disturbance_panels(panels, src, x, cursor)
    plots.append(_control_panel(panels, src, x, cursor))
    for i, p in enumerate(plots):
        p.name = f"time-panel-{i}"
    _event_spans(panels, plots)
    return column(*plots, phase_portrait(panels, src), sizing_mode="stretch_width")


def flight_height(panels: FlightPanels) -> int:
    """The pixels :func:`flight_figure` takes (the placeholder's height)."""
    shown = sum(
        1
        for c in panels.channels
        if "validated" in panels.runs and f"d_meas_{c}" in panels.runs["validated"].data.columns
    )
    return 230 + 190 * (2 + shown) + 420 + 30 * (4 + shown)
