"""Combined method: stage-1 polynomial plus residual tables, fixed-point forward."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from app.numerics.lattice import NodeData
from app.numerics.models import coarse_indices, fit_combined, lsq_bilinear_spline
from app.numerics.plate import Measurement, Plate
from app.numerics.simulate import SimulatedDevice, camera_plate, simulate_plate

from .conftest import node_data, points_on_plate


def test_nodes_mode_with_step_1_reproduces_the_calibration_nodes(scanner) -> None:
    data = node_data(scanner)
    model = fit_combined(data, 3, "orthogonal", 1, "nodes")
    U, X, *_ = data.flat()
    res = model.forward(U)
    assert_allclose(res.points, X, rtol=0, atol=1e-11)
    assert not res.not_converged.any() and not res.out_of_domain.any()
    inv = model.inverse(X)
    assert_allclose(inv.points, U, rtol=0, atol=1e-8)


def test_forward_solves_the_fixed_point_equation() -> None:
    """x = P(u) + D(x) holds at the result, where a single step would leave microns."""
    plate = Plate(15, 15, 10.0, 10.0)
    sim = simulate_plate(plate, SimulatedDevice.camera(plate), noise_um=0.5, seed=4)
    data = node_data(sim)
    model = fit_combined(data, 1, "legendre", 1, "nodes")  # degree 1: large stage-1 residuals
    xy = points_on_plate(plate, 2000, seed=5, margin=1.0)
    uv = model.inverse(xy, exact=True).points
    x = model.forward(uv).points
    p = model.forward_base(uv)
    d = np.zeros_like(x)
    model.forward_table.add_to(model.lattice, x, d)
    assert_allclose(x, p + d, rtol=0, atol=1e-12)
    one_step = p.copy()
    model.forward_table.add_to(model.lattice, p, one_step)
    assert np.abs(one_step - x).max() > 1e-3  # > 1 µm: one step is not enough


@pytest.mark.parametrize("base", ["poly", "radial"])
def test_the_spline_forward_reads_its_table_at_the_base_image(base: str) -> None:
    """x = b + S(b), b = B(u), in one evaluation; the exact inverse solves b + S(b) = x to
    the fixed-point tolerance (Newton's step and the contraction bound), and the bound
    is above ‖S′‖ sampled densely by central differences."""
    plate = Plate(13, 17, 10.0, 10.0)
    sim = simulate_plate(plate, SimulatedDevice.film_scanner(plate), noise_um=0.5, seed=6)
    data = node_data(sim)
    model = fit_combined(data, 3, "legendre", 1, "lsq", base=base, interpolant="spline")
    assert model.forward_on_base and model.to_dict()["forward_table_at"] == "base"
    lat = model.lattice
    xy = points_on_plate(plate, 5000, seed=7)
    uv = model.inverse(xy, exact=True).points
    x = model.forward(uv).points
    b = model.forward_base(uv)
    s = np.zeros_like(b)
    model.forward_table.add_to(lat, b, s)
    assert_allclose(x, b + s, rtol=0, atol=1e-13)
    assert_allclose(x, xy, rtol=0, atol=1e-9)  # the round trip
    # b + S(b) = x for the inverse's b, within the fixed-point tolerance of the solution
    # the plain iteration b = x − S(b) reaches at its limit (the kernel stops by each
    # point's own contraction bound)
    ref = xy.copy()
    for _ in range(60):
        step = np.zeros_like(ref)
        model.forward_table.add_to(lat, ref, step)
        ref = xy - step
    assert model._lead  # a film scanner's µm map: a plain step before Newton's
    b_kernel, bad = model._base_image_of(np.ascontiguousarray(xy))
    assert not bad.any()
    assert np.abs(b_kernel - ref).max() <= model._fixed_point_tol
    assert np.abs(b + s - xy).max() <= model._fixed_point_tol + 1e-12
    nodes = lat.nodes().reshape(-1, 2)
    on_nodes = model.forward(model.inverse(nodes, exact=True).points).points
    assert_allclose(on_nodes, nodes, rtol=0, atol=1e-9)
    h = 1e-4
    grad = []
    for shift in ([h, 0.0], [0.0, h]):
        hi, lo = np.zeros_like(xy), np.zeros_like(xy)
        model.forward_table.add_to(lat, xy + shift, hi)
        model.forward_table.add_to(lat, xy - np.array(shift), lo)
        grad.append((hi - lo) / (2 * h))
    sampled = np.sqrt(sum(np.sum(g**2, axis=1) for g in grad)).max()
    assert sampled <= model._contraction < 50 * sampled


def test_the_base_image_table_puts_each_node_value_at_its_image() -> None:
    """residual.base_image_table: S(x_j − z_j) = z_j at every lattice node, to rounding."""
    from app.numerics.lattice import Lattice
    from app.numerics.models.residual import base_image_table

    lat = Lattice(6, 8, 10.0, 10.0, 0.0, 0.0)
    rng = np.random.default_rng(1)
    z = rng.normal(0.0, 3e-3, (6, 8, 2))  # µm-sized residuals, mm
    table = base_image_table(lat, z, {})
    sites = (lat.nodes() - z).reshape(-1, 2)
    at = np.zeros_like(sites)
    table.add_to(lat, sites, at)
    assert_allclose(at, z.reshape(-1, 2), rtol=0, atol=1e-13)
    plain = np.zeros_like(sites)
    table.add_to(lat, lat.nodes().reshape(-1, 2), plain)
    assert np.abs(plain - z.reshape(-1, 2)).max() > 1e-7  # not a table of the ideal nodes


def test_a_small_residual_map_is_inverted_by_the_newton_step_alone() -> None:
    """On a lens model with a spline residual (sub-micron residuals) the Newton step's
    a-priori bound already meets the tolerance in the exact inverse's fixed point
    b = x − S(b), and the curvature bound is above ‖S″‖ sampled by second differences."""
    plate = camera_plate(13, 19)
    device = SimulatedDevice.camera_lens("brown-barrel", plate)
    sim = simulate_plate(plate, device, noise_um=0.5, seed=3)
    model = fit_combined(
        node_data(sim), 3, "legendre", 1, "lsq", base="radial", interpolant="spline"
    )
    assert not model._lead  # Newton's step from x is accepted alone
    xy = points_on_plate(plate, 5000, seed=8)
    uv = model.inverse(xy, exact=True).points
    b = model.forward_base(uv)
    s = np.zeros_like(b)
    model.forward_table.add_to(model.lattice, b, s)
    assert np.abs(b + s - xy).max() <= model._fixed_point_tol + 1e-12
    h = 1e-3
    second = []
    for e in (np.array([h, 0.0]), np.array([0.0, h])):
        hi, mid, lo = (np.zeros_like(xy) for _ in range(3))
        for pts, out in ((xy + e, hi), (xy, mid), (xy - e, lo)):
            model.forward_table.add_to(model.lattice, pts, out)
        second.append((hi - 2 * mid + lo) / h**2)
    sampled = np.sqrt(sum(np.sum(g**2, axis=1) for g in second)).max()
    assert sampled <= model._curvature
    residual = np.abs(s).max()
    newton_bound = 0.5 * model._curvature * (2 * residual) ** 2
    assert newton_bound < model._fixed_point_tol  # so the step alone is accepted


@pytest.mark.parametrize("step", [1, 2])
def test_bilinear_patches_are_solved_within_the_tolerance_at_cell_edges(step: int) -> None:
    """A bilinear table's slope jumps at cell edges, where no curvature bound holds:
    points within ±3 µm of every edge still solve x = B(u) + T(x) to the tolerance
    (against the plain iteration run to its limit)."""
    plate = camera_plate(13, 19)
    device = SimulatedDevice.camera_lens("brown-barrel", plate)
    sim = simulate_plate(plate, device, noise_um=0.5, seed=3)
    model = fit_combined(node_data(sim), 3, "legendre", step, "lsq", base="radial")
    lat, tab = model.lattice, model._patches
    x0, x1, y0, y1 = lat.rect
    rng = np.random.default_rng(0)
    blocks = []
    for off in np.linspace(-3e-3, 3e-3, 61):
        for e in lat.x0 + tab.idx_x[1:-1] * lat.step_x:
            blocks.append(np.column_stack([np.full(50, e + off), rng.uniform(y0, y1, 50)]))
        for e in lat.y0 + tab.idx_y[1:-1] * lat.step_y:
            blocks.append(np.column_stack([rng.uniform(x0, x1, 50), np.full(50, e + off)]))
    xy = np.vstack(blocks)
    uv = model.inverse(xy, exact=True).points
    x = model.forward(uv).points
    b = model.forward_base(uv)
    ref = b.copy()
    for _ in range(60):
        d = np.zeros_like(ref)
        model.forward_table.add_to(lat, ref, d)
        ref = b + d
    assert np.abs(x - ref).max() <= model._fixed_point_tol


def test_inverse_is_polynomial_plus_table(scanner) -> None:
    model = fit_combined(node_data(scanner), 3, "chebyshev", 2, "lsq")
    xy = points_on_plate(scanner.plate, 100, seed=6)
    expected = model.inverse_base(xy)
    model.inverse_table.add_to(model.lattice, xy, expected)
    assert_allclose(model.inverse(xy).points, expected, rtol=1e-15)


def test_coarse_lattice_indices() -> None:
    assert coarse_indices(9, 2).tolist() == [0, 2, 4, 6, 8]
    assert coarse_indices(10, 3).tolist() == [0, 3, 6, 9]
    assert coarse_indices(11, 3).tolist() == [0, 3, 6, 9, 10]  # shorter last interval


def test_lsq_spline_reproduces_a_bilinear_function_and_averages_noise() -> None:
    plate = Plate(13, 13, 1.0, 1.0)
    rows, cols = np.mgrid[0:13, 0:13]
    rows, cols = rows.ravel(), cols.ravel()
    from app.numerics.lattice import Lattice

    lat = Lattice.of_plate(plate)
    f = np.stack([0.5 + 0.1 * cols - 0.2 * rows, 0.01 * cols * rows], axis=1)
    table, unsupported = lsq_bilinear_spline(lat, 3, rows, cols, f, np.ones(rows.size))
    idx = coarse_indices(13, 3)
    ci, cj = np.meshgrid(idx, idx, indexing="ij")
    expected = np.stack([0.5 + 0.1 * cj - 0.2 * ci, 0.01 * cj * ci], axis=-1)
    assert_allclose(table, expected, atol=1e-8)  # bilinear on each coarse cell: exact
    assert not unsupported.any()
    noisy = f + np.random.default_rng(0).normal(0, 0.1, f.shape)
    smooth, _ = lsq_bilinear_spline(lat, 3, rows, cols, noisy, np.ones(rows.size))
    assert np.abs(smooth - expected).std() < 0.07  # averages 9+ nodes per coarse node


def test_missing_coarse_node_in_nodes_mode_is_filled_and_flagged(scanner) -> None:
    samples = np.array(scanner.measurement.samples)
    samples[:, 4, 4] = np.nan
    data = NodeData.of_measurement(Measurement(scanner.plate, samples))
    model = fit_combined(data, 3, "orthogonal", 2, "nodes")
    assert model.forward_table.filled[2, 2]
    assert np.isfinite(model.forward_table.values).all()


@pytest.mark.parametrize("mode", ["nodes", "lsq"])
def test_combined_beats_its_own_stage_one(mode: str) -> None:
    plate = Plate(21, 21, 5.0, 5.0)
    sim = simulate_plate(plate, SimulatedDevice.with_ripple(plate), noise_um=0.3, seed=3)
    data = node_data(sim)
    model = fit_combined(data, 3, "orthogonal", 1, mode)
    U, X, *_ = data.flat()
    combined = np.abs(model.forward(U).points - X).max()
    stage1 = np.abs(model.forward_base(U) - X).max()
    assert combined < 0.2 * stage1


def test_a_spline_document_without_forward_table_at_is_read_on_the_ideal_lattice() -> None:
    """A spline model stored before the field existed: x = B(u) + T(x) by the fixed point
    (to its tolerance); a bilinear table read at the base image is refused by name."""
    from app.numerics.errors import ParameterError
    from app.numerics.models.combined import CombinedModel

    plate = Plate(9, 11, 10.0, 10.0)
    sim = simulate_plate(plate, SimulatedDevice.film_scanner(plate), noise_um=0.5, seed=2)
    model = fit_combined(node_data(sim), 3, "legendre", 1, "lsq", interpolant="spline")
    doc = model.to_dict()
    del doc["forward_table_at"]
    legacy = CombinedModel.from_dict(doc)
    assert not legacy.forward_on_base
    uv = model.inverse(points_on_plate(plate, 2000, seed=3), exact=True).points
    x = legacy.forward(uv).points
    t = np.zeros_like(x)
    legacy.forward_table.add_to(legacy.lattice, x, t)
    assert np.abs(x - (legacy.forward_base(uv) + t)).max() <= legacy._fixed_point_tol
    bilinear = fit_combined(node_data(sim), 3, "legendre", 1, "lsq").to_dict()
    with pytest.raises(ParameterError, match="forward_table_at 'base' needs a spline"):
        CombinedModel.from_dict({**bilinear, "forward_table_at": "base"})
