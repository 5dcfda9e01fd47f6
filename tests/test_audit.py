"""reachaudit audit: cached stages, verdicts, the HTML and PDF reports, CI outputs."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from browser import assert_linked_zoom, needs_chromium, rendered, report_page, zoom_time_axis
from markupsafe import escape
from typer.testing import CliRunner

from reachaudit.cli import app
from reachaudit.pipeline.logwriters import write_log
from reachaudit.replay.campaign import EPOCH_NS, simulate_campaign
from reachaudit.replay.sensors import SENSORS
from reachaudit.replay.simulator import simulate_flight
from reachaudit.systems import load_system

QUAD = load_system("quadrotor")
NASTY = '<script>alert("x")</script>&amp'


SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample" / "quadrotor"


@pytest.fixture(scope="module")
def logs() -> list[Path]:
    """The three bundled quadrotor flights (ground effect and linear drag), as the demo
    audits them."""
    return sorted(SAMPLE.glob("*.mcap"))


@pytest.fixture(scope="module")
def audited(demo: tuple[Path, dict]) -> Path:
    """The demo's audit of :func:`logs`, with its reports (README command 1, run once for
    the test run; read here, copied by the tests that change it)."""
    return demo[0] / "quadrotor"


@pytest.fixture(scope="module")
def another(tmp_path_factory) -> Path:
    """A fourth flight, simulated with the bundled flights' effects."""
    root = tmp_path_factory.mktemp("another")
    simulate_campaign(QUAD, root, flights=1, duration=20.0, seed=21,
                      effects={"ground_effect": 0.4, "linear_drag": 0.3})  # fmt: skip
    (path,) = root.glob("*.mcap")
    return path


def test_audit_writes_every_output(audited: Path) -> None:
    for name in ("report.html", "report.pdf", "manifest.json", "summary.json", "junit.xml",
                 "replay.json", "kernels/omega_0.npz", "kernels/omega_3.npz",
                 "learn/batch_1/disturbance.npz"):  # fmt: skip
        assert (audited / name).exists(), name
    summary = json.loads((audited / "summary.json").read_text())
    assert len(summary["flights"]) == 3
    for per in summary["flights"].values():
        assert set(per) == {"recorded", "standard", "validated"}
        assert all(v["verdict"] in ("PASS", "WARN", "FAIL") for v in per.values())
    manifest = json.loads((audited / "manifest.json").read_text())
    assert {"versions", "settings", "inputs", "timings_s", "cache"} <= set(manifest)
    assert all(len(i["sha256"]) == 64 for i in manifest["inputs"])
    suite = ET.parse(audited / "junit.xml").getroot()
    assert suite.tag == "testsuite" and int(suite.get("tests")) == 9


def test_each_flight_gets_its_calibrated_statement(audited: Path) -> None:
    """Flight 1 (under the prior) has no probability; flight 2 (under batch 1, which
    flights 2 and 3 calibrate) says whether it stayed inside D(x) as flown and bounds its
    probability with flight 3; flight 3 (under batch 2, which it alone calibrates) has
    no other later flight to bound one with; the report shows the sentences and each
    batch's conformal line."""
    info = json.loads((audited / "summary.json").read_text())["flight_info"]
    first, second, third = (info[k]["guarantee"] for k in sorted(info))
    assert first["probability"] is None and "prior D0" in first["how"]
    assert first["inside"]["samples"] > 100 and 0 <= first["inside"]["low"] <= 1
    assert second["own_score"] is not None and 0 <= second["probability"] <= 1
    assert "of the 1 other later flights" in second["how"]
    assert third["own_score"] is not None and third["probability"] is None
    assert "no other later flight" in third["how"]
    html = (audited / "report.html").read_text()
    assert escape(first["sentence"]) in html and escape(third["sentence"].split(";")[0]) in html
    assert "Conformal calibration over whole flights" in html
    assert "(2 later flights," in html and "(1 later flight," in html


def test_flight_k_is_replayed_under_the_safe_set_of_the_flights_before(audited: Path) -> None:
    doc = json.loads((audited / "replay.json").read_text())
    assert doc["plant"] == "learned"
    html = (audited / "report.html").read_text()
    assert "Omega_0" in html and "Omega_1" in html
    summary = json.loads((audited / "summary.json").read_text())
    # the recorded flights dive below K on purpose: the flight as flown fails
    assert all(per["recorded"]["verdict"] == "FAIL" for per in summary["flights"].values())


def test_rerun_reuses_the_cache_and_one_more_log_computes_only_what_is_new(
    logs, another: Path, audited: Path, tmp_path: Path
) -> None:
    import shutil

    out = tmp_path / "a"
    shutil.copytree(audited, out)  # the demo's audit of the three logs, run again
    # the reports are not what is cached: left out here (the demo drew them)
    again = CliRunner().invoke(app, ["audit", *map(str, logs), "--out", str(out),
                                     "--no-reports"])  # fmt: skip
    first = json.loads((audited / "summary.json").read_text())
    assert again.exit_code == int(first["recorded_unsafe"] or first["supervised_unsafe"])
    cache = json.loads((out / "manifest.json").read_text())["cache"]
    assert cache["built"] == {}
    assert cache["reused"] == {"ingest": 3, "learn": 3, "kernel": 4, "replay": 3}
    # the earlier run's report is gone (set aside, then dropped as the run completed), not
    # left beside the new verdicts
    assert not (out / "report.html").exists() and not (out / ".previous").exists()
    more = CliRunner().invoke(app, ["audit", *map(str, logs), str(another), "--out", str(out),
                                    "--no-reports"])  # fmt: skip
    assert more.exit_code in (0, 1), more.output
    cache = json.loads((out / "manifest.json").read_text())["cache"]
    # the new log is read; batches 1 to 3 are recalibrated on it outside the cache
    # (their fits, tables and kernels stay); batch 4, Omega_4 and every replay (the
    # learned plant is now the GP of all four flights) are new
    assert cache["built"] == {"ingest": 1, "learn": 1, "kernel": 1, "replay": 4}, cache
    assert cache["reused"] == {"ingest": 3, "learn": 3, "kernel": 4}, cache


def test_pdf_has_sections_as_bookmarks_and_renders(audited: Path) -> None:
    pypdf = pytest.importorskip("pypdf")
    reader = pypdf.PdfReader(audited / "report.pdf")
    titles = [o.title for o in reader.outline if not isinstance(o, list)]
    assert titles[0] == "Verdicts"
    assert {"Safe sets", "GP disturbance models", "Provenance"} <= set(titles)
    assert sum(t.startswith("Flight ") for t in titles) == 3
    assert len(reader.pages) >= 5
    assert "Verdicts" in reader.pages[0].extract_text()


@pytest.fixture(scope="module")
def hostile(tmp_path_factory) -> Path:
    """An audit of one flight whose log names it with hostile HTML."""
    root = tmp_path_factory.mktemp("hostile")
    truth = simulate_flight(QUAD, {"ground_effect": 0.4}, duration=12.0, seed=4)
    messages = SENSORS["quadrotor_default"](QUAD, truth, np.random.default_rng(1), EPOCH_NS)
    log = write_log(messages, root / "hostile.mcap", "mcap", {"flight_id": NASTY})
    out = root / "h"
    # a coarse grid: what is checked is how the name is shown, not the kernels
    args = ["audit", str(log), "--system", "quadrotor", "--grid", "31,31,15", "--out", str(out)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code in (0, 1), res.output
    return out


def _page_use(page) -> tuple[float, list[float]]:
    """The lowest point any text or image reaches on ``page`` [pt from the bottom], and
    the widths [pt] of the images drawn on it."""
    lows, widths = [], []

    def operator(op, args, cm, tm) -> None:
        if op == b"Do":
            lows.append(cm[5])
            widths.append(cm[0])

    def text(t, cm, tm, font, size) -> None:
        if t.strip():
            lows.append(tm[5] * cm[3] + cm[5])

    page.extract_text(visitor_operand_before=operator, visitor_text=text)
    return min(lows), widths


def test_pdf_figures_take_the_full_width_and_no_page_is_mostly_empty(audited: Path) -> None:
    """Every figure spans the text width (A4 less two 12 mm margins); on every page but
    the last, text or figures reach the lower half."""
    pypdf = pytest.importorskip("pypdf")
    reader = pypdf.PdfReader(audited / "report.pdf")
    full = (210.0 - 2 * 12.0) / 25.4 * 72.0
    figures = 0
    for n, page in enumerate(reader.pages):
        low, widths = _page_use(page)
        height = float(page.mediabox.height)
        if n < len(reader.pages) - 1:
            assert low < 0.5 * height, f"page {n + 1} ends {1 - low / height:.0%} down"
        assert all(w == pytest.approx(full, rel=1e-3) for w in widths), widths
        figures += len(widths)
    assert figures >= 2 + 2  # a figure per flight, the safe sets, the GP


def test_compare_puts_audited_flights_on_one_time_axis(audited: Path, hostile: Path,
                                                        tmp_path: Path) -> None:  # fmt: skip
    """``reachaudit compare``: the flights of one audit by default; flights of two audits
    named with --flight; a folder that is no audit, or a flight that is in none, is a
    clear usage error."""
    out = tmp_path / "cmp"
    res = CliRunner().invoke(app, ["compare", str(audited), "--out", str(out)])
    assert res.exit_code == 0, res.output
    html = (out / "compare.html").read_text()
    ids = list(json.loads((audited / "summary.json").read_text())["flights"])
    assert all(f"{audited.name}/{i}" in html for i in ids)
    assert html.count('class="FAIL"') + html.count('class="PASS"') + html.count(
        'class="WARN"') == 3 * len(ids)  # fmt: skip
    doc = json.loads((out / "compare.json").read_text())
    summary = json.loads((audited / "summary.json").read_text())
    for i in ids:
        assert (
            doc["flights"][f"{audited.name}/{i}"]["sentence"]
            == (summary["flight_info"][i]["sentence"])
        )
    pypdf = pytest.importorskip("pypdf")
    first = " ".join(pypdf.PdfReader(out / "compare.pdf").pages[0].extract_text().split())
    assert "Verdicts" in first and summary["flight_info"][ids[0]]["sentence"][:40] in first
    res = CliRunner().invoke(app, ["compare", str(audited), str(hostile), "--out", str(out)])
    assert res.exit_code == 2 and "share no flight" in res.output
    both = ["--flight", f"{audited.name}/{ids[0]}", "--flight", "_script_alert__x____script__amp"]
    res = CliRunner().invoke(app, ["compare", str(audited), str(hostile), *both, "--out",
                                   str(out)])  # fmt: skip
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(app, ["compare", str(tmp_path), "--out", str(out)])
    assert res.exit_code == 2 and "not an audit's output folder" in " ".join(res.output.split())
    res = CliRunner().invoke(app, ["compare", str(audited), "--flight", "nope", "--out",
                                   str(out)])  # fmt: skip
    assert res.exit_code == 2 and "no flight nope" in " ".join(res.output.split())


@pytest.mark.browser
@needs_chromium
def test_compare_in_a_headless_browser(audited: Path, tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["compare", str(audited), "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    with report_page(tmp_path / "compare.html") as visit:
        rendered(visit.page, "compare-figure")
        before, after = zoom_time_axis(visit.page, "compare-figure")
        assert len(after) == 4
        assert_linked_zoom(before, after)
    assert visit.external == [] and visit.errors == [] and visit.dialogs == []


def test_a_hostile_flight_name_is_text_in_the_html(hostile: Path) -> None:
    """A flight name from a log's metadata is escaped, never markup, in the page and in
    the figures' JSON (which sits in a script element); folder names and element ids
    never come from it."""
    html = (hostile / "report.html").read_text()
    assert NASTY not in html and "<script>alert" not in html
    assert "&lt;script&gt;alert(&#34;x&#34;)&lt;/script&gt;&amp;amp" in html  # the heading
    assert "\\u003cscript\\u003ealert" in html  # the figures' JSON
    from reachaudit.reports.interactive import bokeh_js

    assert "</script" not in bokeh_js().lower()  # the inlined BokehJS cannot end its element
    assert [p.name for p in (hostile / "replay").iterdir()] == ["_script_alert__x____script__amp"]
    pdf = (hostile / "report.pdf").read_bytes()
    assert pdf.startswith(b"%PDF")


@pytest.mark.browser
@needs_chromium
def test_a_hostile_flight_name_stays_text_in_the_browser(hostile: Path) -> None:
    """In the page, the table and the figures the name is shown as text: no script of
    it runs, no element of it exists."""
    with report_page(hostile / "report.html") as visit:
        page = visit.page
        rendered(page, "overview-figure")
        rendered(page, "flight-1-panels")
        assert page.locator("#flight-1 h3").inner_text() == NASTY
        cells = page.locator(".slick-cell", has_text='<script>alert("x")')
        assert cells.count() >= 1  # the sortable table shows it as text
        scripts = page.evaluate("() => document.querySelectorAll('script').length")
        assert scripts == 5  # BokehJS, the loader, the overview and its call, a flight
    assert visit.dialogs == [] and visit.errors == [] and visit.external == []


@pytest.mark.browser
@needs_chromium
def test_report_in_a_headless_browser(audited: Path, tmp_path: Path) -> None:
    """No network request, no console error; the overview and a flight's panels are
    drawn, and zooming the flight's time axis moves every one of its panels."""
    with report_page(audited / "report.html") as visit:
        page = visit.page
        rendered(page, "overview-figure")
        for section in ("overview", "flights", "safe-sets", "gp", "provenance"):
            assert page.locator(f"#{section}").is_visible(), section
        page.locator(".slick-row").nth(1).locator(".slick-cell").first.click()
        page.wait_for_function("() => location.hash === '#flight-2'")  # a row goes to its flight
        rendered(page, "flight-1-panels")
        before, after = zoom_time_axis(page, "flight-1-panels")
        assert len(after) >= 4  # state, V, disturbance, control
        assert_linked_zoom(before, after)
        images = page.locator("img")
        assert images.count() >= 2  # the safe sets and the GP, as PNG
        for i in range(images.count()):
            ok = images.nth(i).evaluate("img => img.complete && img.naturalWidth > 0")
            assert ok, f"image {i} did not render"
        page.screenshot(path=str(tmp_path / "report.png"), full_page=False)  # not in the audit
    assert visit.external == [] and visit.errors == [] and visit.dialogs == []


def test_figures_of_a_campaign_draw_a_spread_of_its_sets() -> None:
    from reachaudit.reports.audit_report import _spread

    assert _spread(4) == [0, 1, 2, 3]
    assert _spread(41) == [0, 8, 16, 24, 32, 40]


def test_a_tampered_or_truncated_cache_entry_is_rebuilt_to_the_clean_result(
    logs, audited: Path, tmp_path: Path
) -> None:
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(audited, out)
    (kernel,) = sorted((out / "cache" / "kernel").glob("*/safe_set.npz"))[:1]
    data = kernel.read_bytes()
    kernel.write_bytes(data[: len(data) // 3])
    for metrics in (out / "cache" / "replay").glob("*/metrics.json"):
        doc = json.loads(metrics.read_text())
        for per in doc.values():
            per.update(violations=0, collisions=0, time_outside_K=0.0, events=[])
        metrics.write_text(json.dumps(doc))
    res = CliRunner().invoke(app, ["audit", *map(str, logs), "--out", str(out), "--no-reports"])
    assert res.exit_code in (0, 1), res.output
    assert "damaged" in " ".join(res.output.split())
    cache = json.loads((out / "manifest.json").read_text())["cache"]
    assert cache["built"] == {"kernel": 1, "replay": 3}, cache
    clean = json.loads((audited / "replay.json").read_text())
    assert json.loads((out / "replay.json").read_text()) == clean
    assert not list((out / "replay").rglob(".index.json"))  # the cache's, not an output


def test_each_flight_has_one_sentence_that_says_what_it_did_and_what_they_would(
    audited: Path,
) -> None:
    """The sentence and the headline, read back against replay.json's figures (the
    recorded flight's exits, each supervisor's), in summary.json, the report's first
    table, JUnit and the PDF's first page; the exit-code rule counts the recorded flight."""
    summary = json.loads((audited / "summary.json").read_text())
    replay = json.loads((audited / "replay.json").read_text())["flights"]
    recorded_fail = False
    for fid, info in summary["flight_info"].items():
        sentence, rec = info["sentence"], replay[fid]["recorded"]
        assert sentence.startswith("The recorded flight")
        if rec["violations"] == 0 and rec["collisions"] == 0:
            assert "stayed in K" in sentence.split(";")[0]
        elif summary["flights"][fid]["recorded"]["verdict"] == "FAIL":
            recorded_fail = True
            n = rec["violations"]
            assert (f"left K {n} times" if n > 2 else "left K") in sentence
            assert f"{rec['worst_depth']:.2g} m deep at most" in sentence
        for kind in ("standard", "validated"):
            assert f"the {kind} supervisor would" in sentence
            if replay[fid][kind]["contractions"]:
                assert f"contracting {replay[fid][kind]['contractions']}" in sentence or (
                    "contracting once" in sentence or "contracting twice" in sentence
                )
    assert summary["recorded_unsafe"] is recorded_fail
    assert summary["unsafe"] is (summary["recorded_unsafe"] or summary["supervised_unsafe"])
    assert summary["headline"].startswith("As recorded, ")
    assert "Exit code 1 when a recorded flight or a supervised replay FAILs" in summary["exit_rule"]
    html = (audited / "report.html").read_text()
    assert 'class="glance"' in html and html.index("glance") < html.index('id="flights"')
    suite = ET.parse(audited / "junit.xml").getroot()
    assert suite.find("properties/property[@name='headline']").get("value") == summary["headline"]
    pypdf = pytest.importorskip("pypdf")
    first = " ".join(pypdf.PdfReader(audited / "report.pdf").pages[0].extract_text().split())
    assert summary["headline"].split(".")[0] in first
    assert "W: the same for a supervisor" in first or "W: the same" in " ".join(
        p.extract_text() for p in pypdf.PdfReader(audited / "report.pdf").pages[:2]
    )


def test_an_exit_and_a_collision_at_once_are_one_event_with_its_unit() -> None:
    from reachaudit.reports.audit_report import event_rows

    e = {"t": 19.78, "cause": "disturbance_outside_D", "detail": "accel: up to 3.1"}
    per = [{"kind": "standard", "events": [e | {"kind": "exit", "depth": 0.012},
                                             e | {"kind": "collision", "depth": 0.0}]}]  # fmt: skip
    (row,) = event_rows(per, "m")
    assert row["kind"] == "collision, exit" and row["depth"] == "0.012 m"


def test_export_writes_an_mcap_per_flight_that_the_mcap_library_reads_back(
    audited: Path, tmp_path: Path
) -> None:
    """Each flight's MCAP, decoded with the mcap library's own ROS 2 decoder: the
    recorded and replayed topics, every replay sample at the log's time (the ingest's
    start plus the trace's t) with the trace's value, and one log message per event of
    replay.json."""
    import polars as pl
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    res = CliRunner().invoke(app, ["export", str(audited), "--out", str(tmp_path / "x"),
                                   "--json"])  # fmt: skip
    assert res.exit_code == 0, res.output
    written = json.loads(res.stdout[res.stdout.index("{") :])
    replay = json.loads((audited / "replay.json").read_text())["flights"]
    starts = {
        f["flight_id"]: f["start_ns"]
        for f in json.loads((audited / "ingest" / "ingest.json").read_text())["flights"]
    }
    assert set(written) == set(replay)
    checked = ["/standard/state/z", "/validated/state/z", "/standard/events",
               "/validated/events", "/audit/summary"]  # fmt: skip
    for fid, doc in written.items():
        seen: dict[str, list[tuple[int, object]]] = {}
        with open(doc["mcap"], "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            topics = {c.topic for c in reader.get_summary().channels.values()}
            # only the topics checked below are decoded (a flight has some 70,000 messages)
            for _, channel, message, decoded in reader.iter_decoded_messages(topics=checked):
                seen.setdefault(channel.topic, []).append((message.log_time, decoded))
        assert {
            "/recorded/state/z",
            "/standard/state/z",
            "/validated/W",
            "/validated/V_L",
            "/validated/D_hi/accel",
            "/standard/control/u",
            "/audit/summary",
        } <= topics
        for run in ("standard", "validated"):
            trace = pl.read_parquet(audited / "replay" / fid / f"{run}.parquet")
            got = seen[f"/{run}/state/z"]
            want_t = starts[fid] + np.round(trace["t"].to_numpy() * 1e9).astype(np.int64)
            assert [t for t, _ in got] == want_t.tolist()
            assert np.allclose([m.data for _, m in got], trace["z"].to_numpy())
            events = replay[fid][run]["events"]
            logged = seen.get(f"/{run}/events", [])
            assert len(logged) == len(events)
            assert all(e["cause"] in m.msg for (_, m), e in zip(logged, events, strict=True))
        (summary,) = seen["/audit/summary"]
        assert json.loads(summary[1].data)["sentence"] == doc["sentence"]
