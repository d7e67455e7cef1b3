"""The smoother's and the membrane's shortcuts for lattices with a few missing nodes,
against the straightforward computations they replace."""

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from app.numerics.models.residual import FEW_MISSING, GCV_LAMBDAS, GridSmoother, harmonic_fill


def _holes(rng: np.random.Generator, shape: tuple[int, int], share: float) -> np.ndarray:
    valid = np.ones(shape, bool)
    k = max(1, int(share * valid.size))
    valid.flat[rng.choice(valid.size, k, replace=False)] = False
    return valid


def test_the_membrane_fill_is_the_mean_of_the_neighbours() -> None:
    """Two fields with one hole pattern (the second reuses its factorisation)."""
    rng = np.random.default_rng(2)
    valid = _holes(rng, (9, 12), 0.1)
    for _ in range(2):
        y = rng.normal(0, 1, (9, 12))
        filled = harmonic_fill(y, valid)
        assert_array_equal(filled[valid], y[valid])
        padded = np.pad(filled, 1, constant_values=np.nan)
        for i, j in zip(*np.nonzero(~valid), strict=True):
            around = [
                padded[i, j + 1],
                padded[i + 2, j + 1],
                padded[i + 1, j],
                padded[i + 1, j + 2],
            ]
            assert filled[i, j] == pytest.approx(np.nanmean(around), rel=1e-12, abs=1e-14)


@pytest.mark.parametrize("share", [0.004, 0.02, FEW_MISSING])
def test_gcv_residual_sums_with_few_holes_are_the_lattice_fits(share: float) -> None:
    """RSS over the measured nodes for every λ: every node by Parseval less the missing
    nodes' part, against the fit of the whole lattice for every λ."""
    rng = np.random.default_rng(7)
    i, j = np.meshgrid(np.arange(25), np.arange(39), indexing="ij")
    y = np.sin(i / 3.0) * np.cos(j / 5.0) + rng.normal(0, 0.3, (25, 39))
    valid = _holes(rng, (25, 39), share)
    smoother = GridSmoother(25, 39)
    filled = harmonic_fill(y, valid)
    rss, edf, n = smoother._rss_edf(filled, valid)
    coeffs = smoother.Vy.T @ filled @ smoother.Vx
    gains = 1.0 / (1.0 + GCV_LAMBDAS[:, None, None] * smoother.penalty[None])
    fitted = smoother.Vy @ (gains * coeffs) @ smoother.Vx.T
    expected = np.sum(np.where(valid, filled - fitted, 0.0) ** 2, axis=(1, 2))
    assert n == valid.sum() < valid.size
    assert_allclose(rss, expected, rtol=1e-11)
    assert np.argmin(n * rss / (n - edf) ** 2) == np.argmin(n * expected / (n - edf) ** 2)


def _dense_solution(smoother: GridSmoother, y: np.ndarray, valid: np.ndarray, lam: float):
    """(W + λ (D_rowsᵀD_rows ⊗ I + I ⊗ D_colsᵀD_cols)) z = W y, assembled and solved."""
    rows, cols = valid.shape
    penalty = np.kron(smoother.Py, np.eye(cols)) + np.kron(np.eye(rows), smoother.Px)
    system = np.diag(valid.ravel().astype(float)) + lam * penalty
    return np.linalg.solve(system, np.where(valid, y, 0.0).ravel()).reshape(rows, cols)


@pytest.mark.parametrize("share", [0.003, 0.02, FEW_MISSING])
@pytest.mark.parametrize("lam", [1e-4, 1.0, 1e3])
def test_the_smoothed_values_with_few_holes_are_the_systems_solution(share, lam) -> None:
    """A few missing nodes: the k × k correction of the complete lattice's smoother
    (no iteration) against the assembled system's dense solution."""
    rng = np.random.default_rng(11)
    shape = (13, 17)
    valid = _holes(rng, shape, share)
    y = rng.normal(0, 1, shape)
    smoother = GridSmoother(*shape)
    z0 = smoother._apply(np.where(valid, y, 0.0), lam)
    exact = smoother._solve_few_missing(z0, valid, lam)
    assert exact is not None
    expected = _dense_solution(smoother, y, valid, lam)
    assert_allclose(exact, expected, rtol=0, atol=1e-10)
    assert_allclose(smoother._solve(y, valid, lam), expected, rtol=0, atol=1e-10)


def test_many_holes_and_an_undetermined_plane_are_solved_iteratively() -> None:
    """More holes than :data:`FEW_MISSING` take conjugate gradients; so does a pattern
    whose measured nodes lie on one row, where the k × k system is singular (the
    plane across the rows is not determined: λ → ∞ leaves it free)."""
    rng = np.random.default_rng(5)
    shape = (9, 11)
    smoother = GridSmoother(*shape)
    y = rng.normal(0, 1, shape)
    many = _holes(rng, shape, 0.3)
    assert_allclose(
        smoother._solve(y, many, 10.0), _dense_solution(smoother, y, many, 10.0), atol=1e-9
    )
    one_row = np.zeros(shape, bool)
    one_row[4] = True
    z0 = smoother._apply(np.where(one_row, y, 0.0), 1e3)
    assert smoother._solve_few_missing(z0, one_row, 1e3) is None
