"""The audit's reports: one self-contained interactive HTML file, a PDF with the same
sections, and machine-readable ``summary.json`` and ``junit.xml``.

The HTML works offline: its only scripts are the inlined BokehJS and the page's loader,
its figures Bokeh documents in JSON (escaped, :func:`interactive.script_json`) or PNG data
URIs; element ids are numbered, never derived from names found in a log. Every string
from a log goes through jinja2's autoescaping, Bokeh's escaping of tooltip and table text
(HTML) or is reduced to Latin-1 text (PDF).
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..core.executors import Executor, SerialExecutor, every_value, run_stage
from ..core.outputs import write_bytes, write_json
from ..core.progress import Reporter
from ..kernels.safeset import SafeSet
from ..systems.tables import DisturbanceTable
from .figures import disturbance_figure, flight_figure, png_bytes, section_point, slices_figure
from .flight_view import flight_figure as interactive_flight
from .flight_view import flight_height
from .headlines import EXIT_RULE, calibration_line
from .interactive import Embedded, bokeh_js, embed
from .overview import overview_figure, overview_height
from .panels import FlightPanels, flight_panels
from .pdf import FlowingPDF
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


def fmt(value: Any, spec: str) -> str:
    """``value`` formatted with ``spec``; '-' for none."""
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
class FlightFigures:
    """One flight's figures: what the panels show, its number (1-based) and title."""

    index: int
    title: str
    panels: FlightPanels


#: How to read a flight's figure (HTML and PDF).
FLIGHT_HOW = (
    "On one time axis (drag to zoom into an interval; the panels follow each other): the "
    "recorded flight (grey, dotted) against K and its counterfactual re-runs under the "
    "standard (orange, dashed) and the validated (blue, solid) supervisor on the learned "
    "plant, crosses at exits from K with their cause on hover; V of each re-run with the "
    "validated supervisor's critical level V_L; the disturbance the validated supervisor "
    "measured against the band D(x) it judged it with, triangles where it contracted; the "
    "desired and the applied control, shaded where the safe control u* acted. Vertical "
    "dashed lines mark a re-run's exits on every panel. Beside: the re-runs in the plane "
    "of the first two states over the boundary of the safe set they were replayed under."
)
#: The same, for paper: nothing to drag or hover; the events are in the table below.
FLIGHT_HOW_PRINT = (
    "On one time axis: the recorded flight (grey, dotted) against K and its counterfactual "
    "re-runs under the standard (orange, dashed) and the validated (blue, solid) "
    "supervisor, crosses at exits from K (their causes in the table of events); V of each "
    "re-run with the validated supervisor's critical level V_L; the disturbance the "
    "validated supervisor measured against the band D(x), triangles where it contracted; "
    "the desired and the applied control, shaded where the safe control u* acted. Dashed "
    "vertical lines mark a re-run's exits on every panel. Beside: the re-runs in the plane "
    "of the first two states over the boundary of their safe set."
)
#: The symbols, defined where a reader first meets them (HTML and PDF).
TERMS = (
    "K: the states the flight must stay in (l(x) >= 0, from the system file). D(x): the "
    "disturbance bound learned from earlier flights, mu +/- m sigma of the GP. V: the "
    "safety value, V >= 0 on the discriminating kernel, the states from which some control "
    "keeps the state in K whatever disturbance in D(x) acts. W: the same for a supervisor "
    "that decides once per control period and holds its control in between; W >= 0 is "
    "the set the supervisors keep. The standard supervisor lets the flight's own "
    "controller act while W stays >= 0 one period ahead, else applies the safe control "
    "u*. The validated supervisor also compares each measured disturbance with D(x): when "
    "one falls outside the model's reliability margin it raises its critical level V_L "
    "to the current W (a contraction) and keeps W >= V_L from then on."
)


def _render_flight(task: FlightFigures) -> tuple[bytes, Embedded]:
    """Worker: one flight's PNG (for the PDF) and interactive figure (for the HTML)."""
    png = png_bytes(flight_figure(task.panels, task.title))
    item = embed(interactive_flight(task.panels), f"flight-{task.index}-panels",
                 flight_height(task.panels), packed=True)  # fmt: skip
    return png, item


def _figures(result: Any, executor: Executor, reporter: Reporter) -> dict[str, Any]:
    """Every figure of the report, rendered once for HTML and PDF; the per-flight ones
    on ``executor``."""
    system = result.system
    kernel = {k.index: k for k in result.kernels}
    sets: dict[int, SafeSet] = {}
    tasks = []
    for i, f in enumerate(result.flights, start=1):
        if f.omega in kernel and f.omega not in sets:
            sets[f.omega] = SafeSet.load(kernel[f.omega].path)
        safe = sets.get(f.omega)
        tasks.append(FlightFigures(i, f"{f.flight_id}: under Omega_{f.omega}",
                                   flight_panels(system, f, safe)))  # fmt: skip
    labels = [f.flight_id for f in result.flights]
    done = run_stage(executor, _render_flight, tasks, "figures", labels, reporter)
    rendered = every_value(done, labels, "drawing the figures")
    flights = [
        Figure(png, f"{system.tracked or system.state_names[0]} along the flight", FLIGHT_HOW_PRINT)
        for png, _ in rendered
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
    overview = embed(overview_figure(result), "overview-figure", overview_height(result))
    return {"flights": flights, "items": [item for _, item in rendered], "kernels": kernels,
            "gps": gps, "overview": overview}  # fmt: skip


def _ingest_notes(result: Any) -> dict[str, list[str]]:
    """Per flight what ingestion says a reviewer should know: the time taken out of the
    flight (landed, disarmed) and its warnings (envelope, inconsistent estimates)."""
    out = {}
    for f in result.ingested.flights:
        spans = [f"{e['reason']} {max(e['start_s'], 0.0):.2f}-{e['end_s']:.2f} s"
                 for e in f.report.get("excluded", [])]  # fmt: skip
        notes = [f"not flight (the profile's exclude rules): {', '.join(spans)}"] if spans else []
        out[f.flight_id] = notes + list(f.report.get("warnings", []))
    return out


def _rows(result: Any) -> list[dict[str, Any]]:
    """Per flight: id, anchor, the verdicts and metrics per supervisor, formatted."""
    rows = []
    notes = _ingest_notes(result)
    for i, f in enumerate(result.flights, start=1):
        per = []
        for kind in SUPERVISOR_ORDER:
            m = f.metrics.get(kind, {})
            per.append(
                {
                    "kind": kind,
                    "verdict": f.verdicts.get(kind, "-"),
                    "reason": f.reasons.get(kind, ""),
                    "values": [fmt(m.get(key), spec) for key, _, spec in METRICS],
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
                "notes": notes.get(f.flight_id, []),
                "sentence": f.sentence,
                "guarantee": (f.guarantee or {}).get("sentence", ""),
                "events": event_rows(per, result.system.l_unit),
            }
        )
    return rows


def event_rows(per: list[dict[str, Any]], unit: str) -> list[dict[str, str]]:
    """One row per event of every replay: an exit and a collision at the same time with
    the same cause and detail are one event ("exit, collision"); depths with their unit
    and two significant digits."""
    from .headlines import depth_text

    out: list[dict[str, str]] = []
    for s in per:
        merged: dict[tuple[float, str, str], dict[str, Any]] = {}
        for e in s["events"]:
            key = (round(float(e["t"]), 2), str(e["cause"]), str(e["detail"]))
            if key in merged:
                m = merged[key]
                m["kind"] = ", ".join(sorted({*m["kind"].split(", "), str(e["kind"])}))
                m["depth"] = max(m["depth"], float(e["depth"]))
            else:
                merged[key] = {"kind": str(e["kind"]), "depth": float(e["depth"]), "e": e}
        for (t, cause, detail), m in merged.items():
            out.append({"replay": s["kind"], "kind": m["kind"], "t": f"{t:.2f}",
                        "depth": depth_text(m["depth"], unit), "cause": cause,
                        "detail": detail})  # fmt: skip
    return out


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
                    "inside": fmt(c.get("inside_m_sigma"), "{:.1%}"),
                    "rms": fmt(c.get("rms_residual_minus_mu"), "{:.3f}"),
                }
            )
    return out


def _conformal(result: Any) -> list[dict[str, Any]]:
    """Each calibrated batch's line (:func:`~reachaudit.pipeline.learn.calibration_line`)."""
    return [{"batch": b["batch"], "line": calibration_line(b)}
            for b in result.batches if b.get("conformal")]  # fmt: skip


TEMPLATE = "audit.html.j2"


def write_html(result: Any, figures: dict[str, Any], path: Path) -> Path:
    """The self-contained HTML report, written atomically."""
    env = templates()
    html = env.get_template(TEMPLATE).render(
        bokeh=bokeh_js(),
        flight_how=FLIGHT_HOW,
        system=result.system.name,
        rows=_rows(result),
        metrics=[m[1] for m in METRICS],
        figures={
            "flights": figures["items"],
            "overview": figures["overview"],
            "kernels": figures["kernels"],
            "gps": figures["gps"],
        },
        kernels=result.kernels,
        calibration=_calibration(result),
        conformal=_conformal(result),
        failures=result.failures,
        manifest=json.dumps(result.manifest, indent=2),
        plant=result.plant,
        unsafe=result.unsafe,
        headline=headline(result),
        terms=TERMS,
        sentences=[
            (f.name, f"#flight-{i}", f.sentence, f.verdicts)
            for i, f in enumerate(result.flights, start=1)
        ]
        + [(u.name, "#not-audited", u.sentence, {"recorded": u.verdict}) for u in result.unaudited],
        audited=result.flights_audited,
        unaudited=result.unaudited,
        severity=SEVERITY_RULE,
    )
    write_bytes(path, html.encode())
    return path


def write_pdf(result: Any, figures: dict[str, Any], path: Path) -> Path:
    """The PDF report with a bookmark per section and flight, written atomically."""
    doc = FlowingPDF(f"reachaudit safety audit: {result.system.name}")
    pdf = doc.pdf
    doc.heading("Verdicts")
    doc.para(headline(result))
    rows = _rows(result)
    links = [pdf.add_link() for _ in rows]
    doc.table(("flight", "safe set", *SUPERVISOR_ORDER),
              [[r["id"], f"Omega_{r['omega']}", *(s["verdict"] for s in r["supervisors"])]
               for r in rows], (50, 14, 12, 12, 12), links)  # fmt: skip
    for r in rows:
        doc.para(f"{r['id']}: {r['sentence']}")
    for u in result.unaudited:
        doc.para(f"{u.flight_id}: {u.sentence}")
    doc.para(
        f"System {result.system.name}; counterfactual plant: {result.plant}. "
        f"{SEVERITY_RULE} Each flight's name links to its section."
    )
    doc.para(TERMS)
    for u in result.unaudited:
        doc.para(f"Not audited: {u.flight_id}: {u.reason}. The flight as logged: "
                 f"{u.verdict} - {u.verdict_reason}")  # fmt: skip
    for f in result.failures:
        doc.para(f"Could not be audited: {f.get('log', f.get('flight', '?'))}: {f['error']}")
    for row, fig, link in zip(rows, figures["flights"], links, strict=True):
        # text first, then the figure: a flight's text fills what the last one left of a
        # page, and the figure (under half a page) starts the next page only if need be
        doc.heading(f"Flight {row['id']}", then=40.0)
        pdf.set_link(link, page=pdf.page_no(), y=pdf.get_y())
        doc.para(row["sentence"])
        if row["guarantee"]:
            doc.para(row["guarantee"])
        doc.para(f"Log {row['log']}; replayed under Omega_{row['omega']}.")
        for note in row["notes"]:
            doc.para(f"Ingest: {note}")
        for s in row["supervisors"]:
            doc.para(f"{s['kind']}: {s['verdict']} - {s['reason']}")
        doc.table(("metric", *SUPERVISOR_ORDER),
                  [[name, *(s["values"][j] for s in row["supervisors"])]
                   for j, name in enumerate(m[1] for m in METRICS)], (40, 20, 20, 20))  # fmt: skip
        doc.figure(fig)
        if row["events"]:
            doc.table(("replay", "event", "time [s]", "depth", "cause", "detail"),
                      [[e["replay"], e["kind"], e["t"], e["depth"], e["cause"], e["detail"]]
                       for e in row["events"]], (16, 14, 12, 12, 28, 58))  # fmt: skip
    doc.heading("Safe sets", then=doc.figure_height(figures["kernels"]))
    doc.figure(figures["kernels"])
    for k in result.kernels:
        doc.para(k.describe())
    first = figures["gps"][0] if figures["gps"] else None
    doc.heading("GP disturbance models", then=doc.figure_height(first) if first else 0.0)
    for fig in figures["gps"]:
        doc.figure(fig)
    for c in _calibration(result):
        doc.para(
            f"batch {c['batch']} ({c['flights']}), channel {c['channel']}: {c['inside']} of "
            f"held-out flight {c['held_out']} inside mu +/- m sigma."
        )
    for c in _conformal(result):
        doc.para(f"Conformal calibration, batch {c['batch']}: {c['line']}")
    doc.heading("Provenance", then=30.0)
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


#: How a verdict weighs an exit from K (README, report and summary.json say the same).
SEVERITY_RULE = (
    "FAIL: a collision, or an exit from K deeper than what the evidence resolves (the "
    "larger of half a grid cell and twice the state estimate's noise, measured per flight: "
    "flight_info.exit_tolerance); WARN: only exits within that, a contradicted model "
    "(contractions), safe control more than half the time, or a safe set that did not "
    "converge; PASS: none of these. " + EXIT_RULE
)


def headline(result: Any) -> str:
    """The one line a reviewer reads first (:mod:`reachaudit.reports.headlines`); never
    "safe" when nothing was audited."""
    return str(result.headline)


def write_summary(result: Any, out: Path) -> tuple[Path, Path]:
    """``summary.json`` (every verdict) and ``junit.xml`` (a test case per flight and
    supervisor, failures as failures)."""
    flights = {f.flight_id: {k: _summary(f, k) for k in f.verdicts} for f in result.flights}
    info = {
        f.flight_id: {"name": f.name, "log": f.log, "omega": f.omega, "audited": True,
                      "sentence": f.sentence, "exit_tolerance": f.tolerance,
                      "guarantee": f.guarantee}
        for f in result.flights
    }  # fmt: skip
    for u in result.unaudited:
        flights[u.flight_id] = {
            "recorded": {"verdict": u.verdict, "reason": u.verdict_reason,
                         "events": (u.recorded or {}).get("events", [])}
        }  # fmt: skip
        info[u.flight_id] = {"name": u.name, "log": u.log, "audited": False, "reason": u.reason,
                             "sentence": u.sentence}  # fmt: skip
    for fail in result.failures:
        where = str(fail.get("flight", fail.get("log", "?")))
        info.setdefault(where, {"log": fail.get("log", ""), "audited": False,
                                "reason": fail["error"]})  # fmt: skip
    summary = {
        "system": result.system.name,
        "plant": result.plant,
        "flights_audited": result.flights_audited,
        "headline": headline(result),
        "unsafe": result.unsafe,
        "recorded_unsafe": result.recorded_unsafe,
        "supervised_unsafe": result.supervised_unsafe,
        "severity_rule": SEVERITY_RULE,
        "exit_rule": EXIT_RULE,
        "flights": flights,
        "flight_info": info,
        "kernels": [k.record() for k in getattr(result, "kernels", [])],
        "failures": result.failures,
    }
    write_json(out / "summary.json", summary)
    cases = [(f, k) for f in result.flights for k in SUPERVISOR_ORDER if k in f.verdicts]
    suite = ET.Element(
        "testsuite",
        name=f"reachaudit {result.system.name}",
        tests=str(len(cases) + len(result.failures) + len(result.unaudited)),
        failures=str(sum(f.verdicts[k] == "FAIL" for f, k in cases)),
        errors=str(len(result.failures) + len(result.unaudited)),
    )
    props = ET.SubElement(suite, "properties")
    ET.SubElement(props, "property", name="headline", value=headline(result))
    for f, k in cases:
        case = ET.SubElement(suite, "testcase", classname=f.flight_id, name=k)
        if f.verdicts[k] == "FAIL":
            ET.SubElement(case, "failure", message=f.reasons[k])
        said = f"{f.verdicts[k]}: {f.reasons[k]}\n{f.sentence}"
        ET.SubElement(case, "system-out").text = said
    for fail in result.failures:
        case = ET.SubElement(
            suite, "testcase", classname=fail.get("flight", fail.get("log", "?")), name="ingest"
        )
        ET.SubElement(case, "error", message=fail["error"])
    for u in result.unaudited:
        case = ET.SubElement(suite, "testcase", classname=u.flight_id, name="audit")
        ET.SubElement(case, "error", message=f"not audited: {u.reason}")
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
