"""calib_client against a real service process: upload, fit, history, batches, errors."""

from __future__ import annotations

import re
from typing import Any

import httpx
import numpy as np
import pytest
from calib_client import ApiError, Client, load_model
from numpy.testing import assert_allclose, assert_array_equal

from tests.clients.conftest import plate_measurement
from tests.service.servers import Server

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("clients")]

N_BIG = 2_500_000  # beyond the server's default batch limit of 2,000,000


def new_device(server: Server, keys: dict[str, str], device_id: str, **profile: Any) -> None:
    with Client(server.url, key=keys["admin"]) as admin:
        device = admin.create_device(
            device_id, name="client test", unit="counts", profile={"preset": "scanner", **profile}
        )
    assert device["id"] == device_id


def uploaded(
    server: Server, keys: dict[str, str], device_id: str, **profile: Any
) -> tuple[dict[str, Any], np.ndarray, dict[str, Any]]:
    new_device(server, keys, device_id, **profile)
    plate, samples = plate_measurement()
    with Client(server.url, key=keys["operator"]) as api:
        answer = api.upload(device_id, samples, plate=plate, measured_at="2025-03-01T09:30:00Z")
    return answer, samples, plate


def points_inside(samples: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """n device readings spread over the measured field (inside its outline)."""
    inner = samples[0, 1:-1, 1:-1].reshape(-1, 2)  # repetition 0 misses only a corner
    lo, hi = inner.min(axis=0), inner.max(axis=0)
    return np.random.default_rng(seed).uniform(lo, hi, (n, 2))


def metric(server: Server, name: str) -> float:
    text = httpx.get(f"{server.url}/metrics").text
    return sum(float(m) for m in re.findall(rf"^{re.escape(name)} ([0-9.e+]+)$", text, re.M))


def test_upload_fit_and_history(server: Server, keys: dict[str, str], device_id: str) -> None:
    answer, _, _ = uploaded(server, keys, device_id)
    grid, first = answer["grid"], answer["calibration"]
    assert grid["repetitions"] == 3 and grid["n_missing"] >= 1
    assert first["version"] == 1 and first["method"] == "poly"
    with Client(server.url, key=keys["operator"]) as api:
        second = api.fit(device_id, grid["id"], method="combined", degree=3, activate=False)
        third = api.fit(device_id, grid["id"], method="interp", activate=False)
    assert (second["version"], second["method"], second["status"]) == (2, "combined", "candidate")
    assert (third["version"], third["method"]) == (3, "interp")
    with Client(server.url, key=keys["reader"]) as reader:
        # One calibration per page: the iterator follows every cursor.
        history = list(reader.calibrations(device_id, page_size=1))
        assert [c["version"] for c in history] == [3, 2, 1]
        assert [c["status"] for c in history] == ["candidate", "candidate", "active"]
        assert [c["version"] for c in reader.calibrations(device_id, status="active")] == [1]


def test_transform_beyond_the_batch_limit(
    server: Server, keys: dict[str, str], device_id: str
) -> None:
    uploaded(server, keys, device_id, degree=5)
    uv = points_inside(plate_measurement()[1], N_BIG)
    points_before = metric(server, 'calib_transform_points_total{direction="forward"}')
    binary_before = metric(server, 'calib_transforms_total{direction="forward",encoding="binary"}')
    with Client(server.url, key=keys["reader"], timeout=120) as api:
        fwd = api.forward(device_id, uv)
        back = api.inverse(device_id, fwd.points, inverse="exact")
        model = load_model(api.model(device_id, fwd.version))
    assert fwd.points.shape == (N_BIG, 2) and fwd.version == back.version == 1
    assert fwd.out_of_domain.size == 0 and fwd.not_converged.size == 0
    # Two requests of ≤ 2,000,000 points each, every point transformed once.
    assert (
        metric(server, 'calib_transform_points_total{direction="forward"}') - points_before == N_BIG
    )
    assert (
        metric(server, 'calib_transforms_total{direction="forward",encoding="binary"}')
        - binary_before
        == 2
    )
    assert_allclose(back.points, uv, rtol=0, atol=1e-8)  # round trip, device units
    # The offline model equals the service within 1e-9 device unit (plate mm forward).
    assert np.abs(model.forward(uv).points - fwd.points).max() <= 1e-9
    assert np.abs(model.inverse(fwd.points, exact=True).points - back.points).max() <= 1e-9


def test_a_lower_server_limit_is_learnt_from_its_413(
    server: Server, keys: dict[str, str], device_id: str
) -> None:
    uploaded(server, keys, device_id)
    uv = points_inside(plate_measurement()[1], N_BIG, seed=1)
    with Client(server.url, key=keys["reader"], timeout=120, max_batch_points=3_000_000) as api:
        res = api.forward(device_id, uv)
        assert api.max_batch_points == 2_000_000
        reference = Client(server.url, key=keys["reader"], max_batch_points=500_000)
        with reference:
            assert_array_equal(
                reference.forward(device_id, uv[:600_000]).points, res.points[:600_000]
            )


def test_out_of_domain_indices_across_batches(
    server: Server, keys: dict[str, str], device_id: str
) -> None:
    _, samples, _ = uploaded(server, keys, device_id)
    uv = points_inside(samples, 5000, seed=2)
    outside = [3, 1500, 2501, 2502, 4999]
    inner = samples[0, 1:-1, 1:-1].reshape(-1, 2)
    centre, span = inner.mean(axis=0), np.ptp(inner, axis=0)
    uv[outside] = centre + span * np.array([[1, 1], [-1, 1], [1, -1], [-1, -1], [1, 0]])
    with Client(server.url, key=keys["reader"], max_batch_points=1000) as api:
        flagged = api.forward(device_id, uv, extrapolation="flag")
        blanked = api.forward(device_id, uv, extrapolation="nan")
        with pytest.raises(ApiError) as info:
            api.forward(device_id, uv[1000:], extrapolation="error")
        xy = api.forward(device_id, uv[:1000]).points
        inv = api.inverse(device_id, np.vstack([xy, [[1e4, 1e4]]]), extrapolation="nan")
    assert_array_equal(flagged.out_of_domain, outside)
    assert np.isfinite(flagged.points).all()
    assert_array_equal(blanked.out_of_domain, outside)
    assert_array_equal(np.flatnonzero(np.isnan(blanked.points).any(axis=1)), outside)
    keep = np.setdiff1d(np.arange(5000), outside)
    assert_array_equal(blanked.points[keep], flagged.points[keep])
    # Indices of the whole call, not of the batch that failed (points 1000… of uv).
    assert info.value.status == 422
    assert info.value.body is not None
    assert info.value.body["first_indices"] == [500]
    assert "first indices: 500" in info.value.detail
    assert_array_equal(inv.out_of_domain, [3, 1000])  # uv[3]'s image is off the plate


def test_errors_are_typed_problem_details(
    server: Server, keys: dict[str, str], device_id: str
) -> None:
    with Client(server.url, key=keys["reader"]) as api:
        with pytest.raises(ApiError) as info:
            api.forward("no-such-device", [[1.0, 2.0]])
        assert info.value.status == 404
        assert info.value.detail == "device 'no-such-device' does not exist"
        assert info.value.errors == []
        with pytest.raises(ApiError) as info:
            api.model("no-such-device", 1)
        assert info.value.status == 404
    answer, _, _ = uploaded(server, keys, device_id)
    with Client(server.url, key=keys["operator"]) as api, pytest.raises(ApiError) as info:
        api.fit(device_id, answer["grid"]["id"], degree=99)
    assert info.value.status == 422
    assert [e["field"] for e in info.value.errors] == ["params.degree"]
    with Client(server.url, key=None) as anonymous, pytest.raises(ApiError) as info:
        list(anonymous.calibrations(device_id))
    assert info.value.status == 401 and "Authorization: Bearer" in info.value.detail


class DropFirstResponse(httpx.BaseTransport):
    """Forwards every request; the first answer to ``path`` is lost on the way back."""

    def __init__(self, path_suffix: str) -> None:
        self.inner = httpx.HTTPTransport()
        self.suffix = path_suffix
        self.keys: list[str | None] = []

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        response = self.inner.handle_request(request)
        if request.method == "POST" and request.url.path.endswith(self.suffix):
            self.keys.append(request.headers.get("Idempotency-Key"))
            if len(self.keys) == 1:
                response.read()
                response.close()
                raise httpx.ReadError("connection reset", request=request)
        return response


@pytest.mark.parametrize("what", ["upload", "fit"])
def test_retries_reuse_one_idempotency_key(
    server: Server, keys: dict[str, str], device_id: str, what: str
) -> None:
    new_device(server, keys, device_id)
    plate, samples = plate_measurement()
    transport = DropFirstResponse("/grids" if what == "upload" else "/calibrations")
    with Client(server.url, key=keys["operator"], transport=transport, backoff=0.01) as api:
        if what == "upload":
            answer = api.upload(device_id, samples, plate=plate)
            version = answer["calibration"]["version"]
        else:
            with Client(server.url, key=keys["operator"]) as plain:
                grid = plain.upload(device_id, samples, plate=plate, fit=False)["grid"]
            version = api.fit(device_id, grid["id"], method="poly", degree=3)["version"]
    assert len(transport.keys) == 2 and transport.keys[0] == transport.keys[1] is not None
    with Client(server.url, key=keys["reader"]) as reader:
        history = list(reader.calibrations(device_id))
    assert [c["version"] for c in history] == [version] == [1]  # stored once
    grids = httpx.get(
        f"{server.url}/v1/devices/{device_id}/grids",
        headers={"Authorization": f"Bearer {keys['reader']}"},
    ).json()["items"]
    assert len(grids) == 1


@pytest.mark.parametrize(
    "params",
    [
        {"method": "poly", "degree": 4, "basis": "orthogonal", "inverse": "exact"},
        {"method": "interp"},
        {"method": "combined", "degree": 3, "inverse": "exact"},
    ],
    ids=lambda p: p["method"],
)
def test_offline_model_equals_the_service(
    server: Server, keys: dict[str, str], device_id: str, params: dict[str, Any]
) -> None:
    answer, samples, _ = uploaded(server, keys, device_id)
    with Client(server.url, key=keys["operator"]) as api:
        version = api.fit(device_id, answer["grid"]["id"], activate=False, **params)["version"]
        document = api.model(device_id, version)
        uv = points_inside(samples, 20_000, seed=3)
        uv[:50] *= 1.3  # some outside the domain
        fwd = api.forward(device_id, uv, version=version, extrapolation="flag")
        inv = api.inverse(device_id, fwd.points[50:], version=version, extrapolation="flag")
    model = load_model(document)
    assert (model.method, model.version, model.device) == (params["method"], version, device_id)
    off_fwd, off_inv = model.forward(uv), model.inverse(fwd.points[50:])
    assert np.nanmax(np.abs(off_fwd.points - fwd.points)) <= 1e-9
    assert_array_equal(np.isnan(off_fwd.points), np.isnan(fwd.points))
    assert np.abs(off_inv.points - inv.points).max() <= 1e-9
    assert_array_equal(off_fwd.out_of_domain, fwd.out_of_domain)
    assert fwd.out_of_domain.size > 0
    assert_array_equal(off_inv.out_of_domain, inv.out_of_domain)
