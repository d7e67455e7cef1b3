"""The radial model's projective output map (``perspective``): a camera sees a plate
tilted against its sensor through a homography, which an affine map cannot follow."""

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from app.numerics import kernel_calls
from app.numerics.errors import ParameterError
from app.numerics.fit import fit
from app.numerics.lattice import NodeData
from app.numerics.methods import fit_model
from app.numerics.models import fit_radial_map
from app.numerics.models.radial import RadialMap
from app.numerics.params import FitParams
from app.numerics.plate import Measurement
from app.numerics.serialize import dump_model, load_model
from app.numerics.simulate import camera_plate

from .conftest import points_on_plate
from .test_radial import _newton_reference, brown

#: A homography in the model's own form, written out independently: plate mm → pixels.
H_TRUE = {
    "center": (1.5, -0.8),
    "k": (-0.05, 0.004),
    "p": (2e-4, -3e-4),
    "A": np.array([[3000.0, 4800.0, 30.0], [2000.0, -25.0, 4790.0]]),
    "h": (0.012, -0.007),
}


def model_form(xy: np.ndarray, scale: float) -> np.ndarray:
    """(A [1, g]) / (1 + h·g) of g, the Brown–Conrady distortion of the offset from the
    centre over ``scale``: the model's formula, not its code."""
    d = (xy - H_TRUE["center"]) / scale
    r2 = np.sum(d**2, axis=1)
    k1, k2 = H_TRUE["k"]
    p1, p2 = H_TRUE["p"]
    f = 1 + k1 * r2 + k2 * r2**2
    gx = d[:, 0] * f + 2 * p1 * d[:, 0] * d[:, 1] + p2 * (r2 + 2 * d[:, 0] ** 2)
    gy = d[:, 1] * f + p1 * (r2 + 2 * d[:, 1] ** 2) + 2 * p2 * d[:, 0] * d[:, 1]
    g = np.stack([np.ones_like(gx), gx, gy], axis=1)
    w = 1 + H_TRUE["h"][0] * gx + H_TRUE["h"][1] * gy
    return (g @ H_TRUE["A"].T) / w[:, None]


def tilt(xy: np.ndarray, tilt_deg: float, distance_mm: float = 100.0) -> np.ndarray:
    """The perspective image of a plate tilted about the axis (0.8, 0.6) from 100 mm."""
    a = np.array([0.8, 0.6])
    th = math.radians(tilt_deg)
    k = np.array([[0.0, 0.0, a[1]], [0.0, 0.0, -a[0]], [-a[1], a[0], 0.0]])
    rot = np.eye(3) + math.sin(th) * k + (1 - math.cos(th)) * k @ k
    p = np.concatenate([xy, np.zeros((xy.shape[0], 1))], axis=1) @ rot.T
    return distance_mm * p[:, :2] / (distance_mm + p[:, 2:3])


def plate_data(device, rows: int = 9, cols: int = 13, noise_px: float = 0.0, seed: int = 0):
    plate = camera_plate(rows, cols)
    ideal = plate.ideal_nodes()
    uv = device(ideal.reshape(-1, 2)).reshape(ideal.shape)
    uv = uv + np.random.default_rng(seed).normal(0.0, noise_px, uv.shape)
    return plate, NodeData.of_measurement(Measurement(plate, uv[None]))


def _scale(plate) -> float:
    x0, x1, y0, y1 = plate.extent
    return float(np.hypot(x1 - x0, y1 - y0) / 2)


def test_the_fit_recovers_a_homography_of_the_model_form() -> None:
    """Noise-free nodes of the model's own form (plate → device, centred on the plate so
    that the fit's normalisation is the formula's): every parameter found, the map
    reproduced between the nodes, the scalar path rounding as the kernel does."""
    plate = camera_plate(9, 13)
    scale = _scale(plate)
    _, data = plate_data(lambda xy: model_form(xy, scale))
    U, X, w, _, _ = data.flat()
    fitted = fit_radial_map(X, U, w, 2, True, perspective=True, what="radial inverse")
    assert fitted.diagnostics["rank"] == fitted.diagnostics["n_params"] == 14
    assert fitted.map.projective == pytest.approx(H_TRUE["h"], abs=1e-10)
    assert fitted.map.center == pytest.approx(H_TRUE["center"], abs=1e-8)
    assert_allclose(fitted.map.affine, H_TRUE["A"], atol=1e-6)
    for name, value in zip(("k1", "k2", "p1", "p2"), (*H_TRUE["k"], *H_TRUE["p"]), strict=True):
        assert fitted.parameters[name]["value"] == pytest.approx(value, abs=1e-10)
    assert fitted.parameters["h1"]["value"] == fitted.map.projective[0]
    xy = points_on_plate(plate, 3000, seed=4)
    assert_allclose(fitted.map(xy), model_form(xy, scale), rtol=0, atol=1e-7)  # pixels
    x, y = fitted.map.eval_point(*xy[0])
    assert (x, y) == tuple(fitted.map(xy[:1])[0])
    # without the projective terms the same nodes are missed by pixels
    affine = fit_radial_map(X, U, w, 2, True, what="radial inverse affine")
    assert np.abs(affine.map(xy) - model_form(xy, scale)).max() > 1.0


def test_the_jacobian_is_the_derivative_of_the_map() -> None:
    rmap = RadialMap(
        (0.5, -0.3), 20.0, (-0.1, 0.01), (1e-3, -2e-3), H_TRUE["A"] / 100.0, (0.03, -0.02)
    )
    pts = np.random.default_rng(1).uniform(-15.0, 15.0, (200, 2))
    eps = 1e-6
    for j in range(2):
        step = np.zeros(2)
        step[j] = eps
        numeric = (rmap(pts + step) - rmap(pts - step)) / (2 * eps)
        assert_allclose(rmap.jacobian(pts)[:, :, j], numeric, rtol=1e-7, atol=1e-7)


def test_the_newton_kernel_inverts_a_homography() -> None:
    rmap = RadialMap(
        (0.5, -0.3), 20.0, (-0.1, 0.01), (1e-3, -2e-3), H_TRUE["A"] / 100.0, (0.03, -0.02)
    )
    rng = np.random.default_rng(2)
    u = rng.uniform(-15.0, 15.0, (2000, 2))
    targets = rmap(u)
    start = u + rng.normal(0.0, 0.05, u.shape)
    orient = rmap.orientation()
    got, bad = kernel_calls.radial_newton(targets, start, rmap, orient=orient, tol=1e-10, maxit=30)
    assert not bad.any()
    assert_allclose(got, u, rtol=0, atol=1e-9)
    expected = _newton_reference(rmap, targets, start, orient, 1e-10, 30)
    assert_allclose(got, expected, rtol=0, atol=1e-9)


def test_standard_errors_of_the_projective_and_affine_terms_match_their_scatter() -> None:
    """The covariance is carried to physical units by the full linear map (the affine
    numerators gain out_center · h): the stated errors of h1 and a1 match the scatter
    of 40 fits to independent noise."""
    plate = camera_plate(9, 13)
    scale = _scale(plate)
    values: dict[str, list[float]] = {"h1": [], "a1": [], "b2": []}
    errors: dict[str, list[float]] = {"h1": [], "a1": [], "b2": []}
    for seed in range(40):
        _, data = plate_data(lambda xy: model_form(xy, scale), noise_px=0.4, seed=seed)
        U, X, w, _, _ = data.flat()
        fitted = fit_radial_map(X, U, w, 2, True, perspective=True, what=f"mc {seed}")
        for name in values:
            values[name].append(fitted.parameters[name]["value"])
            errors[name].append(fitted.parameters[name]["stderr"])
    for name in values:
        assert np.std(values[name], ddof=1) == pytest.approx(np.mean(errors[name]), rel=0.35)


def test_a_tilted_plate_is_fitted_to_the_noise_with_perspective_only() -> None:
    """A Brown–Conrady camera looking at a plate tilted 1°: 6 µm off with the affine map,
    at the noise with the homography; ``auto`` finds it; the export is calib-model/2 and
    reloads bit for bit, an affine fit's stays calib-model/1."""

    def camera(xy: np.ndarray) -> np.ndarray:
        return brown(tilt(xy, 1.0))

    plate, data = plate_data(camera, noise_px=0.2, seed=3)  # 1 µm at 5 µm pixels
    xy = points_on_plate(plate, 5000, seed=5)

    def error_um(model) -> float:
        return float(
            np.sqrt(np.mean(np.sum((model.forward(camera(xy)).points - xy) ** 2, 1))) * 1e3
        )

    affine = fit_model(data, FitParams(method="radial"))
    projective = fit_model(data, FitParams(method="radial", perspective=True))
    assert error_um(affine) > 3.0
    assert error_um(projective) < 0.6
    measurement = Measurement(
        plate, camera(plate.ideal_nodes().reshape(-1, 2)).reshape(1, 9, 13, 2)
    )
    chosen = fit(measurement, FitParams(method="auto"))
    assert chosen.params.perspective and chosen.params.method == "radial"
    document = dump_model(projective)
    assert document["format"] == "calib-model/2"
    assert document["forward"]["projective"] == list(projective.forward_map.projective)
    again = load_model(document)
    assert np.array_equal(again.forward(camera(xy)).points, projective.forward(camera(xy)).points)
    assert dump_model(affine)["format"] == "calib-model/1"
    assert "projective" not in dump_model(affine)["forward"]


def test_perspective_must_be_a_boolean() -> None:
    with pytest.raises(ParameterError) as err:
        FitParams(perspective="yes")  # type: ignore[arg-type]
    assert (err.value.message, err.value.field) == (
        "perspective must be true or false, got 'yes'",
        "perspective",
    )
