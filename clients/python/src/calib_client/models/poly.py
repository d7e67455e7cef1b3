"""``poly``: forward and inverse polynomials fitted separately."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ._base import Evaluation, no_flags, register
from ._common import FloatArray, Lattice, Poly, Solver, field, newton, outside_rect


@dataclass(frozen=True)
class PolyEvaluator:
    lattice: Lattice
    forward_poly: Poly
    inverse_poly: Poly
    domain_margin: float
    solver: Solver

    def forward(self, pts: FloatArray) -> Evaluation:
        out = self.forward_poly(pts)
        tol = self.domain_margin + self.lattice.domain_tolerance
        return Evaluation(out, outside_rect(out, self.lattice.rect, tol), no_flags(len(pts)))

    def inverse_fit(self, pts: FloatArray) -> Evaluation:
        ood = outside_rect(pts, self.lattice.rect, self.lattice.domain_tolerance)
        return Evaluation(self.inverse_poly(pts), ood, no_flags(len(pts)))

    def inverse_exact(self, pts: FloatArray) -> Evaluation:
        out, bad = newton(self.forward_poly, pts, self.inverse_poly(pts), self.solver)
        ood = outside_rect(pts, self.lattice.rect, self.lattice.domain_tolerance)
        return Evaluation(out, ood, bad)


@register("poly")
def build(d: dict[str, Any], solver: Solver) -> PolyEvaluator:
    return PolyEvaluator(
        Lattice.from_dict(field(d, "lattice", "model")),
        Poly.from_dict(field(d, "forward", "model"), "forward"),
        Poly.from_dict(field(d, "inverse", "model"), "inverse"),
        float(field(d, "domain_margin", "model")),
        solver,
    )
