"""Residual maps of the combined method: bilinear tables on a coarse lattice."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
import scipy.interpolate
import scipy.sparse
import scipy.sparse.linalg
import scipy.stats
from numpy.typing import NDArray

from .. import dense, kernel_calls
from ..errors import ParameterError
from ..lattice import Lattice
from .base import BoolArray, FloatArray, freeze


def coarse_indices(n: int, k: int) -> FloatArray:
    """Lattice indices 0, k, 2k, … of a residual table along an axis, ending at n − 1."""
    idx = [*range(0, n - 1, k), n - 1]
    return np.array(idx, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class ResidualTable:
    """Bilinear residual map on a coarse lattice (every ``step``-th plate node).

    ``values`` (len(idx_y), len(idx_x), 2); ``filled`` marks coarse nodes whose value
    was not measured (taken from the least-squares spline).
    """

    step: int
    idx_x: FloatArray
    idx_y: FloatArray
    values: FloatArray
    filled: BoolArray

    def __post_init__(self) -> None:
        for name in ("idx_x", "idx_y", "values"):
            arr = np.ascontiguousarray(getattr(self, name), dtype=np.float64)
            freeze(arr)
            object.__setattr__(self, name, arr)
        filled = np.ascontiguousarray(self.filled, dtype=np.bool_)
        freeze(filled)
        object.__setattr__(self, "filled", filled)

    def add_to(self, lattice: Lattice, pts: FloatArray, out: FloatArray) -> None:
        """out += D(pts) for (N, 2) ideal-plane positions."""
        kernel_calls.table_add(pts, self, lattice, out)

    def to_dict(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "idx_x": self.idx_x.tolist(),
            "idx_y": self.idx_y.tolist(),
            "values": self.values.tolist(),
            "filled": self.filled.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ResidualTable:
        return cls(
            int(d["step"]),
            np.array(d["idx_x"]),
            np.array(d["idx_y"]),
            np.array(d["values"], dtype=np.float64),
            np.array(d["filled"], dtype=bool),
        )


def _hat_design(idx: FloatArray, k: int, f: FloatArray) -> tuple[NDArray[np.int64], FloatArray]:
    """Cell index and local coordinate of fractional lattice indices ``f``."""
    c = np.clip(np.floor(f / k).astype(np.int64), 0, idx.size - 2)
    return c, (f - idx[c]) / (idx[c + 1] - idx[c])


def lsq_bilinear_spline(
    lattice: Lattice,
    k: int,
    rows: NDArray[np.int64],
    cols: NDArray[np.int64],
    values: FloatArray,
    weights: FloatArray,
) -> tuple[FloatArray, BoolArray]:
    """Least-squares bilinear spline on the coarse lattice fitted to node values.

    The hat-function basis has a well-conditioned, sparse Gram matrix, so the normal
    equations are safe here. A tiny membrane (first-difference) penalty keeps coarse
    nodes that no data touch determined — they take their neighbours' values — and
    changes supported values negligibly.

    Returns the (ny, nx, 2) table and the (ny, nx) mask of unsupported coarse nodes.
    """
    if k == 1:
        return _interpolating_table(lattice, rows, cols, values)
    idx_x = coarse_indices(lattice.cols, k)
    idx_y = coarse_indices(lattice.rows, k)
    nx, ny = idx_x.size, idx_y.size
    cj, s = _hat_design(idx_x, k, cols.astype(np.float64))
    ci, t = _hat_design(idx_y, k, rows.astype(np.float64))
    n = rows.size
    rr = np.repeat(np.arange(n), 4)
    cc = np.stack(
        [ci * nx + cj, ci * nx + cj + 1, (ci + 1) * nx + cj, (ci + 1) * nx + cj + 1], axis=1
    ).ravel()
    vv = np.stack([(1 - s) * (1 - t), s * (1 - t), (1 - s) * t, s * t], axis=1).ravel()
    A = scipy.sparse.csr_matrix((vv, (rr, cc)), shape=(n, nx * ny))
    W = scipy.sparse.diags(weights)
    gram = (A.T @ W @ A).tocsc()
    support = np.asarray(abs(A).sum(axis=0)).ravel()
    unsupported = support < 1e-12
    Dm = _membrane(nx, ny)
    lam = 1e-9 * float(gram.diagonal().mean())
    system = (gram + lam * (Dm.T @ Dm)).tocsc()
    solve = scipy.sparse.linalg.factorized(system)
    rhs = A.T @ (weights[:, None] * values)
    table = np.stack([solve(np.ascontiguousarray(rhs[:, o])) for o in range(2)], axis=1)
    return table.reshape(ny, nx, 2), unsupported.reshape(ny, nx)


def _membrane(nx: int, ny: int) -> scipy.sparse.csr_matrix:
    """First differences between lattice neighbours of an ny × nx table."""
    ids = np.arange(nx * ny).reshape(ny, nx)
    pairs = np.concatenate(
        [
            np.stack([ids[:, :-1].ravel(), ids[:, 1:].ravel()], 1),
            np.stack([ids[:-1, :].ravel(), ids[1:, :].ravel()], 1),
        ]
    )
    m = pairs.shape[0]
    return scipy.sparse.csr_matrix(
        (
            np.concatenate([np.ones(m), -np.ones(m)]),
            (np.concatenate([np.arange(m), np.arange(m)]), pairs.T.ravel()),
        ),
        shape=(m, nx * ny),
    )


def _interpolating_table(
    lattice: Lattice, rows: NDArray[np.int64], cols: NDArray[np.int64], values: FloatArray
) -> tuple[FloatArray, BoolArray]:
    """The k = 1 spline: every coarse node is a plate node, so the penalised least
    squares interpolates the measured nodes (its λ → 0 limit, 1e−9 relative from the
    general solve) and the membrane gives the unmeasured ones the harmonic mean of
    their neighbours: one small solve over the unmeasured nodes only."""
    table = np.zeros((lattice.rows, lattice.cols, 2))
    measured = np.zeros((lattice.rows, lattice.cols), dtype=bool)
    table[rows, cols] = values
    measured[rows, cols] = True
    if not measured.all():
        for o in range(2):
            table[..., o] = harmonic_fill(table[..., o], measured)
    return table, ~measured


def build_residual_table(
    lattice: Lattice,
    valid: BoolArray,
    residuals: FloatArray,
    weights: FloatArray,
    k: int,
    mode: str,
) -> ResidualTable:
    """Residual table at step k; ``residuals`` (rows, cols, 2), NaN at missing nodes."""
    rows, cols = np.nonzero(valid)
    lsq, unsupported = lsq_bilinear_spline(lattice, k, rows, cols, residuals[valid], weights[valid])
    idx_x = coarse_indices(lattice.cols, k)
    idx_y = coarse_indices(lattice.rows, k)
    iy, ix = idx_y.astype(np.int64), idx_x.astype(np.int64)
    if mode == "lsq":
        return ResidualTable(k, idx_x, idx_y, lsq, unsupported)
    if mode != "nodes":
        raise ParameterError(
            f"residual_values must be 'nodes' or 'lsq', got {mode!r}", "residual_values"
        )
    at_nodes = residuals[np.ix_(iy, ix)]
    missing = ~valid[np.ix_(iy, ix)]
    values = np.where(missing[..., None], lsq, at_nodes)
    return ResidualTable(k, idx_x, idx_y, values, missing)


# --------------------------------------------------------------------------- patch tables


def _power_vandermonde() -> FloatArray:
    """Inverse of the 4 × 4 Vandermonde matrix at s = 0, 1/3, 2/3, 1."""
    s = np.linspace(0.0, 1.0, 4)
    vander: FloatArray = s[:, None] ** np.arange(4.0)[None, :]
    return np.asarray(np.linalg.inv(vander), dtype=np.float64)


@dataclass(frozen=True, eq=False)
class PatchTable:
    """A residual map that is one bicubic polynomial per cell of the ideal lattice.

    ``coef`` (ny − 1, nx − 1, 32): per cell (i, j) and output o, the coefficients
    ``coef[i, j, 16 o + a + 4 b]`` of ``s^a t^b`` in the cell's local coordinates;
    cell edges at lattice indices ``idx_x``, ``idx_y`` (every ``step``-th node).
    ``smoothing`` records how a spline table was made (λ and GCV per output).
    """

    step: int
    idx_x: FloatArray
    idx_y: FloatArray
    coef: FloatArray
    smoothing: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        for name in ("idx_x", "idx_y", "coef"):
            arr = np.ascontiguousarray(getattr(self, name), dtype=np.float64)
            freeze(arr)
            object.__setattr__(self, name, arr)

    @classmethod
    def of_bilinear(cls, table: ResidualTable) -> PatchTable:
        """The same map as a bilinear table, as patches (a + b s + c t + d s t)."""
        v = table.values
        p00, p10, p01, p11 = v[:-1, :-1], v[:-1, 1:], v[1:, :-1], v[1:, 1:]
        coef = np.zeros((*p00.shape[:2], 32))
        for o in range(2):
            coef[..., 16 * o + 0] = p00[..., o]
            coef[..., 16 * o + 1] = p10[..., o] - p00[..., o]
            coef[..., 16 * o + 4] = p01[..., o] - p00[..., o]
            coef[..., 16 * o + 5] = p11[..., o] - p10[..., o] - p01[..., o] + p00[..., o]
        return cls(table.step, table.idx_x, table.idx_y, coef)

    def add_to(self, lattice: Lattice, pts: FloatArray, out: FloatArray) -> None:
        """out += T(pts) for (N, 2) ideal-plane positions."""
        kernel_calls.patch_add(pts, self, lattice, out)

    def to_dict(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "idx_x": self.idx_x.tolist(),
            "idx_y": self.idx_y.tolist(),
            "coef": self.coef.tolist(),
            "smoothing": self.smoothing,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PatchTable:
        return cls(
            int(d["step"]),
            np.array(d["idx_x"], dtype=np.float64),
            np.array(d["idx_y"], dtype=np.float64),
            np.array(d["coef"], dtype=np.float64),
            d.get("smoothing"),
        )


def _bound_terms(
    patches: PatchTable, lattice: Lattice
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """|c_αβ| per cell and output (…, output, β, α), the powers α and β broadcast to it,
    and the cells' widths in x and y (mm, broadcast to (cell row, cell col, output))."""
    c = np.abs(patches.coef.reshape(*patches.coef.shape[:2], 2, 4, 4))
    p = np.arange(4.0)
    alpha, beta = p[None, None, None, None, :], p[None, None, None, :, None]
    width_x = np.diff(patches.idx_x)[None, :, None] * lattice.step_x
    width_y = np.diff(patches.idx_y)[:, None, None] * lattice.step_y
    return c, alpha, beta, width_x, width_y


def contraction_bound(patches: PatchTable, lattice: Lattice) -> float:
    """An upper bound of ‖T′‖ (the Jacobian's Frobenius norm, mm/mm) of a patch table
    over its cells: per cell and output, |∂/∂s| ≤ Σ α|c_αβ| and |∂/∂t| ≤ Σ β|c_αβ| on
    [0, 1]², scaled by the cell's width. The forward fixed point is a contraction
    with this rate, which bounds its error by its last step (see
    ``pointkernels.patch_fixed_point``)."""
    c, a, b, wx, wy = _bound_terms(patches, lattice)
    d_s = (c * a).sum(axis=(3, 4)) / wx
    d_t = (c * b).sum(axis=(3, 4)) / wy
    norm = np.sqrt((d_s**2 + d_t**2).sum(axis=2))
    return float(norm.max()) if norm.size else 0.0


def curvature_bound(patches: PatchTable, lattice: Lattice) -> float:
    """An upper bound of ‖T″‖ (the second derivatives' Frobenius norm, 1/mm) of a patch
    table over its cells: |∂²/∂s²| ≤ Σ α(α−1)|c_αβ|, |∂²/∂s∂t| ≤ Σ αβ|c_αβ|,
    |∂²/∂t²| ≤ Σ β(β−1)|c_αβ| on [0, 1]², scaled by the cell's widths. With it a Newton
    step's error has an a-priori bound (see ``pointkernels.patch_fixed_point``)."""
    c, a, b, wx, wy = _bound_terms(patches, lattice)
    ss = (c * a * (a - 1)).sum(axis=(3, 4)) / wx**2
    st = (c * a * b).sum(axis=(3, 4)) / (wx * wy)
    tt = (c * b * (b - 1)).sum(axis=(3, 4)) / wy**2
    norm = np.sqrt((ss**2 + 2 * st**2 + tt**2).sum(axis=2))
    return float(norm.max()) if norm.size else 0.0


#: Smoothing parameters tried by generalised cross-validation (log-spaced).
GCV_LAMBDAS = np.logspace(-4.0, 8.0, 49)
CG_TOL, CG_MAXIT = 1e-12, 200
#: Share of missing nodes up to which GCV's residual sum takes the missing nodes' part
#: off the whole lattice's (Parseval) instead of fitting the lattice for every λ.
FEW_MISSING = 0.05
#: Smallest squared pivot of the few-missing-nodes system (relative to its unit
#: diagonal) below which conjugate gradients solve instead.
FEW_MISSING_MIN_PIVOT2 = 1e-10
#: A plate read once: the residuals' white-noise variance is read off the upper
#: :data:`SPECTRAL_SHARE` of the smoother's spectrum (by penalty) on lattices of at least
#: :data:`SPECTRAL_MIN_NODES` measured nodes; on smaller ones too few coefficients are left
#: for a stable figure and GCV chooses λ.
SPECTRAL_SHARE = 0.75
SPECTRAL_MIN_NODES = 64
#: χ²₁ quantile (99 %) above which a coefficient is taken for structure, not noise, and
#: E[χ²₁ | χ²₁ < T] (= P(χ²₃ < T) / P(χ²₁ < T)), the truncated mean's bias.
_TRUNCATE = float(scipy.stats.chi2.ppf(0.99, 1))
_TRUNCATED_MEAN = float(scipy.stats.chi2.cdf(_TRUNCATE, 3) / 0.99)
_CHI2_MEDIAN = float(scipy.stats.chi2.ppf(0.5, 1))
#: Residual sums of squares and effective degrees of freedom for every λ, and the number
#: of measured nodes (:meth:`GridSmoother._rss_edf`).
RssEdf = tuple[FloatArray, FloatArray, int]


def _difference_eig(n: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """DᵀD, D the second-difference matrix of n nodes, with its eigenvalues and vectors."""
    D = np.diff(np.eye(n), 2, axis=0)
    P = D.T @ D
    w, V = np.linalg.eigh(P)
    return P, np.clip(w, 0.0, None), V


class GridSmoother:
    """Whittaker smoothing on a rows × cols lattice, the discrete smoothing spline.

    Minimises Σ_measured (y − z)² + λ (‖D_rows z‖² + ‖D_cols z‖²) over node values z,
    D the second differences along each axis; the penalty's null space is the
    bilinear functions. On a complete lattice the smoother is diagonal in the tensor
    eigenbasis of the two difference matrices, so every λ costs two small products
    and GCV(λ) = n RSS / (n − tr H)² is exact. With missing nodes the system is
    solved by conjugate gradients preconditioned with the complete-lattice smoother
    (a few steps: the two differ only at the missing nodes), and GCV is taken on the
    lattice filled with the solution, tr H scaled by the share of measured nodes.
    """

    def __init__(self, rows: int, cols: int) -> None:
        self.Py, self.wy, self.Vy = _difference_eig(rows)
        self.Px, self.wx, self.Vx = _difference_eig(cols)
        self.penalty = self.wy[:, None] + self.wx[None, :]
        # Every GCV λ's gains and their sum (the effective degrees of freedom on the
        # whole lattice), made once per shape: every smoothing reads them.
        self._gcv_gains = 1.0 / (1.0 + GCV_LAMBDAS[:, None, None] * self.penalty[None])
        self._gcv_edf = self._gcv_gains.sum(axis=(1, 2))

    def _gain(self, lam: float) -> FloatArray:
        return 1.0 / (1.0 + lam * self.penalty)

    def variance_factor(self, lam: float) -> FloatArray:
        """(rows, cols) diag(S Sᵀ) of the smoother S at λ on the complete lattice: the
        share of the node values' noise variance a smoothed value keeps."""
        return np.asarray((self.Vy**2) @ (self._gain(lam) ** 2) @ (self.Vx**2).T)

    def _apply(self, y: FloatArray, lam: float) -> FloatArray:
        return self.Vy @ (self._gain(lam) * (self.Vy.T @ y @ self.Vx)) @ self.Vx.T

    def _solve(self, y: FloatArray, valid: BoolArray, lam: float) -> FloatArray:
        """The smoothed node values z at every node (measured or not)."""
        b = np.where(valid, y, 0.0)
        z = self._apply(b, lam)
        if valid.all():
            return z
        if valid.size - int(valid.sum()) <= FEW_MISSING * valid.size:
            exact = self._solve_few_missing(z, valid, lam)
            if exact is not None:
                return exact
        w = valid.astype(np.float64)

        def matvec(v: FloatArray) -> FloatArray:
            return w * v + lam * (self.Py @ v + v @ self.Px)

        r = b - matvec(z)
        pre = self._apply(r, lam)
        p = pre
        rz = float(np.sum(r * pre))
        limit = CG_TOL * max(float(np.linalg.norm(b)), 1e-300)
        for _ in range(CG_MAXIT):
            if float(np.linalg.norm(r)) <= limit:
                break
            ap = matvec(p)
            alpha = rz / float(np.sum(p * ap))
            z = z + alpha * p
            r = r - alpha * ap
            pre = self._apply(r, lam)
            rz_new = float(np.sum(r * pre))
            p = pre + (rz_new / rz) * p
            rz = rz_new
        return z

    def _node_basis(self, i: NDArray[np.intp], j: NDArray[np.intp]) -> FloatArray:
        """(k, rows·cols) the tensor eigenvectors' values at the nodes (i, j): row k is
        e_kᵀ V, V the (flattened) eigenbasis."""
        return (self.Vy[i][:, :, None] * self.Vx[j][:, None, :]).reshape(i.size, -1)

    def _solve_few_missing(self, z0: FloatArray, valid: BoolArray, lam: float) -> FloatArray | None:
        """The smoothed values with a few nodes missing, exactly: the system is
        (A − E Eᵀ) z = b, A = I + λP the complete lattice's (diagonal in the eigenbasis)
        and E the missing nodes' columns, so z = A⁻¹(b + E z_E) with
        (I − Eᵀ A⁻¹ E) z_E = (A⁻¹ b)_E — a k × k system for k missing nodes instead of
        conjugate gradients (each of whose steps costs an application of A⁻¹).
        ``z0`` = A⁻¹ b. None if the k × k system is singular (the measured nodes do not
        determine a plane)."""
        i, j = np.nonzero(~valid)
        basis = self._node_basis(i, j)
        gain = self._gain(lam).ravel()
        inner = np.eye(i.size) - (basis * gain) @ basis.T
        factor = dense.cholesky(inner, min_pivot2=FEW_MISSING_MIN_PIVOT2)
        if factor is None:
            return None
        missing = dense.cho_solve(factor, z0[i, j])
        coeffs = (gain * (missing @ basis)).reshape(z0.shape)
        return z0 + self.Vy @ coeffs @ self.Vx.T

    def _rss_edf(self, y: FloatArray, valid: BoolArray) -> tuple[FloatArray, FloatArray, int]:
        """Residual sum of squares over the measured nodes and effective degrees of
        freedom for every λ of :data:`GCV_LAMBDAS`, and the number of measured nodes.

        Missing nodes are filled first by the membrane (the harmonic mean of their
        neighbours, independent of λ), which keeps every λ one product in the
        eigenbasis; tr H is scaled by the share of measured nodes.
        """
        coeffs = self.Vy.T @ y @ self.Vx
        n = int(valid.sum())
        gains = self._gcv_gains  # (L, r, c)
        rss = np.sum(((1.0 - gains) * coeffs) ** 2, axis=(1, 2))  # every node (Parseval)
        missing = valid.size - n
        if 0 < missing <= FEW_MISSING * valid.size:
            # Less the few missing nodes' share: the fit at those nodes only, not on
            # the whole lattice for every λ (the sums agree to ~1e-14 relative where GCV
            # chooses, ~1e-12 near interpolation).
            i, j = np.nonzero(~valid)
            basis = self._node_basis(i, j)  # (k, r·c): the missing nodes' eigenvectors
            fitted = (basis * coeffs.ravel()) @ gains.reshape(gains.shape[0], -1).T  # (k, L)
            rss = rss - np.sum((y[i, j][:, None] - fitted) ** 2, axis=0)
        elif missing:
            fitted = self.Vy @ (gains * coeffs) @ self.Vx.T  # every λ at once
            rss = np.sum(np.where(valid, y - fitted, 0.0) ** 2, axis=(1, 2))
        return rss, self._gcv_edf * (n / valid.size), n

    def _gcv_lambda(
        self, y: FloatArray, valid: BoolArray, sums: RssEdf | None = None
    ) -> tuple[float, float, float]:
        """(λ, GCV, effective degrees of freedom) minimising GCV over the measured nodes
        (``sums``: :meth:`_rss_edf` of ``y``, where already made)."""
        rss, edf, n = self._rss_edf(y, valid) if sums is None else sums
        # An interpolating λ (edf → n) has GCV → 0/0: never a choice.
        with np.errstate(divide="ignore", invalid="ignore"):
            scores = np.where(n - edf >= 1.0, n * rss / (n - edf) ** 2, np.inf)
        k = int(np.argmin(scores))
        best = (float(GCV_LAMBDAS[k]), float(scores[k]), float(edf[k]))
        if not np.isfinite(best[1]):  # too few nodes for any λ to leave a residual
            lam = float(GCV_LAMBDAS[-1])
            best = (lam, np.inf, float(self._gain(lam).sum()) * n / valid.size)
        return best

    def _ubre_lambda(
        self, y: FloatArray, valid: BoolArray, noise_var: float, sums: RssEdf | None = None
    ) -> tuple[float, float, float]:
        """(λ, risk, effective degrees of freedom) minimising the unbiased risk
        estimate RSS/n − σ² + 2σ² tr H / n (Mallows' C_L) for a known noise σ².

        With the noise known from the plate's repetitions this is the better rule:
        GCV estimates σ² from the residuals themselves and so smooths away real
        structure near the lattice's resolution as if it were noise.
        """
        rss, edf, n = self._rss_edf(y, valid) if sums is None else sums
        risk = rss / n - noise_var + 2.0 * noise_var * edf / n
        k = int(np.argmin(risk))
        return float(GCV_LAMBDAS[k]), float(risk[k]), float(edf[k])

    def spectral_noise(self, filled: FloatArray, valid: BoolArray) -> float | None:
        """White-noise variance of the node values, read off their spectrum; None on a
        lattice of fewer than :data:`SPECTRAL_MIN_NODES` measured nodes.

        In the smoother's orthonormal eigenbasis white noise gives every coefficient the
        same variance σ², while a distortion, however rough, puts its power into a few:
        the coefficients of the upper :data:`SPECTRAL_SHARE` of the penalty (the low end
        holds the smooth part) are averaged in their square, those above the 99 % point
        of σ²χ²₁ left out and σ² re-estimated until it settles (a median start; the
        truncation's bias divided out). GCV's own estimate of σ² takes every rough
        component for noise: ripples 2.5 plate steps long, 2 µm, on a film scanner read
        once were smoothed away (true error 1.84 µm against 1.29 with this figure on
        25 × 25 nodes). Missing nodes, filled by the membrane, carry no noise: the figure
        is scaled by the share of measured nodes.
        """
        n = int(valid.sum())
        if n < SPECTRAL_MIN_NODES:
            return None
        upper = self.penalty >= np.quantile(self.penalty, 1.0 - SPECTRAL_SHARE)
        c2 = (self.Vy.T @ filled @ self.Vx)[upper] ** 2
        var = float(np.median(c2)) / _CHI2_MEDIAN
        for _ in range(20):
            kept = c2[c2 < _TRUNCATE * var]
            new = float(kept.mean()) / _TRUNCATED_MEAN if kept.size else var
            if abs(new - var) <= 1e-6 * var:
                break
            var = new
        return new * valid.size / n if new > 0 else None

    def smooth(
        self,
        y: FloatArray,
        valid: BoolArray,
        noise_var: float | None = None,
        *,
        spectral: bool = False,
    ) -> tuple[FloatArray, dict[str, Any]]:
        """Smoothed node values of one output (rows, cols), and the chosen smoothing:
        λ by the unbiased risk estimate where the node values' noise variance is known
        (``noise_var``, from the repetitions) or, with ``spectral`` (a residual map),
        can be read off the residuals' spectrum (:meth:`spectral_noise`); by GCV
        otherwise."""
        filled = y if valid.all() else harmonic_fill(y, valid)
        sums = self._rss_edf(filled, valid)  # both rules' residual sums, made once
        source = "repetitions"
        if noise_var is None and spectral:
            _, score, edf = self._gcv_lambda(filled, valid, sums)
            n = sums[2]
            read_off = self.spectral_noise(filled, valid)
            # GCV's λ is the risk estimate's at the noise its residuals imply; the
            # spectrum's figure is taken where it is the smaller: a rough distortion
            # GCV counted as noise. Where the distortion is not sparse in the spectrum
            # either (ripples on a 9 × 9 plate) the spectrum says more, and GCV stands.
            if read_off is not None and read_off < score * (n - edf) / n:
                noise_var, source = read_off, "spectrum"
        info: dict[str, Any]
        if noise_var is not None and noise_var > 0 and valid.sum() >= 4:
            lam, score, edf = self._ubre_lambda(filled, valid, noise_var, sums)
            info = {
                "lambda": lam,
                "rule": "risk",
                "risk": score,
                "edf": edf,
                "noise_var": noise_var,
                "noise_from": source,
            }
        else:
            lam, score, edf = self._gcv_lambda(filled, valid, sums)
            info = {"lambda": lam, "rule": "gcv", "gcv": score, "edf": edf}
        return self._solve(y, valid, lam), info


@lru_cache(maxsize=32)
def _laplacian(rows: int, cols: int) -> scipy.sparse.csr_matrix:
    """The membrane's graph Laplacian of a rows × cols lattice (cached per shape)."""
    m = _membrane(cols, rows)
    return (m.T @ m).tocsr()


def harmonic_fill(y: FloatArray, valid: BoolArray) -> FloatArray:
    """(rows, cols) values with the missing nodes given the membrane's harmonic values."""
    rows, cols = y.shape
    flat = np.where(valid, y, 0.0).ravel()
    out, known, coupling, lu = _fill_system(rows, cols, np.asarray(valid, dtype=bool).tobytes())
    flat[out] = lu.solve(-(coupling @ flat[known]))
    return flat.reshape(rows, cols)


@lru_cache(maxsize=32)
def _fill_system(
    rows: int, cols: int, valid: bytes
) -> tuple[NDArray[np.intp], NDArray[np.intp], scipy.sparse.csr_matrix, Any]:
    """The membrane's equations for the missing nodes of one hole pattern (``valid``:
    the mask's bytes): missing and known node indices, the coupling to the known nodes
    and the factorised system (cached: a fit fills the same holes in several fields)."""
    mask = np.frombuffer(valid, dtype=bool)
    out, known = np.flatnonzero(~mask), np.flatnonzero(mask)
    lap = _laplacian(rows, cols)[out]
    return out, known, lap[:, known].tocsr(), scipy.sparse.linalg.splu(lap[:, out].tocsc())


@lru_cache(maxsize=32)
def grid_smoother(rows: int, cols: int) -> GridSmoother:
    """The smoother of a lattice shape (its eigenbases), made once per shape."""
    return GridSmoother(rows, cols)


def spline_table(
    lattice: Lattice,
    valid: BoolArray,
    residuals: FloatArray,
    noise_var: FloatArray | None = None,
    *,
    on_base_image: bool = False,
) -> PatchTable:
    """Smoothing-spline residual map: node values smoothed with λ chosen per output
    (by the unbiased risk estimate where ``noise_var``, the (2,) noise variance of the
    residuals, is known from the repetitions, or where the residuals' spectrum shows less
    noise than GCV's residuals imply; by GCV otherwise), then interpolated between nodes
    by the bicubic (not-a-knot) spline.

    ``residuals`` (rows, cols, 2), NaN at missing nodes. ``on_base_image``: the map of
    a forward x = b + S(b), a function of the base map's image b — through the smoothed
    value z_j at b = x_j − z_j, where the node's image lies (:func:`on_base_image`) —
    instead of the ideal position x.
    """
    rows, cols = lattice.rows, lattice.cols
    smoother = grid_smoother(rows, cols)
    smoothed = np.empty((rows, cols, 2))
    info = {}
    for o, name in enumerate(("x", "y")):
        var = None if noise_var is None else float(noise_var[o])
        smoothed[..., o], info[name] = smoother.smooth(residuals[..., o], valid, var, spectral=True)
    if on_base_image:
        return base_image_table(lattice, smoothed, info)
    return PatchTable(1, coarse_indices(cols, 1), coarse_indices(rows, 1), _bicubic(smoothed), info)


#: Corrections of the lattice values of a base-image table: each shrinks the error by
#: the map's slope times its size (~1e-6 on a plate), so two or three reach rounding.
BASE_IMAGE_STEPS = 8


def base_image_table(lattice: Lattice, z: FloatArray, info: dict[str, Any]) -> PatchTable:
    """The bicubic table S through (p_j, z_j), p_j = x_j − z_j, at every lattice node j:
    then x = b + S(b) sends the base image p_j of node j to x_j exactly, in one
    evaluation, where a table on the ideal lattice, x = b + D(x), is a fixed point.

    S is the bicubic spline of lattice values T with S(p_j) = z_j, found by correcting
    T by the misfit z − S(p) until it is at rounding level (p_j is within the map's size,
    µm, of x_j: each correction leaves its slope times that)."""
    rows, cols = lattice.rows, lattice.cols
    idx_x, idx_y = coarse_indices(cols, 1), coarse_indices(rows, 1)
    sites = np.ascontiguousarray((lattice.nodes() - z).reshape(-1, 2))
    target = z.reshape(-1, 2)
    values = z.copy()
    # 1e-13 mm: 200× below the forward's fixed-point tolerance on a plate.
    limit = 1e-13 * (1.0 + float(np.max(np.abs(z))))
    table = PatchTable(1, idx_x, idx_y, _bicubic(values), info)
    for _ in range(BASE_IMAGE_STEPS):
        at = np.zeros_like(sites)
        table.add_to(lattice, sites, at)
        misfit = target - at
        if float(np.max(np.abs(misfit))) <= limit:
            break
        values = values + misfit.reshape(z.shape)
        table = PatchTable(1, idx_x, idx_y, _bicubic(values), info)
    return table


def _bicubic(values: FloatArray) -> FloatArray:
    """Per-cell power coefficients of the bicubic interpolating spline of node values.

    The tensor-product interpolant is linear in the values and separable, so each
    output's coefficients are A_y V A_xᵀ with the per-axis matrices of
    :func:`_cell_power_map` (made once per lattice size): the same spline as FITPACK's
    RectBivariateSpline with s = 0, in two small matrix products.
    """
    rows, cols = values.shape[:2]
    ay, ax = _cell_power_map(rows), _cell_power_map(cols)
    coef = np.empty((rows - 1, cols - 1, 32))
    for o in range(2):
        c = (ay @ values[..., o] @ ax.T).reshape(rows - 1, 4, cols - 1, 4)
        coef[..., 16 * o : 16 * (o + 1)] = c.transpose(0, 2, 1, 3).reshape(rows - 1, cols - 1, 16)
    return coef


@lru_cache(maxsize=64)
def _cell_power_map(n: int) -> FloatArray:
    """(4(n − 1), n): node values ↦ each cell's power coefficients (1, s, s², s³) of the
    1-D interpolating spline through them (FITPACK's s = 0 spline of degree min(3, n − 1),
    knots at the nodes with not-a-knot ends, as RectBivariateSpline places them).

    Column p is the spline through the p-th unit vector, sampled at 4 points a cell
    and mapped to power coefficients (within a cell the spline is one cubic: its knots
    are nodes, so 4 samples determine it)."""
    x = np.arange(n, dtype=float)
    at = (x[:-1, None] + np.linspace(0.0, 1.0, 4)[None, :]).ravel()
    unit = np.eye(n)
    samples = np.stack(
        [
            scipy.interpolate.InterpolatedUnivariateSpline(x, unit[p], k=min(3, n - 1))(at)
            for p in range(n)
        ],
        axis=1,
    )  # (4(n − 1), n): [cell i, sample t] × node p
    vinv = _power_vandermonde()
    out = np.einsum("at,itp->iap", vinv, samples.reshape(n - 1, 4, n)).reshape(4 * (n - 1), n)
    freeze(out)
    return out


def between_node_error2(table: ResidualTable) -> FloatArray:
    """(rows, cols, 2) mean squared error between the nodes of a bilinear table through
    every node (step 1), estimated a posteriori as the mean square over each cell of its
    difference from the bicubic spline through the same node values — exact to leading
    order for a field the lattice resolves (the bicubic's own error is of higher order);
    each node gets the mean of its cells. (Held-out nodes judge such a map across a gap
    of two steps, where it is used across one.)"""
    return _cells_against_bicubic(table.values, PatchTable.of_bilinear(table).coef)


def interpolant_error2(table: PatchTable, lattice: Lattice) -> FloatArray:
    """(rows, cols, 2) mean squared error between the nodes of an interpolating patch
    table at every node (the thin-plate spline), estimated as its mean square difference
    over each cell from the bicubic spline through the same node values: two
    interpolants of the same values differ by about what either misses (a field the
    lattice resolves: both little; structure near two steps: both much, differently)."""
    nodes = np.ascontiguousarray(lattice.nodes().reshape(-1, 2))
    values = np.zeros_like(nodes)
    table.add_to(lattice, nodes, values)
    return _cells_against_bicubic(values.reshape(lattice.rows, lattice.cols, 2), table.coef)


def _cells_against_bicubic(values: FloatArray, coef: FloatArray) -> FloatArray:
    """(rows, cols, 2) per node the mean over its cells of the mean square difference of
    the patches ``coef`` from the bicubic spline through the node ``values``."""
    diff = _bicubic(values) - coef  # (ny-1, nx-1, 32)
    gram = _cell_gram()
    cells = np.stack(
        [
            np.einsum(
                "ijk,kl,ijl->ij",
                diff[..., 16 * o : 16 * o + 16],
                gram,
                diff[..., 16 * o : 16 * o + 16],
            )
            for o in range(2)
        ],
        axis=-1,
    )
    rows, cols = values.shape[:2]
    total = np.zeros((rows, cols, 2))
    count = np.zeros((rows, cols, 1))
    for di in (0, 1):
        for dj in (0, 1):
            total[di : di + rows - 1, dj : dj + cols - 1] += cells
            count[di : di + rows - 1, dj : dj + cols - 1] += 1
    return total / count


@lru_cache(maxsize=1)
def _cell_gram() -> FloatArray:
    """(16, 16) ∫∫ over [0, 1]² of s^(a+a′) t^(b+b′), indexed a + 4b as the patches."""
    p = np.arange(4.0)
    a, b = np.meshgrid(p, p, indexing="xy")  # a[b, a] = a: index a + 4 b when raveled
    a, b = a.ravel(), b.ravel()
    return np.asarray(1.0 / ((a[:, None] + a[None, :] + 1.0) * (b[:, None] + b[None, :] + 1.0)))
