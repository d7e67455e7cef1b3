"""The radial lens model, the smoothing-spline residual and cross-validation (issue 7)."""

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.interpolate import RectBivariateSpline

from app.numerics.crossval import cross_validate, fold_ids
from app.numerics.errors import EstimationError, ParameterError
from app.numerics.fit import fit
from app.numerics.lattice import NodeData
from app.numerics.methods import fit_model
from app.numerics.models import fit_radial_map
from app.numerics.models.residual import GCV_LAMBDAS, GridSmoother, spline_table
from app.numerics.params import FitParams
from app.numerics.plate import Measurement, Plate
from app.numerics.serialize import dump_model, load_model
from app.numerics.simulate import SimulatedDevice, camera_plate, simulate_plate

from .conftest import points_on_plate, spline_residual_error

TRUE = {"center": (0.6, -0.4), "k": (-0.04, 0.006, -0.001), "p": (3e-4, -2e-4)}
HALF = float(np.hypot(18.0, 12.0))


def brown(xy: np.ndarray) -> np.ndarray:
    """An independent Brown–Conrady camera: plate mm → pixels of 5 µm, rotated 0.01 rad."""
    d = (xy - TRUE["center"]) / HALF
    r2 = np.sum(d**2, axis=1)
    k1, k2, k3 = TRUE["k"]
    p1, p2 = TRUE["p"]
    f = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    gx = d[:, 0] * f + 2 * p1 * d[:, 0] * d[:, 1] + p2 * (r2 + 2 * d[:, 0] ** 2)
    gy = d[:, 1] * f + p1 * (r2 + 2 * d[:, 1] ** 2) + 2 * p2 * d[:, 0] * d[:, 1]
    g = np.stack([gx, gy], axis=1) * HALF + TRUE["center"]
    c, s = np.cos(0.01), np.sin(0.01)
    return g @ np.array([[c, -s], [s, c]]).T / 0.005 + [3000.0, 2000.0]


def lens_data(rows: int, cols: int, noise_px: float = 0.0, seed: int = 0) -> NodeData:
    plate = camera_plate(rows, cols)
    ideal = plate.ideal_nodes()
    uv = brown(ideal.reshape(-1, 2)).reshape(ideal.shape)
    uv = uv + np.random.default_rng(seed).normal(0.0, noise_px, uv.shape)
    return NodeData.of_measurement(Measurement(plate, uv[None]))


def test_the_inverse_map_recovers_the_physical_model() -> None:
    """Plate → device is exactly a Brown–Conrady map with an affine part: on noise-free
    nodes the fitted inverse reproduces it between nodes and finds its centre."""
    data = lens_data(9, 13)
    U, X, w, _, _ = data.flat()
    fit = fit_radial_map(X, U, w, 3, True, what="radial inverse")
    xy = points_on_plate(camera_plate(9, 13), 5000, seed=1)
    assert_allclose(fit.map(xy), brown(xy), atol=1e-6)  # pixels
    assert_allclose(fit.map.center, TRUE["center"], atol=1e-6)
    assert fit.diagnostics["rank"] == fit.diagnostics["n_params"] == 13
    for name, value in zip(("k1", "k2", "k3", "p1", "p2"), (*TRUE["k"], *TRUE["p"]), strict=True):
        assert fit.parameters[name]["value"] == pytest.approx(value, abs=1e-9)


def test_forward_exact_inverse_round_trip_and_export() -> None:
    data = lens_data(9, 13, noise_px=0.2)
    model = fit_model(data, FitParams(method="radial"))
    xy = points_on_plate(camera_plate(9, 13), 5000, seed=2)
    u = model.inverse(xy, exact=True)
    assert not u.not_converged.any()
    assert_allclose(model.forward(u.points).points, xy, atol=1e-9)
    # forward undistorts the physical camera to well below the 1 µm noise of the nodes
    err = np.hypot(*(model.forward(brown(xy)).points - xy).T) * 1e3
    assert np.sqrt(np.mean(err**2)) < 0.5 and err.max() < 2.0  # µm
    again = load_model(dump_model(model))
    assert np.array_equal(again.forward(brown(xy)).points, model.forward(brown(xy)).points)
    # the scalar path rounds like the kernel
    x, y, inside = model.forward_point(*brown(xy[:1])[0])
    assert (x, y) == tuple(model.forward(brown(xy[:1])).points[0]) and inside


def test_standard_errors_match_the_scatter_of_repeated_fits() -> None:
    k1 = []
    se = []
    for seed in range(40):
        U, X, w, _, _ = lens_data(9, 13, noise_px=0.4, seed=seed).flat()
        fit = fit_radial_map(X, U, w, 3, True, what=f"radial mc {seed}")
        k1.append(fit.parameters["k1"]["value"])
        se.append(fit.parameters["k1"]["stderr"])
    assert np.std(k1, ddof=1) == pytest.approx(np.mean(se), rel=0.35)


def test_refusals_name_the_numbers() -> None:
    U, X, w, _, _ = lens_data(3, 4).flat()
    with pytest.raises(EstimationError) as err:
        fit_radial_map(U, X, w, 3, True, what="radial forward")
    assert err.value.message == (
        "radial forward: fewer usable nodes (12) than parameters (13) of a radial model "
        "with 3 radial terms and tangential terms"
    )
    with pytest.raises(ParameterError) as perr:
        fit_radial_map(U, X, w, 5, True)
    assert perr.value.message == "radial_terms must be between 1 and 4, got 5"
    # an affine device has no distortion centre to find
    plate = Plate(9, 9, 10.0, 10.0)
    m = Measurement(plate, (plate.ideal_nodes() * 1000.0 + [7.0, -3.0])[None])
    U, X, w, _, _ = NodeData.of_measurement(m).flat()
    with pytest.raises(EstimationError) as cerr:
        fit_radial_map(U, X, w, 2, True, what="radial forward")
    assert cerr.value.message.startswith("radial forward: ")
    assert (
        ("outside the measured area" in cerr.value.message)
        or ("did not converge" in cerr.value.message)
        or ("determine only" in cerr.value.message)
    )


@pytest.mark.parametrize("value", [0, 5, "3", True])
def test_bad_radial_terms_are_refused(value) -> None:
    with pytest.raises(ParameterError) as err:
        FitParams(method="radial", radial_terms=value)
    assert err.value.field == "radial_terms"


def test_spline_residual_needs_every_node() -> None:
    with pytest.raises(ParameterError) as err:
        FitParams(method="combined", residual_interpolant="spline", residual_step=2)
    assert err.value.message == (
        "residual_step must be 1 with residual_interpolant 'spline' (the spline takes every "
        "node and chooses its own smoothing), got 2"
    )


def test_the_spline_is_the_bicubic_of_the_smoothed_values() -> None:
    plate = Plate(7, 9, 10.0, 10.0)
    data = NodeData.of_measurement(simulate_plate(plate, seed=1).measurement)
    rng = np.random.default_rng(0)
    residuals = rng.normal(0.0, 1e-3, (7, 9, 2))
    table = spline_table(data.lattice, np.ones((7, 9), bool), residuals)
    smoother = GridSmoother(7, 9)
    xy = points_on_plate(plate, 500, seed=4)
    out = np.zeros_like(xy)
    table.add_to(data.lattice, xy, out)
    fi = (xy[:, 1] - data.lattice.y0) / data.lattice.step_y
    fj = (xy[:, 0] - data.lattice.x0) / data.lattice.step_x
    for o, name in enumerate(("x", "y")):
        z = smoother._solve(
            residuals[..., o], np.ones((7, 9), bool), table.smoothing[name]["lambda"]
        )
        ref = RectBivariateSpline(np.arange(7.0), np.arange(9.0), z, kx=3, ky=3, s=0)
        assert_allclose(out[:, o], ref.ev(fi, fj), atol=1e-15)


@pytest.mark.parametrize("shape", [(3, 7), (2, 6), (6, 3), (4, 4)])
def test_the_spline_of_a_thin_lattice_has_each_axis_own_degree(shape) -> None:
    """Fewer than four nodes along one axis: the interpolant is of degree n − 1 along
    that axis and cubic along the other (FITPACK's own interpolant; the table was
    built with the two degrees swapped and FITPACK refused: auto on a 3-row plate
    failed with its raw error)."""
    rows, cols = shape
    plate = Plate(rows, cols, 10.0, 10.0)
    sim = simulate_plate(plate, seed=1)
    data = NodeData.of_measurement(sim.measurement)
    residuals = np.random.default_rng(0).normal(0.0, 1e-3, (rows, cols, 2))
    table = spline_table(data.lattice, np.ones(shape, bool), residuals)
    xy = points_on_plate(plate, 500, seed=4)
    out = np.zeros_like(xy)
    table.add_to(data.lattice, xy, out)
    fi = (xy[:, 1] - data.lattice.y0) / data.lattice.step_y
    fj = (xy[:, 0] - data.lattice.x0) / data.lattice.step_x
    smoother = GridSmoother(rows, cols)
    for o, name in enumerate(("x", "y")):
        z = smoother._solve(
            residuals[..., o], np.ones(shape, bool), table.smoothing[name]["lambda"]
        )
        ref = RectBivariateSpline(
            np.arange(float(rows)),
            np.arange(float(cols)),
            z,
            kx=min(3, rows - 1),
            ky=min(3, cols - 1),
            s=0,
        )
        assert_allclose(out[:, o], ref.ev(fi, fj), atol=1e-15)
    spline = fit(
        sim.measurement, FitParams(method="combined", degree=1, residual_interpolant="spline")
    )
    assert spline.model.interpolant == "spline"
    # auto's spline candidates fail only where their base cannot be fitted
    result = fit(sim.measurement, FitParams(method="auto"))
    assert result.report["selection"]["best"] is not None
    errors = [
        r["error"]
        for r in result.report["selection"]["candidates"]
        if r["params"].get("residual_interpolant") == "spline" and r["error"] is not None
    ]
    assert all(e.startswith(("combined forward ", "combined inverse ")) for e in errors), errors


def test_gcv_smooths_noise_away_and_keeps_a_signal() -> None:
    rng = np.random.default_rng(3)
    i, j = np.meshgrid(np.arange(25), np.arange(31), indexing="ij")
    valid = np.ones((25, 31), bool)
    smoother = GridSmoother(25, 31)
    _, noise_only = smoother.smooth(rng.normal(0, 1.0, (25, 31)), valid)
    signal = 3.0 * np.sin(i / 3.0) * np.cos(j / 4.0)
    z, with_signal = smoother.smooth(signal + rng.normal(0, 0.1, (25, 31)), valid)
    assert noise_only["edf"] < 10  # nearly the bilinear null space
    assert with_signal["edf"] > 100
    assert np.sqrt(np.mean((z - signal) ** 2)) < 0.07  # below the 0.1 noise


def test_a_known_noise_chooses_lambda_by_the_unbiased_risk() -> None:
    """With σ² known, λ minimises RSS/n − σ² + 2σ² tr H/n, computed here with the
    smoother as an explicit matrix (I + λP)⁻¹."""
    rng = np.random.default_rng(8)
    i, j = np.meshgrid(np.arange(9), np.arange(11), indexing="ij")
    y = 2.0 * np.sin(2.0 * np.pi * (0.9 * i + 0.35 * j) / 2.6) + rng.normal(0, 0.5, (9, 11))
    valid = np.ones((9, 11), bool)
    smoother = GridSmoother(9, 11)
    z, info = smoother.smooth(y, valid, noise_var=0.25)
    P = np.kron(smoother.Py, np.eye(11)) + np.kron(np.eye(9), smoother.Px)
    risks = []
    for lam in GCV_LAMBDAS:
        H = np.linalg.inv(np.eye(99) + lam * P)
        rss = float(np.sum((y.ravel() - H @ y.ravel()) ** 2))
        risks.append(rss / 99 - 0.25 + 2 * 0.25 * np.trace(H) / 99)
    k = int(np.argmin(risks))
    assert info["rule"] == "risk" and info["lambda"] == GCV_LAMBDAS[k]
    assert_allclose(info["risk"], risks[k], rtol=1e-9)
    H = np.linalg.inv(np.eye(99) + GCV_LAMBDAS[k] * P)
    assert_allclose(z.ravel(), H @ y.ravel(), atol=1e-9)
    assert smoother.smooth(y, valid)[1]["rule"] == "gcv"  # without the noise


def test_repetitions_give_the_noise_of_the_node_means() -> None:
    plate = Plate(6, 7, 10.0, 10.0)
    sim = simulate_plate(plate, repetitions=4, noise_um=1.0, seed=2)
    samples = np.array(sim.measurement.samples)
    samples[1:, 2, 3] = np.nan  # read once: no scatter of its own
    samples[:, 0, 0] = np.nan  # never read
    data = NodeData.of_measurement(Measurement(plate, samples))
    keep = np.isfinite(samples).all(axis=-1).sum(axis=0) >= 2
    expected = [np.mean(np.var(samples[:, keep, o], axis=0, ddof=1) / 4.0) for o in range(2)]
    assert_allclose(data.noise, expected, rtol=1e-12)
    single = NodeData.of_measurement(Measurement(plate, samples[:1]))
    assert single.noise is None


def test_repeated_plates_keep_ripples_that_gcv_smooths_away(monkeypatch) -> None:
    """Film scanner on 9 × 9 nodes, ripples 2.5 and 3.5 steps long, read 5 times: the
    repetitions' noise picks the smoothing, and the residual map keeps the ripples."""
    plate = Plate(9, 9, 20.0, 20.0)
    device = SimulatedDevice.film_scanner(plate)
    sim = simulate_plate(plate, device, repetitions=5, noise_um=1.0, seed=14)
    data = NodeData.of_measurement(sim.measurement)
    with_noise, rule = spline_residual_error(plate, device, data)
    # Without the repetitions and without the spectrum's figure (which on 9 × 9 nodes
    # does not settle every output either way), GCV.
    monkeypatch.setattr(GridSmoother, "spectral_noise", lambda self, y, valid: None)
    without, gcv = spline_residual_error(
        plate, device, NodeData(data.lattice, data.measured, data.weights)
    )
    assert (rule, gcv) == ("risk", "gcv")
    assert with_noise < 0.6 * without  # measured 0.83 µm against 1.71 µm
    assert with_noise < 1.0


def test_missing_nodes_are_solved_exactly() -> None:
    rng = np.random.default_rng(5)
    y = rng.normal(0, 1.0, (8, 10))
    valid = rng.random((8, 10)) > 0.2
    smoother = GridSmoother(8, 10)
    z = smoother._solve(y, valid, 0.3)
    P = np.kron(smoother.Py, np.eye(10)) + np.kron(np.eye(8), smoother.Px)
    W = np.diag(valid.ravel().astype(float))
    direct = np.linalg.solve(W + 0.3 * P, W @ np.where(valid, y, 0.0).ravel())
    assert_allclose(z.ravel(), direct, atol=1e-9)


@pytest.mark.parametrize(
    "params",
    [
        {"method": "poly", "degree": 3},
        {"method": "poly", "degree": 5, "basis": "legendre"},
        {"method": "radial", "radial_terms": 2},
    ],
)
def test_closed_form_cross_validation_equals_refitting(params) -> None:
    """The poly's closed form is exact; the radial one agrees to first order."""
    plate = Plate(8, 9, 10.0, 10.0)
    if params["method"] == "radial":
        plate = camera_plate(8, 9)
        dev = SimulatedDevice.camera_lens("brown-barrel", plate)
    else:
        dev = SimulatedDevice.film_scanner(plate)
    data = NodeData.of_measurement(simulate_plate(plate, dev, seed=6).measurement)
    p = FitParams(**params)
    cv = cross_validate(data, p)
    U, X, _, rows, cols = data.flat()
    folds = fold_ids(U.shape[0])
    refit = np.empty_like(U)
    for f in range(int(folds.max()) + 1):
        idx = np.flatnonzero(folds == f)
        measured, weights = np.array(data.measured), np.array(data.weights)
        measured[rows[idx], cols[idx]] = np.nan
        weights[rows[idx], cols[idx]] = 0.0
        model = fit_model(NodeData(data.lattice, measured, weights), p)
        refit[idx] = (X[idx] - model.forward(U[idx]).points) * 1000.0
    tol = 1e-9 if params["method"] == "poly" else 0.02 * np.abs(refit).max()
    assert_allclose(cv.forward, refit, atol=tol)


def test_the_variance_factor_is_the_diagonal_of_the_squared_smoother() -> None:
    """diag(S Sᵀ) for S = (I + λP)⁻¹ as an explicit matrix; below diag S where it smooths."""
    smoother = GridSmoother(6, 8)
    P = np.kron(smoother.Py, np.eye(8)) + np.kron(np.eye(6), smoother.Px)
    for lam in (1e-3, 0.7, 40.0):
        S = np.linalg.inv(np.eye(48) + lam * P)
        got = smoother.variance_factor(lam).ravel()
        assert_allclose(got, np.diag(S @ S.T), rtol=1e-10)
        assert np.all(got <= np.diag(S) + 1e-15)


def _newton_reference(radial, targets, start, orient, tol, maxit):
    """Point-by-point Newton on the map's numpy Jacobian, the kernel's rule: a step is
    taken while det J keeps ``orient``, the point settles when both step components are
    within ``tol``, fails after ``maxit`` steps."""
    out = np.full_like(targets, np.nan)
    for n, (t, u) in enumerate(zip(targets, start, strict=True)):
        u = u.copy()
        for _ in range(maxit):
            jac = radial.jacobian(u[None])[0]
            with np.errstate(invalid="ignore"):  # a NaN start
                det = np.linalg.det(jac)
            if not det * orient > 0:
                break
            du = np.linalg.solve(jac, t - radial(u[None])[0])
            u = u + du
            if np.all(np.abs(du) <= tol):
                out[n] = u
                break
    return out


def test_the_newton_kernel_settles_each_point_as_one_at_a_time() -> None:
    """A block that needs two steps nearly everywhere (a fitted inverse's start), a few
    points from far away (more passes, stepped one by one), points beyond the lens's fold
    (det J changes sign: not solved) and a NaN start, against point-by-point Newton."""
    from app.numerics import kernel_calls
    from app.numerics.models.radial import RadialMap

    radial = RadialMap(
        (0.5, -0.3),
        20.0,
        (-0.12, 0.0, 0.0),
        None,
        np.array([[100.0, 50.0, 0.2], [80.0, -0.3, 50.0]]),
    )
    orient = radial.orientation()
    rng = np.random.default_rng(3)
    u = rng.uniform(-15.0, 15.0, (3000, 2))
    targets = radial(u)
    start = u + rng.normal(0.0, 1e-3, u.shape)  # the near start of a fitted inverse
    start[::97] = u[::97] + rng.normal(0.0, 3.0, (start[::97].shape[0], 2))  # far starts
    # Between the fold (radial slope 1 + 3 k1 r² = 0, r = 1.67 scales) and f = 0
    # (r = 2.89): det J < 0 there, so no step is taken.
    angle = rng.uniform(0.0, 2 * np.pi, 60)
    radius = 20.0 * rng.uniform(1.9, 2.7, 60)
    beyond = np.array(radial.center) + radius[:, None] * np.stack(
        [np.cos(angle), np.sin(angle)], axis=1
    )
    targets = np.concatenate([targets, radial(beyond)])
    start = np.concatenate([start, beyond + 0.5])
    start[5] = np.nan
    tol, maxit = 1e-9, 30
    got, bad = kernel_calls.radial_newton(
        targets, start, radial, orient=orient, tol=tol, maxit=maxit
    )
    expected = _newton_reference(radial, targets, start, orient, tol, maxit)
    assert_allclose(got, expected, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(bad, np.isnan(expected).any(axis=1))
    assert bad[5] and bad[-60:].all() and not bad[:3000][np.arange(3000) != 5].any()
