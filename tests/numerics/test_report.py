"""Accuracy figures against independent computations; drift between calibrations."""

import json

import numpy as np
from numpy.testing import assert_allclose

from app.numerics.fit import fit
from app.numerics.lattice import NodeData
from app.numerics.models import fit_polynomial
from app.numerics.params import FitParams
from app.numerics.plate import Measurement
from app.numerics.report import drift, figures, histogram, histograms

from .conftest import node_data


def test_figures_match_their_definitions() -> None:
    res = np.array([[3.0, 4.0], [0.0, 1.0], [-1.0, 0.0], [2.0, -2.0]])
    f = figures(res, np.array([0, 1, 2, 3]), np.array([5, 6, 7, 8]))
    r = np.array([5.0, 1.0, 1.0, np.sqrt(8.0)])
    assert_allclose(f["s_x"], np.sqrt((9 + 0 + 1 + 4) / 4))
    assert_allclose(f["s_y"], np.sqrt((16 + 1 + 0 + 4) / 4))
    assert_allclose(f["s_R"], np.sqrt(f["s_x"] ** 2 + f["s_y"] ** 2))
    assert f["R_max"] == 5.0 and f["R_max_at"] == [0, 5]
    assert_allclose(f["mean_R"], r.mean())
    assert_allclose(f["sigma_R"], r.std(ddof=1))
    assert f["n"] == 4


def test_histograms_count_every_node_once() -> None:
    rng = np.random.default_rng(0)
    res = rng.normal(0, 1, (100, 2))
    ideal = rng.uniform(-1, 1, (100, 2))
    h = histograms(res, ideal)
    assert sum(h["R"]["counts"]) == 100
    assert sum(h["x"]["counts"]) == 100 and sum(h["y"]["counts"]) == 100
    quads = h["R_quadrants"]
    assert sum(sum(q["counts"]) for q in quads.values()) == 100
    assert sum(quads["upper_right"]["counts"]) == int(((ideal[:, 0] > 0) & (ideal[:, 1] > 0)).sum())


def test_report_residuals_are_the_model_residuals(scanner) -> None:
    result = fit(scanner.measurement, FitParams(method="poly", degree=4))
    data = node_data(scanner)
    U, X, _, rows, cols = data.flat()
    expected = (X - result.model.forward(U).points) * 1000.0
    rep = result.report["forward"]
    got = np.array(
        [
            [rep["residuals"]["x"][i][j], rep["residuals"]["y"][i][j]]
            for i, j in zip(rows, cols, strict=True)
        ]
    )
    assert_allclose(got, expected, rtol=1e-15)
    missing = np.argwhere(~data.valid)
    i, j = missing[0]
    assert rep["residuals"]["r"][i][j] is None  # a missing node is null, never (0, 0)
    assert_allclose(rep["figures"]["s_R"], np.sqrt(np.mean(np.sum(expected**2, axis=1))))
    inv = result.report["inverse"]
    assert inv["unit"] == "device" and rep["unit"] == "um"
    assert result.summary["forward"]["s_R"] == rep["figures"]["s_R"]
    json.dumps(result.report, allow_nan=False)


def test_report_has_every_section(scanner) -> None:
    rep = fit(scanner.measurement, FitParams(method="combined", degree=3)).report
    for key in (
        "plate",
        "method",
        "params",
        "nodes",
        "forward",
        "inverse",
        "round_trip",
        "conditioning",
        "distortion",
        "heldout",
        "fit_time_ms",
        "warnings",
        "stability",
    ):
        assert key in rep, key
    assert rep["round_trip"]["inverse_forward"]["max"] < 1e-6
    # every valid node is held out once (10 folds on this plate)
    assert rep["heldout"]["forward"]["n"] == int(node_data(scanner).valid.sum())
    assert rep["heldout"]["scheme"].startswith("10-fold over the")
    assert rep["conditioning"]["forward"]["rank"] == 10
    assert rep["fit_time_ms"] > 0


def _kept(sim) -> np.ndarray:
    kept = np.zeros(sim.plate.shape, dtype=bool)
    kept[::2, ::2] = True
    return kept


def test_distortion_is_the_non_affine_part(clean_scanner) -> None:
    rep = fit(clean_scanner.measurement, FitParams(method="poly", degree=3)).report
    d = np.array(rep["distortion"]["x"], dtype=float)
    assert rep["distortion"]["unit"] == "um"
    # Pincushion: the corners move outwards along x relative to the affine fit, symmetric.
    assert np.sign(d[0, 0]) == -np.sign(d[0, -1])
    assert rep["distortion"]["max"] > 10.0


def test_drift_of_a_calibration_against_itself_is_zero(scanner) -> None:
    model = fit_polynomial(node_data(scanner), 4, "orthogonal")
    d = drift(model, model)
    assert d["rms_um"] == 0.0 and d["max_um"] == 0.0


def test_drift_measures_a_known_shift(scanner) -> None:
    a = fit_polynomial(node_data(scanner), 3, "orthogonal")
    samples = np.array(scanner.measurement.samples)
    samples[..., 0] -= 5.0  # the device now reports u 5 counts (5 µm) lower
    b = fit_polynomial(
        NodeData.of_measurement(Measurement(scanner.plate, samples)), 3, "orthogonal"
    )
    d = drift(a, b)
    # B maps the same device reading 5 µm further along x (scale ≈ 1 µm per count).
    assert_allclose(d["rms_um"], 5.0, rtol=0.02)
    assert_allclose(d["mean_um"][0], 5.0, rtol=0.02)
    assert abs(d["mean_um"][1]) < 0.1
    assert len(d["field"]["x"]) == scanner.plate.rows


def test_drift_compares_only_where_both_calibrations_are_valid(scanner) -> None:
    from app.numerics.plate import Plate
    from app.numerics.simulate import SimulatedDevice, simulate_plate

    big = fit_polynomial(node_data(scanner), 3, "orthogonal")  # 15 × 17 at 10 mm
    small_plate = Plate(7, 9, 10.0, 10.0)
    sim = simulate_plate(small_plate, SimulatedDevice.film_scanner(scanner.plate), seed=5)
    small = fit_polynomial(node_data(sim), 3, "orthogonal")
    d = drift(big, small)
    assert d["compared_nodes"] == 7 * 9  # the small plate's nodes only
    assert d["out_of_domain_nodes"] == 15 * 17 - 7 * 9
    assert d["field"]["x"][0][0] is None and d["field"]["x"][7][8] is not None
    assert d["max_um"] < 10.0  # no extrapolation in the figures


def test_histogram_counts_as_numpy_does() -> None:
    """The bincount histogram equals np.histogram's counts and edges, values on the edges
    included, and leaves out what lies outside the range."""
    rng = np.random.default_rng(0)
    for trial in range(300):
        bins = int(rng.integers(1, 26))
        v = rng.normal(size=int(rng.integers(0, 300))) * rng.uniform(1e-6, 10.0)
        lo, hi = (float(v.min()), float(v.max())) if v.size else (0.0, 1.0)
        if trial % 5 == 0:
            v = np.concatenate([v, np.linspace(lo, hi, bins + 1)])
        if trial % 7 == 0:
            lo, hi = lo / 2, hi / 2  # some values outside
        got = histogram(v, lo, hi, bins)
        counts, edges = np.histogram(v, bins=bins, range=(lo, hi) if hi > lo else (lo, lo + 1))
        assert got == {"edges": edges.tolist(), "counts": counts.tolist()}
