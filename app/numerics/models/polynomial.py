"""Forward and inverse polynomials fitted separately (SPEC 4.1)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from ..lattice import Lattice, NodeData
from ..poly import Conditioning, Poly2D, fit_poly
from .base import (
    CalibrationModel,
    FloatArray,
    TransformResult,
    conditioning_dict,
    freeze,
    model_header,
    newton_poly,
    orientation,
    outline_margin,
)


class PolynomialPair:
    """What the polynomial and combined models share: a forward and an inverse
    polynomial with their conditioning, and a forward domain widened by a margin.

    The subclasses are frozen dataclasses declaring the fields used here.
    """

    lattice: Lattice
    forward_poly: Poly2D
    inverse_poly: Poly2D
    domain_margin: float
    inverse_mode: str
    forward_conditioning: Conditioning | None
    inverse_conditioning: Conditioning | None
    domain_tolerance: float
    method: ClassVar[str]

    def __post_init__(self) -> None:
        rect = self.lattice.rect
        freeze(rect)
        object.__setattr__(self, "_rect", rect)
        object.__setattr__(self, "_orient", orientation(self.forward_poly))

    @property
    def _dom_tol(self) -> float:
        """mm around the plate rectangle inside the forward domain."""
        return self.domain_margin + self.domain_tolerance

    @property
    def conditioning(self) -> dict[str, Any]:
        return conditioning_dict(self.forward_conditioning, self.inverse_conditioning)

    def _pair_dict(self) -> dict[str, Any]:
        return {
            **model_header(self, self.domain_margin),  # type: ignore[arg-type]
            "forward": self.forward_poly.to_dict(),
            "inverse": self.inverse_poly.to_dict(),
        }


@dataclass(frozen=True, eq=False)
class PolynomialModel(PolynomialPair, CalibrationModel):
    """Forward and inverse polynomials fitted separately (SPEC 4.1)."""

    method: ClassVar[str] = "poly"
    lattice: Lattice
    forward_poly: Poly2D
    inverse_poly: Poly2D
    domain_margin: float  # mm: largest forward residual at the outline nodes
    inverse_mode: str = "fit"
    forward_conditioning: Conditioning | None = None
    inverse_conditioning: Conditioning | None = None
    _rect: FloatArray = field(init=False, repr=False)
    _orient: float = field(init=False, repr=False)

    def _forward(self, pts: FloatArray) -> TransformResult:
        out, ood = self.forward_poly.eval_with_domain(pts, self._rect, self._dom_tol)
        return TransformResult(out, ood, np.zeros(pts.shape[0], dtype=np.bool_))

    def _inverse_fit(self, pts: FloatArray) -> TransformResult:
        return TransformResult(
            self.inverse_poly(pts),
            self._inverse_domain(pts),
            np.zeros(pts.shape[0], dtype=np.bool_),
        )

    def _inverse_exact(self, pts: FloatArray) -> TransformResult:
        out, bad = newton_poly(self.forward_poly, pts, self.inverse_poly(pts), self._orient)
        return TransformResult(out, self._inverse_domain(pts), bad)

    def forward_point(self, u: float, v: float) -> tuple[float, float, bool]:
        x, y = self.forward_poly.eval_point(u, v)
        r, tol = self._rect, self._dom_tol
        inside = r[0] - tol <= x <= r[1] + tol and r[2] - tol <= y <= r[3] + tol
        return x, y, bool(inside)

    def inverse_point(self, x: float, y: float) -> tuple[float, float, bool]:
        if self.inverse_mode == "exact":
            return super().inverse_point(x, y)
        u, v = self.inverse_poly.eval_point(x, y)
        r, tol = self._rect, self.domain_tolerance
        inside = r[0] - tol <= x <= r[1] + tol and r[2] - tol <= y <= r[3] + tol
        return u, v, bool(inside)

    def to_dict(self) -> dict[str, Any]:
        return self._pair_dict()

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolynomialModel:
        return cls(
            Lattice.from_dict(d["lattice"]),
            Poly2D.from_dict(d["forward"]),
            Poly2D.from_dict(d["inverse"]),
            float(d["domain_margin"]),
            str(d["inverse_mode"]),
        )


def fit_polynomial(
    data: NodeData, degree: int, basis: str, inverse_mode: str = "fit"
) -> PolynomialModel:
    """Fit forward (measured → ideal) and inverse (ideal → measured) polynomials."""
    U, X, w, rows, cols = data.flat()
    fwd = fit_poly(
        U, X, w, degree, basis, index_rows=rows, index_cols=cols, what="polynomial forward"
    )
    inv = fit_poly(
        X, U, w, degree, basis, index_rows=rows, index_cols=cols, what="polynomial inverse"
    )
    margin = outline_margin(data.lattice, data.valid, X, fwd.poly(U))
    return PolynomialModel(
        data.lattice, fwd.poly, inv.poly, margin, inverse_mode, fwd.conditioning, inv.conditioning
    )
