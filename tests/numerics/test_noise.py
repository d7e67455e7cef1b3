"""The noise of a plate's readings: second differences, the spectrum, a fit's residuals."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from app.numerics import noise as noise_estimates
from app.numerics.bases import vander2d
from app.numerics.fit import fit
from app.numerics.lattice import NodeData
from app.numerics.noise import difference_noise
from app.numerics.params import FitParams
from app.numerics.plate import Plate
from app.numerics.poly import Window
from app.numerics.simulate import simulate_plate


def test_second_differences_see_noise_not_a_smooth_field() -> None:
    rng = np.random.default_rng(0)
    i, j = np.meshgrid(np.arange(30), np.arange(40), indexing="ij")
    smooth = np.stack([1e-3 * i**2 + 0.5 * j, 2e-3 * j**2], axis=-1)
    noisy = smooth + rng.normal(0.0, 0.3, smooth.shape)
    parts = difference_noise(noisy)
    assert len(parts) == 2  # along each axis
    for var, dof in parts:
        np.testing.assert_allclose(np.sqrt(var), [0.3, 0.3], rtol=0.1)
        # m squared differences along lines of a 30 × 40 grid, over their overlap
        assert dof[0] == pytest.approx({28 * 40, 30 * 38}.pop() / 1.944, rel=0.2)


def test_a_plate_read_once_pools_the_noise_of_the_fit_residuals() -> None:
    """Poly 3 on a 6 × 8 plate read once: Σ e² / Σ (1 − h) of the inverse fit's own
    residuals (an independent least squares here) pooled with the second differences'
    estimates, and the source says which were used."""
    from app.numerics.fit import _own_residuals

    plate = Plate(6, 8, 10.0, 10.0)
    sim = simulate_plate(plate, repetitions=1, noise_um=1.0, seed=11)
    result = fit(sim.measurement, FitParams(method="poly", degree=3))
    info = result.model.uncertainty.info
    data = NodeData.of_measurement(sim.measurement)
    U, X, _, _, _ = data.flat()
    s, t = Window.of(X).normalise(X)
    V = vander2d(s, t, 3, "legendre")
    coef, *_ = np.linalg.lstsq(V, U, rcond=None)
    e = U - V @ coef
    h = np.sum(np.linalg.qr(V)[0] ** 2, axis=1)
    own = np.sum(e**2, axis=0) / np.sum(1.0 - h)
    differences = noise_estimates.reading_noise(
        sim.measurement, data, _own_residuals(result.model, data)
    )
    assert differences.source == "second differences"
    expected = noise_estimates.pooled_noise(
        (*differences.parts, (own, np.full(2, np.sum(1.0 - h)), "the fit's residuals"))
    )
    np.testing.assert_allclose(
        np.array(info["inverse"]["noise"]) ** 2, expected.variance, rtol=1e-9
    )
    assert info["noise_source"] == expected.source
    assert "the fit's residuals" in info["noise_source"]


def test_the_spectrum_reads_the_noise_under_a_smooth_field_that_differences_do_not() -> None:
    """A field of 5 µm that varies over about seven plate steps, on 17 × 17 nodes read
    once with 0.2 µm noise: second differences take its curvature for noise (several
    times too high), the rough end of the spectrum holds the noise alone; on pure noise
    both read it."""
    plate = Plate(17, 17, 10.0, 10.0)
    x = plate.ideal_nodes() / 80.0  # ±1 over the plate
    s, t = x[..., 0], x[..., 1]
    field = 5e-3 * np.stack(
        [np.sin(7.1 * s + 0.4) * np.cos(5.7 * t), np.cos(6.9 * t - 6.3 * s)], -1
    )
    valid = np.ones(plate.shape, dtype=bool)
    valid[3, 5] = valid[16, 16] = False  # the figure is scaled to the nodes measured
    rng = np.random.default_rng(4)
    for signal, noise in ((field, 2e-4), (0.0 * field, 1e-3)):
        res = signal + rng.normal(0.0, noise, field.shape)
        res[~valid] = np.nan
        spectral, dof = noise_estimates.spectral_noise(res, valid)
        assert_allclose(np.sqrt(spectral), noise, rtol=0.15)
        assert_allclose(dof, 0.75 * valid.sum())
        differences = noise_estimates.difference_noise(res)
        if signal is field:
            assert all(np.sqrt(v).min() > 2 * noise for v, _ in differences)
        else:
            assert all(np.allclose(np.sqrt(v), noise, rtol=0.15) for v, _ in differences)
    assert noise_estimates.spectral_noise(np.zeros((7, 9, 2)), np.ones((7, 9), dtype=bool)) is None


def test_noise_estimates_that_agree_are_pooled_and_a_larger_one_is_left_out() -> None:
    """The smallest estimate and every one within 2 SE of its log ratio, weighted by
    degrees of freedom; the pooled dof the largest single one's."""
    a = (np.array([1.0, 1.0]), np.array([100.0, 100.0]), "second differences")
    # x: 1.2 is within 2·√(2/100 + 2/50) = 0.49 of log 1 (log 1.2 = 0.18): pooled;
    # y: 2.0 is not (log 2 = 0.69).
    b = (np.array([1.2, 2.0]), np.array([50.0, 50.0]), "the fit's residuals")
    got = noise_estimates.pooled_noise((a, b))
    np.testing.assert_allclose(got.variance, [(100 * 1.0 + 50 * 1.2) / 150, 1.0])
    np.testing.assert_allclose(got.dof, [100.0, 100.0])
    assert got.source == "second differences and the fit's residuals"
    # Only the larger one agrees with nothing: the smaller alone, its own source.
    c = (np.array([3.0, 3.0]), np.array([100.0, 100.0]), "the fit's residuals")
    alone = noise_estimates.pooled_noise((a, c))
    np.testing.assert_allclose(alone.variance, [1.0, 1.0])
    assert alone.source == "second differences"
