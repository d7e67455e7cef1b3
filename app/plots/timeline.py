"""A device's history: s_R and drift of each calibration over time."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

import matplotlib.dates as mdates
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from ._base import MEASURED, float_or_none, new_figure

#: Marker and colour per calibration status; anything else is drawn as "other".
STATUS_STYLE: dict[str, tuple[str, str]] = {
    "active": ("o", "#009e73"),
    "accepted": ("o", "#0072b2"),
    "superseded": ("o", "0.55"),
    "candidate": ("s", "#e69f00"),
    "pending": ("s", "#e69f00"),
    "rejected": ("X", "#d55e00"),
}
OTHER_STYLE = ("^", "0.3")
#: Above this many points the version labels would crowd; the markers remain.
MAX_LABELLED = 24
#: The s_R panel's approximate size (pt) and a label's character width and line height
#: (pt, 7.5 pt DejaVu Sans with a margin), for laying the version labels out before the
#: figure is drawn.
PANEL_PT = (450.0, 150.0)
LABEL_FONT = 7.5
CHAR_PT, LINE_PT, OFFSET_PT = 5.0, 10.0, 6.0


@dataclass
class VersionLabel:
    """One label over the s_R panel: the versions it names, where (x, y in the panel's
    0–1 fractions: the centre of its points and the highest of them)."""

    versions: list[int]
    xs: list[float]
    y: float

    @property
    def x(self) -> float:
        return (min(self.xs) + max(self.xs)) / 2

    @property
    def text(self) -> str:
        """``v3–5, v7``: runs of consecutive versions shortened."""
        runs: list[list[int]] = []
        for v in sorted(self.versions):
            if runs and v == runs[-1][-1] + 1:
                runs[-1].append(v)
            else:
                runs.append([v])
        return ", ".join(f"v{r[0]}" if len(r) == 1 else f"v{r[0]}–{r[-1]}" for r in runs)

    def box(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) in panel fractions, the label set OFFSET_PT above its top point."""
        half = len(self.text) * CHAR_PT / 2 / PANEL_PT[0]
        y0 = self.y + OFFSET_PT / PANEL_PT[1]
        return self.x - half, y0, self.x + half, y0 + LINE_PT / PANEL_PT[1]


def _overlap(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def version_labels(points: Sequence[tuple[float, float, int]]) -> list[VersionLabel]:
    """Labels for (x, y, version) points in panel fractions that do not pile up: a point
    whose label would overlap another's (a plate fitted again, calibrations days apart)
    joins that label, which then names both and sits over the higher point."""
    labels: list[VersionLabel] = []
    for x, y, version in sorted(points):
        new = VersionLabel([version], [x], y)
        merged = True
        while merged:
            merged = False
            for other in labels:
                if _overlap(new.box(), other.box()):
                    labels.remove(other)
                    new = VersionLabel(
                        other.versions + new.versions, other.xs + new.xs, max(other.y, new.y)
                    )
                    merged = True
                    break
        labels.append(new)
    return labels


def _when(point: Mapping[str, Any], k: int) -> datetime:
    # valid_from is when the plate was measured (what stability is about);
    # created_at, when the fit was made, is the fallback.
    raw = point.get("valid_from") or point.get("created_at")
    if not isinstance(raw, str):
        raise ValueError(f"points[{k}] needs 'valid_from' or 'created_at' as an ISO date string")
    try:
        when = datetime.fromisoformat(raw)
    except ValueError as exc:
        raise ValueError(f"points[{k}] has an invalid ISO date {raw!r}") from exc
    if when.tzinfo is not None:
        when = when.astimezone(UTC).replace(tzinfo=None)
    return when


def _xlim(dates: Sequence[datetime]) -> tuple[datetime, datetime]:
    lo, hi = min(dates), max(dates)
    # A lone calibration gets a month around it, not an axis of hours.
    pad = (hi - lo) * 0.06 if hi > lo else timedelta(days=15)
    pad = max(pad, timedelta(hours=12))
    return lo - pad, hi + pad


def _label_versions(
    ax: Axes, rows: Sequence[tuple[Any, ...]], lo: datetime, hi: datetime, top: float
) -> None:
    span = (hi - lo).total_seconds()
    points = [
        ((d - lo).total_seconds() / span, s / top, int(version))
        for d, version, s, _, _ in rows
        if s is not None and version is not None
    ]
    if len(points) > MAX_LABELLED:
        return
    for label in version_labels(points):
        ax.annotate(
            label.text,
            (label.x, label.y),
            xycoords="axes fraction",
            xytext=(0, OFFSET_PT),
            textcoords="offset points",
            ha="center",
            va="bottom",
            fontsize=LABEL_FONT,
            color="0.3",
        )


def timeline(points: Sequence[Mapping[str, Any]]) -> Figure:
    rows = []
    for k, p in enumerate(points):
        if not isinstance(p, Mapping):
            raise ValueError(f"points[{k}] must be an object, got {type(p).__name__}")
        rows.append(
            (
                _when(p, k),
                p.get("version"),
                float_or_none(p.get("s_R")),
                float_or_none(p.get("drift_rms_um")),
                str(p.get("status") or "unknown"),
            )
        )
    rows.sort(key=lambda r: r[0])

    fig = new_figure(7.5, 5.6)
    # No sharex: it would put the axes in matplotlib's process-wide sibling groups,
    # shared by worker threads; the top panel takes the bottom one's limits instead.
    ax_s, ax_d = fig.subplots(2, 1, height_ratios=[1.25, 1])
    ax_s.tick_params(labelbottom=False)
    fig.suptitle("Calibration history: accuracy and drift", fontsize=12, fontweight="bold")
    ax_s.set_ylabel("s_R (µm)", fontsize=10)
    ax_d.set_ylabel("drift RMS (µm)", fontsize=10)
    ax_s.set_title(
        "cross-validated forward s_R of each calibration", fontsize=9, color="0.25", y=1.0
    )
    ax_d.set_title(
        "drift from the previous calibration (RMS over the plate)",
        fontsize=9,
        color="0.25",
        y=1.0,
    )
    for ax in (ax_s, ax_d):
        ax.grid(color="0.9", lw=0.6)
        ax.set_axisbelow(True)
        ax.tick_params(labelsize=8.5)

    if not rows:
        for ax in (ax_s, ax_d):
            ax.text(
                0.5,
                0.5,
                "no calibrations yet",
                transform=ax.transAxes,
                ha="center",
                va="center",
                color="0.4",
                fontsize=11,
            )
            ax.set_yticks([])
        ax_d.xaxis.set_major_locator(mdates.AutoDateLocator())
        return fig

    dates = [r[0] for r in rows]
    s_pairs = [(d, s) for d, _, s, _, _ in rows if s is not None]
    if s_pairs:
        ax_s.plot(*zip(*s_pairs, strict=True), color="0.6", lw=1.0, zorder=1)
    statuses: dict[str, None] = {}
    for d, _, s, _, status in rows:
        if s is None:
            continue
        marker, color = STATUS_STYLE.get(status, OTHER_STYLE)
        # The active calibration on top: refits of one plate share its date.
        z = 4 if status == "active" else 3
        ax_s.plot(
            [d], [s], ls="none", marker=marker, color=color, ms=7, mec="white", mew=0.7, zorder=z
        )
        statuses.setdefault(status)
    top = max((s for _, s in s_pairs), default=1.0) * 1.3
    ax_s.set_ylim(bottom=0, top=top)
    lo, hi = _xlim(dates)
    _label_versions(ax_s, rows, lo, hi, top)

    d_pairs = [(d, v) for d, _, _, v, _ in rows if v is not None]
    if d_pairs:
        ax_d.plot(*zip(*d_pairs, strict=True), color=MEASURED, lw=1.0, marker="o", ms=5)
        ax_d.set_ylim(bottom=0, top=max(v for _, v in d_pairs) * 1.25 or 1.0)
    else:
        ax_d.text(
            0.5,
            0.5,
            "no drift yet (needs two calibrations)" if len(rows) < 2 else "no drift figures",
            transform=ax_d.transAxes,
            ha="center",
            va="center",
            color="0.4",
            fontsize=10,
        )
        ax_d.set_ylim(0, 1)

    for ax in (ax_s, ax_d):
        ax.set_xlim(lo, hi)
        locator = mdates.AutoDateLocator(minticks=3, maxticks=8)
        ax.xaxis.set_major_locator(locator)
        ax.xaxis.set_major_formatter(mdates.ConciseDateFormatter(locator))

    handles = []
    for status in statuses:
        marker, color = STATUS_STYLE.get(status, OTHER_STYLE)
        handles.append(Line2D([], [], ls="none", marker=marker, color=color, ms=7, label=status))
    if handles:
        fig.legend(
            handles=handles,
            loc="outside lower center",
            ncols=len(handles),
            fontsize=8.5,
            frameon=False,
            title="status",
            title_fontsize=8.5,
        )
    return fig
