"""``interp``: bilinear interpolation of the measured node table.

Inverse (x, y) → (u, v): the table interpolated at the plate position. Forward: find
the cell whose bilinear image holds (u, v) — starting where the ``locator``
polynomial points, walking to neighbouring cells — and invert that cell's map by
Newton; the result is the lattice position j + s, i + t of the solution.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ._base import Evaluation, no_flags, register
from ._common import (
    CELL_MAXIT,
    DOMAIN_TOLERANCE_STEPS,
    BoolArray,
    FloatArray,
    IntArray,
    Lattice,
    ModelFormatError,
    Poly,
    Solver,
    _floats,
    bilinear,
    clamp_floor,
    field,
    outside_rect,
)


def folded_cells(table: FloatArray) -> BoolArray:
    """(rows − 1, cols − 1) True where a cell's bilinear map changes orientation."""
    p00, p10 = table[:-1, :-1], table[:-1, 1:]
    p01, p11 = table[1:, :-1], table[1:, 1:]

    def cross(a: FloatArray, b: FloatArray) -> FloatArray:
        out: FloatArray = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
        return out

    dets = np.stack(
        [
            cross(p10 - p00, p01 - p00),
            cross(p10 - p00, p11 - p10),
            cross(p11 - p01, p01 - p00),
            cross(p11 - p01, p11 - p10),
        ]
    )
    orient = 1.0 if np.median(dets) > 0 else -1.0
    return np.asarray((dets * orient <= 0).any(axis=0))


def invert_cells(
    cells: FloatArray, pu: FloatArray, pv: FloatArray, s: FloatArray, t: FloatArray
) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Solve a + b s + c t + d s t = (pu, pv) for (s, t) by Newton, per point.

    ``cells`` (N, 8) rows (a0, a1, b0, b1, c0, c1, d0, d1); at most 40 steps; converged
    once |ds| + |dt| ≤ 1e-13 (1 + |s| + |t|); a zero or non-finite determinant stops a
    point unconverged.
    """
    a0, a1, b0, b1, c0, c1, d0, d1 = (cells[:, k] for k in range(8))
    # Relative to the cell's first corner: device coordinates carry large offsets.
    qu, qv = pu - a0, pv - a1
    s, t = s.copy(), t.copy()
    ok = np.zeros(s.shape[0], dtype=bool)
    active = np.arange(s.shape[0])
    for _ in range(CELL_MAXIT):
        if active.size == 0:
            break
        sa, ta = s[active], t[active]
        B0, B1, C0, C1, D0, D1 = (x[active] for x in (b0, b1, c0, c1, d0, d1))
        f0 = B0 * sa + C0 * ta + D0 * sa * ta - qu[active]
        f1 = B1 * sa + C1 * ta + D1 * sa * ta - qv[active]
        j00 = B0 + D0 * ta
        j01 = C0 + D0 * sa
        j10 = B1 + D1 * ta
        j11 = C1 + D1 * sa
        det = j00 * j11 - j01 * j10
        fail = (det == 0.0) | ~np.isfinite(det)
        with np.errstate(divide="ignore", invalid="ignore"):
            ds = (j11 * f0 - j01 * f1) / det
            dt = (j00 * f1 - j10 * f0) / det
        go = ~fail
        sn, tn = sa - ds, ta - dt
        s[active[go]] = sn[go]
        t[active[go]] = tn[go]
        conv = go & (np.abs(ds) + np.abs(dt) <= 1e-13 * (1.0 + np.abs(sn) + np.abs(tn)))
        ok[active[conv]] = True
        active = active[go & ~conv]
    return s, t, ok


@dataclass(frozen=True)
class InterpEvaluator:
    lattice: Lattice
    table: FloatArray  # (rows, cols, 2) device units
    locator: Poly
    solver: Solver
    cells: FloatArray  # (rows − 1, cols − 1, 8)
    folded: BoolArray  # (rows − 1, cols − 1)

    def inverse_fit(self, pts: FloatArray) -> Evaluation:
        lat = self.lattice
        isx, isy = lat.inv_step
        fx = (pts[:, 0] - lat.x0) * isx
        fy = (pts[:, 1] - lat.y0) * isy
        fj = clamp_floor(fx, lat.cols - 2.0)
        fi = clamp_floor(fy, lat.rows - 2.0)
        out = bilinear(self.table, fi.astype(np.int64), fj.astype(np.int64), fx - fj, fy - fi)
        tol = DOMAIN_TOLERANCE_STEPS
        inside = (
            (-tol <= fx) & (fx <= lat.cols - 1 + tol) & (-tol <= fy) & (fy <= lat.rows - 1 + tol)
        )
        return Evaluation(out, np.asarray(~inside), no_flags(len(pts)))

    def inverse_exact(self, pts: FloatArray) -> Evaluation:
        # The table interpolation is the exact inverse of the cell-wise forward map.
        return self.inverse_fit(pts)

    def forward(self, pts: FloatArray) -> Evaluation:
        lat = self.lattice
        isx, isy = lat.inv_step
        loc = self.locator(pts)
        fx = (loc[:, 0] - lat.x0) * isx
        fy = (loc[:, 1] - lat.y0) * isy
        gx, gy, ood, bad = self._walk(fx, fy, pts[:, 0], pts[:, 1])
        out = np.stack([lat.x0 + gx / isx, lat.y0 + gy / isy], axis=1)
        # The walk flags anything outside the cells; the domain keeps a tolerance band.
        ood &= outside_rect(out, lat.rect, lat.domain_tolerance)
        out[bad] = np.nan
        return Evaluation(out, ood, bad)

    def _walk(
        self, fx: FloatArray, fy: FloatArray, pu: FloatArray, pv: FloatArray
    ) -> tuple[FloatArray, FloatArray, BoolArray, BoolArray]:
        """Every point's cell walk, vectorised over the points still walking.

        From the cell of the locator's position, invert the cell's map; a solution
        outside [0, 1]² moves the walk by its integer part; the walk is bounded and
        keeps the cell whose local coordinates violate [0, 1]² least.
        """
        lat = self.lattice
        tol = self.solver.cell_tol
        n = fx.shape[0]
        ncols, nrows = lat.cols, lat.rows
        j: IntArray = clamp_floor(fx, ncols - 2.0).astype(np.int64)
        i: IntArray = clamp_floor(fy, nrows - 2.0).astype(np.int64)
        s0 = np.fmin(np.fmax(fx - j, 0.0), 1.0)
        t0 = np.fmin(np.fmax(fy - i, 0.0), 1.0)
        best_i, best_j = i.copy(), j.copy()
        best_s = np.full(n, 0.5)
        best_t = np.full(n, 0.5)
        best_viol = np.full(n, np.inf)
        best_ok = np.zeros(n, dtype=bool)
        active = np.arange(n)
        flat = self.cells.reshape(-1, 8)
        for _ in range(2 * (ncols + nrows)):
            if active.size == 0:
                break
            ia, ja = i[active], j[active]
            s, t, ok = invert_cells(
                flat[ia * (ncols - 1) + ja], pu[active], pv[active], s0[active], t0[active]
            )
            viol = np.maximum.reduce([-s, s - 1.0, -t, t - 1.0, np.zeros_like(s)])
            viol = np.where(ok, viol, np.inf)
            better = viol < best_viol[active]
            upd = active[better]
            best_viol[upd] = viol[better]
            best_i[upd], best_j[upd] = ia[better], ja[better]
            best_s[upd], best_t[upd] = s[better], t[better]
            best_ok[upd] = ok[better]
            stop = (viol <= tol) | ~ok
            dj = np.where((s < -tol) | (s > 1.0 + tol), np.floor(s), 0.0)
            di = np.where((t < -tol) | (t > 1.0 + tol), np.floor(t), 0.0)
            with np.errstate(invalid="ignore"):
                nj = np.clip(ja + np.nan_to_num(dj).astype(np.int64), 0, ncols - 2)
                ni = np.clip(ia + np.nan_to_num(di).astype(np.int64), 0, nrows - 2)
            stop |= (ni == ia) & (nj == ja)
            go = ~stop
            moving = active[go]
            s0[moving] = np.fmin(np.fmax(s[go] - (nj[go] - ja[go]), 0.0), 1.0)
            t0[moving] = np.fmin(np.fmax(t[go] - (ni[go] - ia[go]), 0.0), 1.0)
            i[moving], j[moving] = ni[go], nj[go]
            active = moving
        bad = ~best_ok | self.folded[best_i, best_j]
        return best_j + best_s, best_i + best_t, best_viol > tol, bad


@register("interp")
def build(d: dict[str, Any], solver: Solver) -> InterpEvaluator:
    lattice = Lattice.from_dict(field(d, "lattice", "model"))
    table = _floats(field(d, "table", "model"), (lattice.rows, lattice.cols, 2), "table")
    if not np.isfinite(table).all():
        raise ModelFormatError("table must hold finite numbers only (holes are filled)")
    p00, p10 = table[:-1, :-1], table[:-1, 1:]
    p01, p11 = table[1:, :-1], table[1:, 1:]
    cells = np.concatenate([p00, p10 - p00, p01 - p00, p11 - p10 - p01 + p00], axis=-1)
    return InterpEvaluator(
        lattice,
        table,
        Poly.from_dict(field(d, "locator", "model"), "locator"),
        solver,
        np.ascontiguousarray(cells),
        folded_cells(table),
    )
