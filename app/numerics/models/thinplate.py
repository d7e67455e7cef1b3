"""The interpolating thin-plate spline as a residual map, tabulated as bicubic patches.

A thin-plate spline through scattered residuals z_j at sites p_j minimises the bending
energy ∫ z_xx² + 2 z_xy² + z_yy² among all interpolants: isotropic, with no preferred
axis, and between the nodes of a noisy residual field smoother than the bicubic spline
through the same values (on a plate read once whose distortion varies over about one
plate step, 1.15 against 1.38 µm true error with the same values). It is evaluated once,
with its slopes and cross derivative, at every lattice node and stored as the bicubic
Hermite patches of a :class:`.residual.PatchTable`: the same table, kernels and exported
format as the smoothing spline's, so a transform costs what a spline map costs.

Its solve is dense, (n + 3)², so plates of more than :data:`MAX_NODES` nodes are refused.
"""

from __future__ import annotations

import numpy as np

from ..errors import EstimationError
from ..lattice import Lattice
from .base import FloatArray
from .residual import PatchTable, coarse_indices

#: Largest plate a thin-plate map is fitted on: the dense solve takes ~0.03 s at 975
#: nodes and grows as n³ (every fold of a cross-validation solves it again).
MAX_NODES = 1200

#: How a thin-plate table is marked in its ``smoothing`` record (and so in the export).
TPS_LABEL = "thin-plate spline"

#: The 1-D cubic Hermite basis: coefficients of s⁰…s³ from (f(0), f(1), f′(0), f′(1)).
_HERMITE = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [-3.0, 3.0, -2.0, -1.0], [2.0, -2.0, 1.0, 1.0]]
)


def check_size(n: int) -> None:
    if n > MAX_NODES:
        raise EstimationError(
            f"a thin-plate residual map takes at most {MAX_NODES} nodes (its dense solve "
            f"grows as n³), the plate has {n}: use residual_interpolant 'spline'"
        )


def _kernel_terms(
    at: FloatArray, sites: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """φ, ∂φ/∂x, ∂φ/∂y, ∂²φ/∂x∂y of φ(r) = r² log r between points and sites, (m, k).

    At r = 0 the value and slopes are 0 and the cross derivative 2 Δx Δy / r², bounded
    but without a limit, is taken as its mean over directions, 0."""
    dx = at[:, None, 0] - sites[None, :, 0]
    dy = at[:, None, 1] - sites[None, :, 1]
    r2 = dx * dx + dy * dy
    near = r2 <= 0.0
    safe = np.where(near, 1.0, r2)
    log_r2 = np.where(near, 0.0, np.log(safe))
    phi = 0.5 * r2 * log_r2
    slope = log_r2 + 1.0
    phi_x = np.where(near, 0.0, dx * slope)
    phi_y = np.where(near, 0.0, dy * slope)
    phi_xy = np.where(near, 0.0, 2.0 * dx * dy / safe)
    return phi, phi_x, phi_y, phi_xy


def _solve(sites: FloatArray, values: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Weights (k, 2) and the affine part (3, 2) of the interpolating spline."""
    k = sites.shape[0]
    phi = _kernel_terms(sites, sites)[0]
    affine = np.column_stack([np.ones(k), sites])
    system = np.zeros((k + 3, k + 3))
    system[:k, :k] = phi
    system[:k, k:] = affine
    system[k:, :k] = affine.T
    rhs = np.zeros((k + 3, values.shape[1]))
    rhs[:k] = values
    try:
        sol = np.linalg.solve(system, rhs)
    except np.linalg.LinAlgError:
        sol = np.full_like(rhs, np.nan)
    if not np.isfinite(sol).all():
        raise EstimationError(
            f"the thin-plate residual map cannot be solved on these {k} nodes (all on one "
            "line, or two at the same place)"
        )
    return sol[:k], sol[k:]


def tps_table(lattice: Lattice, sites: FloatArray, values: FloatArray) -> PatchTable:
    """The interpolating thin-plate spline through ``values`` (k, 2) at ``sites`` (k, 2),
    ideal-plane mm, as bicubic Hermite patches on ``lattice`` (every node: measured or
    not, the spline fills the holes) from its values, slopes and cross derivatives there.

    The spline is solved on coordinates centred on the plate and scaled by its half span
    (a thin-plate spline does not depend on either; its system's conditioning does)."""
    check_size(sites.shape[0])
    nodes = lattice.nodes()
    rows, cols = nodes.shape[:2]
    centre = 0.5 * (nodes.reshape(-1, 2).min(axis=0) + nodes.reshape(-1, 2).max(axis=0))
    scale = 0.5 * float(np.ptp(nodes.reshape(-1, 2), axis=0).max()) or 1.0
    weights, affine = _solve((sites - centre) / scale, values)
    phi, phi_x, phi_y, phi_xy = _kernel_terms(
        (nodes.reshape(-1, 2) - centre) / scale, (sites - centre) / scale
    )
    f = phi @ weights + affine[0] + ((nodes.reshape(-1, 2) - centre) / scale) @ affine[1:]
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
        {"interpolant": TPS_LABEL, "nodes": int(sites.shape[0])},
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
