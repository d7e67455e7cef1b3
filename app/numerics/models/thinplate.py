"""The thin-plate spline as a residual map, tabulated as bicubic patches.

A thin-plate spline through scattered residuals z_j at sites p_j minimises the bending
energy ∫ z_xx² + 2 z_xy² + z_yy² among all interpolants: isotropic, with no preferred
axis, and between the nodes of a noisy residual field smoother than the bicubic spline
through the same values (on a plate read once whose distortion varies over about one
plate step, 1.15 against 1.38 µm true error with the same values). It is evaluated once,
with its slopes and cross derivative, at every lattice node and stored as the bicubic
Hermite patches of a :class:`.residual.PatchTable`: the same table, kernels and exported
format as the smoothing spline's, so a transform costs what a spline map costs.

The smoothing thin-plate spline (``tps-smooth``) minimises Σ (z_j − s(p_j))² plus λ
times that energy: it solves [[Φ + λI, P], [Pᵀ, 0]] (scipy's ``RBFInterpolator`` with
``smoothing=λ``), λ per output by the unbiased risk estimate where the repetitions give
the residuals' noise, by generalised cross-validation otherwise, both over the
eigenvalues of Φ on the complement of the affine part (Wahba's form, one symmetric
eigendecomposition for every λ). On a plate read once whose distortion varies over a
few steps the interpolating spline carries every node's noise (17 × 17 nodes, 1 µm:
1.09 µm true error against 0.76 smoothed).

Its solve is dense, (n + 3)², so plates of more than :data:`MAX_NODES` nodes are refused.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from ..errors import EstimationError
from ..lattice import Lattice
from .base import FloatArray
from .residual import PatchTable, coarse_indices

#: Largest plate a thin-plate map is fitted on: the dense solve takes ~0.03 s at 975
#: nodes and grows as n³ (so does the cross-validation's inverse of the system).
MAX_NODES = 1200

#: Largest plate a smoothing thin-plate map is fitted on: an eigendecomposition of its
#: system a fit, refitted in each of the cross-validation's folds — a calibration of 1,200
#: nodes took 15–24 s, of 600 about 2 s.
MAX_SMOOTH_NODES = 600

#: Smallest pivot of the sites' affine design [1, x, y] (relative to its largest) below
#: which they lie on one line and the smoothing spline's affine part is not determined.
AFFINE_RCOND = 1e-10

#: How a thin-plate table is marked in its ``smoothing`` record (and so in the export).
TPS_LABEL = "thin-plate spline"
SMOOTH_TPS_LABEL = "thin-plate smoothing spline"
#: Smoothing parameters tried, relative to the largest eigenvalue of the bending
#: system: from practically interpolating to practically the affine part alone.
RELATIVE_LAMBDAS = np.logspace(-12.0, 2.0, 57)

#: The 1-D cubic Hermite basis: coefficients of s⁰…s³ from (f(0), f(1), f′(0), f′(1)).
_HERMITE = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [-3.0, 3.0, -2.0, -1.0], [2.0, -2.0, 1.0, 1.0]]
)


def check_size(n: int, smooth: bool = False) -> None:
    if n > MAX_NODES:
        raise EstimationError(
            f"a thin-plate residual map takes at most {MAX_NODES} nodes (its dense solve "
            f"grows as n³), the plate has {n}: use residual_interpolant 'spline'"
        )
    if smooth and n > MAX_SMOOTH_NODES:
        raise EstimationError(
            f"a smoothing thin-plate residual map takes at most {MAX_SMOOTH_NODES} nodes "
            "(its smoothing is chosen by an eigendecomposition, in every fold of its "
            f"cross-validation too, which grows as n³), the plate has {n}: use "
            "residual_interpolant 'spline'"
        )


def _phi(at: FloatArray, sites: FloatArray) -> FloatArray:
    """φ(r) = r² log r = ½ r² log r² between points and sites, (m, k); 0 at r = 0."""
    r2 = _squared_distances(at, sites)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = 0.5 * r2 * np.log(r2)
    out[r2 <= 0.0] = 0.0
    return out


def _squared_distances(at: FloatArray, sites: FloatArray) -> FloatArray:
    r2 = np.sum(at * at, axis=1)[:, None] + np.sum(sites * sites, axis=1)[None, :]
    r2 -= 2.0 * (at @ sites.T)
    np.maximum(r2, 0.0, out=r2)
    return r2


def _derivative_terms(
    at: FloatArray, sites: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """φ, ∂φ/∂x, ∂φ/∂y, ∂²φ/∂x∂y of φ(r) = r² log r between points and sites, (m, k).

    At r = 0 the value and slopes are 0 and the cross derivative 2 Δx Δy / r², bounded
    but without a limit, is taken as its mean over directions, 0."""
    dx = at[:, None, 0] - sites[None, :, 0]
    dy = at[:, None, 1] - sites[None, :, 1]
    r2 = dx * dx + dy * dy
    r2[r2 <= 0.0] = 1.0  # log 1 = 0, and Δx = Δy = 0 there: every term below vanishes
    log_r2 = np.log(r2)
    slope = log_r2 + 1.0
    return 0.5 * r2 * log_r2, dx * slope, dy * slope, 2.0 * dx * dy / r2


def _system(sites: FloatArray) -> FloatArray:
    """The interpolation system [[Φ, P], [Pᵀ, 0]], P = [1, x, y]: (k + 3)²."""
    k = sites.shape[0]
    system = np.zeros((k + 3, k + 3))
    system[:k, :k] = _phi(sites, sites)
    system[:k, k] = system[k, :k] = 1.0
    system[:k, k + 1 :] = sites
    system[k + 1 :, :k] = sites.T
    return system


def _solve(sites: FloatArray, values: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Weights (k, 2) and the affine part (3, 2) of the interpolating spline."""
    k = sites.shape[0]
    rhs = np.zeros((k + 3, values.shape[1]))
    rhs[:k] = values
    try:
        sol = np.asarray(np.linalg.solve(_system(sites), rhs), dtype=np.float64)
    except np.linalg.LinAlgError:
        sol = np.full_like(rhs, np.nan)
    if not np.isfinite(sol).all():
        raise _degenerate(k)
    return sol[:k], sol[k:]


@dataclass(frozen=True)
class _BendingBasis:
    """The smoothing spline's eigenbasis at k sites: ``affine`` (k, 3) orthonormal, the
    span of P = [1, x, y] = affine · ``r``; ``rough`` (k, k − 3) orthonormal, its
    complement rotated to diagonalise Φ there, with eigenvalues ``bending`` (≥ 0). The
    smoother at λ is A = affine affineᵀ + rough diag(d / (d + λ)) roughᵀ."""

    affine: FloatArray
    r: FloatArray
    rough: FloatArray
    bending: FloatArray
    phi: FloatArray


def _bending_basis(sites: FloatArray) -> _BendingBasis:
    k = sites.shape[0]
    q, r = np.linalg.qr(np.column_stack([np.ones(k), sites]), mode="complete")
    phi = _phi(sites, sites)
    # divide and conquer (LAPACK syevd): ~15 % under numpy's eigh on one thread here
    d, V = scipy.linalg.eigh(q[:, 3:].T @ phi @ q[:, 3:], driver="evd", check_finite=False)
    return _BendingBasis(q[:, :3], r[:3], q[:, 3:] @ V, np.clip(d, 0.0, None), phi)


def _smoothed_solve(
    basis: _BendingBasis, values: FloatArray, lambdas: tuple[float, float]
) -> tuple[FloatArray, FloatArray]:
    """Weights (k, 2) and the affine part (3, 2) of the smoothing spline (λ > 0 per
    output) from its eigenbasis: Pᵀw = 0 puts w = rough·a, and the rough rows of the
    system give a = diag(1 / (d + λ)) roughᵀ y; then P c = y − (Φ + λI) w."""
    k = values.shape[0]
    pivots = np.abs(np.diag(basis.r))
    if pivots.min() <= AFFINE_RCOND * pivots.max():  # sites on (or next to) one line
        raise _degenerate(k)
    weights = np.empty_like(values)
    affine = np.empty((3, values.shape[1]))
    for o, lam in enumerate(lambdas):
        a = (basis.rough.T @ values[:, o]) / (basis.bending + lam)
        w = basis.rough @ a
        rest = values[:, o] - basis.phi @ w - lam * w
        affine[:, o] = scipy.linalg.solve_triangular(
            basis.r, basis.affine.T @ rest, check_finite=False
        )
        weights[:, o] = w
    if not (np.isfinite(weights).all() and np.isfinite(affine).all()):
        raise _degenerate(k)
    return weights, affine


def kept_noise(lattice: Lattice, sites: FloatArray, lam: float) -> FloatArray:
    """(k,) the share of each site's white noise the smoothing spline at ``lam`` keeps
    there beyond its affine part: diag(A Aᵀ) less the affine projection's leverage (a
    base map under the spline has fitted that part already)."""
    centre, scale = _frame(lattice)
    basis = _bending_basis((sites - centre) / scale)
    gain = basis.bending / (basis.bending + lam) if lam > 0 else np.ones_like(basis.bending)
    return np.asarray((basis.rough**2) @ gain**2)


def choose_smoothing(
    sites: FloatArray,
    values: FloatArray,
    noise_var: FloatArray | None = None,
    spectral_var: tuple[float | None, float | None] = (None, None),
) -> dict[str, dict[str, Any]]:
    """λ per output of the smoothing spline through ``values`` (k, 2) at ``sites`` (k, 2,
    the spline's own coordinates), and how it was chosen.

    With Q₂ an orthonormal basis of the vectors orthogonal to P and Q₂ᵀΦQ₂ = V D Vᵀ, the
    residuals of the smoothing spline are y − ŷ = Q₂V diag(λ/(d + λ)) VᵀQ₂ᵀ y, so every
    λ's residual sum and trace of I − A cost a sum over the k − 3 eigenvalues. With the
    noise variance σ² known (``noise_var``, (2,)) λ minimises the unbiased risk estimate
    RSS/k − σ² + 2σ² tr A / k; otherwise GCV k·RSS / tr(I − A)² (whose limit as λ → 0
    stays finite: the smallest λ tried is practically the interpolating spline) — unless
    ``spectral_var``, the noise variance per output read off the residuals' spectrum on
    the lattice (:meth:`.residual.GridSmoother.spectral_noise`, a plate read once), is
    below the RSS / tr(I − A) GCV's λ implies: GCV took a rough distortion for noise
    (ripples 2.5 steps long on a film scanner, 24 × 24 read once: 1.84 µm true error
    against 1.33), and the risk estimate with the spectrum's noise decides, as for the
    smoothing spline."""
    return _choose(_bending_basis(sites), values, noise_var, spectral_var)


def _choose(
    basis: _BendingBasis,
    values: FloatArray,
    noise_var: FloatArray | None,
    spectral_var: tuple[float | None, float | None],
) -> dict[str, dict[str, Any]]:
    k = values.shape[0]
    z2 = (basis.rough.T @ values) ** 2  # (k − 3, 2)
    d = basis.bending
    lambdas = RELATIVE_LAMBDAS * (float(d.max()) if d.size and d.max() > 0 else 1.0)
    shrink = lambdas[:, None] / (d[None, :] + lambdas[:, None])  # (λ, k − 3)
    rss = (shrink**2) @ z2  # (λ, 2)
    trace = shrink.sum(axis=1)  # tr(I − A)
    with np.errstate(divide="ignore", invalid="ignore"):
        gcv = np.where(trace[:, None] > 0, k * rss / trace[:, None] ** 2, np.inf)
    out = {}
    for o, name in enumerate(("x", "y")):
        i = int(np.argmin(gcv[:, o]))
        chosen: dict[str, Any] = {
            "lambda": float(lambdas[i]),
            "rule": "gcv",
            "gcv": float(gcv[i, o]),
        }
        var, source, read_off = None, "repetitions", spectral_var[o]
        if noise_var is not None and noise_var[o] > 0:
            var = float(noise_var[o])
        elif read_off is not None and read_off < rss[i, o] / trace[i]:
            var, source = float(read_off), "spectrum"
        if var is not None:
            risk = rss[:, o] / k - var + 2.0 * var * (k - trace) / k
            i = int(np.argmin(risk))
            chosen = {
                "lambda": float(lambdas[i]),
                "rule": "risk",
                "risk": float(risk[i]),
                "noise_var": var,
                "noise_from": source,
            }
        out[name] = {**chosen, "edf": float(k - trace[i])}
    return out


def _degenerate(k: int) -> EstimationError:
    return EstimationError(
        f"the thin-plate residual map cannot be solved on these {k} nodes (all on one "
        "line, or two at the same place)"
    )


def held_out(
    lattice: Lattice, sites: FloatArray, values: FloatArray, folds: NDArray[np.int64]
) -> FloatArray:
    """(k, 2) residuals of ``values`` at each fold's ``sites`` predicted by the
    interpolating spline through the other folds, in closed form: with B the inverse of
    the interpolation system and y the values padded by the affine rows' zeros, a fold
    F's residuals are (B_FF)⁻¹ (B y)_F (Rippa's leave-one-out, by blocks) — one inverse
    for all folds."""
    check_size(sites.shape[0])
    centre, scale = _frame(lattice)
    k = sites.shape[0]
    try:
        inverse = np.linalg.inv(_system((sites - centre) / scale))
    except np.linalg.LinAlgError:
        raise _degenerate(k) from None
    if not np.isfinite(inverse).all():
        raise _degenerate(k)
    y = np.zeros((k + 3, values.shape[1]))
    y[:k] = values
    by = inverse @ y
    out = np.full_like(values, np.nan)
    for f in range(int(folds.max()) + 1):
        idx = np.flatnonzero(folds == f)
        try:
            out[idx] = np.linalg.solve(inverse[np.ix_(idx, idx)], by[idx])
        except np.linalg.LinAlgError:
            continue  # the others cannot predict this fold
    return out


def _frame(lattice: Lattice) -> tuple[FloatArray, float]:
    """Centre and half span of the plate: the spline's coordinates are (p − c) / s."""
    nodes = lattice.nodes().reshape(-1, 2)
    lo, hi = nodes.min(axis=0), nodes.max(axis=0)
    return 0.5 * (lo + hi), 0.5 * float((hi - lo).max()) or 1.0


#: A smoothing spline whose effective degrees of freedom are within this of its node
#: count passes through every node (GCV chose practically no smoothing).
INTERPOLATING_EDF = 0.5


def passes_every_node(table: PatchTable) -> bool:
    """A thin-plate table through every node: the interpolating spline, or a smoothing
    one whose λ left practically every degree of freedom (both outputs)."""
    info = table.smoothing or {}
    if info.get("interpolant") == TPS_LABEL:
        return True
    if info.get("interpolant") != SMOOTH_TPS_LABEL:
        return False
    nodes = float(info["nodes"])
    return all(float(info[o]["edf"]) >= nodes - INTERPOLATING_EDF for o in ("x", "y"))


def tps_table(
    lattice: Lattice,
    sites: FloatArray,
    values: FloatArray,
    *,
    smooth: bool = False,
    noise_var: FloatArray | None = None,
    spectral_var: tuple[float | None, float | None] = (None, None),
) -> PatchTable:
    """The thin-plate spline through ``values`` (k, 2) at ``sites`` (k, 2), ideal-plane
    mm — interpolating, or with ``smooth`` the smoothing spline (λ per output by
    :func:`choose_smoothing`, ``noise_var`` the values' (2,) noise variance where known)
    — as bicubic Hermite patches on ``lattice`` (every node: measured or not, the spline
    fills the holes) from its values, slopes and cross derivatives there.

    The spline is solved on coordinates centred on the plate and scaled by its half span
    (an interpolating spline does not depend on either; its system's conditioning does;
    λ is relative to that frame)."""
    check_size(sites.shape[0], smooth)
    nodes = lattice.nodes()
    rows, cols = nodes.shape[:2]
    centre, scale = _frame(lattice)
    info: dict[str, Any] = {"interpolant": TPS_LABEL, "nodes": int(sites.shape[0])}
    if smooth:
        basis = _bending_basis((sites - centre) / scale)
        chosen = _choose(basis, values, noise_var, spectral_var)
        info = {"interpolant": SMOOTH_TPS_LABEL, "nodes": int(sites.shape[0]), **chosen}
        lambdas = (chosen["x"]["lambda"], chosen["y"]["lambda"])
        weights, affine = _smoothed_solve(basis, values, lambdas)
    else:
        weights, affine = _solve((sites - centre) / scale, values)
    at = (nodes.reshape(-1, 2) - centre) / scale
    phi, phi_x, phi_y, phi_xy = _derivative_terms(at, (sites - centre) / scale)
    f = phi @ weights + affine[0] + at @ affine[1:]
    # Slopes per mm of the plate, then per cell (s, t ∈ [0, 1] across one step).
    fx = (phi_x @ weights + affine[1]) / scale
    fy = (phi_y @ weights + affine[2]) / scale
    fxy = (phi_xy @ weights) / scale**2
    hx, hy = float(lattice.step_x), float(lattice.step_y)
    grids = [a.reshape(rows, cols, 2) for a in (f, fx * hx, fy * hy, fxy * hx * hy)]
    return PatchTable(
        1,
        coarse_indices(cols, 1),
        coarse_indices(rows, 1),
        _hermite_patches(*grids),
        info,
    )


def _hermite_patches(f: FloatArray, fs: FloatArray, ft: FloatArray, fst: FloatArray) -> FloatArray:
    """(rows − 1, cols − 1, 32) power coefficients s^a t^b (index 16 o + a + 4 b) of the
    bicubic Hermite patch of each cell from its corners' values, s- and t-slopes and cross
    derivatives, (rows, cols, 2) each (s along the columns, t along the rows)."""
    rows, cols = f.shape[:2]
    # F[..., o, i, j]: i, j index (g(0), g(1), g′(0), g′(1)) along s and along t.
    F = np.zeros((rows - 1, cols - 1, 2, 4, 4))
    for g, (i, j) in ((f, (0, 0)), (fs, (2, 0)), (ft, (0, 2)), (fst, (2, 2))):
        F[..., i, j] = g[:-1, :-1]
        F[..., i + 1, j] = g[:-1, 1:]
        F[..., i, j + 1] = g[1:, :-1]
        F[..., i + 1, j + 1] = g[1:, 1:]
    C = _HERMITE @ F @ _HERMITE.T  # C[..., o, a, b]: the coefficient of s^a t^b
    return np.ascontiguousarray(np.swapaxes(C, -1, -2).reshape(rows - 1, cols - 1, 32))
