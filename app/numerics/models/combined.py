"""A base transform plus interpolated residual maps (SPEC 4.3, 4.6).

Stage 1 is a low-degree polynomial (the 1986 method) or the radial lens model;
stage 2 tabulates its residuals on the ideal lattice, as a bilinear table every k
nodes (``nodes`` or ``lsq`` values) or as a smoothing spline at every node.
The polynomial base with a bilinear table runs the fused ``combined_forward``
kernel, which reproduces the original method bit for bit; a bilinear table on the
radial base evaluates the base, then solves the fixed point on its patches. A
spline's forward map is a function of the base image instead (x = b + S(b), one
evaluation a point), and its exact inverse carries the fixed point b = x − S(b).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from .. import kernel_calls
from ..errors import ParameterError
from ..lattice import Lattice, NodeData
from ..poly import Conditioning, Poly2D, fit_poly
from .base import (
    FIXED_POINT_MAXIT,
    FIXED_POINT_TOL,
    BoolArray,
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
from .radial import RadialMap, fit_radial_map
from .residual import (
    PatchTable,
    ResidualTable,
    build_residual_table,
    contraction_bound,
    curvature_bound,
    grid_smoother,
    harmonic_fill,
    spline_table,
)
from .thinplate import SMOOTH_TPS_LABEL, TPS_LABEL, tps_table

BaseMap = Poly2D | RadialMap
ResidualMap = ResidualTable | PatchTable


def base_of_dict(d: dict[str, Any]) -> BaseMap:
    return RadialMap.from_dict(d) if d.get("kind") == "radial" else Poly2D.from_dict(d)


def solve_base(
    base: BaseMap, targets: FloatArray, start: FloatArray, orient: float
) -> tuple[FloatArray, BoolArray]:
    """Inputs u with base(u) = targets, by Newton from ``start``, which the solve
    overwrites with them (callers pass a start of their own: no new array of 10⁶
    points to fault in)."""
    if isinstance(base, RadialMap):
        return base.solve(targets, start, orient, out=start)
    return newton_poly(base, targets, start, orient, out=start)


@dataclass(frozen=True, eq=False)
class CombinedModel(CalibrationModel):
    """A base map plus residual maps on the ideal lattice.

    Forward: x = B(u) + D(x), solved by fixed-point iteration from x = B(u); with
    ``forward_on_base`` (every spline fitted since the format carries it) x = b + S(b),
    b = B(u), S the forward table read at the base image.
    Inverse: u = B'(x) + E(x), B' the separately fitted inverse base and E its
    residual map, or the exact inverse: B(u) = x − D(x) solved by Newton on B (with
    ``forward_on_base``, B(u) = b for the b with b + S(b) = x).
    """

    method: ClassVar[str] = "combined"
    lattice: Lattice
    forward_base: BaseMap
    inverse_base: BaseMap
    forward_table: ResidualMap
    inverse_table: ResidualMap
    domain_margin: float
    inverse_mode: str = "fit"
    forward_conditioning: Conditioning | dict[str, Any] | None = None
    inverse_conditioning: Conditioning | dict[str, Any] | None = None
    forward_on_base: bool = False
    _rect: FloatArray = field(init=False, repr=False)
    _orient: float = field(init=False, repr=False)
    _patches: PatchTable | None = field(init=False, repr=False)
    _negated: PatchTable | None = field(init=False, repr=False)
    _lead: bool = field(init=False, repr=False)
    _contraction: float = field(init=False, repr=False)
    _curvature: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        rect = self.lattice.rect
        freeze(rect)
        object.__setattr__(self, "_rect", rect)
        object.__setattr__(self, "_orient", orientation(self.forward_base))
        table = self.forward_table
        patches = None
        if not self.is_1986:
            patches = PatchTable.of_bilinear(table) if isinstance(table, ResidualTable) else table
        object.__setattr__(self, "_patches", patches)
        negated = None
        if self.forward_on_base:
            if not isinstance(table, PatchTable):
                raise ParameterError(
                    "forward_table_at 'base' needs a spline forward table", "forward_table_at"
                )
            negated = PatchTable(table.step, table.idx_x, table.idx_y, -table.coef)
        object.__setattr__(self, "_negated", negated)
        lip = 0.0 if patches is None else contraction_bound(patches, self.lattice)
        object.__setattr__(self, "_contraction", lip)
        # A bilinear table's slope jumps from cell to cell: no bound on T″ holds across
        # cells, so its Newton step is always checked (the spline is C² across them).
        curv = math.inf
        if patches is not None and not isinstance(table, ResidualTable):
            curv = curvature_bound(patches, self.lattice)
        object.__setattr__(self, "_curvature", curv)
        object.__setattr__(self, "_lead", self._leads_with_a_step())

    def _leads_with_a_step(self) -> bool:
        """Whether the exact inverse's fixed point starts with a plain step: where the
        table's typical value |S| is too large for the Newton step's a-priori bound at
        x (a film scanner's µm map), a step first leaves a residual ~‖S′‖|S| for which
        it holds, and saves the checking evaluation; a lens model's sub-µm map needs
        no step first."""
        lip, curv = self._contraction, self._curvature
        if self._negated is None or lip >= 0.5 or not math.isfinite(curv):
            return False
        c = self._negated.coef
        typical2 = float(np.mean(c[..., 0] ** 2 + c[..., 16] ** 2))  # at the cells' corners
        return 0.5 * curv / (1.0 - lip) ** 3 * typical2 > self._fixed_point_tol

    @property
    def is_1986(self) -> bool:
        """The original method: a polynomial base and bilinear residual tables."""
        return isinstance(self.forward_base, Poly2D) and isinstance(
            self.forward_table, ResidualTable
        )

    @property
    def base_kind(self) -> str:
        return "radial" if isinstance(self.forward_base, RadialMap) else "poly"

    @property
    def interpolant(self) -> str:
        table = self.forward_table
        if isinstance(table, ResidualTable):
            return "bilinear"
        kind = str((table.smoothing or {}).get("interpolant"))
        return {TPS_LABEL: "tps", SMOOTH_TPS_LABEL: "tps-smooth"}.get(kind, "spline")

    @property
    def _dom_tol(self) -> float:
        """mm around the plate rectangle inside the forward domain."""
        return self.domain_margin + self.domain_tolerance

    @property
    def _fixed_point_tol(self) -> float:
        return FIXED_POINT_TOL * (1.0 + self.lattice.span)

    def _forward(self, pts: FloatArray) -> TransformResult:
        if self.forward_on_base:
            out = self.forward_base(pts)
            self.forward_table.add_to(self.lattice, out, out)  # x = b + S(b), in place
            ood = kernel_calls.rect_ood(out, self._rect, self._dom_tol)
            return TransformResult(out, ood, np.zeros(pts.shape[0], dtype=np.bool_))
        if self._patches is None:
            p, tab = self.forward_base, self.forward_table
            assert isinstance(p, Poly2D) and isinstance(tab, ResidualTable)
            out, ood, bad = kernel_calls.combined_forward(
                pts,
                p,
                tab,
                self.lattice,
                rect=self._rect,
                domain_tol=self._dom_tol,
                tol=self._fixed_point_tol,
                maxit=FIXED_POINT_MAXIT,
            )
        else:
            out, ood, bad = self._fixed_point(self.forward_base(pts), self._patches)
        return TransformResult(out, ood, bad)

    def _fixed_point(
        self, base: FloatArray, table: PatchTable, lead: bool = False
    ) -> tuple[FloatArray, BoolArray, BoolArray]:
        """x = base + T(x) on a patch table with this model's bounds and tolerance."""
        return kernel_calls.patch_fixed_point(
            base,
            table,
            self.lattice,
            contraction=self._contraction,
            curvature=self._curvature,
            rect=self._rect,
            domain_tol=self._dom_tol,
            tol=self._fixed_point_tol,
            maxit=FIXED_POINT_MAXIT,
            lead=lead,
        )

    def _inverse_fit(self, pts: FloatArray) -> TransformResult:
        out = self.inverse_base(pts)
        self.inverse_table.add_to(self.lattice, pts, out)
        return TransformResult(
            out, self._inverse_domain(pts), np.zeros(pts.shape[0], dtype=np.bool_)
        )

    def _inverse_exact(self, pts: FloatArray) -> TransformResult:
        if self.forward_on_base:
            # forward(u) = x  ⇔  B(u) = b with b = x − S(b): the fixed point first.
            targets, unsolved = self._base_image_of(pts)
        else:
            # forward(u) = x  ⇔  B(u) = x − D(x), with x known: Newton on B alone.
            targets = np.array(pts)
            correction = np.zeros_like(pts)
            self.forward_table.add_to(self.lattice, pts, correction)
            targets -= correction
            unsolved = None
        # From the fitted inverse's base alone: its residual map would cost a table
        # lookup to save Newton about one step, which costs less (1.3× overall).
        start = self.inverse_base(pts)
        out, bad = solve_base(self.forward_base, targets, start, self._orient)
        if unsolved is not None and unsolved.any():
            bad |= unsolved
            out[unsolved] = np.nan
        return TransformResult(out, self._inverse_domain(pts), bad)

    def _base_image_of(self, pts: FloatArray) -> tuple[FloatArray, BoolArray]:
        """The b with b + S(b) = pts, and the mask of points where it was not found:
        b = pts + (−S)(b), the forward kernel's fixed point on the negated table."""
        negated = self._negated
        assert negated is not None
        b, _, bad = self._fixed_point(pts, negated, self._lead)
        return b, bad

    @property
    def conditioning(self) -> dict[str, Any]:
        return conditioning_dict(self.forward_conditioning, self.inverse_conditioning)

    def to_dict(self) -> dict[str, Any]:
        return {
            **model_header(self, self.domain_margin),
            "base": self.base_kind,
            "residual_interpolant": self.interpolant,
            "forward": self.forward_base.to_dict(),
            "inverse": self.inverse_base.to_dict(),
            "forward_table": self.forward_table.to_dict(),
            "inverse_table": self.inverse_table.to_dict(),
            # where the forward table is read: at the ideal position x (x = B(u) + D(x))
            # or at the base image b = B(u) (x = b + S(b))
            "forward_table_at": "base" if self.forward_on_base else "ideal",
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CombinedModel:
        table: type[ResidualTable] | type[PatchTable] = (
            ResidualTable if d.get("residual_interpolant", "bilinear") == "bilinear" else PatchTable
        )
        return cls(
            Lattice.from_dict(d["lattice"]),
            base_of_dict(d["forward"]),
            base_of_dict(d["inverse"]),
            table.from_dict(d["forward_table"]),
            table.from_dict(d["inverse_table"]),
            float(d["domain_margin"]),
            str(d["inverse_mode"]),
            forward_on_base=d.get("forward_table_at", "ideal") == "base",
        )


def _fit_base(
    data: NodeData,
    base: str,
    degree: int,
    basis: str,
    radial: tuple[int, bool, bool],
) -> tuple[tuple[BaseMap, Any], tuple[BaseMap, Any]]:
    """Stage 1 in both directions: (map, conditioning) forward and inverse; ``radial``
    is a radial base's (terms, tangential, perspective)."""
    U, X, w, rows, cols = data.flat()
    if base == "radial":
        terms, tangential, perspective = radial
        f = fit_radial_map(
            U, X, w, terms, tangential, perspective=perspective, what="combined forward radial"
        )
        i = fit_radial_map(
            X, U, w, terms, tangential, perspective=perspective, what="combined inverse radial"
        )
        return (f.map, f.diagnostics), (i.map, i.diagnostics)
    fp = fit_poly(
        U, X, w, degree, basis, index_rows=rows, index_cols=cols, what="combined forward polynomial"
    )
    ip = fit_poly(
        X, U, w, degree, basis, index_rows=rows, index_cols=cols, what="combined inverse polynomial"
    )
    return (fp.poly, fp.conditioning), (ip.poly, ip.conditioning)


def _residual_noise(
    data: NodeData, forward: BaseMap, U: FloatArray
) -> tuple[FloatArray | None, FloatArray | None]:
    """(2,) noise variances of the forward (plate units) and inverse (device units)
    residuals, where the repetitions tell the node means' noise; (None, None) else.

    The inverse residuals carry the readings' noise as it is; the forward ones carry
    it through the base map, linearised at the plate's centre (J σ² Jᵀ, diagonal).
    """
    if data.noise is None:
        return None, None
    centre = 0.5 * (U.min(axis=0) + U.max(axis=0))
    h = 1e-3 * float(np.ptp(U, axis=0).max() or 1.0)
    probe = centre + np.array([[h, 0.0], [-h, 0.0], [0.0, h], [0.0, -h]])
    out = forward(probe)
    jac = np.stack([(out[0] - out[1]) / (2 * h), (out[2] - out[3]) / (2 * h)], axis=1)
    return np.asarray((jac**2) @ data.noise, dtype=np.float64), np.asarray(data.noise)


def _spectral_noise(residuals: FloatArray, valid: BoolArray) -> tuple[float | None, float | None]:
    """The residuals' white-noise variance per output read off their spectrum on the
    lattice (:meth:`.residual.GridSmoother.spectral_noise`; None on small plates)."""
    smoother = grid_smoother(*valid.shape)
    out = []
    for o in range(2):
        y = residuals[..., o]
        filled = y if valid.all() else harmonic_fill(y, valid)
        out.append(smoother.spectral_noise(filled, valid))
    return out[0], out[1]


def _thin_plate_tables(
    data: NodeData,
    forward: BaseMap,
    forward_sites: tuple[FloatArray, FloatArray],
    inverse_sites: tuple[FloatArray, FloatArray],
    smooth: bool,
) -> tuple[PatchTable, PatchTable]:
    """The thin-plate maps of (sites, residuals on the lattice) forward and inverse: the
    forward one through the base images, where x = b + S(b) reads it. A smoothing map's
    λ follows the residuals' noise: the repetitions', or on a plate read once the
    spectrum's where it is below what GCV implies."""
    U = data.flat()[0]
    noises = _residual_noise(data, forward, U) if smooth else (None, None)
    tables = []
    for (sites, residuals), noise in zip((forward_sites, inverse_sites), noises, strict=True):
        spectral = (
            _spectral_noise(residuals, data.valid) if smooth and noise is None else (None, None)
        )
        tables.append(
            tps_table(
                data.lattice,
                sites,
                residuals[data.valid],
                smooth=smooth,
                noise_var=noise,
                spectral_var=spectral,
            )
        )
    return tables[0], tables[1]


def fit_combined(
    data: NodeData,
    degree: int,
    basis: str,
    residual_step: int,
    residual_values: str,
    inverse_mode: str = "fit",
    *,
    base: str = "poly",
    interpolant: str = "bilinear",
    radial_terms: int = 3,
    tangential: bool = True,
    perspective: bool = False,
) -> CombinedModel:
    """Stage 1: the base maps; stage 2: their residual maps."""
    U, X, *_ = data.flat()
    radial = (radial_terms, tangential, perspective)
    (fwd, fcond), (inv, icond) = _fit_base(data, base, degree, basis, radial)
    valid = data.valid
    shape = (*valid.shape, 2)
    images = fwd(U)  # the base images b_j = B(u_j) of the nodes
    fres = np.full(shape, np.nan)
    fres[valid] = X - images
    ires = np.full(shape, np.nan)
    ires[valid] = U - inv(X)
    ftab: ResidualMap
    itab: ResidualMap
    on_base = interpolant != "bilinear"
    if interpolant in ("tps", "tps-smooth"):
        smooth = interpolant == "tps-smooth"
        ftab, itab = _thin_plate_tables(data, fwd, (images, fres), (X, ires), smooth)
    elif on_base:
        fnoise, inoise = _residual_noise(data, fwd, U)
        ftab = spline_table(data.lattice, valid, fres, fnoise, on_base_image=True)
        itab = spline_table(data.lattice, valid, ires, inoise)
    else:
        k = min(residual_step, max(data.lattice.rows, data.lattice.cols) - 1)
        ftab = build_residual_table(data.lattice, valid, fres, data.weights, k, residual_values)
        itab = build_residual_table(data.lattice, valid, ires, data.weights, k, residual_values)
    parts = (data.lattice, fwd, inv, ftab, itab)
    model = CombinedModel(*parts, 0.0, inverse_mode, fcond, icond, on_base)
    fitted = model._forward(np.ascontiguousarray(U)).points
    margin = outline_margin(data.lattice, valid, X, fitted)
    return CombinedModel(*parts, margin, inverse_mode, fcond, icond, on_base)
