"""The PDF reports' page flow (fpdf2): sections follow one another, figures take the full
text width, and a block moves to the next page only when it does not fit."""

from __future__ import annotations

import io
import struct

from fpdf import FPDF
from fpdf.fonts import FontFace

from .render import Figure, latin1

#: PDF page margins [mm]: figures take the whole width between them.
MARGIN = 12.0
#: Cell colours of the verdicts (RGB), those of the HTML report's classes.
VERDICT_FILL = {"PASS": (212, 237, 218), "WARN": (255, 238, 186), "FAIL": (248, 200, 204)}


class FlowingPDF:
    """A PDF that flows: sections follow one another on a page and a block (a heading
    with its figure, a figure with its caption) moves to the next page only when it does
    not fit where it would start, so no page is left mostly empty."""

    def __init__(self, title: str) -> None:
        self.pdf = FPDF(orientation="P", unit="mm", format="A4")
        self.pdf.set_margins(MARGIN, MARGIN, MARGIN)
        self.pdf.set_auto_page_break(True, margin=MARGIN)
        self.pdf.set_title(latin1(title))
        self.pdf.add_page()

    def keep(self, height: float) -> None:
        """Start a new page unless ``height`` [mm] fits on this one."""
        if self.pdf.will_page_break(height):
            self.pdf.add_page()

    def heading(self, text: str, level: int = 0, then: float = 0.0) -> None:
        """A bookmarked heading, kept with the ``then`` [mm] that follow it."""
        self.keep(12.0 + then)
        self.pdf.ln(2)
        self.pdf.start_section(latin1(text), level=level)
        self.pdf.set_font("Helvetica", "B", 14 if level == 0 else 11)
        self.pdf.multi_cell(0, 7, latin1(text), new_x="LMARGIN", new_y="NEXT")
        self.pdf.set_font("Helvetica", "", 9)

    def para(self, text: str) -> None:
        self.pdf.set_font("Helvetica", "", 9)
        self.pdf.multi_cell(0, 4.5, latin1(text), new_x="LMARGIN", new_y="NEXT")
        self.pdf.ln(1)

    def figure_height(self, fig: Figure) -> float:
        """The height [mm] of ``fig`` at the full text width."""
        w, h = struct.unpack(">II", fig.png[16:24])  # the PNG header's IHDR size
        return self.pdf.epw * h / w

    def figure(self, fig: Figure, caption: bool = True) -> None:
        """``fig`` at the full width with its caption, together."""
        self.keep(self.figure_height(fig) + (10.0 if caption else 0.0))
        self.pdf.image(io.BytesIO(fig.png), w=self.pdf.epw)
        if caption:
            self.pdf.set_font("Helvetica", "I", 8)
            self.pdf.multi_cell(
                0, 4, latin1(f"{fig.caption}. {fig.how}"), new_x="LMARGIN", new_y="NEXT"
            )
        self.pdf.ln(2)
        self.pdf.set_font("Helvetica", "", 9)

    def table(
        self,
        head: tuple[str, ...],
        rows: list[list[str]],
        widths: tuple[float, ...],
        links: list[int] | None = None,
    ) -> None:
        """A table at the full width (``widths`` are relative), header repeated on each
        page; the first cell of row i links to ``links[i]``; a cell that starts with a
        verdict (PASS, WARN, FAIL) takes its colour, as in the HTML report."""
        self.keep(5.0 * min(len(rows) + 1, 6))
        self.pdf.set_font("Helvetica", "", 8)
        with self.pdf.table(
            col_widths=widths, text_align="LEFT", width=self.pdf.epw, line_height=4.2
        ) as table:
            r = table.row()
            for h in head:
                r.cell(latin1(h))
            for i, row in enumerate(rows):
                r = table.row()
                for j, v in enumerate(row):
                    fill = VERDICT_FILL.get(str(v).split(" ", 1)[0].rstrip(":"))
                    style = None if fill is None else FontFace(fill_color=fill)
                    r.cell(latin1(v), link=links[i] if links and j == 0 else None, style=style)
        self.pdf.ln(2)
        self.pdf.set_font("Helvetica", "", 9)
