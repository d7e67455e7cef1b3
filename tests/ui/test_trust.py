"""The calibration page: the uncertainty plot and figures, misplaced crosses listed and
marked (issue 8); the API's uncertainty plot too."""

from __future__ import annotations

import io
import re
import xml.etree.ElementTree as ET
from functools import cache

import matplotlib.image as mpimg
import pytest
from fastapi.testclient import TestClient

from app.numerics.plate import Measurement, Plate
from app.numerics.simulate import simulate_plate
from tests.conftest import Keys, make_device, upload
from tests.ui.conftest import Browsers

PLATE = Plate(13, 20, 10.0, 10.0)


@cache
def misplaced_plate() -> tuple[Measurement, set[tuple[int, int]]]:
    sim = simulate_plate(PLATE, repetitions=5, outliers=3, outlier_um=40.0, seed=1)
    return sim.measurement, set()


@pytest.fixture(scope="module")
def devices(client: TestClient) -> dict[str, str]:
    """A scanner plate with three crosses misplaced by 40 µm, fitted with outliers reject
    and flag, and a clean plate."""
    out = {}
    measurement, _ = misplaced_plate()
    for mode in ("reject", "flag"):
        device = make_device(client, {"preset": "scanner", "outliers": mode}, unit="counts")
        upload(client, device, measurement)
        out[mode] = device
    clean = simulate_plate(PLATE, repetitions=5, seed=1).measurement
    device = make_device(client, {"preset": "scanner"}, unit="counts")
    upload(client, device, clean)
    out["clean"] = device
    return out


def report_of(client: TestClient, keys: Keys, device: str) -> dict:
    r = client.get(f"/v1/devices/{device}/calibrations/1", headers=keys.reader)
    assert r.status_code == 200, r.text
    return dict(r.json()["report"])


def cells_with(html: str, table_id: str, cls: str) -> set[tuple[int, int]]:
    """(row, col) of the cells of a plate table carrying ``cls``."""
    start = html.index(f'id="{table_id}"')
    table = html[start : html.index("</table>", start)]
    out = set()
    for row_html in re.findall(r"<tr><th scope=\"row\">(\d+)</th>(.*?)</tr>", table, re.S):
        row, cells = int(row_html[0]), re.findall(r'<td class="([^"]*)"', row_html[1])
        out |= {(row, j) for j, classes in enumerate(cells) if cls in classes.split()}
    return out


@pytest.mark.parametrize("mode", ["reject", "flag"])
def test_page_lists_and_marks_the_misplaced_crosses(
    client: TestClient, keys: Keys, browsers: Browsers, devices: dict[str, str], mode: str
) -> None:
    device = devices[mode]
    report = report_of(client, keys, device)
    listed = {(o["row"], o["col"]) for o in report["outliers"]}
    assert len(listed) == 3
    page = browsers.reader.get(f"/ui/devices/{device}/calibrations/1")
    assert page.status_code == 200, page.text
    html = page.text
    # The list: row, col, residual and score of each, worst first.
    section = html[html.index('id="outliers"') : html.index('aria-labelledby="h-plots"')]
    how = "left out of the fit" if mode == "reject" else "kept in the fit"
    assert f"Misplaced crosses: 3 found, {how}" in section
    rows = re.findall(
        r'<tr class="outlier-row"><td class="n">(\d+)</td><td class="n">(\d+)</td>'
        r'<td class="n">([-\d.]+)</td><td class="n">([-\d.]+)</td><td class="n">([\d.]+)</td>'
        r'<td class="n">([\d.]+)</td></tr>',
        section,
    )
    assert [(int(r[0]), int(r[1])) for r in rows] == [
        (o["row"], o["col"]) for o in report["outliers"]
    ]
    for r, o in zip(rows, report["outliers"], strict=True):
        assert float(r[2]) == pytest.approx(o["residual_um"][0], abs=0.006)
        assert float(r[3]) == pytest.approx(o["residual_um"][1], abs=0.006)
        assert float(r[5]) == pytest.approx(o["score"], abs=0.06)
    # The residual tables mark exactly those nodes, with a legend.
    for table_id in ("residuals-1", "residuals-2", "residuals-3", "residuals-inverse"):
        assert cells_with(html, table_id, "outlier") == listed
    rejected = cells_with(html, "residuals-1", "outlier-rejected")
    assert rejected == (listed if mode == "reject" else set())
    assert '<span class="swatch outlier">✖</span> misplaced cross' in html
    i, j = sorted(listed)[0]
    title = "misplaced cross, left out of the fit" if mode == "reject" else "misplaced cross"
    assert f'title="row {i}, col {j}: ' in html and title in html
    # Plot alt texts say so.
    assert "3 misplaced crosses marked" in html


def test_clean_plate_lists_none(browsers: Browsers, devices: dict[str, str]) -> None:
    html = browsers.reader.get(f"/ui/devices/{devices['clean']}/calibrations/1").text
    assert "No misplaced cross found." in html
    assert cells_with(html, "residuals-1", "outlier") == set()
    assert "misplaced crosses marked" not in html


def test_page_shows_the_uncertainty_plot_and_figures(
    client: TestClient, keys: Keys, browsers: Browsers, devices: dict[str, str]
) -> None:
    device = devices["reject"]
    report = report_of(client, keys, device)
    base = f"/ui/devices/{device}/calibrations/1"
    html = browsers.reader.get(base).text
    largest = report["uncertainty"]["forward"]["largest"]
    alt = (
        "Heat map of the forward standard uncertainty √(u_x² + u_y²) in µm over the plate; "
        f"largest {largest:.2f} µm; 3 misplaced crosses marked"
    )
    assert f'<img src="{base}/plots/uncertainty.svg" alt="{alt}" data-kind="uncertainty"' in html
    assert f'href="{base}/plots/uncertainty.png"' in html
    assert f'<td class="n" data-figure="u_max">{largest:.2f}</td>' in html
    svg = browsers.reader.get(f"{base}/plots/uncertainty.svg")
    assert svg.status_code == 200 and svg.headers["content-type"].startswith("image/svg+xml")
    ET.fromstring(svg.content)
    etag = svg.headers["etag"]
    again = browsers.reader.get(f"{base}/plots/uncertainty.svg", headers={"If-None-Match": etag})
    assert again.status_code == 304
    png = browsers.reader.get(f"{base}/plots/uncertainty.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert mpimg.imread(io.BytesIO(png.content), format="png").ndim == 3


@pytest.mark.parametrize("fmt", ["svg", "png"])
def test_api_serves_the_uncertainty_plot(
    client: TestClient, keys: Keys, devices: dict[str, str], fmt: str
) -> None:
    r = client.get(
        f"/v1/devices/{devices['reject']}/calibrations/1/plots/uncertainty.{fmt}",
        headers=keys.reader,
    )
    assert r.status_code == 200, r.text
    if fmt == "svg":
        ET.fromstring(r.content)
    else:
        assert mpimg.imread(io.BytesIO(r.content), format="png").shape[2] == 4
