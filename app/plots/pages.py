"""Typesetting on A4 matplotlib figures: headings, label–value facts, tables, paragraphs and
images laid out from the top of a page down, for documents rendered to PDF
(:func:`app.plots.render_pdf`).

Text is measured with matplotlib's own font metrics (DejaVu Sans, the font the PDF
embeds), so lines wrap where they would overflow and a block that does not fit the page
starts the next one; a table continued on the next page repeats its header. Lengths are in
inches from the page's bottom-left corner.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from matplotlib.figure import Figure
from matplotlib.font_manager import FontProperties
from matplotlib.lines import Line2D
from matplotlib.textpath import text_to_path
from numpy.typing import NDArray

PAGE_W, PAGE_H = 8.27, 11.69  # A4
LEFT, RIGHT, TOP, BOTTOM = 0.75, 0.75, 0.85, 0.8
WIDTH = PAGE_W - LEFT - RIGHT
#: Width of the label column of :meth:`Pages.facts`.
LABEL_W = 2.0
BODY, SMALL, HEAD, TABLE = 9.0, 7.5, 11.0, 8.5
INK, MUTED, RULE = "0.05", "0.35", "0.6"
#: Space between a cell's text and the next column.
GUTTER = 0.1

Align = Literal["left", "right"]


def font(size: float = BODY, weight: str = "normal", mono: bool = False) -> FontProperties:
    return FontProperties(
        family="DejaVu Sans Mono" if mono else "DejaVu Sans", size=size, weight=weight
    )


def text_width(text: str, prop: FontProperties) -> float:
    """Width of one line of ``text`` in inches, as the PDF draws it."""
    width, _height, _descent = text_to_path.get_text_width_height_descent(text, prop, ismath=False)
    return float(width) / 72.0


def line_height(size: float) -> float:
    return size * 1.4 / 72.0


def wrap(text: str, width: float, prop: FontProperties) -> list[str]:
    """Lines of ``text`` no wider than ``width`` inches, broken at spaces (and at the given
    newlines); a word longer than a line, such as a hash, is cut where it must be."""
    lines: list[str] = []
    for paragraph in text.split("\n"):
        line = ""
        for word in paragraph.split(" "):
            candidate = f"{line} {word}" if line else word
            if text_width(candidate, prop) <= width:
                line = candidate
                continue
            if line:
                lines.append(line)
            while len(word) > 1 and text_width(word, prop) > width:
                cut = len(word) - 1
                while cut > 1 and text_width(word[:cut], prop) > width:
                    cut -= 1
                lines.append(word[:cut])
                word = word[cut:]
            line = word
        lines.append(line)
    return lines


@dataclass(frozen=True)
class Column:
    """A table column: its header (``\\n`` breaks it), width in inches and alignment."""

    title: str
    width: float
    align: Align = "left"


class Pages:
    """A document's A4 pages, filled from the top down."""

    def __init__(self) -> None:
        self.figures: list[Figure] = []
        self.y = 0.0
        self.new_page()

    @property
    def fig(self) -> Figure:
        return self.figures[-1]

    def new_page(self) -> None:
        self.figures.append(Figure(figsize=(PAGE_W, PAGE_H)))
        self.y = PAGE_H - TOP

    def need(self, height: float) -> None:
        """Start a new page unless ``height`` inches still fit above the bottom margin."""
        if self.y - height < BOTTOM:
            self.new_page()

    # ------------------------------------------------------------------ primitives

    def text(
        self,
        x: float,
        y: float,
        text: str,
        prop: FontProperties,
        color: str = INK,
        ha: Align = "left",
        fig: Figure | None = None,
    ) -> None:
        """``text`` with its baseline at (x, y), as written: never parsed as math text, for
        user text (a device name, a note) may hold ``$`` signs, and the lines were measured
        (:func:`text_width`) without math."""
        (fig or self.fig).text(
            x / PAGE_W,
            y / PAGE_H,
            text,
            fontproperties=prop,
            color=color,
            ha=ha,
            va="baseline",
            parse_math=False,
        )

    def rule(self, y: float, lw: float = 0.6, fig: Figure | None = None) -> None:
        target = fig or self.fig
        xs = [LEFT / PAGE_W, 1 - RIGHT / PAGE_W]
        target.add_artist(
            Line2D(xs, [y / PAGE_H] * 2, lw=lw, color=RULE, transform=target.transFigure)
        )

    # ------------------------------------------------------------------ blocks

    def title(self, title: str, subtitle: str) -> None:
        self.y -= 0.3
        self.text(LEFT, self.y, title, font(18, "bold"))
        self.y -= 0.32
        for line in wrap(subtitle, WIDTH, font(11.5)):
            self.text(LEFT, self.y, line, font(11.5))
            self.y -= line_height(11.5)
        self.y -= 0.05

    def section(self, name: str, keep: float = 4 * line_height(BODY)) -> None:
        """A heading with a rule, kept on one page with ``keep`` inches of what follows."""
        self.need(0.5 + keep)
        self.y -= 0.3
        self.text(LEFT, self.y, name, font(HEAD, "bold"))
        self.y -= 0.08
        self.rule(self.y)
        self.y -= line_height(BODY) + 0.02

    def paragraph(self, text: str, size: float = SMALL, color: str = MUTED) -> None:
        prop = font(size)
        for line in wrap(text, WIDTH, prop):
            self.need(line_height(size))
            self.text(LEFT, self.y, line, prop, color)
            self.y -= line_height(size)
        self.y -= 0.04

    def facts(self, rows: Sequence[tuple[str, str]], mono: Sequence[str] = ()) -> None:
        """Label–value lines, both wrapped in their columns; values of the labels in
        ``mono`` in a monospaced font (hashes)."""
        label_prop = font(BODY, "bold")
        lh = line_height(BODY)
        for label, value in rows:
            prop = font(BODY - 1, mono=True) if label in mono else font(BODY)
            labels = wrap(label, LABEL_W - GUTTER, label_prop)
            values = wrap(value, WIDTH - LABEL_W, prop)
            self.need(max(len(labels), len(values)) * lh)
            for k, line in enumerate(labels):
                self.text(LEFT, self.y - k * lh, line, label_prop, MUTED)
            for k, line in enumerate(values):
                self.text(LEFT + LABEL_W, self.y - k * lh, line, prop)
            self.y -= max(len(labels), len(values)) * lh + 0.02

    def table(self, columns: Sequence[Column], rows: Sequence[Sequence[str]]) -> None:
        """A table: a bold header over a rule, then rows whose cells wrap in their column."""
        head_prop, cell_prop = font(TABLE, "bold"), font(TABLE)
        lh = line_height(TABLE)
        heads = [wrap(c.title, c.width - GUTTER, head_prop) for c in columns]
        n_head = max(len(h) for h in heads)
        head_h = n_head * lh + 0.12

        def header() -> None:
            for i, lines in enumerate(heads):
                # Bottom-aligned: a one-line header sits on the same line as the others' last.
                first = n_head - len(lines)
                for k, line in enumerate(lines):
                    self._cell(columns, i, self.y - (first + k) * lh, line, head_prop, MUTED)
            self.y -= (n_head - 1) * lh + 0.07
            self.rule(self.y, lw=0.4)
            self.y -= lh

        self.need(head_h + lh)
        header()
        for row in rows:
            cells = [
                wrap(text, c.width - GUTTER, cell_prop)
                for c, text in zip(columns, row, strict=True)
            ]
            height = max(len(c) for c in cells) * lh
            if self.y - height + lh < BOTTOM:
                self.new_page()
                header()
            for i, lines in enumerate(cells):
                for k, line in enumerate(lines):
                    self._cell(columns, i, self.y - k * lh, line, cell_prop, INK)
            self.y -= height
        self.y -= 0.08

    def _cell(
        self,
        columns: Sequence[Column],
        i: int,
        y: float,
        text: str,
        prop: FontProperties,
        color: str,
    ) -> None:
        x0 = LEFT + sum(c.width for c in columns[:i])
        column = columns[i]
        if column.align == "right":
            self.text(x0 + column.width - GUTTER, y, text, prop, color, ha="right")
        else:
            self.text(x0, y, text, prop, color)

    def image(self, pixels: NDArray[np.uint8], title: str, caption: str, max_height: float) -> None:
        """An image under a heading and a caption, at most ``max_height`` inches tall and
        the text's width wide, its aspect kept; on the next page if it does not fit."""
        height_px, width_px = pixels.shape[:2]
        w = min(WIDTH, max_height * width_px / height_px)
        h = w * height_px / width_px
        captions = wrap(caption, WIDTH, font(BODY))
        self.need(0.5 + len(captions) * line_height(BODY) + h)
        self.y -= 0.25
        self.text(LEFT, self.y, title, font(HEAD, "bold"))
        self.y -= 0.08
        self.rule(self.y)
        self.y -= line_height(BODY) + 0.02
        for line in captions:
            self.text(LEFT, self.y, line, font(BODY))
            self.y -= line_height(BODY)
        x0 = LEFT + (WIDTH - w) / 2
        ax = self.fig.add_axes((x0 / PAGE_W, (self.y - h) / PAGE_H, w / PAGE_W, h / PAGE_H))
        ax.imshow(pixels, interpolation="none")
        ax.set_axis_off()
        self.y -= h + 0.1

    def finish(self, header: tuple[str, str], footer: str) -> list[Figure]:
        """The pages with a running header (left, right), a footer and "page k of n"."""
        n = len(self.figures)
        small = font(SMALL)
        y_head, y_foot = PAGE_H - 0.5, 0.45
        for k, fig in enumerate(self.figures, start=1):
            self.text(LEFT, y_head, header[0], small, MUTED, fig=fig)
            self.text(PAGE_W - RIGHT, y_head, header[1], small, MUTED, ha="right", fig=fig)
            self.text(LEFT, y_foot, footer, small, MUTED, fig=fig)
            self.text(PAGE_W - RIGHT, y_foot, f"page {k} of {n}", small, MUTED, "right", fig)
            self.rule(y_head - 0.08, lw=0.4, fig=fig)
            self.rule(y_foot + 0.14, lw=0.4, fig=fig)
        return self.figures
