"""Shared plumbing of the plots: figures, output bytes, report parsing, scales.

Thread safety: every call builds its own :class:`~matplotlib.figure.Figure` with
an explicit canvas; pyplot (and its global figure manager) is never imported.
The only process-wide setting touched is ``svg.hashsalt``: without a fixed salt
the SVG backend names clip paths and glyphs from a random UUID, so two renders
of the same report would differ and could not share an ETag.
"""

from __future__ import annotations

import io
import logging
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import matplotlib as mpl
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.backends.backend_pdf import PdfPages
from matplotlib.backends.backend_svg import FigureCanvasSVG
from matplotlib.figure import Figure
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

FORMATS = ("svg", "png")
#: PNG resolution: a 7 × 6 in figure is 840 × 720 px, sharp on a laptop screen.
PNG_DPI = 120
SVG_HASH_SALT = "calib-plots"

# Colour-blind-safe roles (Okabe–Ito), used the same way in every plot.
MEASURED = "#0b3d91"
FILLED = "#e69f00"
MISSING = "0.55"
HIGHLIGHT = "#d55e00"
FLAGGED = "#cc79a7"
#: Misplaced crosses (``report.outliers``): a filled X, dark red, in every map.
OUTLIER = "#a50026"
LATTICE = "0.82"

#: Nice mantissas for magnifications: consecutive values differ by at most 4/3,
#: so the largest arrow is always between 3/4 and 1 plate step.
MAGNIFICATION_MANTISSAS = (1.0, 1.2, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0)
#: Beyond this many nodes along a side, vector maps thin the nodes: 100 arrows
#: across 5 inches are unreadable, and each costs render time.
MAX_ARROWS_PER_SIDE = 31
#: Mantissas for the length of a reference arrow, stated in µm.
KEY_MANTISSAS = (1.0, 2.0, 5.0)


def check_format(fmt: str) -> None:
    if fmt not in FORMATS:
        raise ValueError(f"unknown plot format {fmt!r}; known formats: {', '.join(FORMATS)}")


def new_figure(
    width: float, height: float, layout: Literal["constrained"] | None = "constrained"
) -> Figure:
    fig = Figure(figsize=(width, height), layout=layout)
    FigureCanvasAgg(fig)
    return fig


def figure_bytes(fig: Figure, fmt: str) -> bytes:
    """Render ``fig`` to SVG or PNG bytes, identical for identical figures.

    The canvases' own ``print_svg``/``print_png`` are called rather than
    ``print_figure``: the figure draws once, running its constrained layout in
    that draw, where ``print_figure`` adds a second, layout-only draw (a third of
    the render time).
    """
    check_format(fmt)
    buf = io.BytesIO()
    if fmt == "svg":
        # Re-checked on every call: rcdefaults() elsewhere would reset it to None.
        if mpl.rcParams["svg.hashsalt"] is None:
            mpl.rcParams["svg.hashsalt"] = SVG_HASH_SALT
        FigureCanvasSVG(fig).print_svg(buf, metadata={"Date": None})
    else:
        fig.set_dpi(PNG_DPI)
        # zlib level 3: a fifth of the render time saved for 5 % more bytes.
        FigureCanvasAgg(fig).print_png(
            buf, metadata={"Software": None}, pil_kwargs={"compress_level": 3}
        )
    return buf.getvalue()


def figure_pixels(fig: Figure, dpi: float) -> NDArray[np.uint8]:
    """(H, W, 3) RGB pixels of ``fig`` drawn at ``dpi``: how a document places a plot
    (matplotlib cannot nest one figure's vector drawing in another's page)."""
    fig.set_dpi(dpi)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


#: fontTools logs every table of every font it subsets for a PDF at INFO: dozens of lines
#: a document in the service's log, none of them news.
logging.getLogger("fontTools").setLevel(logging.WARNING)


def pdf_bytes(figures: Iterable[Figure], metadata: Mapping[str, str]) -> bytes:
    """A PDF of one page per figure (each its figure's size), identical for identical
    figures: no creation date. Fonts are embedded as TrueType (``pdf.fonttype`` 42) so
    that every viewer can search and copy the text."""
    buf = io.BytesIO()
    info: dict[str, str | None] = {"CreationDate": None, "Creator": "calib-service"}
    info.update(metadata)
    with mpl.rc_context({"pdf.fonttype": 42}), PdfPages(buf, metadata=info) as pdf:
        for fig in figures:
            pdf.savefig(fig)
    return buf.getvalue()


# --------------------------------------------------------------------------- scales


def nice_floor(value: float, mantissas: Sequence[float] = MAGNIFICATION_MANTISSAS) -> float:
    """Largest ``m·10^k`` (m in ``mantissas``) not above ``value`` (> 0)."""
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"nice_floor needs a finite positive value, got {value!r}")
    exponent = math.floor(math.log10(value))
    best = 0.0
    for k in (exponent - 1, exponent, exponent + 1):
        for m in mantissas:
            candidate = m * 10.0**k
            # Relative tolerance: 2000 must not become 1500 because of rounding in log10.
            if candidate <= value * (1 + 1e-9) and candidate > best:
                best = candidate
    return float(f"{best:.6g}")


def magnification(vx_um: Any, vy_um: Any, step_mm: float) -> float:
    """Arrow magnification that draws the largest vector about one plate step long.

    Parameters
    ----------
    vx_um, vy_um : array_like, same shape, µm
        Vector components; NaN where a node has no vector.
    step_mm : float
        Plate step in mm (the smaller of ``step_x``, ``step_y``).

    Returns
    -------
    float
        A round factor (1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6 or 8 × 10^k) such that the
        largest vector, magnified, is between 3/4 of a step and one step long.
        1.0 when there is no non-zero vector.

    Examples
    --------
    >>> magnification([3.0, -10.0], [4.0, 0.0], 10.0)  # largest 10 µm, step 10 mm
    1000.0
    """
    length = np.hypot(np.asarray(vx_um, dtype=float), np.asarray(vy_um, dtype=float))
    finite = length[np.isfinite(length)]
    largest = float(finite.max()) if finite.size else 0.0
    if largest <= 0:
        return 1.0
    return nice_floor(step_mm * 1000.0 / largest)


def key_length(largest_um: float) -> float:
    """A 1-2-5 round length (µm) not above the largest vector, for the reference arrow."""
    if not math.isfinite(largest_um) or largest_um <= 0:
        return 1.0
    return nice_floor(largest_um, KEY_MANTISSAS)


def fmt_factor(m: float) -> str:
    return f"×{m:.10g}"


def fmt_um(value: float | None) -> str:
    """µm with a sensible number of decimals for a 1 µm class instrument."""
    if value is None or not math.isfinite(value):
        return "–"
    a = abs(value)
    if a >= 100:
        return f"{value:.0f} µm"
    if a >= 10:
        return f"{value:.1f} µm"
    if a >= 0.1:
        return f"{value:.2f} µm"
    return f"{value:.3g} µm"


def join_wrapped(parts: Sequence[str], width: int = 88, sep: str = " · ") -> str:
    """Join title parts with ``sep``, breaking lines between parts, not inside them."""
    lines: list[str] = []
    for part in (p for p in parts if p):
        if lines and len(lines[-1] + sep + part) <= width:
            lines[-1] += sep + part
        else:
            lines.append(part)
    return "\n".join(lines)


# --------------------------------------------------------------------------- report parsing


@dataclass(frozen=True)
class Geometry:
    rows: int
    cols: int
    step_x: float
    step_y: float

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    @property
    def step(self) -> float:
        return min(self.step_x, self.step_y)

    @property
    def x(self) -> FloatArray:
        """(cols,) ideal x of each column, mm."""
        return (np.arange(self.cols, dtype=np.float64) - (self.cols - 1) / 2.0) * self.step_x

    @property
    def y(self) -> FloatArray:
        """(rows,) ideal y of each row, mm."""
        return (np.arange(self.rows, dtype=np.float64) - (self.rows - 1) / 2.0) * self.step_y

    def mesh(self) -> tuple[FloatArray, FloatArray]:
        """(rows, cols) ideal x and y of every node, mm."""
        X, Y = np.meshgrid(self.x, self.y)
        return X, Y

    @property
    def stride(self) -> int:
        """Vector maps draw every ``stride``-th row and column of a dense plate."""
        return max(1, math.ceil(max(self.rows, self.cols) / MAX_ARROWS_PER_SIDE))

    def shown_rows(self) -> NDArray[np.intp]:
        return _centred_range(self.rows, self.stride)

    def shown_cols(self) -> NDArray[np.intp]:
        return _centred_range(self.cols, self.stride)

    def shown(self) -> BoolArray:
        """(rows, cols) True at the nodes a vector map draws (all of them up to 31 × 31)."""
        out = np.zeros(self.shape, bool)
        out[np.ix_(self.shown_rows(), self.shown_cols())] = True
        return out

    @property
    def half_x(self) -> float:
        return (self.cols - 1) / 2.0 * self.step_x

    @property
    def half_y(self) -> float:
        return (self.rows - 1) / 2.0 * self.step_y


def _centred_range(n: int, stride: int) -> NDArray[np.intp]:
    # Symmetric about the plate centre, so a thinned map keeps the plate's symmetry.
    return np.arange((n - 1) % stride // 2, n, stride)


def section(mapping: Mapping[str, Any], key: str, where: str) -> Any:
    if not isinstance(mapping, Mapping):
        raise ValueError(f"{where} must be an object, got {type(mapping).__name__}")
    if key not in mapping or mapping[key] is None:
        raise ValueError(f"{where} has no {key!r}")
    return mapping[key]


def geometry(plate: Mapping[str, Any], where: str = "report.plate") -> Geometry:
    values = {k: section(plate, k, where) for k in ("rows", "cols", "step_x", "step_y")}
    for k in ("rows", "cols"):
        v = values[k]
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{where}.{k} must be a positive integer, got {v!r}")
    for k in ("step_x", "step_y"):
        v = values[k]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
            raise ValueError(f"{where}.{k} must be a positive number of mm, got {v!r}")
    return Geometry(
        values["rows"], values["cols"], float(values["step_x"]), float(values["step_y"])
    )


def grid(value: Any, shape: tuple[int, int], where: str) -> FloatArray:
    """Nested rows × cols list with nulls → (rows, cols) float array with NaN."""
    try:
        arr = np.array([[np.nan if v is None else v for v in row] for row in value], dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"{where} must be a {shape[0]}×{shape[1]} table of numbers or null"
        ) from exc
    if arr.shape != shape:
        raise ValueError(
            f"{where} has shape {'×'.join(map(str, arr.shape))}, the plate is {shape[0]}×{shape[1]}"
        )
    return arr


def bool_grid(value: Any, shape: tuple[int, int], where: str, default: bool) -> BoolArray:
    if value is None:
        return np.full(shape, default)
    arr = grid([[default if v is None else bool(v) for v in row] for row in value], shape, where)
    return arr.astype(bool)


def node_index(value: Any, geom: Geometry, where: str) -> tuple[int, int] | None:
    """A [row, col] pair inside the plate, or None when absent."""
    if value is None:
        return None
    try:
        row, col = (int(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where} must be [row, col], got {value!r}") from exc
    if not (0 <= row < geom.rows and 0 <= col < geom.cols):
        raise ValueError(f"{where} = [{row}, {col}] is outside the {geom.rows}×{geom.cols} plate")
    return row, col


def method_label(report: Mapping[str, Any]) -> str:
    """ "polynomial, degree 5 (orthogonal basis)" and the like; "" when unknown."""
    method = report.get("method")
    params = report.get("params") or {}
    degree = params.get("degree") if isinstance(params, Mapping) else None
    basis = params.get("basis") if isinstance(params, Mapping) else None
    if method == "poly":
        text = "polynomial" + (f", degree {degree}" if degree is not None else "")
        return text + (f" ({basis} basis)" if basis else "")
    if method == "interp":
        return "grid interpolation"
    if method == "combined":
        return (
            "combined: "
            + (f"degree {degree} polynomial" if degree is not None else "polynomial")
            + " + residual grid"
        )
    return "" if method is None else str(method)


def float_or_none(value: Any) -> float | None:
    if value is None or isinstance(value, bool):
        return None
    try:
        out = float(value)
    except (TypeError, ValueError):
        return None
    return out if math.isfinite(out) else None
