"""The campaign overview at the top of the audit report (Bokeh): the verdict matrix
(flights x recorded / standard / validated; click a cell to go to the flight), the safe
sets' volume and the GP's held-out coverage across batches, the exits and collisions by
cause, and a sortable table of every flight (click a row to go to it)."""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

from bokeh.layouts import column, row
from bokeh.models import (
    ColumnDataSource,
    CustomJS,
    DataTable,
    FactorRange,
    FixedTicker,
    HoverTool,
    NumberFormatter,
    SingleIntervalTicker,
    TableColumn,
    TapTool,
)
from bokeh.plotting import figure

from .interactive import VERDICT_COLOURS, legend

#: The runs the matrix and the table show, in order.
KINDS = ("recorded", "standard", "validated")


def _go_to(source: ColumnDataSource) -> CustomJS:
    """JS: on selection, go to the anchor of the selected row of ``source``."""
    return CustomJS(
        args={"source": source},
        code="const i = cb_obj.indices[0];"
        "if (i !== undefined) { location.hash = source.data.anchor[i]; }",
    )


def _short(text: str, most: int = 160) -> str:
    return text if len(text) <= most else text[: most - 1] + "..."


def _matrix(result: Any) -> Any:
    n = len(result.flights)
    cells: dict[str, list[Any]] = {
        k: [] for k in ("i", "kind", "flight", "verdict", "reason", "colour", "anchor")
    }
    for i, f in enumerate(result.flights, start=1):
        for kind in KINDS:
            v = f.verdicts.get(kind, "-")
            cells["i"].append(i)
            cells["kind"].append(kind)
            cells["flight"].append(f.name)
            cells["verdict"].append(v)
            cells["reason"].append(_short(f.reasons.get(kind, "")))
            cells["colour"].append(VERDICT_COLOURS.get(v, "#dddddd"))
            cells["anchor"].append(f"flight-{i}")
    source = ColumnDataSource(cells)
    p = figure(
        height=200 if n <= 40 else 170,
        sizing_mode="stretch_width",
        y_range=FactorRange(*reversed(KINDS)),
        x_range=(0.5, n + 0.5),
        tools="xpan,xwheel_zoom,reset,tap",
        title="Verdicts, one column per flight: green PASS, amber WARN, pink FAIL "
        "(hover: why; click: go to the flight)",
        x_axis_label="flight",
    )
    cells_r = p.rect(
        "i", "kind", width=0.92, height=0.9, fill_color="colour", line_color=None, source=source
    )
    # the flights' names under their columns (every k-th where there are many), whole ticks
    step = max(1, math.ceil(n / 40))
    ticks = list(range(1, n + 1, step))
    p.xaxis.ticker = FixedTicker(ticks=ticks)
    p.xaxis.major_label_overrides = {i: _short(result.flights[i - 1].name, 24) for i in ticks}
    p.xaxis.major_label_orientation = 0.6 if n > 6 else 0.0
    p.add_tools(
        HoverTool(
            renderers=[cells_r],
            tooltips=[
                ("flight", "@flight"),
                ("run", "@kind"),
                ("verdict", "@verdict"),
                ("why", "@reason"),
            ],
        )
    )
    p.select_one(TapTool).renderers = [cells_r]
    source.selected.js_on_change("indices", _go_to(source))
    p.toolbar.logo = None
    p.grid.visible = False
    return p


def _volumes(result: Any) -> Any:
    ks = result.kernels
    source = ColumnDataSource(
        {
            "k": [k.index for k in ks],
            "volume": [k.volume_fraction for k in ks],
            "w_volume": [
                k.sampled_volume if k.sampled_volume is not None else float("nan") for k in ks
            ],
            "source": [k.source for k in ks],
            "converged": ["yes" if k.converged else "NO" for k in ks],
            "steps": [k.iterations for k in ks],
            "settled": [
                "none" if k.sampled_converged is None else "yes" if k.sampled_converged else "NO"
                for k in ks
            ],
        }
    )
    top = max([k.volume_fraction for k in ks] + [k.sampled_volume or 0.0 for k in ks] + [0.01])
    p = figure(
        height=260,
        width=380,
        title="Safe-set volume across batches",
        x_axis_label="k (Omega_k: after k batches)",
        y_axis_label="fraction of the grid",
        y_range=(0.0, 1.1 * top),  # from zero: a 1.6% change looks like one
        tools="box_zoom,pan,reset,save",
    )
    p.xaxis.ticker = SingleIntervalTicker(interval=max(1, math.ceil(len(ks) / 10)))
    r = p.line("k", "volume", source=source, line_width=1.5, legend_label="V >= 0 (kernel)")
    p.scatter("k", "volume", source=source, size=6)
    p.line(
        "k",
        "w_volume",
        source=source,
        line_width=1.5,
        color="#d62728",
        legend_label="W >= 0 (per-period supervisors)",
    )
    p.scatter("k", "w_volume", source=source, size=6, color="#d62728")
    p.legend.location = "bottom_right"
    p.add_tools(
        HoverTool(
            renderers=[r],
            tooltips=[
                ("Omega", "@k (@source)"),
                ("V >= 0", "@volume{0.000}"),
                ("V converged", "@converged after @steps steps"),
                ("W >= 0", "@w_volume{0.000} (settled: @settled)"),
            ],
        )
    )
    p.toolbar.logo = None
    return p


def _coverage(result: Any) -> Any:
    m = float(result.manifest.get("settings", {}).get("m", 2.0))
    nominal = math.erf(m / math.sqrt(2.0))
    p = figure(
        height=260,
        width=380,
        y_range=(0, 1.05),
        title=f"GP coverage (held out, mu +/- {m:g} sigma)",
        x_axis_label="batch",
        y_axis_label="fraction inside",
        tools="box_zoom,pan,reset,save",
    )
    p.xaxis.ticker = SingleIntervalTicker(interval=max(1, math.ceil(len(result.batches) / 10)))
    per: dict[str, dict[str, list[Any]]] = {}
    for b in result.batches:
        cal = b.get("calibration") or {}
        for channel, c in (cal.get("channels") or {}).items():
            if c.get("inside_m_sigma") is not None:
                d = per.setdefault(channel, {"batch": [], "inside": [], "flight": []})
                d["batch"].append(b["batch"])
                d["inside"].append(c["inside_m_sigma"])
                d["flight"].append(str(cal.get("flight", "-")))
    items = []
    for j, (channel, d) in enumerate(per.items()):
        source = ColumnDataSource(d)
        colour = ("#0072B2", "#009E73", "#CC79A7", "#E69F00")[j % 4]
        r = p.line("batch", "inside", source=source, line_color=colour, line_width=1.5)
        p.scatter("batch", "inside", source=source, color=colour, size=6)
        p.add_tools(
            HoverTool(
                renderers=[r],
                tooltips=[
                    ("channel", channel),
                    ("batch", "@batch"),
                    ("held-out flight", "@flight"),
                    ("inside", "@inside{0.0%}"),
                ],
            )
        )
        items.append((f"d_{channel}", [r]))
    nominal_line = p.line(
        [0, max(len(result.batches), 1)], [nominal, nominal], line_dash="dashed", line_color="black"
    )
    legend(p, [*items, (f"Gaussian {nominal:.1%}", [nominal_line])], inside="bottom_right")
    p.toolbar.logo = None
    return p


def _causes(result: Any) -> Any:
    counts: Counter[tuple[str, str]] = Counter()
    for f in result.flights:
        for kind in KINDS:
            for e in f.metrics.get(kind, {}).get("events", []):
                counts[(str(e["cause"]), kind)] += 1
    factors = sorted(counts) or [("none", k) for k in KINDS]
    source = ColumnDataSource(
        {
            "x": factors,
            "n": [counts.get(x, 0) for x in factors],
            "colour": [
                {"recorded": "#555555", "standard": "#D55E00", "validated": "#0072B2"}[k]
                for _, k in factors
            ],
        }
    )
    p = figure(
        height=260,
        sizing_mode="stretch_width",
        x_range=FactorRange(*factors),
        title="Exits from K and collisions, by cause and run",
        y_axis_label="events",
        tools="reset,save",
    )
    r = p.vbar(x="x", top="n", width=0.8, fill_color="colour", line_color=None, source=source)
    p.add_tools(HoverTool(renderers=[r], tooltips=[("cause, run", "@x"), ("events", "@n")]))
    p.xaxis.major_label_orientation = 0.6
    p.toolbar.logo = None
    return p


def _table(result: Any) -> DataTable:
    data: dict[str, list[Any]] = {k: [] for k in ("flight", "omega", "anchor")}
    for kind in KINDS:
        data[kind] = []
        data[f"exits_{kind}"] = []
    for key in ("min_V_standard", "min_V_validated", "contractions", "safe_fraction"):
        data[key] = []
    for i, f in enumerate(result.flights, start=1):
        data["flight"].append(f.name)
        data["omega"].append(f.omega)
        data["anchor"].append(f"flight-{i}")
        for kind in KINDS:
            m = f.metrics.get(kind, {})
            data[kind].append(f.verdicts.get(kind, "-"))
            data[f"exits_{kind}"].append(int(m.get("violations", 0)) + int(m.get("collisions", 0)))
        for kind in ("standard", "validated"):
            v = f.metrics.get(kind, {}).get("min_V")
            data[f"min_V_{kind}"].append(float("nan") if v is None else v)
        data["contractions"].append(int(f.metrics.get("validated", {}).get("contractions", 0)))
        data["safe_fraction"].append(
            float(f.metrics.get("validated", {}).get("safe_control_fraction") or 0.0)
        )
    source = ColumnDataSource(data)
    three = NumberFormatter(format="0.000")
    cols = [
        TableColumn(field="flight", title="flight", width=220),
        TableColumn(field="omega", title="Omega", width=50),
        *[TableColumn(field=k, title=k, width=70) for k in KINDS],
        *[TableColumn(field=f"exits_{k}", title=f"exits {k}", width=80) for k in KINDS],
        TableColumn(field="min_V_standard", title="min V standard", formatter=three, width=90),
        TableColumn(field="min_V_validated", title="min V validated", formatter=three, width=90),
        TableColumn(field="contractions", title="contractions", width=80),
        TableColumn(
            field="safe_fraction",
            title="u* fraction",
            formatter=NumberFormatter(format="0.0%"),
            width=70,
        ),
    ]
    source.selected.js_on_change("indices", _go_to(source))
    return DataTable(
        source=source,
        columns=cols,
        sortable=True,
        reorderable=False,
        index_position=None,
        autosize_mode="none",
        height=min(420, 30 + 26 * len(result.flights)),
        sizing_mode="stretch_width",
        name="flights-table",
    )


def overview_figure(result: Any) -> Any:
    """The overview of an audit (:class:`reachaudit.audit.AuditResult`)."""
    return column(
        _matrix(result),
        row(_volumes(result), _coverage(result), _causes(result), sizing_mode="stretch_width"),
        _table(result),
        sizing_mode="stretch_width",
    )


def overview_height(result: Any) -> int:
    """The pixels :func:`overview_figure` takes."""
    return 170 + 290 + min(420, 30 + 26 * len(result.flights)) + 40
