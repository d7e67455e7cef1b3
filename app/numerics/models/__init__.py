"""Calibration models: forward (u, v) → (x, y) and inverse (x, y) → (u, v).

Every method shares one interface, :class:`CalibrationModel` (``base``), and has a
module of its own:

- ``polynomial``: :class:`PolynomialModel`, separately fitted forward and inverse
  polynomials;
- ``grid``: :class:`GridModel`, bilinear interpolation of the measured node table;
- ``combined``: :class:`CombinedModel`, a base transform plus interpolated residual
  maps (``residual``: the bilinear and smoothing-spline maps);
- ``radial``: :class:`RadialModel`, the Brown–Conrady lens model.

Each constructor takes the fitted parameters directly (what loading a stored
calibration needs); the ``fit_*`` functions build them from node data. Models are
immutable (their arrays are read-only), so the service can share cached ones.

Domain of validity: inverse inputs must lie on the plate rectangle; forward inputs
must lie in the plate's outline as the device saw it — for the fitted maps, the
points whose image lies on the plate (the rectangle is widened by the largest
residual at the outline nodes so that every measured node is inside); for
interpolation, the points inside the table's cells.
"""

from .base import (
    CELL_TOL,
    DOMAIN_TOLERANCE_STEPS,
    FIXED_POINT_MAXIT,
    FIXED_POINT_TOL,
    MAX_ERROR_INDICES,
    NEWTON_MAXIT,
    NEWTON_TOL,
    CalibrationModel,
    TransformResult,
    apply_policy,
    newton_tolerance,
)
from .combined import CombinedModel, fit_combined
from .grid import GridModel, fit_grid
from .polynomial import PolynomialModel, fit_polynomial
from .radial import RadialMap, RadialModel, fit_radial, fit_radial_map
from .residual import (
    PatchTable,
    ResidualTable,
    build_residual_table,
    coarse_indices,
    lsq_bilinear_spline,
    spline_table,
)

MODEL_TYPES: dict[str, type[CalibrationModel]] = {
    "poly": PolynomialModel,
    "interp": GridModel,
    "combined": CombinedModel,
    "radial": RadialModel,
}

__all__ = [
    "CELL_TOL",
    "DOMAIN_TOLERANCE_STEPS",
    "FIXED_POINT_MAXIT",
    "FIXED_POINT_TOL",
    "MAX_ERROR_INDICES",
    "MODEL_TYPES",
    "NEWTON_MAXIT",
    "NEWTON_TOL",
    "CalibrationModel",
    "CombinedModel",
    "GridModel",
    "PatchTable",
    "PolynomialModel",
    "RadialMap",
    "RadialModel",
    "ResidualTable",
    "TransformResult",
    "apply_policy",
    "build_residual_table",
    "coarse_indices",
    "fit_combined",
    "fit_grid",
    "fit_polynomial",
    "fit_radial",
    "fit_radial_map",
    "lsq_bilinear_spline",
    "newton_tolerance",
    "spline_table",
]
