"""The noise of a plate's readings, and how the parametric fits carry it."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .lattice import NodeData
from .models.radial import fit_lens_of
from .models.residual import SPECTRAL_SHARE, grid_smoother, harmonic_fill
from .params import FitParams
from .plate import Measurement
from .poly import fit_poly, weighted_basis
from .scope import content_key, shared

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]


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


def poly_leverage(inputs: FloatArray, w: FloatArray, degree: int) -> FloatArray:
    """(n, 2) each node's leverage under the weighted polynomial of ``degree``."""
    h = np.sum(weighted_basis(inputs, w, degree) ** 2, axis=1)
    return np.stack([h, h], axis=1)


def radial_leverage(
    inputs: FloatArray, outputs: FloatArray, w: FloatArray, p: FitParams, what: str
) -> FloatArray:
    """(n, 2) each node's leverage under the lens model of ``p`` (its Jacobian's hat
    matrix at the solution), per output coordinate."""
    fit = fit_lens_of(p, inputs, outputs, w, what)
    q, _ = np.linalg.qr(fit.jacobian)
    h: FloatArray = np.sum(q**2, axis=1)
    n = inputs.shape[0]
    return np.stack([h[:n], h[n:]], axis=1)


def device_scale(data: NodeData) -> FloatArray:
    """(2, 2) Jacobian of the affine fit from device units to plate mm: a device-unit
    variance σ_u² is (J²) σ_u² in plate mm²."""
    U, X, w, _, _ = data.flat()
    return np.asarray(fit_poly(U, X, w, 1, "legendre", what="device scale").poly.jacobian(U[:1])[0])


def lattice_smoothed(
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
