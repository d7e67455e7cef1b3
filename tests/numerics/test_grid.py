"""Grid interpolation: exact node reproduction, exact cell inversion, holes, domain, folds."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from app.numerics.lattice import NodeData
from app.numerics.models import fit_grid
from app.numerics.plate import Measurement, Plate

from .conftest import node_data, points_on_plate


def test_inverse_reproduces_the_measured_nodes(scanner) -> None:
    data = node_data(scanner)
    model = fit_grid(data)
    ideal = scanner.plate.ideal_nodes()
    res = model.inverse(ideal.reshape(-1, 2))
    assert_allclose(
        res.points.reshape(ideal.shape)[data.valid], data.measured[data.valid], rtol=1e-15, atol=0
    )
    assert not res.out_of_domain.any()


def test_inverse_is_bilinear_inside_a_cell(clean_scanner) -> None:
    model = fit_grid(node_data(clean_scanner))
    plate = clean_scanner.plate
    x0, _, y0, _ = plate.extent
    s, t = 0.3, 0.8
    i, j = 4, 6
    p = np.array([[x0 + (j + s) * plate.step_x, y0 + (i + t) * plate.step_y]])
    T = model.table
    expected = (
        (1 - s) * (1 - t) * T[i, j]
        + s * (1 - t) * T[i, j + 1]
        + (1 - s) * t * T[i + 1, j]
        + s * t * T[i + 1, j + 1]
    )
    assert_allclose(model.inverse(p).points[0], expected, rtol=1e-14)


def test_forward_inverts_the_inverse_inside_the_table(scanner) -> None:
    model = fit_grid(node_data(scanner))
    plate = scanner.plate
    inside = points_on_plate(plate, 20_000, seed=4)
    ideal = plate.ideal_nodes().reshape(-1, 2)  # corners of every cell
    x0, x1, y0, y1 = plate.extent
    edges = np.array(
        [
            [x0, 0.0],
            [x1, 0.0],
            [0.0, y0],
            [0.0, y1],
            [x0, y0],
            [x1, y1],
            [x0 + plate.step_x * 0.5, y0],
            [x1, y1 - plate.step_y * 2.5],
        ]
    )
    xy = np.concatenate([inside, ideal, edges])
    uv = model.inverse(xy).points
    back = model.forward(uv)
    span = max(x1 - x0, y1 - y0)
    assert_allclose(back.points, xy, rtol=0, atol=1e-12 * span)
    assert not back.out_of_domain.any()
    assert not back.not_converged.any()


def test_forward_of_the_measured_nodes_is_the_plate(clean_scanner) -> None:
    data = node_data(clean_scanner)
    model = fit_grid(data)
    res = model.forward(data.measured.reshape(-1, 2))
    assert_allclose(res.points, clean_scanner.plate.ideal_nodes().reshape(-1, 2), atol=1e-11)


def _cubic_fit(x: np.ndarray, u: np.ndarray, at: np.ndarray) -> np.ndarray:
    """An independent least-squares cubic in raw monomials of centred, scaled inputs."""
    c, s = x.mean(axis=0), np.abs(x - x.mean(axis=0)).max(axis=0)

    def design(p: np.ndarray) -> np.ndarray:
        a, b = ((p - c) / s).T
        return np.stack([a**i * b**j for i in range(4) for j in range(4 - i)], axis=1)

    coef, *_ = np.linalg.lstsq(design(x), u, rcond=None)
    return design(at) @ coef


def test_missing_nodes_are_filled_by_a_polynomial_and_its_residuals_and_flagged(
    clean_scanner,
) -> None:
    plate = clean_scanner.plate
    samples = np.array(clean_scanner.measurement.samples)
    samples[:, 3, 4] = np.nan
    samples[:, 0, 0] = np.nan
    data = NodeData.of_measurement(Measurement(plate, samples))
    model = fit_grid(data)
    assert model.filled[3, 4] and model.filled[0, 0] and model.filled.sum() == 2
    # The cubic (inverse, plate → device) plus the residuals of the measured neighbours
    # carried in: at an interior hole the mean of its four, at a corner of its two.
    ideal = plate.ideal_nodes()
    valid = data.valid
    trend = _cubic_fit(ideal[valid], data.measured[valid], ideal.reshape(-1, 2)).reshape(
        ideal.shape
    )
    res = data.measured - trend
    interior = trend[3, 4] + (res[2, 4] + res[4, 4] + res[3, 3] + res[3, 5]) / 4
    corner = trend[0, 0] + (res[0, 1] + res[1, 0]) / 2
    assert_allclose(model.table[3, 4], interior, rtol=0, atol=1e-7)
    assert_allclose(model.table[0, 0], corner, rtol=0, atol=1e-7)
    # The film scanner's ripple is carried in: closer to the truth than the cubic alone.
    truth = clean_scanner.true_uv
    assert np.abs(model.table[3, 4] - truth[3, 4]).max() < np.abs(trend[3, 4] - truth[3, 4]).max()
    assert np.isfinite(model.table).all()


#: A map bent along x only: u = 1000 x + c x² counts, v = 1000 y; bilinear cells of
#: step h miss c h² s (1 − s) of u, mean square c² h⁴ / 30 over every cell.
BEND = 0.5


def _bent_plate(reps: int = 1) -> Measurement:
    plate = Plate(7, 9, 10.0, 10.0)
    x, y = np.moveaxis(plate.ideal_nodes(), -1, 0)
    uv = np.stack([1000.0 * x + BEND * x**2, 1000.0 * y], axis=-1)
    return Measurement(plate, np.broadcast_to(uv, (reps, *uv.shape)).copy())


def test_the_error_between_the_nodes_is_the_curvature_the_cells_cut() -> None:
    model = fit_grid(NodeData.of_measurement(_bent_plate()))
    cells = BEND**2 * 10.0**4 / 30.0
    inverse = model.between_node_error2("inverse")
    assert_allclose(inverse[..., 0], cells, rtol=1e-9)
    assert_allclose(inverse[..., 1], 0.0, atol=1e-9 * cells)
    # Forward, in plate mm²: through the slope dx/du = 1 / (1000 + 2 c x) at each node
    # (the locator's, a cubic fit of x(u): 1.6e-4 off at the edges).
    x = model.lattice.nodes()[..., 0]
    assert_allclose(
        model.between_node_error2("forward")[..., 0], cells / (1000 + 2 * BEND * x) ** 2, rtol=1e-3
    )


def test_a_held_out_node_carries_the_error_of_the_cells() -> None:
    """Leave-one-out of interp fills the held-out node from the cubic and its neighbours'
    residuals — exact on this quadratic map — but the cells between the present nodes
    cut its curvature: the held-out residual carries that error (a smooth 17 × 17 plate
    read once had interp held out as low as poly 3, 1.38 µm, with 0.91 µm true error
    against poly 3's 0.33, and auto picked it)."""
    from app.numerics.crossval import cross_validate
    from app.numerics.params import FitParams

    cv = cross_validate(NodeData.of_measurement(_bent_plate()), FitParams(method="interp"))
    assert_allclose(np.abs(cv.inverse[:, 0]), np.sqrt(BEND**2 * 10.0**4 / 30.0), rtol=1e-6)
    assert_allclose(cv.inverse[:, 1], 0.0, atol=1e-6)


def test_interp_held_out_is_honest_on_a_curved_map() -> None:
    """On a barrel lens the held-out figure of interp is near its true error between the
    nodes (it was a third of it: the hole-filling cubic's, 1.43 against 4.76 µm)."""
    from app.numerics.crossval import cross_validate
    from app.numerics.params import FitParams
    from app.numerics.simulate import SimulatedDevice, camera_plate, simulate_plate

    plate = camera_plate(9, 13)
    device = SimulatedDevice.camera_lens("poly3-barrel", plate)
    sim = simulate_plate(plate, device, repetitions=1, noise_um=1.0, seed=3)
    data = NodeData.of_measurement(sim.measurement)
    cv = cross_validate(data, FitParams(method="interp"))
    held_out = float(np.sqrt(np.mean(np.sum(cv.forward**2, axis=1))))
    xy = points_on_plate(plate, 20_000, seed=0)
    err = (fit_grid(data).forward(device.distort(xy)).points - xy) * 1e3
    true = float(np.sqrt(np.mean(np.sum(err**2, axis=1))))
    assert 0.9 * true < held_out < 1.5 * true  # measured 5.21 against 4.57 µm


def test_points_outside_are_extrapolated_and_flagged(scanner) -> None:
    model = fit_grid(node_data(scanner))
    _, x1, y0, _ = scanner.plate.extent
    xy = np.array([[x1 + 3.0, 0.0], [0.0, y0 - 1.0], [0.0, 0.0]])
    inv = model.inverse(xy)
    assert inv.out_of_domain.tolist() == [True, True, False]
    fwd = model.forward(inv.points)
    assert fwd.out_of_domain.tolist() == [True, True, False]
    # Linear extrapolation from the edge cell is inverted consistently.
    assert_allclose(fwd.points, xy, atol=1e-9)


@pytest.mark.parametrize("policy", ["nan", "error"])
def test_extrapolation_policies(scanner, policy: str) -> None:
    from app.numerics.errors import OutOfDomainError

    model = fit_grid(node_data(scanner))
    x1 = scanner.plate.extent[1]
    xy = np.array([[0.0, 0.0], [x1 + 5.0, 0.0], [x1 + 6.0, 1.0]])
    if policy == "nan":
        res = model.inverse(xy, extrapolation="nan")
        assert np.isnan(res.points[1:]).all() and np.isfinite(res.points[0]).all()
    else:
        with pytest.raises(OutOfDomainError) as err:
            model.inverse(xy, extrapolation="error")
        assert err.value.message == (
            "2 of 3 points lie outside the calibrated domain (first indices: 1, 2)"
        )


def test_a_folded_cell_is_flagged() -> None:
    plate = Plate(4, 4, 1.0, 1.0)
    uv = plate.ideal_nodes().copy()
    uv[1, 1] = uv[2, 2] + [0.3, 0.3]  # node (1, 1) pushed past its diagonal neighbour
    model = fit_grid(NodeData.of_measurement(Measurement(plate, uv[None])))
    assert model.n_folded_cells >= 1
    centre_of_folded = np.array([[-1.0, -1.0]])  # inside cell (0, 0), which folds
    res = model.forward(model.inverse(centre_of_folded).points)
    assert res.not_converged[0]
    assert np.isnan(res.points[0]).all()
