"""Method selection by the held-out model: the orderings the classic studies found."""

import itertools

import numpy as np
import pytest
from numpy.testing import assert_allclose

from app.numerics.crossval import repetition_errors
from app.numerics.errors import ParameterError
from app.numerics.fit import fit, fit_model
from app.numerics.params import FitParams
from app.numerics.plate import Measurement, Plate
from app.numerics.selection import _simplest_by_nodes, _within_se, selection_table
from app.numerics.simulate import Bump, SimulatedDevice, simulate_plate

from .conftest import Fisheye, node_data, points_on_plate


def _heldout(table: dict, label: str) -> float:
    row = next(r for r in table["candidates"] if r["label"] == label)
    return row["heldout"]["s_R"]


@pytest.fixture(scope="module")
def bump_device():
    """A smooth, non-polynomial distortion: a broad Gaussian bump on a film scanner."""
    plate = Plate(21, 21, 10.0, 10.0)
    device = SimulatedDevice.film_scanner(plate).replace(
        ripples=(), bumps=(Bump((10.0, -8.0), (30.0, -20.0), 60.0),)
    )
    return simulate_plate(plate, device, noise_um=0.5, seed=3)


def test_combined_3_beats_poly_3_and_matches_poly_5(bump_device) -> None:
    cands = [
        {"method": "poly", "degree": 3},
        {"method": "poly", "degree": 5},
        {"method": "combined", "degree": 3},
    ]
    table = selection_table(bump_device.measurement, FitParams(), cands)
    poly3 = _heldout(table, "poly degree 3")
    poly5 = _heldout(table, "poly degree 5")
    comb3 = _heldout(table, "combined degree 3 (k=1, lsq)")
    assert comb3 < 0.75 * poly3
    assert abs(comb3 / poly5 - 1.0) < 0.10


def _true_error(sim, params: FitParams) -> float:
    """RMS forward error against the simulator's truth over the plate, µm."""
    model = fit_model(node_data(sim), params)
    xy = points_on_plate(sim.plate, 20_000, seed=11)
    uv = sim.device.distort(xy)
    return float(np.sqrt(np.mean(np.sum((model.forward(uv).points - xy) ** 2, axis=1)))) * 1e3


def test_interpolation_on_a_coarse_plate_is_clearly_worse_than_twice_as_dense() -> None:
    coarse, dense = Plate(9, 9, 20.0, 20.0), Plate(17, 17, 10.0, 10.0)  # the same 160 mm field
    device = SimulatedDevice.film_scanner(dense)
    e_coarse = _true_error(
        simulate_plate(coarse, device, noise_um=0.2, seed=1), FitParams(method="interp")
    )
    e_dense = _true_error(
        simulate_plate(dense, device, noise_um=0.2, seed=1), FitParams(method="interp")
    )
    assert e_coarse > 2.0 * e_dense


def test_high_degrees_fit_the_nodes_better_but_the_gaps_worse() -> None:
    plate = Plate(8, 8, 10.0, 10.0)  # 64 nodes: leave-one-out; degree 7 has 36 terms
    sim = simulate_plate(plate, SimulatedDevice.film_scanner(plate), noise_um=1.0, seed=3)
    cands = [{"method": "poly", "degree": d} for d in range(1, 8)]
    table = selection_table(sim.measurement, FitParams(), cands)
    fit_sr = [r["fit"]["s_R"] for r in table["candidates"]]
    held_sr = [r["cv"]["forward"]["s_R"] for r in table["candidates"]]
    assert [r["heldout"] for r in table["candidates"]] == [
        r["cv"]["forward"] for r in table["candidates"]
    ]
    assert all(b <= a * (1 + 1e-9) for a, b in itertools.pairwise(fit_sr))
    best = int(np.argmin(held_sr))
    assert best < 6  # held-out error has a minimum below degree 7...
    assert held_sr[6] > 1.1 * held_sr[best]  # ...and degree 7 is clearly worse there
    assert fit_sr[6] < fit_sr[best]  # while it fits its own nodes better


def test_table_reports_every_figure_and_the_best(bump_device) -> None:
    table = selection_table(bump_device.measurement, FitParams())
    assert table["nodes"] == 21 * 21
    assert table["scheme"] == "10-fold over the 441 valid nodes (random folds, seed 0)"
    labels = [r["label"] for r in table["candidates"]]
    assert labels[:7] == [f"poly degree {d}" for d in range(1, 8)] and labels[-1] == "interp"
    assert "radial 3 terms + tangential" in labels
    assert "combined radial 3+t + spline" in labels and "combined degree 3 + spline" in labels
    for row in table["candidates"]:
        if row["params"].get("residual_interpolant") == "tps-smooth":  # 441 nodes > 300
            assert row["error"].startswith("not evaluated: auto takes a smoothing thin-plate")
            continue
        if row["error"] is not None:
            # a scanner's distortion has no radial centre: the lens model may refuse it
            assert row["params"]["method"] == "radial" or row["params"]["combined_base"] == "radial"
            assert row["error"].startswith(("radial", "combined forward radial")), row["error"]
            continue
        for side in ("fit", "heldout"):
            assert set(row[side]) >= {"s_x", "s_y", "s_R", "R_max", "R_max_at", "mean_R", "sigma_R"}
        assert row["points_per_s"] > 1e5
    best = next(r for r in table["candidates"] if r["label"] == table["best"]["label"])
    assert best["error"] is None
    assert best["tied_with_best"] or "map_alternative_of" in best["repetition_check"]
    # among the candidates tied with the lowest cross-validated s_R, the repetitions
    # decide: none of them is clearly better against held-out readings than the chosen,
    # and none simpler is as good
    tied = [r for r in table["candidates"] if r["error"] is None and r["tied_with_best"]]
    checked = [r for r in table["candidates"] if "repetition_check" in r]
    assert all("repetition_check" in r for r in tied) or len(checked) < 2
    if len(checked) > 1:
        lowest = min(r["repetition_check"]["s_R"] for r in checked)
        assert best["repetition_check"]["s_R"] <= 1.1 * lowest


def test_selection_is_deterministic(bump_device) -> None:
    """Tied candidates (four bases: the same transform) resolve the same way every time."""
    cands = [
        {"method": "poly", "degree": 3, "basis": b}
        for b in ("monomial", "chebyshev", "legendre", "orthogonal")
    ]
    picks = {
        selection_table(bump_device.measurement, FitParams(), cands)["best"]["params"]["basis"]
        for _ in range(4)
    }
    assert picks == {"monomial"}  # the first listed among equals


def test_differences_at_rounding_level_are_ties() -> None:
    """Paired differences of squared errors that are rounding noise (the same transform
    in another basis) tie, however small their own scatter; real ones are judged by
    their standard error."""
    rng = np.random.default_rng(1)
    rounding = 1e-15 + rng.normal(0.0, 1e-17, 400)  # mean 50 standard errors above 0
    assert _within_se(rounding, 1.0)
    assert not _within_se(rounding, 1e-7)  # not rounding of a figure that small
    real = 0.02 + rng.normal(0.0, 0.1, 400)  # 4 standard errors
    assert not _within_se(real, 1.0)
    assert _within_se(np.tile([-0.1, 0.1], 200) + 0.004, 1.0)  # 0.8 standard errors
    assert not _within_se(np.array([0.0, np.inf]), 1.0)


def test_auto_fits_the_selected_method(bump_device) -> None:
    result = fit(bump_device.measurement, FitParams(method="auto"))
    best = result.report["selection"]["best"]["params"]
    assert result.params.method == best["method"] != "auto"
    assert result.report["method"] == result.params.method


def test_unsupported_candidates_are_reported_not_fatal() -> None:
    plate = Plate(5, 9, 10.0, 10.0)  # 5 rows: degree ≥ 5 impossible
    sim = simulate_plate(plate, SimulatedDevice.film_scanner(plate), seed=0)
    table = selection_table(sim.measurement, FitParams(), [{"method": "poly", "degree": 5}])
    row = table["candidates"][0]
    assert row["error"] == (
        "polynomial forward: degree 5 needs at least 6 distinct plate rows with measured "
        "nodes, got 5"
    )
    assert table["best"] is None


@pytest.mark.parametrize(
    ("cands", "message"),
    [
        ([{"method": "auto"}], "candidates[0]: method 'auto' is not a candidate"),
        (
            [{"method": "poly", "colour": 1}],
            "candidates[0]: unknown field(s) colour; allowed: method, degree, basis, "
            "residual_step, residual_values, radial_terms, tangential, perspective, combined_base, "
            "residual_interpolant",
        ),
        ([{"method": "poly", "degree": 9}], "degree must be between 1 and 7, got 9"),
    ],
)
def test_bad_candidates(bump_device, cands, message) -> None:
    with pytest.raises(ParameterError) as err:
        selection_table(bump_device.measurement, FitParams(), cands)
    assert err.value.message == message


def _cubic_design(uv: np.ndarray, centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    s, t = ((uv - centre) / half).T
    return np.stack([s**i * t**j for i in range(4) for j in range(4 - i)], axis=1)


def test_repetition_errors_equal_an_independent_computation() -> None:
    """Hold out each repetition, fit a cubic by plain least squares on the means of the
    others, judge it against the held-out reading at every node."""
    plate = Plate(7, 8, 10.0, 10.0)
    sim = simulate_plate(plate, SimulatedDevice.film_scanner(plate), repetitions=3, seed=5)
    samples = np.array(sim.measurement.samples)
    samples[0, 2, 2] = np.nan  # one reading missing: that fold does not judge the node
    got = repetition_errors(Measurement(plate, samples), FitParams(method="poly", degree=3))
    ideal = node_data(sim).lattice.nodes().reshape(-1, 2)
    total, count = np.zeros(56), np.zeros(56)
    for r in range(3):
        train = np.nanmean(np.delete(samples, r, axis=0), axis=0).reshape(-1, 2)
        c, h = train.mean(axis=0), np.ptp(train, axis=0) / 2
        coef = np.linalg.lstsq(_cubic_design(train, c, h), ideal, rcond=None)[0]
        held = samples[r].reshape(-1, 2)
        ok = np.isfinite(held).all(axis=1)
        err = (ideal[ok] - _cubic_design(held[ok], c, h) @ coef) * 1e3
        total[ok] += np.sum(err**2, axis=1)
        count[ok] += 1
    assert_allclose(got.ravel(), total / count, rtol=1e-7)


def test_on_a_repeated_plate_the_repetitions_break_ties() -> None:
    """Film scanner 9 × 9, ripples 2.5 steps long, read 5 times: held-out nodes cannot
    tell a lens model from a residual map that follows the ripples (tied), held-out
    repetitions can — and they also judge each tied residual map's alternative (here
    the spline beside the bilinear table, which node folds rank worse, 2.58 against
    2.47 µm, as both fill a two-step gap), and choose the smoothing thin-plate map;
    read once, the simplest tied candidate wins."""
    plate = Plate(9, 9, 20.0, 20.0)
    device = SimulatedDevice.film_scanner(plate)
    xy = points_on_plate(plate, 20_000, seed=2)
    uv = device.distort(xy)
    errors = {}
    for reps in (5, 1):
        sim = simulate_plate(plate, device, repetitions=reps, noise_um=1.0, seed=14)
        result = fit(sim.measurement, FitParams(method="auto"))
        rows = result.report["selection"]["candidates"]
        tied = [r for r in rows if r["tied_with_best"]]
        assert len(tied) > 1
        assert any("repetition_check" in r for r in rows) == (reps > 1)
        err = np.hypot(*(result.model.forward(uv).points - xy).T) * 1e3
        errors[reps] = (result.params, float(np.sqrt(np.mean(err**2))))
        if reps == 1:
            continue
        tied_labels = {r["label"] for r in tied}
        alternatives = {
            r["label"]: r["repetition_check"]["map_alternative_of"]
            for r in rows
            if "map_alternative_of" in r.get("repetition_check", {})
        }
        assert alternatives == {"combined degree 3 + spline": "combined degree 3 (k=1, lsq)"}
        assert set(alternatives.values()) <= tied_labels
        # the 8 tied candidates of lowest held-out error are checked, the others not
        checked = [r for r in tied if "repetition_check" in r]
        assert len(checked) == 8 < len(tied)
        worst_checked = max(r["cv"]["forward"]["s_R"] for r in checked)
        assert all(r["cv"]["forward"]["s_R"] >= worst_checked for r in tied if r not in checked)
    chosen, err5 = errors[5]
    assert (chosen.method, chosen.residual_interpolant) == ("combined", "tps-smooth")
    assert err5 < 0.8  # measured 0.76 µm (0.82 with the spline, 1.06 the bilinear table)
    assert errors[1][0].method == "radial" and errors[1][1] > 2.0  # the simplest: 2.4 µm


def _row(params: dict, s_r: float, complexity: int) -> dict:
    return {"params": params, "cv": {"forward": {"s_R": s_r}}, "complexity": complexity}


TABLE = {"method": "combined", "residual_interpolant": "bilinear", "residual_step": 1}


def test_read_once_a_tied_node_table_below_the_simplest_global_model_wins() -> None:
    """Node folds judge a map through every node across a two-step gap: tied with a
    global model and lower even so, the map wins (the lowest of such maps); otherwise,
    and where the simplest is a residual map itself, the simplest tied candidate."""
    rows = [
        _row({"method": "radial"}, 2.83, 9),
        _row({"method": "poly"}, 2.80, 20),
        _row(TABLE, 2.74, 182),
        _row(TABLE, 2.79, 175),
        _row({**TABLE, "residual_interpolant": "spline"}, 2.60, 93),
        _row({"method": "interp"}, 2.50, 163),
        _row({**TABLE, "residual_step": 2}, 2.50, 60),
        _row({**TABLE, "residual_interpolant": "spline"}, 2.95, 48),
        _row({"method": "combined", "residual_interpolant": "tps"}, 2.66, 182),
    ]
    assert _simplest_by_nodes(rows, [0, 1, 2, 3]) == 2  # both below 2.83: 2.74 < 2.79
    assert _simplest_by_nodes(rows, [0, 1, 2]) == 2
    assert _simplest_by_nodes(rows, [1, 2]) == 2
    assert _simplest_by_nodes(rows, [1, 3]) == 3
    assert _simplest_by_nodes(rows, [0, 2, 3, 8]) == 8  # the thin-plate map: 2.66
    assert _simplest_by_nodes(rows, [1, 8]) == 8
    assert _simplest_by_nodes(rows, [2, 3, 7]) == 7  # the simplest is a map: it stands
    # Neither a smoothing spline (it may smooth the residuals away and undercut its
    # base by chance), nor a coarser table (a held-out node leaves no gap in it), nor
    # interp (a table of the raw readings): the simplest stands.
    assert _simplest_by_nodes(rows, [0, 4]) == 0
    assert _simplest_by_nodes(rows, [0, 5]) == 0
    assert _simplest_by_nodes(rows, [1, 6]) == 1
    rows[5]["complexity"] = 5  # interp the simplest: not a global model, it stands
    assert _simplest_by_nodes(rows, [2, 5]) == 5


def test_film_scanner_read_once_takes_the_residual_map_node_folds_rank_lower() -> None:
    """Film scanner 9 × 9 read once (seed 10): radial 2 (2.75 µm held out) ties with
    the maps through every node on poly 3, the thin-plate spline (2.66 µm) and the
    bilinear table (2.74 µm); at full density the thin-plate map is at 1.33 µm true
    error, the table at 1.41, radial 2 at 2.40 (scipy's thin-plate spline: 1.32)."""
    plate = Plate(9, 9, 20.0, 20.0)
    device = SimulatedDevice.film_scanner(plate)
    sim = simulate_plate(plate, device, repetitions=1, noise_um=1.0, seed=10)
    result = fit(sim.measurement, FitParams(method="auto"))
    rows = {r["label"]: r for r in result.report["selection"]["candidates"]}
    assert rows["radial 2 terms"]["tied_with_best"]
    assert rows["combined degree 3 (k=1, lsq)"]["tied_with_best"]
    assert result.report["selection"]["best"]["label"] == "combined degree 3 + thin-plate"
    xy = points_on_plate(plate, 20_000, seed=2)
    err = np.hypot(*(result.model.forward(device.distort(xy)).points - xy).T) * 1e3
    assert float(np.sqrt(np.mean(err**2))) < 1.36


def test_two_readings_do_not_break_ties() -> None:
    """Read twice, each fold would fit one reading: the simplest tied candidate wins."""
    plate = Plate(9, 9, 20.0, 20.0)
    sim = simulate_plate(plate, SimulatedDevice.film_scanner(plate), repetitions=2, seed=14)
    rows = fit(sim.measurement, FitParams(method="auto")).report["selection"]["candidates"]
    tied = [r for r in rows if r["tied_with_best"]]
    assert len(tied) > 1 and not any("repetition_check" in r for r in tied)


def test_the_nodes_where_candidates_disagree_most_are_left_out() -> None:
    """2 % of the nodes (here 2 of 100): a cross misplaced in every reading is where a
    smooth candidate and one that follows it differ most."""
    from app.numerics.selection import _disputed

    rng = np.random.default_rng(0)
    smooth, follows = rng.uniform(1.0, 2.0, (10, 10)), rng.uniform(1.0, 2.0, (10, 10))
    smooth[3, 4], smooth[7, 7] = 1600.0, 900.0  # 40 µm and 30 µm off, squared
    common = np.ones((10, 10), bool)
    out = _disputed({0: smooth, 1: follows}, common)
    assert sorted(map(tuple, np.argwhere(out).tolist())) == [(3, 4), (7, 7)]
    assert not _disputed({0: smooth[:7, :7], 1: follows[:7, :7]}, common[:7, :7]).any()


def _fisheye_plate(repetitions: int, seed: int = 4):
    """A 120° equidistant fisheye on a 17 × 25 camera plate."""
    from app.numerics.simulate import camera_plate

    plate = camera_plate(17, 25)
    device = Fisheye(plate, 120.0)
    sim = simulate_plate(plate, device, repetitions=repetitions, noise_um=1.0, seed=seed)
    return plate, device, sim


def test_auto_takes_the_exact_inverse_where_the_fitted_one_is_worse() -> None:
    plate, device, sim = _fisheye_plate(5)
    result = fit(sim.measurement, FitParams(method="auto", outliers="keep"))
    table = result.report["selection"]
    assert table["best"]["label"].startswith("radial 4")
    choice = table["inverse"]
    assert choice["mode"] == "exact" and table["best"]["params"]["inverse"] == "exact"
    assert choice["fitted_s_R"] > 3 * choice["exact_s_R"]
    assert result.params.inverse == "exact" and result.model.inverse_mode == "exact"
    # the headline inverse figure is the exact inverse's held-out one
    assert result.report["heldout"]["inverse"]["s_R"] == pytest.approx(choice["exact_s_R"])
    xy = points_on_plate(plate, 20_000, seed=1)
    uv = device.distort(xy)
    exact = np.hypot(*(result.model.inverse(xy).points - uv).T) / 250.0 * 1e3  # µm
    fitted = np.hypot(*(result.model.inverse(xy, exact=False).points - uv).T) / 250.0 * 1e3
    assert np.sqrt(np.mean(exact**2)) < 0.6 < 3.0 < np.sqrt(np.mean(fitted**2))


def test_auto_keeps_the_fitted_inverse_where_it_is_as_good(bump_device) -> None:
    """A film scanner's polynomial inverse is as good as the exact one: the faster stays;
    a profile that fixes the exact inverse leaves nothing to choose."""
    result = fit(bump_device.measurement, FitParams(method="auto"))
    assert result.report["selection"]["inverse"]["mode"] == "fit"
    assert result.params.inverse == "fit"
    fixed = fit(bump_device.measurement, FitParams(method="auto", inverse="exact"))
    assert fixed.report["selection"]["inverse"] is None
    assert fixed.params.inverse == "exact"


def test_the_exact_inverses_held_out_residuals_are_the_refitted_folds() -> None:
    """Linearised from the forward's held-out residuals, against each fold refitted and
    its own exact inverse solved at the held-out node (a lens model, leave-one-out)."""
    from app.numerics.crossval import cross_validate, fold_ids
    from app.numerics.lattice import NodeData
    from app.numerics.simulate import camera_plate

    plate = camera_plate(5, 7)
    device = SimulatedDevice.camera_lens("brown-wide", plate)
    data = NodeData.of_measurement(simulate_plate(plate, device, noise_um=1.0, seed=2).measurement)
    params = FitParams(method="radial", inverse="exact")
    got = cross_validate(data, params).inverse
    U, X, _, rows, cols = data.flat()
    folds = fold_ids(rows.size)
    expected = np.empty_like(got)
    for f in range(int(folds.max()) + 1):
        out = folds == f
        model = fit_model(data.without(rows[out], cols[out]), params)
        expected[out] = U[out] - model.inverse(X[out]).points
    # the fold fits differ a little from the full one (its slope, its linearised folds)
    assert_allclose(got, expected, rtol=0.05, atol=2e-3 * np.abs(expected).max())
