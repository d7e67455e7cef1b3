"""``radial``: forward and inverse Brown–Conrady lens maps fitted separately."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ._base import Evaluation, no_flags, register
from ._common import FloatArray, Lattice, RadialMap, Solver, field, newton_radial, outside_rect


@dataclass(frozen=True)
class RadialEvaluator:
    lattice: Lattice
    forward_map: RadialMap
    inverse_map: RadialMap
    domain_margin: float
    solver: Solver

    def forward(self, pts: FloatArray) -> Evaluation:
        out = self.forward_map(pts)
        tol = self.domain_margin + self.lattice.domain_tolerance
        return Evaluation(out, outside_rect(out, self.lattice.rect, tol), no_flags(len(pts)))

    def inverse_fit(self, pts: FloatArray) -> Evaluation:
        ood = outside_rect(pts, self.lattice.rect, self.lattice.domain_tolerance)
        return Evaluation(self.inverse_map(pts), ood, no_flags(len(pts)))

    def inverse_exact(self, pts: FloatArray) -> Evaluation:
        out, bad = newton_radial(self.forward_map, pts, self.inverse_map(pts), self.solver)
        ood = outside_rect(pts, self.lattice.rect, self.lattice.domain_tolerance)
        return Evaluation(out, ood, bad)


@register("radial")
def build(d: dict[str, Any], solver: Solver) -> RadialEvaluator:
    return RadialEvaluator(
        Lattice.from_dict(field(d, "lattice", "model")),
        RadialMap.from_dict(field(d, "forward", "model"), "forward"),
        RadialMap.from_dict(field(d, "inverse", "model"), "inverse"),
        float(field(d, "domain_margin", "model")),
        solver,
    )
