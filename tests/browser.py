"""Opening the HTML reports in headless Chromium (Debian's, driven by Playwright), offline.

:func:`report_page` records every request, console error and page error (and fails on
any script dialog); :func:`zoom_time_axis` drags across the first time panel of a
rendered figure and returns every time panel's x range before and after.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

CHROMIUM = Path("/usr/bin/chromium")
#: The flags the machine needs (no sandbox as root, no background network).
FLAGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]

needs_chromium = pytest.mark.skipif(
    not CHROMIUM.exists(), reason="needs Debian's chromium (apt install chromium)"
)


@dataclass
class Visit:
    """What a page did: its Playwright page, the requests it made, its console errors
    and page errors, and the script dialogs it opened."""

    page: Any
    requests: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    dialogs: list[str] = field(default_factory=list)

    @property
    def external(self) -> list[str]:
        """Requests for anything that is not the file itself or data it holds."""
        return [u for u in self.requests if not u.startswith(("file:", "data:", "blob:"))]


@contextmanager
def report_page(path: Path, width: int = 1300) -> Iterator[Visit]:
    """``path`` opened offline in headless Chromium."""
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=FLAGS)
        context = browser.new_context(offline=True, viewport={"width": width, "height": 1000})
        page = context.new_page()
        visit = Visit(page)
        page.on("request", lambda r: visit.requests.append(r.url))
        page.on("console", lambda m: visit.errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: visit.errors.append(str(e)))

        def dialog(d: Any) -> None:
            visit.dialogs.append(d.message)
            d.dismiss()

        page.on("dialog", dialog)
        page.goto(path.resolve().as_uri())
        try:
            yield visit
        finally:
            browser.close()


def rendered(page: Any, element: str, timeout_ms: int = 60_000) -> float:
    """Scroll figure ``element`` (its placeholder's id) into view, wait until Bokeh has
    drawn it; the time [ms] since navigation at which it was drawn."""
    page.locator(f"#{element}").scroll_into_view_if_needed()
    page.wait_for_selector(f"#{element}[data-rendered]", state="attached", timeout=timeout_ms)
    return float(page.get_attribute(f"#{element}", "data-rendered"))


#: JS: the x ranges of the time panels ("time-panel-<n>") of the figure in element id.
RANGES = """(id) => {
  const el = document.getElementById(id);
  const root = Object.values(Bokeh.index).find((v) => el.contains(v.el));
  const doc = root.model.document;
  const out = [];
  for (let n = 0; ; n++) {
    const p = doc.get_model_by_name(`time-panel-${n}`);
    if (p === null) break;
    out.push([p.x_range.start, p.x_range.end]);
  }
  return out;
}"""

#: JS: the first time panel's frame on the screen: left, top, width, height [px].
FRAME = """(id) => {
  const el = document.getElementById(id);
  const root = Object.values(Bokeh.index).find((v) => el.contains(v.el));
  const model = root.model.document.get_model_by_name("time-panel-0");
  const find = (v) => v.model === model ? v : (v.child_views || []).map(find).find((x) => x);
  const view = find(root);
  const box = view.el.getBoundingClientRect(), f = view.frame.bbox;
  return [box.left + f.left, box.top + f.top, f.width, f.height];
}"""


def zoom_time_axis(page: Any, element: str, frm: float = 0.3, to: float = 0.5) -> tuple:
    """Drag across the first time panel of figure ``element`` from fraction ``frm`` to
    ``to`` of its width (its drag tool zooms into that interval); every time panel's
    (start, end) before and after."""
    before = page.evaluate(RANGES, element)
    left, top, width, height = page.evaluate(FRAME, element)
    y = top + 0.5 * height
    page.mouse.move(left + frm * width, y)
    page.mouse.down()
    page.mouse.move(left + 0.5 * (frm + to) * width, y, steps=5)
    page.mouse.move(left + to * width, y, steps=5)
    page.mouse.up()
    page.wait_for_timeout(300)
    return before, page.evaluate(RANGES, element)


def assert_linked_zoom(before: list, after: list, frm: float = 0.3, to: float = 0.5) -> None:
    """Every panel shows the interval dragged over: the same, inside the old range."""
    assert len(before) >= 2, "a figure with linked time panels has two or more"
    (t0, t1) = before[0]
    want = (t0 + frm * (t1 - t0), t0 + to * (t1 - t0))
    for n, (start, end) in enumerate(after):
        assert start == pytest.approx(want[0], abs=0.02 * (t1 - t0)), (n, after)
        assert end == pytest.approx(want[1], abs=0.02 * (t1 - t0)), (n, after)
