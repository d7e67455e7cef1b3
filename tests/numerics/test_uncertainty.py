"""The uncertainty of a transformed point (SPEC 4.7): its noise and model-error terms."""

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from app.numerics import model_error
from app.numerics import noise as noise_estimates
from app.numerics import uncertainty as unc
from app.numerics.errors import ParameterError
from app.numerics.fit import fit
from app.numerics.lattice import NodeData
from app.numerics.methods import fit_model
from app.numerics.models.radial import fit_radial_map
from app.numerics.params import FitParams
from app.numerics.plate import Measurement, Plate
from app.numerics.poly import fit_poly
from app.numerics.serialize import dump_model, load_model
from app.numerics.simulate import SimulatedDevice, camera_plate, simulate_plate

from .conftest import Fisheye, points_on_plate

CASES = [
    ("scanner", Plate(13, 20, 10.0, 10.0), 5, {"method": "poly", "degree": 5}),
    ("scanner", Plate(13, 20, 10.0, 10.0), 1, {"method": "poly", "degree": 5}),
    # Not here, known to fail on some seeds (see the README and
    # bench/accuracy_uncertainty.py): the measuring table on a 9 × 11 plate, whose
    # 0.2 µm systematic misfit the cross-validation of 99 nodes cannot always tell from
    # its own sampling noise (RMS ratios 0.74–1.92 over three seeds).
    # what auto picks on it: a bilinear residual map through every node
    ("scanner", Plate(13, 20, 10.0, 10.0), 5, {"method": "combined", "degree": 3}),
    # ... or a spline residual map (judged by held-out readings, 0.33 by held-out nodes)
    (
        "scanner",
        Plate(13, 20, 10.0, 10.0),
        5,
        {"method": "combined", "degree": 3, "residual_interpolant": "spline"},
    ),
    ("lens", camera_plate(9, 13), 5, {"method": "radial"}),
    # the coarse camera plate read once, the accuracy issue's own case
    ("lens", camera_plate(5, 7), 1, {"method": "auto"}),
    ("lens", camera_plate(9, 13), 1, {"method": "radial"}),
    ("lens", camera_plate(13, 19), 3, {"method": "combined", "residual_interpolant": "spline"}),
    # interp: its cells' error between the nodes (RMS ratio 1.5 on the scanner, 4.4 on the
    # lens while it counted only what held-out readings show at the nodes)
    ("scanner", Plate(13, 20, 10.0, 10.0), 5, {"method": "interp"}),
    ("lens", camera_plate(9, 13), 5, {"method": "interp"}),
    ("lens", camera_plate(9, 13), 1, {"method": "interp"}),
    # maps through every node read once: their noise between the nodes, not at them
    # (RMS ratio 0.53–0.65 for the thin-plate map and 0.6 for interp when it was the
    # node's whole noise)
    ("scanner", Plate(13, 20, 10.0, 10.0), 1, {"method": "interp"}),
    ("scanner", Plate(13, 20, 10.0, 10.0), 1, {"method": "combined", "degree": 3}),
    (
        "scanner",
        Plate(13, 20, 10.0, 10.0),
        1,
        {"method": "combined", "residual_interpolant": "tps"},
    ),
    ("scanner", Plate(9, 9, 20.0, 20.0), 5, {"method": "combined", "residual_interpolant": "tps"}),
]


def _device(kind: str, plate: Plate) -> SimulatedDevice:
    if kind == "lens":
        return SimulatedDevice.camera_lens("brown-barrel", plate)
    if kind == "table":
        return SimulatedDevice.measuring_table(plate)
    return SimulatedDevice.film_scanner(plate)


@pytest.mark.parametrize(("kind", "plate", "reps", "params"), CASES)
def test_stated_uncertainty_matches_the_true_error(kind, plate, reps, params) -> None:
    """Noise-free readings of random plate points: error / uncertainty has an RMS near 1
    and ≥ 80 % of the points lie within 2.5 σ, both directions."""
    device = _device(kind, plate)
    sim = simulate_plate(plate, device, repetitions=reps, noise_um=1.0, seed=7)
    model = fit(sim.measurement, FitParams(**params)).model
    xy = points_on_plate(plate, 20_000, seed=3)
    uv = device.distort(xy)
    for res, truth in (
        (model.forward(uv, uncertainty=True), xy),
        (model.inverse(xy, uncertainty=True), uv),
    ):
        assert res.uncertainty is not None and res.uncertainty.shape == (20_000, 2)
        z = (res.points - truth) / res.uncertainty
        rms = float(np.sqrt(np.mean(z**2)))
        assert 0.6 <= rms <= 1.6, rms
        assert np.mean(np.all(np.abs(z) <= 2.5, axis=1)) >= 0.8


def test_uncertainty_is_exported_and_evaluated_offline_the_same() -> None:
    plate = Plate(9, 11, 10.0, 10.0)
    sim = simulate_plate(plate, repetitions=3, seed=2)
    result = fit(sim.measurement, FitParams(method="combined", degree=3))
    doc = dump_model(result.model)
    assert doc["uncertainty"]["forward"]["unit"] == "mm"
    again = load_model(doc)
    xy = points_on_plate(plate, 1000, seed=1)
    a = result.model.inverse(xy, uncertainty=True).uncertainty
    b = again.inverse(xy, uncertainty=True).uncertainty
    assert a is not None and b is not None
    np.testing.assert_array_equal(a, b)
    # the report states the same maps and the headline has the largest (µm)
    fwd = np.array(result.report["uncertainty"]["forward"]["values"])
    largest = float(np.max(np.hypot(fwd[..., 0], fwd[..., 1]))) * 1e3
    assert result.summary["forward"]["u_max"] == pytest.approx(largest)


def test_uncertainty_at_a_node_is_the_node_value_and_bounded_outside() -> None:
    plate = Plate(7, 9, 10.0, 10.0)
    result = fit(simulate_plate(plate, repetitions=3, seed=4).measurement, FitParams(degree=3))
    maps = result.model.uncertainty
    nodes = NodeData.of_measurement(result_measurement := simulate_plate(plate, seed=4).measurement)
    assert result_measurement.plate == plate
    ideal = nodes.lattice.nodes()
    np.testing.assert_allclose(
        maps.inverse.at(ideal.reshape(-1, 2)), maps.inverse.values.reshape(-1, 2), rtol=1e-12
    )
    far = ideal[0, 0] - [50.0, 50.0]
    floor = np.min(maps.forward.values.reshape(-1, 2), axis=0)
    assert np.all(maps.forward.at(far[None])[0] >= floor)


def _lookup_ref(values: np.ndarray, lattice, at: np.ndarray, results: np.ndarray) -> np.ndarray:
    """Plain numpy: the bilinear interpolant of the node values (edge cells extended),
    floored at the smallest node value, NaN where the result is NaN."""
    x0, y0, isx, isy = lattice.kernel_array
    rows, cols = values.shape[:2]
    with np.errstate(invalid="ignore"):
        fx, fy = (at[:, 0] - x0) * isx, (at[:, 1] - y0) * isy
        j = np.nan_to_num(np.clip(np.floor(fx), 0, cols - 2)).astype(int)
        i = np.nan_to_num(np.clip(np.floor(fy), 0, rows - 2)).astype(int)
    a, b = (fx - j)[:, None], (fy - i)[:, None]
    low = values[i, j] * (1 - a) + values[i, j + 1] * a
    high = values[i + 1, j] * (1 - a) + values[i + 1, j + 1] * a
    out = np.maximum(low * (1 - b) + high * b, np.min(values.reshape(-1, 2), axis=0))
    out[np.isnan(results).any(axis=1)] = np.nan
    return out


def test_a_batch_uncertainty_is_the_interpolated_node_values() -> None:
    """The compiled lookup against :func:`_lookup_ref`, both directions, on a batch large
    enough to run in parallel, with points off the plate and blanked by the policy."""
    plate = Plate(9, 11, 10.0, 10.0)
    model = fit(simulate_plate(plate, repetitions=3, seed=4).measurement, FitParams(degree=3)).model
    maps = model.uncertainty
    xy = points_on_plate(plate, 40_000, seed=5, margin=-15.0)
    uv = model.inverse(xy).points
    fwd = model.forward(uv, "nan", uncertainty=True)
    inv = model.inverse(xy, "nan", uncertainty=True)
    for res, at, table in ((fwd, fwd.points, maps.forward), (inv, xy, maps.inverse)):
        assert 0 < res.out_of_domain.sum() < len(xy) and res.uncertainty is not None
        expected = _lookup_ref(table.values, model.lattice, at, res.points)
        np.testing.assert_allclose(res.uncertainty, expected, rtol=1e-13, atol=0)
        assert np.array_equal(np.isnan(res.uncertainty), np.isnan(expected))


def test_a_bare_model_refuses_uncertainty() -> None:
    plate = Plate(7, 9, 10.0, 10.0)
    model = fit_model(NodeData.of_measurement(simulate_plate(plate).measurement), FitParams())
    with pytest.raises(ParameterError) as err:
        model.forward(np.zeros((1, 2)), uncertainty=True)
    assert err.value.message == (
        "this calibration has no uncertainty maps (it was made before they existed, or on "
        "a plate too small to cross-validate)"
    )


def test_a_plate_too_small_to_cross_validate_says_so() -> None:
    """Three nodes of a 2 × 2 plate: interp fits them, no fold can be refitted, so the
    calibration has no uncertainty, and asking for it names both reasons."""
    samples = np.array(simulate_plate(Plate(2, 2, 10.0, 10.0), repetitions=1).measurement.samples)
    samples[:, 1, 1] = np.nan
    model = fit(Measurement(Plate(2, 2, 10.0, 10.0), samples), FitParams(method="interp")).model
    assert model.uncertainty is None
    with pytest.raises(ParameterError) as err:
        model.inverse(np.zeros((1, 2)), uncertainty=True)
    assert err.value.field == "uncertainty"
    assert "too small to cross-validate" in err.value.message


def test_the_error_between_nodes_of_a_bilinear_map_is_estimated() -> None:
    """A field the lattice resolves (waves 6 and 7 steps long), through a bilinear table
    at every node: the a-posteriori estimate (bicubic − bilinear) against the true
    mean squared interpolation error over the plate, sampled densely."""
    from app.numerics.lattice import Lattice
    from app.numerics.models.residual import ResidualTable, between_node_error2

    rows, cols = 13, 15
    lattice = Lattice(rows, cols, 1.0, 1.0, 0.0, 0.0)

    def field(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.stack(
            [
                np.sin(2 * np.pi * x / 6) * np.cos(2 * np.pi * y / 7),
                np.cos(2 * np.pi * (x + y) / 9),
            ],
            axis=-1,
        )

    j, i = np.meshgrid(np.arange(cols, dtype=float), np.arange(rows, dtype=float))
    idx_x, idx_y = np.arange(cols, dtype=float), np.arange(rows, dtype=float)
    table = ResidualTable(1, idx_x, idx_y, field(j, i), np.zeros((rows, cols), bool))
    rng = np.random.default_rng(0)
    pts = rng.uniform([0, 0], [cols - 1, rows - 1], (40_000, 2))
    approx = np.zeros_like(pts)
    table.add_to(lattice, pts, approx)
    true = np.mean((approx - field(pts[:, 0], pts[:, 1])) ** 2, axis=0)
    estimate = between_node_error2(table).reshape(-1, 2).mean(axis=0)
    np.testing.assert_allclose(estimate, true, rtol=0.25)


def test_held_out_readings_judge_a_residual_map_at_full_density() -> None:
    """The squared error held-out readings show, recomputed here: each reading held out
    in turn (ℓ = 3), the method fitted on the means of the others, the residual at each
    node against the held-out reading less that reading's noise (ℓ times the node
    means' variance; forward through the device scale), averaged, smoothed."""
    plate = Plate(9, 11, 10.0, 10.0)
    sim = simulate_plate(plate, repetitions=3, noise_um=1.0, seed=4)
    m = sim.measurement
    params = FitParams.resolve(
        overrides={"method": "combined", "degree": 3, "residual_interpolant": "spline"}
    )
    data = NodeData.of_measurement(m)
    noise = np.nanmean(m.variance.reshape(-1, 2) / 3.0, axis=0)
    got = unc.held_out_reading_error2(m, data, params, noise)
    assert got is not None
    _, X, _, rows, cols = data.flat()
    jac = fit_poly(*data.flat()[:3], 1, "legendre").poly.jacobian(data.flat()[0][:1])[0]
    expected = []
    for direction in ("forward", "inverse"):
        total = np.zeros((rows.size, 2))
        for r in range(3):
            others = np.delete(m.samples, r, axis=0)
            model = fit_model(NodeData.of_measurement(Measurement(plate, others)), params)
            held = m.samples[r][rows, cols]
            if direction == "forward":
                res = X - model.forward(held).points
                var = (jac**2) @ (3.0 * noise)
            else:
                res = held - model.inverse(X).points
                var = 3.0 * noise
            total += res**2 - var
        z, _ = noise_estimates.lattice_smoothed(data.shape, rows, cols, total / 3)
        expected.append(np.maximum(0.0, z[rows, cols]))
    np.testing.assert_allclose(got[0], expected[0], rtol=1e-9, atol=1e-18)
    np.testing.assert_allclose(got[1], expected[1], rtol=1e-9, atol=1e-15)
    twice = Measurement(plate, m.samples[:2])
    assert unc.held_out_reading_error2(twice, NodeData.of_measurement(twice), params, noise) is None


def test_the_noise_a_smoothing_keeps_is_not_a_model_error() -> None:
    """Held-out residuals of pure noise on a 5 × 7 plate: the smoothed field squared less
    diag(S Sᵀ) times their variance (S as an explicit matrix at the λ chosen), never
    below 0 — and far below the plain square."""
    from app.numerics.models.residual import grid_smoother

    rng = np.random.default_rng(2)
    plate = Plate(5, 7, 10.0, 10.0)
    data = NodeData.of_measurement(simulate_plate(plate, repetitions=1, seed=1).measurement)
    _, _, _, rows, cols = data.flat()
    res = rng.normal(0.0, 1e-3, (rows.size, 2))
    var = np.full((rows.size, 2), 1e-6)
    got = model_error.systematic(res, data, rows, cols, var)
    z, lambdas = noise_estimates.lattice_smoothed(data.shape, rows, cols, res)
    smoother = grid_smoother(5, 7)
    P = np.kron(smoother.Py, np.eye(7)) + np.kron(np.eye(5), smoother.Px)
    for c, lam in enumerate(lambdas):
        S = np.linalg.inv(np.eye(35) + lam * P)  # λ up to 1e8: ~1e-8 relative
        np.testing.assert_allclose(S @ res[:, c], z[..., c].ravel(), rtol=0, atol=1e-10)
        expected = np.maximum(0.0, (S @ res[:, c]) ** 2 - np.diag(S @ S.T) * 1e-6)
        np.testing.assert_allclose(got[:, c], expected, rtol=0, atol=1e-13)
    assert got.mean() < 0.5 * (z[rows, cols] ** 2).mean()


def test_no_bound_from_held_out_readings_where_a_group_cannot_be_fitted() -> None:
    """Readings 2 and 3 saw four nodes only: without the first the method cannot be
    fitted, so held-out readings give no bound (and the fit goes on without one)."""
    plate = Plate(7, 9, 10.0, 10.0)
    samples = np.array(simulate_plate(plate, repetitions=3, seed=6).measurement.samples)
    samples[1:, 2:, :] = np.nan
    samples[1:, :, 2:] = np.nan
    m = Measurement(plate, samples)
    params = FitParams.resolve(
        overrides={"method": "combined", "degree": 3, "residual_interpolant": "spline"}
    )
    data = NodeData.of_measurement(m)
    assert unc.held_out_reading_error2(m, data, params, np.array([1e-6, 1e-6])) is None
    assert fit(m, FitParams(**params.to_dict())).model.uncertainty is not None


def test_a_richer_polynomial_measures_a_misfit_below_the_noise() -> None:
    """The nested view: the mean square of the difference between the calibration's
    weighted least squares and the one two degrees higher (fitted here independently, in
    monomials), less its noise kσ²/n and its standard error σ²√(2k)/n."""
    rng = np.random.default_rng(12)
    inputs = rng.uniform(-40.0, 60.0, (99, 2))
    outputs = np.column_stack(
        [0.01 * inputs[:, 0] ** 2 + rng.normal(0, 0.5, 99), inputs[:, 1] + rng.normal(0, 0.5, 99)]
    )
    w = rng.uniform(0.5, 1.5, 99)
    noise = np.array([0.25, 0.25])
    got = model_error.nested_excess(inputs, outputs, w, 1, noise)

    def fitted(degree: int) -> np.ndarray:
        c = (inputs - inputs.mean(axis=0)) / 50.0
        V = np.column_stack(
            [c[:, 0] ** a * c[:, 1] ** b for a in range(degree + 1) for b in range(degree + 1 - a)]
        )
        coef, *_ = np.linalg.lstsq(V * np.sqrt(w)[:, None], outputs * np.sqrt(w)[:, None])
        return V @ coef

    k = 10 - 3
    mean_sq = np.mean(w[:, None] * (fitted(3) - fitted(1)) ** 2, axis=0)
    expected = np.maximum(0.0, mean_sq - noise * k / 99 - noise * np.sqrt(2 * k) / 99)
    np.testing.assert_allclose(got, expected, rtol=1e-9)
    assert got[0] > 1.0 and got[1] == 0.0  # the bowl in x; y is linear
    # Degree 7 has no richer reference, nor a plate with too few nodes for one.
    assert model_error.nested_excess(inputs, outputs, w, 7, noise) is None
    assert model_error.nested_excess(inputs[:19], outputs[:19], w[:19], 1, noise) is None


def test_a_bowl_below_the_noise_is_in_the_uncertainty_of_a_plane(monkeypatch) -> None:
    """A measuring table with a 2 µm radial bowl, fitted by poly 1 on 9 × 11 nodes read
    three times (0.58 µm noise of a node mean): with the nested view the stated
    uncertainty is honest (RMS of error / uncertainty 0.94 measured); without it, the
    held-out views alone under-state the error ~2× (1.86)."""
    plate = Plate(9, 11, 15.0, 15.0)
    device = SimulatedDevice.measuring_table(plate).replace(ripples=(), k1_um=2.0)
    sim = simulate_plate(plate, device, repetitions=3, noise_um=1.0, seed=7)
    xy = points_on_plate(plate, 20_000, seed=3)
    uv = device.distort(xy)

    def ratio() -> tuple[float, float]:
        res = fit(sim.measurement, FitParams(method="poly", degree=1)).model.forward(
            uv, uncertainty=True
        )
        z = (res.points - xy) / res.uncertainty
        return float(np.sqrt(np.mean(z**2))), float(np.mean(np.all(np.abs(z) <= 2.5, axis=1)))

    rms, within = ratio()
    assert 0.6 <= rms <= 1.6 and within >= 0.8
    monkeypatch.setattr(unc, "nested_excess", lambda *args: None)
    assert ratio()[0] > 1.6


def test_the_noise_in_plate_units_follows_the_calibrations_slope() -> None:
    """Forward noise at each node: the device-unit variance through the calibration's
    own Jacobian there (here the polynomial's, analytically), not one affine scale: on a
    wide-angle lens the corners' differ from the centre's by the distortion."""
    plate = camera_plate(9, 13)
    device = SimulatedDevice.camera_lens("brown-wide", plate)
    sim = simulate_plate(plate, device, repetitions=5, noise_um=1.0, seed=0)
    data = NodeData.of_measurement(sim.measurement)
    model = fit_model(data, FitParams.resolve(overrides={"method": "poly", "degree": 5}))
    noise_u = np.array([0.04, 0.09])
    got = unc.node_noise_mm(model, data, noise_u)
    J = model.forward_poly.jacobian(data.flat()[0])
    np.testing.assert_allclose(got, np.einsum("nck,k->nc", J**2, noise_u), rtol=1e-6)
    centre = np.argmin(np.hypot(*data.flat()[1].T))
    affine = (noise_estimates.device_scale(data) ** 2) @ noise_u
    assert got.max() > 1.1 * got[centre].max()  # the corners' slope is not the centre's
    assert np.all(np.abs(got.mean(axis=0) / affine - 1.0) < 0.2)


def test_the_noise_a_map_through_every_node_carries_between_the_nodes() -> None:
    """White noise at the nodes through bilinear cells keeps (2/3)² of its variance on
    average over the plate, through the thin-plate spline 0.70 (it overshoots)."""
    from app.numerics.lattice import Lattice
    from app.numerics.models.residual import PatchTable, ResidualTable
    from app.numerics.models.thinplate import tps_table

    plate = Plate(9, 9, 10.0, 10.0)
    lattice = Lattice.of_plate(plate)
    nodes = lattice.nodes().reshape(-1, 2)
    rng = np.random.default_rng(5)
    pts = points_on_plate(plate, 4000, seed=6)
    shares: dict[str, list[float]] = {"bilinear": [], "tps": []}
    for _ in range(60):
        v = rng.normal(0.0, 1.0, (81, 2))
        cells = ResidualTable(
            1, np.arange(9.0), np.arange(9.0), v.reshape(9, 9, 2), np.zeros((9, 9), bool)
        )
        for name, table in (
            ("bilinear", PatchTable.of_bilinear(cells)),
            ("tps", tps_table(lattice, nodes, v)),
        ):
            out = np.zeros_like(pts)
            table.add_to(lattice, pts, out)
            shares[name].append(float(np.mean(out**2)))
    for name, expected in model_error.BETWEEN_NOISE_SHARE.items():
        assert abs(np.mean(shares[name]) - expected) < 0.03, (name, np.mean(shares[name]))


class _PolynomialDetector:
    """A detector in 15 µm pixels whose distortion is a polynomial of total order 2–4
    (as FITS SIP describes them): poly 4 fits it exactly."""

    scale = 66.7

    def __init__(self, plate: Plate) -> None:
        rng = np.random.default_rng(11)
        _, self.x1, _, self.y1 = plate.extent
        self.terms = [(p, q) for p in range(5) for q in range(5) if 2 <= p + q <= 4]
        self.a = rng.normal(0.0, 1.0, (len(self.terms), 2)) * 2.0 / len(self.terms) ** 0.5

    def distort(self, xy: np.ndarray) -> np.ndarray:
        p = np.asarray(xy, dtype=float)
        sx, sy = p[..., 0] / self.x1, p[..., 1] / self.y1
        d = sum((sx**i * sy**j)[..., None] * self.a[k] for k, (i, j) in enumerate(self.terms))
        return p @ np.array([[66.7, 0.4], [-0.3, 66.5]]).T + np.array([1024.0, 2048.0]) + d


def _ratio(model, device, plate: Plate) -> tuple[float, float]:
    xy = points_on_plate(plate, 20_000, seed=3)
    res = model.forward(device.distort(xy), uncertainty=True)
    z = (res.points - xy) / res.uncertainty
    return float(np.sqrt(np.mean(z**2))), float(np.mean(np.all(np.abs(z) <= 2.5, axis=1)))


def test_an_exact_polynomial_read_once_states_no_model_error_from_its_noise(monkeypatch) -> None:
    """Poly 4 on an 11 × 21 detector plate read once, which it fits exactly: the noise
    estimates agree and are pooled, so no share of the noise comes back as a model error
    (with the least of them alone the noise reads 13 % low here and the RMS of error /
    uncertainty is 0.63; with the medians of the differences before 2026-12-25, 0.51 on
    such a plate)."""
    plate = Plate(11, 21, 6.0, 6.0)
    device = _PolynomialDetector(plate)
    sim = simulate_plate(plate, device, repetitions=1, noise_um=1.0, seed=9)  # type: ignore[arg-type]
    model = fit(sim.measurement, FitParams(method="poly", degree=4)).model
    info = model.uncertainty.info
    assert info["noise_source"] == (
        "second differences, the residuals' spectrum and the fit's residuals"
    )
    np.testing.assert_allclose(info["forward"]["noise"], [1.0, 1.0], rtol=0.12)
    rms, within = _ratio(model, device, plate)
    assert 0.8 <= rms <= 1.25 and within >= 0.9
    # The smallest estimate alone, as before: the noise read low, and with the plate-wide
    # excess counted beyond one standard error (as before 2026-12-25 06:20) the rest came
    # back as a model error.
    monkeypatch.setattr(noise_estimates, "NOISE_POOL_Z", 0.0)
    low = fit(sim.measurement, FitParams(method="poly", degree=4)).model
    assert min(low.uncertainty.info["forward"]["noise"]) < 0.9
    monkeypatch.setattr(model_error, "PLATE_EXCESS_Z", 1.0)
    low = fit(sim.measurement, FitParams(method="poly", degree=4)).model
    assert _ratio(low, device, plate)[0] < 0.7


@pytest.mark.parametrize("m", [1, 4, 9])
@pytest.mark.parametrize("budget", [0.0015, 0.02])
def test_a_local_view_spends_its_budget_of_false_detections(m: int, budget: float) -> None:
    """On pure noise, the expected contribution of a local view's false detections,
    E[χ²/m − 1; χ² > q], is the budget: the closed form, and a sample of 10⁶."""
    from scipy.stats import chi2

    q = model_error.local_limit(m, budget)
    assert chi2.sf(q, m + 2) - chi2.sf(q, m) == pytest.approx(budget, rel=1e-4)
    x = np.random.default_rng(m).chisquare(m, 1_000_000)
    # (a rare tail: for m = 1 and the smaller budget about 90 of the 10⁶ are beyond q)
    assert np.mean(np.where(x > q, x / m - 1.0, 0.0)) == pytest.approx(budget, rel=0.3)
    # Never less significant than LOCAL_MAX_ALPHA, whatever the budget.
    assert model_error.local_limit(m, 10.0) == pytest.approx(
        chi2.isf(model_error.LOCAL_MAX_ALPHA, m)
    )
    assert model_error.local_limit(m, 0.0) == math.inf


def test_a_local_view_counts_the_mean_excess_of_a_neighbourhood() -> None:
    """A 2 × 2 patch of held-out residuals 3σ off on a 7 × 7 lattice of unit noise:
    a node next to it sees (4 · 9 − 9 · 1) / 9 = 3 over its 3 × 3 neighbourhood, a node
    two steps away nothing; what is already accounted for raises the bar."""
    rows, cols = (a.ravel() for a in np.indices((7, 7)))
    res = np.zeros((49, 2))
    patch = (rows >= 2) & (rows <= 3) & (cols >= 2) & (cols <= 3)
    res[patch] = 3.0
    ones = np.ones((49, 2))
    got = model_error.local_excess(res, (7, 7), rows, cols, ones, ones, 1, 0.01)
    at = lambda r, c: got[r * 7 + c]  # noqa: E731
    np.testing.assert_allclose(at(3, 3), [3.0, 3.0])  # all four patch nodes around it
    np.testing.assert_allclose(at(1, 1), [(9.0 - 9.0) / 9.0] * 2)  # one patch node: 9 < q·9
    np.testing.assert_allclose(at(6, 6), [0.0, 0.0])
    # With the four already explained (a model error of 9 there), nothing is left.
    known = ones.copy()
    known[patch] += 9.0
    assert not model_error.local_excess(res, (7, 7), rows, cols, ones, known, 1, 0.01).any()


def test_the_spectral_view_finds_a_periodic_error_below_the_noise() -> None:
    """A ripple 0.5 σ in amplitude, three steps long along x, under unit noise on a
    25 × 25 lattice: no node or neighbourhood shows it, the cosine spectrum gathers it
    — its mean square 0.125, spread over the plate, found on every seed (0.08–0.14)
    and on average within 10 %; on the noise alone nothing is found."""
    rows, cols = (a.ravel() for a in np.indices((25, 25)))
    ones = np.ones((625, 2))
    found = []
    for seed in range(5):
        noise = np.random.default_rng(seed).normal(0.0, 1.0, (625, 2))
        assert not model_error.spectral_excess(noise, (25, 25), rows, cols, ones).any()
        ripple = noise.copy()
        ripple[:, 0] += 0.5 * np.cos(2 * np.pi * cols / 3.0)
        got = model_error.spectral_excess(ripple, (25, 25), rows, cols, ones)
        assert np.ptp(got[:, 0]) == 0.0 and not got[:, 1].any()
        found.append(got[0, 0])
    assert min(found) > 0.06
    assert np.mean(found) == pytest.approx(0.125, rel=0.1)


def test_a_lead_screw_ripple_under_the_noise_is_in_the_uncertainty(monkeypatch) -> None:
    """The measuring table (a 0.3 µm lead-screw ripple three steps long) on 25 × 25
    nodes read once, poly 1: honest with the spectral view (1.17 measured), under-stated
    2.6× without it."""
    plate = Plate(25, 25, 8.0, 8.0)
    device = SimulatedDevice.measuring_table(plate)
    sim = simulate_plate(plate, device, repetitions=1, noise_um=1.0, seed=26)
    params = FitParams(method="poly", degree=1)
    rms, within = _ratio(fit(sim.measurement, params).model, device, plate)
    assert 0.6 <= rms <= 1.6 and within >= 0.8
    monkeypatch.setattr(unc, "spectral_excess", lambda res, *args: np.zeros_like(res))
    assert _ratio(fit(sim.measurement, params).model, device, plate)[0] > 2.0


def test_a_fisheyes_radial_misfit_under_the_noise_is_in_the_uncertainty(monkeypatch) -> None:
    """A 120° equidistant fisheye on 17 × 25 nodes read once, radial 4: the lens model's
    misfit (0.5 µm RMS, oscillating along the radius, under 1–4 µm of plate-unit noise)
    is seen by four more radial terms: RMS of error / uncertainty 0.80 (1.09 with the view
    at the nodes alone, before 2026-12-25), 2.19 without."""
    plate = camera_plate(17, 25)
    device = Fisheye(plate, 120.0)
    sim = simulate_plate(plate, device, repetitions=1, noise_um=1.0, seed=18)  # type: ignore[arg-type]
    params = FitParams(method="radial", radial_terms=4)
    model = fit(sim.measurement, params).model
    rms, within = _ratio(model, device, plate)
    assert 0.6 <= rms <= 1.6 and within >= 0.8
    # The exact inverse: the forward's misfit through the forward's slope, −J⁻¹ m (0.74).
    exact = fit(sim.measurement, FitParams(method="radial", radial_terms=4, inverse="exact"))
    xy = points_on_plate(plate, 20_000, seed=3)
    res = exact.model.inverse(xy, uncertainty=True)
    z = (res.points - device.distort(xy)) / res.uncertainty
    assert 0.6 <= float(np.sqrt(np.mean(z**2))) <= 1.6
    assert np.mean(np.all(np.abs(z) <= 2.5, axis=1)) >= 0.8
    monkeypatch.setattr(model_error, "_nested_radial", lambda *args: None)
    assert _ratio(fit(sim.measurement, params).model, device, plate)[0] > 1.8


@pytest.mark.parametrize("repeated", [True, False])
def test_the_nested_radial_view_sees_little_on_an_exact_lens(repeated: bool) -> None:
    """Brown–Conrady itself on 17 × 25 nodes read once, 24 noise draws: the extra
    terms' energy beyond its mean is noise, shrunk by its share, so the view states
    nothing on a quarter of the draws or more and, in units of the noise, a small part
    of what the fit's p = 12 parameters carry, Σ h = p, on average — with the noise
    known (as from repetitions) or read from the richer fit's residuals (read once)."""
    plate = camera_plate(17, 25)
    device = SimulatedDevice.camera_lens("brown-barrel", plate)
    data_params = FitParams(method="radial", radial_terms=4)
    stated = []
    for seed in range(24):
        sim = simulate_plate(plate, device, repetitions=1, noise_um=1.0, seed=seed)
        U, X, w, _, _ = NodeData.of_measurement(sim.measurement).flat()
        noise = np.full(U.shape, 1e-6)  # 1 µm in mm²
        got = model_error._nested_radial(
            U, X, w, data_params, noise, U[:, None, :], repeated, "fwd"
        )
        assert got is not None and got.error2.shape == got.at_nodes.shape == U.shape
        stated.append(float(got.error2.sum() / 1e-6))
    assert sum(s == 0.0 for s in stated) >= 6  # 9–10 measured
    assert np.mean(stated) < 0.25 * 12  # 1.2–1.3
    assert max(stated) < 12  # 8.1–8.3


@pytest.mark.parametrize("repeated", [True, False])
def test_the_nested_radial_view_is_the_nested_difference_scaled_to_its_excess_energy(
    repeated: bool,
) -> None:
    """Radial 3 on a ptlens moustache, 9 × 13 nodes read once: at the nodes the view is
    the least-squares fit of the calibration's whitened residuals by the richer
    linearised design (here by lstsq), scaled by √(1 − K/E), E what the extra terms
    explain beyond the design's first p columns — K = 4 with the noise known (given as
    3 µm, so that E is near K and the scale matters), and read once E in units of what
    the richer fit leaves, K = 4·dof/(dof − 2)."""
    plate = camera_plate(9, 13)
    device = SimulatedDevice.camera_lens("ptlens-moustache", plate)
    sim = simulate_plate(plate, device, repetitions=1, noise_um=1.0, seed=3)
    U, X, w, _, _ = NodeData.of_measurement(sim.measurement).flat()
    params = FitParams(method="radial", radial_terms=3, tangential=False)
    sigma = 3e-3  # mm
    view = model_error._nested_radial(
        U, X, w, params, np.full(U.shape, sigma**2), U[:, None, :], repeated, "fwd"
    )
    calibration = fit_radial_map(U, X, w, 3, False, what="test")
    scale = calibration.output_scale
    design = calibration.design_at(U, 4) * scale / sigma
    p = design.shape[1] - 4
    r = (X - calibration.map(U)) / sigma
    b = np.concatenate([r[:, 0], r[:, 1]])
    rich = design @ np.linalg.lstsq(design, b, rcond=None)[0]
    own = design[:, :p] @ np.linalg.lstsq(design[:, :p], b, rcond=None)[0]
    energy, k = float(rich @ rich - own @ own), 4.0
    if not repeated:
        dof = b.size - p - 4
        energy /= float(b @ b - rich @ rich) / dof
        k = 4.0 * dof / (dof - 2)
    factor = math.sqrt(1.0 - k / energy)
    if repeated:
        assert 0.3 < factor < 0.8
    expected = (rich * sigma * factor).reshape(2, -1).T  # mm
    assert view is not None
    assert_allclose(view.at_nodes, expected, rtol=1e-6, atol=1e-12)
    assert_allclose(view.error2, expected**2, rtol=1e-6, atol=1e-18)


@pytest.mark.parametrize(("rows", "cols", "between"), [(5, 7, 2.0), (9, 13, 1.0)])
def test_the_nested_radial_view_measures_the_misfit_between_the_nodes(
    rows: int, cols: int, between: float
) -> None:
    """A ptlens moustache, practically noise-free, radial 4: the view's squared model
    error over each node's cell is the calibration's true squared error there (on 5 × 7
    nodes over twice what the nodes show: the fit bends to them), and its difference at
    the nodes is the calibration's residual there."""
    plate = camera_plate(rows, cols)
    device = SimulatedDevice.camera_lens("ptlens-moustache", plate)
    sim = simulate_plate(plate, device, repetitions=1, noise_um=1e-3, seed=2)
    data = NodeData.of_measurement(sim.measurement)
    params = FitParams(method="radial", radial_terms=4)
    model = fit_model(data, params)
    U, X, w, rows, cols = data.flat()
    cells = model_error.cell_points(data.lattice, rows, cols)
    images = device.distort(cells.reshape(-1, 2))
    true2 = ((model.forward(images).points - cells.reshape(-1, 2)) ** 2).reshape(cells.shape)
    noise = np.full(U.shape, 1e-12)  # 1e-3 µm in mm²
    view = model_error._nested_radial(
        U, X, w, params, noise, images.reshape(cells.shape), True, "fwd"
    )
    assert view is not None
    assert_allclose(view.error2.mean(axis=0), true2.mean(axis=(0, 1)), rtol=0.25)
    assert np.corrcoef(view.error2.sum(axis=1), true2.mean(axis=1).sum(axis=1))[0, 1] > 0.8
    residuals = X - model.forward(U).points
    assert np.corrcoef(view.at_nodes.ravel(), residuals.ravel())[0, 1] > 0.9
    assert true2.mean() > between * float(np.mean(residuals**2))


def test_cell_points_cover_each_nodes_cell_inside_the_plate() -> None:
    plate = Plate(3, 4, 2.0, 1.0)
    sim = simulate_plate(plate, SimulatedDevice.film_scanner(plate))
    data = NodeData.of_measurement(sim.measurement)
    _, _, _, rows, cols = data.flat()
    cells = model_error.cell_points(data.lattice, rows, cols)
    assert cells.shape == (12, model_error.CELL_SAMPLES**2, 2)
    # Plate(3, 4, 2.0, 1.0): steps 2 mm in x, 1 mm in y, centred; node (0, 0) at
    # (−3, −1) has a quarter cell, [−3, −2] × [−1, −0.5]
    corner = cells[(rows == 0) & (cols == 0)][0]
    assert_allclose(sorted(set(corner[:, 0].round(9))), [-2.875, -2.625, -2.375, -2.125])
    assert_allclose(sorted(set(corner[:, 1].round(9))), [-0.9375, -0.8125, -0.6875, -0.5625])
    inner = cells[(rows == 1) & (cols == 1)][0]  # node (1, 1) at (−1, 0): a whole cell
    assert_allclose(inner.mean(axis=0), [-1.0, 0.0], atol=1e-12)
    assert_allclose(inner.min(axis=0), [-1.75, -0.375])
    x0, x1, y0, y1 = plate.extent
    assert cells[..., 0].min() >= x0 and cells[..., 0].max() <= x1
    assert cells[..., 1].min() >= y0 and cells[..., 1].max() <= y1


def test_a_coarse_fisheyes_misfit_between_the_nodes_is_in_the_uncertainty(monkeypatch) -> None:
    """A 120° fisheye on 5 × 7 nodes read five times, radial 4: the lens model's misfit
    between the nodes is twice what the nodes show and beyond every view at the nodes.
    Over four noise draws the median RMS of error / uncertainty is 0.74 with the nested
    view over the cells (0.60–1.43; 0.59–2.51 before the view shrank instead of passing
    a bar, 2026-12-25: one draw's misfit was within its noise), 1.93 without it."""
    plate = camera_plate(5, 7)
    device = Fisheye(plate, 120.0)
    params = FitParams(method="radial", radial_terms=4, inverse="exact")
    sims = [simulate_plate(plate, device, repetitions=5, seed=seed) for seed in range(4)]  # type: ignore[arg-type]
    with_view = [_ratio(fit(s.measurement, params).model, device, plate)[0] for s in sims]
    assert 0.6 <= float(np.median(with_view)) <= 1.6
    monkeypatch.setattr(unc, "radial_views", lambda *args: (None, None))
    without = [_ratio(fit(s.measurement, params).model, device, plate)[0] for s in sims]
    assert float(np.median(without)) > 1.6


def test_an_exact_lens_models_noise_draws_are_rarely_over_stated(monkeypatch) -> None:
    """Brown–Conrady itself (the inverse map of the simulator's lens is the model) on
    5 × 7 nodes read five times, 30 noise draws: the RMS of error / uncertainty of the
    inverse is outside 0.6–1.6 on 3, all over-stated (7 when the plate-wide excess
    counted beyond one standard error, which is twice the model's noise term here; 2
    before the nested radial view shrank, 2026-12-25, instead of passing a bar)."""
    plate = camera_plate(5, 7)
    device = SimulatedDevice.camera_lens("brown-mild", plate)
    params = FitParams(method="radial", radial_terms=3, tangential=True, outliers="keep")
    xy = points_on_plate(plate, 5_000, seed=3)
    uv = device.distort(xy)
    sims = [
        simulate_plate(plate, device, repetitions=5, noise_um=1.0, seed=500 + s) for s in range(30)
    ]

    def outside() -> int:
        count = 0
        for sim in sims:
            res = fit(sim.measurement, params).model.inverse(xy, uncertainty=True)
            rms = float(np.sqrt(np.mean(((res.points - uv) / res.uncertainty) ** 2)))
            count += not 0.6 <= rms <= 1.6
        return count

    assert outside() <= 3
    monkeypatch.setattr(model_error, "PLATE_EXCESS_Z", 1.0)
    assert outside() >= 5


class _Ripples:
    """An affine device in µm counts plus a displacement of a few sinusoids 2.5–4 plate
    steps long, 3 µm: a smoothing residual map follows it at the nodes of a plate read
    with 0.2 µm noise, and misses it between them."""

    scale = 1000.0

    def __init__(self, plate: Plate) -> None:
        _, x1, _, _ = plate.extent
        rng = np.random.default_rng(5)
        step = 2.0 * x1 / (plate.cols - 1)
        self.k = rng.normal(0.0, 1.0, (6, 2))
        self.k *= (2 * np.pi / (step * rng.uniform(2.5, 4.0, 6)) / np.hypot(*self.k.T))[:, None]
        self.phase = rng.uniform(0.0, 2 * np.pi, (6, 2))
        self.a = rng.normal(0.0, 3e-3 / np.sqrt(3.0), (6, 2))

    def distort(self, xy: np.ndarray) -> np.ndarray:
        p = np.asarray(xy, dtype=float)
        d = np.stack([np.cos(p @ self.k.T + self.phase[:, c]) @ self.a[:, c] for c in (0, 1)], -1)
        return (p + d) @ np.array([[1000.0, 2.0], [-1.0, 1000.3]]).T + np.array([5e3, -3e3])


@pytest.mark.parametrize("interpolant", ["tps-smooth", "spline"])
def test_a_smoothing_maps_error_between_the_nodes_is_in_the_uncertainty(
    interpolant: str, monkeypatch
) -> None:
    """Read five times, held-out readings bound a smoothing map's model error at the
    nodes; between them its bicubic or thin-plate patches miss ripples a few steps long
    by more, which the two interpolants' difference states (RMS of error / uncertainty
    1.0–1.15, 2.5–2.7 without it)."""
    plate = Plate(9, 9, 20.0, 20.0)
    device = _Ripples(plate)
    sim = simulate_plate(plate, device, repetitions=5, noise_um=0.2, seed=3)  # type: ignore[arg-type]
    params = FitParams(method="combined", degree=1, residual_interpolant=interpolant)
    rms, within = _ratio(fit(sim.measurement, params).model, device, plate)
    assert 0.6 <= rms <= 1.6 and within >= 0.8, (rms, within)
    monkeypatch.setattr(unc, "smoothing_map_between", lambda *args: None)
    assert _ratio(fit(sim.measurement, params).model, device, plate)[0] > 2.0


def test_a_combined_models_noise_read_once_comes_from_its_base() -> None:
    """Combined on the radial base, bilinear through every node, on a wide-angle lens's
    5 × 7 plate read once with 0.2 µm noise: the base's own residuals give the noise (a
    quadratic's residuals' second differences alone read it at 4–6 µm, and the
    uncertainty was 16× the error)."""
    from app.numerics.fit import _own_residuals

    plate = camera_plate(5, 7)
    device = SimulatedDevice.camera_lens("brown-wide", plate)
    sim = simulate_plate(plate, device, repetitions=1, noise_um=0.2, seed=106)
    params = FitParams(method="combined", combined_base="radial")
    model = fit(sim.measurement, params).model
    noise = np.array(model.uncertainty.info["forward"]["noise"])
    assert np.all((noise > 0.15) & (noise < 0.4)), noise
    rms, within = _ratio(model, device, plate)
    assert 0.6 <= rms <= 1.6 and within >= 0.8
    data = NodeData.of_measurement(sim.measurement)
    U, X, _, rows, cols = data.flat()
    base = model.inverse_base
    expected = (U - base(X)) / np.sqrt(1.0 - base.n_params / (2 * rows.size))  # 2n residuals
    assert_allclose(_own_residuals(model, data)[rows, cols], expected)
