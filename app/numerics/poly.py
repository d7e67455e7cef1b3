"""Least-squares bivariate polynomials on normalised coordinates.

A :class:`Poly2D` maps (N, 2) inputs to (N, 2) outputs; its input is first mapped
into [−1, 1]² by the stored :class:`Window`. The fitted coefficients are kept in
the chosen basis (what an engineer inspects and what is stored); evaluation uses
the equivalent power-basis coefficients in normalised coordinates, derived
deterministically from them, through a compiled Horner kernel.

Solving: monomial, Chebyshev and Legendre fits by Householder QR of the weighted
design matrix; the ``orthogonal`` basis, built on the node set itself, makes the
normal equations diagonal, which is how it is solved. Rank and conditioning are
always judged on the column-equilibrated Legendre design matrix, so that the
verdict does not depend on the basis the engineer chose.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from . import dense, kernel_calls
from .bases import (
    FIXED_BASES,
    evaluate_orthogonal,
    n_terms,
    orthogonal_basis,
    term_exponents,
    to_power_matrix,
    vander2d,
)
from .errors import EstimationError, ParameterError
from .scope import content_key, shared

FloatArray = NDArray[np.float64]

#: Condition number of the column-equilibrated Legendre design matrix above which a
#: fit is refused: some combination of terms is then determined only by noise and
#: distortion, e.g. a degree the plate's rows cannot support once the measured
#: coordinates hide the exact rank loss. Measured on simulated plates: complete
#: plates give 2–11 at every degree ≤ 7 (8 × 8 to 25 × 39 nodes); degree 5 on a
#: 5-row plate gives 560–940 whatever the noise; 8 × 8 at degree 7 with a fifth of
#: the nodes missing gives 150.
CONDITION_LIMIT = 300.0
#: Above this a fit is made but flagged in the report's warnings.
CONDITION_WARN = 30.0


@dataclass(frozen=True)
class Window:
    """Per-axis affine map of inputs into [−1, 1]: s = (u − centre)/half_range."""

    center: tuple[float, float]
    half_range: tuple[float, float]

    @classmethod
    def of(cls, pts: FloatArray) -> Window:
        lo = pts.min(axis=0)
        hi = pts.max(axis=0)
        half = (hi - lo) / 2.0
        if not np.all(half > 0):
            raise EstimationError(
                "nodes are collinear: the input coordinates span no area "
                f"(half-ranges {half[0]:.3g}, {half[1]:.3g})",
                "measured",
            )
        return cls(
            (float((lo[0] + hi[0]) / 2), float((lo[1] + hi[1]) / 2)),
            (float(half[0]), float(half[1])),
        )

    def normalise(self, pts: FloatArray) -> tuple[FloatArray, FloatArray]:
        return (
            (pts[:, 0] - self.center[0]) / self.half_range[0],
            (pts[:, 1] - self.center[1]) / self.half_range[1],
        )

    @property
    def kernel_array(self) -> FloatArray:
        return np.array(
            [self.center[0], self.center[1], 1.0 / self.half_range[0], 1.0 / self.half_range[1]]
        )

    def to_dict(self) -> dict[str, list[float]]:
        return {"center": list(self.center), "half_range": list(self.half_range)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Window:
        c, h = d["center"], d["half_range"]
        return cls((float(c[0]), float(c[1])), (float(h[0]), float(h[1])))


@dataclass(frozen=True)
class Conditioning:
    """How well the nodes determine the fit."""

    rank: int
    n_terms: int
    n_nodes: int
    condition: float  # 2-norm condition of the weighted design matrix in the chosen basis
    condition_equilibrated: float  # of the column-scaled Legendre matrix (basis-independent)

    def to_dict(self) -> dict[str, Any]:
        return {
            "rank": self.rank,
            "n_terms": self.n_terms,
            "n_nodes": self.n_nodes,
            "condition": self.condition,
            "condition_equilibrated": self.condition_equilibrated,
        }


@dataclass(frozen=True, eq=False)
class Poly2D:
    """A fitted bivariate polynomial map R² → R², total degree ``degree``.

    Parameters
    ----------
    degree, basis
        Total degree 1…7 and basis name.
    window
        Input normalisation.
    coefficients
        (n_terms, 2) coefficients in ``basis``, one column per output.
    orthogonal_C
        (n_terms, n_terms) monomial coefficients of the orthogonal basis (``basis ==
        "orthogonal"`` only): row k holds ψ_k = Σ_l C[k, l]·φ_l, C[k, k] = 1.
    """

    degree: int
    basis: str
    window: Window
    coefficients: FloatArray
    orthogonal_C: FloatArray | None = None  # noqa: N815 - the spec names the matrix C
    power: FloatArray = field(init=False, repr=False)  # (n_terms, 2) normalised power basis
    _kc: FloatArray = field(init=False, repr=False)  # (2, n_terms) kernel layout of power
    _kcs: FloatArray = field(init=False, repr=False)  # (2, n_terms(m−1)) of ∂/∂s
    _kct: FloatArray = field(init=False, repr=False)  # (2, n_terms(m−1)) of ∂/∂t
    _kwin: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        coefs = np.ascontiguousarray(self.coefficients, dtype=np.float64)
        if coefs.shape != (n_terms(self.degree), 2):
            raise ParameterError(
                f"Poly2D: coefficients must have shape ({n_terms(self.degree)}, 2), "
                f"got {coefs.shape}"
            )
        if self.basis == "orthogonal":
            if self.orthogonal_C is None:
                raise ParameterError("Poly2D: the orthogonal basis needs its matrix C")
            C = np.ascontiguousarray(self.orthogonal_C, dtype=np.float64)
            power = C.T @ coefs
        else:
            C = None
            power = to_power_matrix(self.degree, self.basis).T @ coefs
        kcs, kct = derivative_coefficients(power, self.degree)
        for name, arr in (
            ("coefficients", coefs),
            ("orthogonal_C", C),
            ("power", power),
            ("_kc", np.ascontiguousarray(power.T)),
            ("_kcs", kcs),
            ("_kct", kct),
            ("_kwin", self.window.kernel_array),
        ):
            if arr is not None:
                arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def n_terms(self) -> int:
        return n_terms(self.degree)

    def __call__(self, pts: FloatArray) -> FloatArray:
        """(N, 2) outputs at (N, 2) inputs."""
        return kernel_calls.poly_eval(as_points(pts), self)

    def eval_with_domain(
        self, pts: FloatArray, rect: FloatArray, tol: float
    ) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Outputs and an out-of-domain mask: True where the image leaves ``rect``."""
        return kernel_calls.poly_eval_rect(as_points(pts), self, rect, tol)

    def eval_point(self, u: float, v: float) -> tuple[float, float]:
        """One point in plain Python (Horner): faster than any kernel call for N = 1."""
        cu, cv = self.window.center
        hu, hv = self.window.half_range
        # Multiply by the reciprocal, as the kernels do, so both paths round alike.
        return _horner_py(self._py_coef, self.degree, (u - cu) * (1.0 / hu), (v - cv) * (1.0 / hv))

    @property
    def _py_coef(self) -> tuple[list[list[float]], list[list[float]]]:
        """Coefficients as nested Python floats, [o][b][a], for the scalar path."""
        cached = self.__dict__.get("_py_coef_cache")
        if cached is None:
            m = self.degree
            tri: tuple[list[list[float]], list[list[float]]] = (
                [[0.0] * (m + 1) for _ in range(m + 1)],
                [[0.0] * (m + 1) for _ in range(m + 1)],
            )
            for (a, b), row in zip(term_exponents(m), self.power, strict=True):
                tri[0][b][a] = float(row[0])
                tri[1][b][a] = float(row[1])
            cached = tri
            object.__setattr__(self, "_py_coef_cache", cached)
        return cached

    def jacobian(self, pts: FloatArray) -> FloatArray:
        """(N, 2, 2) Jacobian ∂(out)/∂(in) at (N, 2) inputs (numpy, for reports and tests)."""
        pts = as_points(pts)
        s, t = self.window.normalise(pts)
        exps = term_exponents(self.degree)
        a, b = exps[:, 0], exps[:, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            ds = np.where(a > 0, a * s[:, None] ** np.maximum(a - 1, 0), 0.0) * t[:, None] ** b
            dt = s[:, None] ** a * np.where(b > 0, b * t[:, None] ** np.maximum(b - 1, 0), 0.0)
        jac = np.empty((pts.shape[0], 2, 2))
        jac[:, :, 0] = (ds @ self.power) / self.window.half_range[0]
        jac[:, :, 1] = (dt @ self.power) / self.window.half_range[1]
        return jac

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "degree": self.degree,
            "basis": self.basis,
            "window": self.window.to_dict(),
            "coefficients": self.coefficients.tolist(),
        }
        if self.orthogonal_C is not None:
            d["orthogonal_C"] = self.orthogonal_C.tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Poly2D:
        C = d.get("orthogonal_C")
        return cls(
            degree=int(d["degree"]),
            basis=str(d["basis"]),
            window=Window.from_dict(d["window"]),
            coefficients=np.array(d["coefficients"], dtype=np.float64),
            orthogonal_C=None if C is None else np.array(C, dtype=np.float64),
        )


def derivative_coefficients(power: FloatArray, degree: int) -> tuple[FloatArray, FloatArray]:
    """(2, n_terms(m−1)) power coefficients of ∂P/∂s and ∂P/∂t (normalised coordinates)."""
    (s_from, s_to, s_by), (t_from, t_to, t_by) = _derivative_maps(degree)
    n_lower = n_terms(max(degree - 1, 0))
    cs = np.zeros((2, n_lower))
    ct = np.zeros((2, n_lower))
    # Each lower term is the derivative of exactly one term: assignments, no sums.
    cs[:, s_to] = power[s_from].T * s_by
    ct[:, t_to] = power[t_from].T * t_by
    return cs, ct


@lru_cache(maxsize=16)
def _derivative_maps(
    degree: int,
) -> tuple[tuple[NDArray[np.intp], NDArray[np.intp], FloatArray], ...]:
    """Per variable: the terms s^a t^b with a > 0 (b > 0), the index of s^(a−1) t^b
    (s^a t^(b−1)) among the terms of degree m − 1, and the factor a (b)."""
    exps = term_exponents(degree)
    lower = {(int(a), int(b)): k for k, (a, b) in enumerate(term_exponents(max(degree - 1, 0)))}
    maps = []
    for var in (0, 1):
        src = [k for k, e in enumerate(exps) if e[var] > 0]
        dst = [lower[(int(exps[k][0]) - (var == 0), int(exps[k][1]) - (var == 1))] for k in src]
        by = np.array([float(exps[k][var]) for k in src])
        maps.append((np.array(src, dtype=np.intp), np.array(dst, dtype=np.intp), by))
    return tuple(maps)


def _horner_py(coef: Any, m: int, s: float, t: float) -> tuple[float, float]:
    cx, cy = coef
    rx = ry = 0.0
    for b in range(m, -1, -1):
        ix = cx[b][m - b]
        iy = cy[b][m - b]
        for a in range(m - b - 1, -1, -1):
            ix = ix * s + cx[b][a]
            iy = iy * s + cy[b][a]
        rx = rx * t + ix
        ry = ry * t + iy
    return rx, ry


def as_points(pts: object) -> FloatArray:
    """Validate and return an (N, 2) C-contiguous float64 array (no copy when possible)."""
    arr = np.asarray(pts, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ParameterError(f"points must have shape (N, 2), got {arr.shape}", "points")
    return np.ascontiguousarray(arr)


@lru_cache(maxsize=64)
def _orthogonal_basis_by_key(
    s: bytes, t: bytes, w: bytes, degree: int
) -> tuple[FloatArray, FloatArray]:
    C, leg = orthogonal_basis(np.frombuffer(s), np.frombuffer(t), degree, np.frombuffer(w))
    C.setflags(write=False)
    leg.setflags(write=False)
    return C, leg


def cached_orthogonal_basis(
    s: FloatArray, t: FloatArray, degree: int, weights: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """:func:`orthogonal_basis`, memoised on the node set and weights.

    The inverse fit's nodes are the ideal lattice, fixed per plate geometry, so its
    basis is computed once per geometry (and hole pattern) and reused by every fit.
    """
    return _orthogonal_basis_by_key(s.tobytes(), t.tobytes(), weights.tobytes(), degree)


@dataclass(frozen=True)
class PolyFit:
    poly: Poly2D
    conditioning: Conditioning


def _check_support(
    n: int,
    degree: int,
    index_rows: NDArray[np.int64] | None,
    index_cols: NDArray[np.int64] | None,
    what: str,
) -> None:
    """Refuse a degree the node count or the lattice's distinct rows and columns
    cannot support (:func:`fit_poly`)."""
    terms = n_terms(degree)
    if n < terms:
        raise EstimationError(
            f"{what}: fewer usable nodes ({n}) than terms ({terms}) for degree {degree}",
            "degree",
        )
    for label, idx in (("rows", index_rows), ("columns", index_cols)):
        if idx is not None:
            distinct = np.unique(idx).size
            if distinct < degree + 1:
                raise EstimationError(
                    f"{what}: degree {degree} needs at least {degree + 1} distinct plate "
                    f"{label} with measured nodes, got {distinct}",
                    "degree",
                )


def _check_rank(sv_eq: FloatArray, n: int, degree: int, what: str) -> tuple[int, float]:
    """(rank, condition number) of the column-equilibrated weighted Legendre design
    from its singular values ``sv_eq``; refuse a rank-deficient or ill-conditioned one."""
    terms = n_terms(degree)
    rank = int(np.sum(sv_eq > sv_eq[0] * max(n, terms) * np.finfo(float).eps))
    cond_eq = float(sv_eq[0] / sv_eq[-1]) if sv_eq[-1] > 0 else float("inf")
    if rank < terms:
        raise EstimationError(
            f"{what}: the {n} usable nodes determine only {rank} of the {terms} terms "
            f"of degree {degree} (collinear or clustered nodes)",
            "degree",
        )
    if cond_eq > CONDITION_LIMIT:
        raise EstimationError(
            f"{what}: degree {degree} is numerically unsupported by these nodes: condition "
            f"number {cond_eq:.3g} exceeds {CONDITION_LIMIT:g}",
            "degree",
        )
    return rank, cond_eq


def weighted_basis(
    inputs: FloatArray,
    weights: FloatArray,
    degree: int,
    *,
    index_rows: NDArray[np.int64] | None = None,
    index_cols: NDArray[np.int64] | None = None,
    what: str = "PolynomialTransform",
) -> FloatArray:
    """(N, terms) orthonormal basis Q of the weighted Legendre design of ``degree`` on
    normalised ``inputs``, refused as :func:`fit_poly` refuses the fit (the same
    checks and messages; the equilibrated design's singular values read off its small
    triangular factor). Q Qᵀ is the fit's hat matrix: residuals without coefficients.
    Read-only, made once per :func:`.scope.shared_results` scope (the misplaced-cross
    test, the cross-validation and the uncertainty's leverages factor the same design)."""
    _check_support(inputs.shape[0], degree, index_rows, index_cols, what)

    def factor() -> FloatArray:
        s, t = Window.of(inputs).normalise(inputs)
        q, r = np.linalg.qr(vander2d(s, t, degree, "legendre") * np.sqrt(weights)[:, None])
        # R's columns scaled as the design's: the same singular values as design / norms.
        sv = dense.singular_values(r / np.linalg.norm(r, axis=0))
        _check_rank(sv, inputs.shape[0], degree, what)
        q.setflags(write=False)
        return np.asarray(q)

    return shared("weighted basis", content_key(inputs, weights, degree), factor)


def fit_poly(
    inputs: FloatArray,
    outputs: FloatArray,
    weights: FloatArray,
    degree: int,
    basis: str,
    *,
    index_rows: NDArray[np.int64] | None = None,
    index_cols: NDArray[np.int64] | None = None,
    what: str = "PolynomialTransform",
) -> PolyFit:
    """Weighted least-squares fit of ``outputs ≈ P(inputs)``, one column per output.

    Parameters
    ----------
    inputs, outputs
        (N, 2) float64 at the usable nodes (no NaN).
    weights
        (N,) positive weights.
    degree, basis
        Total degree 1…7 and basis name.
    index_rows, index_cols
        (N,) plate row and column of each node: on a lattice a total degree m needs
        at least m+1 distinct rows and m+1 distinct columns, an exact rank condition
        that survives noise in the measured coordinates.

    Raises
    ------
    EstimationError
        Too few nodes, collinear nodes, too few distinct rows or columns, numerical
        rank deficiency or a condition number above :data:`CONDITION_LIMIT`.
    """
    terms = n_terms(degree)
    n = inputs.shape[0]
    _check_support(n, degree, index_rows, index_cols, what)
    window = Window.of(inputs)
    s, t = window.normalise(inputs)
    sw = np.sqrt(weights)

    legendre = vander2d(s, t, degree, "legendre") * sw[:, None]
    norms = np.linalg.norm(legendre, axis=0)
    rank, cond_eq = _check_rank(dense.singular_values(legendre / norms), n, degree, what)

    rhs = outputs * sw[:, None]
    if basis in FIXED_BASES:
        design = legendre if basis == "legendre" else vander2d(s, t, degree, basis) * sw[:, None]
        q, r = scipy.linalg.qr(design, mode="economic")
        coefs = dense.solve_triangular(r, q.T @ rhs)
        sv = dense.singular_values(r)
        C = None
    elif basis == "orthogonal":
        C, leg = cached_orthogonal_basis(s, t, degree, weights)
        design = evaluate_orthogonal(s, t, degree, leg) * sw[:, None]
        # ψ_k are orthogonal on the nodes: the Gram matrix is diagonal and the normal
        # equations decouple, c_k = ⟨f, ψ_k⟩ / ⟨ψ_k, ψ_k⟩.
        gram_diag = np.einsum("ij,ij->j", design, design)
        coefs = (design.T @ rhs) / gram_diag[:, None]
        sv = np.sort(np.sqrt(gram_diag))[::-1]
    else:
        raise ParameterError(f"unknown basis {basis!r}", "basis")
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    poly = Poly2D(degree, basis, window, coefs, C)
    return PolyFit(poly, Conditioning(rank, terms, n, cond, cond_eq))
