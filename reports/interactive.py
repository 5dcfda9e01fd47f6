"""What every interactive figure of the HTML reports shares (Bokeh): BokehJS inline,
the embedding of a figure in one offline file, the time panel and the legend.

Each figure is a Bokeh document serialised as JSON inside a ``<script>`` element,
escaped so that no string from a log can close it, or base64 of its gzip; the page
(``templates/_page.html.j2``) renders a figure when it scrolls into view, so a report of
hundreds of flights opens as fast as one of a few. BokehJS is inlined: no CDN, no
network request.

Time panels of one figure share one x range (zoom or pan one, the others follow) and one
crosshair cursor; a drag selects the time interval to zoom into, the wheel zooms once its
tool is switched on in the toolbar, and ``reset`` restores the whole flight.
"""

from __future__ import annotations

import base64
import gzip
import json
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

from bokeh.embed import json_item
from bokeh.model import Model
from bokeh.models import CrosshairTool, Legend, LegendItem, Range1d, Span
from bokeh.plotting import figure
from bokeh.resources import Resources
from bokeh.settings import settings

#: The BokehJS bundles a report needs (plots, widgets, the sortable table).
COMPONENTS = ("bokeh", "bokeh-widgets", "bokeh-tables")
#: Tools of a time panel: drag to zoom into a time interval, pan, wheel zoom along time.
TIME_TOOLS = "xbox_zoom,xpan,xwheel_zoom,reset,save"
#: Verdict colours, as in the static tables.
VERDICT_COLOURS = {"PASS": "#7fc97f", "WARN": "#fdc086", "FAIL": "#e7298a", "-": "#dddddd"}


@lru_cache(maxsize=1)
def bokeh_js() -> str:
    """BokehJS, inline: the report's only script besides its own loader."""
    return "\n".join(Resources(mode="inline", components=list(COMPONENTS)).js_raw)


def script_json(obj: Any) -> str:
    """``obj`` as JSON that cannot end or break out of the ``<script>`` element it sits
    in: ``<``, ``>`` and ``&`` become JSON escapes (which parse back to themselves)."""
    text = json.dumps(obj, separators=(",", ":"), allow_nan=False)
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


@dataclass(frozen=True)
class Embedded:
    """A figure ready for the page: the id of its placeholder, its document (script-safe
    JSON, or base64 of its gzip when ``packed``) and the ``height`` [px] it will take."""

    id: str
    text: str
    height: int
    packed: bool = False

    @property
    def kind(self) -> str:
        """The ``type`` of the script element that holds the document."""
        return "application/gzip+base64" if self.packed else "application/json"


def embed(model: Model, id: str, height: int, packed: bool = False) -> Embedded:
    """``model`` as an :class:`Embedded` figure with placeholder ``id``; ``packed``: its
    document gzipped (a third smaller; a page of many flights reads that much faster)."""
    # Bokeh's document check costs a third of the serialisation (0.15-0.2 s a flight); the
    # figures are fixed code, checked once by tests/test_reports.py, so it is skipped here
    settings.perform_document_validation.set_value(False)
    try:
        text = script_json(json_item(model))
    finally:
        settings.perform_document_validation.unset_value()
    if packed:
        text = base64.b64encode(gzip.compress(text.encode(), 6, mtime=0)).decode()
    return Embedded(id, text, height, packed)


def time_figure(x_range: Range1d, cursor: Span, y_label: str, title: str, height: int = 190) -> Any:
    """A panel on the shared time axis ``x_range`` with the shared ``cursor``."""
    p = figure(
        x_range=x_range,
        height=height,
        sizing_mode="stretch_width",
        tools=TIME_TOOLS,
        active_drag="xbox_zoom",
        title=title,
        y_axis_label=y_label,
        x_axis_label="t [s]",
    )
    p.add_tools(CrosshairTool(overlay=cursor))
    p.toolbar.logo = None
    p.title.text_font_size = "11px"
    return p


def legend(p: Any, items: list[tuple[str, list[Any]]], inside: str | None = None) -> None:
    """A clickable legend (click hides a line) above ``p``, so that every panel's time
    axis keeps the same width; or ``inside`` it at that corner (``"bottom_right"``)."""
    if items:
        box = Legend(
            items=[LegendItem(label=label, renderers=r) for label, r in items],
            orientation="vertical" if inside else "horizontal",
            click_policy="hide",
            label_text_font_size="10px",
            spacing=2 if inside else 8,
            padding=2,
            margin=2,
            background_fill_alpha=0.7,
        )
        if inside:
            box.location = inside
            p.add_layout(box)
        else:
            p.add_layout(box, "above")
