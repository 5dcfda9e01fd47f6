"""Regenerate the report images of the docs from a demo run: the top of the quadrotor
report in headless Chromium, and the first page of its PDF rendered by pdfium.

    reachaudit demo --out reachaudit-demo
    python docs/screenshots.py reachaudit-demo

Needs Debian's chromium (/usr/bin/chromium), playwright and pypdfium2
(``pip install playwright pypdfium2``).
"""

from __future__ import annotations

import sys
from pathlib import Path

IMAGES = Path(__file__).parent / "images"
FLAGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run"]


def html_top(report: Path, png: Path) -> None:
    """The first 1300 x 900 px of ``report`` as the browser draws it, offline."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=FLAGS)
        page = browser.new_context(offline=True, viewport={"width": 1300, "height": 900})
        tab = page.new_page()
        tab.goto(report.resolve().as_uri())
        tab.wait_for_timeout(1500)
        tab.screenshot(path=str(png))
        browser.close()


def pdf_first_page(report: Path, png: Path) -> None:
    """Page 1 of ``report`` at 110 dpi."""
    import pypdfium2 as pdfium

    pdf = pdfium.PdfDocument(str(report))
    pdf[0].render(scale=110 / 72).to_pil().save(png)


if __name__ == "__main__":
    demo = Path(sys.argv[1] if len(sys.argv) > 1 else "reachaudit-demo")
    html_top(demo / "quadrotor" / "report.html", IMAGES / "report-top.png")
    pdf_first_page(demo / "quadrotor" / "report.pdf", IMAGES / "report-pdf-page1.png")
    print(f"wrote {IMAGES / 'report-top.png'}, {IMAGES / 'report-pdf-page1.png'}")
