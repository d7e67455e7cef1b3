"""The simulated device: determinism, units, noise, drift, holes, outliers and the map itself."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from numpy.polynomial import legendre
from numpy.testing import assert_allclose, assert_array_equal

from app.numerics.errors import ParameterError
from app.numerics.plate import Plate
from app.numerics.simulate import (
    LENS_PRESETS,
    REFERENCE_PLATE,
    Bump,
    Lens,
    Ripple,
    SimulatedDevice,
    camera_plate,
    lens_preset,
    simulate_plate,
)

PLATE = Plate(20, 16, 10.0, 12.0)
PRESETS = ["film_scanner", "measuring_table", "camera", "with_ripple"]


def preset(name: str, plate: Plate = PLATE) -> SimulatedDevice:
    return getattr(SimulatedDevice, name)(plate)


def dense_grid(plate: Plate, n: int = 201) -> np.ndarray:
    """(n, n, 2) points covering the plate's lattice, mm."""
    x0, x1, y0, y1 = plate.extent
    return np.stack(np.meshgrid(np.linspace(x0, x1, n), np.linspace(y0, y1, n)), axis=-1)


def corner(plate: Plate) -> np.ndarray:
    _, x1, _, y1 = plate.extent
    return np.array([x1, y1])


# ---------------------------------------------------------------------------------------------
# The measurement
# ---------------------------------------------------------------------------------------------


def test_deterministic_by_seed():
    kwargs = {"repetitions": 4, "missing_fraction": 0.1, "outliers": 3, "dropout_fraction": 0.05}
    a = simulate_plate(PLATE, seed=7, **kwargs)
    b = simulate_plate(PLATE, seed=7, **kwargs)
    c = simulate_plate(PLATE, seed=8, **kwargs)
    assert_array_equal(a.measurement.samples, b.measurement.samples)
    assert_array_equal(a.outlier_nodes, b.outlier_nodes)
    assert_array_equal(a.missing, b.missing)
    assert not np.array_equal(a.missing, c.missing)
    assert np.nanmax(np.abs(a.measurement.samples - c.measurement.samples)) > 0


def test_streams_are_independent():
    # More outliers must not change the noise or the missing pattern.
    a = simulate_plate(PLATE, missing_fraction=0.1, outliers=0, seed=3)
    b = simulate_plate(PLATE, missing_fraction=0.1, outliers=5, seed=3)
    assert_array_equal(a.missing, b.missing)
    clean = np.ones(PLATE.shape, dtype=bool)
    clean[b.outlier_nodes[:, 0], b.outlier_nodes[:, 1]] = False
    assert_array_equal(a.measurement.samples[:, clean], b.measurement.samples[:, clean])


def test_shapes_and_defaults():
    sim = simulate_plate(PLATE, repetitions=6, outliers=2)
    assert sim.measurement.samples.shape == (6, 20, 16, 2)
    assert sim.true_uv.shape == (20, 16, 2)
    assert sim.missing.shape == (20, 16) and sim.missing.dtype == bool
    assert sim.outlier_nodes.shape == (2, 2) and sim.outlier_nodes.dtype == np.int64
    assert sim.outlier_offsets.shape == (2, 2)
    assert sim.plate == PLATE
    assert_array_equal(sim.true_xy, PLATE.ideal_nodes())
    # The default device is the film scanner sized for the plate.
    assert sim.device == SimulatedDevice.film_scanner(PLATE)
    assert sim.device.field_radius_mm == pytest.approx(math.hypot(75.0, 114.0))
    assert not sim.true_uv.flags.writeable


def test_units_follow_scale():
    # 1000 counts per mm: node spacing is step·1000 counts up to the (small) distortion.
    sim = simulate_plate(PLATE, noise_um=0.0)
    du = np.diff(sim.true_uv[..., 0], axis=1)
    dv = np.diff(sim.true_uv[..., 1], axis=0)
    assert_allclose(np.median(du), 10.0 * 1000, rtol=3e-3)
    assert_allclose(np.median(dv), 12.0 * 1000, rtol=3e-3)
    # The same device reporting mm differs by the scale factor only.
    counts = sim.device
    mm = counts.replace(scale=1.0, offset=(counts.offset[0] / 1000, counts.offset[1] / 1000))
    xy = PLATE.ideal_nodes()
    assert_allclose(mm.distort(xy), counts.distort(xy) / 1000, rtol=1e-13)


def test_missing_nodes_are_nan_and_match_the_mask():
    sim = simulate_plate(PLATE, repetitions=3, missing_fraction=0.1, missing_corner=True, seed=2)
    samples = sim.measurement.samples
    # The corner triangle: min(20, 16) // 4 = 4 nodes along each edge, 10 in all.
    i, j = np.indices(PLATE.shape)
    corner_mask = (19 - i) + (15 - j) < 4
    assert corner_mask.sum() == 10
    assert sim.missing[corner_mask].all() and not sim.missing[0, 0]
    assert sim.missing.sum() == 10 + round(0.1 * 320)
    assert np.isnan(samples[:, sim.missing]).all()
    assert np.isfinite(samples[:, ~sim.missing]).all()
    assert_array_equal(sim.measurement.valid, ~sim.missing)
    # The truth is known at missing nodes too.
    assert np.isfinite(sim.true_uv).all()


def test_dropout_loses_single_readings():
    sim = simulate_plate(PLATE, repetitions=10, dropout_fraction=0.2, seed=4)
    lost = np.isnan(sim.measurement.samples).all(axis=-1)
    n = lost.size
    assert abs(lost.mean() - 0.2) < 4 * math.sqrt(0.2 * 0.8 / n)
    assert_array_equal(sim.missing, lost.all(axis=0))


@pytest.mark.parametrize(("name", "noise_um"), [("film_scanner", 1.5), ("camera", 4.0)])
def test_noise_statistics(name, noise_um):
    device = preset(name)
    ell = 10
    sim = simulate_plate(PLATE, device, repetitions=ell, noise_um=noise_um, seed=5)
    sigma = noise_um * 1e-3 * device.scale  # device units
    # Pooled per-node variance: 320 nodes × 2 coordinates × 9 degrees of freedom.
    dof = PLATE.n_nodes * 2 * (ell - 1)
    pooled = sim.measurement.variance.mean()
    assert abs(pooled / sigma**2 - 1) < 4 * math.sqrt(2 / dof)
    # The mean over repetitions scatters about the truth by σ/√ℓ.
    err = sim.measurement.mean - sim.true_uv
    assert abs(err.std() / (sigma / math.sqrt(ell)) - 1) < 0.1
    assert abs(err.mean()) < 4 * sigma / math.sqrt(ell * err.size)


def test_zero_noise_reproduces_the_truth():
    sim = simulate_plate(PLATE, repetitions=3, noise_um=0.0)
    assert_allclose(sim.measurement.samples, np.broadcast_to(sim.true_uv, (3, 20, 16, 2)))
    assert_allclose(sim.true_uv, sim.device.distort(PLATE.ideal_nodes()), rtol=0, atol=0)


def test_drift_is_a_centred_linear_trend():
    ell, drift_um = 6, 0.5
    sim = simulate_plate(PLATE, repetitions=ell, noise_um=0.2, drift_um_per_rep=drift_um, seed=6)
    per_rep = (sim.measurement.samples - sim.true_uv).mean(axis=(1, 2))  # (ℓ, 2) counts
    t = np.arange(ell) - (ell - 1) / 2
    expected = drift_um * 1e-3 * sim.device.scale * t
    se = 0.2 / math.sqrt(PLATE.n_nodes)  # counts
    assert_allclose(per_rep, np.stack([expected, expected], -1), atol=5 * se)
    # Centred: the mean over repetitions is unbiased.
    assert abs((sim.measurement.mean - sim.true_uv).mean()) < 5 * se / math.sqrt(ell)


def test_scale_drift_grows_with_distance_from_the_centre():
    ell, ppm = 5, 20.0
    sim = simulate_plate(PLATE, repetitions=ell, noise_um=0.0, drift_scale_ppm_per_rep=ppm)
    centre = sim.device.distort(np.zeros(2))
    t = np.arange(ell) - (ell - 1) / 2
    expected = (ppm * 1e-6 * t)[:, None, None, None] * (sim.true_uv - centre)
    assert_allclose(sim.measurement.samples - sim.true_uv, expected, atol=1e-9)


def test_outliers_are_where_reported():
    ell, outlier_um = 5, 40.0
    sim = simulate_plate(
        PLATE, repetitions=ell, noise_um=0.5, outliers=6, outlier_um=outlier_um, seed=9
    )
    assert len({tuple(n) for n in sim.outlier_nodes.tolist()}) == 6
    assert not sim.missing[sim.outlier_nodes[:, 0], sim.outlier_nodes[:, 1]].any()
    assert_allclose(np.linalg.norm(sim.outlier_offsets, axis=-1), outlier_um, rtol=1e-12)
    err = np.linalg.norm(sim.measurement.samples - sim.true_uv, axis=-1)  # (ℓ, rows, cols)
    is_outlier = np.zeros(PLATE.shape, dtype=bool)
    is_outlier[sim.outlier_nodes[:, 0], sim.outlier_nodes[:, 1]] = True
    # In every repetition the damaged crosses are off by ~40 µm, the others by ~noise.
    assert (err[:, is_outlier] > outlier_um - 3).all()
    assert (err[:, ~is_outlier] < 5 * 0.5).all()
    mean_err = sim.measurement.mean[is_outlier] - sim.true_uv[is_outlier]
    assert_allclose(mean_err, sim.outlier_offsets, atol=4 * 0.5 / math.sqrt(ell))


def test_outliers_avoid_missing_nodes():
    plate = Plate(4, 4, 10.0, 10.0)
    sim = simulate_plate(plate, missing_fraction=0.5, outliers=8, seed=1)
    assert not sim.missing[sim.outlier_nodes[:, 0], sim.outlier_nodes[:, 1]].any()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"repetitions": 0}, "simulate_plate: repetitions must be an integer ≥ 1, got 0"),
        ({"noise_um": -1.0}, "simulate_plate: noise_um must be ≥ 0, got -1.0"),
        ({"noise_um": math.inf}, "noise_um must be a finite number, got inf"),
        ({"missing_fraction": 1.0}, "simulate_plate: missing_fraction must lie in [0, 1), got 1.0"),
        (
            {"missing_fraction": 0.999},
            "simulate_plate: missing_fraction 0.999 leaves no node measured",
        ),
        (
            {"outliers": 400},
            "simulate_plate: 400 outliers requested but only 320 nodes are measured",
        ),
        ({"outliers": 1.5}, "simulate_plate: outliers must be an integer ≥ 0, got 1.5"),
    ],
)
def test_degenerate_arguments(kwargs, message):
    with pytest.raises(ParameterError) as exc:
        simulate_plate(PLATE, **kwargs)
    assert exc.value.message == message


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: SimulatedDevice(scale=-1.0), "scale must be positive, got -1.0"),
        (
            lambda: SimulatedDevice(anisotropy=1.5),
            "SimulatedDevice: anisotropy must lie in (-1, 1), got 1.5",
        ),
        (lambda: Ripple((1.0, 1.0), 0.0), "Ripple.wavelength_mm must be positive, got 0.0"),
        (
            lambda: Bump((1.0,), (0.0, 0.0), 1.0),
            "Bump.amplitude_um must be a pair of numbers, got (1.0,)",
        ),
    ],
)
def test_degenerate_devices(make, message):
    with pytest.raises(ParameterError) as exc:
        make()
    assert exc.value.message == message


# ---------------------------------------------------------------------------------------------
# The distortion
# ---------------------------------------------------------------------------------------------


def test_defaults_are_the_film_scanner_of_the_reference_plate():
    assert SimulatedDevice() == SimulatedDevice.film_scanner()
    assert SimulatedDevice() == SimulatedDevice.film_scanner(REFERENCE_PLATE)
    assert SimulatedDevice().field_radius_mm == pytest.approx(100 * math.sqrt(2))
    with pytest.raises(dataclasses.FrozenInstanceError):
        SimulatedDevice().scale = 2.0  # type: ignore[misc]


def test_displacement_vanishes_at_the_centre():
    device = preset("film_scanner").replace(ripples=(), bumps=())
    assert_array_equal(device.displacement(np.zeros(2)), [0.0, 0.0])
    assert_array_equal(device.distort(np.zeros(2)), device.offset)
    # With ripples the centre moves by at most their amplitudes: µm against a 200 mm plate.
    full = preset("with_ripple")
    bound = sum(np.hypot(*r.amplitude_um) for r in full.ripples)
    bound += sum(np.hypot(*b.amplitude_um) for b in full.bumps)
    assert np.linalg.norm(full.displacement(np.zeros(2))) * 1e3 <= bound


@pytest.mark.parametrize("name", PRESETS)
def test_radial_displacement_at_the_corner_is_as_documented(name):
    device = preset(name).replace(p1_um=0.0, p2_um=0.0, ripples=(), bumps=())
    c = corner(PLATE)
    d_um = device.displacement(c) * 1e3
    # Radial (along the corner's direction), k1 + k2 µm, outward for pincushion.
    assert_allclose(d_um, (device.k1_um + device.k2_um) * c / np.linalg.norm(c), rtol=1e-12)


def test_preset_magnitudes():
    c = corner(PLATE)
    scanner = preset("film_scanner")
    assert_allclose(np.linalg.norm(scanner.displacement(c)) * 1e3, 42.0, atol=10.0)
    camera = preset("camera")
    radius = np.linalg.norm(c)
    # Strong barrel: the corner moves inward by 2.1 % of its radius.
    inward = -(camera.displacement(c) @ c) / radius
    assert_allclose(inward / radius, 0.021, atol=1e-3)
    assert camera.scale == 200.0
    table = preset("measuring_table")
    assert table.scale == 1.0
    assert np.abs(table.displacement(dense_grid(PLATE))).max() * 1e3 < 1.0  # nearly affine


def _poly_residual_um(device: SimulatedDevice, degree: int = 5) -> float:
    """RMS residual (µm) of a total-degree Legendre fit to Δ over the plate."""
    g = dense_grid(PLATE, 61).reshape(-1, 2)
    _, x1, _, y1 = PLATE.extent
    V = legendre.legvander2d(g[:, 0] / x1, g[:, 1] / y1, [degree, degree])
    a, b = np.meshgrid(np.arange(degree + 1), np.arange(degree + 1), indexing="ij")
    V = V[:, (a + b).ravel() <= degree]
    d = device.displacement(g) * 1e3
    res = d - V @ np.linalg.lstsq(V, d, rcond=None)[0]
    return float(np.sqrt((res**2).mean()))


def test_non_polynomial_component():
    # Brown's radial and tangential terms are polynomials of degree 5: a degree-5 fit
    # reproduces them; ripples and bumps it cannot.
    assert _poly_residual_um(preset("camera")) < 1e-6
    assert _poly_residual_um(preset("film_scanner").replace(ripples=())) < 1e-9
    assert _poly_residual_um(preset("film_scanner")) > 0.5
    assert _poly_residual_um(preset("with_ripple")) > 3.0


@pytest.mark.parametrize("name", PRESETS)
def test_jacobian_matches_finite_differences(name):
    device = preset(name)
    p = dense_grid(PLATE, 13).reshape(-1, 2)
    h = 1e-4  # mm
    ex, ey = np.array([h, 0.0]), np.array([0.0, h])
    fd = np.stack(
        [
            (device.distort(p + ex) - device.distort(p - ex)) / (2 * h),
            (device.distort(p + ey) - device.distort(p - ey)) / (2 * h),
        ],
        axis=-1,
    )
    assert_allclose(device.distort_jacobian(p), fd, rtol=0, atol=1e-6 * device.scale)


@pytest.mark.parametrize("name", PRESETS)
def test_map_is_injective_over_the_plate(name):
    device = preset(name)
    g = dense_grid(PLATE)
    det = np.linalg.det(device.distort_jacobian(g))
    assert (det > 0).all()
    # Sufficient for global injectivity on the convex plate: ‖∂Δ/∂xy‖₂ < 1, since then
    # |(p + Δ(p)) − (q + Δ(q))| ≥ (1 − sup‖∂Δ‖)|p − q| > 0.
    norm = np.linalg.norm(device.displacement_jacobian(g), ord=2, axis=(-2, -1))
    assert norm.max() < 0.1
    # And discretely: every cell of the dense grid keeps its orientation (no fold).
    uv = device.distort(g)
    a, b, c = uv[:-1, :-1], uv[:-1, 1:], uv[1:, :-1]
    area = (b - a)[..., 0] * (c - a)[..., 1] - (b - a)[..., 1] * (c - a)[..., 0]
    assert (area > 0).all()


@pytest.mark.parametrize("name", PRESETS)
def test_undistort_inverts_distort(name):
    device = preset(name)
    xy = dense_grid(PLATE, 41)
    assert_allclose(device.undistort(device.distort(xy)), xy, rtol=0, atol=1e-9)


def test_points_must_be_pairs():
    with pytest.raises(ParameterError) as exc:
        SimulatedDevice().distort(np.zeros((4, 3)))
    assert exc.value.message == "points must have shape (..., 2), got (4, 3)"


# ---------------------------------------------------------------------------------------------
# Camera lenses
# ---------------------------------------------------------------------------------------------


def _bare_camera(lens: Lens) -> SimulatedDevice:
    """A camera with no rotation or anisotropy: pixels = offset + 250·(distorted mm)."""
    return SimulatedDevice.camera_lens(
        lens, pixel_um=4.0, rotation=0.0, anisotropy=0.0, offset_px=(4500.0, 3000.0)
    )


def test_brown_lens_at_a_hand_computed_point():
    # ξ = ((10.5, 9.7) − (0.5, −0.3)) / 20 = (0.5, 0.5), r² = 0.5:
    # radial 1 − 0.02·0.5 + 0.004·0.25 = 0.991 → (0.4955, 0.4955);
    # tangential x: 2·1e−3·0.25 − 5e−4·(0.5 + 0.5) = 0, y: 1e−3·(0.5 + 0.5) − 2·5e−4·0.25 = 7.5e−4;
    # distorted (0.5, −0.3) + 20·(0.4955, 0.49625) = (10.41, 9.625) mm → pixels at 250 px/mm.
    lens = Lens("brown", (-0.02, 0.004, 0.0), 20.0, (1e-3, -5e-4), (0.5, -0.3))
    device = _bare_camera(lens)
    assert_allclose(device.displacement([10.5, 9.7]), [10.41 - 10.5, 9.625 - 9.7], atol=1e-14)
    assert_allclose(device.distort([10.5, 9.7]), [7102.5, 5406.25], rtol=0, atol=1e-9)
    # The distortion centre stays where it is.
    assert_allclose(device.distort([0.5, -0.3]), [4500 + 125.0, 3000 - 75.0], atol=1e-12)


@pytest.mark.parametrize(
    ("lens", "xy", "expected"),
    [
        # ptlens at r = 1 (12 mm, the Hugin unit): a + b + c + d = 1, no change.
        (Lens("ptlens", (0.01, -0.02, 0.005), 12.0), (7.2, 9.6), (7.2, 9.6)),
        # ptlens at r = 0.5: 0.01/8 − 0.02/4 + 0.005/2 + 1.005 = 1.00375.
        (Lens("ptlens", (0.01, -0.02, 0.005), 12.0), (3.6, 4.8), (3.6135, 4.818)),
        # poly3 at r = 2: 1 + 0.01 − 0.01·4 = 0.97.
        (Lens("poly3", (-0.01,), 12.0), (14.4, 19.2), (13.968, 18.624)),
        # poly5 at r = 2: 1 + 0.01·4 − 0.001·16 = 1.024.
        (Lens("poly5", (0.01, -0.001), 12.0), (14.4, 19.2), (14.7456, 19.6608)),
        # brown, radial only, at r = 1: 1 − 0.05 + 0.01 − 0.002 = 0.958.
        (Lens("brown", (-0.05, 0.01, -0.002), 10.0), (6.0, 8.0), (5.748, 7.664)),
    ],
)
def test_lensfun_and_brown_radial_models_at_hand_computed_points(lens, xy, expected):
    device = _bare_camera(lens)
    assert_allclose(np.asarray(xy) + device.displacement(xy), expected, rtol=0, atol=1e-13)
    assert_allclose(
        device.distort(xy), 250.0 * np.asarray(expected) + [4500.0, 3000.0], rtol=0, atol=1e-9
    )


@pytest.mark.parametrize("name", LENS_PRESETS)
def test_radial_distortion_follows_the_model_formula_along_rays(name):
    # Independently of the ξ·g code path: |distorted − c| / R = r_d(r) by the formula as
    # written in lensfun's / OpenCV's documentation, on rays from the centre (no tangential).
    lens = dataclasses.replace(lens_preset(name), tangential=(0.0, 0.0))
    R, k = lens.radius_mm, lens.coefficients
    r = np.linspace(0.0, 1.9 if lens.model != "brown" else 1.05, 40)
    formula = {
        "brown": lambda: r * (1 + k[0] * r**2 + k[1] * r**4 + k[2] * r**6),
        "poly3": lambda: r * (1 - k[0] + k[0] * r**2),
        "poly5": lambda: r * (1 + k[0] * r**2 + k[1] * r**4),
        "ptlens": lambda: r * (k[0] * r**3 + k[1] * r**2 + k[2] * r + 1 - k[0] - k[1] - k[2]),
    }[lens.model]()
    c = np.asarray(lens.center_mm)
    for angle in (0.3, 2.0, 4.4):
        direction = np.array([math.cos(angle), math.sin(angle)])
        xy = c + R * r[:, None] * direction
        d = xy + lens.displacement(xy) - c
        assert_allclose(d @ direction / R, formula, rtol=0, atol=1e-14)
        assert_allclose(d[:, 0] * direction[1] - d[:, 1] * direction[0], 0.0, atol=1e-12)


def test_lens_presets_are_realistic():
    frame_diag = math.hypot(18.0, 12.0)
    for name in LENS_PRESETS:
        lens = lens_preset(name)
        d = lens.corner_distortion()
        if name == "brown-wide":
            assert -0.08 < d < -0.05
        else:
            assert 0.005 <= abs(d) <= 0.03, (name, d)
        # Decentred by up to a few % of the frame.
        assert math.hypot(*lens.center_mm) < 0.04 * 36.0
        expected_r = frame_diag if lens.model == "brown" else 12.0
        assert lens.radius_mm == pytest.approx(expected_r)
    signs = {np.sign(lens_preset(n).corner_distortion()) for n in LENS_PRESETS}
    assert signs == {-1.0, 1.0}  # barrel and pincushion


def test_camera_lens_device_units_and_noise():
    plate = camera_plate(5, 7)
    assert (plate.rows, plate.cols, plate.step_x, plate.step_y) == (5, 7, 6.0, 6.0)
    assert plate.extent == (-18.0, 18.0, -12.0, 12.0)
    device = SimulatedDevice.camera_lens("brown-barrel", plate, pixel_um=4.0)
    assert device.scale == 250.0 and device.lens == lens_preset("brown-barrel")
    # A 36 mm frame is ~9000 pixels wide, centred near (4500, 3000).
    uv = device.distort(plate.ideal_nodes())
    assert_allclose(uv[..., 0].max() - uv[..., 0].min(), 9000, rtol=0.03)
    assert_allclose(device.distort(np.zeros(2)), [4503.4, 2997.9], atol=3.0)
    sim = simulate_plate(plate, device, repetitions=200, noise_um=1.0, seed=3)
    # 1 µm on the plate is 0.25 px.
    err = sim.measurement.samples - sim.true_uv
    assert abs(err.std() / 0.25 - 1) < 0.05
    assert_allclose(sim.true_uv, uv, rtol=0, atol=0)


@pytest.mark.parametrize("name", LENS_PRESETS)
def test_lens_jacobian_inverse_and_no_fold(name):
    plate = camera_plate(25, 37)
    device = SimulatedDevice.camera_lens(name, plate)
    p = dense_grid(plate, 17).reshape(-1, 2)
    h = 1e-5
    ex, ey = np.array([h, 0.0]), np.array([0.0, h])
    fd = np.stack(
        [
            (device.distort(p + ex) - device.distort(p - ex)) / (2 * h),
            (device.distort(p + ey) - device.distort(p - ey)) / (2 * h),
        ],
        axis=-1,
    )
    assert_allclose(device.distort_jacobian(p), fd, rtol=0, atol=1e-6 * device.scale)
    g = dense_grid(plate, 121)
    assert (np.linalg.det(device.distort_jacobian(g)) > 0).all()
    assert np.linalg.norm(device.displacement_jacobian(g), ord=2, axis=(-2, -1)).max() < 0.25
    assert_allclose(device.undistort(device.distort(g)), g, rtol=0, atol=1e-9)


def test_ptlens_jacobian_at_its_centre():
    # The ptlens r-term is not smooth at r = 0, but its Jacobian is finite there: g(0) − 1.
    lens = Lens("ptlens", (0.004, -0.018, 0.01), 12.0, center_mm=(0.3, 0.2))
    J = lens.displacement_jacobian(np.array([0.3, 0.2]))
    assert_allclose(J, (-0.004 + 0.018 - 0.01) * np.eye(2), atol=1e-15)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (
            lambda: Lens("fisheye", (0.1,), 10.0),
            "Lens.model must be one of brown, poly3, poly5, ptlens, got 'fisheye'",
        ),
        (
            lambda: Lens("poly5", (0.1,), 10.0),
            "Lens.coefficients of a poly5 lens must be 2 numbers, got (0.1,)",
        ),
        (lambda: Lens("poly3", (0.1,), 0.0), "Lens.radius_mm must be positive, got 0.0"),
        (
            lambda: lens_preset("fisheye"),
            "unknown lens preset 'fisheye'; known: " + ", ".join(LENS_PRESETS),
        ),
        (
            lambda: SimulatedDevice(lens="brown"),  # type: ignore[arg-type]
            "SimulatedDevice: lens must be a Lens or None, got 'brown'",
        ),
    ],
)
def test_degenerate_lenses(make, message):
    with pytest.raises(ParameterError) as exc:
        make()
    assert exc.value.message == message
