"""Server-rendered plots of calibrations, for the history browser (SPEC §5, §7).

Pure functions from the JSON-safe report dicts to image bytes; numpy and
matplotlib only (Agg/SVG canvases, never pyplot), so they are safe to call from
a web server's worker threads, and SVG output is byte-identical for identical
input (no date, fixed ids), which lets the service cache and ETag it.

``render_plot(kind, report, fmt="svg")``
    One calibration: ``kind`` in :data:`PLOT_KINDS` —
    ``distortion`` (magnified vector map of the non-linear distortion),
    ``surface`` (heat map of |distortion|), ``residuals`` (magnified forward
    residual vectors, R_max and stability-flagged nodes marked), ``histogram``
    (R, R per quadrant, signed R_x and R_y), ``uncertainty`` (heat map of the
    forward standard uncertainty √(u_x² + u_y²) over the plate, from
    ``report.uncertainty.forward.values``; a report without it, from a
    calibration fitted before the maps existed, gets a figure saying so).
    Misplaced crosses (``report.outliers``) are a dark-red X in every map.
``render_timeline(points, fmt="svg")``
    A device's history: s_R and drift RMS over time.
``render_drift(drift, plate, fmt="svg")``
    The difference field between two calibrations as a magnified vector map.
``render_pdf(build, metadata)``, ``plot_pixels(kind, report, dpi)``
    Documents (the calibration certificate): ``build`` makes the pages' figures, and
    places plots on them as ``plot_pixels`` images; the PDF has no creation date, so
    the same pages give the same bytes.

Unknown kinds or formats and reports lacking what a plot needs raise
``ValueError`` with a message naming the missing or wrong field.

Output
------
SVG text is drawn as paths (``svg.fonttype`` "path", matplotlib's default):
with "none" a browser substitutes its own font for DejaVu Sans and the labels
no longer fit where the layout put them. Paths cost bytes (80–135 KB per plot,
15–30 KB gzipped), which the service's compression and cache absorb. PNGs are
120 dpi (a 7 × 6.4 in map is 840 × 768 px).

Vector maps (distortion, residuals, drift) magnify the vectors by a round
factor that draws the largest one 3/4 to 1 plate step long (:func:`magnification`)
and say so in the subtitle, with a reference arrow in µm. Plates denser than
31 nodes a side are thinned to 1 node in k per axis for the arrows (stated),
always keeping the highlighted node.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from numpy.typing import NDArray

from . import histograms, maps, timeline
from ._base import FORMATS, check_format, figure_bytes, figure_pixels, magnification, pdf_bytes

__all__ = [
    "FORMATS",
    "PLOT_KINDS",
    "magnification",
    "plot_pixels",
    "render_drift",
    "render_pdf",
    "render_plot",
    "render_timeline",
]

_BUILDERS: dict[str, Callable[[Mapping[str, Any]], Figure]] = {
    "distortion": maps.distortion,
    "surface": maps.surface,
    "residuals": maps.residuals,
    "histogram": histograms.histogram,
    "uncertainty": maps.uncertainty,
}
PLOT_KINDS: tuple[str, ...] = tuple(_BUILDERS)

#: Matplotlib's text layout and mathtext parser (pyparsing) keep shared state and fail
#: intermittently under concurrent use; rendering is CPU-bound under the GIL anyway, so
#: one render at a time costs nothing and makes the server's worker threads safe.
#: Re-entrant: a document's build renders its plots inside its own render.
_RENDER_LOCK = threading.RLock()


def _render(build: Callable[[], Figure], fmt: str) -> bytes:
    with _RENDER_LOCK:
        return figure_bytes(build(), fmt)


def _builder(kind: str, report: Mapping[str, Any]) -> Callable[[], Figure]:
    if kind not in _BUILDERS:
        raise ValueError(f"unknown plot kind {kind!r}; known kinds: {', '.join(PLOT_KINDS)}")
    if not isinstance(report, Mapping):
        raise ValueError(f"report must be an object, got {type(report).__name__}")
    return lambda: _BUILDERS[kind](report)


def render_plot(kind: str, report: Mapping[str, Any], fmt: str = "svg") -> bytes:
    """Render one plot of a calibration report as SVG or PNG bytes."""
    if kind not in _BUILDERS:
        raise ValueError(f"unknown plot kind {kind!r}; known kinds: {', '.join(PLOT_KINDS)}")
    check_format(fmt)
    return _render(_builder(kind, report), fmt)


def plot_pixels(kind: str, report: Mapping[str, Any], dpi: float = 200) -> NDArray[np.uint8]:
    """One plot of a calibration report as (H, W, 3) RGB pixels at ``dpi``, for documents."""
    build = _builder(kind, report)
    with _RENDER_LOCK:
        return figure_pixels(build(), dpi)


def render_pdf(build: Callable[[], Iterable[Figure]], metadata: Mapping[str, str]) -> bytes:
    """A PDF with one page per figure that ``build`` makes (``metadata``: Title, Author,
    Subject, Keywords), byte-identical for identical pages."""
    with _RENDER_LOCK:
        return pdf_bytes(build(), metadata)


def render_timeline(points: Sequence[Mapping[str, Any]], fmt: str = "svg") -> bytes:
    """Render a device's history (s_R and drift RMS over time) as SVG or PNG bytes."""
    check_format(fmt)
    return _render(lambda: timeline.timeline(points), fmt)


def render_drift(drift: Mapping[str, Any], plate: Mapping[str, Any], fmt: str = "svg") -> bytes:
    """Render the difference field between two calibrations as SVG or PNG bytes."""
    check_format(fmt)
    return _render(lambda: maps.drift(drift, plate), fmt)


def render_vector_map(
    kind: str, report: Mapping[str, Any], scale: maps.VectorScale, fmt: str = "svg"
) -> bytes:
    """A distortion or residual map drawn at a shared arrow scale (:func:`maps.shared_scale`),
    so that maps of two calibrations can be compared by eye."""
    if kind not in maps.VECTORS:
        raise ValueError(f"no vector map {kind!r}; vector maps: {', '.join(maps.VECTORS)}")
    check_format(fmt)
    build = maps.distortion if kind == "distortion" else maps.residuals
    return _render(lambda: build(report, scale), fmt)
