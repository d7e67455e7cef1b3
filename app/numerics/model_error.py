"""The model's own error."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray
from scipy.fft import dctn
from scipy.ndimage import uniform_filter
from scipy.optimize import brentq
from scipy.stats import chi2

from . import dense
from .bases import n_terms, vander2d
from .crossval import inverse_jacobian
from .errors import CalibrationError
from .lattice import Lattice, NodeData
from .models import CalibrationModel
from .models.combined import CombinedModel
from .models.grid import GridModel
from .models.radial import fit_lens_of
from .models.residual import (
    PatchTable,
    ResidualTable,
    between_node_error2,
    grid_smoother,
    interpolant_error2,
)
from .models.thinplate import MAX_NODES as TPS_MAX_NODES
from .models.thinplate import passes_every_node, tps_table
from .noise import lattice_smoothed
from .params import FitParams
from .poly import Window

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]


def radial_views(
    model: CalibrationModel,
    data: NodeData,
    params: FitParams,
    noise_x: FloatArray,
    noise_dev: FloatArray,
    repeated: bool,
) -> tuple[NestedView | None, NestedView | None]:
    """:func:`_nested_radial` of a radial calibration's forward and inverse maps, over
    each node's cell; an exact inverse takes the forward's through its slope."""
    U, X, w, rows, cols = data.flat()
    cells = cell_points(data.lattice, rows, cols)
    # The forward map's inputs about a node: the cell's device readings.
    images = model.inverse(cells.reshape(-1, 2)).points.reshape(cells.shape)
    images = np.where(np.isfinite(images), images, U[:, None, :])
    forward = _nested_radial(U, X, w, params, noise_x, images, repeated, "radial forward")
    if model.inverse_mode != "exact":
        inverse = _nested_radial(X, U, w, params, noise_dev, cells, repeated, "radial inverse")
        return forward, inverse
    if forward is None:
        return None, None
    # The exact inverse's misfit is the forward's m through its slope, −J⁻¹ m.
    slope = inverse_jacobian(model, U)
    with np.errstate(invalid="ignore"):
        error2 = np.einsum("nck,nk->nc", slope**2, forward.error2)
        at_nodes = -np.einsum("nck,nk->nc", slope, forward.at_nodes)
    ok = np.isfinite(error2).all(axis=1) & np.isfinite(at_nodes).all(axis=1)
    return forward, NestedView(
        np.where(ok[:, None], error2, 0.0), np.where(ok[:, None], at_nodes, 0.0)
    )


#: A polynomial calibration's model error is also measured against the polynomial this
#: many degrees higher (nested), where the plate supports it with room to spare.
NESTED_EXTRA_DEGREES = 2
NESTED_MAX_DEGREE = 7


def nested_excess(
    inputs: FloatArray, values: FloatArray, w: FloatArray, degree: int, noise: FloatArray
) -> FloatArray | None:
    """(2,) the squared model error of a polynomial calibration that a polynomial
    :data:`NESTED_EXTRA_DEGREES` higher sees: the mean square of their difference at
    the nodes less its noise, counted beyond its standard error; None where the plate
    does not support that degree (at most half its nodes in terms).

    The difference of two nested weighted least-squares fits of ``values`` is their
    projection onto the k extra terms: without a model error its sum of squares is
    σ²χ²_k, mean kσ²/n, standard error σ²√(2k)/n — against σ²√2/√n for the held-out
    residuals' mean square, whose noise fills all n nodes. A misfit below the noise of a
    node mean that the richer polynomial follows (a plane on a measuring table's 2 µm
    bowl, 0.58 µm noise of a node mean, 99 nodes) is thus resolved where the plate-wide
    excess is not; what the richer polynomial cannot follow either, the other views must.
    ``values`` are best the calibration's own residuals (the difference is the same, and
    the two sums of squares it is taken from are small: from one Gram matrix, no QR)."""
    n = inputs.shape[0]
    ref = min(degree + NESTED_EXTRA_DEGREES, NESTED_MAX_DEGREE)
    if ref <= degree or 2 * n_terms(ref) > n:
        return None
    s, t = Window.of(inputs).normalise(inputs)
    sw = np.sqrt(w)[:, None]
    design = vander2d(s, t, ref, "legendre") * sw
    gram = design.T @ design
    b = design.T @ (values * sw)
    p = n_terms(degree)  # graded order: the first p terms span the calibration's degree
    factor, own_factor = dense.cholesky(gram), dense.cholesky(gram[:p, :p])
    if factor is None or own_factor is None:
        return None
    richer = np.sum(b * dense.cho_solve(factor, b), axis=0)
    own = np.sum(b[:p] * dense.cho_solve(own_factor, b[:p]), axis=0)
    k = n_terms(ref) - p
    mean_sq = (richer - own) / n
    se = noise * math.sqrt(2.0 * k) / n
    return np.asarray(np.maximum(0.0, mean_sq - noise * k / n - se))


#: A radial calibration's model error is also measured against this many more radial
#: terms (r^(2n+2) … in the normalised radius), where the plate has room for them.
NESTED_RADIAL_TERMS = 4
#: ... where the richer fit keeps at least this many residuals per parameter.
NESTED_RADIAL_DOF = 2
#: Singular values of the whitened richer design below this share of the largest are
#: dropped (high radial powers on a coarse plate are nearly collinear).
NESTED_RCOND = 1e-10


@dataclass(frozen=True)
class NestedView:
    """A radial map's model error as more radial terms see it (:func:`_nested_radial`)."""

    error2: FloatArray  # (n, 2) squared model error, the mean over each node's cell
    at_nodes: FloatArray  # (n, 2) the richer fit's difference from the map at the nodes


def _nested_radial(
    inputs: FloatArray,
    outputs: FloatArray,
    w: FloatArray,
    params: FitParams,
    noise: FloatArray,
    around: FloatArray,
    repeated: bool,
    what: str,
) -> NestedView | None:
    """The squared model error of a radial map about each node as
    :data:`NESTED_RADIAL_TERMS` more radial terms see it; None where the plate leaves the
    richer fit fewer than :data:`NESTED_RADIAL_DOF` residuals per parameter, or the fit
    fails. ``repeated``: ``noise`` is the repetitions' (else it was read off the
    residuals and second differences, which the misfit itself inflates: the extra terms'
    energy is then judged by the noise the richer fit leaves, as a nested F test does —
    a 120° fisheye on 5 × 7 read once, 2.1–2.6 under-stated with the pooled noise).

    The fit's residuals, whitened by their noise ``noise`` (n, 2), are fitted again by
    the linearised model with the extra coefficients: the richer model's difference
    from the calibration. What the extra terms explain beyond the calibration's own
    design, E, whitened, is χ²(K) without a misfit, mean K; the difference is scaled by
    √(1 − K/E) (0 where E ≤ K), so that the extra terms' share becomes E − K, the
    unbiased estimate of the misfit's. The model error at a point is that scaled
    difference there, squared; each node takes its mean over ``around`` (n, S, 2): S
    input points covering the node's cell. With it, the difference at the nodes: what
    the other views need not see again. (The residuals of the calibration, fitted with
    its own weights, need not be orthogonal to its design in the noise's metric: their
    part in it is a difference from the calibration too, and kept.)

    A lens whose radial profile the polynomial in r² cannot follow (an equidistant
    fisheye's arctangent) leaves a residual that oscillates along the radius, below a
    node's noise and changing sign from node to node, and largest between the radii the
    nodes sample: on a 5 × 7 plate twice the fit's residuals at the nodes (the fit bends
    to them). The richer radial polynomial follows it with few extra parameters, at the
    nodes and between them. Until 2026-12-25 the view counted only an energy beyond two
    standard errors of its noise, and then whole: a ptlens moustache on 5 × 7 read five
    times, radial 4 off by 0.43 µm RMS over the plate noise-free but far less at the
    nodes, fell short of the bar and was under-stated 2.6× on both draws measured (now
    1.39 on one; 2.6 on the other, where that energy is within its noise)."""
    n = inputs.shape[0]
    try:
        fit = fit_lens_of(params, inputs, outputs, w, what)
    except CalibrationError:
        return None
    k = NESTED_RADIAL_TERMS
    p = fit.jacobian.shape[1]
    if 2 * n - p - k < NESTED_RADIAL_DOF * (p + k):
        return None
    # Rows whitened by their noise, in the solver's normalised output units.
    flat = np.concatenate([noise[:, 0], noise[:, 1]])  # x rows, then y rows
    with np.errstate(divide="ignore", invalid="ignore"):
        white = np.where(flat > 0, fit.output_scale / np.sqrt(flat), 0.0)
    residuals = (outputs - fit.map(inputs)) / fit.output_scale
    b = np.concatenate([residuals[:, 0], residuals[:, 1]]) * white
    raw = fit.design_at(inputs, k)
    design = raw * white[:, None]
    u_own = _orthonormal_factor(design[:, :p])[0]
    u_rich, richer = _orthonormal_factor(design)
    # The residuals' richer fit is the richer model's difference from the calibration,
    # linearised; the extra terms' energy is what it explains beyond the own design.
    fitted = u_rich.T @ b
    explained = float(fitted @ fitted)
    energy = explained - float(np.sum((u_own.T @ b) ** 2))
    dof = 2 * n - u_rich.shape[1]
    if repeated:
        null = float(k)
    else:
        # Read once, the noise comes from the residuals themselves, which the misfit
        # inflates: judged by what the richer fit leaves (the nested F test) instead,
        # whose mean is k·dof/(dof − 2).
        scale2 = max(float(b @ b) - explained, 0.0) / dof
        energy /= max(scale2, 1e-300)
        null = k * dof / (dof - 2)
    # No bar to pass: a misfit just short of one is not dropped whole.
    if energy <= null:
        return NestedView(np.zeros((n, 2)), np.zeros((n, 2)))
    coef = richer @ fitted * math.sqrt(1.0 - null / energy)
    s = around.shape[1]
    at = fit.design_at(around.reshape(-1, 2), k)
    excess = ((at @ coef) ** 2 * fit.output_scale**2).reshape(2, n, s)
    at_nodes = raw @ coef * fit.output_scale
    return NestedView(excess.mean(axis=2).T, at_nodes.reshape(2, n).T)


def _orthonormal_factor(a: FloatArray) -> tuple[FloatArray, FloatArray]:
    """a's thin SVD as (U, V Σ⁻¹), singular values below :data:`NESTED_RCOND` of the
    largest dropped: U's columns span a's, and V Σ⁻¹ Uᵀ b are the coefficients of b's
    least-squares fit by a."""
    u, sv, vt = np.linalg.svd(a, full_matrices=False)
    keep = sv > sv[0] * NESTED_RCOND
    return u[:, keep], np.asarray(vt[keep].T / sv[keep])


#: Points per axis that sample a node's cell.
CELL_SAMPLES = 4


def cell_points(lattice: Lattice, rows: NDArray[np.int64], cols: NDArray[np.int64]) -> FloatArray:
    """(n, S, 2) plate positions (mm) covering each node's cell, the plate within half
    a step of the node: the centres of a CELL_SAMPLES × CELL_SAMPLES subdivision."""
    t = (np.arange(CELL_SAMPLES) + 0.5) / CELL_SAMPLES

    def axis(index: NDArray[np.int64], count: int, step: float, origin: float) -> FloatArray:
        lo = np.where(index == 0, 0.0, -0.5)[:, None]
        hi = np.where(index == count - 1, 0.0, 0.5)[:, None]
        return np.asarray(origin + step * (index[:, None] + lo + (hi - lo) * t))

    xs = axis(cols, lattice.cols, lattice.step_x, lattice.x0)
    ys = axis(rows, lattice.rows, lattice.step_y, lattice.y0)
    grid = np.stack(np.broadcast_arrays(xs[:, None, :], ys[:, :, None]), axis=-1)
    return np.asarray(grid.reshape(rows.size, CELL_SAMPLES**2, 2))


def interpolates_every_node(model: CalibrationModel) -> bool:
    """A map through every node: interp's table of the readings, or a combined model
    whose residual maps are bilinear tables at every node (k = 1) or thin-plate splines
    through every node (interpolating, or smoothing with practically no smoothing)."""
    if isinstance(model, GridModel):
        return True
    if not isinstance(model, CombinedModel):
        return False
    table = model.forward_table
    if isinstance(table, ResidualTable):
        return table.step == 1
    return (
        model.interpolant in ("tps", "tps-smooth")
        and passes_every_node(table)
        and passes_every_node(model.inverse_table)  # type: ignore[arg-type]
    )


#: Mean over the plate of Σ_j w_j(x)², w the cardinal weights of a map through every
#: node: the share of a node value's noise variance the map carries between the nodes.
#: Bilinear cells: (2/3)² exactly; the thin-plate spline: 0.69–0.71, measured with white
#: noise on 9 × 9 and 17 × 17 lattices (it overshoots between nodes, the cells do not).
BETWEEN_NOISE_SHARE = {"bilinear": 4.0 / 9.0, "tps": 0.70}


def between_noise_share(model: CalibrationModel) -> float | None:
    """:data:`BETWEEN_NOISE_SHARE` of a map through every node; None for other models."""
    if not interpolates_every_node(model):
        return None
    if isinstance(model, CombinedModel) and model.interpolant in ("tps", "tps-smooth"):
        return BETWEEN_NOISE_SHARE["tps"]
    return BETWEEN_NOISE_SHARE["bilinear"]


def between_nodes(model: CalibrationModel, direction: str) -> FloatArray | None:
    """(rows, cols, 2) squared error between the nodes of a map through every node
    (:func:`.models.residual.between_node_error2` of a bilinear table;
    :meth:`.models.grid.GridModel.between_node_error2` of interp's readings;
    :func:`.models.residual.interpolant_error2` of a thin-plate map); None for other
    models."""
    if not interpolates_every_node(model):
        return None
    if isinstance(model, GridModel):
        return model.between_node_error2(direction)
    assert isinstance(model, CombinedModel)
    table = model.forward_table if direction == "forward" else model.inverse_table
    if isinstance(table, PatchTable):
        return interpolant_error2(table, model.lattice)
    return between_node_error2(table)


def smoothing_map_between(model: CalibrationModel, direction: str) -> FloatArray | None:
    """(rows, cols, 2) squared error between the nodes of a combined model's smoothing
    residual map: a spline's bicubic through its smoothed node values against the
    thin-plate spline through the same values, a smoothing thin-plate map's patches
    against the bicubic through its node values (:func:`.models.residual.
    interpolant_error2`; two interpolants of the same values differ by about what
    either misses); None for other models and above the thin-plate spline's size.

    Held-out readings judge the map at the nodes only: at 0.2 µm noise the spline
    through a film scanner's ripples (2.5 and 3.5 steps long) smooths next to nothing,
    is right at the nodes and 0.3 µm off between them, and the map stated 0.05 µm."""
    if not isinstance(model, CombinedModel) or model.interpolant not in ("spline", "tps-smooth"):
        return None
    table = model.forward_table if direction == "forward" else model.inverse_table
    lattice = model.lattice
    if not isinstance(table, PatchTable) or lattice.rows * lattice.cols > TPS_MAX_NODES:
        return None
    if model.interpolant == "tps-smooth":  # its patches are the thin-plate spline's
        return interpolant_error2(table, lattice)
    nodes = np.ascontiguousarray(lattice.nodes().reshape(-1, 2))
    values = np.zeros_like(nodes)
    table.add_to(lattice, nodes, values)
    try:
        other = tps_table(lattice, nodes, values)
    except (CalibrationError, np.linalg.LinAlgError):
        return None
    return interpolant_error2(other, lattice)


def systematic(
    cv_res: FloatArray,
    data: NodeData,
    rows: NDArray[np.int64],
    cols: NDArray[np.int64],
    noise_var: FloatArray,
) -> FloatArray:
    """(n, 2) squared model error at each node: the held-out residuals smoothed over the
    plate (λ by GCV), squared, less what their noise leaves in the smoothed field.

    A model's own error is spatially coherent, the noise in held-out residuals is not:
    the smoothing keeps the first and averages most of the second away. What it keeps of
    the noise, diag(S Sᵀ) times the held-out residuals' variance ``noise_var`` (n, 2), is
    taken off: on a small plate GCV smooths little, and 35 held-out residuals of a lens
    model that fits read as a model error as large as the noise term.
    """
    ok = np.isfinite(cv_res).all(axis=1)
    if ok.sum() < 4:
        return np.zeros((rows.size, 2))
    z, lambdas = lattice_smoothed(data.shape, rows[ok], cols[ok], cv_res[ok])
    smoother = grid_smoother(*data.shape)
    kept = np.stack([smoother.variance_factor(lam)[rows, cols] for lam in lambdas], axis=1)
    return np.asarray(np.maximum(0.0, z[rows, cols] ** 2 - kept * noise_var))


#: The plate-wide excess of the held-out residuals over their noise counts as a model
#: error beyond this many of its standard errors. The mean square's standard error,
#: σ²√(2/n), is more than twice a lens model's noise term σ²h̄ (13 parameters on 117
#: nodes: 0.13σ² against 0.06σ²), so an excess counted beyond one standard error put an
#: exact lens model read five times outside 0.6–1.6 on 6 of 30 noise draws (5 × 7 and
#: 9 × 13), beyond two on 2–3; a smooth misfit the nested views resolve far finer, and
#: on the independent families nothing was lost (203 → 204 of 224).
PLATE_EXCESS_Z = 2.0


def plate_excess(cv_res: FloatArray, noise_var: FloatArray, noise_dof: FloatArray) -> FloatArray:
    """(2,) the plate-wide mean square of the held-out residuals less their noise
    ``noise_var`` (n, 2), counted only beyond :data:`PLATE_EXCESS_Z` of its standard
    error — the mean square's and the noise estimate's (``noise_dof`` degrees of
    freedom) together: below that it is the estimates' sampling noise, not a model
    error."""
    ok = np.isfinite(cv_res).all(axis=1)
    if ok.sum() < 2:
        return np.zeros(2)
    sq = cv_res[ok] ** 2
    expected = noise_var[ok].mean(axis=0)
    se = np.sqrt(sq.var(axis=0, ddof=1) / ok.sum() + 2.0 * expected**2 / noise_dof)
    return np.asarray(np.maximum(0.0, sq.mean(axis=0) - expected - PLATE_EXCESS_Z * se))


#: Each local view of the model error may add at most this share of the mean noise term
#: σ²h̄ where the model is exact (its false detections' expected contribution), which
#: sets its significance level.
LOCAL_BUDGET = 0.1
#: The least significant a local view may be.
LOCAL_MAX_ALPHA = 0.05


@lru_cache(maxsize=256)
def local_limit(m: int, budget: float) -> float:
    """The χ²(m) quantile q above which m squared held-out residuals (over their noise)
    count as a model error, such that on an exact model the expected contribution of
    false detections, E[χ²/m − 1; χ² > q] = P(χ²_{m+2} > q) − P(χ²_m > q) (in units of
    the noise variance), is ``budget``, and P(χ²_m > q) at most
    :data:`LOCAL_MAX_ALPHA`."""
    if budget <= 0.0:
        return math.inf
    floor = float(chi2.isf(LOCAL_MAX_ALPHA, m))

    def spurious(q: float) -> float:
        return float(chi2.sf(q, m + 2) - chi2.sf(q, m)) - budget

    if spurious(floor) <= 0.0:
        return floor
    hi = floor
    while spurious(hi) > 0.0:
        hi *= 2.0
    return float(brentq(spurious, floor, hi, xtol=1e-6))


def local_excess(
    cv_res: FloatArray,
    shape: tuple[int, int],
    rows: IntArray,
    cols: IntArray,
    noise_var: FloatArray,
    known_var: FloatArray,
    radius: int,
    budget: float,
) -> FloatArray:
    """(n, 2) squared model error at each node from its neighbourhood of
    (2·radius + 1)² nodes: the mean of the held-out residuals' squares less their noise
    ``noise_var`` (n, 2), where their sum over what is already accounted for there
    (``known_var``: the noise and the plate-wide views' model error) exceeds
    :func:`local_limit` for the m nodes there, else 0.

    A misfit that changes sign from node to node (a lens model's radial ripple against a
    fisheye) smooths away, and a local one (a lens's cusp at its centre, which even
    polynomial in r² cannot follow) drowns in the plate-wide mean; the squares of its
    neighbourhood, or of the node itself, keep it."""
    ok: BoolArray = np.asarray(np.isfinite(cv_res).all(axis=1))
    budget = round(budget, 6)  # the limits are memoised on it
    if radius == 0:  # each node alone: no grid needed
        sq = np.where(ok[:, None], cv_res, 0.0) ** 2
        with np.errstate(invalid="ignore"):
            seen = ok[:, None] & (sq > local_limit(1, budget) * known_var)
        return np.asarray(np.where(seen, sq - noise_var, 0.0))
    # One grid for the four sums: the node count, the squares, the noise, the known.
    grid = np.zeros((*shape, 7))
    grid[rows[ok], cols[ok]] = np.concatenate(
        [np.ones((int(ok.sum()), 1)), cv_res[ok] ** 2, noise_var[ok], known_var[ok]], axis=1
    )
    sums = _box(grid, radius)
    m, sq, ex, kn = sums[..., 0], sums[..., 1:3], sums[..., 3:5], sums[..., 5:7]
    counts = np.rint(m).astype(np.int64)
    per_count = np.full(int(counts.max()) + 1, np.inf)
    for k in np.unique(counts[counts > 0]):
        per_count[k] = local_limit(int(k), budget) / k
    limit = per_count[counts]
    with np.errstate(invalid="ignore"):
        seen = sq > limit[..., None] * kn
    local = np.where(seen, (sq - ex) / np.maximum(m, 1.0)[..., None], 0.0)
    return np.asarray(local[rows, cols])


#: Plate-level false-alarm rate of the spectral view of the model error.
SPECTRAL_ALPHA = 0.001
#: Cosines of total order i + j up to this are not tested by the spectral view.
SPECTRAL_SLOWEST = 3


@lru_cache(maxsize=64)
def _spectral_limit(tested: int) -> float:
    """χ²(1) quantile at SPECTRAL_ALPHA / ``tested`` (Bonferroni)."""
    return float(chi2.isf(SPECTRAL_ALPHA / tested, 1))


def spectral_excess(
    cv_res: FloatArray,
    shape: tuple[int, int],
    rows: IntArray,
    cols: IntArray,
    known_var: FloatArray,
) -> FloatArray:
    """(n, 2) squared model error at each node from the spectrum of the held-out
    residuals standardised by what is already accounted for (``known_var``: the noise
    and the plate-wide views' model error): the 2-D cosine coefficients
    above their Bonferroni threshold (χ²(1) at SPECTRAL_ALPHA / n) and their neighbours
    up to two indices away: their energy less the noise the k of them carry, over the n
    nodes, in the residuals' units at each node.

    A periodic error (a lead screw's, a few steps long) is spread over the plate below
    the noise of every node and every neighbourhood, but gathers into a few
    coefficients."""
    ok = np.isfinite(cv_res).all(axis=1)
    out = np.zeros((rows.size, 2))
    n = int(ok.sum())
    if n < 16:
        return out
    # The slowest cosines are left to the other views: there the held-out residuals
    # also carry the prediction's own error, smooth and correlated within a fold.
    i, j = np.indices(shape)
    fast = i + j > SPECTRAL_SLOWEST
    limit = _spectral_limit(max(int(fast.sum()), 1))
    for c in range(2):
        with np.errstate(divide="ignore", invalid="ignore"):
            standardised = cv_res[ok, c] / np.sqrt(known_var[ok, c])
        z = np.zeros(shape)
        z[rows[ok], cols[ok]] = np.where(np.isfinite(standardised), standardised, 0.0)
        coef = dctn(z, norm="ortho")
        significant = (coef**2 > limit) & fast
        if not significant.any():
            continue
        # A period between two of the lattice's cosines leaks into its neighbours: they
        # are kept with it (their noise is taken off with the rest).
        keep = (_box(significant.astype(np.float64), 2) > 0) & fast
        k = int(keep.sum())
        # Spread over the plate, as a periodic error is: its phase between the nodes is
        # not known, and its square at the nodes is near 0 where it crosses.
        energy = (float(np.sum(coef[keep] ** 2)) - k) / n
        out[ok, c] = max(energy, 0.0) * known_var[ok, c]
    return out


def _box(a: FloatArray, radius: int) -> FloatArray:
    """Sums over each node's (2·radius + 1)² neighbourhood of a (rows, cols, ...) grid
    (outside the grid counts 0)."""
    width = 2 * radius + 1
    size = (width, width) + (1,) * (a.ndim - 2)
    return np.asarray(uniform_filter(a, size=size, mode="constant") * (width * width))
