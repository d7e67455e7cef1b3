"""A realistic calibration report, built to the report schema the plots read.

The real report generator lives in the numerical core and is written
separately; this helper sticks to the stored JSON schema only, so the plots are
tested against the contract and not against one implementation.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

ROWS = COLS = 15
STEP = 10.0  # mm
#: Not measured at all (no value anywhere): two corners.
MISSING = [(0, 0), (14, 14)]
#: Damaged crosses, filled by the method (a distortion value, no residual).
FILLED = [(6, 9), (11, 3)]
FLAGGED = [[3, 4], [10, 12]]
OUTLIER = (3, 11)
#: Misplaced crosses found by the outlier test (``report.outliers``), left out of the fit.
MISPLACED = [(2, 6), (12, 9)]


def nested(a: np.ndarray) -> list[list[Any]]:
    """(rows, cols) array → nested lists, NaN → None, as the service stores it."""
    return [[None if not math.isfinite(v) else float(v) for v in row] for row in a.tolist()]


def hist(values: np.ndarray, bins: int = 12) -> dict[str, list[float]]:
    values = values[np.isfinite(values)]
    counts, edges = np.histogram(values, bins=bins)
    return {"edges": edges.tolist(), "counts": counts.tolist()}


def figures(rx: np.ndarray, ry: np.ndarray) -> dict[str, Any]:
    r = np.hypot(rx, ry)
    ok = np.isfinite(r)
    s_x = float(np.sqrt(np.mean(rx[ok] ** 2)))
    s_y = float(np.sqrt(np.mean(ry[ok] ** 2)))
    at = np.unravel_index(int(np.nanargmax(r)), r.shape)
    return {
        "s_x": s_x,
        "s_y": s_y,
        "s_R": math.hypot(s_x, s_y),
        "R_max": float(r[at]),
        "R_max_at": [int(at[0]), int(at[1])],
        "mean_R": float(np.mean(r[ok])),
        "sigma_R": float(np.std(r[ok], ddof=1)),
        "n": int(ok.sum()),
    }


def side(rx: np.ndarray, ry: np.ndarray, unit: str) -> dict[str, Any]:
    r = np.hypot(rx, ry)
    i, j = np.meshgrid(np.arange(ROWS), np.arange(COLS), indexing="ij")
    c = (ROWS - 1) / 2
    quadrants = {
        "upper_left": (i > c) & (j < c),
        "upper_right": (i > c) & (j > c),
        "lower_left": (i < c) & (j < c),
        "lower_right": (i < c) & (j > c),
    }
    return {
        "unit": unit,
        "figures": figures(rx, ry),
        "residuals": {"x": nested(rx), "y": nested(ry), "r": nested(r)},
        "histograms": {
            "R": hist(r),
            "R_quadrants": {k: hist(np.where(m, r, np.nan), 8) for k, m in quadrants.items()},
            "x": hist(rx),
            "y": hist(ry),
        },
    }


def make_report(
    *,
    rows: int = ROWS,
    cols: int = COLS,
    step: float = STEP,
    k_barrel: float = -30.0 / 99.0**3,
    seed: int = 0,
    quadrants: bool = True,
    stability: bool = True,
    misplaced: str | None = "flag",
    uncertainty: bool = True,
) -> dict[str, Any]:
    """A poly-5 calibration of a device with barrel distortion (≈ 30 µm in the corners).

    ``k_barrel`` is in µm/mm³: the radial displacement is ``k·r³``.
    """
    assert (rows, cols) == (ROWS, COLS), "the node lists above are for a 15×15 plate"
    rng = np.random.default_rng(seed)
    x = (np.arange(cols) - (cols - 1) / 2) * step
    y = (np.arange(rows) - (rows - 1) / 2) * step
    X, Y = np.meshgrid(x, y)
    r2 = X**2 + Y**2
    dx, dy = k_barrel * r2 * X, k_barrel * r2 * Y
    # The report's distortion is what is left after the best affine map.
    A = np.column_stack([np.ones(X.size), X.ravel(), Y.ravel()])
    for d in (dx, dy):
        coef, *_ = np.linalg.lstsq(A, d.ravel(), rcond=None)
        d -= (A @ coef).reshape(d.shape)

    valid = np.ones((rows, cols), bool)
    filled = np.zeros((rows, cols), bool)
    for node in MISSING + FILLED:
        valid[node] = False
    for node in FILLED:
        filled[node] = True
    for node in MISSING:
        dx[node] = dy[node] = np.nan

    rx = rng.normal(0.0, 1.2, (rows, cols))
    ry = rng.normal(0.0, 1.2, (rows, cols))
    rx[OUTLIER], ry[OUTLIER] = 4.5, -3.5
    rx[~valid] = ry[~valid] = np.nan
    outlier = np.zeros((rows, cols), bool)
    for node in MISPLACED if misplaced else []:
        outlier[node] = True
        if misplaced == "reject":  # left out of the fit and filled: no residual
            rx[node] = ry[node] = np.nan
    rejected = outlier if misplaced == "reject" else np.zeros_like(outlier)

    report: dict[str, Any] = {
        "plate": {"rows": rows, "cols": cols, "step_x": step, "step_y": step},
        "method": "poly",
        "params": {"method": "poly", "degree": 5, "basis": "orthogonal"},
        "nodes": {
            "valid": (valid & ~rejected).tolist(),
            "filled": (filled | rejected).tolist(),
            "outlier": outlier.tolist(),
        },
        "forward": side(rx, ry, "um"),
        "inverse": side(rx / 5.0, ry / 5.0, "device"),
        "distortion": {"unit": "um", "x": nested(dx), "y": nested(dy), "reference": "affine"},
    }
    if not quadrants:
        report["forward"]["histograms"]["R_quadrants"] = None
    if misplaced:
        report["outliers"] = [
            {"row": i, "col": j, "residual_um": [31.0, -26.5], "score": 14.2 - k}
            for k, (i, j) in enumerate(MISPLACED)
        ]
        report["outlier_test"] = {"mode": misplaced, "false_alarm_rate": 0.01}
    if uncertainty:
        # Noise through the fit grows towards the edges; a constant model-error floor.
        h = 0.05 + 0.4 * ((X / X.max()) ** 4 + (Y / Y.max()) ** 4)
        u = np.sqrt(0.8e-3**2 * h + 0.3e-3**2)  # mm
        values = np.stack([u, 1.1 * u], axis=-1)
        report["uncertainty"] = {
            "forward": {
                "values": values.tolist(),
                "unit": "mm",
                "noise": [0.8, 0.8],
                "model_error": [0.3, 0.33],
                "largest": float(np.hypot(values[..., 0], values[..., 1]).max() * 1000),
            },
            "inverse": {"values": (values * 1000).tolist(), "unit": "device"},
            "noise_source": "repetitions",
        }
    if stability:
        report["stability"] = {"flagged_nodes": FLAGGED, "verdict": "stable during measurement"}
    return report


def make_drift(scale_um: float = 0.8, seed: int = 1) -> dict[str, Any]:
    """A slow rotation plus a little noise between two calibrations."""
    rng = np.random.default_rng(seed)
    x = (np.arange(COLS) - (COLS - 1) / 2) * STEP
    y = (np.arange(ROWS) - (ROWS - 1) / 2) * STEP
    X, Y = np.meshgrid(x, y)
    fx = -Y / 70.0 * scale_um + rng.normal(0, 0.1, X.shape)
    fy = X / 70.0 * scale_um + rng.normal(0, 0.1, X.shape)
    for node in MISSING:
        fx[node] = fy[node] = np.nan
    d = np.hypot(fx, fy)
    at = np.unravel_index(int(np.nanargmax(d)), d.shape)
    return {
        "rms_um": float(np.sqrt(np.nanmean(d**2))),
        "max_um": float(d[at]),
        "max_at": [int(at[0]), int(at[1])],
        "field": {"x": nested(fx), "y": nested(fy)},
    }


def make_points(n: int = 8) -> list[dict[str, Any]]:
    statuses = ["superseded"] * (n - 3) + ["rejected", "superseded", "active"]
    out = []
    for k in range(n):
        out.append(
            {
                "version": k + 1,
                "created_at": f"2024-{1 + k:02d}-15T09:30:00+00:00",
                "valid_from": f"2024-{1 + k:02d}-14T16:00:00Z",
                "s_R": 1.6 + 0.15 * math.sin(k) + (1.5 if statuses[k] == "rejected" else 0.0),
                "drift_rms_um": None if k == 0 else 0.4 + 0.1 * k,
                "status": statuses[k],
            }
        )
    return out


@pytest.fixture(scope="session")
def report() -> dict[str, Any]:
    return make_report()


@pytest.fixture(scope="session")
def report_factory() -> Any:
    """``make_report`` itself, for tests that need a variant."""
    return make_report


@pytest.fixture(scope="session")
def drift() -> dict[str, Any]:
    return make_drift()


@pytest.fixture(scope="session")
def points() -> list[dict[str, Any]]:
    return make_points()
