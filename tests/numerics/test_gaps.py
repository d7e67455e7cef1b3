"""What a calibration's global part carries at the plate's missing nodes (gaps.py), and
how the selection and the uncertainty use it."""

from types import SimpleNamespace

import numpy as np
from numpy.testing import assert_allclose

from app.numerics import uncertainty as unc
from app.numerics.fit import fit
from app.numerics.gaps import missing_node_leverage, missing_node_noise
from app.numerics.lattice import NodeData
from app.numerics.models.radial import RadialMap, fit_radial_map
from app.numerics.params import FitParams
from app.numerics.plate import Plate
from app.numerics.selection import _best, selection_table
from app.numerics.simulate import SimulatedDevice, camera_plate, simulate_plate

from .conftest import points_on_plate


def _worn(rows: int = 17, cols: int = 17, seed: int = 0, **kw: object) -> NodeData:
    plate = Plate(rows, cols, 10.0, 10.0)
    sim = simulate_plate(
        plate, SimulatedDevice.film_scanner(plate), seed=seed, missing_corner=True, **kw
    )
    return NodeData.of_measurement(sim.measurement)


def _monomial_leverage(X: np.ndarray, at: np.ndarray, degree: int) -> np.ndarray:
    """φᵀ(ΦᵀΦ)⁻¹φ in plain monomials of centred, scaled coordinates (another basis of
    the same space: the leverage does not depend on it)."""
    c, s = X.mean(axis=0), np.abs(X - X.mean(axis=0)).max(axis=0)

    def design(p: np.ndarray) -> np.ndarray:
        u, v = ((p - c) / s).T
        return np.stack(
            [u**i * v**j for i in range(degree + 1) for j in range(degree + 1 - i)], axis=1
        )

    return np.einsum("ij,jk,ik->i", design(at), np.linalg.pinv(design(X).T @ design(X)), design(at))


def test_a_polynomials_leverage_at_the_missing_nodes_is_its_hat_there() -> None:
    data = _worn(missing_fraction=0.05)
    _, X, _, _, _ = data.flat()
    gaps = data.lattice.nodes()[~data.valid]
    for degree in (1, 3, 5):
        at_gaps, mean = missing_node_leverage(data, FitParams(method="poly", degree=degree))
        want = _monomial_leverage(X, gaps, degree)
        assert_allclose(at_gaps, np.stack([want, want], axis=1), rtol=1e-8)
        n_terms = (degree + 1) * (degree + 2) // 2
        assert_allclose(mean, n_terms / X.shape[0], rtol=1e-12)  # trace of the hat / n
    # poly 5 at the missing corner node: many times what it carries at a measured node
    at_gaps, mean = missing_node_leverage(data, FitParams(method="poly", degree=5))
    assert at_gaps.max() > 50 * mean[0]


def test_a_complete_plate_and_interp_add_nothing() -> None:
    plate = Plate(9, 9, 10.0, 10.0)
    full = NodeData.of_measurement(
        simulate_plate(plate, SimulatedDevice.film_scanner(plate)).measurement
    )
    assert missing_node_noise(full, FitParams(method="poly", degree=5), np.ones(2)) == 0.0
    worn = _worn(9, 9)
    assert missing_node_noise(worn, FitParams(method="interp"), np.ones(2)) == 0.0
    # the term is the excess over the measured nodes' mean, averaged over the lattice
    at_gaps, mean = missing_node_leverage(worn, FitParams(method="poly", degree=3))
    want = float(np.sum(np.maximum(0.0, at_gaps - mean) * [1.0, 4.0]) / 81)
    got = missing_node_noise(worn, FitParams(method="poly", degree=3), np.array([1.0, 4.0]))
    assert_allclose(got, want, rtol=1e-12)


def test_the_radial_design_anywhere_is_the_fits_jacobian_and_its_next_term() -> None:
    plate = camera_plate(9, 13)
    sim = simulate_plate(plate, SimulatedDevice.camera_lens("brown-barrel", plate), seed=1)
    U, X, w, _, _ = NodeData.of_measurement(sim.measurement).flat()
    fit = fit_radial_map(U, X, w, 3, True)
    assert_allclose(fit.design_at(U) * fit.sqrt_weights[:, None], fit.jacobian, atol=1e-12)
    # the extra column: the derivative in a fourth radial coefficient, zero in the fit
    m, eps = fit.map, 1e-7
    bumped = RadialMap(m.center, m.scale, (*m.radial, eps), m.tangential, m.affine)
    pts = points_on_plate(plate, 50, seed=2) * 250.0
    numeric = (bumped(pts) - m(pts)) / eps / fit.output_scale
    column = fit.design_at(pts, extra_terms=1)[:, -1]
    assert_allclose(column, np.concatenate([numeric[:, 0], numeric[:, 1]]), rtol=1e-5, atol=1e-9)


def test_the_selection_adds_the_missing_nodes_term_to_the_tie() -> None:
    """Two candidates whose held-out node errors tie: the one whose global part carries
    more noise at the missing nodes than the paired difference's standard error is
    neither the best nor tied."""
    rng = np.random.default_rng(0)
    base = rng.chisquare(2, 300)
    sq = [base, base + rng.normal(0.0, 0.2, 300)]  # tied: within their standard error
    rows = [
        {"cv": {"forward": {"s_R": float(np.sqrt(s.mean())), "n_not_converged": 0}}} for s in sq
    ]
    cvs = [SimpleNamespace(squared_forward=s) for s in sq]
    first = min(range(2), key=lambda i: sq[i].mean())
    assert _best(rows, cvs, lambda tied: max(tied), [0.0, 0.0]) == 1  # type: ignore[arg-type]
    assert rows[0]["tied_with_best"] and rows[1]["tied_with_best"]
    penalised = [0.0, 0.0]
    penalised[1 - first] = 0.5  # the other candidate extrapolates into a missing corner
    assert _best(rows, cvs, lambda tied: max(tied), penalised) == first  # type: ignore[arg-type]
    assert rows[first]["tied_with_best"] and not rows[1 - first]["tied_with_best"]


def test_the_selection_table_reports_the_missing_nodes_term() -> None:
    plate = Plate(13, 13, 10.0, 10.0)
    sim = simulate_plate(plate, SimulatedDevice.film_scanner(plate), missing_corner=True)
    cands = [{"method": "poly", "degree": d} for d in (3, 5)] + [{"method": "interp"}]
    table = selection_table(sim.measurement, FitParams(method="auto"), cands)
    got = {r["label"]: r["missing_nodes"] for r in table["candidates"]}
    assert {g["nodes"] for g in got.values()} == {int(sim.missing.sum())}
    assert got["interp"]["noise_um"] == 0.0
    assert got["poly degree 5"]["noise_um"] > got["poly degree 3"]["noise_um"] > 0.0
    full = simulate_plate(plate, SimulatedDevice.film_scanner(plate))
    table = selection_table(full.measurement, FitParams(method="auto"), cands)
    assert all("missing_nodes" not in r for r in table["candidates"])


def test_the_uncertainty_at_a_missing_corner_carries_the_extrapolation(monkeypatch) -> None:
    """poly 6 on a 17 × 17 scanner plate read once, its corner missing: over three
    noise draws the RMS of error / uncertainty in the corner is 0.81 (1.76 when a
    missing node took its neighbours' figures alone)."""
    plate = Plate(17, 17, 10.0, 10.0)
    device = SimulatedDevice.film_scanner(plate)
    xy = points_on_plate(plate, 40_000, seed=3)
    _, x1, _, y1 = plate.extent
    corner = (x1 - xy[:, 0]) + (y1 - xy[:, 1]) < 30.0
    sims = [
        simulate_plate(plate, device, repetitions=1, noise_um=1.0, seed=s, missing_corner=True)
        for s in range(3)
    ]

    def corner_ratio() -> float:
        z2 = []
        for sim in sims:
            model = fit(sim.measurement, FitParams(method="poly", degree=6)).model
            res = model.forward(device.distort(xy), uncertainty=True)
            z2.append(np.mean(((res.points - xy) / res.uncertainty)[corner] ** 2))
        return float(np.sqrt(np.mean(z2)))

    assert 0.6 <= corner_ratio() <= 1.2
    monkeypatch.setattr(
        unc, "missing_node_leverage", lambda d, p: (np.zeros(((~d.valid).sum(), 2)), np.zeros(2))
    )
    assert corner_ratio() > 1.4
