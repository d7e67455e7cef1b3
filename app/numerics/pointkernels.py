"""Hand-written point kernels: bilinear node tables, the radial lens model and bicubic
patch tables.

Unlike the polynomial kernels (``_generated.py``, unrolled per degree by
``kernelgen.py``) these have a fixed shape, so they are ordinary functions, compiled
by ``kernels.py`` with the signatures in ``kernels.SIGNATURES`` and run as the same
block workers (see ``kernels.py`` for the protocol and the argument conventions),
built from the primitives of ``kernel_primitives.py``.

The node-table kernels (:func:`table_add`, :func:`grid_inverse`) follow the design of
the generated ones (``kernelgen.py``): flat views, per-block work columns allocated
once a worker has claimed a block, a vector pass for the cell indices and local
coordinates, then a scalar pass for the table lookups (gathers are not vectorised).

Radial parameters ``rp`` (17,): ``cx, cy, 1/scale, k1, k2, k3, k4, p1, p2, a0, a1, a2,
b0, b1, b2, h1, h2`` — the distortion centre and normalising scale of the input, the
radial and tangential coefficients, and the homography to the output
(``x = (a0 + a1 gx + a2 gy) / w``, ``y = (b0 + b1 gx + b2 gy) / w``,
``w = 1 + h1 gx + h2 gy``; h = 0, an affine map, unless the fit has ``perspective``).
Unused radial terms are 0.

Patch tables ``coef`` (ny − 1, nx − 1, 32): per cell and output o, the coefficients
``coef[i, j, 16 o + a + 4 b]`` of ``s^a t^b`` in the cell's local coordinates (s, t)
∈ [0, 1]²; the cell edges are the lattice indices ``idx_x``, ``idx_y`` (every
``k``-th node). Points outside the table use the nearest edge cell's polynomial.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .kernel_primitives import BLOCK, clampf, fetch_add, is_step1, table_cell, tlerp


def table_add(counter, n_blk, pts, lat, idx_x, idx_y, k, table, out):  # pragma: no cover - compiled
    """out += D(pts) for a residual table D on the ideal lattice (step k)."""
    x0 = lat[0]
    y0 = lat[1]
    isx = lat[2]
    isy = lat[3]
    tf = table.reshape(table.size)
    row = 2 * table.shape[1]
    jmax = idx_x.shape[0] - 2.0
    imax = idx_y.shape[0] - 2.0
    k1 = is_step1(idx_x, idx_y, k)
    pf = pts.reshape(2 * pts.shape[0])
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
        Q = of[2 * lo : 2 * (lo + m)]
        if k1:
            for n in range(m):
                fx = (P[2 * n] - x0) * isx
                fy = (P[2 * n + 1] - y0) * isy
                fj = clampf(np.floor(fx), 0.0, jmax)
                fi = clampf(np.floor(fy), 0.0, imax)
                SA[n] = fx - fj
                SB[n] = fy - fi
                QQ[n] = int(fi) * row + 2 * int(fj)
        else:
            for n in range(m):
                j, a = table_cell((P[2 * n] - x0) * isx, idx_x, k)
                i, b = table_cell((P[2 * n + 1] - y0) * isy, idx_y, k)
                SA[n] = a
                SB[n] = b
                QQ[n] = i * row + 2 * j
        for n in range(m):
            q = QQ[n]
            a = SA[n]
            b = SB[n]
            Q[2 * n] += tlerp(tf, q, row, a, b)
            Q[2 * n + 1] += tlerp(tf, q + 1, row, a, b)
        fetch_add(counter, 1)
        blk = fetch_add(counter, 0)
        if blk < 0 or blk >= n_blk:
            break


def grid_inverse(
    counter, n_blk, pts, lat, ncols, nrows, table, tol, out, ood
):  # pragma: no cover - compiled
    """Bilinear interpolation of the node table on the ideal lattice; ``ood`` where the
    point's fractional lattice index leaves [−tol, n − 1 + tol]."""
    x0 = lat[0]
    y0 = lat[1]
    isx = lat[2]
    isy = lat[3]
    tf = table.reshape(table.size)
    row = 2 * ncols
    jmax = ncols - 2.0
    imax = nrows - 2.0
    fx_hi = ncols - 1 + tol
    fy_hi = nrows - 1 + tol
    pf = pts.reshape(2 * pts.shape[0])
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
        Q = of[2 * lo : 2 * (lo + m)]
        D = ood[lo : lo + m]
        for n in range(m):
            fx = (P[2 * n] - x0) * isx
            fy = (P[2 * n + 1] - y0) * isy
            fj = clampf(np.floor(fx), 0.0, jmax)
            fi = clampf(np.floor(fy), 0.0, imax)
            SA[n] = fx - fj
            SB[n] = fy - fi
            QQ[n] = int(fi) * row + 2 * int(fj)
            D[n] = not ((-tol <= fx) & (fx <= fx_hi) & (-tol <= fy) & (fy <= fy_hi))
        for n in range(m):
            q = QQ[n]
            a = SA[n]
            b = SB[n]
            Q[2 * n] = tlerp(tf, q, row, a, b)
            Q[2 * n + 1] = tlerp(tf, q + 1, row, a, b)
        fetch_add(counter, 1)
        blk = fetch_add(counter, 0)
        if blk < 0 or blk >= n_blk:
            break


def rect_ood(counter, n_blk, pts, rect, tol, ood):  # pragma: no cover - compiled
    """ood = the points outside ``rect`` widened by ``tol`` (NaN counts as outside)."""
    x0 = rect[0] - tol
    x1 = rect[1] + tol
    y0 = rect[2] - tol
    y1 = rect[3] + tol
    pf = pts.reshape(2 * pts.shape[0])
    n_pts = pts.shape[0]
    blk = fetch_add(counter, 0)
    if blk < 0 or blk >= n_blk:
        return
    while True:
        lo = blk * BLOCK
        m = min(BLOCK, n_pts - lo)
        P = pf[2 * lo : 2 * (lo + m)]
        D = ood[lo : lo + m]
        for n in range(m):
            x = P[2 * n]
            y = P[2 * n + 1]
            D[n] = not ((x0 <= x) & (x <= x1) & (y0 <= y) & (y <= y1))
        fetch_add(counter, 1)
        blk = fetch_add(counter, 0)
        if blk < 0 or blk >= n_blk:
            break


@njit(inline="always", cache=True)
def _distort(rp, u, v):  # pragma: no cover - compiled
    """Normalised, distorted coordinates (gx, gy) of the input point (u, v)."""
    dx = (u - rp[0]) * rp[2]
    dy = (v - rp[1]) * rp[2]
    r2 = dx * dx + dy * dy
    f = 1.0 + r2 * (rp[3] + r2 * (rp[4] + r2 * (rp[5] + r2 * rp[6])))
    gx = dx * f + 2.0 * rp[7] * dx * dy + rp[8] * (r2 + 2.0 * dx * dx)
    gy = dy * f + rp[7] * (r2 + 2.0 * dy * dy) + 2.0 * rp[8] * dx * dy
    return gx, gy


@njit(inline="always", cache=True)
def _radial(rp, u, v):  # pragma: no cover - compiled
    gx, gy = _distort(rp, u, v)
    den = 1.0 + rp[15] * gx + rp[16] * gy  # 1 exactly for an affine output map
    return (rp[9] + rp[10] * gx + rp[11] * gy) / den, (rp[12] + rp[13] * gx + rp[14] * gy) / den


@njit(inline="always", cache=True)
def _radial_jacobian(rp, u, v):  # pragma: no cover - compiled
    """∂(x, y)/∂(u, v) of the radial map: ∂(x, y)/∂g (the affine part, or by the
    quotient rule the homography's) times ∂g/∂d over the scale."""
    dx = (u - rp[0]) * rp[2]
    dy = (v - rp[1]) * rp[2]
    r2 = dx * dx + dy * dy
    f = 1.0 + r2 * (rp[3] + r2 * (rp[4] + r2 * (rp[5] + r2 * rp[6])))
    fp = rp[3] + r2 * (2.0 * rp[4] + r2 * (3.0 * rp[5] + r2 * 4.0 * rp[6]))
    p1, p2 = rp[7], rp[8]
    gxx = f + 2.0 * dx * dx * fp + 2.0 * p1 * dy + 6.0 * p2 * dx
    gxy = 2.0 * dx * dy * fp + 2.0 * p1 * dx + 2.0 * p2 * dy
    gyy = f + 2.0 * dy * dy * fp + 6.0 * p1 * dy + 2.0 * p2 * dx
    gx = dx * f + 2.0 * p1 * dx * dy + p2 * (r2 + 2.0 * dx * dx)
    gy = dy * f + p1 * (r2 + 2.0 * dy * dy) + 2.0 * p2 * dx * dy
    den = 1.0 + rp[15] * gx + rp[16] * gy
    x = (rp[9] + rp[10] * gx + rp[11] * gy) / den
    y = (rp[12] + rp[13] * gx + rp[14] * gy) / den
    m00 = (rp[10] - x * rp[15]) / den
    m01 = (rp[11] - x * rp[16]) / den
    m10 = (rp[13] - y * rp[15]) / den
    m11 = (rp[14] - y * rp[16]) / den
    s = rp[2]
    j00 = (m00 * gxx + m01 * gxy) * s
    j01 = (m00 * gxy + m01 * gyy) * s
    j10 = (m10 * gxx + m11 * gxy) * s
    j11 = (m10 * gxy + m11 * gyy) * s
    return j00, j01, j10, j11


def radial_eval(counter, n_blk, pts, rp, out):  # pragma: no cover - compiled
    """out = R(pts)."""
    pf = pts.reshape(2 * pts.shape[0])
    of = out.reshape(2 * pts.shape[0])
    n_pts = pts.shape[0]
    blk = fetch_add(counter, 0)
    while 0 <= blk < n_blk:
        lo = blk * BLOCK
        m = min(BLOCK, n_pts - lo)
        P = pf[2 * lo : 2 * (lo + m)]
        Q = of[2 * lo : 2 * (lo + m)]
        for n in range(m):
            x, y = _radial(rp, P[2 * n], P[2 * n + 1])
            Q[2 * n] = x
            Q[2 * n + 1] = y
        fetch_add(counter, 1)
        blk = fetch_add(counter, 0)


def radial_eval_rect(counter, n_blk, pts, rp, rect, tol, out, ood):  # pragma: no cover - compiled
    """out = R(pts); ood where the image leaves ``rect`` widened by ``tol``."""
    x0 = rect[0] - tol
    x1 = rect[1] + tol
    y0 = rect[2] - tol
    y1 = rect[3] + tol
    pf = pts.reshape(2 * pts.shape[0])
    of = out.reshape(2 * pts.shape[0])
    n_pts = pts.shape[0]
    blk = fetch_add(counter, 0)
    while 0 <= blk < n_blk:
        lo = blk * BLOCK
        m = min(BLOCK, n_pts - lo)
        P = pf[2 * lo : 2 * (lo + m)]
        Q = of[2 * lo : 2 * (lo + m)]
        D = ood[lo : lo + m]
        for n in range(m):
            x, y = _radial(rp, P[2 * n], P[2 * n + 1])
            Q[2 * n] = x
            Q[2 * n + 1] = y
            D[n] = not ((x0 <= x) & (x <= x1) & (y0 <= y) & (y <= y1))
        fetch_add(counter, 1)
        blk = fetch_add(counter, 0)


def radial_newton(
    counter, n_blk, targets, start, rp, orient, tol, maxit, out, bad
):  # pragma: no cover - compiled
    """Solve R(u) = target by Newton from ``start``; ``bad`` where it fails or folds.

    A step is accepted while the Jacobian keeps the orientation ``orient`` (the sign
    of det J at the centre); the iteration stops when the step is below ``tol``
    (input units) and fails after ``maxit`` steps.

    Steps go in passes over a block, each point's k-th step in the k-th pass: a point's
    steps are one chain of dependent evaluations and divisions, the points of a pass are
    independent. While most of the block is still iterating (from a fitted inverse's
    start, the first two passes) a pass steps every point without a branch, the settled
    ones by selects that keep them, so that the compiler can step several points in
    one vector instruction; the few points left after that are stepped one by one.
    """
    tf = targets.reshape(2 * targets.shape[0])
    sf = start.reshape(2 * targets.shape[0])
    of = out.reshape(2 * targets.shape[0])
    n_pts = targets.shape[0]
    us = np.empty(BLOCK)
    vs = np.empty(BLOCK)
    xs = np.empty(BLOCK)
    ys = np.empty(BLOCK)
    live = np.empty(BLOCK, dtype=np.bool_)
    ok = np.empty(BLOCK, dtype=np.bool_)
    blk = fetch_add(counter, 0)
    while 0 <= blk < n_blk:
        lo = blk * BLOCK
        m = min(BLOCK, n_pts - lo)
        for i in range(m):
            us[i] = sf[2 * (lo + i)]
            vs[i] = sf[2 * (lo + i) + 1]
            xs[i] = tf[2 * (lo + i)]
            ys[i] = tf[2 * (lo + i) + 1]
            live[i] = True
            ok[i] = False
        n_live = m
        for _ in range(maxit):
            if n_live == 0:
                break
            if 8 * n_live >= m:
                n_live = 0
                for i in range(m):
                    u = us[i]
                    v = vs[i]
                    x, y = _radial(rp, u, v)
                    j00, j01, j10, j11 = _radial_jacobian(rp, u, v)
                    det = j00 * j11 - j01 * j10
                    rx = xs[i] - x
                    ry = ys[i] - y
                    du = (j11 * rx - j01 * ry) / det
                    dv = (j00 * ry - j10 * rx) / det
                    step = live[i] & (det * orient > 0.0)
                    us[i] = u + du if step else u
                    vs[i] = v + dv if step else v
                    settled = step & (abs(du) <= tol) & (abs(dv) <= tol)
                    ok[i] = ok[i] | settled
                    live[i] = step & ~settled
                    n_live += live[i]
                continue
            n_live = 0
            for i in range(m):
                if not live[i]:
                    continue
                u = us[i]
                v = vs[i]
                x, y = _radial(rp, u, v)
                j00, j01, j10, j11 = _radial_jacobian(rp, u, v)
                det = j00 * j11 - j01 * j10
                if not det * orient > 0.0:
                    live[i] = False
                    continue
                rx = xs[i] - x
                ry = ys[i] - y
                du = (j11 * rx - j01 * ry) / det
                dv = (j00 * ry - j10 * rx) / det
                us[i] = u + du
                vs[i] = v + dv
                if abs(du) <= tol and abs(dv) <= tol:
                    ok[i] = True
                    live[i] = False
                else:
                    n_live += 1
        for i in range(m):
            n = lo + i
            if ok[i]:
                of[2 * n] = us[i]
                of[2 * n + 1] = vs[i]
            else:
                of[2 * n] = np.nan
                of[2 * n + 1] = np.nan
            bad[n] = not ok[i]
        fetch_add(counter, 1)
        blk = fetch_add(counter, 0)


@njit(inline="always", cache=True)
def _patch_cell(lat, idx_x, idx_y, k, x, y):  # pragma: no cover - compiled
    """Cell (cx, cy) of the ideal-plane point (x, y) and its local (s, t).

    A step-1 table (every spline) has unit cells: no division at all."""
    fx = (x - lat[0]) * lat[2]
    fy = (y - lat[1]) * lat[3]
    if k == 1.0:
        cxf = min(idx_x.shape[0] - 2.0, max(0.0, np.floor(fx)))
        cyf = min(idx_y.shape[0] - 2.0, max(0.0, np.floor(fy)))
        return int(cxf), int(cyf), fx - cxf, fy - cyf
    cx = int(min(idx_x.shape[0] - 2.0, max(0.0, np.floor(fx / k))))
    cy = int(min(idx_y.shape[0] - 2.0, max(0.0, np.floor(fy / k))))
    s = (fx - idx_x[cx]) / (idx_x[cx + 1] - idx_x[cx])
    t = (fy - idx_y[cy]) / (idx_y[cy + 1] - idx_y[cy])
    return cx, cy, s, t


@njit(inline="always", cache=True)
def _patch_eval(c, s, t):  # pragma: no cover - compiled
    """The two outputs of one cell's bicubic polynomials ``c`` (32,) at local (s, t)."""
    r0 = ((c[3] * s + c[2]) * s + c[1]) * s + c[0]
    r1 = ((c[7] * s + c[6]) * s + c[5]) * s + c[4]
    r2 = ((c[11] * s + c[10]) * s + c[9]) * s + c[8]
    r3 = ((c[15] * s + c[14]) * s + c[13]) * s + c[12]
    q0 = ((c[19] * s + c[18]) * s + c[17]) * s + c[16]
    q1 = ((c[23] * s + c[22]) * s + c[21]) * s + c[20]
    q2 = ((c[27] * s + c[26]) * s + c[25]) * s + c[24]
    q3 = ((c[31] * s + c[30]) * s + c[29]) * s + c[28]
    return ((r3 * t + r2) * t + r1) * t + r0, ((q3 * t + q2) * t + q1) * t + q0


@njit(inline="always", cache=True)
def _patch_eval_grad(c, s, t):  # pragma: no cover - compiled
    """:func:`_patch_eval` and the derivatives of both outputs in s and t:
    (x, y, ∂x/∂s, ∂x/∂t, ∂y/∂s, ∂y/∂t)."""
    r0 = ((c[3] * s + c[2]) * s + c[1]) * s + c[0]
    r1 = ((c[7] * s + c[6]) * s + c[5]) * s + c[4]
    r2 = ((c[11] * s + c[10]) * s + c[9]) * s + c[8]
    r3 = ((c[15] * s + c[14]) * s + c[13]) * s + c[12]
    d0 = (3.0 * c[3] * s + 2.0 * c[2]) * s + c[1]
    d1 = (3.0 * c[7] * s + 2.0 * c[6]) * s + c[5]
    d2 = (3.0 * c[11] * s + 2.0 * c[10]) * s + c[9]
    d3 = (3.0 * c[15] * s + 2.0 * c[14]) * s + c[13]
    q0 = ((c[19] * s + c[18]) * s + c[17]) * s + c[16]
    q1 = ((c[23] * s + c[22]) * s + c[21]) * s + c[20]
    q2 = ((c[27] * s + c[26]) * s + c[25]) * s + c[24]
    q3 = ((c[31] * s + c[30]) * s + c[29]) * s + c[28]
    e0 = (3.0 * c[19] * s + 2.0 * c[18]) * s + c[17]
    e1 = (3.0 * c[23] * s + 2.0 * c[22]) * s + c[21]
    e2 = (3.0 * c[27] * s + 2.0 * c[26]) * s + c[25]
    e3 = (3.0 * c[31] * s + 2.0 * c[30]) * s + c[29]
    return (
        ((r3 * t + r2) * t + r1) * t + r0,
        ((q3 * t + q2) * t + q1) * t + q0,
        ((d3 * t + d2) * t + d1) * t + d0,
        (3.0 * r3 * t + 2.0 * r2) * t + r1,
        ((e3 * t + e2) * t + e1) * t + e0,
        (3.0 * q3 * t + 2.0 * q2) * t + q1,
    )


@njit(inline="always", cache=True)
def _patch(lat, idx_x, idx_y, k, coef, x, y):  # pragma: no cover - compiled
    """The table's two outputs at the ideal-plane point (x, y)."""
    cx, cy, s, t = _patch_cell(lat, idx_x, idx_y, k, x, y)
    return _patch_eval(coef[cy, cx], s, t)


def patch_add(counter, n_blk, pts, lat, idx_x, idx_y, k, coef, out):  # pragma: no cover - compiled
    """out += T(pts) for a patch table T on the ideal lattice."""
    pf = pts.reshape(2 * pts.shape[0])
    of = out.reshape(2 * pts.shape[0])
    n_pts = pts.shape[0]
    blk = fetch_add(counter, 0)
    while 0 <= blk < n_blk:
        lo = blk * BLOCK
        for n in range(lo, lo + min(BLOCK, n_pts - lo)):
            dx, dy = _patch(lat, idx_x, idx_y, k, coef, pf[2 * n], pf[2 * n + 1])
            of[2 * n] += dx
            of[2 * n + 1] += dy
        fetch_add(counter, 1)
        blk = fetch_add(counter, 0)


@njit(inline="always", cache=True)
def _in_cell(s, t):  # pragma: no cover - compiled
    """Local coordinates inside their cell (outside it, an edge cell extrapolates)."""
    return (s >= 0.0) & (s <= 1.0) & (t >= 0.0) & (t <= 1.0)


@njit(inline="always", cache=True)
def _settled(sx, sy, inside, q, ftol):  # pragma: no cover - compiled
    """A fixed-point step (sx, sy) leaves an error within ``ftol``: by the Banach bound
    |s|·L/(1 − L) (Euclidean, as L bounds the Jacobian's Frobenius norm; q = L/(1 − L))
    inside the table, by the step itself (its larger coordinate) outside it."""
    if inside:
        return (sx * sx + sy * sy) * (q * q) <= ftol * ftol
    return max(abs(sx), abs(sy)) <= ftol


def patch_fixed_point(
    counter,
    n_blk,
    base,
    lat,
    idx_x,
    idx_y,
    k,
    coef,
    lip,
    curv,
    rect,
    tol,
    ftol,
    maxit,
    lead,
    out,
    ood,
    bad,
):  # pragma: no cover - compiled
    """Solve x = base + T(x): one Newton step from x = base (with ``lead``, from the
    first fixed-point step b + T(b)), then fixed-point steps.

    ``lip`` bounds ‖T′‖ and ``curv`` ‖T″‖ inside the table (``contraction_bound``,
    ``curvature_bound`` in :mod:`..models.residual`). The Newton step from x₀ is
    accepted at once when its a-priori error bound (M/2)/(1 − L)³·|r|², r = b + T(x₀) − x₀,
    is within ``ftol`` (mm) — a calibration whose residual map is small, as on a lens
    model; with ``lead`` (a map too large for that at x₀ = b) r is the first step's
    change, ~L|T(b)|, and the bound holds too — and otherwise checked by fixed-point
    steps: a step s leaves an error of at most s·L/(1 − L) (Banach), usually within
    ``ftol`` after the first; outside the table or for L ≥ 1/2 the step itself must be.
    Where M is finite, L is the point's own: ‖T′(x₀)‖ + M·R on the ball of radius
    R = 2|r|/(1 − L) about x₀, which holds the iterates and the solution (inside the
    table; the table-wide L is ~30× larger on a film scanner's map, and its stop took a
    third step). ``bad`` where no step met it within ``maxit`` (those rows are NaN);
    ``ood`` where the solution leaves ``rect`` widened by ``tol``.

    Passes over a block, not one point at a time: each point's steps form one long
    chain of dependent loads and divisions, and independent points in a pass let the
    processor overlap them (1.2× on one core). The Newton step is written out: as an
    inlined helper returning a tuple, numba compiles it 2.6× slower.
    """
    x0 = rect[0] - tol
    x1 = rect[1] + tol
    y0 = rect[2] - tol
    y1 = rect[3] + tol
    q = lip / (1.0 - lip) if lip < 0.5 else 1.0
    # |x1 − x*| ≤ newton · |r|² (Kantorovich, with |x* − x₀| ≤ |r|/(1 − L), r the
    # residual b + T(x₀) − x₀ at the start)
    newton = 0.5 * curv / (1.0 - lip) ** 3 if lip < 0.5 else np.inf
    last_x = idx_x[idx_x.shape[0] - 1]
    last_y = idx_y[idx_y.shape[0] - 1]
    bf = base.reshape(2 * base.shape[0])
    of = out.reshape(2 * base.shape[0])
    n_pts = base.shape[0]
    xs = np.empty(BLOCK)
    ys = np.empty(BLOCK)
    qs = np.empty(BLOCK)
    done = np.empty(BLOCK, dtype=np.bool_)
    blk = fetch_add(counter, 0)
    while 0 <= blk < n_blk:
        lo = blk * BLOCK
        m = min(BLOCK, n_pts - lo)
        # Newton from x₀ (b, or with ``lead`` b + T(b)): x₀ + (I − T′(x₀))⁻¹ r,
        # r = b + T(x₀) − x₀, inside the table (its edge cells extrapolate) where I − T′
        # is near the identity; else x₀, the plain start.
        if lead:  # the first step, in a pass of its own (independent points)
            for i in range(m):
                bx = bf[2 * (lo + i)]
                by = bf[2 * (lo + i) + 1]
                cx, cy, s, t = _patch_cell(lat, idx_x, idx_y, k, bx, by)
                dx, dy = _patch_eval(coef[cy, cx], s, t)
                xs[i] = bx + dx
                ys[i] = by + dy
        for i in range(m):
            bx = bf[2 * (lo + i)]
            by = bf[2 * (lo + i) + 1]
            ax = xs[i] if lead else bx
            ay = ys[i] if lead else by
            cx, cy, s, t = _patch_cell(lat, idx_x, idx_y, k, ax, ay)
            vx, vy, xs_, xt_, ys_, yt_ = _patch_eval_grad(coef[cy, cx], s, t)
            rx = bx + vx - ax
            ry = by + vy - ay
            sx = lat[2]
            sy = lat[3]
            if k != 1.0:  # unit cells (every spline) need no division
                sx = sx / (idx_x[cx + 1] - idx_x[cx])
                sy = sy / (idx_y[cy + 1] - idx_y[cy])
            ja = 1.0 - xs_ * sx
            jb = -xt_ * sy
            jc = -ys_ * sx
            jd = 1.0 - yt_ * sy
            det = ja * jd - jb * jc
            inside = _in_cell(s, t)
            w = 1.0 / det if inside & (det > 0.25) else 0.0  # a select, not a branch
            x = ax + (jd * rx - jb * ry) * w
            y = ay + (ja * ry - jc * rx) * w
            xs[i] = x
            ys[i] = y
            fx = (x - lat[0]) * lat[2]
            fy = (y - lat[1]) * lat[3]
            still = (fx >= 0.0) & (fx <= last_x) & (fy >= 0.0) & (fy <= last_y)
            r2 = rx * rx + ry * ry
            done[i] = (w != 0.0) & still & (newton * r2 <= ftol)
            qs[i] = q
            if not done[i] and curv < np.inf:
                # The point's own contraction bound on the ball about x₀ (in the table).
                radius = 2.0 * np.sqrt(r2) / (1.0 - min(lip, 0.5))
                tx = xs_ * sx
                ty = yt_ * sy
                local = np.sqrt(tx * tx + jb * jb + jc * jc + ty * ty) + curv * radius
                gx = (ax - lat[0]) * lat[2]
                gy = (ay - lat[1]) * lat[3]
                rx_ = radius * lat[2]
                ry_ = radius * lat[3]
                inner = (gx >= rx_) & (gx <= last_x - rx_) & (gy >= ry_) & (gy <= last_y - ry_)
                if inner & (local < lip):
                    qs[i] = local / (1.0 - local)
        # The first fixed-point step: it checks Newton's and usually finishes it.
        for i in range(m):
            if done[i]:
                continue
            bx = bf[2 * (lo + i)]
            by = bf[2 * (lo + i) + 1]
            x = xs[i]
            y = ys[i]
            cx, cy, s, t = _patch_cell(lat, idx_x, idx_y, k, x, y)
            dx, dy = _patch_eval(coef[cy, cx], s, t)
            xs[i] = bx + dx
            ys[i] = by + dy
            inside = _in_cell(s, t)
            done[i] = _settled(bx + dx - x, by + dy - y, inside, qs[i], ftol)
        # The rest, point by point.
        for i in range(m):
            if done[i]:
                continue
            bx = bf[2 * (lo + i)]
            by = bf[2 * (lo + i) + 1]
            x = xs[i]
            y = ys[i]
            for _ in range(maxit - 1):
                cx, cy, s, t = _patch_cell(lat, idx_x, idx_y, k, x, y)
                dx, dy = _patch_eval(coef[cy, cx], s, t)
                inside = _in_cell(s, t)
                settled = _settled(bx + dx - x, by + dy - y, inside, qs[i], ftol)
                x = bx + dx
                y = by + dy
                if settled:
                    done[i] = True
                    break
            xs[i] = x
            ys[i] = y
        for i in range(m):
            n = lo + i
            x = xs[i]
            y = ys[i]
            of[2 * n] = x if done[i] else np.nan
            of[2 * n + 1] = y if done[i] else np.nan
            bad[n] = not done[i]
            ood[n] = not ((x0 <= x) & (x <= x1) & (y0 <= y) & (y <= y1))
        fetch_add(counter, 1)
        blk = fetch_add(counter, 0)
