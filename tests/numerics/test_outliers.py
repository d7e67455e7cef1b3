"""The misplaced-cross test (SPEC 4.8): crosses found, clean plates and local misfits left alone."""

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from app.numerics import outliers
from app.numerics.bases import vander2d
from app.numerics.crossval import cross_validate, fold_ids
from app.numerics.errors import EstimationError
from app.numerics.fit import fit
from app.numerics.lattice import NodeData
from app.numerics.outliers import ALPHA, threshold
from app.numerics.params import FitParams
from app.numerics.plate import Measurement, Plate
from app.numerics.poly import Window, fit_poly, weighted_basis
from app.numerics.simulate import SimulatedDevice, SimulatedPlate, camera_plate, simulate_plate

from .conftest import Fisheye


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
        rnd = outliers._scores(
            cv.forward,
            cv.rows,
            cv.cols,
            cv.shape,
            outliers._leverage(data, params),
            outliers._equaliser(data),
        )
        t = rnd.t
        if t.size < 4 or t.max() <= threshold(t.size):
            break
        # the worst node, or the neighbour whose cross made it so
        k = int(outliers._sources(np.array([int(np.argmax(t))]), rnd.source, cv.rows, cv.cols)[0])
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
    first = outliers._leave_out(data, params)
    np.testing.assert_array_equal(first.held_out(), cross_validate(data, params).forward)
    np.testing.assert_array_equal(first.leverage, outliers._leverage(data, params))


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
        outliers._leave_out(data, POLY5)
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
    residual, put_back = outliers._leave_out(data, POLY5).left_out(left)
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
        outliers._leave_out(data, POLY5).leverage_without(left),
        outliers._leverage(reduced, POLY5),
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
    put_back = outliers._Round.put_back

    def spy(self, *args):  # type: ignore[no-untyped-def]
        t = put_back(self, *args)
        judged.append(bool(np.all(t > threshold(self.t.size + 1))))
        return t

    monkeypatch.setattr(outliers._Round, "put_back", spy)
    data = NodeData.of_measurement(sim.measurement)
    found, cleaned, cv, _ = outliers.find_outliers(data, POLY5, 27)
    listed = sorted((o.row, o.col) for o in found)
    assert listed == sorted(_one_a_round(data, POLY5, 27))
    assert bool(judged) == batched and (not judged or judged[0] == confirmed)
    assert cv is not None and cleaned.valid.sum() == data.valid.sum() - len(found)
    np.testing.assert_array_equal(cv.forward, cross_validate(cleaned, POLY5).forward)


def test_crosses_that_reach_the_cap_together_are_confirmed_first(monkeypatch) -> None:
    """Three crosses, at most two listed (the cap that rejects a calibration): the two
    that leave together are judged again before they count."""
    judged: list[int] = []
    put_back = outliers._Round.put_back

    def spy(self, residual, *args):  # type: ignore[no-untyped-def]
        judged.append(len(residual))
        return put_back(self, residual, *args)

    monkeypatch.setattr(outliers._Round, "put_back", spy)
    sim = _misplaced(11)
    found, _, _, _ = outliers.find_outliers(NodeData.of_measurement(sim.measurement), POLY5, 2)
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
    monkeypatch.setattr(outliers, "_equaliser", lambda data: None)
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
    got = outliers._misfit_groups(found, rows, cols, t)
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
    assert list(outliers._misfit_groups(nodes, rows, cols, t)) == [0, 2, 3, 4, 5, 6, 7]
    three = nodes[:3]
    assert outliers._misfit_groups(three, rows, cols, t[:3]).size == 0  # (3, 5), (3, 7) apart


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
    assert outliers._equaliser(NodeData.of_measurement(table)) is None
    plate = camera_plate(17, 25)
    device = Fisheye(plate, 120.0)
    data = NodeData.of_measurement(simulate_plate(plate, device, noise_um=0.0).measurement)
    m = outliers._equaliser(data)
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
