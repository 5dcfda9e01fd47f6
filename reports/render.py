"""What every report shares: the jinja environment of the bundled templates, figures as
data URIs, and text the PDF core fonts can show."""

from __future__ import annotations

import base64
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import jinja2


@lru_cache(maxsize=1)
def templates() -> jinja2.Environment:
    """The environment of ``reports/templates``: autoescaped, undefined names an error."""
    return jinja2.Environment(
        loader=jinja2.PackageLoader("reachaudit.reports", "templates"),
        autoescape=jinja2.select_autoescape(default=True, default_for_string=True),
        undefined=jinja2.StrictUndefined,
    )


@dataclass
class Figure:
    """A rendered figure: PNG bytes, a caption and the sentence on how to read it."""

    png: bytes
    caption: str
    how: str

    @property
    def uri(self) -> str:
        """The PNG as a data URI."""
        return "data:image/png;base64," + base64.b64encode(self.png).decode()


def latin1(text: Any) -> str:
    """Text the PDF core fonts can show (anything else becomes '?')."""
    return str(text).encode("latin-1", "replace").decode("latin-1")
