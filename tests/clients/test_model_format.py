"""docs/model-format.md: its worked example, parsed from the document, evaluates to the
printed results, both with the offline client and with the service's own core."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from calib_client import load_model

from app.numerics.serialize import load_model as core_load_model

DOC = Path(__file__).resolve().parents[2] / "docs" / "model-format.md"
NUMBER = r"-?\d+(?:\.\d+)?(?:e-?\d+)?"
LINE = re.compile(
    rf"^(forward|inverse fit|inverse exact) \(({NUMBER}), ({NUMBER})\) -> "
    rf"\(({NUMBER}), ({NUMBER})\) (in domain|out of domain)$"
)


def block(marker: str, lang: str) -> str:
    text = DOC.read_text()
    match = re.search(rf"<!-- {marker} -->\n```{lang}\n(.*?)\n```", text, re.S)
    assert match, f"no ```{lang} block after <!-- {marker} --> in {DOC.name}"
    return match.group(1)


def results() -> list[tuple[str, tuple[float, float], tuple[float, float], bool, int]]:
    rows = []
    for line in block("example-results", "text").splitlines():
        m = LINE.match(line.strip())
        assert m, f"unreadable result line {line!r}"
        kind, a, b, x, y, where = m.groups()
        decimals = max(len(v.split(".")[1]) if "." in v else 0 for v in (x, y))
        rows.append(
            (kind, (float(a), float(b)), (float(x), float(y)), where == "in domain", decimals)
        )
    return rows


def evaluate(model: Any, kind: str, point: tuple[float, float]) -> tuple[np.ndarray, bool]:
    pts = np.array([point])
    if kind == "forward":
        res = model.forward(pts)
    else:
        res = model.inverse(pts, exact=kind == "inverse exact")
    ood = res.out_of_domain
    inside = not (bool(ood[0]) if ood.dtype == bool else 0 in ood)
    return res.points[0], inside


def test_the_example_has_four_results() -> None:
    assert [r[0] for r in results()] == ["forward", "forward", "inverse fit", "inverse exact"]


@pytest.mark.parametrize("loader", [load_model, core_load_model], ids=["client", "core"])
def test_the_worked_example_evaluates_to_the_printed_numbers(loader: Any) -> None:
    document = json.loads(block("example-model", "json"))
    model = loader(document)
    for kind, point, printed, inside, decimals in results():
        got, got_inside = evaluate(model, kind, point)
        assert np.abs(got - np.array(printed)).max() <= 0.5 * 10.0**-decimals + 1e-12, (
            kind,
            point,
            got,
            printed,
        )
        assert got_inside == inside, (kind, point)
