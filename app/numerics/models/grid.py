"""Bilinear interpolation of the measured node table (SPEC 4.2)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from .. import kernel_calls, kernels
from ..domain import Domain, lattice_boundary
from ..errors import EstimationError
from ..lattice import Lattice, NodeData
from ..poly import Poly2D, fit_poly
from .base import (
    CELL_TOL,
    DOMAIN_TOLERANCE_STEPS,
    BoolArray,
    CalibrationModel,
    FloatArray,
    TransformResult,
    freeze,
)
from .residual import ResidualTable, between_node_error2, harmonic_fill


def _fill_degree(rows: NDArray[np.int64], cols: NDArray[np.int64], n: int) -> int:
    """Highest degree ≤ 3 that the valid nodes support, for filling holes and guesses."""
    for deg in (3, 2, 1):
        if (
            np.unique(rows).size > deg
            and np.unique(cols).size > deg
            and n >= (deg + 1) * (deg + 2) // 2
        ):
            return deg
    raise EstimationError("interpolation needs measured nodes in at least 2 rows and 2 columns")


def fill_holes(table: FloatArray, valid: BoolArray, trend: FloatArray) -> FloatArray:
    """(rows, cols, 2) ``table`` with its missing nodes set to the low-degree ``trend``
    plus the membrane's harmonic fill of the trend's residuals at the measured nodes.

    The trend alone leaves a step at a hole's rim where the device departs from it
    (a ripple, a local warp): the interpolation through every node would jump there.
    Carried in from the neighbours, the residual joins the hole to its rim — and a
    held-out node is judged by the cells around it, which the table uses between the
    nodes, not by the polynomial (its cross-validated figure was the polynomial's:
    on a smooth 17 × 17 plate read once, 1.38 µm held out as poly 3, 0.91 µm true
    against poly 3's 0.33)."""
    out = np.array(table)
    for c in range(2):
        residual = np.where(valid, table[..., c] - trend[..., c], 0.0)
        out[..., c] = trend[..., c] + harmonic_fill(residual, valid)
    return out


def _folded_cells(table: FloatArray) -> tuple[BoolArray, float]:
    """(rows−1, cols−1) True where a cell's bilinear map changes orientation (a fold)."""
    p00, p10 = table[:-1, :-1], table[:-1, 1:]
    p01, p11 = table[1:, :-1], table[1:, 1:]

    def cross(a: FloatArray, b: FloatArray) -> FloatArray:
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]

    # The bilinear Jacobian determinant is affine in (s, t): its corner values decide.
    dets = np.stack(
        [
            cross(p10 - p00, p01 - p00),
            cross(p10 - p00, p11 - p10),
            cross(p11 - p01, p01 - p00),
            cross(p11 - p01, p11 - p10),
        ]
    )
    orient = 1.0 if np.median(dets) > 0 else -1.0
    folded: BoolArray = np.asarray((dets * orient <= 0).any(axis=0))
    return folded, orient


@dataclass(frozen=True, eq=False)
class GridModel(CalibrationModel):
    """Bilinear interpolation of the measured node table (SPEC 4.2).

    ``table`` (rows, cols, 2) measured means, holes filled by a low-degree polynomial
    (``filled`` marks them). ``locator`` is a low-degree forward polynomial that only
    provides the starting cell of the search.
    """

    method: ClassVar[str] = "interp"
    lattice: Lattice
    table: FloatArray
    filled: BoolArray
    locator: Poly2D
    inverse_mode: str = "fit"
    _folded: BoolArray = field(init=False, repr=False)
    _cells: FloatArray = field(init=False, repr=False)  # (rows−1, cols−1, 8) for the search

    def __post_init__(self) -> None:
        table = np.ascontiguousarray(self.table, dtype=np.float64)
        filled = np.ascontiguousarray(self.filled, dtype=np.bool_)
        folded, _ = _folded_cells(table)
        folded = np.ascontiguousarray(folded)
        cells = kernels.cell_coefficients(table)
        freeze(table, filled, folded, cells)
        object.__setattr__(self, "table", table)
        object.__setattr__(self, "filled", filled)
        object.__setattr__(self, "_folded", folded)
        object.__setattr__(self, "_cells", cells)

    @property
    def n_folded_cells(self) -> int:
        return int(self._folded.sum())

    @property
    def folded_cells(self) -> list[list[int]]:
        """[row, col] of every cell whose bilinear map folds (cell (i, j) spans nodes i…i+1)."""
        return np.argwhere(self._folded).tolist()

    def between_node_error2(self, direction: str) -> FloatArray:
        """(rows, cols, 2) mean squared error of the cells around each node between the
        nodes (:func:`.residual.between_node_error2` of the readings' table): the whole
        map's curvature the bilinear cells cut, which no node shows. Device units² for
        the inverse; plate mm² for the forward, through the locator's slope at the node."""
        rows, cols = self.table.shape[:2]
        readings = ResidualTable(
            1, np.arange(cols, dtype=float), np.arange(rows, dtype=float), self.table, self.filled
        )
        err = between_node_error2(readings)
        if direction == "inverse":
            return err
        jac = self.locator.jacobian(self.table.reshape(-1, 2)).reshape(rows, cols, 2, 2)
        return np.asarray(np.einsum("rsck,rsk->rsc", jac**2, err))

    def _forward(self, pts: FloatArray) -> TransformResult:
        out, ood, bad = kernel_calls.grid_forward(
            pts, self.locator, self.lattice, self._cells, self._folded, tol=CELL_TOL
        )
        # The walk flags anything outside the cells; the domain keeps a tolerance band.
        if ood.any():
            ood &= kernel_calls.rect_ood(out, self.lattice.rect, self.domain_tolerance)
        return TransformResult(out, ood, bad)

    def _inverse_fit(self, pts: FloatArray) -> TransformResult:
        out, ood = kernel_calls.grid_inverse(
            pts, self.lattice, self.table, tol=DOMAIN_TOLERANCE_STEPS
        )
        return TransformResult(out, ood, np.zeros(pts.shape[0], dtype=np.bool_))

    def _inverse_exact(self, pts: FloatArray) -> TransformResult:
        # The table interpolation *is* the exact inverse of the cell-wise forward map.
        return self._inverse_fit(pts)

    def domain(self, direction: str = "forward") -> Domain:
        if direction == "forward":
            # The table's outer cell edges are straight segments between outline nodes.
            return Domain("forward", lattice_boundary(np.asarray(self.table)))
        return super().domain(direction)

    def to_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "lattice": self.lattice.to_dict(),
            "inverse_mode": self.inverse_mode,
            "table": self.table.tolist(),
            "filled": self.filled.tolist(),
            "locator": self.locator.to_dict(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GridModel:
        return cls(
            Lattice.from_dict(d["lattice"]),
            np.array(d["table"], dtype=np.float64),
            np.array(d["filled"], dtype=np.bool_),
            Poly2D.from_dict(d["locator"]),
            str(d["inverse_mode"]),
        )


def fit_grid(data: NodeData, inverse_mode: str = "fit") -> GridModel:
    """Tabulate the measured nodes, filling holes from a low-degree inverse polynomial
    and the membrane's harmonic fill of its residuals (:func:`fill_holes`)."""
    U, X, w, rows, cols = data.flat()
    deg = _fill_degree(rows, cols, U.shape[0])
    table = np.array(data.measured)
    filled = ~data.valid
    if filled.any():
        inv = fit_poly(
            X,
            U,
            w,
            deg,
            "legendre",
            index_rows=rows,
            index_cols=cols,
            what="interpolation hole filling",
        )
        nodes = data.lattice.nodes()
        trend = inv.poly(nodes.reshape(-1, 2)).reshape(nodes.shape)
        table = fill_holes(table, data.valid, trend)
    all_U = table.reshape(-1, 2)
    all_X = data.lattice.nodes().reshape(-1, 2)
    r_all, c_all = np.divmod(np.arange(all_U.shape[0]), data.lattice.cols)
    loc = fit_poly(
        all_U,
        all_X,
        np.ones(all_U.shape[0]),
        deg,
        "legendre",
        index_rows=r_all,
        index_cols=c_all,
        what="interpolation cell locator",
    )
    return GridModel(data.lattice, table, filled, loc.poly, inverse_mode)
