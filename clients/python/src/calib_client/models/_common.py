"""Building blocks of the offline evaluators: polynomials, lattices, tables, Newton.

Everything here follows ``docs/model-format.md`` (the ``calib-model/1`` and ``/2`` formats) and
reproduces the service's arithmetic step by step, in plain numpy, so that offline
results equal the service's to rounding (far inside 1e-9 device units).

Shapes: points are (N, 2) float64; masks are (N,) bool.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.polynomial import chebyshev as npcheb
from numpy.polynomial import legendre as npleg
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

#: Defaults of the ``solver`` block (used when a document omits it).
NEWTON_TOL = 1e-9
NEWTON_MAXIT = 30
FIXED_POINT_TOL = 1e-13
FIXED_POINT_MAXIT = 100
CELL_TOL = 1e-9
CELL_MAXIT = 40
#: Points within this fraction of a plate step outside the plate still count as inside.
DOMAIN_TOLERANCE_STEPS = 0.01
BASES = ("monomial", "chebyshev", "legendre", "orthogonal")


class ModelFormatError(ValueError):
    """A model document that is not valid ``calib-model/1`` or ``/2``."""


def n_terms(degree: int) -> int:
    """(m + 1)(m + 2) / 2 terms of total degree ≤ m."""
    return (degree + 1) * (degree + 2) // 2


@lru_cache(maxsize=16)
def term_exponents(degree: int) -> tuple[tuple[int, int], ...]:
    """Exponents (a, b) of s^a t^b in graded lexicographic order: 1, s, t, s², st, t², …"""
    return tuple((d - b, b) for d in range(degree + 1) for b in range(d + 1))


@lru_cache(maxsize=32)
def _series_1d(degree: int, basis: str) -> FloatArray:
    """(m+1, m+1) P with φ_a(s) = Σ_p P[a, p] s^p for a fixed 1-D basis."""
    out = np.zeros((degree + 1, degree + 1))
    for a in range(degree + 1):
        unit = np.zeros(a + 1)
        unit[a] = 1.0
        if basis == "monomial":
            series = unit
        elif basis == "chebyshev":
            series = np.asarray(npcheb.cheb2poly(unit), dtype=np.float64)
        else:
            series = np.asarray(npleg.leg2poly(unit), dtype=np.float64)
        out[a, : series.size] = series
    return out


@lru_cache(maxsize=32)
def power_matrix(degree: int, basis: str) -> FloatArray:
    """(n, n) M with basis term k = Σ_l M[k, l] s^{a_l} t^{b_l} (product bases)."""
    exps = term_exponents(degree)
    index = {e: k for k, e in enumerate(exps)}
    p1 = _series_1d(degree, basis)
    out = np.zeros((len(exps), len(exps)))
    for k, (a, b) in enumerate(exps):
        for p in range(a + 1):
            for q in range(b + 1):
                c = p1[a, p] * p1[b, q]
                if c != 0.0:
                    out[k, index[(p, q)]] += c
    return out


def _floats(value: Any, shape: tuple[int, ...] | None, what: str) -> FloatArray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ModelFormatError(f"{what} must be numbers: {exc}") from None
    if shape is not None and arr.shape != shape:
        raise ModelFormatError(f"{what} must have shape {shape}, got {arr.shape}")
    return arr


def field(d: Any, name: str, where: str) -> Any:
    if not isinstance(d, dict) or name not in d:
        raise ModelFormatError(f"{where} has no field {name!r}")
    return d[name]


@dataclass(frozen=True)
class Poly:
    """A bivariate polynomial map in normalised coordinates (a ``poly`` object).

    s = (u − centre_u) · (1 / half_range_u), likewise t; output o is
    Σ_k power[k, o] s^{a_k} t^{b_k}, evaluated by Horner in s then t.
    """

    degree: int
    center: tuple[float, float]
    inv_half: tuple[float, float]  # 1 / half_range, multiplied as the service does
    power: FloatArray  # (n_terms, 2)
    ds: FloatArray  # (n_terms(m − 1), 2) power coefficients of ∂P/∂s
    dt: FloatArray  # (n_terms(m − 1), 2) of ∂P/∂t
    largest_input: float  # max(|centre| + half_range): the Newton tolerance floor

    @classmethod
    def from_dict(cls, d: Any, where: str) -> Poly:
        degree = field(d, "degree", where)
        if isinstance(degree, bool) or not isinstance(degree, int) or not 0 <= degree <= 12:
            raise ModelFormatError(f"{where}.degree must be an integer 0…12, got {degree!r}")
        basis = field(d, "basis", where)
        if basis not in BASES:
            raise ModelFormatError(f"{where}.basis must be one of {BASES}, got {basis!r}")
        window = field(d, "window", where)
        center = _floats(field(window, "center", f"{where}.window"), (2,), f"{where}.center")
        half = _floats(field(window, "half_range", f"{where}.window"), (2,), f"{where}.half_range")
        if not np.all(half > 0):
            raise ModelFormatError(f"{where}.window.half_range must be positive, got {half}")
        n = n_terms(degree)
        coefs = _floats(field(d, "coefficients", where), (n, 2), f"{where}.coefficients")
        if basis == "orthogonal":
            C = _floats(field(d, "orthogonal_C", where), (n, n), f"{where}.orthogonal_C")
            power = C.T @ coefs
        else:
            power = power_matrix(degree, basis).T @ coefs
        ds, dt = _derivatives(power, degree)
        return cls(
            degree,
            (float(center[0]), float(center[1])),
            (1.0 / float(half[0]), 1.0 / float(half[1])),
            power,
            ds,
            dt,
            float(max(abs(center[0]) + half[0], abs(center[1]) + half[1])),
        )

    def normalise(self, pts: FloatArray) -> tuple[FloatArray, FloatArray]:
        return (
            (pts[:, 0] - self.center[0]) * self.inv_half[0],
            (pts[:, 1] - self.center[1]) * self.inv_half[1],
        )

    def __call__(self, pts: FloatArray) -> FloatArray:
        s, t = self.normalise(pts)
        return np.stack([horner(self.power[:, o], self.degree, s, t) for o in range(2)], axis=1)

    def value_and_jacobian(
        self, u: FloatArray, v: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """P(u, v) and the Jacobian ∂P/∂(u, v) in device units: (px, py, j00, j01, j10, j11)."""
        s = (u - self.center[0]) * self.inv_half[0]
        t = (v - self.center[1]) * self.inv_half[1]
        m = self.degree
        px = horner(self.power[:, 0], m, s, t)
        py = horner(self.power[:, 1], m, s, t)
        j00 = horner(self.ds[:, 0], m - 1, s, t) * self.inv_half[0]
        j10 = horner(self.ds[:, 1], m - 1, s, t) * self.inv_half[0]
        j01 = horner(self.dt[:, 0], m - 1, s, t) * self.inv_half[1]
        j11 = horner(self.dt[:, 1], m - 1, s, t) * self.inv_half[1]
        return px, py, j00, j01, j10, j11

    @property
    def orientation(self) -> float:
        """Sign of the Jacobian determinant at the window centre (+1 or −1)."""
        index = {e: k for k, e in enumerate(term_exponents(self.degree))}
        if self.degree < 1:
            return 1.0
        ks, kt = index[(1, 0)], index[(0, 1)]
        p = self.power
        det = (p[ks, 0] * p[kt, 1] - p[kt, 0] * p[ks, 1]) * self.inv_half[0] * self.inv_half[1]
        return 1.0 if det > 0 else -1.0


def _derivatives(power: FloatArray, degree: int) -> tuple[FloatArray, FloatArray]:
    lower = {e: k for k, e in enumerate(term_exponents(max(degree - 1, 0)))}
    ds = np.zeros((len(lower), 2))
    dt = np.zeros((len(lower), 2))
    for k, (a, b) in enumerate(term_exponents(degree)):
        if a > 0:
            ds[lower[(a - 1, b)]] += a * power[k]
        if b > 0:
            dt[lower[(a, b - 1)]] += b * power[k]
    return ds, dt


def horner(coef: FloatArray, m: int, s: FloatArray, t: FloatArray) -> FloatArray:
    """Σ_k coef[k] s^{a_k} t^{b_k} (graded order, total degree m) by Horner in s, then t.

    The same association as the service's kernels: for b = m … 0, the inner Horner
    polynomial in s of the terms t^b, then r = r · t + inner.
    """
    index = {e: k for k, e in enumerate(term_exponents(max(m, 0)))}
    if m < 0:
        return np.zeros_like(s)
    r: FloatArray | None = None
    for b in range(m, -1, -1):
        inner = np.full_like(s, coef[index[(m - b, b)]])
        for a in range(m - b - 1, -1, -1):
            inner = inner * s + coef[index[(a, b)]]
        r = inner if r is None else r * t + inner
    assert r is not None
    return r


@dataclass(frozen=True)
class Lattice:
    """The plate's ideal node lattice, mm: x_j = x0 + j·step_x, y_i = y0 + i·step_y."""

    rows: int
    cols: int
    step_x: float
    step_y: float
    x0: float
    y0: float

    @classmethod
    def from_dict(cls, d: Any) -> Lattice:
        values = {
            k: field(d, k, "lattice") for k in ("rows", "cols", "step_x", "step_y", "x0", "y0")
        }
        rows, cols = values["rows"], values["cols"]
        for name, n in (("rows", rows), ("cols", cols)):
            if isinstance(n, bool) or not isinstance(n, int) or n < 2:
                raise ModelFormatError(f"lattice.{name} must be an integer ≥ 2, got {n!r}")
        steps = [float(values["step_x"]), float(values["step_y"])]
        if not all(s > 0 for s in steps):
            raise ModelFormatError(f"lattice steps must be positive, got {steps}")
        return cls(rows, cols, steps[0], steps[1], float(values["x0"]), float(values["y0"]))

    @property
    def rect(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max), mm."""
        return (
            self.x0,
            self.x0 + (self.cols - 1) * self.step_x,
            self.y0,
            self.y0 + (self.rows - 1) * self.step_y,
        )

    @property
    def inv_step(self) -> tuple[float, float]:
        return 1.0 / self.step_x, 1.0 / self.step_y

    @property
    def span(self) -> float:
        return float(max((self.cols - 1) * self.step_x, (self.rows - 1) * self.step_y))

    @property
    def domain_tolerance(self) -> float:
        """mm beyond the plate rectangle still inside the domain."""
        return DOMAIN_TOLERANCE_STEPS * min(self.step_x, self.step_y)


def outside_rect(pts: FloatArray, rect: tuple[float, float, float, float], tol: float) -> BoolArray:
    """(N,) True outside the rectangle widened by ``tol`` on every side (NaN is outside)."""
    x, y = pts[:, 0], pts[:, 1]
    x0, x1, y0, y1 = rect[0] - tol, rect[1] + tol, rect[2] - tol, rect[3] + tol
    inside = (x0 <= x) & (x <= x1) & (y0 <= y) & (y <= y1)
    return np.asarray(~inside)


def clamp_floor(f: FloatArray, hi: float) -> FloatArray:
    """floor(f) clamped to [0, hi]; NaN becomes 0 (as the service's kernels do)."""
    return np.fmin(hi, np.fmax(0.0, np.floor(f)))


@dataclass(frozen=True)
class ResidualTable:
    """A bilinear table on the coarse lattice of plate indices ``idx_x`` × ``idx_y``."""

    step: float
    idx_x: FloatArray
    idx_y: FloatArray
    values: FloatArray  # (len(idx_y), len(idx_x), 2)

    @classmethod
    def from_dict(cls, d: Any, where: str) -> ResidualTable:
        step = float(field(d, "step", where))
        idx_x = _floats(field(d, "idx_x", where), None, f"{where}.idx_x")
        idx_y = _floats(field(d, "idx_y", where), None, f"{where}.idx_y")
        if idx_x.ndim != 1 or idx_y.ndim != 1 or idx_x.size < 2 or idx_y.size < 2:
            raise ModelFormatError(f"{where}: idx_x and idx_y need at least 2 entries each")
        values = _floats(field(d, "values", where), (idx_y.size, idx_x.size, 2), f"{where}.values")
        return cls(step, idx_x, idx_y, values)

    def __call__(self, lattice: Lattice, pts: FloatArray) -> FloatArray:
        """(N, 2) D(x) at (N, 2) plate positions."""
        isx, isy = lattice.inv_step
        j, a = self._cell((pts[:, 0] - lattice.x0) * isx, self.idx_x)
        i, b = self._cell((pts[:, 1] - lattice.y0) * isy, self.idx_y)
        return bilinear(self.values, i, j, a, b)

    def _cell(self, f: FloatArray, idx: FloatArray) -> tuple[IntArray, FloatArray]:
        c = clamp_floor(f / self.step, idx.size - 2.0).astype(np.int64)
        return c, (f - idx[c]) / (idx[c + 1] - idx[c])


def bilinear(
    table: FloatArray, i: IntArray, j: IntArray, a: FloatArray, b: FloatArray
) -> FloatArray:
    """(N, 2) bilinear interpolation of a (ny, nx, 2) table in cell (i, j) at local (a, b)."""
    a2, b2 = a[:, None], b[:, None]
    p00, p10 = table[i, j], table[i, j + 1]
    p01, p11 = table[i + 1, j], table[i + 1, j + 1]
    out: FloatArray = (p00 * (1.0 - a2) + p10 * a2) * (1.0 - b2) + (
        p01 * (1.0 - a2) + p11 * a2
    ) * b2
    return out


@dataclass(frozen=True)
class Solver:
    """The iteration settings of a document's ``solver`` block (defaults if absent)."""

    newton_tol: float = NEWTON_TOL
    newton_maxit: int = NEWTON_MAXIT
    fixed_point_tol: float = FIXED_POINT_TOL
    fixed_point_maxit: int = FIXED_POINT_MAXIT
    cell_tol: float = CELL_TOL

    @classmethod
    def from_dict(cls, d: Any) -> Solver:
        if not isinstance(d, dict):
            return cls()
        newton = d.get("newton") or {}
        fixed = d.get("fixed_point") or {}
        cell = d.get("cell_search") or {}
        return cls(
            float(newton.get("tolerance_device_units", NEWTON_TOL)),
            int(newton.get("max_iterations", NEWTON_MAXIT)),
            FIXED_POINT_TOL,  # stated as a rule, 1e-13 · (1 + span)
            int(fixed.get("max_iterations", FIXED_POINT_MAXIT)),
            float(cell.get("tolerance_local", CELL_TOL)),
        )


def newton(
    poly: Poly, targets: FloatArray, start: FloatArray, solver: Solver
) -> tuple[FloatArray, BoolArray]:
    """Solve P(u) = targets by Newton from ``start``; returns (u, bad).

    Per point: steps until |du| ≤ tol and |dv| ≤ tol (tol = max(solver tolerance,
    8 ulps of the largest input coordinate)), at most ``newton_maxit`` steps; a zero or
    non-finite Jacobian determinant stops it unconverged. ``bad``: not converged, or
    the last determinant's sign differs from the orientation at the window centre (a
    fold: the solution is not the calibrated branch).
    """
    tol = max(solver.newton_tol, 8.0 * np.finfo(np.float64).eps * poly.largest_input)
    orient = poly.orientation
    u = np.array(start[:, 0], dtype=np.float64)
    v = np.array(start[:, 1], dtype=np.float64)
    n = u.shape[0]
    det = np.zeros(n)
    running = np.ones(n, dtype=bool)
    failed = np.zeros(n, dtype=bool)
    active = np.arange(n)
    for _ in range(solver.newton_maxit):
        if active.size == 0:
            break
        ua, va = u[active], v[active]
        px, py, j00, j01, j10, j11 = poly.value_and_jacobian(ua, va)
        rx = targets[active, 0] - px
        ry = targets[active, 1] - py
        dn = j00 * j11 - j01 * j10
        with np.errstate(divide="ignore", invalid="ignore"):
            du = (j11 * rx - j01 * ry) / dn
            dv = (j00 * ry - j10 * rx) / dn
        det[active] = dn
        fail = (dn == 0.0) | ~np.isfinite(dn)
        go = ~fail
        u[active[go]] = ua[go] + du[go]
        v[active[go]] = va[go] + dv[go]
        failed[active[fail]] = True
        done = go & (np.abs(du) <= tol) & (np.abs(dv) <= tol)
        running[active[fail | done]] = False
        active = active[go & ~done]
    bad = running | failed | (det * orient <= 0.0)
    return np.stack([u, v], axis=1), bad


@dataclass(frozen=True)
class RadialMap:
    """A Brown–Conrady map (a ``{"kind": "radial"}`` object).

    d = (p − centre) · (1 / scale), r² = dx² + dy²,
    g = d (1 + k1 r² + k2 r⁴ + k3 r⁶ + k4 r⁸) + (2 p1 dx dy + p2 (r² + 2 dx²),
                                              p1 (r² + 2 dy²) + 2 p2 dx dy),
    output = (affine[:, 0] + affine[:, 1] gx + affine[:, 2] gy) / w,
    w = 1 + h1 gx + h2 gy (``projective`` [h1, h2]; w = 1 when it is absent or null).
    """

    center: tuple[float, float]
    inv_scale: float
    scale: float
    k: tuple[float, float, float, float]  # unused terms are 0
    p: tuple[float, float]
    affine: FloatArray  # (2, 3)
    h: tuple[float, float] = (0.0, 0.0)

    @classmethod
    def from_dict(cls, d: Any, where: str) -> RadialMap:
        center = _floats(field(d, "center", where), (2,), f"{where}.center")
        scale = float(field(d, "scale", where))
        if not scale > 0:
            raise ModelFormatError(f"{where}.scale must be positive, got {scale!r}")
        radial = _floats(field(d, "radial", where), None, f"{where}.radial")
        if radial.ndim != 1 or not 1 <= radial.size <= 4:
            raise ModelFormatError(f"{where}.radial must hold 1 to 4 coefficients")
        tangential = field(d, "tangential", where)
        p = (0.0, 0.0)
        if tangential is not None:
            pt = _floats(tangential, (2,), f"{where}.tangential")
            p = (float(pt[0]), float(pt[1]))
        k = [*radial.tolist(), 0.0, 0.0, 0.0][:4]
        affine = _floats(field(d, "affine", where), (2, 3), f"{where}.affine")
        h = (0.0, 0.0)
        if d.get("projective") is not None:  # optional: written by perspective fits only
            ph = _floats(d["projective"], (2,), f"{where}.projective")
            h = (float(ph[0]), float(ph[1]))
        return cls(
            (float(center[0]), float(center[1])),
            1.0 / scale,
            scale,
            (float(k[0]), float(k[1]), float(k[2]), float(k[3])),
            p,
            affine,
            h,
        )

    def _distort(
        self, u: FloatArray, v: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        dx = (u - self.center[0]) * self.inv_scale
        dy = (v - self.center[1]) * self.inv_scale
        k1, k2, k3, k4 = self.k
        p1, p2 = self.p
        r2 = dx * dx + dy * dy
        f = 1.0 + r2 * (k1 + r2 * (k2 + r2 * (k3 + r2 * k4)))
        gx = dx * f + 2.0 * p1 * dx * dy + p2 * (r2 + 2.0 * dx * dx)
        gy = dy * f + p1 * (r2 + 2.0 * dy * dy) + 2.0 * p2 * dx * dy
        return dx, dy, r2, gx, gy

    def __call__(self, pts: FloatArray) -> FloatArray:
        _, _, _, gx, gy = self._distort(pts[:, 0], pts[:, 1])
        a, (h1, h2) = self.affine, self.h
        w = 1.0 + h1 * gx + h2 * gy
        return np.stack(
            [
                (a[0, 0] + a[0, 1] * gx + a[0, 2] * gy) / w,
                (a[1, 0] + a[1, 1] * gx + a[1, 2] * gy) / w,
            ],
            axis=1,
        )

    def value_and_jacobian(
        self, u: FloatArray, v: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """R(u, v) and ∂R/∂(u, v): (x, y, j00, j01, j10, j11)."""
        dx, dy, r2, gx, gy = self._distort(u, v)
        k1, k2, k3, k4 = self.k
        p1, p2 = self.p
        f = 1.0 + r2 * (k1 + r2 * (k2 + r2 * (k3 + r2 * k4)))
        fp = k1 + r2 * (2.0 * k2 + r2 * (3.0 * k3 + r2 * 4.0 * k4))
        gxx = f + 2.0 * dx * dx * fp + 2.0 * p1 * dy + 6.0 * p2 * dx
        gxy = 2.0 * dx * dy * fp + 2.0 * p1 * dx + 2.0 * p2 * dy
        gyy = f + 2.0 * dy * dy * fp + 6.0 * p1 * dy + 2.0 * p2 * dx
        a, s, (h1, h2) = self.affine, self.inv_scale, self.h
        w = 1.0 + h1 * gx + h2 * gy
        x = (a[0, 0] + a[0, 1] * gx + a[0, 2] * gy) / w
        y = (a[1, 0] + a[1, 1] * gx + a[1, 2] * gy) / w
        # ∂(x, y)/∂g by the quotient rule, times ∂g/∂d over the scale
        m00, m01 = (a[0, 1] - x * h1) / w, (a[0, 2] - x * h2) / w
        m10, m11 = (a[1, 1] - y * h1) / w, (a[1, 2] - y * h2) / w
        j00 = (m00 * gxx + m01 * gxy) * s
        j01 = (m00 * gxy + m01 * gyy) * s
        j10 = (m10 * gxx + m11 * gxy) * s
        j11 = (m10 * gxy + m11 * gyy) * s
        return x, y, j00, j01, j10, j11

    @property
    def orientation(self) -> float:
        """Sign of det J at the distortion centre (+1 or −1)."""
        c = np.array([self.center[0]]), np.array([self.center[1]])
        _, _, j00, j01, j10, j11 = self.value_and_jacobian(*c)
        return 1.0 if float((j00 * j11 - j01 * j10)[0]) > 0 else -1.0


def newton_radial(
    rmap: RadialMap, targets: FloatArray, start: FloatArray, solver: Solver
) -> tuple[FloatArray, BoolArray]:
    """Solve R(u) = targets by Newton from ``start``; returns (u, bad), NaN where bad.

    A step is taken only while det J keeps the sign it has at the distortion centre;
    converged once |du| ≤ tol and |dv| ≤ tol, tol = max(solver tolerance, 8 ulps of
    max(|centre|) + 2 scale); at most ``newton_maxit`` steps.
    """
    largest = max(abs(c) for c in rmap.center) + 2.0 * rmap.scale
    tol = max(solver.newton_tol, 8.0 * np.finfo(np.float64).eps * largest)
    orient = rmap.orientation
    u = np.array(start[:, 0], dtype=np.float64)
    v = np.array(start[:, 1], dtype=np.float64)
    ok = np.zeros(u.shape[0], dtype=bool)
    active = np.arange(u.shape[0])
    for _ in range(solver.newton_maxit):
        if active.size == 0:
            break
        ua, va = u[active], v[active]
        x, y, j00, j01, j10, j11 = rmap.value_and_jacobian(ua, va)
        det = j00 * j11 - j01 * j10
        go = det * orient > 0.0  # NaN fails too
        rx = targets[active, 0] - x
        ry = targets[active, 1] - y
        with np.errstate(divide="ignore", invalid="ignore"):
            du = (j11 * rx - j01 * ry) / det
            dv = (j00 * ry - j10 * rx) / det
        u[active[go]] = ua[go] + du[go]
        v[active[go]] = va[go] + dv[go]
        done = go & (np.abs(du) <= tol) & (np.abs(dv) <= tol)
        ok[active[done]] = True
        active = active[go & ~done]
    out = np.stack([u, v], axis=1)
    out[~ok] = np.nan
    return out, ~ok


@dataclass(frozen=True)
class PatchTable:
    """A residual map with one bicubic polynomial per cell (``residual_interpolant``
    ``spline``): ``coef`` (ny − 1, nx − 1, 32), coefficient of s^a t^b for output o at
    ``16 o + a + 4 b``, in the cell's local coordinates."""

    step: float
    idx_x: FloatArray
    idx_y: FloatArray
    coef: FloatArray

    @classmethod
    def from_dict(cls, d: Any, where: str) -> PatchTable:
        step = float(field(d, "step", where))
        idx_x = _floats(field(d, "idx_x", where), None, f"{where}.idx_x")
        idx_y = _floats(field(d, "idx_y", where), None, f"{where}.idx_y")
        if idx_x.ndim != 1 or idx_y.ndim != 1 or idx_x.size < 2 or idx_y.size < 2:
            raise ModelFormatError(f"{where}: idx_x and idx_y need at least 2 entries each")
        coef = _floats(
            field(d, "coef", where), (idx_y.size - 1, idx_x.size - 1, 32), f"{where}.coef"
        )
        return cls(step, idx_x, idx_y, coef)

    def __call__(self, lattice: Lattice, pts: FloatArray) -> FloatArray:
        """(N, 2) T(x) at (N, 2) plate positions."""
        isx, isy = lattice.inv_step
        fx = (pts[:, 0] - lattice.x0) * isx
        fy = (pts[:, 1] - lattice.y0) * isy
        cx = clamp_floor(fx / self.step, self.idx_x.size - 2.0).astype(np.int64)
        cy = clamp_floor(fy / self.step, self.idx_y.size - 2.0).astype(np.int64)
        s = (fx - self.idx_x[cx]) / (self.idx_x[cx + 1] - self.idx_x[cx])
        t = (fy - self.idx_y[cy]) / (self.idx_y[cy + 1] - self.idx_y[cy])
        c = self.coef[cy, cx]  # (N, 32)
        out = np.empty((pts.shape[0], 2))
        for o in range(2):
            rows = [
                ((c[:, 16 * o + 4 * b + 3] * s + c[:, 16 * o + 4 * b + 2]) * s
                 + c[:, 16 * o + 4 * b + 1]) * s + c[:, 16 * o + 4 * b]
                for b in range(4)
            ]  # fmt: skip
            out[:, o] = ((rows[3] * t + rows[2]) * t + rows[1]) * t + rows[0]
        return out


Base = Poly | RadialMap
Table = ResidualTable | PatchTable


def base_from_dict(d: Any, where: str) -> Base:
    """A polynomial, or a radial map (``"kind": "radial"``)."""
    if isinstance(d, dict) and d.get("kind") == "radial":
        return RadialMap.from_dict(d, where)
    return Poly.from_dict(d, where)


def solve_base(
    base: Base, targets: FloatArray, start: FloatArray, solver: Solver
) -> tuple[FloatArray, BoolArray]:
    """Newton on base(u) = targets, by the rule of the base's kind."""
    if isinstance(base, RadialMap):
        return newton_radial(base, targets, start, solver)
    return newton(base, targets, start, solver)
