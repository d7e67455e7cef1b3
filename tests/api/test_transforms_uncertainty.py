"""``?uncertainty=true`` on the transforms (SPEC 4.7): every encoding, both directions,
against the exported model evaluated offline; bad values and calibrations without maps."""

from __future__ import annotations

import io
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from numpy.testing import assert_allclose
from sqlalchemy import create_engine, select
from sqlalchemy.orm import Session

from app.calibrations.models import Calibration
from app.numerics.models import CalibrationModel
from app.numerics.serialize import load_model
from tests.conftest import ADMIN, Keys, make_device, simulated, upload

PROFILES: dict[str, dict[str, Any]] = {
    "poly": {"method": "poly", "degree": 4},
    "combined": {"method": "combined", "degree": 3},
}
RNG = np.random.default_rng(8)
# The simulated scanner: about 1000 counts per mm around (100000, 100000); the 9 × 11
# plate with 10 mm steps spans ±50 mm by ±40 mm. 300 points inside, one far outside.
INPUTS = {
    "forward": np.vstack(
        [
            np.column_stack([RNG.uniform(60e3, 140e3, 300), RNG.uniform(70e3, 130e3, 300)]),
            [[500e3, 500e3]],
        ]
    ),
    "inverse": np.vstack(
        [
            np.column_stack([RNG.uniform(-45, 45, 300), RNG.uniform(-35, 35, 300)]),
            [[500.0, 500.0]],
        ]
    ),
}
NAMES = {"forward": ("u", "v"), "inverse": ("x", "y")}


def offline_model(client: TestClient, keys: Keys, device: str) -> CalibrationModel:
    r = client.get(f"/v1/devices/{device}/calibrations/1/model", headers=keys.reader)
    assert r.status_code == 200, r.text
    document = r.json()
    model = load_model(document.get("model", document))
    assert model.uncertainty is not None
    return model


@pytest.fixture(scope="module")
def fitted(client: TestClient, keys: Keys) -> dict[str, tuple[str, CalibrationModel]]:
    out = {}
    for method, profile in PROFILES.items():
        device = make_device(client, profile)
        upload(client, device, simulated())
        out[method] = (device, offline_model(client, keys, device))
    return out


def expected(model: CalibrationModel, direction: str, points: np.ndarray, **kw: Any) -> Any:
    if direction == "forward":
        return model.forward(points, uncertainty=True, **kw)
    return model.inverse(points, uncertainty=True, **kw)


@pytest.mark.parametrize("method", list(PROFILES))
@pytest.mark.parametrize("direction", ["forward", "inverse"])
def test_json_batch(
    client: TestClient, keys: Keys, fitted: dict, method: str, direction: str
) -> None:
    device, model = fitted[method]
    want = expected(model, direction, INPUTS[direction])
    r = client.post(
        f"/v1/devices/{device}/transform/{direction}?uncertainty=true",
        json={"points": INPUTS[direction].tolist()},
        headers=keys.reader,
    )
    assert r.status_code == 200, r.text
    assert r.headers["X-Uncertainty"] == "included"
    body = r.json()
    assert_allclose(np.array(body["points"]), want.points, rtol=0, atol=1e-9)
    got = np.array(body["uncertainty"], dtype=float)
    assert got.shape == (301, 2)
    assert_allclose(got, want.uncertainty, rtol=1e-12, atol=0)
    assert np.all(got > 0)
    # Forward in mm (about a micrometre here), inverse in device units (about one count).
    scale = 1e-3 if direction == "forward" else 1.0
    assert 0.05 * scale < np.median(got) < 20 * scale
    assert body["out_of_domain"] == [300]


@pytest.mark.parametrize("method", list(PROFILES))
@pytest.mark.parametrize("direction", ["forward", "inverse"])
def test_binary_and_npy_have_four_columns(
    client: TestClient, keys: Keys, fitted: dict, method: str, direction: str
) -> None:
    device, model = fitted[method]
    points = INPUTS[direction]
    want = expected(model, direction, points)
    url = f"/v1/devices/{device}/transform/{direction}?uncertainty=true"
    r = client.post(
        url,
        content=points.astype("<f8").tobytes(),
        headers={**keys.reader, "Content-Type": "application/octet-stream"},
    )
    assert r.status_code == 200, r.text
    assert r.headers["X-Uncertainty"] == "included"
    assert r.headers["X-Out-Of-Domain-Count"] == "1"
    rows = np.frombuffer(r.content, "<f8").reshape(-1, 4)
    assert_allclose(rows[:, :2], want.points, rtol=0, atol=1e-9)
    assert_allclose(rows[:, 2:], want.uncertainty, rtol=1e-12, atol=0)

    buffer = io.BytesIO()
    np.save(buffer, points)
    r = client.post(
        url, content=buffer.getvalue(), headers={**keys.reader, "Content-Type": "application/x-npy"}
    )
    assert r.status_code == 200, r.text
    assert r.headers["X-Uncertainty"] == "included"
    arr = np.load(io.BytesIO(r.content))
    assert arr.shape == (301, 4) and arr.dtype == np.dtype("<f8")
    assert_allclose(arr[:, 2:], want.uncertainty, rtol=1e-12, atol=0)


@pytest.mark.parametrize("direction", ["forward", "inverse"])
def test_single_point(client: TestClient, keys: Keys, fitted: dict, direction: str) -> None:
    device, model = fitted["combined"]
    a, b = NAMES[direction]
    for point in INPUTS[direction][[0, 1, 300]]:
        want = expected(model, direction, point[None, :])
        r = client.post(
            f"/v1/devices/{device}/transform/{direction}",
            params={"uncertainty": "true"},
            json={a: point[0], b: point[1]},
            headers=keys.reader,
        )
        assert r.status_code == 200, r.text
        assert r.headers["X-Uncertainty"] == "included"
        body = r.json()
        assert_allclose(body["uncertainty"], want.uncertainty[0], rtol=1e-12, atol=0)
        assert body["in_domain"] is (not bool(want.out_of_domain[0]))
    # extrapolation=nan blanks an out-of-domain point's uncertainty too (JSON null).
    far = INPUTS[direction][300]
    r = client.post(
        f"/v1/devices/{device}/transform/{direction}?uncertainty=true&extrapolation=nan",
        json={a: far[0], b: far[1]},
        headers=keys.reader,
    )
    assert r.status_code == 200, r.text
    assert r.json()["uncertainty"] == [None, None]


def test_without_the_parameter_nothing_changes(
    client: TestClient, keys: Keys, fitted: dict
) -> None:
    device, _ = fitted["poly"]
    points = INPUTS["forward"]
    for query in ("", "?uncertainty=false"):
        url = f"/v1/devices/{device}/transform/forward{query}"
        r = client.post(url, json={"points": points.tolist()}, headers=keys.reader)
        assert r.status_code == 200 and "uncertainty" not in r.json()
        assert "X-Uncertainty" not in r.headers
        r = client.post(
            url,
            content=points.astype("<f8").tobytes(),
            headers={**keys.reader, "Content-Type": "application/octet-stream"},
        )
        assert r.status_code == 200 and len(r.content) == points.size * 8
        assert "X-Uncertainty" not in r.headers
        r = client.post(url, json={"u": 1e5, "v": 1e5}, headers=keys.reader)
        assert r.status_code == 200 and "uncertainty" not in r.json()


@pytest.mark.parametrize("value", ["maybe", "", "TRUEISH"])
@pytest.mark.parametrize("direction", ["forward", "inverse"])
def test_a_bad_value_is_a_422_naming_the_field(
    client: TestClient, keys: Keys, fitted: dict, value: str, direction: str
) -> None:
    device, _ = fitted["poly"]
    r = client.post(
        f"/v1/devices/{device}/transform/{direction}",
        params={"uncertainty": value},
        json={"points": [[0.0, 0.0]]},
        headers=keys.reader,
    )
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    detail = f"query parameter uncertainty must be 'true' or 'false', got {value!r}"
    assert r.json()["detail"] == detail
    assert r.json()["errors"] == [{"field": "query.uncertainty", "message": detail}]


def test_a_calibration_without_maps_is_a_409(
    client: TestClient, keys: Keys, database_url: str
) -> None:
    """A model document stored before the maps existed: no "uncertainty" in it."""
    device = make_device(client, {"degree": 3})
    upload(client, device, simulated(seed=3))
    engine = create_engine(database_url)
    try:
        with Session(engine) as session, session.begin():
            cal = session.scalars(select(Calibration).where(Calibration.device_id == device)).one()
            assert "uncertainty" in cal.model
            cal.model = {k: v for k, v in cal.model.items() if k != "uncertainty"}
    finally:
        engine.dispose()
    detail = (
        f"calibration version 1 of device {device!r} has no uncertainty maps: it was fitted "
        "before they existed, or on a plate too small to cross-validate (its model document "
        'has no "uncertainty"); fit its plate again for a calibration with them, or leave '
        "out uncertainty=true"
    )
    for direction, body in (("forward", {"u": 1e5, "v": 1e5}), ("inverse", {"points": [[0, 0]]})):
        r = client.post(
            f"/v1/devices/{device}/transform/{direction}?uncertainty=true",
            json=body,
            headers=keys.reader,
        )
        assert r.status_code == 409, r.text
        assert r.json()["detail"] == detail
        assert r.json()["errors"] == [
            {"field": "query.uncertainty", "message": "this calibration has no uncertainty maps"}
        ]
        # Without the parameter, the old calibration transforms as before.
        r = client.post(f"/v1/devices/{device}/transform/{direction}", json=body, headers=ADMIN)
        assert r.status_code == 200, r.text


def test_openapi_documents_the_parameter(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    for direction in ("forward", "inverse"):
        op = spec["paths"][f"/v1/devices/{{device_id}}/transform/{direction}"]["post"]
        (param,) = [p for p in op["parameters"] if p["name"] == "uncertainty"]
        assert param["schema"]["type"] == "boolean"
        examples = op["responses"]["200"]["content"]["application/json"]["examples"]
        assert "uncertainty" in examples["batch, uncertainty=true"]["value"]
        assert "409" in op["responses"]
