"""The noise of a plate read once, read off the residuals' spectrum, chooses the spline's λ."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats
from numpy.testing import assert_allclose

from app.numerics.lattice import NodeData
from app.numerics.models import residual
from app.numerics.models.residual import GCV_LAMBDAS, SPECTRAL_MIN_NODES, GridSmoother
from app.numerics.plate import Plate
from app.numerics.simulate import SimulatedDevice, simulate_plate

from .conftest import spline_residual_error


def _explicit_basis(rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues and vectors of the smoother's penalty as one explicit matrix."""
    D = lambda n: np.diff(np.eye(n), 2, axis=0)  # noqa: E731
    P = np.kron(D(rows).T @ D(rows), np.eye(cols)) + np.kron(np.eye(rows), D(cols).T @ D(cols))
    w, V = np.linalg.eigh(P)
    return w, V


def _reference_estimate(y: np.ndarray) -> float:
    """The estimator written out on the explicit basis: the upper 3/4 of the penalty's
    spectrum, a median start, then the mean of the squares below the 99 % point of
    σ²χ²₁, divided by E[χ²₁ | χ²₁ < T], until it settles."""
    w, V = _explicit_basis(*y.shape)
    c2 = (V.T @ y.ravel()) ** 2
    c2 = c2[w >= np.quantile(w, 0.25)]
    t = scipy.stats.chi2.ppf(0.99, 1)
    var = np.median(c2) / scipy.stats.chi2.median(1)
    for _ in range(200):
        var = c2[c2 < t * var].mean() / (scipy.stats.chi2.cdf(t, 3) / 0.99)
    return float(var)


def test_the_estimate_equals_the_written_out_estimator() -> None:
    rng = np.random.default_rng(3)
    y = rng.normal(0.0, 0.7, (11, 13)) + np.add.outer(np.arange(11.0), 0.3 * np.arange(13.0))
    got = GridSmoother(11, 13).spectral_noise(y, np.ones((11, 13), bool))
    assert got is not None
    assert_allclose(got, _reference_estimate(y), rtol=1e-5)


def test_white_noise_is_read_at_its_variance() -> None:
    """Over 200 lattices of white noise (σ = 0.5) on a bilinear trend, the estimate is
    unbiased to 3 % and scatters as a mean of the squares would, not a median."""
    rng = np.random.default_rng(4)
    smoother = GridSmoother(25, 25)
    valid = np.ones((25, 25), bool)
    trend = np.add.outer(np.linspace(-3, 3, 25), np.linspace(0, 5, 25))
    est = np.array(
        [smoother.spectral_noise(trend + rng.normal(0, 0.5, (25, 25)), valid) for _ in range(200)]
    )
    assert abs(est.mean() / 0.25 - 1.0) < 0.03
    assert est.std() / 0.25 < 0.1  # √(2 / 469) ≈ 0.065 for a plain mean of 469 squares


def test_a_ripple_is_not_taken_for_noise() -> None:
    """A 2 µm ripple 2.5 steps long on 25 × 25 nodes with 1 µm noise: GCV's residuals
    imply about twice the noise, the spectrum its true variance, and λ is the unbiased
    risk estimate's at that variance (the explicit smoother matrix)."""
    rng = np.random.default_rng(5)
    i, j = np.meshgrid(np.arange(25), np.arange(25), indexing="ij")
    ripple = 2.0 * np.sin(2 * np.pi * (np.cos(0.3) * j + np.sin(0.3) * i) / 2.5 + 0.4)
    y = ripple + rng.normal(0.0, 1.0, (25, 25))
    valid = np.ones((25, 25), bool)
    smoother = GridSmoother(25, 25)
    var = smoother.spectral_noise(y, valid)
    assert var is not None and abs(var - 1.0) < 0.15
    _, gcv_score, gcv_edf = smoother._gcv_lambda(y, valid)
    assert gcv_score * (625 - gcv_edf) / 625 > 1.5  # GCV's implied noise variance
    assert smoother.smooth(y, valid)[1]["rule"] == "gcv"  # not asked for: other fields
    z, info = smoother.smooth(y, valid, spectral=True)
    assert (info["rule"], info["noise_from"]) == ("risk", "spectrum")
    assert info["noise_var"] == var
    w, V = _explicit_basis(25, 25)
    coeffs = V.T @ y.ravel()
    risks = [
        np.sum((coeffs * (1 - 1 / (1 + lam * w))) ** 2) / 625
        - var
        + 2 * var * np.sum(1 / (1 + lam * w)) / 625
        for lam in GCV_LAMBDAS
    ]
    assert info["lambda"] == GCV_LAMBDAS[int(np.argmin(risks))]
    # The ripple is kept: the smoothed field is nearer it than GCV's choice is.
    gcv_z = smoother._solve(y, valid, smoother._gcv_lambda(y, valid)[0])
    assert np.sqrt(np.mean((z - ripple) ** 2)) < 0.8 * np.sqrt(np.mean((gcv_z - ripple) ** 2))


def test_small_lattices_and_missing_nodes() -> None:
    rng = np.random.default_rng(6)
    # Fewer than SPECTRAL_MIN_NODES measured nodes: no figure, GCV chooses.
    small = GridSmoother(7, 9)
    assert SPECTRAL_MIN_NODES > 7 * 9
    y = rng.normal(0.0, 1.0, (7, 9))
    assert small.spectral_noise(y, np.ones((7, 9), bool)) is None
    assert small.smooth(y, np.ones((7, 9), bool), spectral=True)[1]["rule"] == "gcv"
    # Missing nodes (filled by the membrane, noise-free) scale the figure by N / n.
    smoother = GridSmoother(17, 19)  # 17 ≠ 19: the explicit basis is the tensor one
    valid = np.ones((17, 19), bool)
    valid[3:6, 4:9] = False
    filled = residual.harmonic_fill(rng.normal(0.0, 1.0, (17, 19)), valid)
    raw = _reference_estimate(filled)
    assert_allclose(smoother.spectral_noise(filled, valid), raw * 323 / valid.sum(), rtol=1e-5)
    # No noise at all (an exact residual field): no figure.
    flat = np.add.outer(np.arange(17.0), np.arange(19.0))
    assert smoother.spectral_noise(flat - flat, valid) is None


def test_a_film_scanner_read_once_keeps_its_ripples() -> None:
    """Film scanner 25 × 25 read once, combined 3 + spline: with λ from the spectrum's
    noise the true error is 1.29 µm, with GCV's 1.84 (measured)."""
    plate = Plate(25, 25, 8.0, 8.0)
    device = SimulatedDevice.film_scanner(plate)
    sim = simulate_plate(plate, device, repetitions=1, noise_um=1.0, seed=26)
    data = NodeData.of_measurement(sim.measurement)
    spectral, rule = spline_residual_error(plate, device, data)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(GridSmoother, "spectral_noise", lambda self, y, valid: None)
        gcv, gcv_rule = spline_residual_error(plate, device, data)
    assert (rule, gcv_rule) == ("risk", "gcv")
    assert spectral < 0.75 * gcv
    assert spectral < 1.35
