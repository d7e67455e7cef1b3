"""Typed calls of the compiled point kernels: what the models use.

Each function packs the arguments of one kernel (``kernels.SIGNATURES``) from the
objects that own them — a :class:`~app.numerics.poly.Poly2D`'s normalisation window
and power-basis coefficients, a residual table's node indices and values, a
:class:`~app.numerics.lattice.Lattice` — allocates the outputs and runs the kernel
through :func:`kernels.run` (serial or parallel by the batch size; the same compiled
code either way). The argument conventions are in ``kernels.py``.

Point arrays are (N, 2) C-contiguous float64, as :func:`~app.numerics.poly.as_points`
makes them; outputs are fresh arrays, except for the ``*_add`` kernels, which add into
the caller's ``out``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from . import kernels

if TYPE_CHECKING:  # the models import this module: their types only for annotations
    from .lattice import Lattice
    from .models.radial import RadialMap
    from .models.residual import PatchTable, ResidualTable
    from .poly import Poly2D

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def _flags(n: int) -> BoolArray:
    return np.empty(n, dtype=np.bool_)


# --------------------------------------------------------------------------- polynomials


def poly_eval(points: FloatArray, poly: Poly2D) -> FloatArray:
    """P(points)."""
    out = np.empty_like(points)
    kernels.run("poly_eval", poly.degree, points.shape[0], points, poly._kwin, poly._kc, out)
    return out


def poly_eval_rect(
    points: FloatArray, poly: Poly2D, rect: FloatArray, tol: float
) -> tuple[FloatArray, BoolArray]:
    """P(points) and the mask of images outside ``rect`` widened by ``tol``."""
    n = points.shape[0]
    out, ood = np.empty_like(points), _flags(n)
    kernels.run("poly_eval_rect", poly.degree, n, points, poly._kwin, poly._kc, rect, tol, out, ood)
    return out, ood


def poly_newton(
    targets: FloatArray,
    start: FloatArray,
    poly: Poly2D,
    *,
    orient: float,
    tol: float,
    maxit: int,
    out: FloatArray | None = None,
) -> tuple[FloatArray, BoolArray]:
    """Inputs u with P(u) = targets by Newton from ``start``, and the failure mask
    (unconverged, singular, or a Jacobian whose sign differs from ``orient``). ``out``
    may be ``start`` itself (a block copies its starts into its outputs first)."""
    n = targets.shape[0]
    out = np.empty_like(targets) if out is None else out
    bad = _flags(n)
    kernels.run(
        "poly_newton",
        poly.degree,
        n,
        targets,
        np.ascontiguousarray(start),
        poly._kwin,
        poly._kc,
        poly._kcs,
        poly._kct,
        orient,
        tol,
        maxit,
        out,
        bad,
    )
    return out, bad


# --------------------------------------------------------------------------- node tables


def rect_ood(points: FloatArray, rect: FloatArray, tol: float) -> BoolArray:
    """True where a point lies outside ``rect`` widened by ``tol`` (NaN: outside)."""
    ood = _flags(points.shape[0])
    kernels.run("rect_ood", 0, points.shape[0], points, rect, tol, ood)
    return ood


def table_add(points: FloatArray, table: ResidualTable, lattice: Lattice, out: FloatArray) -> None:
    """out += D(points) for a bilinear residual table D on ``lattice``."""
    kernels.run(
        "table_add",
        0,
        points.shape[0],
        points,
        lattice.kernel_array,
        table.idx_x,
        table.idx_y,
        float(table.step),
        table.values,
        out,
    )


def grid_inverse(
    points: FloatArray, lattice: Lattice, table: FloatArray, *, tol: float
) -> tuple[FloatArray, BoolArray]:
    """Bilinear interpolation of a (rows, cols, 2) node table on ``lattice``, and the
    mask of points more than ``tol`` lattice steps outside it."""
    n = points.shape[0]
    out, ood = np.empty_like(points), _flags(n)
    kernels.run(
        "grid_inverse",
        0,
        n,
        points,
        lattice.kernel_array,
        lattice.cols,
        lattice.rows,
        table,
        tol,
        out,
        ood,
    )
    return out, ood


def grid_forward(
    points: FloatArray,
    locator: Poly2D,
    lattice: Lattice,
    cells: FloatArray,
    folded: BoolArray,
    *,
    tol: float,
) -> tuple[FloatArray, BoolArray, BoolArray]:
    """Lattice positions whose bilinear cell map gives ``points``, with the
    outside-the-cells and failure masks.

    ``cells`` are the table's :func:`kernels.cell_coefficients`, ``folded`` (rows − 1,
    cols − 1) its folded cells; ``locator`` (degree 1–3) finds each starting cell;
    ``tol`` is the local-coordinate tolerance for "inside a cell".
    """
    n = points.shape[0]
    out, ood, bad = np.empty_like(points), _flags(n), _flags(n)
    kernels.run(
        "grid_forward",
        locator.degree,
        n,
        points,
        locator._kwin,
        locator._kc,
        lattice.kernel_array,
        lattice.cols,
        lattice.rows,
        cells,
        folded,
        tol,
        out,
        ood,
        bad,
    )
    return out, ood, bad


def combined_forward(
    points: FloatArray,
    poly: Poly2D,
    table: ResidualTable,
    lattice: Lattice,
    *,
    rect: FloatArray,
    domain_tol: float,
    tol: float,
    maxit: int,
) -> tuple[FloatArray, BoolArray, BoolArray]:
    """x = P(u) + D(x) by fixed-point iteration from P(u), fused in one kernel.

    Returns x, the mask of solutions outside ``rect`` widened by ``domain_tol``, and
    the mask of points whose step is still above ``tol`` after ``maxit`` steps.
    """
    n = points.shape[0]
    out, ood, bad = np.empty_like(points), _flags(n), _flags(n)
    kernels.run(
        "combined_forward",
        poly.degree,
        n,
        points,
        poly._kwin,
        poly._kc,
        lattice.kernel_array,
        table.idx_x,
        table.idx_y,
        float(table.step),
        table.values,
        rect,
        domain_tol,
        tol,
        maxit,
        out,
        ood,
        bad,
    )
    return out, ood, bad


# --------------------------------------------------------------------------- radial maps


def radial_eval(points: FloatArray, radial: RadialMap) -> FloatArray:
    """R(points)."""
    out = np.empty_like(points)
    kernels.run("radial_eval", 0, points.shape[0], points, radial._rp, out)
    return out


def radial_eval_rect(
    points: FloatArray, radial: RadialMap, rect: FloatArray, tol: float
) -> tuple[FloatArray, BoolArray]:
    """R(points) and the mask of images outside ``rect`` widened by ``tol``."""
    n = points.shape[0]
    out, ood = np.empty_like(points), _flags(n)
    kernels.run("radial_eval_rect", 0, n, points, radial._rp, rect, tol, out, ood)
    return out, ood


def radial_newton(
    targets: FloatArray,
    start: FloatArray,
    radial: RadialMap,
    *,
    orient: float,
    tol: float,
    maxit: int,
    out: FloatArray | None = None,
) -> tuple[FloatArray, BoolArray]:
    """Inputs u with R(u) = targets by Newton from ``start``, and the failure mask
    (those rows are NaN). ``out`` may be ``start`` itself (each point reads its start
    before it writes its answer): no new array of 10⁶ points to fault in."""
    n = targets.shape[0]
    out = np.empty_like(targets) if out is None else out
    bad = _flags(n)
    kernels.run(
        "radial_newton",
        0,
        n,
        targets,
        np.ascontiguousarray(start),
        radial._rp,
        orient,
        tol,
        maxit,
        out,
        bad,
    )
    return out, bad


# --------------------------------------------------------------------------- patch tables


def patch_add(points: FloatArray, patches: PatchTable, lattice: Lattice, out: FloatArray) -> None:
    """out += T(points) for a bicubic patch table T on ``lattice``."""
    kernels.run(
        "patch_add",
        0,
        points.shape[0],
        points,
        lattice.kernel_array,
        patches.idx_x,
        patches.idx_y,
        float(patches.step),
        patches.coef,
        out,
    )


def patch_fixed_point(
    base: FloatArray,
    patches: PatchTable,
    lattice: Lattice,
    *,
    contraction: float,
    curvature: float,
    rect: FloatArray,
    domain_tol: float,
    tol: float,
    maxit: int,
    lead: bool = False,
) -> tuple[FloatArray, BoolArray, BoolArray]:
    """x = base + T(x) from ``base`` (the base map's image): a Newton step (from
    base + T(base) with ``lead``), accepted when its a-priori error bound from
    ``curvature`` (an upper bound of ‖T″‖) is within ``tol``, else fixed-point steps
    until the error bound from ``contraction`` (of ‖T′‖; both in
    :mod:`.models.residual`) is.

    Returns x, the mask of solutions outside ``rect`` widened by ``domain_tol``, and
    the mask of points whose step is still above ``tol`` after ``maxit`` steps (those
    rows are NaN).
    """
    n = base.shape[0]
    out, ood, bad = np.empty_like(base), _flags(n), _flags(n)
    kernels.run(
        "patch_fixed_point",
        0,
        n,
        base,
        lattice.kernel_array,
        patches.idx_x,
        patches.idx_y,
        float(patches.step),
        patches.coef,
        contraction,
        curvature,
        rect,
        domain_tol,
        tol,
        maxit,
        bool(lead),
        out,
        ood,
        bad,
    )
    return out, ood, bad


# --------------------------------------------------------------------------- uncertainty maps


def uncertainty_at(
    points: FloatArray, results: FloatArray, lattice: Lattice, table: FloatArray, floor: FloatArray
) -> FloatArray:
    """max(U(points), floor) per coordinate for a step-1 (rows, cols, 2) node table U on
    ``lattice``; NaN where a row of ``results`` is NaN."""
    out = np.empty_like(points)
    kernels.run(
        "uncertainty_at",
        0,
        points.shape[0],
        points,
        results,
        lattice.kernel_array,
        table,
        floor,
        out,
    )
    return out
