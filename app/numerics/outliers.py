"""Misplaced crosses (SPEC 4.8): the nodes a calibration leaves out, or flags.

The nodes are tested with a parametric model (the
calibration's own polynomial or lens model, otherwise the highest polynomial ≤ 5 the plate
supports): an interpolant's held-out residuals carry every distortion faster than two
plate steps, a flexible smoother's extrapolate wildly at the corners. Each node's held-out
residual, less the smooth trend of all of them (what a model that does not fit leaves
everywhere), times √(1 − h) (its leverage: a held-out residual's variance is σ²/(1 − h)),
is standardised per coordinate by the larger of 1.4826 · MAD and the RMS without the
largest 2 %; t = Σ_c (d_c / s_c)² ≈ 2·F(2, n) on a clean plate (the scales are estimated
from the n residuals). A node is misplaced when its tail probability is below α/n
(Bonferroni over the n nodes, α =
:data:`ALPHA`: on a clean plate the chance that any node is listed is at most α), and the
test is repeated without the nodes found, so one bad node cannot hide another. A round
takes the worst node and every other one above the threshold that is not next to a worse
one (a spike spreads over its neighbours), and the nodes taken together are judged again
by the fit without all of them — from its hat matrix, with no refit — once no node is
left above the threshold (:func:`find_outliers`): a round per cross found costs a
cross-validation each. Nodes found as a group of three or more neighbours are a local
misfit of the reference, not crosses, and stay (:func:`_misfit_groups`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.stats import f as f_dist

from . import dense
from .crossval import (
    MIN_PIVOT2,
    CrossValidation,
    cross_validate,
    fold_ids,
    held_out_residuals,
    projection_residuals,
)
from .errors import CalibrationError
from .lattice import NodeData
from .models.radial import fit_lens_of
from .models.residual import grid_smoother
from .noise import lattice_smoothed, poly_leverage, radial_leverage
from .params import FitParams
from .poly import weighted_basis
from .report import UM_PER_MM

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]
#: Plate-level false-alarm rate of the misplaced-cross test on a clean plate.
ALPHA = 0.01
#: Consistency factor of the median absolute deviation for a normal distribution.
MAD_SCALE = 1.4826
#: Smallest scale of held-out residuals the test divides by, µm (0.1 nm).
SCALE_FLOOR_UM = 1e-4


@dataclass(frozen=True)
class Outlier:
    row: int
    col: int
    residual_um: tuple[float, float]
    score: float  # √t: the standardised held-out residual, in robust σ

    def to_dict(self) -> dict[str, Any]:
        return {
            "row": self.row,
            "col": self.col,
            "residual_um": list(self.residual_um),
            "score": self.score,
        }


@dataclass(frozen=True)
class _Round:
    """One round of the test: each tested node's t, and what standardised it — the trend
    of the held-out residuals over the plate (µm at the plate's mean scale, see
    :func:`_equaliser`; at every node, measured or not, and the smoothing λ per
    coordinate; None: too few nodes for a trend), and the centre and scale per
    coordinate."""

    t: FloatArray  # (n,), 0 where a node could not be predicted
    #: (n,) the same, against the trend of the other nodes: which of a cluster of
    #: nodes above the threshold is the cross that made it (see :func:`_sources`)
    source: FloatArray
    trend: FloatArray  # (rows, cols, 2)
    lambdas: tuple[float, float] | None
    centre: FloatArray  # (2,)
    scale: FloatArray  # (2,)
    #: (rows, cols, 2, 2) :func:`_equaliser` of the plate (None: the identity)
    equaliser: FloatArray | None

    def put_back(
        self, residual: FloatArray, leverage: FloatArray, rows: IntArray, cols: IntArray
    ) -> FloatArray:
        """(k,) t that nodes left out of this round would have had in it, from their
        held-out residuals (k, 2) µm and leverages (k, 2) put back alone.

        In the round the node's own value would have pulled the trend towards it: for
        the smoother, which is penalised least squares, y − z = (1 − A_ss)(y − z₋ₛ)
        exactly, z₋ₛ the trend without the node (this round's) and A_ss the smoother's
        weight on the node's own value. A_ss is the complete lattice's (exact away from
        holes; near them the true weight is larger, so this errs towards confirming).
        """
        d = _equalised(self.equaliser, residual, rows, cols) - self.trend[rows, cols]
        if self.lambdas is not None:
            d = d * (1.0 - _own_weight(self.trend.shape[:2], self.lambdas, rows, cols))
        d = _shrink(d, leverage)
        return np.sum(((d - self.centre) / self.scale) ** 2, axis=1)


#: Floor of 1 − A (the smoother's weight on a node's own value) in the test's scores.
MIN_FREEDOM = 1e-6


def _own_weight(
    shape: tuple[int, int], lambdas: tuple[float, float], rows: IntArray, cols: IntArray
) -> FloatArray:
    """(k, 2) weight of each node's own value in its smoothed value, per coordinate, on
    the complete lattice: Σ_ab V_ia² V_jb² / (1 + λ (w_a + w_b)) in the tensor eigenbasis
    of the second-difference penalty."""
    sm = grid_smoother(*shape)
    vy2, vx2 = sm.Vy**2, sm.Vx**2
    # The whole lattice's weights by two small matrix products, then the nodes asked:
    # a per-node contraction costs rows·cols per node (30 ms on 49 × 77).
    return np.stack(
        [(vy2 @ (1.0 / (1.0 + lam * sm.penalty)) @ vx2.T)[rows, cols] for lam in lambdas],
        axis=1,
    )


def _shrink(d: FloatArray, leverage: FloatArray) -> FloatArray:
    return d * np.sqrt(np.clip(1.0 - leverage, 0.05, 1.0))


def _equaliser(data: NodeData) -> FloatArray | None:
    """(rows, cols, 2, 2) per node M = A·∂u/∂x: a plate residual at the node (mm) to
    the plate residual the same error in device units makes at the plate's mean slope
    (A = the mean ∂u/∂x's inverse).

    The readings' noise is the device's, the same in device units everywhere, so in
    plate units it follows the local scale: a fisheye compresses its rim, where the
    same noise is up to 4× more µm on the plate (120°), and one robust scale for the
    whole plate took the rim's noise for misplaced crosses (26 of 48 clean 120° fisheye
    plates raised an alarm, 3 of 48 at the mean scale). ∂u/∂x from the node
    means' central differences along the lattice (one-sided at the edges; the mean
    slope where a neighbour is missing): no fit, and its noise is the readings' over two
    plate steps."""
    U, _, _, rows, cols = data.flat()
    shape = data.shape
    if min(shape) < 2:
        return None
    grid_u = np.full((*shape, 2), np.nan)
    grid_u[rows, cols] = U
    lat = data.lattice
    # (rows, cols, 2): ∂(u, v)/∂x along the columns, ∂(u, v)/∂y along the rows
    along_x = _differences(grid_u, 1) / lat.step_x
    along_y = _differences(grid_u, 0) / lat.step_y
    fine = np.isfinite(along_x).all(axis=2) & np.isfinite(along_y).all(axis=2)
    if not fine.any():
        return None
    if fine.all():
        mx, my = along_x.reshape(-1, 2).mean(axis=0), along_y.reshape(-1, 2).mean(axis=0)
    else:
        mx, my = along_x[fine].mean(axis=0), along_y[fine].mean(axis=0)
        along_x[~fine], along_y[~fine] = mx, my
    mean = np.column_stack([mx, my])  # the plate's mean ∂u/∂x
    if not abs(np.linalg.det(mean)) > 0:
        return None
    a = np.linalg.inv(mean)
    m = np.empty((*shape, 2, 2))
    for i in range(2):  # A·slope, written out: a batch of 2 × 2 products is slow
        m[..., i, 0] = a[i, 0] * along_x[..., 0] + a[i, 1] * along_x[..., 1]
        m[..., i, 1] = a[i, 0] * along_y[..., 0] + a[i, 1] * along_y[..., 1]
    # A nearly uniform scale (a scanner, a table) has nothing to equalise: the residuals
    # stay as they are, and the last round's trend is the model-error estimate's own.
    if np.max(np.abs(m - np.eye(2))) <= EQUALISE_MIN:
        return None
    return m


def _differences(grid: FloatArray, axis: int) -> FloatArray:
    """Central differences of ``grid`` along ``axis`` (rows 0, columns 1) per lattice
    step, one-sided at the two ends."""
    a = np.moveaxis(grid, axis, 0)
    out = np.empty_like(a)
    out[1:-1] = (a[2:] - a[:-2]) / 2.0
    out[0] = a[1] - a[0]
    out[-1] = a[-1] - a[-2]
    return np.moveaxis(out, 0, axis)


#: Largest departure of :func:`_equaliser` from the identity that is left alone.
EQUALISE_MIN = 0.01


def _equalised(m: FloatArray | None, d: FloatArray, rows: IntArray, cols: IntArray) -> FloatArray:
    """(k, 2) residuals ``d`` at (rows, cols) through the nodes' :func:`_equaliser`."""
    if m is None:
        return d
    at = m[rows, cols]
    return np.stack([at[:, c, 0] * d[:, 0] + at[:, c, 1] * d[:, 1] for c in range(2)], axis=1)


def _scores(
    e: FloatArray,
    rows: IntArray,
    cols: IntArray,
    shape: tuple[int, int],
    leverage: FloatArray,
    equaliser: FloatArray | None,
) -> _Round:
    """t = Σ_c (d_c / s_c)² per node, d the held-out residual (``e``, (n, 2) µm at the
    nodes (rows, cols) of a plate of ``shape``) less its smooth trend over the plate,
    times √(1 − h), s_c the robust scale of d; and the same for the distance from the
    trend of the other nodes (over √(1 − A), A the smoother's weight on the node's own
    value), which tells which node of a cluster is its source (:func:`_sources`).

    A held-out residual's variance grows with the node's leverage h, σ²/(1 − h) for
    least squares: a corner predicted from one side only is not misplaced for missing
    its prediction by more.

    The trend (the held-out residuals smoothed over the lattice, λ by GCV) is what a
    model that does not fit leaves everywhere — a degree 1 on a camera lens leaves its
    barrel — and must not make the corners look misplaced; a misplaced cross is a spike
    the smoothing does not follow.
    """
    ok: BoolArray = np.asarray(np.isfinite(e).all(axis=1))
    # At the plate's mean scale, where the noise is the same everywhere.
    e = _equalised(equaliser, e, rows, cols)
    trend: FloatArray = np.zeros((*shape, 2))
    lambdas = None
    apart = e
    if ok.sum() >= 4:
        # Smoothed in mm, as the model-error estimate smooths the same residuals
        # (:func:`.model_error.systematic`; one smoothing for both within a fit where the scale is
        # uniform and nothing was equalised).
        mm, lambdas = lattice_smoothed(shape, rows[ok], cols[ok], (e / UM_PER_MM)[ok])
        trend = mm * UM_PER_MM
        # y − z = (1 − A)(y − z₋ᵢ), A the smoother's weight on the node's own value:
        # (y − z)/√(1 − A) is the standardised distance from the trend of the others.
        own = _own_weight(shape, lambdas, rows, cols)
        apart = (e - trend[rows, cols]) / np.sqrt(np.maximum(1.0 - own, MIN_FREEDOM))
    d = _shrink(e - trend[rows, cols], leverage)
    t, med, s = _standardised(d, ok)
    source, _, _ = _standardised(_shrink(apart, leverage), ok)
    return _Round(
        np.where(ok, t, 0.0), np.where(ok, source, 0.0), trend, lambdas, med, s, equaliser
    )


#: The RMS of the smallest 98 % of normal deviations over σ: √(1 − 2cφ(c)/0.98) at
#: c = Φ⁻¹(0.99); the trimmed RMS over it estimates σ, as 1.4826 · MAD does.
TRIMMED_RMS_SCALE = 0.934593


def _standardised(d: FloatArray, ok: BoolArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(Σ_c ((d_c − m_c)/s_c)², m, s): m the median, s the robust scale per coordinate —
    the larger of the MAD's (robust to the misplaced crosses themselves) and the RMS
    without the largest 2 % over :data:`TRIMMED_RMS_SCALE` (honest about tails heavier
    than a normal's, which a distortion faster than the plate step gives a clean plate;
    without the correction it read σ 6.5 % low, and lens plates' false alarms were
    1.5–3.5 % for a designed 1 %), floored at
    SCALE_FLOOR_UM (on noise-free data every residual is rounding)."""
    kept = d[ok]
    n = kept.shape[0]
    if n == 0:  # nothing predicted: nothing stands out
        return np.zeros(d.shape[0]), np.zeros(2), np.full(2, SCALE_FLOOR_UM)
    middle = sorted({(n - 1) // 2, n // 2})
    med = _middle(np.partition(kept, middle, axis=0), middle)
    dev = np.abs(kept - med)
    keep = min(max(int(n * 0.98), 3), n)
    # One partition for both: the middle (the MAD) and the smallest 98 % (the trimmed RMS).
    part = np.partition(dev, sorted({*middle, keep - 1}), axis=0)
    trimmed = np.sqrt(np.mean(part[:keep] ** 2, axis=0)) / TRIMMED_RMS_SCALE
    s = np.maximum(np.maximum(MAD_SCALE * _middle(part, middle), trimmed), SCALE_FLOOR_UM)
    return np.sum(((d - med) / s) ** 2, axis=1), med, s


def _middle(part: FloatArray, middle: list[int]) -> FloatArray:
    """The column medians of an array partitioned at its ``middle`` position(s)."""
    return np.asarray(
        part[middle[0]] if len(middle) == 1 else (part[middle[0]] + part[middle[1]]) / 2
    )


@dataclass(frozen=True)
class _LeaveOut:
    """The reference fitted on every node, as a linear smoother (the lens model
    linearised at its solution, as its cross-validation is).

    Its held-out residuals (:meth:`held_out`) are the forward half of its
    cross-validation, the same computation on the same fit (bit for bit), so the first
    round of the test needs no cross-validation of its own; and the residual that a fit
    without a set S of nodes leaves at S is (I − H_SS)⁻¹ e_S, with H the hat matrix and
    e the residuals of the fit on every node — no refit (:meth:`left_out`).

    Rows of the weighted problem: one per node with both coordinates as columns (the
    polynomial, one design for both), or the x rows of every node, then the y rows
    (the lens model, whose coordinates share parameters).
    """

    q: FloatArray  # (m, p) orthonormal basis of the weighted design (Jacobian)
    e: FloatArray  # (m, 2) or (m, 1) weighted residuals, ideal − fitted
    sw: FloatArray  # (m,) square roots of the weights
    output_scale: float  # mm per solver unit (1: the polynomial solves in mm)
    n: int  # nodes

    @property
    def linear(self) -> bool:
        """True for the polynomial: its hat matrix does not change with the data."""
        return self.e.shape[1] == 2

    def _rows(self, nodes: IntArray) -> IntArray:
        return nodes if self.linear else np.concatenate([nodes, nodes + self.n])

    def _per_node(self, h: FloatArray) -> FloatArray:
        k = h.size if self.linear else h.size // 2
        return np.stack([h, h] if self.linear else [h[:k], h[k:]], axis=1)

    def _to_um(self, weighted: FloatArray, rows: IntArray) -> FloatArray:
        """(k, 2) µm of weighted residuals at ``rows``, in the cross-validation's order
        of operations."""
        if self.linear:
            return weighted / self.sw[rows, None] * UM_PER_MM
        r = weighted[:, 0] / self.sw[rows]
        k = r.size // 2
        return np.stack([r[:k], r[k:]], axis=1) * self.output_scale * UM_PER_MM

    @property
    def leverage(self) -> FloatArray:
        """(n, 2) leverage of each node per coordinate."""
        return self._per_node(np.sum(self.q**2, axis=1))

    def held_out(self) -> FloatArray:
        """(n, 2) forward held-out residuals, µm: the cross-validation's own folds and
        closed form (``crossval``), on this fit."""
        folds = fold_ids(self.n)
        ew = held_out_residuals(self.q, self.e, folds if self.linear else np.tile(folds, 2))
        return self._to_um(ew, np.arange(self.q.shape[0]))

    def leverage_without(self, nodes: IntArray) -> FloatArray:
        """(n − k, 2) leverage of the other nodes in the fit without ``nodes``, in their
        order: h_i = q_iᵀ (I − Q_Sᵀ Q_S)⁻¹ q_i, the same as the reduced design's own
        (:attr:`linear` models only)."""
        keep = np.ones(self.n, dtype=bool)
        keep[nodes] = False
        qs = self.q[self._rows(nodes)]
        chol = dense.cholesky(np.eye(self.q.shape[1]) - qs.T @ qs, lower=True)
        if chol is None:
            raise np.linalg.LinAlgError("the nodes left in do not determine the fit")
        z = dense.solve_triangular(chol, self.q[self._rows(np.flatnonzero(keep))].T, lower=True)
        return self._per_node(np.sum(z**2, axis=0))

    def left_out(self, nodes: IntArray) -> tuple[FloatArray, FloatArray]:
        """(k, 2) residuals, µm, at ``nodes`` (indices of the valid nodes) of the fit
        without all of them, and (k, 2) the leverage each would have put back alone,
        h*/(1 + h*) with h* = q_sᵀ (I − Q_Sᵀ Q_S)⁻¹ q_s; NaN if the rest cannot
        predict them."""
        k = nodes.size
        b = self._rows(nodes)
        qb = self.q[b]
        inner = np.eye(self.q.shape[1]) - qb.T @ qb
        factor = dense.cholesky(inner, min_pivot2=MIN_PIVOT2)  # as the cross-validation
        if factor is None:
            return np.full((k, 2), np.nan), np.full((k, 2), np.nan)
        x = dense.cho_solve(factor, qb.T)  # (I − Q_Sᵀ Q_S)⁻¹ Q_Sᵀ
        r = self._to_um(self.e[b] + qb @ (x @ self.e[b]), b)
        h_star = np.sum(qb * x.T, axis=1)
        return r, self._per_node(h_star / (1.0 + h_star))


def _leave_out(data: NodeData, params: FitParams) -> _LeaveOut:
    """The reference's forward fit on ``data`` as a :class:`_LeaveOut`: the fit its
    cross-validation makes (``fit_model``'s forward polynomial, or the memoised lens
    fit), with the cross-validation's basis."""
    U, X, w, rows, cols = data.flat()
    if params.method == "radial":
        fit = fit_lens_of(params, U, X, w, "radial forward")
        q, _ = np.linalg.qr(fit.jacobian)
        e = fit.weighted_residuals[:, None]
        return _LeaveOut(q, e, fit.sqrt_weights, fit.output_scale, U.shape[0])
    q = weighted_basis(
        U, w, params.degree, index_rows=rows, index_cols=cols, what="polynomial forward"
    )
    # The weighted least-squares residuals by projection, no coefficients: the
    # cross-validation's forward residuals (the calibration's own fit, in its own basis,
    # leaves the same to rounding).
    sw = np.sqrt(w)
    return _LeaveOut(q, projection_residuals(q, X * sw[:, None]), sw, 1.0, U.shape[0])


@lru_cache(maxsize=256)  # scipy's F quantile costs 0.2 ms; a fit asks 3 times
def threshold(n: int) -> float:
    """t above which a node is misplaced: P(2·F(2, n) > t) = ALPHA / n.

    t = Σ_c (d_c / s_c)² divides by scales estimated from the n residuals themselves, so
    on a clean plate it is 2·F(2, n), not χ²(2), whose tail is too thin at α/n: lens
    plates listed a node on 1.2–2.0 % of 400 clean plates for a designed 1 %, 0.8 % with
    this threshold (18.7 → 20.3 at 117 nodes; 23.0 → 23.3 at 975, where the two agree)."""
    n = max(n, 1)
    return 2.0 * float(f_dist.isf(ALPHA / n, 2, n))


def reference_params(params: FitParams, data: NodeData) -> FitParams:
    """The model whose held-out residuals test the nodes: a parametric one, whose
    held-out residuals have the exactly known spread σ²/(1 − h) — the calibration's own
    when it is a polynomial or the lens model, otherwise the polynomial of the highest
    degree ≤ 5 the plate supports (an interpolant's held-out residuals carry every
    distortion faster than two plate steps, and a flexible smoother's extrapolate
    wildly at the corners)."""
    if params.method in ("poly", "radial"):
        return params
    _, _, _, rows, cols = data.flat()
    degree = 1
    for d in (5, 4, 3, 2):
        if (
            min(np.unique(rows).size, np.unique(cols).size) > d
            and rows.size >= 3 * (d + 1) * (d + 2) // 2
        ):
            degree = d
            break
    return params.replace(method="poly", degree=degree)


def _leverage(data: NodeData, params: FitParams) -> FloatArray:
    """(n, 2) leverage of each valid node in the forward fit of a parametric model."""
    U, X, w, _, _ = data.flat()
    if params.method == "radial":
        return radial_leverage(U, X, w, params, "radial forward")
    return poly_leverage(U, w, params.degree)


#: A node this many plate steps or fewer (along rows and columns) from a worse one is
#: left to the next round: the trend's smoothing spreads a misplaced cross's spike over
#: its neighbours, which then look misplaced too.
SEPARATION = 2


def _sources(hits: IntArray, source: FloatArray, rows: IntArray, cols: IntArray) -> IntArray:
    """Each of ``hits`` (worst first) replaced by the node within :data:`SEPARATION`
    steps of it that stands out most from the trend of the others, duplicates dropped.

    A misplaced cross pulls the trend towards itself, the more the fewer neighbours it
    has: at a corner its neighbours' residuals from the trend can exceed its own, and
    they would be listed in its place. Whether a node is above the threshold is still
    judged on its residual from the trend itself, so that a model that does not fit,
    whose misfit the trend follows less well at the edges, raises no alarm there.
    """
    out: list[int] = []
    for k in hits:
        near = np.flatnonzero(
            np.maximum(np.abs(rows - rows[k]), np.abs(cols - cols[k])) <= SEPARATION
        )
        j = int(near[np.argmax(source[near])])
        if j not in out:
            out.append(j)
    return np.asarray(out, dtype=np.int64)


def _separated(nodes: IntArray, rows: IntArray, cols: IntArray) -> IntArray:
    """Of ``nodes`` (worst first), those more than :data:`SEPARATION` steps from every
    worse one."""
    r, c = rows[nodes], cols[nodes]
    near = np.maximum(np.abs(r[:, None] - r[None, :]), np.abs(c[:, None] - c[None, :]))
    near = np.tril(near <= SEPARATION, k=-1)
    return nodes[~near.any(axis=1)]


#: Nodes found that form a group this large, each within one plate step (rows, columns
#: or diagonals) of another, are a local misfit of the reference, not misplaced crosses;
#: a member whose t exceeds MISFIT_SPIKE times the group's median stands out of it (a
#: cross beside the misfit: 40 µm off, t in the thousands against a ring's 20–60).
MISFIT_GROUP = 3
MISFIT_SPIKE = 9.0


def _misfit_groups(nodes: IntArray, rows: IntArray, cols: IntArray, t: FloatArray) -> IntArray:
    """Those of ``nodes`` (with scores ``t``) in a group of at least
    :data:`MISFIT_GROUP` neighbours (8-connected on the lattice) once the members that
    stand out of their group (:data:`MISFIT_SPIKE`) are taken out, in their order.

    Misplaced crosses are independent accidents: three of them next to each other are
    improbable (0.15 % of plates with three crosses on 260 nodes), where a model that
    misses a feature about a plate step wide leaves a connected patch of nodes that
    stand out together once the noise is low enough — the misfit of a lens model
    around its centre, a random field's ripples in a corner of the plate. Left out,
    they would also hide that misfit from the calibration's uncertainty. (Damage to the
    plate over a few neighbouring crosses looks the same: the report says so.)
    """
    keep = np.ones(nodes.size, dtype=bool)
    for _ in range(nodes.size + 1):
        group = _components(rows[nodes], cols[nodes], keep)
        sizes = np.bincount(group[keep], minlength=nodes.size)
        grouped = keep & (sizes[group] >= MISFIT_GROUP)
        spikes = np.zeros(nodes.size, dtype=bool)
        for g in np.unique(group[grouped]):
            members = grouped & (group == g)
            spikes |= members & (t > MISFIT_SPIKE * float(np.median(t[members])))
        if not spikes.any():
            return nodes[grouped]
        keep &= ~spikes
    return nodes[:0]


def _components(r: IntArray, c: IntArray, keep: BoolArray) -> IntArray:
    """(k,) a label per node: its 8-connected component on the lattice among the nodes
    ``keep`` marks; each of the others a label of its own."""
    group = np.zeros(r.size, dtype=np.int64)
    if r.size == 0:
        return group
    grid = np.zeros((int(r.max()) + 1, int(c.max()) + 1), dtype=bool)
    grid[r[keep], c[keep]] = True
    labels, count = ndimage.label(grid, structure=np.ones((3, 3), dtype=bool))
    group[keep] = labels[r[keep], c[keep]] - 1
    group[~keep] = count + np.arange(int((~keep).sum()))
    return group


def _round_leverage(
    full: _LeaveOut, out: IntArray, data: NodeData, params: FitParams
) -> FloatArray:
    """(n, 2) leverages of ``data``, the full data without the nodes ``out``: for the
    polynomial downdated from the full design's (no new factorisation)."""
    if full.linear:
        try:
            return full.leverage_without(out)
        except np.linalg.LinAlgError:  # the rest is (nearly) rank-deficient
            pass
    return _leverage(data, params)


def find_outliers(
    data: NodeData, params: FitParams, max_count: int
) -> tuple[list[Outlier], NodeData, CrossValidation | None, list[tuple[int, int]]]:
    """Misplaced crosses, worst first, with the data without them, the reference's
    cross-validation (``params``) there (None when no node was left out), and the
    (row, col) of nodes that stood out as a group (:func:`_misfit_groups`): a local
    misfit of the reference, kept in the data and not listed.

    The first round takes its held-out residuals from the reference's fit itself
    (:meth:`_LeaveOut.held_out`, the same as its cross-validation's). The test is
    iterated so that one bad node cannot hide another: each further round tests the
    nodes left with a new cross-validation. Strictly, the worst node alone would leave
    each round, one cross-validation per cross found; here every node above the
    threshold and more than :data:`SEPARATION` steps from a worse one leaves at once
    (misplaced crosses that far apart barely touch each other's test). Then, once no
    node is left above the threshold, the nodes that left together are judged again as
    if each were put back alone into the last round (:meth:`_Round.put_back`, with
    their residuals from the fit without all of them, :meth:`_LeaveOut.left_out`: no
    refit), against the threshold of one node more. If one of them fails, those that
    fail are put back and the test goes on one node a round, as strictly.

    The residual and score listed are those of the node's last judgement. Stops at
    ``max_count`` crosses (one more than the profile allows, so that the caller can
    reject; nodes in misfit groups not counted, and no more than a quarter of the
    plate's nodes taken out in all) or when no node exceeds the threshold.
    """
    full = _leave_out(data, params)
    equaliser = _equaliser(data)
    _, _, _, rows0, cols0 = data.flat()
    index = np.full(data.shape, -1, dtype=np.int64)
    index[rows0, cols0] = np.arange(rows0.size)
    original = data
    out = np.zeros(0, dtype=np.int64)  # indices of the valid nodes of ``original``
    found: dict[int, tuple[FloatArray, float]] = {}  # index → (residual µm, t)
    batch, batched = True, False
    e, rows, cols, leverage = full.held_out(), rows0, cols0, full.leverage
    cv: CrossValidation | None = None
    # Misfit groups do not count towards the cap, but the search stops at a quarter of
    # the plate whatever it finds.
    room = max(max_count, rows0.size // 4)

    def left_to_find() -> int:
        """How many more nodes may be taken out: crosses up to the cap, nodes up to room."""
        t = np.array([found[int(k)][1] for k in out])
        crosses = out.size - _misfit_groups(out, rows0, cols0, t).size
        return int(min(max_count - crosses, room - out.size))

    while True:
        rnd = _scores(e, rows, cols, data.shape, leverage, equaliser)
        n = int(rnd.t.size)
        if n < 4:
            break
        hits = np.flatnonzero(rnd.t > threshold(n))
        hits = _sources(hits[np.argsort(-rnd.t[hits], kind="stable")], rnd.source, rows, cols)
        more = left_to_find()  # none: as many as may be listed, count no more
        if hits.size == 0 or more <= 0:
            if not batched:
                break
            # Nodes that left together are judged again, each as if put back alone,
            # before they count (also before they reach the cap and reject a fit).
            residual, h = full.left_out(out)
            t = rnd.put_back(residual, h, rows0[out], cols0[out])
            found = {int(k): (residual[j], float(t[j])) for j, k in enumerate(out)}
            confirmed = t > threshold(n + 1)  # NaN (cannot be predicted): not confirmed
            if confirmed.all():
                break
            out = out[confirmed]
            batch = batched = False
        else:
            picks = (_separated(hits, rows, cols) if batch else hits[:1])[:more]
            batched |= picks.size > 1
            at = index[rows[picks], cols[picks]]
            for k, a in zip(picks, at, strict=True):
                found[int(a)] = (e[k], float(rnd.t[k]))
            out = np.concatenate([out, at])
        data = original.without(rows0[out], cols0[out])
        cv = cross_validate(data, params)
        if left_to_find() <= 0 and not batched:
            break
        e, rows, cols = cv.forward, cv.rows, cv.cols
        leverage = _round_leverage(full, out, data, params)
    misfit = _misfit_groups(out, rows0, cols0, np.array([found[int(k)][1] for k in out]))
    if misfit.size:
        # Put back; the crosses left keep the residuals and scores of their last
        # judgement, made without the group.
        out = out[~np.isin(out, misfit)]
        data = original.without(rows0[out], cols0[out])
        try:
            cv = cross_validate(data, params) if out.size else None
        except CalibrationError:  # the caller cross-validates the calibration itself
            cv = None
    listed = sorted((int(k) for k in out), key=lambda k: -found[k][1])
    outliers = [
        Outlier(
            int(rows0[k]),
            int(cols0[k]),
            (float(found[k][0][0]), float(found[k][0][1])),
            math.sqrt(found[k][1]),
        )
        for k in listed
    ]
    return outliers, data, cv, sorted((int(rows0[k]), int(cols0[k])) for k in misfit)
