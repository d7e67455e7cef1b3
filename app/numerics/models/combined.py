"""Low-degree polynomial plus interpolated residual maps (SPEC 4.3)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from .. import kernels
from ..lattice import Lattice, NodeData
from ..poly import Conditioning, Poly2D, fit_poly
from .base import (
    FIXED_POINT_MAXIT,
    FIXED_POINT_TOL,
    CalibrationModel,
    FloatArray,
    TransformResult,
    newton_poly,
    outline_margin,
)
from .polynomial import PolynomialPair
from .residual import ResidualTable, build_residual_table


@dataclass(frozen=True, eq=False)
class CombinedModel(PolynomialPair, CalibrationModel):
    """Low-degree polynomial plus interpolated residual maps (SPEC 4.3).

    Forward: x = P(u) + D(x), D tabulated on the ideal lattice, solved by fixed-point
    iteration. Inverse: u = Q(x) + E(x), E the inverse residual table.
    """

    method: ClassVar[str] = "combined"
    lattice: Lattice
    forward_poly: Poly2D
    inverse_poly: Poly2D
    forward_table: ResidualTable
    inverse_table: ResidualTable
    domain_margin: float
    inverse_mode: str = "fit"
    forward_conditioning: Conditioning | None = None
    inverse_conditioning: Conditioning | None = None
    _rect: FloatArray = field(init=False, repr=False)
    _orient: float = field(init=False, repr=False)

    def _forward(self, pts: FloatArray) -> TransformResult:
        n = pts.shape[0]
        out = np.empty_like(pts)
        ood = np.empty(n, dtype=np.bool_)
        bad = np.empty(n, dtype=np.bool_)
        p, tab, lat = self.forward_poly, self.forward_table, self.lattice
        kernels.run(
            "combined_forward",
            p.degree,
            n,
            pts,
            p._kwin,
            p._kc,
            lat.kernel_array,
            tab.idx_x,
            tab.idx_y,
            float(tab.step),
            tab.values,
            self._rect,
            self._dom_tol,
            FIXED_POINT_TOL * (1.0 + lat.span),
            FIXED_POINT_MAXIT,
            out,
            ood,
            bad,
        )
        return TransformResult(out, ood, bad)

    def _inverse_fit(self, pts: FloatArray) -> TransformResult:
        out = self.inverse_poly(pts)
        self.inverse_table.add_to(self.lattice, pts, out)
        return TransformResult(
            out, self._inverse_domain(pts), np.zeros(pts.shape[0], dtype=np.bool_)
        )

    def _inverse_exact(self, pts: FloatArray) -> TransformResult:
        # forward(u) = x  ⇔  P(u) = x − D(x), with x known: Newton on P alone.
        targets = np.array(pts)
        correction = np.zeros_like(pts)
        self.forward_table.add_to(self.lattice, pts, correction)
        targets -= correction
        start = self._inverse_fit(pts).points
        out, bad = newton_poly(self.forward_poly, targets, start, self._orient)
        return TransformResult(out, self._inverse_domain(pts), bad)

    def to_dict(self) -> dict[str, Any]:
        return {
            **self._pair_dict(),
            "forward_table": self.forward_table.to_dict(),
            "inverse_table": self.inverse_table.to_dict(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CombinedModel:
        return cls(
            Lattice.from_dict(d["lattice"]),
            Poly2D.from_dict(d["forward"]),
            Poly2D.from_dict(d["inverse"]),
            ResidualTable.from_dict(d["forward_table"]),
            ResidualTable.from_dict(d["inverse_table"]),
            float(d["domain_margin"]),
            str(d["inverse_mode"]),
        )


def fit_combined(
    data: NodeData,
    degree: int,
    basis: str,
    residual_step: int,
    residual_values: str,
    inverse_mode: str = "fit",
) -> CombinedModel:
    """Stage 1: polynomials of low degree; stage 2: their residual tables."""
    U, X, w, rows, cols = data.flat()
    fwd = fit_poly(
        U, X, w, degree, basis, index_rows=rows, index_cols=cols, what="combined forward polynomial"
    )
    inv = fit_poly(
        X, U, w, degree, basis, index_rows=rows, index_cols=cols, what="combined inverse polynomial"
    )
    valid = data.valid
    shape = (*valid.shape, 2)
    fres = np.full(shape, np.nan)
    fres[valid] = X - fwd.poly(U)
    ires = np.full(shape, np.nan)
    ires[valid] = U - inv.poly(X)
    k = min(residual_step, max(data.lattice.rows, data.lattice.cols) - 1)
    ftab = build_residual_table(data.lattice, valid, fres, data.weights, k, residual_values)
    itab = build_residual_table(data.lattice, valid, ires, data.weights, k, residual_values)
    model = CombinedModel(
        data.lattice,
        fwd.poly,
        inv.poly,
        ftab,
        itab,
        0.0,
        inverse_mode,
        fwd.conditioning,
        inv.conditioning,
    )
    fitted = model._forward(np.ascontiguousarray(U)).points
    margin = outline_margin(data.lattice, valid, X, fitted)
    return CombinedModel(
        data.lattice,
        fwd.poly,
        inv.poly,
        ftab,
        itab,
        margin,
        inverse_mode,
        fwd.conditioning,
        inv.conditioning,
    )
