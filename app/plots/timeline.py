"""A device's history: s_R and drift of each calibration over time."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from datetime import UTC, datetime, timedelta
from typing import Any

import matplotlib.dates as mdates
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
        ax_s.plot(
            [d], [s], ls="none", marker=marker, color=color, ms=7, mec="white", mew=0.7, zorder=3
        )
        statuses.setdefault(status)
    if len(rows) <= MAX_LABELLED:
        for k, (d, version, s, _, _) in enumerate(rows):
            if s is None or version is None:
                continue
            # Alternate above and below so that neighbours' labels do not collide.
            dy = 8 if k % 2 == 0 else -14
            ax_s.annotate(
                f"v{version}",
                (d, s),
                xytext=(0, dy),
                textcoords="offset points",
                ha="center",
                fontsize=7.5,
                color="0.3",
            )
    ax_s.set_ylim(bottom=0, top=max((s for _, s in s_pairs), default=1.0) * 1.3)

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

    lo, hi = min(dates), max(dates)
    # A lone calibration gets a month around it, not an axis of hours.
    pad = (hi - lo) * 0.06 if hi > lo else timedelta(days=15)
    pad = max(pad, timedelta(hours=12))
    for ax in (ax_s, ax_d):
        ax.set_xlim(lo - pad, hi + pad)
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
