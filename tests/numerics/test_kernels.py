"""Compiled kernels against plain-numpy references, serial against parallel, and upkeep.

Every kernel family is run on random data — including points outside the tables, NaN
points and iteration limits small enough to leave points unconverged, so that both the
vector passes and the scalar clean-up paths are exercised — and compared with a
vectorised numpy implementation written here from the kernels' documented semantics.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from app.numerics import kernelgen, kernels
from app.numerics.models import coarse_indices
from app.numerics.poly import derivative_coefficients, fit_poly

RNG_SEED = 0
#: Not a multiple of the block size: the last block is partial.
N_PARALLEL = 5 * kernelgen.BLOCK + 37


# --------------------------------------------------------------------------- references


def poly_ref(c: np.ndarray, m: int, win: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(N, 2) Σ c[:, k] s^a t^b over the graded-lex terms, s, t normalised by ``win``."""
    s = (pts[:, 0] - win[0]) * win[2]
    t = (pts[:, 1] - win[1]) * win[3]
    out = np.zeros((pts.shape[0], 2))
    for (a, b), k in kernelgen._index(m).items():
        out += np.outer(s**a * t**b, c[:, k])
    return out


def outside_ref(pts: np.ndarray, rect: np.ndarray, tol: float) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        inside = (
            (pts[:, 0] >= rect[0] - tol)
            & (pts[:, 0] <= rect[1] + tol)
            & (pts[:, 1] >= rect[2] - tol)
            & (pts[:, 1] <= rect[3] + tol)
        )
    return ~inside


def cells_ref(f: np.ndarray, idx: np.ndarray, k: float) -> tuple[np.ndarray, np.ndarray]:
    """Cell (clamped to the table, NaN to the first) and local coordinate of lattice index f."""
    with np.errstate(invalid="ignore"):
        c = np.floor(f / k)
    c = np.where(np.isnan(c), 0, np.clip(c, 0, idx.size - 2)).astype(np.int64)
    return c, (f - idx[c]) / (idx[c + 1] - idx[c])


def table_ref(
    table: np.ndarray, idx_x: np.ndarray, idx_y: np.ndarray, k: float, lat: np.ndarray, pts
) -> np.ndarray:
    """(N, 2) bilinear interpolation of a (ny, nx, 2) table on the lattice ``lat``."""
    j, a = cells_ref((pts[:, 0] - lat[0]) * lat[2], idx_x, k)
    i, b = cells_ref((pts[:, 1] - lat[1]) * lat[3], idx_y, k)
    a, b = a[:, None], b[:, None]
    return (
        table[i, j] * (1 - a) * (1 - b)
        + table[i, j + 1] * a * (1 - b)
        + table[i + 1, j] * (1 - a) * b
        + table[i + 1, j + 1] * a * b
    )


def newton_ref(targets, start, win, c, m, orient, tol, maxit):
    """Per-point Newton on P(u) = target, stopped like the kernel (both steps ≤ tol)."""
    cs, ct = derivative_coefficients(c.T, m)
    u = start.copy()
    running = np.ones(len(u), dtype=bool)
    converged = np.zeros(len(u), dtype=bool)
    det = np.zeros(len(u))
    for _ in range(maxit):
        if not running.any():
            break
        r = np.flatnonzero(running)
        res = targets[r] - poly_ref(c, m, win, u[r])
        ds = poly_ref(cs, m - 1, win, u[r]) * win[2]  # (∂x/∂u, ∂y/∂u)
        dt = poly_ref(ct, m - 1, win, u[r]) * win[3]
        d = ds[:, 0] * dt[:, 1] - dt[:, 0] * ds[:, 1]
        det[r] = d
        ok = (d != 0) & np.isfinite(d)
        r, res, ds, dt, d = r[ok], res[ok], ds[ok], dt[ok], d[ok]
        running[np.flatnonzero(running)[~ok]] = False
        du = (dt[:, 1] * res[:, 0] - dt[:, 0] * res[:, 1]) / d
        dv = (ds[:, 0] * res[:, 1] - ds[:, 1] * res[:, 0]) / d
        u[r, 0] += du
        u[r, 1] += dv
        conv = (np.abs(du) <= tol) & (np.abs(dv) <= tol)
        converged[r[conv]] = True
        running[r[conv]] = False
    return u, ~converged | (det * orient <= 0)


def fixed_point_ref(pts, win, c, m, lat, idx_x, idx_y, k, table, tol, maxit):
    """x = P(u) + D(x) iterated from P(u) until a step is ≤ tol (max norm)."""
    p = poly_ref(c, m, win, pts)
    x = p.copy()
    running = np.ones(len(x), dtype=bool)
    converged = np.zeros(len(x), dtype=bool)
    for _ in range(maxit):
        r = np.flatnonzero(running)
        if r.size == 0:
            break
        xn = p[r] + table_ref(table, idx_x, idx_y, k, lat, x[r])
        step = np.abs(xn - x[r]).max(axis=1)
        x[r] = xn
        done = step <= tol
        converged[r[done]] = True
        running[r[done]] = False
    return x, ~converged


def invert_all_cells_ref(table: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(N, 2) lattice coordinates (j + s, i + t) of each point, found by solving the
    bilinear map of every cell (Newton from the cell centre) and keeping the cell that
    contains the solution; NaN where none does."""
    out = np.full(pts.shape, np.nan)
    rows, cols = table.shape[:2]
    for i in range(rows - 1):
        for j in range(cols - 1):
            p00, p10, p01, p11 = table[i, j], table[i, j + 1], table[i + 1, j], table[i + 1, j + 1]
            b, c, d = p10 - p00, p01 - p00, p11 - p10 - p01 + p00
            s = np.full(len(pts), 0.5)
            t = np.full(len(pts), 0.5)
            with np.errstate(all="ignore"):  # far cells diverge; they are not kept
                for _ in range(30):
                    f = p00 + np.outer(s, b) + np.outer(t, c) + np.outer(s * t, d) - pts
                    j00, j01 = b[0] + d[0] * t, c[0] + d[0] * s
                    j10, j11 = b[1] + d[1] * t, c[1] + d[1] * s
                    det = j00 * j11 - j01 * j10
                    s = s - (j11 * f[:, 0] - j01 * f[:, 1]) / det
                    t = t - (j00 * f[:, 1] - j10 * f[:, 0]) / det
                inside = (s >= -1e-9) & (s <= 1 + 1e-9) & (t >= -1e-9) & (t <= 1 + 1e-9)
            out[inside] = np.column_stack([j + s, i + t])[inside]
    return out


# --------------------------------------------------------------------------- data


def random_poly(m: int, rng: np.random.Generator, scale=(50.0, 40.0)) -> np.ndarray:
    """(2, n_terms) near-affine power coefficients: x ≈ scale_x s, y ≈ scale_y t."""
    idx = kernelgen._index(m)
    c = np.zeros((2, len(idx)))
    c[:, idx[(0, 0)]] = rng.normal(0, 0.5, 2)
    c[0, idx[(1, 0)]], c[1, idx[(0, 1)]] = scale
    for (a, b), k in idx.items():
        if a + b >= 1 and (a, b) not in ((1, 0), (0, 1)):
            c[:, k] += rng.normal(0, 0.3 / (a + b) ** 2, 2)
        elif (a, b) == (0, 1):
            c[0, k] += rng.normal(0, 0.2)
        elif (a, b) == (1, 0):
            c[1, k] += rng.normal(0, 0.2)
    return c


def frozen(*arrays: np.ndarray) -> None:
    for a in arrays:
        a.setflags(write=False)


@pytest.fixture(scope="module")
def rng() -> np.random.Generator:
    return np.random.default_rng(RNG_SEED)


# Lattice of the residual and node tables: 9 rows × 12 columns, steps 10 mm × 8 mm.
NY, NX, STEP_X, STEP_Y = 9, 12, 10.0, 8.0
LAT = np.array([-55.0, -32.0, 1 / STEP_X, 1 / STEP_Y])
RECT = np.array([-55.0, -55.0 + (NX - 1) * STEP_X, -32.0, -32.0 + (NY - 1) * STEP_Y])
frozen(LAT, RECT)


def plate_points(rng: np.random.Generator, n: int, margin: float = 5.0) -> np.ndarray:
    """(n, 2) mm on and around the plate rectangle, a few NaN."""
    pts = np.column_stack(
        [
            rng.uniform(RECT[0] - margin, RECT[1] + margin, n),
            rng.uniform(RECT[2] - margin, RECT[3] + margin, n),
        ]
    )
    pts[rng.choice(n, max(1, n // 200), replace=False), rng.integers(0, 2)] = np.nan
    return pts


# --------------------------------------------------------------------------- upkeep


def test_generated_module_is_up_to_date() -> None:
    assert kernelgen.TARGET.read_text() == kernelgen.generate(), (
        "app/numerics/_generated.py is stale: run python -m app.numerics.kernelgen"
    )


def test_warm_up_compiles_every_kernel() -> None:
    expected = {
        (name, d) for name in kernels.SIGNATURES for d in kernels.PER_DEGREE.get(name, (0,))
    }
    assert kernels.warm_up() == len(expected)
    for name, d in expected:
        fn = kernels.worker(name, d)
        assert len(fn.signatures) == 1, (name, d)
        assert kernels.worker(name, d) is fn


# --------------------------------------------------------------------------- one pass


@pytest.mark.parametrize("m", kernelgen.DEGREES)
def test_poly_eval_matches_numpy(rng, m: int) -> None:
    win = np.array([1.0e5, 0.9e5, 1 / 2.0e4, 1 / 1.5e4])
    c = random_poly(m, rng)
    pts = np.column_stack([rng.uniform(0.8e5, 1.2e5, 3000), rng.uniform(0.75e5, 1.05e5, 3000)])
    frozen(win, c, pts)
    out = np.empty_like(pts)
    kernels.get("poly_eval", m)(pts, win, c, out)
    assert_allclose(out, poly_ref(c, m, win, pts), rtol=1e-12, atol=1e-10)

    rect = np.array([-40.0, 40.0, -30.0, 30.0])
    ood = np.empty(len(pts), dtype=bool)
    out2 = np.empty_like(pts)
    kernels.get("poly_eval_rect", m)(pts, win, c, rect, 0.5, out2, ood)
    assert_array_equal(out2, out)
    assert_array_equal(ood, outside_ref(out, rect, 0.5))
    assert 0 < ood.sum() < len(ood)


def test_rect_ood_matches_numpy(rng) -> None:
    pts = plate_points(rng, 4000)
    ood = np.empty(len(pts), dtype=bool)
    kernels.get("rect_ood")(pts, RECT, 0.25, ood)
    assert_array_equal(ood, outside_ref(pts, RECT, 0.25))
    assert ood[np.isnan(pts).any(axis=1)].all()


@pytest.mark.parametrize("k", [1, 2, 3])
def test_table_add_matches_numpy(rng, k: int) -> None:
    idx_x, idx_y = coarse_indices(NX, k), coarse_indices(NY, k)
    table = rng.normal(0, 1e-3, (idx_y.size, idx_x.size, 2))
    pts = plate_points(rng, 4000)
    frozen(idx_x, idx_y, table, pts)
    out0 = rng.normal(0, 1, pts.shape)
    out = out0.copy()
    kernels.get("table_add")(pts, LAT, idx_x, idx_y, float(k), table, out)
    expected = out0 + table_ref(table, idx_x, idx_y, float(k), LAT, pts)
    assert_allclose(out, expected, rtol=1e-13, atol=1e-15)


def lookup_ref(pts, res, table, floor) -> np.ndarray:
    """The uncertainty lookup as three separate steps: a step-1 table lookup into zeros,
    the floor (numpy's maximum), NaN where the result row is NaN."""
    out = np.zeros_like(pts)
    idx_x, idx_y = coarse_indices(table.shape[1], 1), coarse_indices(table.shape[0], 1)
    kernels.get("table_add")(pts, LAT, idx_x, idx_y, 1.0, table, out)
    np.maximum(out, floor, out=out)
    with np.errstate(invalid="ignore"):
        out[np.isnan(res[:, 0] + res[:, 1])] = np.nan
    return out


def test_uncertainty_at_is_the_lookup_it_fuses_bit_for_bit(rng) -> None:
    table = rng.uniform(0.2, 3.0, (NY, NX, 2))
    # A floor above some node values, so that both branches of the floor are taken.
    floor = np.quantile(table.reshape(-1, 2), 0.3, axis=0)
    pts = plate_points(rng, 4000, margin=30.0)
    pts[:5] = [[np.nan, 0.0], [0.0, np.nan], [np.inf, 0.0], [-np.inf, 1e300], [np.inf, -np.inf]]
    res = pts + rng.normal(0, 1, pts.shape)
    res[10:20, 0] = np.nan
    res[20:30, 1] = np.nan
    frozen(table, floor, pts, res)
    for results in (res, pts):
        out = np.empty_like(pts)
        kernels.get("uncertainty_at")(pts, results, LAT, table, floor, out)
        assert_array_equal(out, lookup_ref(pts, results, table, floor))
    finite = np.isfinite(pts).all(axis=1)
    assert (out[finite] >= floor).all() and (out[finite] == floor).any()
    assert np.isnan(out[~finite]).all()  # ±inf: the table's extension is inf − inf


def test_grid_inverse_matches_numpy(rng) -> None:
    table = rng.normal(1e5, 1e4, (NY, NX, 2))
    pts = plate_points(rng, 4000)
    frozen(table, pts)
    out = np.empty_like(pts)
    ood = np.empty(len(pts), dtype=bool)
    tol = 0.01
    kernels.get("grid_inverse")(pts, LAT, NX, NY, table, tol, out, ood)
    idx_x, idx_y = np.arange(NX, dtype=float), np.arange(NY, dtype=float)
    assert_allclose(out, table_ref(table, idx_x, idx_y, 1.0, LAT, pts), rtol=1e-14)
    fx, fy = (pts[:, 0] - LAT[0]) * LAT[2], (pts[:, 1] - LAT[1]) * LAT[3]
    with np.errstate(invalid="ignore"):
        inside = (fx >= -tol) & (fx <= NX - 1 + tol) & (fy >= -tol) & (fy <= NY - 1 + tol)
    assert_array_equal(ood, ~inside)


# --------------------------------------------------------------------------- iterative


@pytest.mark.parametrize("m", kernelgen.DEGREES)
@pytest.mark.parametrize("maxit", [0, 1, 2, 30])
def test_poly_newton_matches_numpy(rng, m: int, maxit: int) -> None:
    win = np.array([1.0e5, 0.9e5, 1 / 2.0e4, 1 / 1.5e4])
    c = random_poly(m, rng)
    cs, ct = derivative_coefficients(c.T, m)
    truth = np.column_stack([rng.uniform(0.8e5, 1.2e5, 2000), rng.uniform(0.75e5, 1.05e5, 2000)])
    targets = poly_ref(c, m, win, truth)
    start = truth + rng.normal(0, 50.0, truth.shape)  # device units
    start[:5] = truth[:5] + 5e3  # far off: more steps
    targets[5, 1] = np.nan
    frozen(win, c, cs, ct, targets, start)
    out = np.empty_like(start)
    bad = np.empty(len(start), dtype=bool)
    kernels.get("poly_newton", m)(targets, start, win, c, cs, ct, 1.0, 1e-9, maxit, out, bad)
    ref_u, ref_bad = newton_ref(targets, start, win, c, m, 1.0, 1e-9, maxit)
    assert_array_equal(bad, ref_bad)
    assert_allclose(out, ref_u, rtol=0, atol=1e-6)
    assert bad[5]
    if maxit == 30:
        assert bad.sum() == 1
        assert_allclose(out[~bad], truth[~bad], rtol=0, atol=1e-6)
    if maxit <= 1:
        assert bad.all()
    # The opposite orientation marks every determinant as a fold.
    kernels.get("poly_newton", m)(targets, start, win, c, cs, ct, -1.0, 1e-9, maxit, out, bad)
    assert bad.all()


@pytest.mark.parametrize("m", kernelgen.DEGREES)
@pytest.mark.parametrize(("k", "maxit"), [(1, 100), (1, 3), (1, 0), (2, 100), (3, 5)])
def test_combined_forward_matches_numpy(rng, m: int, k: int, maxit: int) -> None:
    win = np.array([0.0, 0.0, 1 / 50.0, 1 / 40.0])
    c = random_poly(m, rng)
    idx_x, idx_y = coarse_indices(NX, k), coarse_indices(NY, k)
    table = rng.normal(0, 2e-3, (idx_y.size, idx_x.size, 2))
    pts = plate_points(rng, 3000)  # device units ≈ mm here
    frozen(win, c, idx_x, idx_y, table, pts)
    out = np.empty_like(pts)
    ood = np.empty(len(pts), dtype=bool)
    bad = np.empty(len(pts), dtype=bool)
    tol, tol_dom = 1e-11, 0.2
    args = (pts, win, c, LAT, idx_x, idx_y, float(k), table, RECT, tol_dom, tol, maxit)
    kernels.get("combined_forward", m)(*args, out, ood, bad)
    ref_x, ref_bad = fixed_point_ref(pts, win, c, m, LAT, idx_x, idx_y, float(k), table, tol, maxit)
    assert_array_equal(bad, ref_bad)
    assert_allclose(out, ref_x, rtol=1e-13, atol=1e-12)
    assert_array_equal(ood, outside_ref(out, RECT, tol_dom))
    nan_rows = np.isnan(pts).any(axis=1)
    assert bad[nan_rows].all() and ood[nan_rows].all()
    if maxit == 100:
        assert not bad[~nan_rows].any()
        # The solution solves the equation.
        again = poly_ref(c, m, win, pts) + table_ref(table, idx_x, idx_y, float(k), LAT, out)
        assert_allclose(out[~nan_rows], again[~nan_rows], rtol=0, atol=1e-11)


def lattice_nodes() -> np.ndarray:
    """(NY·NX, 2) ideal node positions, mm."""
    xs, ys = LAT[0] + np.arange(NX) * STEP_X, LAT[1] + np.arange(NY) * STEP_Y
    return np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)


def locator(table: np.ndarray, m: int):
    """The degree-m polynomial from node device coordinates to node positions."""
    return fit_poly(table.reshape(-1, 2), lattice_nodes(), np.ones(NX * NY), m, "legendre").poly


def grid_table(rng: np.random.Generator) -> np.ndarray:
    """(NY, NX, 2) device coordinates of the lattice nodes: a rotated, scaled, smoothly
    distorted image of the plate (counts), with noise far below a cell."""
    y, x = np.mgrid[0:NY, 0:NX].astype(float)
    xmm, ymm = LAT[0] + x * STEP_X, LAT[1] + y * STEP_Y
    u = 1e5 + 1000.0 * (xmm + 2e-3 * ymm) + 40.0 * np.sin(xmm / 30.0)
    v = 1e5 + 1000.0 * (ymm - 2e-3 * xmm) + 30.0 * np.cos(ymm / 25.0)
    return np.stack([u, v], axis=-1) + rng.normal(0, 5.0, (NY, NX, 2))


@pytest.mark.parametrize("m", kernelgen.LOCATOR_DEGREES)
def test_grid_forward_matches_numpy(rng, m: int) -> None:
    table = grid_table(rng)
    loc = locator(table, m)
    cells = kernels.cell_coefficients(table)
    folded = np.zeros((NY - 1, NX - 1), dtype=bool)
    folded[3, 4] = True  # flagged as if it folded
    # Points inside the table, on its nodes, and outside it.
    lattice_xy = plate_points(rng, 3000, margin=-0.5)
    lattice_xy = lattice_xy[np.isfinite(lattice_xy).all(axis=1)]
    idx = np.arange(NX, dtype=float), np.arange(NY, dtype=float)
    inside_uv = table_ref(table, *idx, 1.0, LAT, lattice_xy)
    outside_uv = np.array([[table[0, 0, 0] - 3000.0, 1e5], [1e5, table[-1, -1, 1] + 5000.0]])
    pts = np.concatenate([inside_uv, table.reshape(-1, 2), outside_uv, [[np.nan, 1e5]]])
    frozen(table, cells, folded, pts)
    out = np.empty_like(pts)
    ood = np.empty(len(pts), dtype=bool)
    bad = np.empty(len(pts), dtype=bool)
    kernels.get("grid_forward", m)(
        pts, loc._kwin, loc._kc, LAT, NX, NY, cells, folded, 1e-9, out, ood, bad
    )
    n_in = len(inside_uv) + NX * NY
    ref = invert_all_cells_ref(table, pts[:n_in])
    expected = np.column_stack([LAT[0] + ref[:, 0] / LAT[2], LAT[1] + ref[:, 1] / LAT[3]])
    assert_allclose(out[:n_in], expected, rtol=0, atol=1e-9)
    assert_allclose(out[: len(inside_uv)], lattice_xy, rtol=0, atol=1e-9)
    assert not ood[:n_in].any()
    frac = ref % 1.0
    in_folded = (np.floor(ref[:, 0]) == 4) & (np.floor(ref[:, 1]) == 3)
    in_folded &= ((frac > 1e-6) & (frac < 1 - 1e-6)).all(axis=1)  # not on a shared edge
    assert in_folded.sum() > 5
    assert bad[:n_in][in_folded].all()
    assert ood[n_in:].all() and bad[-1]


# --------------------------------------------------------------------------- serial = parallel


def _parallel_cases(rng: np.random.Generator) -> list[tuple[str, int, Callable[[], tuple]]]:
    """(kernel, degree, make arguments) over every kernel family."""
    n = N_PARALLEL
    win = np.array([0.0, 0.0, 1 / 50.0, 1 / 40.0])
    pts = plate_points(rng, n)
    table1 = rng.normal(0, 2e-3, (NY, NX, 2))
    idx1 = coarse_indices(NX, 1), coarse_indices(NY, 1)
    idx2 = coarse_indices(NX, 2), coarse_indices(NY, 2)
    table2 = rng.normal(0, 2e-3, (idx2[1].size, idx2[0].size, 2))
    gtable = grid_table(rng)
    loc = locator(gtable, 3)
    guv = table_ref(gtable, np.arange(NX, dtype=float), np.arange(NY, dtype=float), 1.0, LAT, pts)
    frozen(win, pts, table1, table2, gtable, guv)
    out2, flags = lambda: np.empty((n, 2)), lambda: np.empty(n, bool)
    cases: list[tuple[str, int, Callable[[], tuple]]] = []
    for m in (1, 3, 5, 7):
        c = random_poly(m, rng)
        cs, ct = derivative_coefficients(c.T, m)
        targets = poly_ref(c, m, win, pts)
        start = pts + rng.normal(0, 0.5, pts.shape)
        frozen(c, cs, ct, targets, start)
        newton = (targets, start, win, c, cs, ct, 1.0, 1e-9, 30)
        cases += [
            ("poly_eval", m, lambda c=c: (pts, win, c, out2())),
            ("poly_eval_rect", m, lambda c=c: (pts, win, c, RECT, 0.1, out2(), flags())),
            ("poly_newton", m, lambda a=newton: (*a, out2(), flags())),
        ]
        for k, tab, idx in ((1, table1, idx1), (2, table2, idx2)):
            comb = (pts, win, c, LAT, *idx, float(k), tab, RECT, 0.1, 1e-11, 100)
            cases.append(("combined_forward", m, lambda a=comb: (*a, out2(), flags(), flags())))
    cells = kernels.cell_coefficients(gtable)
    folded = np.zeros((NY - 1, NX - 1), dtype=bool)
    frozen(cells, folded)
    grid = (guv, loc._kwin, loc._kc, LAT, NX, NY, cells, folded, 1e-9)
    cases += [
        ("grid_forward", 3, lambda: (*grid, out2(), flags(), flags())),
        ("grid_inverse", 0, lambda: (pts, LAT, NX, NY, gtable, 0.01, out2(), flags())),
        ("table_add", 0, lambda: (pts, LAT, *idx2, 2.0, table2, np.zeros((n, 2)))),
        ("rect_ood", 0, lambda: (pts, RECT, 0.1, flags())),
        ("uncertainty_at", 0, lambda: (pts, pts, LAT, table1, table1[0, 0], out2())),
    ]
    return cases


def test_serial_and_parallel_are_bit_identical(rng) -> None:
    for name, m, make in _parallel_cases(rng):
        a, b = make(), make()
        kernels.get(name, m, parallel=False)(*a)
        kernels.get(name, m, parallel=True)(*b)
        for x, y in zip(a, b, strict=True):
            if isinstance(x, np.ndarray) and x.flags.writeable:
                assert_array_equal(x, y, err_msg=f"{name} degree {m}")
        # run() switches by size and agrees too.
        c = make()
        kernels.run(name, m, N_PARALLEL, *c)
        for x, y in zip(a, c, strict=True):
            if isinstance(x, np.ndarray) and x.flags.writeable:
                assert_array_equal(x, y, err_msg=f"{name} degree {m} via run()")


def test_empty_and_single_point_batches(rng) -> None:
    win = np.array([0.0, 0.0, 1 / 50.0, 1 / 40.0])
    c = random_poly(3, rng)
    for n in (0, 1):
        pts = plate_points(rng, 4)[:n]
        out = np.empty((n, 2))
        for parallel in (False, True):
            kernels.get("poly_eval", 3, parallel)(pts, win, c, out)
            assert_allclose(out, poly_ref(c, 3, win, pts), rtol=1e-12)
