"""A4 typesetting (app.plots.pages) and the PDF writer: lines fit, tables continue with
their header, the same pages give the same bytes."""

from __future__ import annotations

import io

import pypdf
import pytest

from app.plots import render_pdf
from app.plots.pages import BOTTOM, PAGE_H, TOP, WIDTH, Column, Pages, font, text_width, wrap

HASH = "d90ff1acd133f9e0215977ff4414b311f8e6b5ff6083409ab4f69729e55ccc62"


@pytest.mark.parametrize("width", [0.8, 2.0, 4.7])
def test_wrapped_lines_fit_and_keep_every_word(width: float) -> None:
    text = "stable during measurement: 17 of 338 tests flagged at p = 0.05, 16.9 expected " * 3
    prop = font(9)
    lines = wrap(text.strip(), width, prop)
    assert all(text_width(line, prop) <= width for line in lines)
    assert "".join(lines).replace(" ", "") == text.replace(" ", "")
    if all(text_width(word, prop) <= width for word in text.split()):
        assert " ".join(lines).split() == text.split()  # broken between words only


def test_a_word_longer_than_the_line_is_cut_where_it_must_be() -> None:
    prop = font(8, mono=True)
    lines = wrap(HASH, 1.5, prop)
    assert "".join(lines) == HASH and len(lines) == 3
    assert all(text_width(line, prop) <= 1.5 for line in lines)
    # Each piece but the last is as long as fits: one more character would overflow.
    assert all(text_width(line + "0", prop) > 1.5 for line in lines[:-1])


def test_a_long_table_continues_on_the_next_pages_with_its_header() -> None:
    pages = Pages()
    columns = [Column("node", 2.0), Column("R (µm)", WIDTH - 2.0, "right")]
    pages.table(columns, [[f"row {i}", f"{i / 7:.3f}"] for i in range(150)])
    texts = [[t.get_text() for t in fig.texts] for fig in pages.figures]
    assert len(texts) == 3
    for page in texts:
        assert page[:2] == ["node", "R (µm)"]  # the header opens every page
    rows = [t for page in texts for t in page if t.startswith("row ")]
    assert rows == [f"row {i}" for i in range(150)]  # none lost, none twice
    for fig in pages.figures:  # every baseline within the margins
        ys = [t.get_position()[1] * PAGE_H for t in fig.texts]
        assert min(ys) >= BOTTOM and max(ys) <= PAGE_H - TOP


def test_the_same_pages_give_the_same_bytes() -> None:
    def build() -> list:
        pages = Pages()
        pages.title("Calibration certificate", "a subtitle")
        pages.facts([("content hash", HASH)], mono=["content hash"])
        return pages.finish(("left", "right"), "footer")

    first, second = render_pdf(build, {"Title": "t"}), render_pdf(build, {"Title": "t"})
    assert first == second
    pdf = pypdf.PdfReader(io.BytesIO(first))
    assert pdf.metadata is not None and "/CreationDate" not in pdf.metadata
    assert pdf.metadata["/Title"] == "t"
    text = pdf.pages[0].extract_text()
    assert f"content hash {HASH}" in text and "page 1 of 1" in text
