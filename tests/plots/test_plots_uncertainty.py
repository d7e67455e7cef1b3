"""The ``uncertainty`` plot, and misplaced crosses marked in the maps (issue 8)."""

from __future__ import annotations

import copy
import io
import xml.etree.ElementTree as ET
from functools import cache
from typing import Any

import matplotlib.image as mpimg
import numpy as np
import orjson
import pytest
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from app.numerics.fit import fit
from app.numerics.params import FitParams
from app.numerics.plate import Plate
from app.numerics.simulate import simulate_plate
from app.plots import maps, render_plot
from app.plots._base import OUTLIER, PNG_DPI

from .conftest import MISPLACED, STEP, make_report

SVG_NS = "{http://www.w3.org/2000/svg}"


def outlier_line(fig: Figure) -> Line2D | None:
    lines = [
        line
        for ax in fig.axes
        for line in ax.get_lines()
        if str(line.get_label()).startswith("misplaced cross")
    ]
    assert len(lines) <= 1
    return lines[0] if lines else None


def marked_nodes(line: Line2D, rows: int, cols: int, step: float) -> set[tuple[int, int]]:
    xs, ys = (np.asarray(v, dtype=float) for v in line.get_data())
    return {
        (int(np.rint(y / step + (rows - 1) / 2)), int(np.rint(x / step + (cols - 1) / 2)))
        for x, y in zip(xs, ys, strict=True)
    }


def legend_texts(fig: Figure) -> list[str]:
    return [t.get_text() for legend in fig.legends for t in legend.get_texts()]


@pytest.mark.parametrize("mode", ["flag", "reject"])
def test_uncertainty_plot_decodes(mode: str) -> None:
    report = make_report(misplaced=mode)
    svg = render_plot("uncertainty", report, "svg")
    root = ET.fromstring(svg)
    assert root.tag == f"{SVG_NS}svg"
    assert len(list(root.iter(f"{SVG_NS}path"))) > 50
    png = render_plot("uncertainty", report, "png")
    img = mpimg.imread(io.BytesIO(png), format="png")
    assert img.shape == (round(PNG_DPI * 6.4), round(PNG_DPI * 7.0), 4)
    assert img[..., :3].std() > 0.05  # not blank
    assert render_plot("uncertainty", report, "svg") == svg  # deterministic: cacheable


@pytest.mark.parametrize("kind", ["uncertainty", "residuals", "distortion"])
@pytest.mark.parametrize("mode", ["flag", "reject"])
def test_misplaced_crosses_are_marked_with_a_legend_entry(kind: str, mode: str) -> None:
    report = make_report(misplaced=mode)
    fig = getattr(maps, kind)(report)
    line = outlier_line(fig)
    assert line is not None
    assert line.get_marker() == "X" and line.get_markerfacecolor() == OUTLIER
    assert marked_nodes(line, 15, 15, STEP) == set(MISPLACED)
    how = "left out" if mode == "reject" else "kept"
    assert f"misplaced cross (2, {how})" in legend_texts(fig)


@pytest.mark.parametrize("kind", ["uncertainty", "residuals", "distortion"])
def test_no_marker_without_outliers(kind: str) -> None:
    fig = getattr(maps, kind)(make_report(misplaced=None))
    assert outlier_line(fig) is None
    assert not any(t.startswith("misplaced") for t in legend_texts(fig))


def test_rejected_crosses_are_not_also_drawn_as_filled_or_missing() -> None:
    fig = maps.residuals(make_report(misplaced="reject"))
    for line in fig.axes[0].get_lines():
        label = str(line.get_label())
        if label.startswith(("missing node", "filled node")):
            assert not marked_nodes(line, 15, 15, STEP) & set(MISPLACED)


def test_uncertainty_plot_states_the_largest_value() -> None:
    report = make_report()
    values = np.array(report["uncertainty"]["forward"]["values"])
    largest_um = float(np.hypot(values[..., 0], values[..., 1]).max() * 1000)
    fig = maps.uncertainty(report)
    assert f"max {largest_um:.2f} µm" in legend_texts(fig)
    mesh = fig.axes[0].collections[0]
    assert mesh.get_array().max() == pytest.approx(largest_um)
    assert fig.axes[1].get_ylabel() == "√(u_x² + u_y²) (µm, 1σ)"


def test_a_report_without_maps_gets_a_figure_saying_so() -> None:
    report = make_report(uncertainty=False)
    fig = maps.uncertainty(report)
    texts = [t.get_text() for t in fig.axes[0].texts]
    assert any("No uncertainty maps" in t for t in texts)
    ET.fromstring(render_plot("uncertainty", report, "svg"))


def test_malformed_values_are_a_value_error_naming_the_field() -> None:
    report = copy.deepcopy(make_report())
    report["uncertainty"]["forward"]["values"].pop()
    with pytest.raises(ValueError) as err:
        render_plot("uncertainty", report)
    assert str(err.value) == (
        "report.uncertainty.forward.values has shape 14×15×2, the plate is 15×15 (×2 coordinates)"
    )
    report = copy.deepcopy(make_report())
    report["outliers"].append({"row": 15, "col": 0})
    with pytest.raises(ValueError) as err:
        render_plot("residuals", report)
    assert str(err.value) == "report.outliers[2] = [15, 0] is outside the 15×15 plate"


@cache
def real_report() -> dict[str, Any]:
    """A fitted scanner plate with three crosses misplaced by 40 µm (JSON round trip)."""
    sim = simulate_plate(
        Plate(13, 20, 10.0, 10.0), repetitions=5, outliers=3, outlier_um=40.0, seed=1
    )
    result = fit(sim.measurement, FitParams.resolve(None, {"preset": "scanner"}))
    out: dict[str, Any] = orjson.loads(
        orjson.dumps(result.report, option=orjson.OPT_SERIALIZE_NUMPY)
    )
    return out


@pytest.mark.parametrize("kind", ["uncertainty", "residuals", "distortion"])
def test_a_real_fit_with_misplaced_crosses(kind: str) -> None:
    report = real_report()
    listed = {(o["row"], o["col"]) for o in report["outliers"]}
    assert len(listed) == 3
    line = outlier_line(getattr(maps, kind)(report))
    assert line is not None and marked_nodes(line, 13, 20, 10.0) == listed
    ET.fromstring(render_plot(kind, report, "svg"))
