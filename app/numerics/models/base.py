"""What every calibration model shares: the result type, the extrapolation policy,
the :class:`CalibrationModel` interface, the Newton solver settings and helpers.
"""

from __future__ import annotations

import copy
import dataclasses
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar, Self

import numpy as np
from numpy.typing import NDArray

from .. import kernel_calls
from ..domain import Domain, rectangle_boundary
from ..errors import OutOfDomainError, ParameterError
from ..lattice import Lattice
from ..poly import Poly2D, Window, as_points

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


#: Newton tolerance of the exact inverse, device units (SPEC 4.4).
NEWTON_TOL = 1e-9
NEWTON_MAXIT = 30
#: Fixed-point iteration of the combined forward: step below this (mm) ends it.
FIXED_POINT_TOL = 1e-13
FIXED_POINT_MAXIT = 100
#: Points within this fraction of a plate step outside the outline still count as
#: inside: the outline is only known to the measurement noise (a noise-free reading
#: of a point on the plate's edge falls outside the measured outline half the time),
#: and extrapolating 1 % of a cell is harmless.
DOMAIN_TOLERANCE_STEPS = 0.01
#: Local-coordinate tolerance for "inside a cell" in the grid search.
CELL_TOL = 1e-9
MAX_ERROR_INDICES = 10


@dataclass(frozen=True)
class TransformResult:
    """Transformed points with per-point flags.

    ``points`` (N, 2); ``out_of_domain`` (N,) True outside the calibrated region;
    ``not_converged`` (N,) True where an iterative solution failed or is not unique
    (those rows are NaN: never silently returned).
    """

    points: FloatArray
    out_of_domain: BoolArray
    not_converged: BoolArray
    #: (N, 2) standard uncertainty per output coordinate, when asked for.
    uncertainty: FloatArray | None = None


def apply_policy(result: TransformResult, policy: str) -> TransformResult:
    """Apply an extrapolation policy: ``flag`` keeps values, ``nan`` blanks, ``error`` raises."""
    if policy == "flag":
        return result
    if policy == "nan":
        result.points[result.out_of_domain] = np.nan
        return result
    if policy == "error":
        bad = np.flatnonzero(result.out_of_domain)
        if bad.size:
            raise OutOfDomainError(
                int(bad.size), bad[:MAX_ERROR_INDICES].tolist(), int(result.points.shape[0])
            )
        return result
    raise ParameterError(
        f"extrapolation must be one of 'flag', 'nan', 'error', got {policy!r}", "extrapolation"
    )


def _finish(points: FloatArray, ood: BoolArray, bad: BoolArray, policy: str) -> TransformResult:
    if bad.any():
        points[bad] = np.nan
    return apply_policy(TransformResult(points, ood, bad), policy)


def freeze(*arrays: NDArray[Any]) -> None:
    for a in arrays:
        a.setflags(write=False)


class CalibrationModel(ABC):
    """Interface of every calibration method."""

    method: ClassVar[str]
    lattice: Lattice
    inverse_mode: str

    @abstractmethod
    def _forward(self, pts: FloatArray) -> TransformResult: ...

    @abstractmethod
    def _inverse_fit(self, pts: FloatArray) -> TransformResult: ...

    @abstractmethod
    def _inverse_exact(self, pts: FloatArray) -> TransformResult: ...

    @abstractmethod
    def to_dict(self) -> dict[str, Any]: ...

    #: The uncertainty maps (``app.numerics.uncertainty.Uncertainty``) of a fitted or
    #: loaded calibration; None for a bare model.
    uncertainty: Any = None

    def with_uncertainty(self, uncertainty: Any) -> Self:
        """A copy of this (immutable) model carrying ``uncertainty``."""
        clone = copy.copy(self)
        object.__setattr__(clone, "uncertainty", uncertainty)
        return clone

    def forward(
        self, points: object, extrapolation: str = "flag", uncertainty: bool = False
    ) -> TransformResult:
        """(N, 2) device coordinates → (N, 2) plate mm, with domain and convergence flags.

        ``uncertainty``: also the (N, 2) standard uncertainty of each result, mm.
        """
        pts = as_points(points)
        res = self._forward(pts)
        out = _finish(res.points, res.out_of_domain, res.not_converged, extrapolation)
        return self._uncertain(out, "forward", out.points) if uncertainty else out

    def inverse(
        self,
        points: object,
        extrapolation: str = "flag",
        exact: bool | None = None,
        uncertainty: bool = False,
    ) -> TransformResult:
        """(N, 2) plate mm → (N, 2) device coordinates.

        ``exact`` (default: the model's inverse mode) solves forward(u) = x by Newton
        instead of using the separately fitted inverse. ``uncertainty``: also the
        (N, 2) standard uncertainty of each result, device units.
        """
        pts = as_points(points)
        use_exact = (self.inverse_mode == "exact") if exact is None else exact
        res = self._inverse_exact(pts) if use_exact else self._inverse_fit(pts)
        out = _finish(res.points, res.out_of_domain, res.not_converged, extrapolation)
        return self._uncertain(out, "inverse", pts) if uncertainty else out

    def _uncertain(
        self, result: TransformResult, direction: str, plate_points: FloatArray
    ) -> TransformResult:
        if self.uncertainty is None:
            raise ParameterError(
                "this calibration has no uncertainty maps (it was made before they existed, "
                "or on a plate too small to cross-validate)",
                "uncertainty",
            )
        # NaN points (not converged, or blanked by the policy) have no uncertainty.
        u = getattr(self.uncertainty, direction).at(plate_points, result.points)
        return dataclasses.replace(result, uncertainty=u)

    def forward_point(self, u: float, v: float) -> tuple[float, float, bool]:
        """One point, the low-latency path: (x, y, in_domain)."""
        res = self.forward(np.array([[u, v]]))
        return float(res.points[0, 0]), float(res.points[0, 1]), not bool(res.out_of_domain[0])

    def inverse_point(self, x: float, y: float) -> tuple[float, float, bool]:
        res = self.inverse(np.array([[x, y]]))
        return float(res.points[0, 0]), float(res.points[0, 1]), not bool(res.out_of_domain[0])

    def domain(self, direction: str = "forward") -> Domain:
        """The calibrated region as a polygon in ``direction``'s input coordinates.

        Inverse: the plate rectangle (mm). Forward: the plate's outline as the device
        sees it (device units) — the preimage of the rectangle, sampled 8 times per
        plate step (the grid model overrides this with its exact table outline).
        """
        lat = self.lattice
        rect = rectangle_boundary(lat.rect, 8 * (lat.cols - 1), 8 * (lat.rows - 1))
        if direction == "inverse":
            return Domain("inverse", rectangle_boundary(lat.rect, 1, 1))
        if direction != "forward":
            raise ParameterError(f"direction must be 'forward' or 'inverse', got {direction!r}")
        return Domain("forward", self.inverse(rect, exact=True).points)

    def in_domain(self, points: object, direction: str = "forward") -> BoolArray:
        """(N,) True where points lie in the calibrated region (the transforms' own test)."""
        res = self.forward(points) if direction == "forward" else self.inverse(points)
        return ~res.out_of_domain

    @property
    def domain_tolerance(self) -> float:
        """mm beyond the plate rectangle still inside the domain."""
        return DOMAIN_TOLERANCE_STEPS * min(self.lattice.step_x, self.lattice.step_y)

    def _inverse_domain(self, pts: FloatArray) -> BoolArray:
        return kernel_calls.rect_ood(pts, self.lattice.rect, self.domain_tolerance)

    @property
    def conditioning(self) -> dict[str, Any]:
        return {}


def newton_poly(
    forward: Poly2D,
    targets: FloatArray,
    start: FloatArray,
    orient: float,
    out: FloatArray | None = None,
) -> tuple[FloatArray, BoolArray]:
    return kernel_calls.poly_newton(
        targets,
        start,
        forward,
        orient=orient,
        tol=newton_tolerance(forward.window),
        maxit=NEWTON_MAXIT,
        out=out,
    )


def newton_tolerance(window: Window) -> float:
    """NEWTON_TOL device units, or 8 ulps of the largest device coordinate if coarser.

    A device reporting nanometres over 200 mm (2·10⁸ units) resolves only ~3·10⁻⁸ of
    its unit in float64: 1e−9 could never be met and every point would be flagged.
    """
    largest = max(abs(c) + h for c, h in zip(window.center, window.half_range, strict=True))
    return max(NEWTON_TOL, 8.0 * np.finfo(np.float64).eps * largest)


def orientation(base: Any) -> float:
    """Sign of a map's Jacobian determinant at its reference point (+1 or −1): the
    window centre of a polynomial, the distortion centre of a radial map."""
    centre = base.window.center if isinstance(base, Poly2D) else base.center
    det = np.linalg.det(base.jacobian(np.array([centre]))[0])
    return 1.0 if det > 0 else -1.0


def conditioning_dict(forward: Any, inverse: Any) -> dict[str, Any]:
    """The ``conditioning`` of a forward–inverse pair: each a ``Conditioning`` (a
    polynomial), a dict already (a radial fit's diagnostics) or None."""
    return {
        name: cond.to_dict() if hasattr(cond, "to_dict") else cond
        for name, cond in (("forward", forward), ("inverse", inverse))
    }


def model_header(model: CalibrationModel, domain_margin: float) -> dict[str, Any]:
    """The fields every fitted model's document starts with."""
    return {
        "method": model.method,
        "lattice": model.lattice.to_dict(),
        "inverse_mode": model.inverse_mode,
        "domain_margin": domain_margin,
    }


def outline_margin(
    lattice: Lattice, valid: BoolArray, ideal: FloatArray, fitted: FloatArray
) -> float:
    """Largest distance outside the plate rectangle of a fitted outline node, mm."""
    rows, cols = np.nonzero(valid)
    on_edge = (rows == 0) | (rows == lattice.rows - 1) | (cols == 0) | (cols == lattice.cols - 1)
    if not on_edge.any():
        return 0.0
    r = lattice.rect
    f = fitted[on_edge]
    over = np.maximum.reduce(
        [r[0] - f[:, 0], f[:, 0] - r[1], r[2] - f[:, 1], f[:, 1] - r[3], np.zeros(f.shape[0])]
    )
    return float(over.max()) * (1.0 + 1e-9)
