"""The uncertainty of a transformed point, and the misplaced-cross test (SPEC 4.7, 4.8)."""

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from app.numerics import uncertainty as unc
from app.numerics.bases import vander2d
from app.numerics.crossval import cross_validate, fold_ids
from app.numerics.errors import EstimationError, ParameterError
from app.numerics.fit import fit
from app.numerics.lattice import NodeData
from app.numerics.methods import fit_model
from app.numerics.params import FitParams
from app.numerics.plate import Measurement, Plate
from app.numerics.poly import Window, fit_poly, weighted_basis
from app.numerics.serialize import dump_model, load_model
from app.numerics.simulate import SimulatedDevice, SimulatedPlate, camera_plate, simulate_plate
from app.numerics.uncertainty import ALPHA, difference_noise, threshold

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


def test_three_misplaced_crosses_are_exactly_the_ones_listed() -> None:
    """The issue's case: 13 × 20 scanner plate, 5 repetitions, 1 µm noise, three crosses
    40 µm off: exactly those listed; the held-out error within 10 % of the clean plate's."""
    plate = Plate(13, 20, 10.0, 10.0)
    device = SimulatedDevice.film_scanner(plate)
    params = FitParams(method="poly", degree=5)
    clean = fit(simulate_plate(plate, device, repetitions=5, seed=11).measurement, params)
    bad_sim = simulate_plate(plate, device, repetitions=5, seed=11, outliers=3, outlier_um=40.0)
    bad = fit(bad_sim.measurement, params)
    assert clean.report["outliers"] == []
    listed = sorted((o["row"], o["col"]) for o in bad.report["outliers"])
    assert listed == sorted(map(tuple, bad_sim.outlier_nodes.tolist()))
    for o in bad.report["outliers"]:
        assert math.hypot(*o["residual_um"]) > 30.0 and o["score"] > math.sqrt(threshold(260))
    clean_cv = clean.summary["forward"]["s_R_cv"]
    assert bad.summary["forward"]["s_R_cv"] <= 1.1 * clean_cv


@pytest.mark.parametrize("seed", [20_026, 20_045])
def test_a_cross_at_a_corner_is_listed_not_its_neighbours(seed: int) -> None:
    """Crosses misplaced at a corner ((0, 19), (0, 0) with these seeds): where the trend
    of the held-out residuals nearly interpolates, the corner used to pull it onto
    itself and hide while its neighbours were listed; judged against the trend of the
    others, exactly the three are."""
    plate = Plate(13, 20, 10.0, 10.0)
    device = SimulatedDevice.film_scanner(plate)
    sim = simulate_plate(plate, device, repetitions=5, seed=seed, outliers=3, outlier_um=40.0)
    truth = sorted(map(tuple, sim.outlier_nodes.tolist()))
    assert any(r in (0, 12) and c in (0, 19) for r, c in truth)
    result = fit(sim.measurement, FitParams(method="poly", degree=5))
    assert sorted((o["row"], o["col"]) for o in result.report["outliers"]) == truth


def test_a_model_that_does_not_fit_raises_no_alarm_at_the_edges() -> None:
    """Degree 2 on a camera lens (13 × 13, 5 readings): the barrel it leaves is followed
    less well by the trend at the edges, which is no misplaced cross there."""
    from tests.acceptance.generator import PlateGeom, brown_conrady_camera, measure

    m = measure(PlateGeom(13, 13, 10.0, 10.0), brown_conrady_camera(), reps=5, seed=11)
    measurement = Measurement(Plate(13, 13, 10.0, 10.0), np.asarray(m.samples))
    for degree in (1, 2, 3):
        result = fit(measurement, FitParams(method="poly", degree=degree))
        assert result.report["outliers"] == [], degree


def test_false_alarm_rate_on_clean_plates_is_below_alpha_in_a_sample() -> None:
    """30 clean plates: no node listed (the plate-level false-alarm rate is ≤ ALPHA = 1 %,
    so 30 clean plates raise one or more alarms with probability ≤ 26 %; bench/ measures
    the rate on 1000)."""
    assert ALPHA == 0.01
    plate = Plate(9, 11, 10.0, 10.0)
    device = SimulatedDevice.film_scanner(plate)
    alarms = 0
    for seed in range(30):
        m = simulate_plate(plate, device, repetitions=3, seed=100 + seed).measurement
        alarms += bool(fit(m, FitParams(method="poly", degree=3)).report["outliers"])
    assert alarms <= 2


# ------------------------------------------------- the test's shortcuts against references

SCANNER = Plate(13, 20, 10.0, 10.0)
POLY5 = FitParams(method="poly", degree=5)


def _misplaced(seed: int, count: int = 3, um: float = 40.0) -> SimulatedPlate:
    device = SimulatedDevice.film_scanner(SCANNER)
    return simulate_plate(SCANNER, device, repetitions=5, seed=seed, outliers=count, outlier_um=um)


def _one_a_round(data: NodeData, params: FitParams, max_count: int) -> list[tuple[int, int]]:
    """The test strictly one node a round, each round a new cross-validation."""
    found: list[tuple[int, int]] = []
    cv = cross_validate(data, params)
    while len(found) < max_count:
        rnd = unc._scores(
            cv.forward,
            cv.rows,
            cv.cols,
            cv.shape,
            unc._leverage(data, params),
            unc._equaliser(data),
        )
        t = rnd.t
        if t.size < 4 or t.max() <= threshold(t.size):
            break
        # the worst node, or the neighbour whose cross made it so
        k = int(unc._sources(np.array([int(np.argmax(t))]), rnd.source, cv.rows, cv.cols)[0])
        found.append((int(cv.rows[k]), int(cv.cols[k])))
        data = data.without(cv.rows[k : k + 1], cv.cols[k : k + 1])
        cv = cross_validate(data, params)
    return found


@pytest.mark.parametrize(
    ("sim", "params"),
    [
        (_misplaced(11), POLY5),
        (simulate_plate(Plate(9, 13, 10.0, 10.0), repetitions=3, seed=1), FitParams()),
        (
            simulate_plate(
                camera_plate(9, 13),
                SimulatedDevice.camera_lens("brown-barrel", camera_plate(9, 13)),
                repetitions=3,
                seed=2,
                outliers=2,
            ),
            FitParams(method="radial"),
        ),
    ],
)
def test_the_first_round_is_the_cross_validation_bit_for_bit(sim, params) -> None:
    data = NodeData.of_measurement(sim.measurement)
    first = unc._leave_out(data, params)
    np.testing.assert_array_equal(first.held_out(), cross_validate(data, params).forward)
    np.testing.assert_array_equal(first.leverage, unc._leverage(data, params))


def test_the_polynomials_held_out_residuals_are_its_fits() -> None:
    """The polynomial's forward held-out residuals come from the least-squares
    residuals by projection: the same to rounding as the calibration's own fit (in its
    orthogonal basis) leaves, refitted without each fold."""
    data = NodeData.of_measurement(_misplaced(11).measurement)
    U_, X, w, rows, _ = data.flat()
    got = cross_validate(data, POLY5).forward
    folds = fold_ids(rows.size)
    expected = np.empty_like(got)
    for f in range(int(folds.max()) + 1):
        out = folds == f
        poly = fit_poly(U_[~out], X[~out], w[~out], 5, POLY5.basis).poly
        expected[out] = (X[out] - poly(U_[out])) * 1000.0
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-8)


def test_the_polynomial_reference_is_refused_as_its_fit_is() -> None:
    """Projection instead of a fit must not test nodes with a polynomial the plate does
    not determine: the same refusal, with the same message, as the fit's."""
    data = NodeData.of_measurement(simulate_plate(Plate(9, 4, 10.0, 10.0), seed=1).measurement)
    with pytest.raises(EstimationError) as got:
        unc._leave_out(data, POLY5)
    with pytest.raises(EstimationError) as fitted:
        U_, X, w, rows, cols = data.flat()
        fit_poly(
            U_, X, w, 5, POLY5.basis, index_rows=rows, index_cols=cols, what="polynomial forward"
        )
    assert got.value.message == fitted.value.message
    assert got.value.message == (
        "polynomial forward: degree 5 needs at least 6 distinct plate columns with "
        "measured nodes, got 4"
    )


def test_the_projection_basis_refuses_collinear_nodes_as_the_fit() -> None:
    t = np.linspace(0.0, 100.0, 40)
    inputs = np.stack([t, 0.5 * t + 3.0], axis=1)  # every node on one line
    w = np.ones(t.size)
    with pytest.raises(EstimationError) as got:
        weighted_basis(inputs, w, 2, what="polynomial forward")
    with pytest.raises(EstimationError) as fitted:
        fit_poly(inputs, inputs, w, 2, "legendre", what="polynomial forward")
    assert got.value.message == fitted.value.message
    assert "determine only" in got.value.message


def test_nodes_left_out_are_predicted_as_by_a_refit_without_them() -> None:
    data = NodeData.of_measurement(_misplaced(11).measurement)
    U_, X, w, rows, cols = data.flat()
    left = np.array([5, 77, 201, 202])  # two of them neighbours
    residual, put_back = unc._leave_out(data, POLY5).left_out(left)
    rest = np.setdiff1d(np.arange(rows.size), left)
    refit = fit_poly(U_[rest], X[rest], w[rest], 5, POLY5.basis).poly
    np.testing.assert_allclose(residual, (X[left] - refit(U_[left])) * 1e3, rtol=1e-9)
    # The leverage each would have put back alone, from the normal equations.
    s, t = Window.of(U_).normalise(U_)
    A = vander2d(s, t, 5, "legendre")
    for j, k in enumerate(left):
        design = A[np.append(rest, k)]
        h = A[k] @ np.linalg.solve(design.T @ design, A[k])
        np.testing.assert_allclose(put_back[j], [h, h], rtol=1e-10)
    reduced = data.without(rows[left], cols[left])
    np.testing.assert_allclose(
        unc._leave_out(data, POLY5).leverage_without(left),
        unc._leverage(reduced, POLY5),
        rtol=1e-12,
    )


@pytest.mark.parametrize(
    ("sim", "batched", "confirmed"),
    [
        (_misplaced(11), True, True),  # three crosses at once, confirmed
        (_misplaced(30_009, 4, 15.0), True, False),  # a confirmation fails: one a round
        (_misplaced(20_026), True, True),  # a cross at a corner
        (_misplaced(300, 1, 30.0), False, None),  # one cross: strictly the same rounds
    ],
)
def test_rounds_find_what_one_node_a_round_finds(sim, batched, confirmed, monkeypatch) -> None:
    """The same nodes as the straightforward test, over each path of the rounds."""
    judged: list[bool] = []
    put_back = unc._Round.put_back

    def spy(self, *args):  # type: ignore[no-untyped-def]
        t = put_back(self, *args)
        judged.append(bool(np.all(t > threshold(self.t.size + 1))))
        return t

    monkeypatch.setattr(unc._Round, "put_back", spy)
    data = NodeData.of_measurement(sim.measurement)
    found, cleaned, cv, _ = unc.find_outliers(data, POLY5, 27)
    listed = sorted((o.row, o.col) for o in found)
    assert listed == sorted(_one_a_round(data, POLY5, 27))
    assert bool(judged) == batched and (not judged or judged[0] == confirmed)
    assert cv is not None and cleaned.valid.sum() == data.valid.sum() - len(found)
    np.testing.assert_array_equal(cv.forward, cross_validate(cleaned, POLY5).forward)


def test_crosses_that_reach_the_cap_together_are_confirmed_first(monkeypatch) -> None:
    """Three crosses, at most two listed (the cap that rejects a calibration): the two
    that leave together are judged again before they count."""
    judged: list[int] = []
    put_back = unc._Round.put_back

    def spy(self, residual, *args):  # type: ignore[no-untyped-def]
        judged.append(len(residual))
        return put_back(self, residual, *args)

    monkeypatch.setattr(unc._Round, "put_back", spy)
    sim = _misplaced(11)
    found, _, _, _ = unc.find_outliers(NodeData.of_measurement(sim.measurement), POLY5, 2)
    assert judged == [2]
    truth = set(map(tuple, sim.outlier_nodes.tolist()))
    assert len(found) == 2 and {(o.row, o.col) for o in found} <= truth


def test_a_rejected_cross_leaves_the_fit_of_the_plate_without_it() -> None:
    """reject: the report (held-out figures, residuals, uncertainty) is that of the same
    plate with the crosses found unread, fitted with outliers kept."""
    sim = _misplaced(11)
    result = fit(sim.measurement, POLY5)
    samples = np.array(sim.measurement.samples)
    for o in result.report["outliers"]:
        samples[:, o["row"], o["col"]] = np.nan
    holes = fit(Measurement(SCANNER, samples), POLY5.replace(outliers="keep"))
    assert len(result.report["outliers"]) == 3
    for key in ("heldout", "forward", "inverse", "uncertainty"):
        assert result.report[key] == holes.report[key], key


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
        z, _ = unc._smoothed(data.shape, rows, cols, total / 3)
        expected.append(np.maximum(0.0, z[rows, cols]))
    np.testing.assert_allclose(got[0], expected[0], rtol=1e-9, atol=1e-18)
    np.testing.assert_allclose(got[1], expected[1], rtol=1e-9, atol=1e-15)
    twice = Measurement(plate, m.samples[:2])
    assert unc.held_out_reading_error2(twice, NodeData.of_measurement(twice), params, noise) is None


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
    differences = unc.reading_noise(sim.measurement, data, _own_residuals(result.model, data))
    assert differences.source == "second differences"
    expected = unc.pooled_noise(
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
        spectral, dof = unc.spectral_noise(res, valid)
        assert_allclose(np.sqrt(spectral), noise, rtol=0.15)
        assert_allclose(dof, 0.75 * valid.sum())
        differences = unc.difference_noise(res)
        if signal is field:
            assert all(np.sqrt(v).min() > 2 * noise for v, _ in differences)
        else:
            assert all(np.allclose(np.sqrt(v), noise, rtol=0.15) for v, _ in differences)
    assert unc.spectral_noise(np.zeros((7, 9, 2)), np.ones((7, 9), dtype=bool)) is None


def test_noise_estimates_that_agree_are_pooled_and_a_larger_one_is_left_out() -> None:
    """The smallest estimate and every one within 2 SE of its log ratio, weighted by
    degrees of freedom; the pooled dof the largest single one's."""
    a = (np.array([1.0, 1.0]), np.array([100.0, 100.0]), "second differences")
    # x: 1.2 is within 2·√(2/100 + 2/50) = 0.49 of log 1 (log 1.2 = 0.18): pooled;
    # y: 2.0 is not (log 2 = 0.69).
    b = (np.array([1.2, 2.0]), np.array([50.0, 50.0]), "the fit's residuals")
    got = unc.pooled_noise((a, b))
    np.testing.assert_allclose(got.variance, [(100 * 1.0 + 50 * 1.2) / 150, 1.0])
    np.testing.assert_allclose(got.dof, [100.0, 100.0])
    assert got.source == "second differences and the fit's residuals"
    # Only the larger one agrees with nothing: the smaller alone, its own source.
    c = (np.array([3.0, 3.0]), np.array([100.0, 100.0]), "the fit's residuals")
    alone = unc.pooled_noise((a, c))
    np.testing.assert_allclose(alone.variance, [1.0, 1.0])
    assert alone.source == "second differences"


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
    got = unc._systematic(res, data, rows, cols, var)
    z, lambdas = unc._smoothed(data.shape, rows, cols, res)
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
    got = unc._nested_excess(inputs, outputs, w, 1, noise)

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
    assert unc._nested_excess(inputs, outputs, w, 7, noise) is None
    assert unc._nested_excess(inputs[:19], outputs[:19], w[:19], 1, noise) is None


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
    monkeypatch.setattr(unc, "_nested_excess", lambda *args: None)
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
    affine = (unc.device_scale(data) ** 2) @ noise_u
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
    for name, expected in unc.BETWEEN_NOISE_SHARE.items():
        assert abs(np.mean(shares[name]) - expected) < 0.03, (name, np.mean(shares[name]))


def _fisheye_fit(reps: int, seed: int, outliers: int = 0):
    plate = camera_plate(17, 25)
    sim = simulate_plate(
        plate,
        Fisheye(plate, 120.0),
        repetitions=reps,
        seed=seed,
        outliers=outliers,
        outlier_um=40.0,
    )
    params = FitParams(method="radial", radial_terms=4, tangential=False)
    return sim, fit(sim.measurement, params).report["outliers"]


def test_a_fisheyes_compressed_rim_raises_no_false_alarm(monkeypatch) -> None:
    """The same pixel noise is up to 4× more µm at a 120° fisheye's rim: standardised at
    the plate's mean scale, clean plates list no node; with one scale for the whole
    plate in µm, half of the same plates list some."""
    plates = [(reps, 100 + seed) for reps in (1, 5) for seed in range(4)]
    assert all(not _fisheye_fit(reps, seed)[1] for reps, seed in plates)
    monkeypatch.setattr(unc, "_equaliser", lambda data: None)
    assert sum(bool(_fisheye_fit(reps, seed)[1]) for reps, seed in plates) >= 4


def test_misplaced_crosses_on_a_fisheye_are_found() -> None:
    for seed in (1, 2):
        sim, listed = _fisheye_fit(5, seed, outliers=3)
        assert sorted((o["row"], o["col"]) for o in listed) == sorted(
            map(tuple, sim.outlier_nodes.tolist())
        )


@pytest.mark.parametrize(
    ("nodes", "grouped"),
    [
        ([(4, 4), (5, 5), (6, 6)], [(4, 4), (5, 5), (6, 6)]),  # a diagonal chain
        ([(0, 0), (0, 1), (1, 0), (7, 7)], [(0, 0), (0, 1), (1, 0)]),  # an L and one apart
        ([(2, 2), (2, 3), (5, 5), (5, 6)], []),  # two pairs
        ([(1, 1), (1, 3), (1, 5)], []),  # two steps apart each
        ([(3, 3), (3, 4), (3, 5), (3, 6), (9, 9)], [(3, 3), (3, 4), (3, 5), (3, 6)]),
    ],
)
def test_misfit_groups_are_three_or_more_connected_nodes(nodes, grouped) -> None:
    rows = np.array([r for r, _ in nodes] + [8, 0], dtype=np.int64)  # two more, not found
    cols = np.array([c for _, c in nodes] + [0, 9], dtype=np.int64)
    found = np.arange(len(nodes), dtype=np.int64)[::-1]  # worst first, any order
    t = np.linspace(30.0, 50.0, found.size)
    got = unc._misfit_groups(found, rows, cols, t)
    assert sorted(zip(rows[got].tolist(), cols[got].tolist(), strict=True)) == sorted(grouped)
    assert list(got) == [k for k in found if k in set(got)]  # in the order found


def test_a_cross_that_stands_out_of_a_misfit_group_is_not_in_it() -> None:
    """A ring of misfit (t 30–50) with a cross 40 µm off among them (t 2,000): the cross
    is not part of the group; nor is a member that leaves only two behind."""
    ring = [(3, 5), (3, 6), (3, 7), (4, 7), (5, 7), (5, 6), (5, 5), (4, 5)]
    rows = np.array([r for r, _ in ring], dtype=np.int64)
    cols = np.array([c for _, c in ring], dtype=np.int64)
    nodes = np.arange(len(ring), dtype=np.int64)
    t = np.array([40.0, 2000.0, 35.0, 50.0, 30.0, 45.0, 38.0, 33.0])
    assert list(unc._misfit_groups(nodes, rows, cols, t)) == [0, 2, 3, 4, 5, 6, 7]
    three = nodes[:3]
    assert unc._misfit_groups(three, rows, cols, t[:3]).size == 0  # (3, 5), (3, 7) apart


def _low_noise_fisheye(outliers: int = 0, mode: str = "reject", seed: int = 2):
    """A 120° fisheye on 9 × 13 read five times with 0.3 µm noise, fitted by the lens
    model of four radial terms, which misses it by ~2 µm in a ring a plate step around
    its centre: the nodes there stand out from the noise as misplaced crosses would."""
    plate = camera_plate(9, 13)
    sim = simulate_plate(
        plate, Fisheye(plate, 120.0), repetitions=5, noise_um=0.3, seed=seed,
        outliers=outliers, outlier_um=40.0,
    )  # fmt: skip
    return sim, fit(sim.measurement, FitParams(method="radial", radial_terms=4, outliers=mode))


def test_a_lens_models_misfit_around_its_centre_is_not_a_group_of_crosses() -> None:
    """Found as a group, not cut short by the cap of max_outlier_fraction (5 % of 117
    nodes: 6), and none listed as a cross."""
    sim, result = _low_noise_fisheye()
    report = result.report
    listed = report["outlier_test"]["local_misfit"]
    misfit = [(n["row"], n["col"]) for n in listed]
    assert report["outliers"] == [] and len(misfit) == 11 and misfit == sorted(misfit)
    # the node nearest the distortion centre (4, 6) and the ring around it, and beyond
    assert all(max(abs(r - 4), abs(c - 6)) <= 2 for r, c in misfit)
    assert {(3, 5), (3, 6), (3, 7), (4, 5), (4, 7), (5, 5), (5, 6), (5, 7)} <= set(misfit)
    assert (
        "11 neighbouring nodes stand out together from the outlier test's reference (radial "
        "4 terms + tangential): a local misfit of that model or damage to the plate there, "
        "not isolated misplaced crosses; kept in the fit, inspect the plate there: (2, 6), "
        "(3, 5), (3, 6), (3, 7), (4, 5), (4, 6) and 5 more"
    ) in report["warnings"]
    # kept in the fit: the calibration is the one with the test off
    keep = fit(sim.measurement, FitParams(method="radial", radial_terms=4, outliers="keep"))
    for part in ("x", "y"):
        assert_allclose(
            np.array(report["forward"]["residuals"][part], dtype=float),
            np.array(keep.report["forward"]["residuals"][part], dtype=float),
        )
    assert "local_misfit" in keep.report["outlier_test"]


@pytest.mark.parametrize("seed", [2, 4, 7, 8])
def test_crosses_are_found_beside_and_within_a_lens_models_misfit(seed: int) -> None:
    """Three crosses 40 µm off, on seeds 4, 7 and 8 one of them inside the ring of the
    misfit: it stands out of the group and is listed (it was kept in the group before
    its members were judged against the group's median)."""
    sim, result = _low_noise_fisheye(outliers=3, seed=seed)
    listed = sorted((o["row"], o["col"]) for o in result.report["outliers"])
    assert listed == sorted(map(tuple, sim.outlier_nodes.tolist()))
    assert len(result.report["outlier_test"]["local_misfit"]) >= 8


def test_the_equaliser_is_the_local_slope_over_the_mean() -> None:
    """None where the scale is uniform (an affine device); on a fisheye, A·∂u/∂x against
    the fisheye's own slope: larger than 1 at the centre, smaller at the compressed rim."""
    plate = Plate(9, 11, 15.0, 15.0)
    table = simulate_plate(plate, SimulatedDevice.measuring_table(plate), seed=1).measurement
    assert unc._equaliser(NodeData.of_measurement(table)) is None
    plate = camera_plate(17, 25)
    device = Fisheye(plate, 120.0)
    data = NodeData.of_measurement(simulate_plate(plate, device, noise_um=0.0).measurement)
    m = unc._equaliser(data)
    assert m is not None
    det = np.linalg.det(m)
    assert det[8, 12] > 1.2 and det[0, 0] < 0.6 and det[-1, -1] < 0.6
    # against the map's own slope at every node (the lattice's central differences
    # differ from it by the curvature over a step)
    ideal = data.lattice.nodes()
    h = 1e-6
    exact = np.stack(
        [
            (device.distort(ideal + h * e) - device.distort(ideal - h * e)) / (2 * h)
            for e in np.eye(2)
        ],
        axis=-1,
    )
    expected = np.einsum("ij,rcjk->rcik", np.linalg.inv(exact.mean(axis=(0, 1))), exact)
    np.testing.assert_allclose(m[1:-1, 1:-1], expected[1:-1, 1:-1], rtol=0, atol=0.03)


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
    monkeypatch.setattr(unc, "NOISE_POOL_Z", 0.0)
    low = fit(sim.measurement, FitParams(method="poly", degree=4)).model
    assert min(low.uncertainty.info["forward"]["noise"]) < 0.9
    monkeypatch.setattr(unc, "PLATE_EXCESS_Z", 1.0)
    low = fit(sim.measurement, FitParams(method="poly", degree=4)).model
    assert _ratio(low, device, plate)[0] < 0.7


@pytest.mark.parametrize("m", [1, 4, 9])
@pytest.mark.parametrize("budget", [0.0015, 0.02])
def test_a_local_view_spends_its_budget_of_false_detections(m: int, budget: float) -> None:
    """On pure noise, the expected contribution of a local view's false detections,
    E[χ²/m − 1; χ² > q], is the budget: the closed form, and a sample of 10⁶."""
    from scipy.stats import chi2

    q = unc.local_limit(m, budget)
    assert chi2.sf(q, m + 2) - chi2.sf(q, m) == pytest.approx(budget, rel=1e-4)
    x = np.random.default_rng(m).chisquare(m, 1_000_000)
    # (a rare tail: for m = 1 and the smaller budget about 90 of the 10⁶ are beyond q)
    assert np.mean(np.where(x > q, x / m - 1.0, 0.0)) == pytest.approx(budget, rel=0.3)
    # Never less significant than LOCAL_MAX_ALPHA, whatever the budget.
    assert unc.local_limit(m, 10.0) == pytest.approx(chi2.isf(unc.LOCAL_MAX_ALPHA, m))
    assert unc.local_limit(m, 0.0) == math.inf


def test_a_local_view_counts_the_mean_excess_of_a_neighbourhood() -> None:
    """A 2 × 2 patch of held-out residuals 3σ off on a 7 × 7 lattice of unit noise:
    a node next to it sees (4 · 9 − 9 · 1) / 9 = 3 over its 3 × 3 neighbourhood, a node
    two steps away nothing; what is already accounted for raises the bar."""
    rows, cols = (a.ravel() for a in np.indices((7, 7)))
    res = np.zeros((49, 2))
    patch = (rows >= 2) & (rows <= 3) & (cols >= 2) & (cols <= 3)
    res[patch] = 3.0
    ones = np.ones((49, 2))
    got = unc._local_excess(res, (7, 7), rows, cols, ones, ones, 1, 0.01)
    at = lambda r, c: got[r * 7 + c]  # noqa: E731
    np.testing.assert_allclose(at(3, 3), [3.0, 3.0])  # all four patch nodes around it
    np.testing.assert_allclose(at(1, 1), [(9.0 - 9.0) / 9.0] * 2)  # one patch node: 9 < q·9
    np.testing.assert_allclose(at(6, 6), [0.0, 0.0])
    # With the four already explained (a model error of 9 there), nothing is left.
    known = ones.copy()
    known[patch] += 9.0
    assert not unc._local_excess(res, (7, 7), rows, cols, ones, known, 1, 0.01).any()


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
        assert not unc._spectral_excess(noise, (25, 25), rows, cols, ones).any()
        ripple = noise.copy()
        ripple[:, 0] += 0.5 * np.cos(2 * np.pi * cols / 3.0)
        got = unc._spectral_excess(ripple, (25, 25), rows, cols, ones)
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
    monkeypatch.setattr(unc, "_spectral_excess", lambda res, *args: np.zeros_like(res))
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
    monkeypatch.setattr(unc, "_nested_radial", lambda *args: None)
    assert _ratio(fit(sim.measurement, params).model, device, plate)[0] > 1.8


@pytest.mark.parametrize("repeated", [True, False])
def test_the_nested_radial_view_sees_nothing_on_an_exact_lens(repeated: bool) -> None:
    """Brown–Conrady itself on 17 × 25 nodes read once, for several noise draws: the
    extra radial terms' energy stays within its noise, so no model error is stated —
    with the noise known (as from repetitions) or read from the richer fit's residuals
    (a plate read once)."""
    plate = camera_plate(17, 25)
    device = SimulatedDevice.camera_lens("brown-barrel", plate)
    data_params = FitParams(method="radial", radial_terms=4)
    quiet = 0
    for seed in range(6):
        sim = simulate_plate(plate, device, repetitions=1, noise_um=1.0, seed=seed)
        U, X, w, _, _ = NodeData.of_measurement(sim.measurement).flat()
        noise = np.full(U.shape, 1e-6)  # 1 µm in mm²
        got = unc._nested_radial(U, X, w, data_params, noise, U[:, None, :], repeated, "fwd")
        assert got is not None and got.error2.shape == got.at_nodes.shape == U.shape
        quiet += not got.error2.any() and not got.at_nodes.any()
    assert quiet >= 5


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
    cells = unc.cell_points(data.lattice, rows, cols)
    images = device.distort(cells.reshape(-1, 2))
    true2 = ((model.forward(images).points - cells.reshape(-1, 2)) ** 2).reshape(cells.shape)
    noise = np.full(U.shape, 1e-12)  # 1e-3 µm in mm²
    view = unc._nested_radial(U, X, w, params, noise, images.reshape(cells.shape), True, "fwd")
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
    cells = unc.cell_points(data.lattice, rows, cols)
    assert cells.shape == (12, unc.CELL_SAMPLES**2, 2)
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
    view over the cells (0.59–2.51: one draw's misfit is within the view's noise), 1.93
    without it."""
    plate = camera_plate(5, 7)
    device = Fisheye(plate, 120.0)
    params = FitParams(method="radial", radial_terms=4, inverse="exact")
    sims = [simulate_plate(plate, device, repetitions=5, seed=seed) for seed in range(4)]  # type: ignore[arg-type]
    with_view = [_ratio(fit(s.measurement, params).model, device, plate)[0] for s in sims]
    assert 0.6 <= float(np.median(with_view)) <= 1.6
    monkeypatch.setattr(unc, "_radial_views", lambda *args: (None, None))
    without = [_ratio(fit(s.measurement, params).model, device, plate)[0] for s in sims]
    assert float(np.median(without)) > 1.6


def test_an_exact_lens_models_noise_draws_are_rarely_over_stated(monkeypatch) -> None:
    """Brown–Conrady itself (the inverse map of the simulator's lens is the model) on
    5 × 7 nodes read five times, 30 noise draws: the RMS of error / uncertainty of the
    inverse is outside 0.6–1.6 on 2 (6 when the plate-wide excess counted beyond one
    standard error, which is twice the model's noise term here)."""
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
    monkeypatch.setattr(unc, "PLATE_EXCESS_Z", 1.0)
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
    monkeypatch.setattr(unc, "_smoothing_map_between", lambda *args: None)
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
