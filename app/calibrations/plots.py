"""A calibration's plots: named, rendered and cached once for the API and the history browser.

A calibration never changes, so a plot is rendered once per process and kept in
the one :class:`~app.core.caching.RenderCache` on ``app.state.plots``, under
(calibration id, kind, format); its strong ETag is made of the content hash.
"""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.calibrations import service
from app.calibrations.models import Calibration
from app.core.caching import RenderCache
from app.core.errors import AppError
from app.plots import PLOT_KINDS, render_plot

FORMATS = ("svg", "png")
MEDIA_TYPES = {"svg": "image/svg+xml", "png": "image/png"}

PlotCache = RenderCache[bytes]


@dataclass(frozen=True)
class Plot:
    calibration_id: int
    kind: str
    fmt: str
    etag: str

    @property
    def media_type(self) -> str:
        return MEDIA_TYPES[self.fmt]


def plot_name(filename: str) -> tuple[str, str]:
    """``surface.svg`` → (kind, format); 404 for a name that is no plot."""
    kind, _dot, fmt = filename.rpartition(".")
    if kind not in PLOT_KINDS or fmt not in FORMATS:
        raise AppError(
            404, f"no plot {filename!r}; plots are {{{', '.join(PLOT_KINDS)}}}.svg or .png"
        )
    return kind, fmt


def find_plot(session: Session, device_id: str, version: int, filename: str) -> Plot:
    """The plot ``filename`` of a calibration (404 for an unknown name or version); nothing
    is rendered yet, so that a client holding its ETag gets a 304 at once."""
    kind, fmt = plot_name(filename)
    calibration = service.get_calibration(session, device_id, version)
    etag = f'"{calibration.content_hash[:32]}-{kind}-{fmt}"'
    return Plot(calibration.id, kind, fmt, etag)


def render(session: Session, cache: PlotCache, plot: Plot) -> bytes:
    """The plot's image, rendered from the stored report unless cached."""

    def draw() -> bytes:
        report = session.scalar(
            select(Calibration.report).where(Calibration.id == plot.calibration_id)
        )
        return render_plot(plot.kind, report or {}, plot.fmt)

    return cache.get_or_render((plot.calibration_id, plot.kind, plot.fmt), draw)
