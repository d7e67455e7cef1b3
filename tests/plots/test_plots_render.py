"""render_plot, render_timeline, render_drift: valid, deterministic, readable images."""

from __future__ import annotations

import copy
import io
import itertools
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import matplotlib.image as mpimg
import numpy as np
import pytest
from matplotlib.figure import Figure
from matplotlib.quiver import Quiver, QuiverKey
from matplotlib.text import Text

from app.plots import (
    FORMATS,
    PLOT_KINDS,
    histograms,
    magnification,
    maps,
    render_drift,
    render_plot,
    render_timeline,
    timeline,
)
from app.plots._base import PNG_DPI

from .conftest import FILLED, FLAGGED, MISSING, STEP

REPO = Path(__file__).resolve().parents[2]
SVG_NS = "{http://www.w3.org/2000/svg}"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: Figure size in inches of each plot (checked against the SVG viewBox and PNG size).
SIZES = {
    "distortion": (7.0, 6.4),
    "surface": (7.0, 6.4),
    "residuals": (7.0, 6.4),
    "histogram": (8.0, 6.6),
    "uncertainty": (7.0, 6.4),
    "timeline": (7.5, 5.6),
    "drift": (7.0, 6.4),
}
ALL = (*PLOT_KINDS, "timeline", "drift")


def render(name: str, report, drift, points, fmt: str) -> bytes:
    if name == "timeline":
        return render_timeline(points, fmt)
    if name == "drift":
        return render_drift(drift, report["plate"], fmt)
    return render_plot(name, report, fmt)


def build(name: str, report, drift, points) -> Figure:
    builders = {
        "distortion": lambda: maps.distortion(report),
        "surface": lambda: maps.surface(report),
        "residuals": lambda: maps.residuals(report),
        "histogram": lambda: histograms.histogram(report),
        "uncertainty": lambda: maps.uncertainty(report),
        "timeline": lambda: timeline.timeline(points),
        "drift": lambda: maps.drift(drift, report["plate"]),
    }
    return builders[name]()


@pytest.fixture(scope="module")
def rendered(report, drift, points) -> dict[tuple[str, str], tuple[bytes, float]]:
    """Every plot in every format, rendered once (bytes, seconds)."""
    out = {}
    for name, fmt in itertools.product(ALL, FORMATS):
        t0 = time.perf_counter()
        data = render(name, report, drift, points, fmt)
        out[name, fmt] = (data, time.perf_counter() - t0)
    return out


def check_svg(data: bytes, size_in: tuple[float, float]) -> ET.Element:
    root = ET.fromstring(data)
    assert root.tag == f"{SVG_NS}svg"
    w, h = (72 * s for s in size_in)
    assert [float(v) for v in root.get("viewBox").split()] == pytest.approx([0, 0, w, h])
    assert root.get("width") == f"{w:g}pt" and root.get("height") == f"{h:g}pt"
    return root


def check_png(data: bytes, size_in: tuple[float, float]) -> np.ndarray:
    assert data[:8] == PNG_SIGNATURE
    img = mpimg.imread(io.BytesIO(data), format="png")
    w, h = (round(PNG_DPI * s) for s in size_in)
    assert img.shape == (h, w, 4)
    return img


# --------------------------------------------------------------------------- formats


@pytest.mark.parametrize("name", ALL)
def test_svg_is_valid_and_sized(rendered, name):
    root = check_svg(rendered[name, "svg"][0], SIZES[name])
    # Text is drawn as paths: identical in every browser, whatever fonts it has.
    assert not list(root.iter(f"{SVG_NS}text"))
    assert len(list(root.iter(f"{SVG_NS}path"))) > 50


@pytest.mark.parametrize("name", ALL)
def test_png_is_valid_sized_and_not_blank(rendered, name):
    img = check_png(rendered[name, "png"][0], SIZES[name])
    rgb = np.round(img[..., :3] * 255).astype(np.uint32)
    ink = np.any(rgb < 230, axis=-1).mean()
    assert 0.02 < ink < 0.8, f"{name}: {ink:.1%} of the pixels are not white"
    colours = np.unique((rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2])
    assert colours.size > 50


@pytest.mark.parametrize("name", ALL)
def test_svg_is_deterministic(rendered, report, drift, points, name):
    again = render(name, report, drift, points, "svg")
    assert again == rendered[name, "svg"][0]
    assert b"<dc:date>" not in again


def test_png_is_deterministic(rendered, report):
    assert render_plot("distortion", report, "png") == rendered["distortion", "png"][0]


def test_render_is_fast_enough(rendered):
    # The target is well under 0.3 s; the bound here only catches a regression by
    # a large factor on a loaded CI machine.
    slow = {k: round(t, 2) for k, (_, t) in rendered.items() if t > 1.5}
    assert not slow


# --------------------------------------------------------------------------- errors


def test_unknown_kind_is_a_value_error_naming_the_kinds(report):
    with pytest.raises(ValueError) as err:
        render_plot("pie", report)
    assert str(err.value) == (
        "unknown plot kind 'pie'; known kinds: distortion, surface, residuals, histogram, "
        "uncertainty"
    )


@pytest.mark.parametrize(
    "call",
    [
        lambda r, d, p: render_plot("distortion", r, "jpg"),
        lambda r, d, p: render_timeline(p, "jpg"),
        lambda r, d, p: render_drift(d, r["plate"], "jpg"),
    ],
)
def test_unknown_format_is_a_value_error_naming_the_formats(report, drift, points, call):
    with pytest.raises(ValueError) as err:
        call(report, drift, points)
    assert str(err.value) == "unknown plot format 'jpg'; known formats: svg, png"


def test_plot_kinds():
    assert PLOT_KINDS == ("distortion", "surface", "residuals", "histogram", "uncertainty")


@pytest.mark.parametrize(
    ("kind", "edit", "message"),
    [
        ("distortion", lambda r: r.pop("distortion"), "report has no 'distortion'"),
        ("surface", lambda r: r["plate"].pop("step_x"), "report.plate has no 'step_x'"),
        (
            "residuals",
            lambda r: r["forward"]["residuals"]["x"].pop(),
            "report.forward.residuals.x has shape 14×15, the plate is 15×15",
        ),
        (
            "histogram",
            lambda r: r["forward"]["histograms"]["R"]["counts"].pop(),
            "report.forward.histograms.R needs len(edges) == len(counts) + 1, "
            "got 13 edges and 11 counts",
        ),
        (
            "residuals",
            lambda r: r["stability"]["flagged_nodes"].append([15, 0]),
            "report.stability.flagged_nodes[2] = [15, 0] is outside the 15×15 plate",
        ),
        ("distortion", lambda r: r["plate"].update(rows=0), None),
    ],
)
def test_malformed_report_is_a_value_error_naming_the_field(report, kind, edit, message):
    bad = copy.deepcopy(report)
    edit(bad)
    with pytest.raises(ValueError) as err:
        render_plot(kind, bad)
    if message is not None:
        assert str(err.value) == message


def test_timeline_point_without_date_is_rejected(points):
    bad = copy.deepcopy(points)
    del bad[3]["valid_from"], bad[3]["created_at"]
    with pytest.raises(ValueError, match=r"^points\[3\] needs 'valid_from' or 'created_at'"):
        render_timeline(bad)


# --------------------------------------------------------------------------- content


def quivers(fig: Figure) -> list[Quiver]:
    return [c for c in fig.axes[0].collections if isinstance(c, Quiver)]


def test_distortion_vectors_are_magnified_to_about_one_step(report):
    fig = maps.distortion(report)
    d = report["distortion"]
    dx = np.array(d["x"], dtype=float)
    dy = np.array(d["y"], dtype=float)
    m = magnification(dx, dy, STEP)
    assert m == 600.0  # 14.1 µm largest distortion on a 10 mm step
    assert f"vectors ×{m:g}" in fig.axes[0].get_title()
    lengths_mm = [np.hypot(q.U, q.V).max() / q.scale for q in quivers(fig)]
    assert 0.75 * STEP <= max(lengths_mm) <= STEP
    (key,) = [a for a in fig.axes[0].get_children() if isinstance(a, QuiverKey)]
    assert key.U == 10.0 and key.text.get_text() == "10 µm"


def test_distortion_marks_filled_and_missing_nodes(report):
    fig = maps.distortion(report)
    lines = {ln.get_label(): ln for ln in fig.axes[0].get_lines()}
    x = (np.arange(15) - 7) * STEP
    filled = sorted(
        zip(
            lines["filled node (not measured)"].get_xdata(),
            lines["filled node (not measured)"].get_ydata(),
            strict=True,
        )
    )
    assert filled == sorted((x[c], x[r]) for r, c in FILLED)
    missing = sorted(zip(lines["no value"].get_xdata(), lines["no value"].get_ydata(), strict=True))
    assert missing == sorted((x[c], x[r]) for r, c in MISSING)
    # Filled nodes carry a distortion value, drawn in their own colour.
    assert sum(len(q.U) for q in quivers(fig)) == 15 * 15 - len(MISSING)


def test_surface_masks_missing_nodes_and_labels_the_colorbar(report):
    fig = maps.surface(report)
    ax, cax = fig.axes
    (mesh,) = [c for c in ax.collections if c.get_array() is not None and c.get_array().ndim == 2]
    values = mesh.get_array()
    assert values.shape == (15, 15)
    assert sorted(zip(*np.nonzero(np.ma.getmaskarray(values)), strict=True)) == sorted(MISSING)
    d = report["distortion"]
    assert values.max() == pytest.approx(
        np.nanmax(np.hypot(np.array(d["x"], dtype=float), np.array(d["y"], dtype=float)))
    )
    assert cax.get_ylabel() == "|distortion| (µm)"
    assert ax.get_xlabel() == "x on the plate (mm)"
    # The cells span the true plate: node ± half a step.
    assert mesh.get_datalim(ax.transData).bounds == pytest.approx((-75, -75, 150, 150))


def test_residuals_highlight_r_max_and_flagged_nodes(report):
    fig = maps.residuals(report)
    ax = fig.axes[0]
    figures = report["forward"]["figures"]
    x = (np.arange(15) - 7) * STEP
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    ring = lines["R_max node"]
    r, c = figures["R_max_at"]
    assert (ring.get_xdata()[0], ring.get_ydata()[0]) == (x[c], x[r])
    flagged = lines[f"flagged by the stability test ({len(FLAGGED)})"]
    assert sorted(zip(flagged.get_xdata(), flagged.get_ydata(), strict=True)) == sorted(
        (x[c], x[r]) for r, c in FLAGGED
    )
    notes = [t.get_text() for t in ax.texts]
    assert f"R_max = {figures['R_max']:.2f} µm" in notes
    assert f"s_R = {figures['s_R']:.2f} µm" in ax.get_title()


def test_residuals_without_stability_have_no_flag_marker(report_factory):
    fig = maps.residuals(report_factory(stability=False))
    assert not [ln for ln in fig.axes[0].get_lines() if "flagged" in ln.get_label()]


@pytest.mark.parametrize(
    ("verdict", "label"),
    [
        ("stable", f"flagged by the stability test ({len(FLAGGED)}); plate stable"),
        ("drifting", f"flagged by the stability test ({len(FLAGGED)}); plate drifting"),
        ("not_tested", f"flagged by the stability test ({len(FLAGGED)})"),
    ],
)
def test_flagged_nodes_call_the_plate_drifting_only_on_its_verdict(report, verdict, label):
    """Flagged nodes on a stable plate are the test's false alarms, not drift."""
    stable = {**report, "stability": {**report["stability"], "verdict": verdict}}
    labels = [ln.get_label() for ln in maps.residuals(stable).axes[0].get_lines()]
    assert label in labels
    if verdict != "drifting":
        assert not [text for text in labels if "drifting" in text], labels


def test_histogram_panels(report, report_factory):
    fig = histograms.histogram(report)
    assert len(fig.axes) == 4
    assert [ax.get_xlabel() for ax in fig.axes] == ["R (µm)", "R (µm)", "R_x (µm)", "R_y (µm)"]
    assert {ax.get_ylabel() for ax in fig.axes} == {"nodes"}
    figures = report["forward"]["figures"]
    title = "\n".join(t.get_text() for t in fig.texts)
    assert title.startswith("Forward residuals: histograms\npolynomial, degree 5")
    assert f"s_R = {figures['s_R']:.2f} µm" in title
    assert f"R_max = {figures['R_max']:.2f} µm" in title
    quadrant_labels = [t.get_text() for t in fig.axes[1].get_legend().get_texts()]
    assert quadrant_labels == [
        f"{q} (n = 48)" for q in ("upper left", "upper right", "lower left", "lower right")
    ]
    # Without per-quadrant histograms the whole-field panel takes the top row.
    assert len(histograms.histogram(report_factory(quadrants=False)).axes) == 3


def test_timeline_points_and_gaps(points):
    fig = timeline.timeline(points)
    ax_s, ax_d = fig.axes
    s_markers = [ln for ln in ax_s.get_lines() if ln.get_marker() not in ("None", None, "")]
    assert len(s_markers) == len(points)
    (drift_line,) = ax_d.get_lines()
    assert list(drift_line.get_ydata()) == [p["drift_rms_um"] for p in points[1:]]
    assert ax_s.get_xlim() == ax_d.get_xlim()
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert legend == ["superseded", "rejected", "active"]


def many_points(n: int) -> list[dict[str, Any]]:
    """Monthly calibrations with naive dates, no drift figures, an unknown status."""
    return [
        {
            "version": k + 1,
            "created_at": f"{2020 + k // 12}-{1 + k % 12:02d}-01T08:00:00",
            "s_R": 1.0 + 0.01 * k,
            "drift_rms_um": None,
            "status": "archived",
        }
        for k in range(n)
    ]


@pytest.mark.parametrize("n", [0, 1, 40])
def test_timeline_renders_empty_single_and_long_histories(n):
    fig = timeline.timeline(many_points(n))
    texts = [t.get_text() for ax in fig.axes for t in ax.texts]
    if n == 0:
        assert texts == ["no calibrations yet", "no calibrations yet"]
    else:
        assert ("no drift yet (needs two calibrations)" if n == 1 else "no drift figures") in texts
        # Version labels only while they fit.
        assert sum(t.startswith("v") for t in texts) == (n if n <= 24 else 0)
    check_svg(render_timeline(many_points(n)), SIZES["timeline"])


def refit_history() -> list[dict[str, Any]]:
    """Plates fitted again (same valid_from) and a calibration a day later: the piles."""
    spec = [
        (1, "2025-01-10", 1.2, "superseded"),
        (2, "2025-02-10", 1.1, "superseded"),
        (3, "2025-02-10", 1.15, "active"),
        (4, "2025-02-10", 1.12, "candidate"),
        (5, "2025-02-11", 2.5, "rejected"),
        (6, "2025-03-10", 1.3, "candidate"),
        (7, "2025-03-11", 1.31, "candidate"),
        (9, "2025-03-11", 1.29, "candidate"),
    ]
    return [
        {"version": v, "valid_from": f"{d}T09:00:00Z", "s_R": s, "status": st}
        for v, d, s, st in spec
    ]


def test_timeline_labels_of_close_versions_merge_instead_of_piling_up():
    fig = timeline.timeline(refit_history())
    labels = [t.get_text() for t in fig.axes[0].texts]
    assert labels == ["v1", "v2–4", "v5", "v6–7, v9"]
    _, problems = text_problems(fig)
    assert problems == []


def test_version_labels_name_every_version_once_and_never_overlap():
    rng = np.random.default_rng(3)
    for _ in range(200):
        n = int(rng.integers(1, 25))
        xs, ys = rng.uniform(0.05, 0.95, n), rng.uniform(0, 0.77, n)
        points = [(float(x), float(y), v + 1) for v, (x, y) in enumerate(zip(xs, ys, strict=True))]
        labels = timeline.version_labels(points)
        assert sorted(v for lab in labels for v in lab.versions) == list(range(1, n + 1))
        for a, b in itertools.combinations(labels, 2):
            assert not timeline._overlap(a.box(), b.box()), (a.text, b.text)


def test_drift_map(drift, report):
    fig = maps.drift(drift, report["plate"])
    ax = fig.axes[0]
    assert f"RMS {drift['rms_um']:.2f} µm" in ax.get_title()
    (q,) = quivers(fig)
    assert np.hypot(q.U, q.V).max() / q.scale == pytest.approx(
        magnification(
            np.array(drift["field"]["x"], dtype=float),
            np.array(drift["field"]["y"], dtype=float),
            STEP,
        )
        * drift["max_um"]
        / 1000.0
    )
    assert [t.get_text() for t in ax.texts] == [f"max {drift['max_um']:.2f} µm"]


# --------------------------------------------------------------------------- readability


def visible_texts(fig: Figure) -> list[Text]:
    """Every text matplotlib will draw, tick labels restricted to the view."""
    out = [t for t in fig.findobj(Text) if t.get_visible() and t.get_text().strip()]
    hidden = set()
    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            lo, hi = sorted(axis.get_view_interval())
            for tick in axis.get_major_ticks() + axis.get_minor_ticks():
                if not lo - 1e-9 * abs(hi - lo) <= tick.get_loc() <= hi + 1e-9 * abs(hi - lo):
                    hidden.update((tick.label1, tick.label2))
        for cs in ax.collections:  # contour labels sit inline on their own lines
            hidden.update(getattr(cs, "labelTexts", []))
        # A quiver key's label is not among its artist's children: add it by hand.
        out += [a.text for a in ax.get_children() if isinstance(a, QuiverKey)]
    return [t for t in out if t not in hidden]


def text_problems(fig: Figure) -> tuple[int, list[str]]:
    """(number of texts, texts that overlap each other or leave the figure) after a draw."""
    fig.set_dpi(PNG_DPI)
    fig.draw_without_rendering()
    renderer = fig.canvas.get_renderer()
    texts = visible_texts(fig)
    boxes = [t.get_window_extent(renderer) for t in texts]
    W, H = fig.bbox.width, fig.bbox.height
    problems = [
        f"{t.get_text()!r} leaves the figure"
        for t, b in zip(texts, boxes, strict=True)
        if b.x0 < -1 or b.y0 < -1 or b.x1 > W + 1 or b.y1 > H + 1
    ]
    for (t1, b1), (t2, b2) in itertools.combinations(zip(texts, boxes, strict=True), 2):
        overlap_w = min(b1.x1, b2.x1) - max(b1.x0, b2.x0)
        overlap_h = min(b1.y1, b2.y1) - max(b1.y0, b2.y0)
        if overlap_w > 1 and overlap_h > 1:
            problems.append(f"{t1.get_text()!r} overlaps {t2.get_text()!r}")
    return len(texts), problems


@pytest.mark.parametrize("name", ALL)
def test_no_text_overlaps_or_leaves_the_figure(report, drift, points, name):
    fig = build(name, report, drift, points)
    n, problems = text_problems(fig)
    assert problems == []
    assert n > 20  # titles, axis labels, tick labels, legend: the check saw them all


def test_text_problems_finds_overlaps_and_clipping(report):
    fig = maps.residuals(report)
    ax = fig.axes[0]
    ax.set_xlabel("x on the plate (mm)  " * 8)  # far wider than the figure
    ax.text(0, 0, "here", fontsize=30)
    ax.text(0, 0, "there", fontsize=30)
    _, problems = text_problems(fig)
    assert f"{ax.get_xlabel()!r} leaves the figure" in problems
    assert "'here' overlaps 'there'" in problems


# --------------------------------------------------------------------------- service use


def test_concurrent_renders_match_serial(rendered, report, drift, points):
    jobs = [("distortion", "svg"), ("histogram", "png"), ("timeline", "svg"), ("drift", "png")]
    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(lambda j: render(j[0], report, drift, points, j[1]), jobs))
    for job, data in zip(jobs, results, strict=True):
        assert data == rendered[job][0], job


def test_plots_import_neither_pyplot_nor_the_web_stack():
    code = (
        "import sys\n"
        "from app.plots import render_plot\n"
        "from tests.plots.conftest import make_report\n"
        "render_plot('residuals', make_report(), 'png')\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
        "('fastapi', 'starlette', 'sqlalchemy', 'pydantic') or m == 'matplotlib.pyplot')\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO
    )
    assert out.stdout.strip() == ""


def test_rendering_leaves_the_report_untouched(rendered, report, report_factory):
    # make_report is seeded: a fresh one equals the one every plot was rendered from.
    assert report == report_factory()
