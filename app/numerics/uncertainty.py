"""Trust in a calibration: the standard uncertainty of a transformed point.

Uncertainty (SPEC 4.7; GUM standard uncertainty, 1σ, per output coordinate). The
error of a transformed point is the fitted transform's error there: the measurement
noise the fit propagates, plus the model's own error where it cannot follow the
device. Per output coordinate c and plate node i,

    u_c(i)² = σ_c² · h_i + b_c²,

- σ_c² the variance of the node readings the fit sees (the node means): pooled from
  the repetitions' variances where the plate was measured more than once, otherwise
  from the second differences along rows and columns of the residuals of a low-degree
  fit and of the calibration's own or its fitted base's (a smooth distortion has almost
  none, noise has Var = 6σ²), the rough end of the low-degree residuals' spectrum
  (:func:`.noise.spectral_noise`: a distortion smooth at the plate step has little there, where
  second differences read its curvature) and, for a poly or radial calibration, its
  residuals' mean square over their degrees of freedom: the smallest, pooled with those
  that agree with it within their sampling errors (:func:`.noise.pooled_noise`); in the
  forward direction mapped to plate mm at each node through the calibration's own slope
  there (:func:`node_noise_mm`);
- h_i the leverage of node i: exact for the polynomial (the hat matrix of its
  weighted design) and the radial model (of its Jacobian at the solution); for the
  refitted methods, the mean leverage the cross-validation implies
  (h̄ = 1 − Σ e_fit·e_cv / Σ e_cv², exact for a linear smoother; 1 for interpolation;
  for a smoothing spline or thin-plate map the base's leverage plus the noise the
  smoother keeps, diag(S Sᵀ);
  in σ_c² h_i of a map through every node, the mean share of a node's noise its
  interpolant carries between the nodes, :data:`.model_error.BETWEEN_NOISE_SHARE`);
- b_c(i)² the model error at node i, the larger of two views of the cross-validation:
  the held-out residuals smoothed over the plate (λ by GCV) and squared, less the
  share of their noise the smoothing keeps (diag(S Sᵀ) σ²(1 + h)) — a model's error is
  spatially coherent and survives the smoothing, the noise mostly does not — and the
  plate-wide excess of the held-out residuals over the noise (E e_cv² = σ² +
  Var(prediction) + bias², so mean e_cv² − σ²(1 + mean h)), counted only beyond two of
  its standard errors; the second catches an error that varies faster than the plate step,
  which no smoothing keeps. For a polynomial calibration also the misfit the polynomial
  two degrees higher sees (the mean square of their difference at the nodes less its
  noise kσ²/n, beyond its standard error σ²√(2k)/n: k extra terms resolve a misfit they
  can follow √(n/k) times finer than the held-out residuals, whose noise fills all n
  nodes); for a radial calibration the misfit four more radial terms see, scaled to
  the energy they find beyond their noise, over each node's cell, not at the node
  alone (:func:`.model_error._nested_radial`: on a coarse plate the fit bends to the
  nodes and misses most between them), the other views then seeing only what the
  richer model leaves in the held-out residuals. Then what those
  views and the noise leave unexplained, by three more: each node and each 3 × 3
  neighbourhood (:func:`.model_error.local_excess`, within a budget of false
  detections), and the cosine spectrum of the held-out residuals, where a periodic
  error below every node's noise gathers (:func:`.model_error.spectral_excess`). For a bilinear
  table through every node (combined, k = 1; interp's table of the readings) at most its
  error between the nodes estimated a posteriori (its difference from the bicubic spline
  through the same values): held-out nodes judge such a map across a
  gap of two steps, it is used across one, and the gap overstated its error 2×. For any
  other residual map (a spline, a coarser table) on a plate read at least
  three times, at most what held-out readings show at full density
  (:func:`held_out_reading_error2`, less the noise term): a spline on a film scanner read
  five times was over-stated 3× by the gap; those judge it at the nodes, so a smoothing
  map adds its error between them (:func:`.model_error.smoothing_map_between`).

The node values are tabulated on the plate lattice (``UncertaintyMap``) and
interpolated bilinearly at the plate position of a point — the output of a forward
transform, the input of an inverse one — extended outside the plate by its edge cells
and never below its smallest node value: one table lookup per
point, paid only when asked for, and exported with the model.

The noise estimates are :mod:`.noise`'s, the views of the model's error
:mod:`.model_error`'s; the misplaced-cross test that runs before is :mod:`.outliers`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import kernel_calls
from .crossval import MIN_REPETITIONS, CrossValidation, held_out_readings
from .errors import CalibrationError
from .gaps import missing_node_leverage
from .lattice import Lattice, NodeData
from .model_error import (
    LOCAL_BUDGET,
    between_nodes,
    between_noise_share,
    interpolates_every_node,
    local_excess,
    nested_excess,
    plate_excess,
    radial_views,
    smoothing_map_between,
    spectral_excess,
    systematic,
)
from .models import CalibrationModel
from .models.combined import CombinedModel
from .models.residual import grid_smoother, harmonic_fill
from .models.thinplate import kept_noise
from .noise import NoiseEstimate, device_scale, lattice_smoothed, poly_leverage, radial_leverage
from .params import FitParams
from .plate import Measurement
from .report import UM_PER_MM

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]


@dataclass(frozen=True, eq=False)
class UncertaintyMap:
    """Standard uncertainty at the plate nodes of one direction, interpolated between.

    ``values`` (rows, cols, 2): u_x, u_y (forward, mm) or u_u, u_v (inverse, device
    units) at each node.
    """

    lattice: Lattice
    values: FloatArray

    def __post_init__(self) -> None:
        values = np.ascontiguousarray(self.values, dtype=np.float64)
        values.setflags(write=False)
        object.__setattr__(self, "values", values)
        floor = np.nanmin(values.reshape(-1, 2), axis=0)
        floor.setflags(write=False)
        object.__setattr__(self, "_floor", floor)

    def at(self, plate_points: FloatArray, results: FloatArray | None = None) -> FloatArray:
        """(N, 2) uncertainty at (N, 2) plate positions (mm), NaN where a row of the
        (N, 2) ``results`` (default: ``plate_points``) is NaN: a point with no result
        has no uncertainty.

        Outside the plate the edge cells' bilinear maps extend (the uncertainty grows
        away from the plate where they rise), never below the smallest node value.
        One compiled pass (``lookupkernels.uncertainty_at``).
        """
        pts = np.ascontiguousarray(plate_points, dtype=np.float64)
        res = pts if results is None else np.ascontiguousarray(results, dtype=np.float64)
        floor = self._floor  # type: ignore[attr-defined]
        return kernel_calls.uncertainty_at(pts, res, self.lattice, self.values, floor)

    @property
    def largest(self) -> float:
        return float(np.nanmax(np.hypot(self.values[..., 0], self.values[..., 1])))

    def to_dict(self) -> dict[str, Any]:
        return {"values": self.values.tolist()}

    @classmethod
    def from_dict(cls, lattice: Lattice, d: dict[str, Any]) -> UncertaintyMap:
        return cls(lattice, np.array(d["values"], dtype=np.float64))


@dataclass(frozen=True, eq=False)
class Uncertainty:
    """Both directions' maps and how they were made."""

    forward: UncertaintyMap  # mm
    inverse: UncertaintyMap  # device units
    info: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {
            "forward": {**self.forward.to_dict(), "unit": "mm", **self.info["forward"]},
            "inverse": {**self.inverse.to_dict(), "unit": "device", **self.info["inverse"]},
            "noise_source": self.info["noise_source"],
            "evaluation": (
                "bilinear interpolation of the node values on the plate lattice at the "
                "point's plate position (forward: the transformed point, inverse: the "
                "input); outside the plate the edge cells' bilinear maps extend, never "
                "below the smallest node value (per coordinate)"
            ),
        }

    @classmethod
    def from_dict(cls, lattice: Lattice, d: dict[str, Any]) -> Uncertainty:
        info: dict[str, Any] = {"noise_source": d.get("noise_source")}
        for name in ("forward", "inverse"):
            info[name] = {k: v for k, v in d[name].items() if k not in ("values", "unit")}
        return cls(
            UncertaintyMap.from_dict(lattice, d["forward"]),
            UncertaintyMap.from_dict(lattice, d["inverse"]),
            info,
        )


def _mean_leverage(fit_res: FloatArray, cv_res: FloatArray) -> FloatArray:
    """(2,) h̄ = 1 − Σ e_fit e_cv / Σ e_cv² per coordinate (linear smoother identity)."""
    ok = np.isfinite(cv_res).all(axis=1) & np.isfinite(fit_res).all(axis=1)
    num = np.sum(fit_res[ok] * cv_res[ok], axis=0)
    den = np.sum(cv_res[ok] ** 2, axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        h = 1.0 - np.where(den > 0, num / den, 0.0)
    return np.clip(h, 0.0, 1.0)


def _residual_noise(
    residuals: FloatArray, leverage: FloatArray, noise: NoiseEstimate
) -> NoiseEstimate:
    """``noise`` with the residuals' mean square over their degrees of freedom,
    Σ e² / Σ (1 − h), per coordinate, pooled in.

    A plate read once, fitted by a model of few parameters (poly, radial): the residuals
    of the fit itself are the fullest estimate of the noise where the model fits (2n − p
    degrees of freedom, against the few, overlapping second differences of a 5 × 7
    plate, which read a lens plate's noise up to 2× high); a misfit inflates them, never
    deflates them (see :func:`.noise.pooled_noise`)."""
    ok = np.isfinite(residuals).all(axis=1)
    dof = np.sum(1.0 - leverage[ok], axis=0)
    if ok.sum() < 3 or not np.all(dof >= 1.0):
        return noise
    own = np.sum(residuals[ok] ** 2, axis=0) / dof
    return noise.with_part(own, dof, "the fit's residuals")


def _smoother_leverages(
    model: CalibrationModel, data: NodeData, params: FitParams
) -> tuple[FloatArray, FloatArray]:
    """(n, 2) variance factors of a base map plus a smoothing residual map, forward and
    inverse: the base's leverage plus the noise the smoother keeps, diag(S Sᵀ) at its λ.
    A smoother keeps less of the noise than its leverage says (S Sᵀ ≤ S), and the mean
    leverage a cross-validation implies counts the error across its folds' gaps too (a
    thin-plate map on a random field read once: 0.27 against 0.44, over-stated 1.7×).
    The spline's diag(S Sᵀ) is an upper bound (it shares its bilinear part with the
    base); the thin-plate map's is taken beyond its affine part, which the base fitted
    (:func:`.models.thinplate.kept_noise`)."""
    assert isinstance(model, CombinedModel)
    U, X, w, rows, cols = data.flat()
    thin_plate = params.residual_interpolant == "tps-smooth"
    # a thin-plate map's sites: the forward one's are the base images
    forward_sites = model.forward_base(U) if thin_plate else U
    out = []
    for inputs, outputs, sites, table, what in (
        (U, X, forward_sites, model.forward_table, "combined forward radial"),
        (X, U, X, model.inverse_table, "combined inverse radial"),
    ):
        if params.combined_base == "radial":
            h = radial_leverage(inputs, outputs, w, params, what)
        else:
            h = poly_leverage(inputs, w, params.degree)
        smoothing = getattr(table, "smoothing", None) or {}
        for c, name in enumerate(("x", "y")):
            lam = smoothing.get(name, {}).get("lambda")
            if lam is None:
                continue
            if thin_plate:
                h[:, c] += kept_noise(data.lattice, sites, float(lam))
            else:
                h[:, c] += grid_smoother(*data.shape).variance_factor(float(lam))[rows, cols]
        out.append(np.clip(h, 0.0, 1.0))
    return out[0], out[1]


def _leverages(
    model: CalibrationModel,
    data: NodeData,
    params: FitParams,
    fit_res: tuple[FloatArray, FloatArray],
    cv: CrossValidation,
) -> tuple[FloatArray, FloatArray]:
    """(n, 2) leverage of each valid node, forward and inverse."""
    U, X, w, _, _ = data.flat()
    try:
        if params.method == "poly":
            return poly_leverage(U, w, params.degree), poly_leverage(X, w, params.degree)
        if params.method == "radial":
            return (
                radial_leverage(U, X, w, params, "radial forward"),
                radial_leverage(X, U, w, params, "radial inverse"),
            )
        smoothing = params.residual_interpolant in ("spline", "tps-smooth")
        if params.method == "combined" and smoothing and not interpolates_every_node(model):
            return _smoother_leverages(model, data, params)
    except CalibrationError:
        pass
    n = U.shape[0]
    hf = _mean_leverage(fit_res[0], cv.forward / UM_PER_MM)
    hi = _mean_leverage(fit_res[1], cv.inverse)
    return np.tile(hf, (n, 1)), np.tile(hi, (n, 1))


def node_noise_mm(model: CalibrationModel, data: NodeData, noise_u: FloatArray) -> FloatArray:
    """(n, 2) the node readings' noise variance in plate mm² at each valid node: the
    device-unit variance through the calibration's own slope there, Σ_k J_ck² σ_k², J by
    central differences of its forward map; the affine fit's slope
    (:func:`.noise.device_scale`) where that is not finite.

    A camera's slope varies over the field by its distortion (a wide-angle lens: ±15 %
    between centre and corner), and with one affine scale the noise of the held-out
    residuals was under-stated off the centre, its excess read as a model error (brown-
    wide 9 × 13 read five times: 0.15–0.21 µm "model error" on two seeds of six, RMS of
    error / uncertainty 0.39 and 0.57)."""
    U = data.flat()[0]
    step = 1e-5 * float(np.ptp(U, axis=0).max() or 1.0)
    dx, dy = np.array([step, 0.0]), np.array([0.0, step])
    probes = np.concatenate([U + dx, U - dx, U + dy, U - dy])
    out = model.forward(probes).points.reshape(4, U.shape[0], 2)
    jac = np.stack([out[0] - out[1], out[2] - out[3]], axis=-1) / (2.0 * step)  # (n, c, k)
    noise = np.einsum("nck,k->nc", jac**2, np.asarray(noise_u, dtype=np.float64))
    finite = np.isfinite(noise)
    if finite.all():  # the affine fit only where a slope is missing
        return np.asarray(noise)
    affine = (device_scale(data) ** 2) @ noise_u
    return np.asarray(np.where(finite, noise, affine[None, :]))


def held_out_reading_error2(
    measurement: Measurement, data: NodeData, params: FitParams, noise_u: FloatArray
) -> tuple[FloatArray, FloatArray] | None:
    """(n, 2) squared error at each valid node of ``data``, forward (mm²) and inverse
    (device units²), as held-out repetitions show it: the method fitted at full density
    on all but a group of readings, judged against the held-out ones. E r² = e² +
    Var(held-out mean): the mean over the groups less the held-out readings' noise
    (``noise_u``, the node means' variance, scaled to the readings held out), smoothed
    over the plate (GCV) and never below 0. None where the plate was read fewer than
    :data:`MIN_REPETITIONS` times or where a group's fit fails.

    A residual map through every node is judged by held-out nodes across a gap of two
    steps; held-out readings judge it where it is used, at the nodes of a full plate.
    """
    if measurement.repetitions < MIN_REPETITIONS:
        return None
    _, _, _, rows, cols = data.flat()
    try:
        groups = held_out_readings(measurement, params, keep=data.valid)
    except CalibrationError:  # a group's fit fails (too few nodes left): no bound
        return None
    per_reading = noise_u[None, :] * measurement.counts[rows, cols][:, None]  # (n, 2)
    to_mm = device_scale(data) ** 2
    out = []
    for direction in ("forward", "inverse"):
        total = np.zeros((rows.size, 2))
        count = np.zeros((rows.size, 1))
        for g in groups:
            res = getattr(g, direction)[rows, cols]
            ok = np.isfinite(res).all(axis=1)
            held = per_reading[ok] / g.readings[rows, cols][ok][:, None]
            if direction == "forward":
                held = held @ to_mm.T
            total[ok] += res[ok] ** 2 - held
            count[ok] += 1
        seen = count[:, 0] > 0
        if seen.sum() < 4:
            return None
        z, _ = lattice_smoothed(data.shape, rows[seen], cols[seen], total[seen] / count[seen])
        out.append(np.maximum(0.0, z[rows, cols]))
    return out[0], out[1]


def uncertainty_of(
    model: CalibrationModel,
    data: NodeData,
    params: FitParams,
    cv: CrossValidation,
    reading: NoiseEstimate,
    held_readings: tuple[FloatArray, FloatArray] | None = None,
) -> Uncertainty:
    """The uncertainty maps of a fitted calibration (see the module docstring).

    ``held_readings``: :func:`held_out_reading_error2` of a residual map that does not
    reach every node bilinearly (a spline, a coarser table) on a plate
    read often enough; it bounds the model error held-out nodes show."""
    U, X, w, rows, cols = data.flat()
    fit_fwd = X - model.forward(U).points
    fit_inv = U - model.inverse(X).points
    h_fwd, h_inv = _leverages(model, data, params, (fit_fwd, fit_inv), cv)
    if reading.parts and params.method in ("poly", "radial"):
        reading = _residual_noise(fit_inv, h_inv, reading)
    noise_u = reading.variance
    # Device-unit noise in plate mm at each node: through the calibration's own slope
    # there; (n, 2) per node and coordinate, as the inverse's (uniform) is made too.
    noise_x = node_noise_mm(model, data, noise_u)
    noise_dev = np.broadcast_to(np.asarray(noise_u, dtype=np.float64), noise_x.shape)
    # A polynomial's model error as the polynomial two degrees higher sees it.
    nested: list[FloatArray | None] = (
        [None, None]
        if params.method != "poly"
        else [
            nested_excess(U, fit_fwd, w, params.degree, noise_x.mean(axis=0)),
            nested_excess(X, fit_inv, w, params.degree, noise_dev.mean(axis=0)),
        ]
    )
    # A radial map's as more radial terms see it; the other views then see what those
    # leave in the held-out residuals (their views of the same misfit at the nodes, each
    # noisy, would otherwise be taken at their largest).
    explained: list[FloatArray | float] = [0.0, 0.0]
    if params.method == "radial":
        repeated = reading.source == "repetitions"
        views = radial_views(model, data, params, noise_x, noise_dev, repeated)
        for k, view in enumerate(views):
            if view is not None:
                nested[k], explained[k] = view.error2, view.at_nodes
    gap_leverage = missing_node_leverage(data, params)
    maps: list[UncertaintyMap] = []
    info: dict[str, Any] = {}
    for k, (name, noise, h, cv_res) in enumerate(
        (
            ("forward", noise_x, h_fwd, cv.forward / UM_PER_MM - explained[0]),
            ("inverse", noise_dev, h_inv, cv.inverse - explained[1]),
        )
    ):
        # Either view of the model error can miss what the other sees: a coherent local
        # misfit below the plate-wide significance, or an error that varies faster
        # than the plate step (the smoothing cannot keep it; the plate-wide excess does).
        # A held-out residual's noise: the reading's and the prediction's, σ²(1 + h).
        held_var = noise * (1.0 + h)
        excess = plate_excess(cv_res, held_var, reading.dof)
        bias2 = np.maximum(systematic(cv_res, data, rows, cols, held_var), excess[None, :])
        seen = nested[k]
        if seen is not None:
            bias2 = np.maximum(bias2, seen if seen.ndim == 2 else seen[None, :])
        # The local and spectral views test what the noise and the plate-wide views
        # leave unexplained (the largest of several noisy views of one model error is
        # biased high); each local view may add a tenth of the noise term in false
        # detections where the model is exact.
        known = held_var + bias2
        budget = LOCAL_BUDGET * float(h.mean())
        for radius in (0, 1):
            local = local_excess(cv_res, data.shape, rows, cols, held_var, known, radius, budget)
            bias2 = np.maximum(bias2, local)
        bias2 = np.maximum(bias2, spectral_excess(cv_res, data.shape, rows, cols, known))
        between = between_nodes(model, name)
        if between is not None:
            # A residual map through every node: held-out nodes judge it across a gap
            # of two steps, the map is used across one; the gap's error bounds it.
            bias2 = np.minimum(bias2, between[rows, cols])
        elif held_readings is not None:
            # Any other residual map: held-out readings judge it at full density, at the
            # nodes; a smoothing map's error between them is estimated apart.
            at_nodes = np.maximum(0.0, held_readings[k] - noise * h)
            between_map = smoothing_map_between(model, name)
            if between_map is not None:
                at_nodes = at_nodes + between_map[rows, cols]
            bias2 = np.minimum(bias2, at_nodes)
        # A map through every node carries a node's whole noise at the node but less
        # between the nodes, where the points are: its mean share there.
        share = between_noise_share(model)
        node = np.sqrt(noise * (h if share is None else share) + bias2)
        table = np.full((*data.shape, 2), np.nan)
        table[rows, cols] = node
        valid = data.valid
        if not valid.all():
            for c in range(2):
                table[..., c] = harmonic_fill(table[..., c], valid)
            # A missing node: its neighbours' figures, and the noise the global part
            # carries there beyond theirs (a polynomial's missing corner: many times).
            extra = np.maximum(0.0, gap_leverage[0] - gap_leverage[1]) * noise.mean(axis=0)
            table[~valid] = np.sqrt(table[~valid] ** 2 + extra)
        maps.append(UncertaintyMap(data.lattice, table))
        scale = UM_PER_MM if name == "forward" else 1.0
        info[name] = {
            "figures_unit": "um" if name == "forward" else "device",
            "noise": (np.sqrt(noise.mean(axis=0)) * scale).tolist(),
            "model_error": (np.sqrt(bias2.mean(axis=0)) * scale).tolist(),
            "mean_leverage": h.mean(axis=0).tolist(),
            "largest": maps[-1].largest * scale,
        }
    info["noise_source"] = reading.source
    return Uncertainty(maps[0], maps[1], info)
