"""Cross-validation at the plate's own density (SPEC 4.5).

Every valid node is held out once: plates of at most :data:`LOO_MAX_NODES` nodes
leave one node out at a time, larger ones are cut into :data:`K_FOLDS` random
folds (seeded, so the same plate always gives the same folds). A model is fitted
without the held-out nodes and judged there, forward (µm) and inverse (device
units), so every candidate is judged on a plate as dense as the one it will be
fitted on — unlike holding out every other row and column, which judged every
candidate at half the density and chose badly on coarse plates.

Where a closed form exists no refit is made: the polynomial is a linear smoother,
so the residuals of a held-out fold F are exactly ``(I − H_FF)⁻¹ e_F`` with H the
(weighted) hat matrix; for the radial model the same formula with the hat matrix
of the Jacobian at the solution is the usual linearised leave-out (exact to first
order in the change of the parameters). The combined and interpolation methods
are refitted per fold (a thin-plate map on more than :data:`THIN_PLATE_REFIT_NODES`
nodes: its base once, the spline's leave-out in closed form); interp's held-out
residuals also carry its cells' error between the nodes, which its hole filling hides
(:func:`_with_cells`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import dense
from .errors import CalibrationError
from .lattice import NodeData
from .methods import fit_model
from .models import CalibrationModel, thinplate
from .models.base import BoolArray
from .models.combined import CombinedModel
from .models.grid import GridModel
from .models.radial import fit_lens_of
from .params import FitParams
from .plate import Measurement
from .poly import weighted_basis
from .report import UM_PER_MM, figures

FloatArray = NDArray[np.float64]
K_FOLDS = 10
#: A fold whose I − Q_Fᵀ Q_F has a squared Cholesky pivot at most this holds a direction
#: the other nodes do not constrain: its nodes are not predicted.
MIN_PIVOT2 = 1e-12
LOO_MAX_NODES = 60
SEED = 0


@lru_cache(maxsize=64)
def fold_ids(n: int) -> NDArray[np.int64]:
    """(n,) fold of each valid node: leave-one-out up to LOO_MAX_NODES, else K_FOLDS
    (read-only: made once per node count, a fit asks for it several times)."""
    k = n if n <= LOO_MAX_NODES else K_FOLDS
    ids = np.empty(n, dtype=np.int64)
    ids[np.random.default_rng(SEED).permutation(n)] = np.arange(n) % k
    ids.setflags(write=False)
    return ids


def scheme(n: int) -> str:
    if n <= LOO_MAX_NODES:
        return f"leave-one-out over the {n} valid nodes"
    return f"{K_FOLDS}-fold over the {n} valid nodes (random folds, seed {SEED})"


@dataclass(frozen=True)
class CrossValidation:
    """Held-out residuals at every valid node: forward in µm, inverse in device units."""

    forward: FloatArray  # (n, 2)
    inverse: FloatArray  # (n, 2)
    rows: NDArray[np.int64]
    cols: NDArray[np.int64]
    method: str  # "closed form", "linearised" or "refit"
    shape: tuple[int, int]  # the plate's (rows, cols)

    def with_inverse(self, inverse: FloatArray) -> CrossValidation:
        """The same forward residuals with ``inverse`` as the inverse's."""
        return replace(self, inverse=inverse)

    @property
    def squared_forward(self) -> FloatArray:
        """(n,) |forward residual|², µm² (inf where a node could not be predicted)."""
        sq = np.sum(self.forward**2, axis=1)
        return np.where(np.isfinite(sq), sq, np.inf)

    def standard_error(self) -> float | None:
        """Standard error of the cross-validated forward s_R, µm (delta method)."""
        sq = self.squared_forward
        n = sq.size
        ms = float(np.mean(sq))
        if n < 2 or not math.isfinite(ms) or ms <= 0:
            return None
        return float(np.std(sq, ddof=1) / math.sqrt(n) / (2.0 * math.sqrt(ms)))

    def to_dict(self) -> dict[str, Any]:
        n = int(self.rows.size)
        fwd = figures(self.forward, self.rows, self.cols)
        folds = np.full(self.shape, -1, dtype=np.int64)
        folds[self.rows, self.cols] = fold_ids(n)
        return {
            "scheme": scheme(n),
            "evaluation": self.method,
            "nodes": n,
            # fold of each node, laid out like the plate (null: not measured)
            "folds": [[None if f < 0 else f for f in row] for row in folds.tolist()],
            "forward": {**fwd, "s_R_stderr": self.standard_error()},
            "inverse": figures(self.inverse, self.rows, self.cols),
        }


def cross_validate(data: NodeData, params: FitParams) -> CrossValidation:
    """Held-out residuals of the method ``params`` names (never ``auto``).

    With ``inverse="exact"`` the inverse's held-out residuals are the exact inverse's
    (:func:`exact_inverse_held_out`; refitted folds solve their own), not the fitted
    inverse's that starts it.

    Raises the :class:`CalibrationError` of a fold's fit when a fold cannot be fitted.
    """
    U = data.flat()[0]
    if params.method == "poly":
        closed = _poly
    elif params.method == "radial":
        closed = _radial
    elif (
        params.method == "combined"
        and params.residual_interpolant == "tps"
        and U.shape[0] > THIN_PLATE_REFIT_NODES
    ):
        closed = _thin_plate
    else:
        return _refit(data, params)
    forward, fitted_inverse, how = closed(data, params)
    # The fitted inverse's closed form only where it is the one used.
    inverse = (
        exact_inverse_held_out(fit_model(data, params), data, forward)
        if params.inverse == "exact"
        else fitted_inverse()
    )
    _, _, _, rows, cols = data.flat()
    return CrossValidation(forward, inverse, rows, cols, how, data.shape)


#: A closed-form (or linearised) cross-validation: the forward held-out residuals (µm),
#: the fitted inverse's (device units) when asked for, and how they were made.
ClosedForm = tuple[FloatArray, Callable[[], FloatArray], str]


#: Central-difference step of the forward map's Jacobian, as a share of the plate's
#: extent in device units.
JACOBIAN_STEP = 1e-6


def forward_jacobian(model: CalibrationModel, U: FloatArray) -> FloatArray:
    """(n, 2, 2) ∂x/∂u of ``model``'s forward map at device points ``U`` (mm per device
    unit), by central differences: one rule for every method (a bilinear table's slope
    at a node is its neighbouring cells' mean)."""
    h = JACOBIAN_STEP * max(float(np.ptp(U[:, 0])), float(np.ptp(U[:, 1])), 1e-300)
    jac = np.empty((U.shape[0], 2, 2))
    for k in range(2):
        step = np.zeros(2)
        step[k] = h
        ahead = model.forward(U + step).points
        behind = model.forward(U - step).points
        jac[:, :, k] = (ahead - behind) / (2.0 * h)
    return jac


def inverse_jacobian(model: CalibrationModel, U: FloatArray) -> FloatArray:
    """(n, 2, 2) ∂u/∂x of ``model``'s exact inverse at the images of device points ``U``:
    the inverse of :func:`forward_jacobian` by its adjugate (not finite where the
    forward's slope is singular)."""
    jac = forward_jacobian(model, U)
    det = jac[:, 0, 0] * jac[:, 1, 1] - jac[:, 0, 1] * jac[:, 1, 0]
    adjugate = np.stack(
        [
            np.stack([jac[:, 1, 1], -jac[:, 0, 1]], axis=-1),
            np.stack([-jac[:, 1, 0], jac[:, 0, 0]], axis=-1),
        ],
        axis=1,
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.asarray(adjugate / det[:, None, None])


def exact_inverse_held_out(
    model: CalibrationModel, data: NodeData, forward_um: FloatArray
) -> FloatArray:
    """(n, 2) held-out residuals, device units, of the exact inverse, from the forward
    held-out residuals ``forward_um`` (µm): a fold's fit F₋ misses node i by
    r = x_i − F₋(u_i), so its exact inverse at x_i is u_i + J⁻¹ r to first order (J the
    forward's slope at the node) and the held-out residual u_i − F₋⁻¹(x_i) is −J⁻¹ r."""
    slope = inverse_jacobian(model, data.flat()[0])
    return np.asarray(-np.einsum("nck,nk->nc", slope, forward_um / UM_PER_MM))


#: Above this many nodes an interpolating thin-plate map's folds hold its base fixed and
#: take the spline's leave-out in closed form (the base's leverage is under 5 % there);
#: below, each fold is refitted, base and spline. A smoothing map's folds are always
#: refitted: its λ, chosen on the whole plate, knows the held-out nodes (a measuring table
#: 25 × 25 read once: 1.400 µm held out with the λ kept, 1.418 refitted, 1.411 for poly 1,
#: whose true error is the lower, 0.24 against 0.28).
THIN_PLATE_REFIT_NODES = 300


def _thin_plate(data: NodeData, params: FitParams) -> ClosedForm:
    """Held-out residuals of a base plus thin-plate map on a plate of more than
    :data:`THIN_PLATE_REFIT_NODES` nodes (below, each fold is refitted): the base fitted
    once and each fold's residuals the spline's through the other folds, in closed form
    (:func:`.models.thinplate.held_out`: one inverse of its system instead of a dense
    solve a fold)."""
    U, X, _, _, _ = data.flat()
    model = fit_model(data, params)
    assert isinstance(model, CombinedModel)
    folds = fold_ids(U.shape[0])
    b = model.forward_base(U)  # the forward map's sites: the base images
    fwd = thinplate.held_out(data.lattice, b, X - b, folds)

    def inverse() -> FloatArray:
        return thinplate.held_out(data.lattice, X, U - model.inverse_base(X), folds)

    return fwd * UM_PER_MM, inverse, "closed form"


def projection_residuals(Q: FloatArray, values: FloatArray) -> FloatArray:
    """(m, c) weighted least-squares residuals of weighted ``values`` on the design whose
    orthonormal basis is ``Q``: their part outside its span, (I − Q Qᵀ) y."""
    return np.asarray(values - Q @ (Q.T @ values))


def held_out_residuals(Q: FloatArray, ew: FloatArray, folds: NDArray[np.int64]) -> FloatArray:
    """(I − H_FF)⁻¹ e_F per fold, for weighted residuals ``ew`` (m, c) of the rows of a
    weighted design with orthonormal basis ``Q`` (m, p); NaN for a fold the rest cannot
    predict (leverage 1).

    By Woodbury, (I − Q_F Q_Fᵀ)⁻¹ = I + Q_F (I − Q_Fᵀ Q_F)⁻¹ Q_Fᵀ: a p × p system per fold
    instead of one the size of the fold, all folds' systems solved as one batch.
    """
    k = int(folds.max()) + 1
    p = Q.shape[1]
    sizes = np.bincount(folds, minlength=k)
    if not sizes.all():
        return _held_out_by_fold(Q, ew, folds)
    order = np.argsort(folds, kind="stable")
    q, e = Q[order], ew[order]
    if sizes.max() <= SMALL_FOLD:
        # Each fold's Q_Fᵀ Q_F and Q_Fᵀ e_F as sums of its rows' outer products.
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        gram = np.add.reduceat(q[:, :, None] * q[:, None, :], starts, axis=0)
        rhs = np.add.reduceat(q[:, :, None] * e[:, None, :], starts, axis=0)
    else:  # a few large folds: one product each
        bounds = np.cumsum(sizes)
        gram = np.empty((k, p, p))
        rhs = np.empty((k, p, ew.shape[1]))
        for f, (a, b) in enumerate(zip(bounds - sizes, bounds, strict=True)):
            gram[f] = q[a:b].T @ q[a:b]
            rhs[f] = q[a:b].T @ e[a:b]
    inner = np.eye(p) - gram
    try:
        lower = np.linalg.cholesky(inner)
    except np.linalg.LinAlgError:  # a fold not positive definite: fold by fold
        return _held_out_by_fold(Q, ew, folds)
    # A pivot near 0: the fold holds a direction no other node constrains.
    fine = np.min(np.diagonal(lower, axis1=1, axis2=2) ** 2, axis=1) > MIN_PIVOT2
    inner[~fine] = np.eye(p)  # solved harmlessly, then dropped
    x = np.linalg.solve(inner, rhs)  # (k, p, c)
    out = ew + np.einsum("ip,ipc->ic", Q, x[folds])
    out[~fine[folds]] = np.nan
    return np.asarray(out)


#: Folds of at most this many rows (leave-one-out) have their Gram matrices summed
#: from the rows' outer products at once; larger ones take one product each.
SMALL_FOLD = 4


def _held_out_by_fold(Q: FloatArray, ew: FloatArray, folds: NDArray[np.int64]) -> FloatArray:
    """:func:`held_out_residuals`, one fold at a time (large designs, or a fold whose
    system is not positive definite)."""
    out = np.full_like(ew, np.nan)
    p = Q.shape[1]
    for f in range(int(folds.max()) + 1):
        idx = np.flatnonzero(folds == f)
        QF = Q[idx]
        inner = np.eye(p) - QF.T @ QF
        factor = dense.cholesky(inner, min_pivot2=MIN_PIVOT2)
        # Not positive definite, or a pivot near 0: the fold holds a direction no
        # other node constrains.
        if factor is None:
            continue
        e = ew[idx]
        out[idx] = e + QF @ dense.cho_solve(factor, QF.T @ e)
    return out


def _orthonormal(design: FloatArray) -> FloatArray:
    q, _ = np.linalg.qr(design)
    return q


def _poly(data: NodeData, params: FitParams) -> ClosedForm:
    model = fit_model(data, params)  # refused here, with the fit's own message
    U, X, w, _, _ = data.flat()
    sw = np.sqrt(w)
    folds = fold_ids(U.shape[0])
    # Forward: the least-squares residuals themselves, by projection (the same to
    # rounding as the model's, and bit for bit the misplaced-cross test's first round).
    Q = weighted_basis(U, w, params.degree)
    fwd = held_out_residuals(Q, projection_residuals(Q, X * sw[:, None]), folds) / sw[:, None]

    def inverse() -> FloatArray:  # the model's fitted inverse
        res = (U - model.inverse(X).points) * sw[:, None]
        return held_out_residuals(weighted_basis(X, w, params.degree), res, folds) / sw[:, None]

    return fwd * UM_PER_MM, inverse, "closed form"


def _radial(data: NodeData, params: FitParams) -> ClosedForm:
    U, X, w, _, _ = data.flat()
    n = U.shape[0]
    folds = np.tile(fold_ids(n), 2)  # rows: every node's x, then its y; a fold holds both

    def held(inputs: FloatArray, outputs: FloatArray, what: str) -> FloatArray:
        # the same fit as fit_model's (memoised)
        fit = fit_lens_of(params, inputs, outputs, w, what)
        r = held_out_residuals(_orthonormal(fit.jacobian), fit.weighted_residuals[:, None], folds)
        r = r[:, 0] / fit.sqrt_weights
        return np.stack([r[:n], r[n:]], axis=1) * fit.output_scale

    return (
        held(U, X, "radial forward") * UM_PER_MM,
        lambda: held(X, U, "radial inverse"),
        ("linearised"),
    )


def _refit(data: NodeData, params: FitParams) -> CrossValidation:
    U, X, _, rows, cols = data.flat()
    folds = fold_ids(U.shape[0])
    fwd = np.full_like(U, np.nan)
    inv = np.full_like(U, np.nan)
    for f in range(int(folds.max()) + 1):
        idx = np.flatnonzero(folds == f)
        model: CalibrationModel = fit_model(data.without(rows[idx], cols[idx]), params)
        fwd[idx] = (X[idx] - model.forward(U[idx]).points) * UM_PER_MM
        inv[idx] = U[idx] - model.inverse(X[idx]).points
    if params.method == "interp":
        full = fit_model(data, params)
        assert isinstance(full, GridModel)
        fwd, inv = _with_cells(full, fwd, inv, rows, cols)
    return CrossValidation(fwd, inv, rows, cols, "refit", data.shape)


def _with_cells(
    model: GridModel,
    fwd: FloatArray,
    inv: FloatArray,
    rows: NDArray[np.int64],
    cols: NDArray[np.int64],
) -> tuple[FloatArray, FloatArray]:
    """interp's held-out residuals with its cells' error between the nodes added in
    quadrature (sign kept). A held-out node is filled by the hole filling (a cubic and its
    neighbours' residuals), which follows the map's curvature; the cells between the
    present nodes cut it, and no node shows that (poly3-barrel 9 × 13 read once: 1.43 µm
    held out, 4.76 true)."""
    out = []
    for res, direction, unit in ((fwd, "forward", UM_PER_MM), (inv, "inverse", 1.0)):
        cells = model.between_node_error2(direction)[rows, cols] * unit**2
        out.append(np.copysign(np.sqrt(res**2 + cells), res))
    return out[0], out[1]


#: Readings a plate needs before whole repetitions are held out: with two, each fold
#: would fit on one reading, whose noise a spline's smoothing cannot know.
MIN_REPETITIONS = 3
#: A plate read more often is cut into this many groups of repetitions (each a refit
#: of every candidate checked: auto on 3,773 nodes read 10 times takes 5.1 s, 5.5 with 10).
MAX_REPETITION_FOLDS = 5


def repetition_groups(repetitions: int) -> list[list[int]]:
    """The repetitions held out together: one each, or every k-th of k groups."""
    k = min(repetitions, MAX_REPETITION_FOLDS)
    return [list(range(g, repetitions, k)) for g in range(k)]


@dataclass(frozen=True)
class HeldOutReadings:
    """One group of repetitions held out: the residuals at every node of the candidate
    fitted on the means of the other readings, against the held-out readings' mean —
    forward in mm, inverse in device units, NaN where a node has no held-out reading —
    and how many held-out readings each node has."""

    forward: FloatArray  # (rows, cols, 2)
    inverse: FloatArray  # (rows, cols, 2)
    readings: NDArray[np.int64]  # (rows, cols)


def held_out_readings(
    measurement: Measurement, params: FitParams, keep: BoolArray | None = None
) -> list[HeldOutReadings]:
    """Each group of :func:`repetition_groups` held out once; ``keep`` (rows, cols): the
    nodes the fits may use (default: every node measured; a calibration's misplaced
    crosses are left out)."""
    X = NodeData.of_measurement(measurement, params.weights).lattice.nodes()
    out = []
    for group in repetition_groups(measurement.repetitions):
        train = Measurement(measurement.plate, np.delete(measurement.samples, group, axis=0))
        data = NodeData.of_measurement(train, params.weights)
        if keep is not None:
            r, c = np.nonzero(data.valid & ~keep)
            if r.size:
                data = data.without(r, c)
        model = fit_model(data, params)
        readings = measurement.samples[group]
        seen = np.asarray(np.isfinite(readings).all(axis=-1))
        n_seen = seen.sum(axis=0)
        ok: NDArray[np.bool_] = n_seen > 0
        held = np.where(seen[..., None], readings, 0.0).sum(axis=0)[ok] / n_seen[ok][:, None]
        fwd = np.full((*ok.shape, 2), np.nan)
        inv = np.full((*ok.shape, 2), np.nan)
        fwd[ok] = X[ok] - model.forward(held).points
        inv[ok] = held - model.inverse(X[ok]).points
        out.append(HeldOutReadings(fwd, inv, n_seen))
    return out


def repetition_errors(measurement: Measurement, params: FitParams) -> FloatArray:
    """(rows, cols) mean squared forward error, µm², with whole repetitions held out.

    Each fold fits on the means of the other repetitions — every node present, the
    plate as dense as the calibration's — and judges |x − f(u_held)| at every node
    against the mean of the held-out readings (which carries their noise, the same
    for every candidate). NaN where a node has no held-out reading. Node folds leave
    a gap two steps wide around the held-out node instead, where an interpolating
    candidate is judged at half the density it will be used at.
    """
    total = np.zeros(measurement.plate.shape)
    count = np.zeros(measurement.plate.shape)
    for group in held_out_readings(measurement, params):
        sq = np.sum((group.forward * UM_PER_MM) ** 2, axis=-1)
        ok = np.isfinite(sq)
        total[ok] += sq[ok]
        count[ok] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.nan)


__all__ = [
    "MIN_PIVOT2",
    "MIN_REPETITIONS",
    "CalibrationError",
    "CrossValidation",
    "cross_validate",
    "fold_ids",
    "held_out_readings",
    "held_out_residuals",
    "repetition_errors",
    "scheme",
]
