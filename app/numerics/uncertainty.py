"""Trust in a calibration: the uncertainty of a transformed point, and misplaced crosses.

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
  (:func:`spectral_noise`: a distortion smooth at the plate step has little there, where
  second differences read its curvature) and, for a poly or radial calibration, its
  residuals' mean square over their degrees of freedom: the smallest, pooled with those
  that agree with it within their sampling errors (:func:`pooled_noise`); in the
  forward direction mapped to plate mm at each node through the calibration's own slope
  there (:func:`node_noise_mm`);
- h_i the leverage of node i: exact for the polynomial (the hat matrix of its
  weighted design) and the radial model (of its Jacobian at the solution); for the
  refitted methods, the mean leverage the cross-validation implies
  (h̄ = 1 − Σ e_fit·e_cv / Σ e_cv², exact for a linear smoother; 1 for interpolation;
  for a smoothing spline or thin-plate map the base's leverage plus the noise the
  smoother keeps, diag(S Sᵀ);
  in σ_c² h_i of a map through every node, the mean share of a node's noise its
  interpolant carries between the nodes, :data:`BETWEEN_NOISE_SHARE`);
- b_c(i)² the model error at node i, the larger of two views of the cross-validation:
  the held-out residuals smoothed over the plate (λ by GCV) and squared, less the
  share of their noise the smoothing keeps (diag(S Sᵀ) σ²(1 + h)) — a model's error is
  spatially coherent and survives the smoothing, the noise mostly does not — and the
  plate-wide excess of the held-out residuals over the noise (E e_cv² = σ² +
  Var(prediction) + bias², so mean e_cv² − σ²(1 + mean h)), counted only beyond its own
  standard error; the second catches an error that varies faster than the plate step,
  which no smoothing keeps. For a polynomial calibration also the misfit the polynomial
  two degrees higher sees (the mean square of their difference at the nodes less its
  noise kσ²/n, beyond its standard error σ²√(2k)/n: k extra terms resolve a misfit they
  can follow √(n/k) times finer than the held-out residuals, whose noise fills all n
  nodes); for a radial calibration the misfit four more radial terms see, over each
  node's cell, not at the node alone (:func:`_nested_radial`: on a coarse plate the fit
  bends to the nodes and misses most between them), the other views then seeing only
  what the richer model leaves in the held-out residuals. Then what those views and the
  noise leave unexplained, by
  three more: each node and each 3 × 3 neighbourhood (:func:`_local_excess`, within a
  budget of false detections), and the cosine spectrum of the held-out residuals, where a periodic
  error below every node's noise gathers (:func:`_spectral_excess`). For a bilinear
  table through every node (combined, k = 1; interp's table of the readings) at most its
  error between the nodes estimated a posteriori (its difference from the bicubic spline
  through the same values): held-out nodes judge such a map across a
  gap of two steps, it is used across one, and the gap overstated its error 2×. For any
  other residual map (a spline, a coarser table) on a plate read at least
  three times, at most what held-out readings show at full density
  (:func:`held_out_reading_error2`, less the noise term): a spline on a film scanner read
  five times was over-stated 3× by the gap; those judge it at the nodes, so a smoothing
  map adds its error between them (:func:`_smoothing_map_between`).

The node values are tabulated on the plate lattice (``UncertaintyMap``) and
interpolated bilinearly at the plate position of a point — the output of a forward
transform, the input of an inverse one — extended outside the plate by its edge cells
and never below its smallest node value: one table lookup per
point, paid only when asked for, and exported with the model.

Misplaced crosses (SPEC 4.8). The nodes are tested with a parametric model (the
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
from scipy.fft import dctn
from scipy.ndimage import uniform_filter
from scipy.optimize import brentq
from scipy.stats import chi2
from scipy.stats import f as f_dist

from . import dense, kernel_calls
from .bases import n_terms, vander2d
from .crossval import (
    MIN_PIVOT2,
    MIN_REPETITIONS,
    CrossValidation,
    cross_validate,
    fold_ids,
    held_out_readings,
    held_out_residuals,
    inverse_jacobian,
    projection_residuals,
)
from .errors import CalibrationError
from .gaps import missing_node_leverage
from .lattice import Lattice, NodeData
from .models import CalibrationModel
from .models.combined import CombinedModel
from .models.grid import GridModel
from .models.radial import fit_radial_map
from .models.residual import (
    SPECTRAL_SHARE,
    PatchTable,
    ResidualTable,
    between_node_error2,
    grid_smoother,
    harmonic_fill,
    interpolant_error2,
)
from .models.thinplate import MAX_NODES as TPS_MAX_NODES
from .models.thinplate import kept_noise, passes_every_node, tps_table
from .params import FitParams
from .plate import Measurement
from .poly import Window, fit_poly, weighted_basis
from .report import UM_PER_MM
from .scope import content_key, shared

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]
#: Plate-level false-alarm rate of the misplaced-cross test on a clean plate.
ALPHA = 0.01
#: Consistency factor of the median absolute deviation for a normal distribution.
MAD_SCALE = 1.4826
#: Smallest scale of held-out residuals the test divides by, µm (0.1 nm).
SCALE_FLOOR_UM = 1e-4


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


# --------------------------------------------------------------------------- noise


@dataclass(frozen=True)
class NoiseEstimate:
    """(2,) variance of the node means in device units per coordinate, its degrees of
    freedom (what its own sampling error is judged by), where it came from, and the
    single-reading estimates it pools (none where the plate was read repeatedly)."""

    variance: FloatArray
    dof: FloatArray
    source: str
    parts: tuple[tuple[FloatArray, FloatArray, str], ...] = ()

    def with_part(self, variance: FloatArray, dof: FloatArray, source: str) -> NoiseEstimate:
        """The estimate with one more single-reading estimate pooled in."""
        return pooled_noise((*self.parts, (variance, dof, source)))


#: Single-reading estimates of the noise are pooled unless one exceeds the smallest by
#: more than this many standard errors of their log ratio.
NOISE_POOL_Z = 2.0


def pooled_noise(parts: tuple[tuple[FloatArray, FloatArray, str], ...]) -> NoiseEstimate:
    """Per coordinate, the smallest of the estimates ``parts`` (variance, dof, source)
    pooled, weighted by their degrees of freedom, with every other one that does not
    exceed it significantly (log ratio ≤ :data:`NOISE_POOL_Z` · √(2/ν₁ + 2/ν₂)).

    A systematic residue (a distortion the differences or the model cannot follow)
    inflates an estimate and never deflates it, so the smallest is the most faithful —
    but the smallest of several noisy estimates is biased low (the least of four read a
    plate's noise 10–20 % low), and every missing share of the noise came back as a
    model error: 0.4 µm on an exact polynomial read once. Estimates that agree within
    their sampling errors are averaged instead. The pooled degrees of freedom are the
    largest single estimate's (they share their readings)."""
    variance, dof = np.zeros(2), np.zeros(2)
    used: list[str] = []
    for c in range(2):
        v = np.array([p[0][c] for p in parts])
        n = np.maximum(np.array([p[1][c] for p in parts]), 1.0)
        good = np.isfinite(v) & (v > 0)
        if not good.any():  # noise-free readings: no estimate above 0
            variance[c], dof[c] = float(np.nanmax(np.append(v, 0.0))), 1.0
            used.append(parts[0][2])
            continue
        s = int(np.argmin(np.where(good, v, np.inf)))
        with np.errstate(divide="ignore", invalid="ignore"):
            keep = good & (np.log(v / v[s]) <= NOISE_POOL_Z * np.sqrt(2.0 / n + 2.0 / n[s]))
        variance[c] = float(np.sum(n[keep] * v[keep]) / np.sum(n[keep]))
        dof[c] = float(n[keep].max())
        used += [parts[j][2] for j in np.flatnonzero(keep)]
    return NoiseEstimate(variance, dof, _listed(list(dict.fromkeys(used))), tuple(parts))


def _listed(names: list[str]) -> str:
    """ "a", "a and b", "a, b and c"."""
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


def reading_noise(
    measurement: Measurement, data: NodeData, own_residuals: FloatArray | None = None
) -> NoiseEstimate:
    """The node means' noise in device units (see :class:`NoiseEstimate`).

    ``own_residuals`` (rows, cols, 2): the calibration's inverse residuals (device
    units, NaN where missing), a second single-reading estimate when the model does
    not interpolate (see :func:`difference_noise`).
    """
    counts = measurement.counts
    repeated = data.valid & (counts >= 2)
    if measurement.repetitions >= 2 and repeated.sum() >= 3:
        var = measurement.variance[repeated] / counts[repeated][:, None]
        dof = float(np.sum(counts[repeated] - 1))
        return NoiseEstimate(np.nanmean(var, axis=0), np.full(2, dof), "repetitions")
    low = _low_degree_residuals(data)
    parts = [(v, n, "second differences") for v, n in difference_noise(low)]
    if own_residuals is not None and np.nanmax(np.abs(own_residuals)) > 0:
        parts += [(v, n, "second differences") for v, n in difference_noise(own_residuals)]
    spectral = spectral_noise(low, data.valid)
    if spectral is not None:
        parts.append((*spectral, "the residuals' spectrum"))
    return pooled_noise(tuple(parts))


def spectral_noise(res: FloatArray, valid: BoolArray) -> tuple[FloatArray, FloatArray] | None:
    """Noise variance (2,) and degrees of freedom (2,) of a (rows, cols, 2) residual grid
    read off its spectrum (:meth:`.models.residual.GridSmoother.spectral_noise`): the
    rough end of the smoother's eigenbasis, where white noise spreads evenly and a
    smooth distortion puts little. Second differences take a smooth field's curvature
    for noise — a random field 7 steps long, 5 µm, read once with 0.2 µm noise: 1.6 µm
    — and the spectrum does not; None on a lattice too small for it."""
    smoother = grid_smoother(*valid.shape)
    out = []
    for c in range(2):
        filled = harmonic_fill(np.where(valid, res[..., c], 0.0), valid)
        v = smoother.spectral_noise(filled, valid)
        if v is None:
            return None
        out.append(v)
    dof = SPECTRAL_SHARE * float(valid.sum())
    return np.asarray(out), np.full(2, dof)


def _low_degree_residuals(data: NodeData) -> FloatArray:
    U, X, w, rows, cols = data.flat()
    deg = 1
    for candidate in (3, 2):
        if (
            np.unique(rows).size > candidate
            and np.unique(cols).size > candidate
            and rows.size > 3 * candidate * candidate
        ):
            deg = candidate
            break
    res = np.full((*data.shape, 2), np.nan)
    res[rows, cols] = U - fit_poly(X, U, w, deg, "legendre", what="noise estimate").poly(X)
    return res


#: Var of the mean of m squared second differences along a line, over 2σ⁴/m: adjacent
#: ones correlate −2/3, the next 1/6, and Cov(x², y²) = 2ρ²σ⁴.
DIFFERENCE_OVERLAP = 1.0 + 2.0 * ((2.0 / 3.0) ** 2 + (1.0 / 6.0) ** 2)
#: Squared second differences beyond this many robust variances are left out of the
#: mean (a misplaced cross, a kink); TRIMMED_SHARE is what the cut leaves of χ²(1)'s
#: mean, E[z²; |z| < 3] = 1 − 6φ(3)/(2Φ(3) − 1).
TRIM = 9.0
TRIMMED_SHARE = 0.973337


def difference_noise(res: FloatArray) -> list[tuple[FloatArray, FloatArray]]:
    """Noise variance (2,) and its degrees of freedom (2,) from second differences of a
    (rows, cols, 2) residual grid, along each axis with at least three of them.

    (r₋ − 2r + r₊)/√6 has the noise's variance and almost none of a smooth residue (a
    residue that varies along one axis only leaves the other clean: the pooling keeps
    the smaller where they differ). The mean of their squares without those beyond
    :data:`TRIM` robust variances (the median of χ²(1) is 0.4549 σ²), over
    :data:`TRIMMED_SHARE`: nearly the efficiency of the plain mean (the median alone has
    37 %), robust to a misplaced cross.
    """
    parts: list[tuple[FloatArray, FloatArray]] = []
    for axis in (0, 1):
        a = np.moveaxis(res, axis, 0)
        if a.shape[0] < 3:
            continue
        d2 = ((a[:-2] - 2 * a[1:-1] + a[2:]) / math.sqrt(6.0)).reshape(-1, 2)
        sq = d2[np.isfinite(d2).all(axis=1)] ** 2
        if sq.shape[0] < 3:
            continue
        robust = np.median(sq, axis=0) / 0.45494
        kept = sq <= TRIM * robust
        var = np.sum(np.where(kept, sq, 0.0), axis=0) / np.maximum(kept.sum(axis=0), 1)
        parts.append((var / TRIMMED_SHARE, kept.sum(axis=0) / DIFFERENCE_OVERLAP))
    if not parts:
        flat = res.reshape(-1, 2)
        count = np.isfinite(flat).all(axis=1).sum()
        parts.append((np.nanmean(flat**2, axis=0), np.full(2, max(float(count), 1.0))))
    return parts


# --------------------------------------------------------------------------- leverage


def _poly_leverage(inputs: FloatArray, w: FloatArray, degree: int) -> FloatArray:
    h = np.sum(weighted_basis(inputs, w, degree) ** 2, axis=1)
    return np.stack([h, h], axis=1)


def _radial_leverage(
    inputs: FloatArray, outputs: FloatArray, w: FloatArray, p: FitParams, what: str
) -> FloatArray:
    fit = fit_radial_map(inputs, outputs, w, p.radial_terms, p.tangential, what=what)
    q, _ = np.linalg.qr(fit.jacobian)
    h: FloatArray = np.sum(q**2, axis=1)
    n = inputs.shape[0]
    return np.stack([h[:n], h[n:]], axis=1)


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
    deflates them (see :func:`pooled_noise`)."""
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
            h = _radial_leverage(inputs, outputs, w, params, what)
        else:
            h = _poly_leverage(inputs, w, params.degree)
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
            return _poly_leverage(U, w, params.degree), _poly_leverage(X, w, params.degree)
        if params.method == "radial":
            return (
                _radial_leverage(U, X, w, params, "radial forward"),
                _radial_leverage(X, U, w, params, "radial inverse"),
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


# --------------------------------------------------------------------------- maps


def node_noise_mm(model: CalibrationModel, data: NodeData, noise_u: FloatArray) -> FloatArray:
    """(n, 2) the node readings' noise variance in plate mm² at each valid node: the
    device-unit variance through the calibration's own slope there, Σ_k J_ck² σ_k², J by
    central differences of its forward map; the affine fit's slope
    (:func:`device_scale`) where that is not finite.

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


def device_scale(data: NodeData) -> FloatArray:
    """(2, 2) Jacobian of the affine fit from device units to plate mm: a device-unit
    variance σ_u² is (J²) σ_u² in plate mm²."""
    U, X, w, _, _ = data.flat()
    return np.asarray(fit_poly(U, X, w, 1, "legendre", what="device scale").poly.jacobian(U[:1])[0])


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
        z, _ = _smoothed(data.shape, rows[seen], cols[seen], total[seen] / count[seen])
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
            _nested_excess(U, fit_fwd, w, params.degree, noise_x.mean(axis=0)),
            _nested_excess(X, fit_inv, w, params.degree, noise_dev.mean(axis=0)),
        ]
    )
    # A radial map's as more radial terms see it; the other views then see what those
    # leave in the held-out residuals (their views of the same misfit at the nodes, each
    # noisy, would otherwise be taken at their largest).
    explained: list[FloatArray | float] = [0.0, 0.0]
    if params.method == "radial":
        repeated = reading.source == "repetitions"
        views = _radial_views(model, data, params, noise_x, noise_dev, repeated)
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
        excess = _plate_excess(cv_res, held_var, reading.dof)
        bias2 = np.maximum(_systematic(cv_res, data, rows, cols, held_var), excess[None, :])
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
            local = _local_excess(cv_res, data.shape, rows, cols, held_var, known, radius, budget)
            bias2 = np.maximum(bias2, local)
        bias2 = np.maximum(bias2, _spectral_excess(cv_res, data.shape, rows, cols, known))
        between = _between_nodes(model, name)
        if between is not None:
            # A residual map through every node: held-out nodes judge it across a gap
            # of two steps, the map is used across one; the gap's error bounds it.
            bias2 = np.minimum(bias2, between[rows, cols])
        elif held_readings is not None:
            # Any other residual map: held-out readings judge it at full density, at the
            # nodes; a smoothing map's error between them is estimated apart.
            at_nodes = np.maximum(0.0, held_readings[k] - noise * h)
            between_map = _smoothing_map_between(model, name)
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


def _radial_views(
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


def _nested_excess(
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
#: ... counted where their energy exceeds its noise by this many standard errors.
NESTED_RADIAL_Z = 2.0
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
    :data:`NESTED_RADIAL_TERMS` more radial terms see it; None where the plate leaves
    the richer fit fewer than :data:`NESTED_RADIAL_DOF` residuals per parameter, or the
    fit fails. ``repeated``: ``noise`` is the repetitions' (else it was read off the
    residuals and second differences, which the misfit itself inflates: the test and
    the difference's noise variance then take the noise the richer fit leaves, as a
    nested F test does — a 120° fisheye on 5 × 7 read once, 2.1–2.6 under-stated with
    the pooled noise, whose energy 8.1 fell short of the bar of 9.7).

    The fit's residuals, whitened by their noise ``noise`` (n, 2), are fitted again by
    the linearised model with the extra radial coefficients. Where the extra terms'
    share of that fit exceeds its noise, χ²(K), by :data:`NESTED_RADIAL_Z` standard
    errors √(2K), the model error at a point is the richer fit's difference from the
    calibration there, squared, less that difference's noise variance; each node takes
    its mean over ``around`` (n, S, 2): S input points covering the node's cell. Else 0.
    With it, the difference at the nodes: what the other views need not see again.

    A lens whose radial profile the polynomial in r² cannot follow (an equidistant
    fisheye's arctangent) leaves a residual that oscillates along the radius, below a
    node's noise and changing sign from node to node, and largest between the radii the
    nodes sample: on a 5 × 7 plate twice the fit's residuals at the nodes (the fit bends
    to them). The richer radial polynomial follows it with few extra parameters, at the
    nodes and between them."""
    n = inputs.shape[0]
    try:
        fit = fit_radial_map(inputs, outputs, w, params.radial_terms, params.tangential, what=what)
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
    u_own, own = _orthonormal_factor(design[:, :p])
    u_rich, richer = _orthonormal_factor(design)
    # The extra terms' share: the richer fit's explained energy beyond the calibration's.
    explained = float(np.sum((u_rich.T @ b) ** 2))
    energy = explained - float(np.sum((u_own.T @ b) ** 2))
    # Read once, the noise comes from the residuals themselves, which the misfit
    # inflates: judged by what the richer fit leaves (the nested F test) instead.
    scale2, dof = 1.0, 2 * n - u_rich.shape[1]
    if not repeated:
        scale2 = max(float(b @ b) - explained, 0.0) / max(dof, 1)
        energy /= max(scale2, 1e-300)
    if energy <= _nested_bar(k, None if repeated else dof):
        return NestedView(np.zeros((n, 2)), np.zeros((n, 2)))
    # The calibration's residuals are (practically) orthogonal to its Jacobian: their
    # richer fit is the richer model's difference from the calibration, linearised.
    coef = richer @ (u_rich.T @ b)
    s = around.shape[1]
    at = fit.design_at(around.reshape(-1, 2), k)  # (2nS, p + k)
    diff = at @ coef
    # Nested least squares: the difference's noise is the difference of the variances.
    var = np.sum((at @ richer) ** 2, axis=1) - np.sum((at[:, :p] @ own) ** 2, axis=1)
    var = var * scale2
    excess = (np.maximum(0.0, diff**2 - var) * fit.output_scale**2).reshape(2, n, s)
    at_nodes = raw @ coef * fit.output_scale
    return NestedView(excess.mean(axis=2).T, at_nodes.reshape(2, n).T)


@lru_cache(maxsize=64)
def _nested_bar(k: int, dof: int | None) -> float:
    """The bar of the nested radial view's energy: χ²(k)'s mean plus
    :data:`NESTED_RADIAL_Z` standard errors with the noise known; with the noise from the
    richer fit's residuals (``dof`` of them) the same tail of k·F(k, dof), which is wider
    (χ²'s bar is passed 6 % of the time for 4.7 % at 52 residuals, 8 % at 20)."""
    bar = k + NESTED_RADIAL_Z * math.sqrt(2.0 * k)
    if dof is None:
        return bar
    return k * float(f_dist.isf(chi2.sf(bar, k), k, max(dof, 1)))


def _orthonormal_factor(a: FloatArray) -> tuple[FloatArray, FloatArray]:
    """a's thin SVD as (U, V Σ⁻¹), singular values below :data:`NESTED_RCOND` of the
    largest dropped: U's columns span a's, and a design row g has the fitted value
    g V Σ⁻¹ Uᵀ b with unit-noise variance |g V Σ⁻¹|²."""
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


def _between_nodes(model: CalibrationModel, direction: str) -> FloatArray | None:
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


def _smoothing_map_between(model: CalibrationModel, direction: str) -> FloatArray | None:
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


def _systematic(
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
    z, lambdas = _smoothed(data.shape, rows[ok], cols[ok], cv_res[ok])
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


def _plate_excess(cv_res: FloatArray, noise_var: FloatArray, noise_dof: FloatArray) -> FloatArray:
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


def _local_excess(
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


def _spectral_excess(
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


def _smoothed(
    shape: tuple[int, int], rows: IntArray, cols: IntArray, values: FloatArray
) -> tuple[FloatArray, tuple[float, float]]:
    """(rows, cols, 2) node values (k, 2) at (rows, cols) smoothed over the lattice, at
    every node (measured or not), and the smoothing λ per coordinate (GCV); read-only,
    made once per :func:`.scope.shared_results` scope (the misplaced-cross test's last
    round and the model-error estimate smooth the same held-out residuals when the
    test's reference is the calibration's own method)."""

    def smooth() -> tuple[FloatArray, tuple[float, float]]:
        valid = np.zeros(shape, dtype=bool)
        valid[rows, cols] = True
        smoother = grid_smoother(*shape)
        z = np.zeros((*shape, 2))
        lambdas = []
        for c in range(2):
            grid = np.zeros(shape)
            grid[rows, cols] = values[:, c]
            z[..., c], info = smoother.smooth(grid, valid)
            lambdas.append(float(info["lambda"]))
        z.setflags(write=False)
        return z, (lambdas[0], lambdas[1])

    return shared("smoothed", content_key(np.asarray(shape), rows, cols, values), smooth)


# --------------------------------------------------------------------------- outliers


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
        # (:func:`_systematic`; one smoothing for both within a fit where the scale is
        # uniform and nothing was equalised).
        mm, lambdas = _smoothed(shape, rows[ok], cols[ok], (e / UM_PER_MM)[ok])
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
        fit = fit_radial_map(U, X, w, params.radial_terms, params.tangential, what="radial forward")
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
        return _radial_leverage(U, X, w, params, "radial forward")
    return _poly_leverage(U, w, params.degree)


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
    """(k,) a label per node, the least index of its 8-connected component among the
    nodes ``keep`` marks (the others label themselves)."""
    near = np.maximum(np.abs(r[:, None] - r[None, :]), np.abs(c[:, None] - c[None, :])) <= 1
    near &= keep[:, None] & keep[None, :]
    group = np.arange(r.size)
    for _ in range(r.size):  # label propagation: each node takes its group's least label
        nxt = np.min(np.where(near | np.eye(r.size, dtype=bool), group[None, :], r.size), axis=1)
        if np.array_equal(nxt, group):
            break
        group = nxt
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
