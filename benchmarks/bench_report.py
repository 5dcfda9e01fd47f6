"""How fast a campaign's interactive report opens in a browser, and how large it is.

Run: .venv/bin/python benchmarks/bench_report.py [--flights 200] [--duration 30]
     [--audit DIR] [--repeat 3]

Simulates ``--flights`` quadrotor flights (seeded) and audits them with 2 processes, or
takes the audit already in ``--audit DIR``; then opens ``report.html`` offline in
headless Chromium (Debian's, through Playwright) ``--repeat`` times, a fresh page each
time, and prints per visit: when the campaign overview was drawn (``data-rendered``, ms
since navigation), when the page was read to its end (DOMContentLoaded) and its load
event, and how long the first, a middle and the last flight took to draw once scrolled
to. Also the file's size, BokehJS's share of it, and the mean bytes of a flight's
figure. There is no peer to measure against: the target is absolute (the overview of 200
flights drawn in under 3 s).
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from browser import report_page  # the tests' offline Chromium

from reachaudit.reports.interactive import bokeh_js


def _cli(*args: str) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "reachaudit", *args], capture_output=True, text=True
    )
    if done.returncode not in (0, 1):
        raise RuntimeError(done.stderr[-2000:])


def _audit(flights: int, duration: float) -> Path:
    root = Path(tempfile.mkdtemp(prefix="bench_report_"))
    _cli(
        "simulate",
        "--system",
        "quadrotor",
        "--flights",
        str(flights),
        "--duration",
        str(duration),
        "--seed",
        "21",
        "--out",
        str(root / "logs"),
    )
    logs = sorted(str(p) for p in (root / "logs").glob("*.mcap"))
    start = time.perf_counter()
    _cli(
        "audit",
        *logs,
        "--system",
        "quadrotor",
        "--out",
        str(root / "audit"),
        "--executor",
        "processes",
        "--jobs",
        "2",
    )
    print(f"audit of {flights} flights: {time.perf_counter() - start:.0f} s", flush=True)
    return root / "audit"


def _visit(report: Path, flights: list[str]) -> dict:
    with report_page(report) as visit:
        page = visit.page
        page.wait_for_selector("#overview-figure[data-rendered]", state="attached", timeout=120_000)
        page.wait_for_load_state("load")
        nav = page.evaluate(
            "() => { const n = performance.getEntriesByType('navigation')[0];"
            " return [n.domContentLoadedEventEnd, n.loadEventEnd]; }"
        )
        doc = {
            "overview_drawn_ms": float(page.get_attribute("#overview-figure", "data-rendered")),
            "read_ms": round(nav[0]),
            "load_ms": round(nav[1]),
        }
        for name in flights:
            asked = page.evaluate("() => performance.now()")
            page.locator(f"#{name}").scroll_into_view_if_needed()
            page.wait_for_selector(f"#{name}[data-rendered]", state="attached", timeout=60_000)
            drawn = float(page.get_attribute(f"#{name}", "data-rendered"))
            doc[f"{name}_ms"] = round(drawn - asked) if drawn > asked else "drawn before"
    if visit.errors or visit.external:
        raise RuntimeError(f"console errors {visit.errors}, requests {visit.external}")
    return doc


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flights", type=int, default=200)
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--audit", type=Path, default=None)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    audit = args.audit or _audit(args.flights, args.duration)
    report = audit / "report.html"
    html = report.read_text()
    docs = [
        len(m) for m in re.findall(r'id="flight-\d+-panels-doc">(.*?)</script>', html, flags=re.S)
    ]
    n = len(docs)
    probe = [f"flight-{k}-panels" for k in sorted({1, max(1, n // 2), n})]
    visits = [_visit(report, probe) for _ in range(args.repeat)]
    summary = {
        "flights": n,
        "file_bytes": len(html.encode()),
        "bokehjs_bytes": len(bokeh_js().encode()),
        "mean_flight_figure_bytes": round(statistics.mean(docs)) if docs else 0,
        "visits": visits,
        "median_overview_drawn_ms": statistics.median(v["overview_drawn_ms"] for v in visits),
        "median_load_ms": statistics.median(v["load_ms"] for v in visits),
    }
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
