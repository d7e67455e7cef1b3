"""End to end: upload → fit → activate → transform, against the core's own output."""

from __future__ import annotations

import io
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from numpy.testing import assert_allclose

from app.numerics.fit import fit
from app.numerics.models import CalibrationModel
from app.numerics.params import FitParams
from app.numerics.serialize import load_model
from tests.conftest import ADMIN, Keys, make_device, simulated, upload

PROFILES: dict[str, dict[str, Any]] = {
    "poly": {"method": "poly", "degree": 4},
    "interp": {"method": "interp"},
    "combined": {"method": "combined", "degree": 3},
    "thin-plate": {"method": "combined", "residual_interpolant": "tps"},
    "smoothing thin-plate": {
        "method": "combined",
        "degree": 1,
        "residual_interpolant": "tps-smooth",
    },
}
RNG = np.random.default_rng(0)
# The simulated scanner reports counts, about 1000 per mm around (100000, 100000); the
# 9 × 11 plate with 10 mm steps spans ±50 mm by ±40 mm. 200 points inside, two far outside.
DEVICE_POINTS = np.vstack(
    [
        np.column_stack([RNG.uniform(60e3, 140e3, 200), RNG.uniform(70e3, 130e3, 200)]),
        [[500e3, 500e3], [-300e3, 0.0]],
    ]
)
PLATE_POINTS = np.vstack(
    [
        np.column_stack([RNG.uniform(-45, 45, 200), RNG.uniform(-35, 35, 200)]),
        [[500.0, 500.0], [-300.0, 0.0]],
    ]
)
INPUTS = {"forward": DEVICE_POINTS, "inverse": PLATE_POINTS}
POINTS = DEVICE_POINTS
CENTRE = [100000.0, 100000.0]


@pytest.fixture(scope="module")
def fitted(client: TestClient, keys: Keys) -> dict[str, tuple[str, CalibrationModel]]:
    """upload → fit → activate, through the API, for each method; with the core's own model."""
    out = {}
    measurement = simulated(missing_corner=True)
    for method, profile in PROFILES.items():
        device = make_device(client, {"auto_activate": False})
        grid = upload(client, device, measurement, params={"fit": "false"})["grid"]["id"]
        r = client.post(
            f"/v1/devices/{device}/calibrations",
            headers=keys.operator,
            json={"grid_id": grid, "params": profile},
        )
        assert r.status_code == 201 and r.json()["status"] == "candidate", r.text
        r = client.post(f"/v1/devices/{device}/calibrations/1/activate", headers=ADMIN)
        assert r.status_code == 200 and r.json()["status"] == "active", r.text
        params = FitParams.resolve(None, {"auto_activate": False, **profile})
        out[method] = (device, fit(measurement, params).model)
    return out


@pytest.mark.parametrize("method", list(PROFILES))
def test_json_batch_matches_core(client: TestClient, keys: Keys, fitted: dict, method: str) -> None:
    device, model = fitted[method]
    for direction in ("forward", "inverse"):
        expected = getattr(model, direction)(INPUTS[direction])
        r = client.post(
            f"/v1/devices/{device}/transform/{direction}",
            json={"points": INPUTS[direction].tolist()},
            headers=keys.reader,
        )
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["device"] == device and body["version"] == 1
        got = np.array(body["points"], dtype=float)
        assert_allclose(got, expected.points, rtol=0, atol=1e-12)
        assert body["out_of_domain"] == np.flatnonzero(expected.out_of_domain).tolist()
        assert body["out_of_domain"][-2:] == [200, 201]


@pytest.mark.parametrize("method", list(PROFILES))
def test_single_point_matches_core(
    client: TestClient, keys: Keys, fitted: dict, method: str
) -> None:
    device, model = fitted[method]
    for u, v in POINTS[[0, 1, 2, 201]]:
        r = client.post(
            f"/v1/devices/{device}/transform/forward", json={"u": u, "v": v}, headers=keys.reader
        )
        assert r.status_code == 200, r.text
        body = r.json()
        # The single-point path is the core's scalar path (forward_point/inverse_point);
        # it agrees with the vectorised one to rounding of the evaluation order.
        x, y, in_domain = model.forward_point(u, v)
        assert abs(body["x"] - x) <= 1e-12 and abs(body["y"] - y) <= 1e-12
        assert body["in_domain"] is in_domain
        batch = model.forward(np.array([[u, v]]))
        assert in_domain is (not bool(batch.out_of_domain[0]))
        assert_allclose([x, y], batch.points[0], rtol=0, atol=1e-9)
        assert (body["device"], body["version"]) == (device, 1)
        r = client.post(
            f"/v1/devices/{device}/transform/inverse", json={"x": x, "y": y}, headers=keys.reader
        )
        iu, iv, _ = model.inverse_point(x, y)
        assert abs(r.json()["u"] - iu) <= 1e-12 and abs(r.json()["v"] - iv) <= 1e-12
        assert_allclose([iu, iv], model.inverse(np.array([[x, y]])).points[0], rtol=0, atol=1e-9)


@pytest.mark.parametrize("method", list(PROFILES))
def test_binary_and_npy_match_core(
    client: TestClient, keys: Keys, fitted: dict, method: str
) -> None:
    device, model = fitted[method]
    expected = model.forward(POINTS)
    r = client.post(
        f"/v1/devices/{device}/transform/forward",
        content=POINTS.astype("<f8").tobytes(),
        headers={**keys.reader, "Content-Type": "application/octet-stream"},
    )
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/octet-stream"
    assert r.headers["x-calibration-version"] == "1"
    assert r.headers["x-out-of-domain-count"] == str(int(expected.out_of_domain.sum()))
    got = np.frombuffer(r.content, dtype="<f8").reshape(-1, 2)
    assert_allclose(got, expected.points, rtol=0, atol=1e-12)

    buffer = io.BytesIO()
    np.save(buffer, POINTS)
    r = client.post(
        f"/v1/devices/{device}/transform/forward",
        content=buffer.getvalue(),
        headers={**keys.reader, "Content-Type": "application/x-npy"},
    )
    assert r.status_code == 200, r.text
    got = np.load(io.BytesIO(r.content))
    assert got.shape == POINTS.shape
    assert_allclose(got, expected.points, rtol=0, atol=1e-12)


def test_exported_model_reproduces_service(client: TestClient, keys: Keys, fitted: dict) -> None:
    device, model = fitted["combined"]
    r = client.get(f"/v1/devices/{device}/calibrations/1/model", headers=keys.reader)
    assert r.status_code == 200
    exported = load_model(r.json()["model"])
    assert r.json()["version"] == 1 and r.json()["unit"] == "mm"
    np.testing.assert_array_equal(exported.forward(POINTS).points, model.forward(POINTS).points)
    np.testing.assert_array_equal(
        exported.inverse(PLATE_POINTS).points, model.inverse(PLATE_POINTS).points
    )
    etag = r.headers["etag"]
    r = client.get(
        f"/v1/devices/{device}/calibrations/1/model", headers={**keys.reader, "If-None-Match": etag}
    )
    assert r.status_code == 304


def test_extrapolation_policies(client: TestClient, keys: Keys, fitted: dict) -> None:
    device, _ = fitted["poly"]
    url = f"/v1/devices/{device}/transform/forward"
    far = {"points": [CENTRE, [500e3, 500e3]]}
    r = client.post(url, json=far, params={"extrapolation": "nan"}, headers=keys.reader)
    assert r.status_code == 200
    assert r.json()["points"][1] == [None, None] and r.json()["out_of_domain"] == [1]
    r = client.post(url, json=far, params={"extrapolation": "error"}, headers=keys.reader)
    assert r.status_code == 422
    assert r.json()["detail"] == (
        "1 of 2 points lie outside the calibrated domain (first indices: 1)"
    )
    assert r.json()["count"] == 1 and r.json()["first_indices"] == [1]
    r = client.post(
        url, json={"u": 500e3, "v": 500e3}, params={"extrapolation": "error"}, headers=keys.reader
    )
    assert r.status_code == 422
    assert r.json()["errors"] == [{"field": "points", "message": r.json()["detail"]}]
    r = client.post(
        url, json={"u": 500e3, "v": 500e3}, params={"extrapolation": "nan"}, headers=keys.reader
    )
    assert r.json()["x"] is None and r.json()["in_domain"] is False


def test_version_and_at_select_the_calibration(client: TestClient, keys: Keys) -> None:
    device = make_device(client, {"degree": 2})
    m1, m2 = simulated(seed=1), simulated(seed=2)
    upload(client, device, m1, measured_at="2024-01-01T00:00:00Z")
    upload(client, device, m2, measured_at="2024-06-01T00:00:00Z")
    model_1 = fit(m1, FitParams.resolve(None, {"degree": 2})).model
    model_2 = fit(m2, FitParams.resolve(None, {"degree": 2})).model
    url = f"/v1/devices/{device}/transform/forward"

    def x_of(**params: str) -> tuple[float, int]:
        r = client.post(url, json={"u": 101000.0, "v": 99000.0}, params=params, headers=keys.reader)
        assert r.status_code == 200, r.text
        return r.json()["x"], r.json()["version"]

    x1 = model_1.forward_point(101000.0, 99000.0)[0]
    x2 = model_2.forward_point(101000.0, 99000.0)[0]
    assert x_of() == (x2, 2)
    assert x_of(version="1") == (x1, 1)
    assert x_of(at="2024-03-01T00:00:00Z") == (x1, 1)
    assert x_of(at="2024-06-01T00:00:00+00:00") == (x2, 2)
    r = client.post(
        url, json={"u": 1e5, "v": 1e5}, params={"at": "2023-12-31T23:59:59Z"}, headers=keys.reader
    )
    assert r.status_code == 404
    assert r.json()["detail"] == (
        f"no calibration of device {device!r} was valid at 2023-12-31T23:59:59Z: the earliest "
        "activated calibration (version 1) is valid from 2024-01-01T00:00:00Z"
    )
    # Rolling back changes the active version at once in this process.
    r = client.post(f"/v1/devices/{device}/calibrations/1/activate", headers=ADMIN)
    assert r.status_code == 200
    assert x_of() == (x1, 1)
