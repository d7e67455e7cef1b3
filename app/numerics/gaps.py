"""What a calibration's global part carries at the plate's missing nodes.

A node the plate has no reading of (a lost or rejected cross, a corner the device's
field does not reach) is still on the plate: the calibration is used there, and held-out
nodes never judge it there. Its global part (a polynomial, the radial model, a combined
model's base) extrapolates into such a gap with the noise variance σ² h(g), h the
prediction's leverage at g, which for a high degree grows steeply outside the measured
nodes' hull (poly 5 at a 17 × 17 plate's missing corner: h = 8, where the measured nodes
average 0.07). :func:`missing_node_noise` is that noise beyond what the measured nodes
carry, averaged over the whole lattice, so that the selection can add it to a
candidate's held-out figure.
"""

from __future__ import annotations

import numpy as np

from .bases import vander2d
from .errors import CalibrationError
from .lattice import NodeData
from .models.radial import fit_lens_of
from .params import FitParams
from .poly import FloatArray, Window


def missing_node_leverage(data: NodeData, params: FitParams) -> tuple[FloatArray, FloatArray]:
    """(m, 2) the leverage of the candidate's global part at the m missing nodes and
    (2,) its mean over the measured ones, per plate coordinate, for the fit from plate
    positions (the inverse direction: the forward's inputs at a missing node are not
    known, and both directions' global parts extrapolate alike). Zero where the
    candidate has no global part (interp) or it cannot be fitted."""
    U, X, w, _, _ = data.flat()
    gaps = data.lattice.nodes()[~data.valid]
    none = np.zeros((gaps.shape[0], 2)), np.zeros(2)
    if gaps.shape[0] == 0 or params.method == "interp":
        return none
    radial = params.method == "radial" or (
        params.method == "combined" and params.combined_base == "radial"
    )
    try:
        if radial:
            return _radial(X, U, w, params, gaps)
        return _poly(X, w, params.degree, gaps)
    except (CalibrationError, np.linalg.LinAlgError):
        return none


def _poly(
    X: FloatArray, w: FloatArray, degree: int, gaps: FloatArray
) -> tuple[FloatArray, FloatArray]:
    # Weights relative to their mean: h is then the prediction's variance in units of
    # an average node's (the radial fit's Jacobian is weighted so).
    window = Window.of(X)
    sw = np.sqrt(w / w.mean())
    design = vander2d(*window.normalise(X), degree, "legendre") * sw[:, None]
    q, r = np.linalg.qr(design)
    at = vander2d(*window.normalise(gaps), degree, "legendre")
    h = np.sum(np.linalg.solve(r.T, at.T) ** 2, axis=0)
    mean = float(np.mean(np.sum(q**2, axis=1)))
    return np.stack([h, h], axis=1), np.full(2, mean)


def _radial(
    X: FloatArray, U: FloatArray, w: FloatArray, params: FitParams, gaps: FloatArray
) -> tuple[FloatArray, FloatArray]:
    # the calibration's own inverse fit (memoised under its name)
    what = "radial inverse" if params.method == "radial" else "combined inverse radial"
    fit = fit_lens_of(params, X, U, w, what)
    q, r = np.linalg.qr(fit.jacobian)
    h = np.sum(np.linalg.solve(r.T, fit.design_at(gaps).T) ** 2, axis=0)
    m, n = gaps.shape[0], X.shape[0]
    node = np.sum(q**2, axis=1)
    return np.stack([h[:m], h[m:]], axis=1), np.array([node[:n].mean(), node[n:].mean()])


def missing_node_noise(data: NodeData, params: FitParams, noise_um2: FloatArray) -> float:
    """The squared error (µm², both coordinates) the candidate's global part adds at
    the missing nodes beyond its noise at the measured ones, Σ_g Σ_c σ_c² (h_c(g) −
    h̄_c)⁺, averaged over every node of the lattice; ``noise_um2`` (2,) the node
    readings' noise variance in plate µm² per coordinate. 0 on a complete plate."""
    at_gaps, mean = missing_node_leverage(data, params)
    excess = np.maximum(0.0, at_gaps - mean[None, :]) * np.asarray(noise_um2)[None, :]
    return float(excess.sum() / data.valid.size)
