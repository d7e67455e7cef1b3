"""Plate maps: distortion and residual vector maps, distortion and uncertainty heat maps,
drift field.

All maps share one frame: ideal node positions in mm on the plate (x to the
right, y up, row i grows with y), equal aspect, the node lattice in light grey.
Vectors are in µm and drawn magnified so that the largest is about one plate
step long; the factor is in the subtitle and a reference arrow states a length.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle
from matplotlib.ticker import MaxNLocator

from ._base import (
    FILLED,
    FLAGGED,
    HIGHLIGHT,
    LATTICE,
    MEASURED,
    MISSING,
    OUTLIER,
    BoolArray,
    FloatArray,
    Geometry,
    bool_grid,
    float_or_none,
    fmt_factor,
    fmt_um,
    geometry,
    grid,
    join_wrapped,
    key_length,
    magnification,
    method_label,
    new_figure,
    node_index,
    section,
)

#: Vector maps leave room for arrows up to this many (shown) steps long.
ARROW_MARGIN = 1.3
#: Axes height (in) of a square plate; figures are 7 in wide, their height
#: follows the plate's aspect ratio so that a long plate gets no empty band.
SQUARE_AXES_IN = 4.9
DECORATION_IN = 1.5
TITLE_SIZE = 12
SUBTITLE_SIZE = 9


@dataclass(frozen=True)
class VectorScale:
    """One arrow scale for several vector maps (the compare page's two versions): the
    magnification and the reference arrow that fit the largest vector of them all."""

    magnification: float
    largest_um: float
    #: Said in the subtitle after the factor, e.g. "one scale for v2 and v3".
    note: str = ""


def distortion_vectors(report: Mapping[str, Any]) -> tuple[Geometry, FloatArray, FloatArray]:
    """The plate and the distortion vectors (µm) a distortion map draws."""
    geom = geometry(section(report, "plate", "report"))
    dist = section(report, "distortion", "report")
    dx = grid(section(dist, "x", "report.distortion"), geom.shape, "report.distortion.x")
    dy = grid(section(dist, "y", "report.distortion"), geom.shape, "report.distortion.y")
    return geom, dx, dy


def residual_vectors(report: Mapping[str, Any]) -> tuple[Geometry, FloatArray, FloatArray]:
    """The plate and the forward residual vectors (µm) a residual map draws."""
    geom = geometry(section(report, "plate", "report"))
    res = section(section(report, "forward", "report"), "residuals", "report.forward")
    rx = grid(
        section(res, "x", "report.forward.residuals"), geom.shape, "report.forward.residuals.x"
    )
    ry = grid(
        section(res, "y", "report.forward.residuals"), geom.shape, "report.forward.residuals.y"
    )
    return geom, rx, ry


VECTORS = {"distortion": distortion_vectors, "residuals": residual_vectors}


def shared_scale(kind: str, reports: Sequence[Mapping[str, Any]], note: str = "") -> VectorScale:
    """The arrow scale that fits every report's ``kind`` map: the smallest of their own
    magnifications (so the map with the largest vectors, relative to its plate step,
    decides) and a reference arrow for the largest vector of all."""
    if kind not in VECTORS:
        raise ValueError(f"no vector map {kind!r}; vector maps: {', '.join(VECTORS)}")
    mags, largest = [], 0.0
    for report in reports:
        geom, vx, vy = VECTORS[kind](report)
        mags.append(magnification(vx, vy, geom.step * geom.stride))
        largest = max(largest, _largest(vx, vy)[0])
    return VectorScale(min(mags, default=1.0), largest, note)


def _scale_of(
    scale: VectorScale | None, geom: Geometry, vx: FloatArray, vy: FloatArray
) -> tuple[float, float]:
    """Magnification and reference-arrow length: the shared ones, else the map's own."""
    if scale is not None:
        return scale.magnification, scale.largest_um
    return magnification(vx, vy, geom.step * geom.stride), _largest(vx, vy)[0]


def _factor(mag: float, scale: VectorScale | None) -> str:
    text = f"vectors {fmt_factor(mag)}"
    return f"{text} ({scale.note})" if scale is not None and scale.note else text


def _figsize(xlim: tuple[float, float], ylim: tuple[float, float]) -> tuple[float, float]:
    ratio = (ylim[1] - ylim[0]) / (xlim[1] - xlim[0])
    return 7.0, float(np.clip(SQUARE_AXES_IN * ratio, 2.0, 7.0)) + DECORATION_IN


def _vector_limits(geom: Geometry) -> tuple[tuple[float, float], tuple[float, float]]:
    """Axes limits (mm): the lattice plus room for arrows up to a (shown) step long."""
    mx = max(ARROW_MARGIN * geom.step * geom.stride, 0.6 * geom.step_x)
    my = max(ARROW_MARGIN * geom.step * geom.stride, 0.6 * geom.step_y)
    return (-geom.half_x - mx, geom.half_x + mx), (-geom.half_y - my, geom.half_y + my)


def _vector_figure(geom: Geometry) -> tuple[Figure, Axes]:
    xlim, ylim = _vector_limits(geom)
    fig = new_figure(*_figsize(xlim, ylim))
    ax = fig.add_subplot()
    _frame(ax, geom)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    return fig, ax


def _frame(ax: Axes, geom: Geometry) -> None:
    """The lattice lines, the plate outline and the axes' labels."""
    hx, hy = geom.half_x, geom.half_y
    xs, ys = geom.x[geom.shown_cols()], geom.y[geom.shown_rows()]
    # One collection, not a Line2D per lattice line (each costs about a millisecond).
    segments = [((x, -hy), (x, hy)) for x in xs] + [((-hx, y), (hx, y)) for y in ys]
    ax.add_collection(
        LineCollection(segments, colors=LATTICE, linewidths=0.5, zorder=0), autolim=False
    )
    # The outline is the lattice's extent plus half a step: the area a node stands for.
    ox, oy = hx + geom.step_x / 2, hy + geom.step_y / 2
    ax.add_patch(Rectangle((-ox, -oy), 2 * ox, 2 * oy, fill=False, ec="0.35", lw=1.0, zorder=0.5))
    ax.set_aspect("equal")
    ax.set_xlabel("x on the plate (mm)")
    ax.set_ylabel("y on the plate (mm)")
    ax.tick_params(labelsize=9)


def _titles(fig: Figure, ax: Axes, title: str, parts: list[str]) -> None:
    fig.suptitle(title, fontsize=TITLE_SIZE, fontweight="bold")
    # An explicit y skips matplotlib's title auto-placement (a tick layout pass);
    # nothing is drawn above these axes, so the default pad is right.
    ax.set_title(join_wrapped(parts, width=88), fontsize=SUBTITLE_SIZE, color="0.25", y=1.0)


def _quiver(
    ax: Axes,
    geom: Geometry,
    vx: FloatArray,
    vy: FloatArray,
    mask: BoolArray,
    mag: float,
    color: str,
    always: tuple[int, int] | None = None,
) -> Any:
    """Arrows at the shown nodes in ``mask`` (plus ``always``, the highlighted node)."""
    X, Y = geom.mesh()
    shown = geom.shown()
    if always is not None:
        shown[always] = True
    sel = mask & shown & np.isfinite(vx) & np.isfinite(vy)
    # scale is in vector units (µm) per data unit (mm) of arrow length.
    return ax.quiver(
        X[sel],
        Y[sel],
        vx[sel],
        vy[sel],
        color=color,
        angles="xy",
        scale_units="xy",
        scale=1000.0 / mag,
        pivot="tail",
        width=0.0045,
        headwidth=3.5,
        headlength=4.5,
        headaxislength=4.0,
        minlength=0.5,
        zorder=3,
    )


def _key(q: Any, largest_um: float) -> None:
    """Reference arrow in the legend band under the axes, right-aligned."""
    length = key_length(largest_um)
    q.axes.quiverkey(
        q,
        X=0.86,
        Y=0.035,
        U=length,
        label=f"{length:g} µm",
        labelpos="E",
        coordinates="figure",
        fontproperties={"size": 9},
        labelsep=0.06,
    )


def _thinning(geom: Geometry) -> str:
    k = geom.stride
    return "" if k == 1 else f"arrows at 1 node in {k} per axis"


def _legend(fig: Figure, handles: list[Any]) -> None:
    # Left of the reference arrow, in a band of its own so nothing overlaps the map.
    fig.legend(
        handles=handles,
        loc="outside lower left",
        ncols=min(len(handles), 3),
        fontsize=8.5,
        frameon=False,
        handlelength=1.5,
        columnspacing=1.2,
    )


def _node_markers(ax: Axes, geom: Geometry, where: BoolArray, **style: Any) -> Line2D | None:
    if not where.any():
        return None
    X, Y = geom.mesh()
    (line,) = ax.plot(X[where], Y[where], ls="none", zorder=4, **style)
    return line


def _arrow_handle(color: str, label: str) -> Line2D:
    return Line2D([], [], color=color, marker=r"$\rightarrow$", ls="none", ms=14, label=label)


def _highlight(ax: Axes, geom: Geometry, node: tuple[int, int], text: str, label: str) -> Line2D:
    """Ring a node and annotate it, the text pushed towards the plate centre."""
    row, col = node
    x, y = geom.x[col], geom.y[row]
    (ring,) = ax.plot(
        [x],
        [y],
        ls="none",
        marker="o",
        ms=13,
        mfc="none",
        mec=HIGHLIGHT,
        mew=1.8,
        zorder=5,
        label=label,
    )
    dx = -1 if x > 0 else 1
    dy = -1 if y > 0 else 1
    ax.annotate(
        text,
        (x, y),
        xytext=(dx * 16, dy * 16),
        textcoords="offset points",
        ha="right" if dx < 0 else "left",
        va="top" if dy < 0 else "bottom",
        fontsize=8.5,
        color=HIGHLIGHT,
        bbox={
            "boxstyle": "round,pad=0.25",
            "fc": "white",
            "ec": HIGHLIGHT,
            "lw": 0.8,
            "alpha": 0.85,
        },
        arrowprops={"arrowstyle": "-", "color": HIGHLIGHT, "lw": 0.8, "shrinkB": 7},
        zorder=6,
    )
    return ring


def _node_status(report: Mapping[str, Any], geom: Geometry) -> tuple[BoolArray, BoolArray]:
    nodes = report.get("nodes") or {}
    valid = bool_grid(nodes.get("valid"), geom.shape, "report.nodes.valid", default=True)
    filled = bool_grid(nodes.get("filled"), geom.shape, "report.nodes.filled", default=False)
    return valid, filled & ~valid


def _outliers(report: Mapping[str, Any], geom: Geometry) -> BoolArray:
    """Nodes listed in ``report.outliers`` (misplaced crosses), as a plate mask."""
    out = np.zeros(geom.shape, bool)
    listed = report.get("outliers")
    if listed is None:
        return out
    if not isinstance(listed, list):
        raise ValueError(f"report.outliers must be a list, got {type(listed).__name__}")
    for k, item in enumerate(listed):
        if not isinstance(item, Mapping):
            raise ValueError(f"report.outliers[{k}] must be an object with row and col")
        rc = node_index([item.get("row"), item.get("col")], geom, f"report.outliers[{k}]")
        if rc is not None:
            out[rc] = True
    return out


def _outlier_label(report: Mapping[str, Any], count: int) -> str:
    mode = (report.get("outlier_test") or {}).get("mode")
    how = {"reject": ", left out", "flag": ", kept"}.get(str(mode), "")
    return f"misplaced cross ({count}{how})"


def _outlier_markers(
    ax: Axes, geom: Geometry, report: Mapping[str, Any], where: BoolArray
) -> Line2D | None:
    """A filled dark-red X on each misplaced cross, drawn above everything but rings."""
    return _node_markers(
        ax,
        geom,
        where,
        marker="X",
        ms=9,
        mfc=OUTLIER,
        mec="white",
        mew=0.8,
        label=_outlier_label(report, int(where.sum())),
    )


def _largest(vx: FloatArray, vy: FloatArray) -> tuple[float, tuple[int, int] | None]:
    length = np.hypot(vx, vy)
    if not np.isfinite(length).any():
        return 0.0, None
    flat = int(np.nanargmax(length))
    row, col = divmod(flat, length.shape[1])
    return float(length[row, col]), (row, col)


# --------------------------------------------------------------------------- distortion


def distortion(report: Mapping[str, Any], scale: VectorScale | None = None) -> Figure:
    geom, dx, dy = distortion_vectors(report)
    dist = section(report, "distortion", "report")
    _, filled = _node_status(report, geom)
    outliers = _outliers(report, geom)
    filled &= ~outliers
    has_value = np.isfinite(dx) & np.isfinite(dy)

    mag, key_um = _scale_of(scale, geom, dx, dy)
    largest, at = _largest(dx, dy)

    fig, ax = _vector_figure(geom)

    # The classic picture: the lattice as the device sees it, magnified; a missing
    # node (NaN) breaks its lines.
    X, Y = geom.mesh()
    sub = np.ix_(geom.shown_rows(), geom.shown_cols())
    GX = np.where(has_value, X + dx * mag / 1000.0, np.nan)[sub]
    GY = np.where(has_value, Y + dy * mag / 1000.0, np.nan)[sub]
    lines = [np.column_stack(p) for p in zip(GX, GY, strict=True)]
    lines += [np.column_stack(p) for p in zip(GX.T, GY.T, strict=True)]
    ax.add_collection(
        LineCollection(lines, colors=MEASURED, linewidths=0.6, alpha=0.35, zorder=1),
        autolim=False,
    )

    handles: list[Any] = []
    q = _quiver(ax, geom, dx, dy, ~filled, mag, MEASURED, always=at)
    handles.append(_arrow_handle(MEASURED, "measured node"))
    if (filled & has_value).any():
        _quiver(ax, geom, dx, dy, filled, mag, FILLED)
    marker = _node_markers(
        ax,
        geom,
        filled,
        marker="o",
        ms=6,
        mfc="white",
        mec=FILLED,
        mew=1.5,
        label="filled node (not measured)",
    )
    if marker is not None:
        handles.append(marker)
    marker = _node_markers(
        ax,
        geom,
        ~has_value & ~outliers,
        marker="x",
        ms=6,
        color=MISSING,
        mew=1.3,
        label="no value",
    )
    if marker is not None:
        handles.append(marker)
    marker = _outlier_markers(ax, geom, report, outliers)
    if marker is not None:
        handles.append(marker)
    handles.append(Line2D([], [], color=MEASURED, lw=0.8, alpha=0.5, label="distorted lattice"))
    _legend(fig, handles)
    if key_um > 0:
        _key(q, key_um)

    reference = dist.get("reference")
    title = "Non-linear distortion"
    if reference:
        title += f" (after the best {reference} map)"
    parts = [method_label(report), _factor(mag, scale), _thinning(geom)]
    if at is not None:
        parts.append(f"max {fmt_um(largest)} at row {at[0]}, col {at[1]}")
    _titles(fig, ax, title, parts)
    return fig


# --------------------------------------------------------------------------- surface


def _peak_scale_legend(
    fig: Figure,
    ax: Axes,
    mesh: Any,
    geom: Geometry,
    at: tuple[int, int] | None,
    largest: float,
    handles: list[Any],
    scale_label: str,
) -> None:
    """A magnitude map's finish: its peak marked, its colour bar, the legend below."""
    if at is not None:
        (peak,) = ax.plot(
            [geom.x[at[1]]],
            [geom.y[at[0]]],
            ls="none",
            marker="+",
            ms=10,
            mew=1.6,
            color=HIGHLIGHT,
            zorder=4,
            label=f"max {fmt_um(largest)}",
        )
        handles.append(peak)
    cbar = fig.colorbar(mesh, ax=ax, shrink=0.85, pad=0.02)
    cbar.set_label(scale_label, fontsize=10)
    cbar.ax.tick_params(labelsize=9)
    if handles:
        fig.legend(
            handles=handles,
            loc="outside lower center",
            ncols=len(handles),
            fontsize=8.5,
            frameon=False,
        )


def surface(report: Mapping[str, Any]) -> Figure:
    geom = geometry(section(report, "plate", "report"))
    dist = section(report, "distortion", "report")
    dx = grid(section(dist, "x", "report.distortion"), geom.shape, "report.distortion.x")
    dy = grid(section(dist, "y", "report.distortion"), geom.shape, "report.distortion.y")
    _, filled = _node_status(report, geom)
    magnitude = np.ma.masked_invalid(np.hypot(dx, dy))
    largest, at = _largest(dx, dy)

    # Cells centred on the nodes: the mesh edges are half a step outside them.
    xe = np.append(geom.x - geom.step_x / 2, geom.x[-1] + geom.step_x / 2)
    ye = np.append(geom.y - geom.step_y / 2, geom.y[-1] + geom.step_y / 2)
    xlim = (xe[0] - geom.step_x * 0.3, xe[-1] + geom.step_x * 0.3)
    ylim = (ye[0] - geom.step_y * 0.3, ye[-1] + geom.step_y * 0.3)
    fig = new_figure(*_figsize(xlim, ylim))
    ax = fig.add_subplot()
    vmax = largest if largest > 0 else 1.0
    ax.set_facecolor("0.93")
    mesh = ax.pcolormesh(
        xe, ye, magnitude, cmap="viridis", norm=Normalize(0.0, vmax), shading="flat", zorder=1
    )
    # Hatch where no value is, so a masked node cannot pass for a low one.
    ax.add_patch(
        Rectangle(
            (xe[0], ye[0]),
            xe[-1] - xe[0],
            ye[-1] - ye[0],
            fill=False,
            hatch="///",
            ec="0.7",
            lw=0,
            zorder=0.5,
        )
    )
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal")
    ax.set_xlabel("x on the plate (mm)")
    ax.set_ylabel("y on the plate (mm)")
    ax.tick_params(labelsize=9)

    # Contours through fewer than 5 nodes a side say nothing the cells do not.
    contoured = min(geom.shape) >= 5 and magnitude.count() >= 25 and largest > 0
    if contoured:
        levels = _contour_levels(vmax)
        X, Y = geom.mesh()
        cs = ax.contour(X, Y, magnitude, levels=levels, colors="white", linewidths=0.7, zorder=2)
        ax.clabel(cs, fmt="%g", fontsize=7.5, inline=True, inline_spacing=3)

    handles: list[Any] = []
    marker = _node_markers(
        ax,
        geom,
        filled,
        marker="o",
        ms=5,
        mfc="none",
        mec=FILLED,
        mew=1.4,
        label="filled node (not measured)",
    )
    if marker is not None:
        handles.append(marker)
    if magnitude.mask.any():
        handles.append(Patch(fc="0.93", ec="0.7", hatch="///", label="no value"))
    _peak_scale_legend(fig, ax, mesh, geom, at, largest, handles, "|distortion| (µm)")

    reference = dist.get("reference")
    title = "Distortion magnitude"
    if reference:
        title += f" (after the best {reference} map)"
    parts = [method_label(report), "contours in µm" if contoured else ""]
    if at is not None:
        parts.append(f"max {fmt_um(largest)} at row {at[0]}, col {at[1]}")
    _titles(fig, ax, title, parts)
    return fig


def _contour_levels(vmax: float) -> FloatArray:
    """4 to 8 round levels strictly inside (0, vmax)."""
    levels = np.asarray(
        MaxNLocator(nbins=6, steps=[1, 2, 2.5, 5, 10]).tick_values(0.0, vmax), dtype=np.float64
    )
    return levels[(levels > 0) & (levels < vmax)]


# --------------------------------------------------------------------------- uncertainty


def _uncertainty_values(report: Mapping[str, Any], geom: Geometry) -> FloatArray | None:
    """(rows, cols) forward standard uncertainty √(u_x² + u_y²) in µm, or None when the
    report has no uncertainty maps (a calibration fitted before they existed)."""
    unc = report.get("uncertainty")
    if unc is None:
        return None
    where = "report.uncertainty.forward.values"
    forward = section(unc, "forward", "report.uncertainty")
    values = section(forward, "values", "report.uncertainty.forward")
    try:
        arr = np.array(
            [[[np.nan if v is None else v for v in node] for node in row] for row in values],
            dtype=float,
        )
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"{where} must be a {geom.rows}×{geom.cols}×2 table of numbers or null"
        ) from exc
    if arr.shape != (*geom.shape, 2):
        raise ValueError(
            f"{where} has shape {'×'.join(map(str, arr.shape))}, "
            f"the plate is {geom.rows}×{geom.cols} (×2 coordinates)"
        )
    # The maps are in mm (forward), drawn in µm like every other plate map.
    scale = 1000.0 if forward.get("unit", "mm") == "mm" else 1.0
    return np.asarray(np.hypot(arr[..., 0], arr[..., 1]) * scale, dtype=np.float64)


def _pair(value: Any) -> str:
    if not isinstance(value, list | tuple) or len(value) != 2:
        return ""
    a, b = (float_or_none(v) for v in value)
    if a is None or b is None:
        return ""
    return f"{a:.2f}, {b:.2f} µm"


def uncertainty(report: Mapping[str, Any]) -> Figure:
    """Heat map of the forward standard uncertainty over the plate, misplaced crosses marked."""
    geom = geometry(section(report, "plate", "report"))
    values = _uncertainty_values(report, geom)
    outliers = _outliers(report, geom)
    xe = np.append(geom.x - geom.step_x / 2, geom.x[-1] + geom.step_x / 2)
    ye = np.append(geom.y - geom.step_y / 2, geom.y[-1] + geom.step_y / 2)
    xlim = (xe[0] - geom.step_x * 0.3, xe[-1] + geom.step_x * 0.3)
    ylim = (ye[0] - geom.step_y * 0.3, ye[-1] + geom.step_y * 0.3)
    fig = new_figure(*_figsize(xlim, ylim))
    ax = fig.add_subplot()
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal")
    ax.set_xlabel("x on the plate (mm)")
    ax.set_ylabel("y on the plate (mm)")
    ax.tick_params(labelsize=9)
    title = "Standard uncertainty of a transformed point (forward)"
    if values is None:
        _frame(ax, geom)
        ax.text(
            0.5,
            0.5,
            "No uncertainty maps: this calibration\nwas fitted before they existed.",
            transform=ax.transAxes,
            ha="center",
            va="center",
            fontsize=11,
            color="0.3",
            bbox={"boxstyle": "round,pad=0.5", "fc": "white", "ec": "0.7"},
        )
        _titles(fig, ax, title, [method_label(report), "fit the plate again to get them"])
        return fig

    magnitude = np.ma.masked_invalid(values)
    largest = float(magnitude.max()) if magnitude.count() else 0.0
    at: tuple[int, int] | None = None
    if magnitude.count():
        row, col = divmod(int(np.ma.argmax(magnitude)), geom.cols)
        at = (row, col)
    lowest = float(magnitude.min()) if magnitude.count() else 0.0
    # The colours span the plate's own range: the model-error floor is the same
    # everywhere, and a scale from zero would paint the whole plate one colour.
    spread = largest - lowest > 1e-3 * largest
    vmin, vmax = (lowest, largest) if spread else (0.0, largest if largest > 0 else 1.0)
    ax.set_facecolor("0.93")
    mesh = ax.pcolormesh(
        xe, ye, magnitude, cmap="viridis", norm=Normalize(vmin, vmax), shading="flat", zorder=1
    )
    contoured = min(geom.shape) >= 5 and magnitude.count() >= 25 and spread
    if contoured:
        levels = np.asarray(
            MaxNLocator(nbins=6, steps=[1, 2, 2.5, 5, 10]).tick_values(vmin, vmax),
            dtype=np.float64,
        )
        levels = levels[(levels > vmin) & (levels < vmax)]
        if levels.size:
            X, Y = geom.mesh()
            cs = ax.contour(
                X, Y, magnitude, levels=levels, colors="white", linewidths=0.7, zorder=2
            )
            ax.clabel(cs, fmt="%g", fontsize=7.5, inline=True, inline_spacing=3)
        else:
            contoured = False

    handles: list[Any] = []
    marker = _outlier_markers(ax, geom, report, outliers)
    if marker is not None:
        handles.append(marker)
    if magnitude.mask.any():
        handles.append(Patch(fc="0.93", ec="0.7", label="no value"))
    _peak_scale_legend(fig, ax, mesh, geom, at, largest, handles, "√(u_x² + u_y²) (µm, 1σ)")

    forward = (report.get("uncertainty") or {}).get("forward") or {}
    parts = [method_label(report)]
    noise, model_error = _pair(forward.get("noise")), _pair(forward.get("model_error"))
    if noise:
        parts.append(f"noise through the fit from σ = {noise}")
    if model_error:
        parts.append(f"model error {model_error}")
    if at is not None:
        parts.append(f"max {fmt_um(largest)} at row {at[0]}, col {at[1]}")
    parts.append("contours in µm" if contoured else "")
    _titles(fig, ax, title, parts)
    return fig


# --------------------------------------------------------------------------- residuals


def residuals(report: Mapping[str, Any], scale: VectorScale | None = None) -> Figure:
    geom, rx, ry = residual_vectors(report)
    fwd = section(report, "forward", "report")
    figures = fwd.get("figures") or {}
    has_value = np.isfinite(rx) & np.isfinite(ry)
    _, filled = _node_status(report, geom)
    outliers = _outliers(report, geom)

    mag, key_um = _scale_of(scale, geom, rx, ry)
    largest, at = _largest(rx, ry)
    r_max = float_or_none(figures.get("R_max"))
    r_max_at = node_index(figures.get("R_max_at"), geom, "report.forward.figures.R_max_at")
    if r_max_at is None:
        r_max_at, r_max = at, largest
    elif r_max is None:
        r_max = float(np.hypot(rx[r_max_at], ry[r_max_at]))

    fig, ax = _vector_figure(geom)
    q = _quiver(ax, geom, rx, ry, np.ones(geom.shape, bool), mag, MEASURED, always=r_max_at)
    handles: list[Any] = [_arrow_handle(MEASURED, "residual (true − fitted)")]

    marker = _node_markers(
        ax,
        geom,
        ~has_value & ~filled & ~outliers,
        marker="x",
        ms=6,
        color=MISSING,
        mew=1.3,
        label="missing node",
    )
    if marker is not None:
        handles.append(marker)
    marker = _node_markers(
        ax,
        geom,
        filled & ~has_value & ~outliers,
        marker="o",
        ms=6,
        mfc="white",
        mec=FILLED,
        mew=1.5,
        label="filled node (no residual)",
    )
    if marker is not None:
        handles.append(marker)
    marker = _outlier_markers(ax, geom, report, outliers)
    if marker is not None:
        handles.append(marker)

    flagged = _flagged(report, geom)
    if flagged is not None and flagged.any():
        marker = _node_markers(
            ax,
            geom,
            flagged,
            marker="D",
            ms=9,
            mfc="none",
            mec=FLAGGED,
            mew=1.6,
            label=_flagged_label(report, int(flagged.sum())),
        )
        handles.append(marker)
    if r_max_at is not None and r_max is not None:
        handles.append(_highlight(ax, geom, r_max_at, f"R_max = {fmt_um(r_max)}", "R_max node"))
    _legend(fig, handles)
    if key_um > 0:
        _key(q, key_um)

    parts = [method_label(report)]
    s_r = float_or_none(figures.get("s_R"))
    if s_r is not None:
        parts.append(f"s_R = {fmt_um(s_r)}")
    if r_max is not None and r_max_at is not None:
        parts.append(f"R_max = {fmt_um(r_max)} at row {r_max_at[0]}, col {r_max_at[1]}")
    n = figures.get("n")
    if n is not None:
        parts.append(f"n = {n}")
    parts.append(_factor(mag, scale))
    parts.append(_thinning(geom))
    _titles(fig, ax, "Forward residuals at the plate nodes", parts)
    return fig


def _flagged_label(report: Mapping[str, Any], count: int) -> str:
    """The legend of stability-flagged nodes. A flagged node is one whose repetitions
    look drifting at level p; a plate with about p·tests of them is stable (they are
    false alarms), so only the plate's verdict may call it drifting."""
    verdict = (report.get("stability") or {}).get("verdict")
    label = f"flagged by the stability test ({count})"
    if verdict == "drifting":
        return f"{label}; plate drifting"
    if verdict == "stable":
        return f"{label}; plate stable"
    return label


def _flagged(report: Mapping[str, Any], geom: Geometry) -> BoolArray | None:
    stability = report.get("stability")
    if not isinstance(stability, Mapping):
        return None
    nodes = stability.get("flagged_nodes")
    if nodes is None:
        return None
    out = np.zeros(geom.shape, bool)
    for k, node in enumerate(nodes):
        rc = node_index(node, geom, f"report.stability.flagged_nodes[{k}]")
        if rc is not None:
            out[rc] = True
    return out


# --------------------------------------------------------------------------- drift


def drift(diff: Mapping[str, Any], plate: Mapping[str, Any]) -> Figure:
    """``diff`` is the drift report: rms_um, max_um, max_at, field.x / field.y (µm)."""
    geom = geometry(plate, "plate")
    field = section(diff, "field", "drift")
    fx = grid(section(field, "x", "drift.field"), geom.shape, "drift.field.x")
    fy = grid(section(field, "y", "drift.field"), geom.shape, "drift.field.y")
    mag = magnification(fx, fy, geom.step * geom.stride)
    largest, at = _largest(fx, fy)
    rms = float_or_none(diff.get("rms_um"))
    max_um = float_or_none(diff.get("max_um"))
    max_at = node_index(diff.get("max_at"), geom, "drift.max_at")
    if max_at is None:
        max_at, max_um = at, (largest if at is not None else None)
    elif max_um is None:
        max_um = float(np.hypot(fx[max_at], fy[max_at]))

    fig, ax = _vector_figure(geom)
    q = _quiver(ax, geom, fx, fy, np.ones(geom.shape, bool), mag, MEASURED, always=max_at)
    handles: list[Any] = [_arrow_handle(MEASURED, "new − old position")]
    marker = _node_markers(
        ax,
        geom,
        ~(np.isfinite(fx) & np.isfinite(fy)),
        marker="x",
        ms=6,
        color=MISSING,
        mew=1.3,
        label="no value",
    )
    if marker is not None:
        handles.append(marker)
    if max_at is not None and max_um is not None:
        handles.append(_highlight(ax, geom, max_at, f"max {fmt_um(max_um)}", "largest drift"))
    _legend(fig, handles)
    if largest > 0:
        _key(q, largest)

    parts = []
    if rms is not None:
        parts.append(f"RMS {fmt_um(rms)}")
    if max_um is not None and max_at is not None:
        parts.append(f"max {fmt_um(max_um)} at row {max_at[0]}, col {max_at[1]}")
    parts.append(f"vectors {fmt_factor(mag)}")
    parts.append(_thinning(geom))
    _titles(fig, ax, "Drift between two calibrations", parts)
    return fig
