"""Generate ``_generated.py``: point kernels unrolled for each polynomial degree.

Only the per-degree kernels are generated (``poly_eval``, ``poly_eval_rect``,
``poly_newton``, ``combined_forward``, ``grid_forward``, one of each per degree):
their Horner expressions and coefficient loads are unrolled text. What they are
built from — the atomic block counter, the clamps, cell look-ups, bilinear
interpolation, the cell inversion and the scalar grid walk — are ordinary functions
in ``kernel_primitives.py``, which the generated module imports; the kernels that do
not depend on a degree (``table_add``, ``grid_inverse``, ``rect_ood``, the radial and
patch kernels) are written by hand in ``pointkernels.py``.

Why the kernels look the way they do (each choice measured with
``bench/bench_core.py`` on the 2-core bench machine):

- **Unrolled Horner.** With runtime loop bounds a degree-5 evaluation runs at ~35 M
  points/s; fully unrolled, with the coefficients held in registers, LLVM vectorises
  the point loop. Numba caches compiled code only for functions defined in a source
  file, so the unrolled kernels are generated into a real module (committed;
  ``tests/numerics/test_kernels.py`` checks it is up to date).
- **Flat views.** An (N, 2) array indexed ``pts[n, 0]`` is addressed with its runtime
  row stride, which LLVM does not vectorise; the same memory viewed as (2N,) and
  indexed ``p[2 * n]`` has the constant stride 2 and vectorises as interleaved loads
  (degree-5 Horner 2.5× faster).
- **Blocks claimed dynamically.** The points are cut into blocks of :data:`BLOCK` that
  the threads take with an atomic fetch-and-add until none is left (``kernels.py``
  runs the same worker on the calling thread and on helper threads): a thread slowed
  by a busy core does less of the work instead of holding up the call. Each block's
  views are indexed from 0, which lets LLVM prove the indices non-negative and drop
  numba's wrap-around checks (the earlier ``prange`` over all points was, for that
  reason, not vectorised in the parallel builds). A point's result depends on that
  point alone, so results are bit-identical whatever the split.
- **Explicit gathers.** LLVM's cost model for this CPU (Rocket Lake, as for every
  Intel core with the gather-data-sampling mitigation) refuses vector gathers, so a
  loop that looks up a table cell per point is not vectorised at all. Table kernels
  therefore split each block into a vector pass (cell indices, local coordinates), a
  short scalar pass that only loads the cell's values into per-block columns, and
  vector passes that compute on those columns.
- **Iterations in vector passes.** Newton (exact inverse, cell inversion) and the
  combined forward's fixed-point iteration advance every point of a block by a step
  (two for the fixed point) per vector pass; a point that has converged or failed
  is frozen by selects, exactly where the loop with early exit would have stopped,
  so results are bit-identical to that loop. A block runs passes while at least one point in
  :data:`VECTOR_SHARE` is still iterating (2 Newton steps on a scanner, 3 on a
  camera, 4 fixed-point steps); the stragglers finish in the same loop written
  scalar, with the same tolerance and the same bound on the number of steps. The
  fixed-point kernel looks its cell up once; like the cell inversion, it leaves a
  point whose iterate leaves that cell (rare: the iterates move by µm in cells of
  mm) to the scalar loop, which redoes it from the start.
- **Measured layout cost.** With flat views the (N, 2) interleaved layout costs the
  serial degree-5 Horner ~1.35× against two contiguous columns (the de-interleaving
  shuffles), down from ~3× with 2-D indexing: not worth a second layout in the API.

Regenerate with ``python -m app.numerics.kernelgen``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

# BLOCK re-exported: the block size the generated kernels are written for.
from .kernel_primitives import BLOCK as BLOCK
from .kernel_primitives import CELL_MAXIT

DEGREES = range(1, 8)
LOCATOR_DEGREES = range(1, 4)
TARGET = Path(__file__).with_name("_generated.py")

#: A block runs vector passes of an iteration while at least 1/VECTOR_SHARE of its
#: points are still iterating (a 4-wide pass over all of them costs about as much as
#: scalar steps for a quarter of them); the rest finish in scalar code.
VECTOR_SHARE = 8
#: Steps per vector pass, in registers (a pass loads and stores each point's state
#: once). Measured: two for the fixed point, whose 4 steps it then takes in 2 passes;
#: one for the cell inversion, which converges in 2–3 steps (a second step per pass
#: would waste one), and for the exact inverse, whose step is all arithmetic.
FIXED_POINT_STEPS = 2
CELL_STEPS = 1


def _index(m: int) -> dict[tuple[int, int], int]:
    """Graded lexicographic index of the term s^a t^b."""
    out, k = {}, 0
    for d in range(m + 1):
        for b in range(d + 1):
            out[(d - b, b)] = k
            k += 1
    return out


def horner(m: int, name: str) -> str:
    """Unrolled 2-D Horner expression of a degree-m polynomial with scalars ``{name}_{k}``."""
    idx = _index(m)
    expr = None
    for b in range(m, -1, -1):
        inner = f"{name}_{idx[(m - b, b)]}"
        for a in range(m - b - 1, -1, -1):
            inner = f"({inner}) * s + {name}_{idx[(a, b)]}"
        expr = inner if expr is None else f"({expr}) * t + {inner}"
    assert expr is not None
    return expr


def _load(m: int, array: str, name: str, indent: str = "    ") -> list[str]:
    n = (m + 1) * (m + 2) // 2
    return [f"{indent}{name}{o}_{k} = {array}[{o}, {k}]" for o in range(2) for k in range(n)]


def _indent(lines: list[str], n: int) -> list[str]:
    pad = " " * n
    return [pad + line if line else line for line in lines]


def _scratch(
    floats: Sequence[str] = (), ints: Sequence[str] = (), bools: Sequence[str] = ()
) -> list[str]:
    """Per-worker work columns of one block.

    One allocation each: columns cut from one 2-D array share a base pointer, and
    LLVM's run-time alias check then sends the loop down its scalar path (2.5× slower).
    """
    lines = ["size = min(BLOCK, n_pts)"]
    for names, dtype in ((floats, "np.float64"), (ints, "np.int64"), (bools, "np.bool_")):
        lines += [f"{name} = np.empty(size, {dtype})" for name in names]
    return lines


def _kernel(
    name: str,
    args: str,
    n_points: str,
    prologue: list[str],
    views: list[tuple[str, str, int]],
    body: list[str],
    scratch: list[str] | None = None,
) -> str:
    """A kernel ``name(counter, n_blk, args)``: the block worker every thread runs.

    It claims blocks of :data:`BLOCK` points from ``counter[0]`` until none is left and
    counts each finished block in ``counter[1]``; ``kernels.py`` runs it on the calling
    thread alone (serial) or on helper threads too (parallel). ``views`` are (block
    view, flat array, values per point): the block's slice of each point array, indexed
    from 0. ``scratch`` lines allocate the worker's work columns once it has a block.
    """
    lines = [
        f"def {name}(counter, n_blk, {args}):  # pragma: no cover - compiled",
        *prologue,
        f"    n_pts = {n_points}",
        "    blk = fetch_add(counter, 0)",
        "    if blk < 0 or blk >= n_blk:",
        "        return",
        *_indent(scratch or [], 4),
        "    while True:",
        "        lo = blk * BLOCK",
        "        m = min(BLOCK, n_pts - lo)",
    ]
    for view, flat, per in views:
        if per == 1:
            lines.append(f"        {view} = {flat}[lo:lo + m]")
        else:
            lines.append(f"        {view} = {flat}[{per} * lo:{per} * (lo + m)]")
    lines += _indent(body, 8)
    lines += [
        "        fetch_add(counter, 1)",
        "        blk = fetch_add(counter, 0)",
        "        if blk < 0 or blk >= n_blk:",
        "            break",
    ]
    return "\n".join(lines)


HEADER = f'''"""GENERATED by app/numerics/kernelgen.py: do not edit by hand.

Point kernels unrolled per polynomial degree; see ``kernels.py`` for conventions,
``kernelgen.py`` for the design and ``kernel_primitives.py`` for the building blocks.
"""
# ruff: noqa: E501, E701, E702, N802, N806, RUF100
# fmt: off
import numpy as np

from .kernel_primitives import (
    BLOCK,
    bilinear,
    clampf,
    fetch_add,
    grid_walk,
    is_step1,
    table_cell,
    table_cell1,
    uidx,
)

VECTOR_SHARE = {VECTOR_SHARE}'''


def _lerp(g: list[str], a: str = "a", b: str = "b") -> str:
    """Bilinear interpolation of corner values g = (p00, p10, p01, p11) at local (a, b)."""
    p00, p10, p01, p11 = g
    lower = f"({p00} * (1.0 - {a}) + {p10} * {a})"
    upper = f"({p01} * (1.0 - {a}) + {p11} * {a})"
    return f"{lower} * (1.0 - {b}) + {upper} * {b}"


def poly_eval(m: int) -> str:
    prologue = [
        *_load(m, "c", "c"),
        "    cu = win[0]; cv = win[1]; iu = win[2]; iv = win[3]",
        "    pf = pts.reshape(2 * pts.shape[0])",
        "    of = out.reshape(2 * pts.shape[0])",
    ]
    body = [
        "for n in range(m):",
        "    s = (P[2 * n] - cu) * iu",
        "    t = (P[2 * n + 1] - cv) * iv",
        f"    O[2 * n] = {horner(m, 'c0')}",
        f"    O[2 * n + 1] = {horner(m, 'c1')}",
    ]
    return _kernel(
        f"poly_eval_{m}",
        "pts, win, c, out",
        "pts.shape[0]",
        prologue,
        [("P", "pf", 2), ("O", "of", 2)],
        body,
    )


def poly_eval_rect(m: int) -> str:
    prologue = [
        *_load(m, "c", "c"),
        "    cu = win[0]; cv = win[1]; iu = win[2]; iv = win[3]",
        "    x0 = rect[0] - tol; x1 = rect[1] + tol; y0 = rect[2] - tol; y1 = rect[3] + tol",
        "    pf = pts.reshape(2 * pts.shape[0])",
        "    of = out.reshape(2 * pts.shape[0])",
    ]
    body = [
        "for n in range(m):",
        "    s = (P[2 * n] - cu) * iu",
        "    t = (P[2 * n + 1] - cv) * iv",
        f"    x = {horner(m, 'c0')}",
        f"    y = {horner(m, 'c1')}",
        "    O[2 * n] = x",
        "    O[2 * n + 1] = y",
        "    D[n] = not ((x0 <= x) & (x <= x1) & (y0 <= y) & (y <= y1))",
    ]
    return _kernel(
        f"poly_eval_rect_{m}",
        "pts, win, c, rect, tol, out, ood",
        "pts.shape[0]",
        prologue,
        [("P", "pf", 2), ("O", "of", 2), ("D", "ood", 1)],
        body,
    )


def _newton_step(m: int) -> list[str]:
    """Residual target − P(u, v) and the Jacobian of P (device units)."""
    md = m - 1
    return [
        "s = (u - cu) * iu",
        "t = (v - cv) * iv",
        f"rx = tx - ({horner(m, 'c0')})",
        f"ry = ty - ({horner(m, 'c1')})",
        f"j00 = ({horner(md, 'd0')}) * iu",
        f"j10 = ({horner(md, 'd1')}) * iu",
        f"j01 = ({horner(md, 'e0')}) * iv",
        f"j11 = ({horner(md, 'e1')}) * iv",
    ]


def poly_newton(m: int) -> str:
    """Newton on P(u) = target with the analytic Jacobian (derivative polynomials).

    Per point: from ``start``, step until both |du| and |dv| are ≤ tol, at most
    ``maxit`` steps; a zero or non-finite Jacobian determinant stops it unconverged.
    ``bad`` also marks a determinant whose sign differs from ``orient`` (a fold).
    """
    vector_pass = [
        "left = 0",
        "for n in range(m):",
        "    r = RUN[n]",
        "    u = O[2 * n]",
        "    v = O[2 * n + 1]",
        "    tx = T[2 * n]",
        "    ty = T[2 * n + 1]",
        *_indent(_newton_step(m), 4),
        "    dn = j00 * j11 - j01 * j10",
        "    du = (j11 * rx - j01 * ry) / dn",
        "    dv = (j00 * ry - j10 * rx) / dn",
        "    fail = r & ((dn == 0.0) | (not np.isfinite(dn)))",
        "    go = r & (not fail)",
        "    O[2 * n] = u + du if go else u",
        "    O[2 * n + 1] = v + dv if go else v",
        "    DET[n] = dn if r else DET[n]",
        "    FAIL[n] = FAIL[n] | fail",
        "    rn = go & (not ((abs(du) <= tol) & (abs(dv) <= tol)))",
        "    RUN[n] = rn",
        "    left += rn",
        "it += 1",
    ]
    scalar = [
        "for n in range(m):",
        "    if not RUN[n]:",
        "        continue",
        "    u = O[2 * n]",
        "    v = O[2 * n + 1]",
        "    tx = T[2 * n]",
        "    ty = T[2 * n + 1]",
        "    det = DET[n]",
        "    converged = False",
        "    for _ in range(maxit - it):",
        *_indent(_newton_step(m), 8),
        "        det = j00 * j11 - j01 * j10",
        "        if det == 0.0 or not np.isfinite(det):",
        "            break",
        "        du = (j11 * rx - j01 * ry) / det",
        "        dv = (j00 * ry - j10 * rx) / det",
        "        u += du",
        "        v += dv",
        "        if abs(du) <= tol and abs(dv) <= tol:",
        "            converged = True",
        "            break",
        "    O[2 * n] = u",
        "    O[2 * n + 1] = v",
        "    DET[n] = det",
        "    RUN[n] = not converged",
    ]
    body = [
        "for n in range(m):",
        "    O[2 * n] = S[2 * n]",
        "    O[2 * n + 1] = S[2 * n + 1]",
        "    DET[n] = 0.0",
        "    RUN[n] = True",
        "    FAIL[n] = False",
        "it = 0",
        "left = m",
        "while left > 0 and it < maxit and left * VECTOR_SHARE >= m:",
        *_indent(vector_pass, 4),
        "if left > 0 and it < maxit:",
        *_indent(scalar, 4),
        "for n in range(m):",
        "    B[n] = RUN[n] | FAIL[n] | (DET[n] * orient <= 0.0)",
    ]
    prologue = [
        *_load(m, "c", "c"),
        *_load(m - 1, "cs", "d"),
        *_load(m - 1, "ct", "e"),
        "    cu = win[0]; cv = win[1]; iu = win[2]; iv = win[3]",
        "    tf = targets.reshape(2 * targets.shape[0])",
        "    sf = start.reshape(2 * targets.shape[0])",
        "    of = out.reshape(2 * targets.shape[0])",
    ]
    return _kernel(
        f"poly_newton_{m}",
        "targets, start, win, c, cs, ct, orient, tol, maxit, out, bad",
        "targets.shape[0]",
        prologue,
        [("T", "tf", 2), ("S", "sf", 2), ("O", "of", 2), ("B", "bad", 1)],
        body,
        _scratch(floats=["DET"], bools=["RUN", "FAIL"]),
    )


#: Corner values of a residual-table cell in registers: (p00, p10, p01, p11) of x,
#: interleaved with those of y, as the table stores them.
_G = [f"g{k}" for k in range(8)]


def _fixed_point_loop(cells: list[str]) -> list[str]:
    """The scalar fixed-point loop from (x, y), with ``rest`` steps left."""
    return [
        "converged = False",
        "for _ in range(rest):",
        *_indent(cells, 4),
        "    xn = px + bilinear(tf, row, 0, i, j, a, b)",
        "    yn = py + bilinear(tf, row, 1, i, j, a, b)",
        "    step = max(abs(xn - x), abs(yn - y))",
        "    x = xn",
        "    y = yn",
        "    if step <= tol:",
        "        converged = True",
        "        break",
    ]


def combined_forward(m: int) -> str:
    """Solve x = P(u) + D(x) by fixed-point iteration from x = P(u).

    Per point: iterate until a step moves x by at most ``tol`` (max norm), at most
    ``maxit`` steps; the point is flagged ``bad`` otherwise, and ``ood`` where the
    solution leaves ``rect`` widened by ``tol_dom``.

    Step-1 tables (the default) take the vector path: the cell of P(u) is looked up
    once, and the vector passes step every point that stays in it — all of them by
    the same number of steps, ``it``. A point whose iterate leaves that cell (one in a
    few thousand: the iterates move by µm, the cells are mm) is redone from the start
    by the scalar loop, as is one still iterating when the passes stop. Tables of other
    steps, whose cells need the index arrays, take the scalar loop throughout.
    """
    cells1 = [
        "j, a = table_cell1((x - x0) * isx, jmax)",
        "i, b = table_cell1((y - y0) * isy, imax)",
    ]
    cells_k = [
        "j, a = table_cell((x - x0) * isx, idx_x, k)",
        "i, b = table_cell((y - y0) * isy, idx_y, k)",
    ]
    start = [
        "for n in range(m):",
        "    s = (P[2 * n] - cu) * iu",
        "    t = (P[2 * n + 1] - cv) * iv",
        f"    px = {horner(m, 'c0')}",
        f"    py = {horner(m, 'c1')}",
        "    PX[n] = px",
        "    PY[n] = py",
        "    O[2 * n] = px",
        "    O[2 * n + 1] = py",
        "    CJ[n] = clampf(np.floor((px - x0) * isx), 0.0, jmax)",
        "    CI[n] = clampf(np.floor((py - y0) * isy), 0.0, imax)",
        "    RUN[n] = True",
        "    CONV[n] = False",
        "    MOVED[n] = False",
        "for n in range(m):",
        "    q = int(CI[n]) * row + 2 * int(CJ[n])",
        *[f"    G{o}[n] = tf[uidx(q + {o})]" for o in range(4)],
        *[f"    G{4 + o}[n] = tf[uidx(q + row + {o})]" for o in range(4)],
    ]
    steps: list[str] = []
    for _ in range(FIXED_POINT_STEPS):
        steps += [
            "fx = (x - x0) * isx",
            "fy = (y - y0) * isy",
            "fj = clampf(np.floor(fx), 0.0, jmax)",
            "fi = clampf(np.floor(fy), 0.0, imax)",
            "a = fx - fj",
            "b = fy - fi",
            "same = (fj == cj) & (fi == ci)",
            "mv = mv | (r & (not same))",
            "r = r & same",
            f"xn = px + ({_lerp(_G[0::2])})",
            f"yn = py + ({_lerp(_G[1::2])})",
            "step = max(abs(xn - x), abs(yn - y))",
            "x = xn if r else x",
            "y = yn if r else y",
            "conv = r & (step <= tol)",
            "done = done | conv",
            "r = r & (not conv)",
        ]
    vector_pass = [
        "left = 0",
        "for n in range(m):",
        "    r = RUN[n]",
        "    x = O[2 * n]",
        "    y = O[2 * n + 1]",
        "    px = PX[n]",
        "    py = PY[n]",
        "    cj = CJ[n]",
        "    ci = CI[n]",
        *[f"    {g} = {g.upper()}[n]" for g in _G],
        "    done = CONV[n]",
        "    mv = MOVED[n]",
        *_indent(steps, 4),
        "    O[2 * n] = x",
        "    O[2 * n + 1] = y",
        "    CONV[n] = done",
        "    RUN[n] = r",
        "    MOVED[n] = mv",
        "    left += r",
        f"it += {FIXED_POINT_STEPS}",
    ]
    scalar = [
        "for n in range(m):",
        "    if MOVED[n]:",
        "        x = PX[n]",
        "        y = PY[n]",
        "        rest = maxit",
        "    elif RUN[n]:",
        "        x = O[2 * n]",
        "        y = O[2 * n + 1]",
        "        rest = maxit - it",
        "    else:",
        "        continue",
        "    px = PX[n]",
        "    py = PY[n]",
        *_indent(_fixed_point_loop(cells1), 4),
        "    O[2 * n] = x",
        "    O[2 * n + 1] = y",
        "    CONV[n] = converged",
    ]
    finish = [
        "for n in range(m):",
        "    x = O[2 * n]",
        "    y = O[2 * n + 1]",
        "    B[n] = not CONV[n]",
        "    D[n] = not ((rx0 <= x) & (x <= rx1) & (ry0 <= y) & (y <= ry1))",
    ]
    general = [
        "for n in range(m):",
        "    s = (P[2 * n] - cu) * iu",
        "    t = (P[2 * n + 1] - cv) * iv",
        f"    px = {horner(m, 'c0')}",
        f"    py = {horner(m, 'c1')}",
        "    x = px",
        "    y = py",
        "    rest = maxit",
        *_indent(_fixed_point_loop(cells_k), 4),
        "    O[2 * n] = x",
        "    O[2 * n + 1] = y",
        "    B[n] = not converged",
        "    D[n] = not ((rx0 <= x) & (x <= rx1) & (ry0 <= y) & (y <= ry1))",
    ]
    body = [
        "if k1:",
        *_indent(start, 4),
        "    it = 0",
        "    left = m",
        f"    while left > 0 and left * VECTOR_SHARE >= m and it + {FIXED_POINT_STEPS} <= maxit:",
        *_indent(vector_pass, 8),
        *_indent(scalar, 4),
        *_indent(finish, 4),
        "else:",
        *_indent(general, 4),
    ]
    prologue = [
        *_load(m, "c", "c"),
        "    cu = win[0]; cv = win[1]; iu = win[2]; iv = win[3]",
        "    x0 = lat[0]; y0 = lat[1]; isx = lat[2]; isy = lat[3]",
        "    rx0 = rect[0] - tol_dom; rx1 = rect[1] + tol_dom",
        "    ry0 = rect[2] - tol_dom; ry1 = rect[3] + tol_dom",
        "    tf = table.reshape(table.size)",
        "    row = 2 * table.shape[1]",
        "    jmax = idx_x.shape[0] - 2.0; imax = idx_y.shape[0] - 2.0",
        "    k1 = is_step1(idx_x, idx_y, k)",
        "    pf = pts.reshape(2 * pts.shape[0])",
        "    of = out.reshape(2 * pts.shape[0])",
    ]
    return _kernel(
        f"combined_forward_{m}",
        "pts, win, c, lat, idx_x, idx_y, k, table, rect, tol_dom, tol, maxit, out, ood, bad",
        "pts.shape[0]",
        prologue,
        [("P", "pf", 2), ("O", "of", 2), ("D", "ood", 1), ("B", "bad", 1)],
        body,
        _scratch(
            floats=["PX", "PY", "CJ", "CI", *[f"G{o}" for o in range(8)]],
            bools=["RUN", "CONV", "MOVED"],
        ),
    )


def grid_forward(m: int) -> str:
    """Locate the distorted cell of each point, then invert its bilinear map exactly.

    The vector passes invert the cell that the locator polynomial points at, from the
    locator's fractional position in it; points whose solution leaves that cell, or
    whose Newton has not converged, go through the scalar cell walk ``grid_walk``,
    which starts again from the same cell (so the result is the walk's, bit for bit).
    """
    locate = [
        "pu = P[2 * n]",
        "pv = P[2 * n + 1]",
        "s = (pu - cu) * iu",
        "t = (pv - cv) * iv",
        f"fx = ({horner(m, 'c0')} - x0) * isx",
        f"fy = ({horner(m, 'c1')} - y0) * isy",
    ]
    coef = ["B0", "B1", "C0", "C1", "D0", "D1"]
    cell_steps: list[str] = []
    for _ in range(CELL_STEPS):
        cell_steps += [
            "f0 = b0 * s + c0 * t + d0 * s * t - qu",
            "f1 = b1 * s + c1 * t + d1 * s * t - qv",
            "j00 = b0 + d0 * t",
            "j01 = c0 + d0 * s",
            "j10 = b1 + d1 * t",
            "j11 = c1 + d1 * s",
            "det = j00 * j11 - j01 * j10",
            "ds = (j11 * f0 - j01 * f1) / det",
            "dt = (j00 * f1 - j10 * f0) / det",
            "go = r & (not ((det == 0.0) | (not np.isfinite(det))))",
            "s = s - ds if go else s",
            "t = t - dt if go else t",
            "conv = go & (abs(ds) + abs(dt) <= 1e-13 * (1.0 + abs(s) + abs(t)))",
            "ok = ok | conv",
            "r = go & (not conv)",
        ]
    vector_pass = [
        "left = 0",
        "for n in range(m):",
        "    r = RUN[n]",
        "    ok = OK[n]",
        "    s = SS[n]",
        "    t = TT[n]",
        "    qu = QU[n]",
        "    qv = QV[n]",
        *[f"    {c.lower()} = {c}[n]" for c in coef],
        *_indent(cell_steps, 4),
        "    OK[n] = ok",
        "    RUN[n] = r",
        "    SS[n] = s",
        "    TT[n] = t",
        "    left += r",
        f"it += {CELL_STEPS}",
    ]
    body = [
        "for n in range(m):",
        *_indent(locate, 4),
        "    fj = clampf(np.floor(fx), 0.0, jmax)",
        "    fi = clampf(np.floor(fy), 0.0, imax)",
        "    FJ[n] = fj",
        "    FI[n] = fi",
        "    CELL[n] = int(fi) * ncell + int(fj)",
        "    SS[n] = min(max(fx - fj, 0.0), 1.0)",
        "    TT[n] = min(max(fy - fi, 0.0), 1.0)",
        "    RUN[n] = True",
        "    OK[n] = False",
        "for n in range(m):",
        "    cell = CELL[n]",
        "    q = 8 * cell",
        "    QU[n] = P[2 * n] - cf[uidx(q)]",
        "    QV[n] = P[2 * n + 1] - cf[uidx(q + 1)]",
        *[f"    {c}[n] = cf[uidx(q + {k + 2})]" for k, c in enumerate(coef)],
        "    B[n] = ff[uidx(cell)]",
        "it = 0",
        "left = m",
        f"while left > 0 and it + {CELL_STEPS} <= {CELL_MAXIT} and left * VECTOR_SHARE >= m:",
        *_indent(vector_pass, 4),
        "for n in range(m):",
        "    s = SS[n]",
        "    t = TT[n]",
        "    viol = max(max(-s, s - 1.0), max(-t, t - 1.0), 0.0)",
        "    O[2 * n] = x0 + (FJ[n] + s) / isx",
        "    O[2 * n + 1] = y0 + (FI[n] + t) / isy",
        "    D[n] = False",
        "    TODO[n] = not (OK[n] & (viol <= tol))",
        "for n in range(m):",
        "    if not TODO[n]:",
        "        continue",
        *_indent(locate, 4),
        "    gx, gy, o, b = grid_walk(cf, ff, ncols, nrows, fx, fy, pu, pv, tol)",
        "    O[2 * n] = x0 + gx / isx",
        "    O[2 * n + 1] = y0 + gy / isy",
        "    D[n] = o",
        "    B[n] = b",
    ]
    prologue = [
        *_load(m, "c", "c"),
        "    cu = win[0]; cv = win[1]; iu = win[2]; iv = win[3]",
        "    x0 = lat[0]; y0 = lat[1]; isx = lat[2]; isy = lat[3]",
        "    jmax = ncols - 2.0; imax = nrows - 2.0",
        "    ncell = ncols - 1",
        "    cf = cells.reshape(cells.size)",
        "    ff = folded.reshape(folded.size)",
        "    pf = pts.reshape(2 * pts.shape[0])",
        "    of = out.reshape(2 * pts.shape[0])",
    ]
    return _kernel(
        f"grid_forward_{m}",
        "pts, win, c, lat, ncols, nrows, cells, folded, tol, out, ood, bad",
        "pts.shape[0]",
        prologue,
        [("P", "pf", 2), ("O", "of", 2), ("D", "ood", 1), ("B", "bad", 1)],
        body,
        _scratch(
            floats=["FJ", "FI", "SS", "TT", "QU", "QV", *coef],
            ints=["CELL"],
            bools=["RUN", "OK", "TODO"],
        ),
    )


def generate() -> str:
    parts = [HEADER]
    for m in DEGREES:
        parts += [poly_eval(m), poly_eval_rect(m), poly_newton(m), combined_forward(m)]
    for m in LOCATOR_DEGREES:
        parts.append(grid_forward(m))
    return "\n\n\n".join(parts) + "\n"


if __name__ == "__main__":
    TARGET.write_text(generate())
    print(f"wrote {TARGET}")
