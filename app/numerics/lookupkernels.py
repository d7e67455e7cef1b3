"""Hand-written point kernels of the uncertainty maps (issue 8): one pass per batch.

Kept apart from ``pointkernels.py`` so that each file's numba cache entries (keyed on
the defining file) stay valid when the other is edited. Built like the node-table
kernels there (flat views, per-block work columns, a vector pass for the cell indices
and local coordinates, then a scalar pass for the gathers) from the primitives of
``kernel_primitives.py``, and run by ``kernels.py`` with the signatures in
``kernels.SIGNATURES``.
"""

from __future__ import annotations

import numpy as np

from .kernel_primitives import BLOCK, clampf, fetch_add, tlerp


def uncertainty_at(counter, n_blk, pts, res, lat, table, floor, out):  # pragma: no cover - compiled
    """out = max(U(pts), floor) per coordinate, NaN where a row of ``res`` is NaN.

    U the bilinear interpolant of a step-1 node table (rows, cols, 2) on the ideal
    lattice, its edge cells extended outside; ``floor`` (2,) the smallest node values;
    ``res`` the transformed points whose rows are NaN where there is no result (not
    converged, or blanked by the extrapolation policy). One pass instead of a table
    lookup into zeros, a broadcast maximum and a NaN mask: the same values, bit for bit.
    A NaN interpolant stays NaN (``u < f`` is false), as numpy's maximum propagates it.
    """
    x0 = lat[0]
    y0 = lat[1]
    isx = lat[2]
    isy = lat[3]
    tf = table.reshape(table.size)
    row = 2 * table.shape[1]
    jmax = table.shape[1] - 2.0
    imax = table.shape[0] - 2.0
    f0 = floor[0]
    f1 = floor[1]
    pf = pts.reshape(2 * pts.shape[0])
    rf = res.reshape(2 * res.shape[0])
    of = out.reshape(2 * pts.shape[0])
    n_pts = pts.shape[0]
    blk = fetch_add(counter, 0)
    if blk < 0 or blk >= n_blk:
        return
    size = min(BLOCK, n_pts)
    SA = np.empty(size, np.float64)
    SB = np.empty(size, np.float64)
    QQ = np.empty(size, np.int64)
    while True:
        lo = blk * BLOCK
        m = min(BLOCK, n_pts - lo)
        P = pf[2 * lo : 2 * (lo + m)]
        R = rf[2 * lo : 2 * (lo + m)]
        Q = of[2 * lo : 2 * (lo + m)]
        for n in range(m):
            fx = (P[2 * n] - x0) * isx
            fy = (P[2 * n + 1] - y0) * isy
            fj = clampf(np.floor(fx), 0.0, jmax)
            fi = clampf(np.floor(fy), 0.0, imax)
            SA[n] = fx - fj
            SB[n] = fy - fi
            QQ[n] = int(fi) * row + 2 * int(fj)
        for n in range(m):
            if np.isnan(R[2 * n] + R[2 * n + 1]):
                Q[2 * n] = np.nan
                Q[2 * n + 1] = np.nan
                continue
            q = QQ[n]
            a = SA[n]
            b = SB[n]
            # 0.0 + u: the sum the table lookup into zeros made (−0.0 becomes +0.0).
            ux = 0.0 + tlerp(tf, q, row, a, b)
            uy = 0.0 + tlerp(tf, q + 1, row, a, b)
            Q[2 * n] = f0 if ux < f0 else ux
            Q[2 * n + 1] = f1 if uy < f1 else uy
        fetch_add(counter, 1)
        blk = fetch_add(counter, 0)
        if blk < 0 or blk >= n_blk:
            break
