"""README command 1, ``reachaudit demo``, run once (the ``demo`` fixture) and read by
every test of what its bundled cases show: the quadrotor's and the cart-pole's gap
diagnoses, experiment 2's audit, and the README and reference quoting it as it runs.
(``tests/test_audit.py`` reads its quadrotor audit too.)"""

from __future__ import annotations

import json
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from browser import assert_linked_zoom, needs_chromium, rendered, report_page, zoom_time_axis

from reachaudit.pipeline.gap import SelectionSettings, alarm

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


@pytest.fixture(scope="module")
def bundled_gap(demo: tuple[Path, dict]) -> Path:
    """The gap diagnosis of the bundled quadrotor flights, as the demo writes it."""
    return demo[0] / "quadrotor"


def test_bundled_quadrotor_flights_name_both_effects_with_their_sizes(bundled_gap: Path) -> None:
    """The samples fly ground effect r = 0.4 m and linear drag c = 0.3 1/s."""
    tmp_path = bundled_gap
    doc = json.loads((tmp_path / "gap.json").read_text())
    assert set(doc["selected"]) == {"ground_effect", "linear_drag"}
    assert not any(alarm(ch) for ch in doc["channels"].values())
    assert "rotor: no significant gap" in doc["verdict"]
    # the thresholds it judged with are recorded whole
    assert doc["settings"] == {"safety": True, "selection": SelectionSettings().as_dict()}
    accel = doc["channels"]["accel"]
    assert accel["params"]["ground_effect"]["r"] == pytest.approx(0.4, abs=0.04)
    assert accel["params"]["linear_drag"]["c"] == pytest.approx(0.3, abs=0.04)
    assert accel["explained_fraction"] > 0.85 and not accel["unexplained_significant"]
    # CLI.md: every candidate, best first, with held-out numbers
    first = doc["effects"][0]
    assert first["selected"] and {"heldout_rms_before", "heldout_rms_after"} <= set(first)
    assert doc["where"] and all({"region", "t", "frequency_hz"} & set(w) for w in doc["where"])
    # the rotor channel's command is logged 2 ms late (transport latency): a timing
    # fault is found, not an actuator lag
    assert "actuator_lag" not in doc["selected"]
    assert doc["channels"]["rotor"]["timing_shift_s"] == pytest.approx(-0.002, abs=0.0015)
    # trajectory level: the effects bring 1 s open-loop predictions closer to the log
    one = doc["trajectory"]["open_loop"]["1s"]
    assert one["rms_with_effects"] < 0.7 * one["rms_nominal"]
    # safety level: with the effects in the model the GP has less to cover
    safety = doc["safety"]["accel"]
    assert safety["mean_width_after"] < 0.5 * safety["mean_width_before"]
    assert safety["kernel_volume_after"] >= safety["kernel_volume_before"] - 0.01
    assert {"contractions_before", "contractions_after"} <= set(safety)
    # the reports a person reads
    html = (tmp_path / "gap.html").read_text()
    assert doc["verdict"].split(":")[0] in html and "flight-3-trace" in html
    pypdf = pytest.importorskip("pypdf")
    titles = [o.title for o in pypdf.PdfReader(tmp_path / "gap.pdf").outline]
    assert titles[:2] == ["Verdict", "Candidates"]


@pytest.mark.browser
@needs_chromium
def test_gap_report_in_a_headless_browser(bundled_gap: Path) -> None:
    """The residual maps and a flight's panels are drawn offline with no console error;
    the two maps of a channel zoom together and a flight's time panels follow a zoom."""
    with report_page(bundled_gap / "gap.html") as visit:
        page = visit.page
        rendered(page, "channel-1-map")
        rendered(page, "flight-1-trace")
        before, after = zoom_time_axis(page, "flight-1-trace")
        assert len(after) == 2 * 2 + 1  # per channel residual and what is left; the states
        assert_linked_zoom(before, after)
        assert page.get_attribute("#flight-2-trace", "data-rendered") is None  # closed
        page.locator("#flight-2-trace").locator("xpath=../..").locator("summary").click()
        rendered(page, "flight-2-trace")
    assert visit.external == [] and visit.errors == [] and visit.dialogs == []


def test_bundled_cartpole_runs_name_coulomb_friction(demo: tuple[Path, dict]) -> None:
    doc = json.loads((demo[0] / "cartpole" / "gap.json").read_text())
    assert doc["selected"] == ["coulomb_friction"]
    assert not any(alarm(ch) for ch in doc["channels"].values())
    assert doc["channels"]["force"]["params"]["coulomb_friction"]["mu"] == pytest.approx(
        1.5, abs=0.15
    )


def test_experiment2_audit_fails_the_standard_supervisor_with_its_cause(demo) -> None:
    """The bundled flights of the paper's experiment 2 (a prior ten times too small, a
    bias of -2 m/s^2), audited by the demo: under Omega_0 the standard supervisor trusts
    the prior and hits the floor, FAIL with the cause named in summary.json, junit.xml and
    the report; the validated one sees the disturbance outside D0, contracts and stays in
    K; once the GP has learned the bias (Omega_1) neither leaves K."""
    out = demo[0] / "quadrotor_experiment2"
    assert demo[1]["quadrotor_experiment2"]["supervised_unsafe"]  # audit's exit code 1
    summary = json.loads((out / "summary.json").read_text())
    first, second = summary["flights"].values()
    assert first["standard"]["verdict"] == "FAIL"
    assert "disturbance_outside_D" in first["standard"]["reason"]
    assert {e["cause"] for e in first["standard"]["events"]} == {"disturbance_outside_D"}
    assert first["validated"]["verdict"] != "FAIL" and "contraction" in first["validated"]["reason"]
    assert second["standard"]["verdict"] != "FAIL" and second["validated"]["verdict"] != "FAIL"
    failures = [f.get("message") for f in ET.parse(out / "junit.xml").getroot().iter("failure")]
    assert any("disturbance_outside_D" in message for message in failures)
    assert "accel: up to" in (out / "report.html").read_text()


def test_the_readme_and_the_demo_page_quote_the_demo_as_it_runs(demo) -> None:
    """README command 1's quoted headline and sentence, and the demo's verdict table in
    the audit reference (verdicts and contraction counts, flight by flight), are what
    ``demo --json`` gives now."""
    _, summary = demo
    # the cases in their order, not in the order their processes finished
    assert list(summary) == ["quadrotor", "cartpole", "quadrotor_experiment2"]
    readme = " ".join((ROOT / "README.md").read_text().split())
    quad = summary["quadrotor"]
    assert quad["headline"] in readme
    assert f"quadrotor_s7_f002: {quad['flights']['quadrotor_s7_f002']['sentence']}" in readme
    page = (DOCS / "reference" / "audit.md").read_text()
    table = page[page.index("What the demo finds") :]
    rows = re.findall(r"^\|\s*(.*?)\s*\| (\d) \(Omega_\d[^|]*\| (.*?) \| (.*?) \| (.*?) \|$",
                      table, flags=re.M)  # fmt: skip
    cases, case = iter(summary), ""
    got = []
    for label, flight, *cells in rows:
        case = next(cases) if label else case  # a blank label: the case above
        got.append((case, int(flight)))
        doc = list(summary[case]["flights"].values())[int(flight) - 1]
        for kind, cell in zip(("recorded", "standard", "validated"), cells, strict=True):
            assert cell.split(":")[0] == doc["verdicts"][kind], (case, flight, kind, cell)
        said = re.search(r"(\d+) contractions", cells[2])
        if said:
            assert f"contracting {said.group(1)} times" in doc["sentence"], (case, flight)
    assert got == [(c, i + 1) for c in summary for i in range(len(summary[c]["flights"]))]
