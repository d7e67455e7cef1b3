"""Accuracy figures and reports (SPEC 5), and the drift between two calibrations.

Forward residuals are in µm on the plate, inverse residuals in device units.
Everything returned is JSON-safe (lists, floats, None for missing nodes).
"""

from __future__ import annotations

from math import isfinite
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .lattice import Lattice, NodeData
from .models import CalibrationModel
from .poly import fit_poly

FloatArray = NDArray[np.float64]
UM_PER_MM = 1000.0
#: How far beyond B's plate (in B's plate steps) drift still compares a node.
DRIFT_OUTSIDE_STEPS = 0.25


def layout(values: FloatArray, valid: NDArray[np.bool_]) -> list[list[float | None]]:
    """Scatter per-node values into a rows × cols nested list, None where not valid."""
    grid = np.full(valid.shape, np.nan)
    grid[valid] = values
    if np.isfinite(grid).all():  # a complete plate: nothing to replace
        return grid.tolist()
    # tolist() makes the Python floats at C speed, and math.isfinite on them is ~20×
    # faster than np.isfinite on numpy scalars (this was half a large plate's fit time).
    return [[v if isfinite(v) else None for v in row] for row in grid.tolist()]


def figures(res: FloatArray, rows: NDArray[np.int64], cols: NDArray[np.int64]) -> dict[str, Any]:
    """s_x, s_y (RMS), s_R, R_max with its node, mean R and σ_R of (n, 2) residuals.

    Rows that are not finite (a transform that did not converge at that node) are left
    out of the figures and counted, with their first nodes, in ``n_not_converged``.
    """
    finite = np.isfinite(res).all(axis=1)
    bad = {
        "n_not_converged": int((~finite).sum()),
        "not_converged_at": [
            [int(i), int(j)] for i, j in zip(rows[~finite][:10], cols[~finite][:10], strict=True)
        ],
    }
    res, rows, cols = res[finite], rows[finite], cols[finite]
    n = res.shape[0]
    if n == 0:
        return {
            **bad,
            "s_x": None,
            "s_y": None,
            "s_R": None,
            "R_max": None,
            "R_max_at": None,
            "mean_R": None,
            "sigma_R": None,
            "n": 0,
        }
    r = np.hypot(res[:, 0], res[:, 1])
    s_x = float(np.sqrt(np.mean(res[:, 0] ** 2)))
    s_y = float(np.sqrt(np.mean(res[:, 1] ** 2)))
    k = int(np.argmax(r))
    return {
        "s_x": s_x,
        "s_y": s_y,
        "s_R": float(np.hypot(s_x, s_y)),
        "R_max": float(r[k]),
        "R_max_at": [int(rows[k]), int(cols[k])],
        "mean_R": float(r.mean()),
        "sigma_R": float(r.std(ddof=1)) if n > 1 else 0.0,
        "n": n,
        **bad,
    }


def histogram(values: FloatArray, lo: float, hi: float, bins: int) -> dict[str, list[Any]]:
    """``np.histogram(values, bins, range=(lo, hi))``, the same counts and edges, by one
    bincount (np.histogram's general path cost ~0.1 ms a call, 14 calls a fit): a value's
    bin from its offset, corrected by one where rounding put it across an edge, the last
    edge inside the last bin, values outside the range left out."""
    if not hi > lo:
        hi = lo + 1.0
    edges = np.linspace(lo, hi, bins + 1)
    v = np.asarray(values, dtype=np.float64)
    v = v[(v >= lo) & (v <= hi)]
    idx = ((v - lo) * (bins / (hi - lo))).astype(np.intp)
    idx[idx == bins] -= 1
    idx[v < edges[idx]] -= 1
    idx[(v >= edges[idx + 1]) & (idx != bins - 1)] += 1
    counts = np.bincount(idx, minlength=bins)
    return {"edges": edges.tolist(), "counts": counts.tolist()}


def histograms(res: FloatArray, ideal: FloatArray) -> dict[str, Any]:
    """R over the whole field and per quadrant, and the signed R_x, R_y (finite rows only)."""
    finite = np.isfinite(res).all(axis=1)
    res, ideal = res[finite], ideal[finite]
    n = res.shape[0]
    bins = int(np.clip(np.sqrt(max(n, 1)), 5, 25))
    r = np.hypot(res[:, 0], res[:, 1])
    r_hi = float(r.max()) if n else 1.0
    out: dict[str, Any] = {"R": histogram(r, 0.0, r_hi, bins)}
    x, y = ideal[:, 0], ideal[:, 1]
    quads = {
        "upper_left": (x < 0) & (y > 0),
        "upper_right": (x > 0) & (y > 0),
        "lower_left": (x < 0) & (y < 0),
        "lower_right": (x > 0) & (y < 0),
    }
    # Nodes on the axes belong to no quadrant; with a centred lattice the four are symmetric.
    if all(q.sum() >= 3 for q in quads.values()):
        qbins = int(np.clip(np.sqrt(min(q.sum() for q in quads.values())), 4, 15))
        out["R_quadrants"] = {k: histogram(r[q], 0.0, r_hi, qbins) for k, q in quads.items()}
    else:
        out["R_quadrants"] = None
    for o, name in ((0, "x"), (1, "y")):
        m = float(np.abs(res[:, o]).max()) if n else 1.0
        out[name] = histogram(res[:, o], -m, m, bins)
    return out


def residual_section(
    res: FloatArray, valid: NDArray[np.bool_], ideal: FloatArray, unit: str
) -> dict[str, Any]:
    rows, cols = np.nonzero(valid)
    return {
        "unit": unit,
        "figures": figures(res, rows, cols),
        "residuals": {
            "x": layout(res[:, 0], valid),
            "y": layout(res[:, 1], valid),
            "r": layout(np.hypot(res[:, 0], res[:, 1]), valid),
        },
        "histograms": histograms(res, ideal),
    }


def forward_residuals(model: CalibrationModel, data: NodeData) -> FloatArray:
    """(n, 2) x − x̂ at the valid nodes, µm."""
    U, X, *_ = data.flat()
    return (X - model.forward(U).points) * UM_PER_MM


def inverse_residuals(model: CalibrationModel, data: NodeData) -> FloatArray:
    """(n, 2) u − û at the valid nodes, device units."""
    U, X, *_ = data.flat()
    return U - model.inverse(X).points


def round_trip(model: CalibrationModel, data: NodeData) -> dict[str, Any]:
    """inverse∘forward at the measured nodes (device units) and forward∘inverse on a
    lattice twice as dense as the plate's (µm)."""
    U, *_ = data.flat()
    back = model.inverse(model.forward(U).points).points
    du = np.hypot(*(back - U).T)
    lat = data.lattice
    dense = (
        Lattice(2 * lat.rows - 1, 2 * lat.cols - 1, lat.step_x / 2, lat.step_y / 2, lat.x0, lat.y0)
        .nodes()
        .reshape(-1, 2)
    )
    again = model.forward(model.inverse(dense).points).points
    dx = np.hypot(*(again - dense).T) * UM_PER_MM
    return {
        "inverse_forward": {
            "unit": "device",
            "max": _nanmax(du),
            "rms": _nanrms(du),
            "points": int(du.size),
        },
        "forward_inverse": {
            "unit": "um",
            "max": _nanmax(dx),
            "rms": _nanrms(dx),
            "points": int(dx.size),
        },
    }


def _nanmax(a: FloatArray) -> float | None:
    return None if not np.isfinite(a).any() else float(np.nanmax(a))


def _nanrms(a: FloatArray) -> float | None:
    return None if not np.isfinite(a).any() else float(np.sqrt(np.nanmean(a**2)))


def distortion(data: NodeData) -> dict[str, Any]:
    """The non-linear distortion at each node: where the device sees the node through
    the best affine map, minus its true position (µm)."""
    U, X, w, _, _ = data.flat()
    affine = fit_poly(U, X, w, 1, "legendre", what="affine reference")
    d = (affine.poly(U) - X) * UM_PER_MM
    valid = data.valid
    return {
        "unit": "um",
        "reference": "affine",
        "x": layout(d[:, 0], valid),
        "y": layout(d[:, 1], valid),
        "max": float(np.hypot(d[:, 0], d[:, 1]).max()),
    }


def accuracy_report(model: CalibrationModel, data: NodeData) -> dict[str, Any]:
    """Forward and inverse residual sections, round trip, conditioning, distortion."""
    _, X, *_ = data.flat()
    valid = data.valid
    return {
        "forward": residual_section(forward_residuals(model, data), valid, X, "um"),
        "inverse": residual_section(inverse_residuals(model, data), valid, X, "device"),
        "round_trip": round_trip(model, data),
        "conditioning": model.conditioning,
        "distortion": distortion(data),
    }


def summary_of(report: dict[str, Any]) -> dict[str, Any]:
    """The headline figures: fit-node s_x … σ_R, and the cross-validated s_R and R_max
    (``s_R_cv``, ``R_max_cv``; null where the cross-validation could not be made)."""
    keys = ("s_x", "s_y", "s_R", "R_max", "mean_R", "sigma_R")
    held = report.get("heldout") or {}
    out = {}
    for d in ("forward", "inverse"):
        cv = held.get(d) or {}
        largest = ((report.get("uncertainty") or {}).get(d) or {}).get("largest")
        out[d] = {
            **{k: report[d]["figures"][k] for k in keys},
            "s_R_cv": cv.get("s_R"),
            "R_max_cv": cv.get("R_max"),
            # the largest standard uncertainty over the plate (forward µm, inverse device)
            "u_max": largest,
        }
    return out


def drift(model_a: CalibrationModel, model_b: CalibrationModel) -> dict[str, Any]:
    """Difference of two forward transforms over A's plate, µm.

    Both are evaluated at the same device points — where A sees the plate's nodes
    (A's inverse) — so the field is B's correction minus A's at each node. Nodes
    that B maps more than :data:`DRIFT_OUTSIDE_STEPS` of its plate step beyond its
    plate (the plates may differ) are not compared: they are null in the field and
    counted in ``out_of_domain_nodes``, never extrapolated. The band keeps a device
    that moved by microns from losing the plate's edge.
    """
    lat = model_a.lattice
    ideal = lat.nodes().reshape(-1, 2)
    U = model_a.inverse(ideal).points
    xb = model_b.forward(U).points
    diff = (xb - model_a.forward(U).points) * UM_PER_MM
    rect = model_b.lattice.rect
    tol = DRIFT_OUTSIDE_STEPS * min(model_b.lattice.step_x, model_b.lattice.step_y)
    inside_b = (
        (xb[:, 0] >= rect[0] - tol)
        & (xb[:, 0] <= rect[1] + tol)
        & (xb[:, 1] >= rect[2] - tol)
        & (xb[:, 1] <= rect[3] + tol)
    )
    compared = inside_b & np.isfinite(diff).all(axis=1)
    mag = np.hypot(diff[:, 0], diff[:, 1])
    shape = (lat.rows, lat.cols)
    out: dict[str, Any] = {
        "unit": "um",
        "compared_nodes": int(compared.sum()),
        "out_of_domain_nodes": int((~compared).sum()),
        "plate": {"rows": lat.rows, "cols": lat.cols, "step_x": lat.step_x, "step_y": lat.step_y},
        "field": {
            "x": layout(diff[compared, 0], compared.reshape(shape)),
            "y": layout(diff[compared, 1], compared.reshape(shape)),
        },
    }
    if not compared.any():
        return {**out, "rms_um": None, "max_um": None, "max_at": None, "mean_um": None}
    k = int(np.flatnonzero(compared)[np.argmax(mag[compared])])
    return {
        **out,
        "rms_um": float(np.sqrt(np.mean(mag[compared] ** 2))),
        "max_um": float(mag[k]),
        "max_at": [k // lat.cols, k % lat.cols],
        "mean_um": [float(diff[compared, 0].mean()), float(diff[compared, 1].mean())],
    }
