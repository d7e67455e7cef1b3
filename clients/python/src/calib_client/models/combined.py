"""``combined``: a base map plus residual maps on the ideal lattice.

The base is a polynomial (``"base": "poly"``, the 1986 method) or a Brown–Conrady
map (``"radial"``); the residual maps are bilinear tables every k nodes
(``"residual_interpolant": "bilinear"``) or bicubic patches (``"spline"``).
Forward: x = B(u) + D(x), solved by fixed-point iteration from x = B(u). Inverse:
u = B'(x) + E(x); exact inverse: Newton on B(u) = x − D(x) from u = B'(x).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ._base import Evaluation, no_flags, register
from ._common import (
    Base,
    FloatArray,
    Lattice,
    ModelFormatError,
    PatchTable,
    ResidualTable,
    Solver,
    Table,
    base_from_dict,
    field,
    outside_rect,
    solve_base,
)


@dataclass(frozen=True)
class CombinedEvaluator:
    lattice: Lattice
    forward_base: Base
    inverse_base: Base
    forward_table: Table
    inverse_table: Table
    domain_margin: float
    solver: Solver

    def forward(self, pts: FloatArray) -> Evaluation:
        p = self.forward_base(pts)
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
        x[~converged] = np.nan
        return Evaluation(x, outside_rect(x, self.lattice.rect, margin), ~converged)

    def inverse_fit(self, pts: FloatArray) -> Evaluation:
        out = self.inverse_base(pts) + self.inverse_table(self.lattice, pts)
        ood = outside_rect(pts, self.lattice.rect, self.lattice.domain_tolerance)
        return Evaluation(out, ood, no_flags(len(pts)))

    def inverse_exact(self, pts: FloatArray) -> Evaluation:
        targets = pts - self.forward_table(self.lattice, pts)
        start = self.inverse_base(pts)
        out, bad = solve_base(self.forward_base, targets, start, self.solver)
        ood = outside_rect(pts, self.lattice.rect, self.lattice.domain_tolerance)
        return Evaluation(out, ood, bad)


@register("combined")
def build(d: dict[str, Any], solver: Solver) -> CombinedEvaluator:
    interpolant = d.get("residual_interpolant", "bilinear")
    tables: dict[str, type[ResidualTable] | type[PatchTable]] = {
        "bilinear": ResidualTable,
        "spline": PatchTable,
    }
    if interpolant not in tables:
        raise ModelFormatError(
            f"residual_interpolant must be 'bilinear' or 'spline', got {interpolant!r}"
        )
    table = tables[interpolant]
    return CombinedEvaluator(
        Lattice.from_dict(field(d, "lattice", "model")),
        base_from_dict(field(d, "forward", "model"), "forward"),
        base_from_dict(field(d, "inverse", "model"), "inverse"),
        table.from_dict(field(d, "forward_table", "model"), "forward_table"),
        table.from_dict(field(d, "inverse_table", "model"), "inverse_table"),
        float(field(d, "domain_margin", "model")),
        solver,
    )
