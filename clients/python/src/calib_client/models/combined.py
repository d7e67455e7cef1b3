"""``combined``: a low-degree polynomial plus bilinear residual tables.

Forward: x = P(u) + D(x), solved by fixed-point iteration from x = P(u). Inverse:
u = Q(x) + E(x); exact inverse: Newton on P(u) = x − D(x).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ._base import Evaluation, no_flags, register
from ._common import (
    FloatArray,
    Lattice,
    Poly,
    ResidualTable,
    Solver,
    field,
    newton,
    outside_rect,
)


@dataclass(frozen=True)
class CombinedEvaluator:
    lattice: Lattice
    forward_poly: Poly
    inverse_poly: Poly
    forward_table: ResidualTable
    inverse_table: ResidualTable
    domain_margin: float
    solver: Solver

    def forward(self, pts: FloatArray) -> Evaluation:
        p = self.forward_poly(pts)
        x = p.copy()
        n = len(pts)
        converged = np.zeros(n, dtype=bool)
        active = np.arange(n)
        tol = self.solver.fixed_point_tol * (1.0 + self.lattice.span)
        for _ in range(self.solver.fixed_point_maxit):
            if active.size == 0:
                break
            xa = x[active]
            xn = p[active] + self.forward_table(self.lattice, xa)
            step = np.max(np.abs(xn - xa), axis=1)
            x[active] = xn
            done = step <= tol
            converged[active[done]] = True
            active = active[~done]
        margin = self.domain_margin + self.lattice.domain_tolerance
        return Evaluation(x, outside_rect(x, self.lattice.rect, margin), ~converged)

    def inverse_fit(self, pts: FloatArray) -> Evaluation:
        out = self.inverse_poly(pts) + self.inverse_table(self.lattice, pts)
        ood = outside_rect(pts, self.lattice.rect, self.lattice.domain_tolerance)
        return Evaluation(out, ood, no_flags(len(pts)))

    def inverse_exact(self, pts: FloatArray) -> Evaluation:
        targets = pts - self.forward_table(self.lattice, pts)
        start = self.inverse_fit(pts).points
        out, bad = newton(self.forward_poly, targets, start, self.solver)
        ood = outside_rect(pts, self.lattice.rect, self.lattice.domain_tolerance)
        return Evaluation(out, ood, bad)


@register("combined")
def build(d: dict[str, Any], solver: Solver) -> CombinedEvaluator:
    return CombinedEvaluator(
        Lattice.from_dict(field(d, "lattice", "model")),
        Poly.from_dict(field(d, "forward", "model"), "forward"),
        Poly.from_dict(field(d, "inverse", "model"), "inverse"),
        ResidualTable.from_dict(field(d, "forward_table", "model"), "forward_table"),
        ResidualTable.from_dict(field(d, "inverse_table", "model"), "inverse_table"),
        float(field(d, "domain_margin", "model")),
        solver,
    )
