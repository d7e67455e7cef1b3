"""``combined``: a base map plus residual maps on the ideal lattice.

The base is a polynomial (``"base": "poly"``, the 1986 method) or a Brown–Conrady
map (``"radial"``); the residual maps are bilinear tables every k nodes
(``"residual_interpolant": "bilinear"``) or bicubic patches (``"spline"``, and
``"tps"`` / ``"tps-smooth"``: the interpolating and the smoothing thin-plate spline
tabulated as the same patches).
Forward: x = B(u) + D(x), solved by fixed-point iteration from x = B(u), or — where
``"forward_table_at"`` is ``"base"`` (the service's splines) — x = b + S(b) with
b = B(u). Inverse: u = B'(x) + E(x); exact inverse: Newton on B(u) = x − D(x) from
u = B'(x), or on B(u) = b for the b with b + S(b) = x (fixed-point iteration).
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
    table_at_base: bool = False

    def forward(self, pts: FloatArray) -> Evaluation:
        p = self.forward_base(pts)
        margin = self.domain_margin + self.lattice.domain_tolerance
        if self.table_at_base:
            x = p + self.forward_table(self.lattice, p)
            ood = outside_rect(x, self.lattice.rect, margin)
            return Evaluation(x, ood, no_flags(len(pts)))
        x, converged = self._fixed_point(p, 1.0)
        return Evaluation(x, outside_rect(x, self.lattice.rect, margin), ~converged)

    def _fixed_point(self, p: FloatArray, sign: float) -> tuple[FloatArray, np.ndarray]:
        """x = p + sign·T(x) by plain iteration from x = p (NaN where the step stays
        above the tolerance), and the mask of points that converged."""
        x = p.copy()
        n = len(p)
        converged = np.zeros(n, dtype=bool)
        active = np.arange(n)
        tol = self.solver.fixed_point_tol * (1.0 + self.lattice.span)
        for _ in range(self.solver.fixed_point_maxit):
            if active.size == 0:
                break
            xa = x[active]
            xn = p[active] + sign * self.forward_table(self.lattice, xa)
            step = np.max(np.abs(xn - xa), axis=1)
            x[active] = xn
            done = step <= tol
            converged[active[done]] = True
            active = active[~done]
        x[~converged] = np.nan
        return x, converged

    def inverse_fit(self, pts: FloatArray) -> Evaluation:
        out = self.inverse_base(pts) + self.inverse_table(self.lattice, pts)
        ood = outside_rect(pts, self.lattice.rect, self.lattice.domain_tolerance)
        return Evaluation(out, ood, no_flags(len(pts)))

    def inverse_exact(self, pts: FloatArray) -> Evaluation:
        unsolved = no_flags(len(pts))
        if self.table_at_base:
            targets, converged = self._fixed_point(pts, -1.0)  # b = x − S(b)
            unsolved = ~converged
        else:
            targets = pts - self.forward_table(self.lattice, pts)
        start = self.inverse_base(pts)
        out, bad = solve_base(self.forward_base, np.nan_to_num(targets), start, self.solver)
        bad = bad | unsolved
        out[bad] = np.nan
        ood = outside_rect(pts, self.lattice.rect, self.lattice.domain_tolerance)
        return Evaluation(out, ood, bad)


@register("combined")
def build(d: dict[str, Any], solver: Solver) -> CombinedEvaluator:
    interpolant = d.get("residual_interpolant", "bilinear")
    tables: dict[str, type[ResidualTable] | type[PatchTable]] = {
        "bilinear": ResidualTable,
        "spline": PatchTable,
        "tps": PatchTable,
        "tps-smooth": PatchTable,
    }
    if interpolant not in tables:
        raise ModelFormatError(
            "residual_interpolant must be 'bilinear', 'spline', 'tps' or 'tps-smooth', "
            f"got {interpolant!r}"
        )
    table = tables[interpolant]
    at = d.get("forward_table_at", "ideal")
    if at not in ("ideal", "base") or (at == "base" and table is not PatchTable):
        raise ModelFormatError(
            f"forward_table_at must be 'ideal' or, for patches, 'base'; got {at!r}"
        )
    return CombinedEvaluator(
        Lattice.from_dict(field(d, "lattice", "model")),
        base_from_dict(field(d, "forward", "model"), "forward"),
        base_from_dict(field(d, "inverse", "model"), "inverse"),
        table.from_dict(field(d, "forward_table", "model"), "forward_table"),
        table.from_dict(field(d, "inverse_table", "model"), "inverse_table"),
        float(field(d, "domain_margin", "model")),
        solver,
        at == "base",
    )
