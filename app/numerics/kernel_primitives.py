"""Building blocks of the compiled point kernels: ordinary, linted numba functions.

Every kernel (``_generated.py``, written by ``kernelgen.py``, and ``pointkernels.py``)
is a block worker built from these: :func:`fetch_add` claims blocks of :data:`BLOCK`
points; the others are inlined into the kernels (``inline="always"``: numba inlines
them at the IR level, so a kernel compiles as if they were written out in it), except
:func:`grid_walk`, the scalar cell search of the grid forward, which is called.

Numba keys a kernel's disk cache on the timestamp of the file that *defines* the
kernel, not of the files whose functions it calls: after editing this module, delete
the stale ``*.nbi`` / ``*.nbc`` files under ``app/numerics/__pycache__`` (see
``kernels.py``).
"""

from __future__ import annotations

import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

#: Points per block, the unit of work a thread claims (16 KiB of (N, 2) input; the
#: block's work columns stay in the core's L2).
BLOCK = 1024
#: Newton steps allowed when inverting one grid cell (:func:`invert_cell`).
CELL_MAXIT = 40


@intrinsic
def fetch_add(typingctx, counter, i):  # pragma: no cover - compiled
    """Atomically add 1 to ``counter[i]`` and return its previous value (seq_cst)."""
    sig = types.int64(counter, i)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        idx = context.cast(builder, args[1], signature.args[1], types.intp)
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [idx])
        one = context.get_constant(types.int64, 1)
        return builder.atomic_rmw("add", ptr, one, "seq_cst")

    return sig, codegen


@njit(inline="always", cache=True)
def clampf(x, lo, hi):  # pragma: no cover - compiled
    """x clamped to [lo, hi], NaN to lo: a float that is safe to convert to an index.

    numba's max(lo, x) is ``x if x > lo else lo``, which is what maxpd computes: one
    instruction (−0.0 becomes +0.0, as with the integer clamp it replaces)."""
    return min(hi, max(lo, x))


@njit(inline="always", cache=True)
def uidx(i):  # pragma: no cover - compiled
    """An index known to be ≥ 0, as unsigned: numba then omits the negative-index wrap."""
    return np.uint64(i)


@njit(inline="always", cache=True)
def is_step1(idx_x, idx_y, k):  # pragma: no cover - compiled
    """True for a step-1 residual table, whose node indices are 0, 1, …, n − 1."""
    return (
        k == 1.0
        and idx_x[idx_x.shape[0] - 1] == idx_x.shape[0] - 1.0
        and idx_y[idx_y.shape[0] - 1] == idx_y.shape[0] - 1.0
    )


@njit(inline="always", cache=True)
def table_cell(f, idx, k):  # pragma: no cover - compiled
    """Cell and local coordinate of fractional lattice index f in a step-k table."""
    fc = clampf(np.floor(f / k), 0.0, idx.shape[0] - 2.0)
    c = int(fc)
    return c, (f - idx[c]) / (idx[c + 1] - idx[c])


@njit(inline="always", cache=True)
def table_cell1(f, cmax):  # pragma: no cover - compiled
    """:func:`table_cell` of a step-1 table (idx = 0, 1, …): the same bits, no lookups."""
    fc = clampf(np.floor(f), 0.0, cmax)
    return int(fc), f - fc


@njit(inline="always", cache=True)
def tlerp(tf, q, row, s, t):  # pragma: no cover - compiled
    """Bilinear interpolation in a flat (ny * nx * 2) node table: q indexes the value at
    the cell's first corner, row = 2 nx; local coordinates (s, t)."""
    p00 = tf[uidx(q)]
    p10 = tf[uidx(q + 2)]
    p01 = tf[uidx(q + row)]
    p11 = tf[uidx(q + row + 2)]
    return (p00 * (1.0 - s) + p10 * s) * (1.0 - t) + (p01 * (1.0 - s) + p11 * s) * t


@njit(inline="always", cache=True)
def bilinear(tf, row, o, i, j, s, t):  # pragma: no cover - compiled
    """Output o of a flat node table at cell (i, j), local (s, t); row = 2 nx."""
    return tlerp(tf, i * row + 2 * j + o, row, s, t)


@njit(inline="always", cache=True)
def invert_cell(cf, q, pu, pv, s, t):  # pragma: no cover - compiled
    """Solve the bilinear map of the cell at ``cf[q:q + 8]`` for (s, t) by Newton.

    ``cf`` holds each cell's (a0, a1, b0, b1, c0, c1, d0, d1): the map is
    a + b s + c t + d s t. Exact up to rounding.
    """
    a0 = cf[q]
    a1 = cf[q + 1]
    b0 = cf[q + 2]
    b1 = cf[q + 3]
    c0 = cf[q + 4]
    c1 = cf[q + 5]
    d0 = cf[q + 6]
    d1 = cf[q + 7]
    # Relative to the cell's first corner: device coordinates carry large offsets
    # (1e5 counts), and Newton must not stall on their rounding noise.
    qu = pu - a0
    qv = pv - a1
    ok = False
    for _ in range(CELL_MAXIT):
        f0 = b0 * s + c0 * t + d0 * s * t - qu
        f1 = b1 * s + c1 * t + d1 * s * t - qv
        j00 = b0 + d0 * t
        j01 = c0 + d0 * s
        j10 = b1 + d1 * t
        j11 = c1 + d1 * s
        det = j00 * j11 - j01 * j10
        if det == 0.0 or not np.isfinite(det):
            break
        ds = (j11 * f0 - j01 * f1) / det
        dt = (j00 * f1 - j10 * f0) / det
        s -= ds
        t -= dt
        # Quadratic convergence: once a step is this small, the next would be at rounding.
        if abs(ds) + abs(dt) <= 1e-13 * (1.0 + abs(s) + abs(t)):
            ok = True
            break
    return s, t, ok


@njit(cache=True, error_model="numpy")
def grid_walk(cf, ff, ncols, nrows, fx, fy, pu, pv, tol):  # pragma: no cover - compiled
    """Locate the distorted cell of one point and invert its bilinear map.

    Starts in the cell of the locator's fractional lattice position (fx, fy); each step
    moves by the integer part of the local coordinate outside [0, 1]. Near folds the
    walk can oscillate; it is bounded and keeps the cell whose coordinates violate
    [0, 1] least. Returns the lattice coordinates (j + s, i + t) and the ood and bad flags.
    """
    ncell = ncols - 1
    maxsteps = 2 * (ncols + nrows)
    j = int(clampf(np.floor(fx), 0.0, ncols - 2.0))
    i = int(clampf(np.floor(fy), 0.0, nrows - 2.0))
    s0 = min(max(fx - j, 0.0), 1.0)
    t0 = min(max(fy - i, 0.0), 1.0)
    best_i = i
    best_j = j
    best_s = 0.5
    best_t = 0.5
    best_viol = np.inf
    best_ok = False
    for _ in range(maxsteps):
        s, t, ok = invert_cell(cf, (i * ncell + j) * 8, pu, pv, s0, t0)
        viol = max(max(-s, s - 1.0), max(-t, t - 1.0), 0.0)
        if not ok:
            viol = np.inf
        if viol < best_viol:
            best_viol = viol
            best_i = i
            best_j = j
            best_s = s
            best_t = t
            best_ok = ok
        if viol <= tol or not ok:
            break
        dj = 0
        di = 0
        if s < -tol or s > 1.0 + tol:
            dj = int(np.floor(s))
        if t < -tol or t > 1.0 + tol:
            di = int(np.floor(t))
        nj = min(max(j + dj, 0), ncols - 2)
        ni = min(max(i + di, 0), nrows - 2)
        if ni == i and nj == j:
            break
        s0 = min(max(s - (nj - j), 0.0), 1.0)
        t0 = min(max(t - (ni - i), 0.0), 1.0)
        i = ni
        j = nj
    bad = (not best_ok) or ff[best_i * ncell + best_j]
    return best_j + best_s, best_i + best_t, best_viol > tol, bad
