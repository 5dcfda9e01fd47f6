"""The audit's reports: one self-contained HTML file, a PDF with the same content, and
machine-readable ``summary.json`` and ``junit.xml``.

The HTML works offline: no script, no external resource; figures are PNG data URIs and
element ids are numbered, never derived from names found in a log. Every string from a
log goes through jinja2's autoescaping (HTML) or is reduced to Latin-1 text (PDF).
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

from fpdf import FPDF

from ..core.executors import Executor, SerialExecutor, every_value, run_stage
from ..core.outputs import write_bytes, write_json
from ..core.progress import Reporter
from ..kernels.safeset import SafeSet
from ..systems.tables import DisturbanceTable
from .figures import (
    disturbance_figure,
    png_bytes,
    section_point,
    slices_figure,
    trajectory_figure,
)
from .render import Figure, latin1, templates

SUPERVISOR_ORDER = ("recorded", "standard", "validated")
METRICS = (
    ("violations", "exits from K", "{:d}"),
    ("time_outside_K", "time outside K [s]", "{:.2f}"),
    ("worst_depth", "worst depth", "{:.3f}"),
    ("collisions", "collisions", "{:d}"),
    ("min_V", "min V", "{:.3f}"),
    ("safe_control_fraction", "safe control", "{:.1%}"),
    ("switches", "switches", "{:d}"),
    ("contractions", "contractions", "{:d}"),
    ("final_V_L", "final V_L", "{:.3f}"),
    ("tracking_cost", "tracking cost", "{:.4f}"),
    ("plant", "plant", "{}"),
)


def _fmt(value: Any, spec: str) -> str:
    if value is None:
        return "-"
    try:
        return spec.format(value)
    except (ValueError, TypeError):
        return str(value)


#: At most this many safe sets or GP batches are drawn in one figure (a campaign has one
#: per flight): the first, the last and evenly spaced ones between.
MOST_CURVES = 6


def _spread(n: int, most: int = MOST_CURVES) -> list[int]:
    """Indices of at most ``most`` of ``n`` items, first and last included."""
    if n <= most:
        return list(range(n))
    return sorted({round(i * (n - 1) / (most - 1)) for i in range(most)})


@dataclass(frozen=True)
class FigureTask:
    """One flight's trace figure: its title and the traces per run."""

    title: str
    traces: dict[str, Any]


def _flight_png(system: Any, task: FigureTask) -> bytes:
    """Worker: one flight's trace figure as PNG bytes."""
    return png_bytes(trajectory_figure(system, task.traces, task.title, shade="validated"))


def _figures(result: Any, executor: Executor, reporter: Reporter) -> dict[str, Any]:
    """Every figure of the report, rendered once for HTML and PDF; the per-flight ones
    on ``executor``."""
    system = result.system
    tasks = [
        FigureTask(f"{f.flight_id}: under Omega_{f.omega}",
                   {k: f.traces[k] for k in ("recorded", "standard", "validated")})
        for f in result.flights
    ]  # fmt: skip
    labels = [f.flight_id for f in result.flights]
    done = run_stage(executor, partial(_flight_png, system), tasks, "figures", labels, reporter)
    pngs = every_value(done, labels, "drawing the figures")
    flights = [
        Figure(
            png,
            f"{system.tracked or system.state_names[0]} along the flight",
            "The recorded flight (grey) against K (dashed) and its counterfactual re-runs "
            "under the standard (red) and the validated (blue) supervisor on the learned "
            "plant; shading marks where the validated supervisor applied the safe control, "
            "triangles its contractions.",
        )
        for png in pngs
    ]
    shown = [result.kernels[i] for i in _spread(len(result.kernels))]
    sets = {f"Omega_{k.index} ({k.source})": (SafeSet.load(k.path), 0.0) for k in shown}
    first = next(iter(sets.values()))[0]
    fixed = section_point(system, first, (0, 1))
    where = ", ".join(f"{first.grid.names[i]} = {v:g}" for i, v in fixed.items())
    kernels = Figure(
        png_bytes(slices_figure(sets, (0, 1), fixed, f"Safe sets at {where}")),
        "The safe sets Omega_k on a 2-D section"
        + (
            ""
            if len(shown) == len(result.kernels)
            else f" ({len(shown)} of {len(result.kernels)}: first, last, evenly between)"
        ),
        "Each curve is the boundary {V = 0} of one safe set: inside it the supervisor lets "
        "the task control act, on it the safe control takes over; sets learned from more "
        "flights should grow from the prior's and settle.",
    )
    gps = []
    tables = {
        f"batch {b['batch']}": DisturbanceTable.load(Path(b["table"]) / "disturbance.npz", system)
        for b in (result.batches[i] for i in _spread(len(result.batches)))
    }
    for channel in system.learned_channels:
        if tables and all(channel in t.channels for t in tables.values()):
            gps.append(
                Figure(
                    png_bytes(
                        disturbance_figure(
                            system, tables, channel, f"GP disturbance model, channel {channel}"
                        )
                    ),
                    f"Learned disturbance d_{channel}",
                    "Mean and mu +/- m sigma band of each batch's GP along the first input state "
                    "(the others at 0 or mid-range), against the prior bound D0 (dotted): the "
                    "band is the D(x) the safe sets are computed with.",
                )
            )
    return {"flights": flights, "kernels": kernels, "gps": gps}


def _rows(result: Any) -> list[dict[str, Any]]:
    """Per flight: id, anchor, the verdicts and metrics per supervisor, formatted."""
    rows = []
    for i, f in enumerate(result.flights, start=1):
        per = []
        for kind in SUPERVISOR_ORDER:
            m = f.metrics.get(kind, {})
            per.append(
                {
                    "kind": kind,
                    "verdict": f.verdicts.get(kind, "-"),
                    "reason": f.reasons.get(kind, ""),
                    "values": [_fmt(m.get(key), spec) for key, _, spec in METRICS],
                    "events": m.get("events", []),
                }
            )
        rows.append(
            {
                "id": f.flight_id,
                "name": f.name,
                "anchor": f"flight-{i}",
                "log": f.log,
                "omega": f.omega,
                "supervisors": per,
            }
        )
    return rows


def _calibration(result: Any) -> list[dict[str, Any]]:
    out = []
    for b in result.batches:
        cal = b.get("calibration") or {}
        for channel, c in (cal.get("channels") or {}).items():
            out.append(
                {
                    "batch": b["batch"],
                    "flights": ", ".join(b["flights"]),
                    "held_out": cal.get("flight", "-"),
                    "channel": channel,
                    "inside": _fmt(c.get("inside_m_sigma"), "{:.1%}"),
                    "rms": _fmt(c.get("rms_residual_minus_mu"), "{:.3f}"),
                }
            )
    return out


TEMPLATE = "audit.html.j2"


def write_html(result: Any, figures: dict[str, Any], path: Path) -> Path:
    """The self-contained HTML report, written atomically."""
    env = templates()
    html = env.get_template(TEMPLATE).render(
        system=result.system.name,
        rows=_rows(result),
        metrics=[m[1] for m in METRICS],
        figures=figures,
        kernels=result.kernels,
        calibration=_calibration(result),
        failures=result.failures,
        manifest=json.dumps(result.manifest, indent=2),
        plant=result.plant,
        unsafe=result.unsafe,
    )
    write_bytes(path, html.encode())
    return path


def write_pdf(result: Any, figures: dict[str, Any], path: Path) -> Path:
    """The PDF report with a bookmark per section, written atomically."""
    import io

    pdf = FPDF(orientation="P", unit="mm", format="A4")
    pdf.set_auto_page_break(True, margin=15)
    pdf.set_title(latin1(f"reachaudit safety audit: {result.system.name}"))
    pdf.add_page()

    def heading(text: str, level: int = 0) -> None:
        pdf.start_section(latin1(text), level=level)
        pdf.set_font("Helvetica", "B", 14 if level == 0 else 11)
        pdf.multi_cell(0, 7, latin1(text), new_x="LMARGIN", new_y="NEXT")
        pdf.set_font("Helvetica", "", 9)

    def para(text: str) -> None:
        pdf.set_font("Helvetica", "", 9)
        pdf.multi_cell(0, 4.5, latin1(text), new_x="LMARGIN", new_y="NEXT")
        pdf.ln(1)

    def figure(fig: Figure) -> None:
        pdf.image(io.BytesIO(fig.png), w=180)
        pdf.set_font("Helvetica", "I", 8)
        pdf.multi_cell(0, 4, latin1(f"{fig.caption}. {fig.how}"), new_x="LMARGIN", new_y="NEXT")
        pdf.ln(2)
        pdf.set_font("Helvetica", "", 9)

    heading("Verdicts")
    para(
        f"System {result.system.name}; counterfactual plant: {result.plant}. "
        "FAIL: the flight left K or collided; WARN: it stayed safe but the model was "
        "contradicted or the safe control dominated; PASS: neither."
    )
    rows = _rows(result)
    links = [pdf.add_link() for _ in rows]
    with pdf.table(col_widths=(60, 30, 30, 30), text_align="LEFT") as table:
        head = table.row()
        for h in ("flight", *SUPERVISOR_ORDER):
            head.cell(h)
        for row, link in zip(rows, links, strict=True):
            r = table.row()
            r.cell(latin1(row["id"]), link=link)
            for s in row["supervisors"]:
                r.cell(s["verdict"])
    for row, fig, link in zip(rows, figures["flights"], links, strict=True):
        pdf.add_page()
        pdf.set_link(link, page=pdf.page_no())
        heading(f"Flight {row['id']}")
        para(f"Log {row['log']}; replayed under Omega_{row['omega']}.")
        figure(fig)
        with pdf.table(text_align="LEFT", col_widths=(30, 14, 14, 14)) as table:
            head = table.row()
            for h in ("metric", *SUPERVISOR_ORDER):
                head.cell(h)
            for j, name in enumerate(m[1] for m in METRICS):
                r = table.row()
                r.cell(name)
                for s in row["supervisors"]:
                    r.cell(latin1(s["values"][j]))
        for s in row["supervisors"]:
            para(f"{s['kind']}: {s['verdict']} - {s['reason']}")
        events = [(s["kind"], e) for s in row["supervisors"] for e in s["events"]]
        if events:
            with pdf.table(text_align="LEFT", col_widths=(16, 14, 12, 12, 26, 70)) as table:
                head = table.row()
                for h in ("replay", "event", "time [s]", "depth", "cause", "detail"):
                    head.cell(h)
                for kind, e in events:
                    r = table.row()
                    for v in (kind, e["kind"], f"{e['t']:.2f}", f"{e['depth']:.3f}", e["cause"],
                              e["detail"]):  # fmt: skip
                        r.cell(latin1(str(v)))
    pdf.add_page()
    heading("Safe sets")
    figure(figures["kernels"])
    for k in result.kernels:
        para(
            f"Omega_{k.index} ({k.source}): volume {k.volume_fraction:.3f} of the grid, "
            f"{'converged' if k.converged else 'NOT converged'} after {k.iterations} steps."
        )
    pdf.add_page()
    heading("GP disturbance models")
    for fig in figures["gps"]:
        figure(fig)
    for c in _calibration(result):
        para(
            f"batch {c['batch']} ({c['flights']}), channel {c['channel']}: {c['inside']} of "
            f"held-out flight {c['held_out']} inside mu +/- m sigma."
        )
    pdf.add_page()
    heading("Provenance")
    pdf.set_font("Courier", "", 7)
    pdf.multi_cell(
        0, 3.2, latin1(json.dumps(result.manifest, indent=1)), new_x="LMARGIN", new_y="NEXT"
    )
    write_bytes(path, bytes(pdf.output()))
    return path


def _summary(flight: Any, kind: str) -> dict[str, Any]:
    """One replay's verdict, why, and its exits and collisions with their causes."""
    events = flight.metrics.get(kind, {}).get("events", [])
    return {"verdict": flight.verdicts[kind], "reason": flight.reasons[kind], "events": events}


def write_summary(result: Any, out: Path) -> tuple[Path, Path]:
    """``summary.json`` (every verdict) and ``junit.xml`` (a test case per flight and
    supervisor, failures as failures)."""
    summary = {
        "system": result.system.name,
        "plant": result.plant,
        "unsafe": result.unsafe,
        "flights": {f.flight_id: {k: _summary(f, k) for k in f.verdicts} for f in result.flights},
        "failures": result.failures,
    }
    write_json(out / "summary.json", summary)
    cases = [(f, k) for f in result.flights for k in SUPERVISOR_ORDER if k in f.verdicts]
    suite = ET.Element(
        "testsuite",
        name=f"reachaudit {result.system.name}",
        tests=str(len(cases) + len(result.failures)),
        failures=str(sum(f.verdicts[k] == "FAIL" for f, k in cases)),
        errors=str(len(result.failures)),
    )
    for f, k in cases:
        case = ET.SubElement(suite, "testcase", classname=f.flight_id, name=k)
        if f.verdicts[k] == "FAIL":
            ET.SubElement(case, "failure", message=f.reasons[k])
        elif f.verdicts[k] == "WARN":
            ET.SubElement(case, "system-out").text = f"WARN: {f.reasons[k]}"
    for fail in result.failures:
        case = ET.SubElement(
            suite, "testcase", classname=fail.get("flight", fail.get("log", "?")), name="ingest"
        )
        ET.SubElement(case, "error", message=fail["error"])
    xml = ET.tostring(suite, encoding="utf-8", xml_declaration=True)
    write_bytes(out / "junit.xml", xml)
    return out / "summary.json", out / "junit.xml"


def write_reports(
    result: Any, executor: Executor | None = None, reporter: Reporter | None = None
) -> dict[str, Path]:
    """All reports of an audit into its output folder; the per-flight figures are drawn
    on ``executor`` (default: here)."""
    figures = _figures(result, executor or SerialExecutor(), reporter or Reporter())
    out = result.out
    summary, junit = write_summary(result, out)
    return {
        "html": write_html(result, figures, out / "report.html"),
        "pdf": write_pdf(result, figures, out / "report.pdf"),
        "summary": summary,
        "junit": junit,
    }
