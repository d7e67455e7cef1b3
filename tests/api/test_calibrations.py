from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from numpy.testing import assert_allclose

from app.numerics.fit import fit
from app.numerics.params import FitParams
from app.numerics.report import drift
from app.numerics.selection import selection_table
from tests.conftest import ADMIN, Keys, make_device, simulated, table_counts, upload


def fit_calibration(
    client: TestClient, device: str, grid_id: str, headers: dict[str, str], **body: Any
) -> dict[str, Any]:
    r = client.post(
        f"/v1/devices/{device}/calibrations", json={"grid_id": grid_id, **body}, headers=headers
    )
    assert r.status_code == 201, r.text
    return r.json()


def test_fit_with_overrides_stores_resolved_params(client: TestClient, keys: Keys) -> None:
    device = make_device(client, {"preset": "scanner"})
    grid = upload(client, device, params={"fit": "false"})["grid"]["id"]
    cal = fit_calibration(
        client,
        device,
        grid,
        keys.operator,
        params={"method": "combined", "degree": 2},
        activate=False,
    )
    expected = fit(simulated(), FitParams.resolve("scanner", {"method": "combined", "degree": 2}))
    assert cal["version"] == 1 and cal["status"] == "candidate"
    assert cal["params"] == expected.params.to_dict()
    assert cal["summary"] == expected.summary
    full = client.get(f"/v1/devices/{device}/calibrations/1", headers=keys.reader).json()
    assert full["report"]["forward"]["figures"] == expected.report["forward"]["figures"]
    assert full["report"]["method"] == "combined"
    assert (
        full["valid_from"]
        == client.get(f"/v1/devices/{device}/grids/{grid}", headers=keys.reader).json()[
            "measured_at"
        ]
    )


def test_rejected_calibration_is_never_auto_activated(client: TestClient, keys: Keys) -> None:
    device = make_device(client, {"degree": 1, "max_s_r_um": 0.001})
    out = upload(client, device, params={"activate": "true"})
    cal = out["calibration"]
    assert cal["status"] == "rejected" and cal["accepted"] is False
    assert cal["rejection_reasons"][0].startswith("cross-validated forward s_R ")
    assert client.get(f"/v1/devices/{device}", headers=keys.reader).json()["active_version"] is None
    r = client.post(f"/v1/devices/{device}/calibrations/1/activate", headers=ADMIN)
    assert r.status_code == 409
    assert r.json()["detail"] == (
        f"calibration 1 of device {device!r} was rejected ({cal['rejection_reasons'][0]}); "
        "pass force=true to activate it anyway"
    )
    r = client.post(
        f"/v1/devices/{device}/calibrations/1/activate", params={"force": "true"}, headers=ADMIN
    )
    assert r.status_code == 200 and r.json()["status"] == "active"


def test_activation_and_rollback_are_atomic_and_audited(client: TestClient, keys: Keys) -> None:
    device = make_device(client, {"degree": 2})
    for seed in range(3):
        upload(client, device, simulated(seed=seed))
    statuses = {
        c["version"]: c["status"]
        for c in client.get(f"/v1/devices/{device}/calibrations", headers=keys.reader).json()[
            "items"
        ]
    }
    assert statuses == {3: "active", 2: "superseded", 1: "superseded"}
    r = client.post(f"/v1/devices/{device}/calibrations/1/activate", headers=ADMIN)
    assert r.status_code == 200 and r.json()["status"] == "active"
    statuses = {
        c["version"]: c["status"]
        for c in client.get(f"/v1/devices/{device}/calibrations", headers=keys.reader).json()[
            "items"
        ]
    }
    assert statuses == {3: "superseded", 2: "superseded", 1: "active"}
    assert client.get(f"/v1/devices/{device}", headers=keys.reader).json()["active_version"] == 1
    audit = client.get(f"/v1/devices/{device}/audit", headers=keys.reader).json()["items"]
    activations = [e["data"] for e in audit if e["action"] == "calibration.activate"]
    assert activations[0] == {
        "from_version": 3,
        "to_version": 1,
        "rollback": True,
        "forced": False,
        "reason": None,  # none given (the browser asks for one; the API takes ?reason=)
    }
    assert activations[-1]["from_version"] is None and activations[-1]["to_version"] == 1


def test_history_filters_and_cursor(client: TestClient, keys: Keys) -> None:
    device = make_device(client, {"degree": 2, "auto_activate": False})
    grid = upload(client, device, params={"fit": "false"})["grid"]["id"]
    created = [fit_calibration(client, device, grid, keys.operator) for _ in range(5)]
    client.post(f"/v1/devices/{device}/calibrations/2/activate", headers=ADMIN)
    url = f"/v1/devices/{device}/calibrations"
    versions: list[int] = []
    cursor = None
    while True:
        page = client.get(
            url, params={"limit": 2, **({"cursor": cursor} if cursor else {})}, headers=keys.reader
        ).json()
        versions += [c["version"] for c in page["items"]]
        cursor = page["next"]
        if not cursor:
            break
    assert versions == [5, 4, 3, 2, 1]
    active = client.get(url, params={"status": "active"}, headers=keys.reader).json()["items"]
    assert [c["version"] for c in active] == [2]
    since = created[3]["created_at"]
    recent = client.get(url, params={"since": since}, headers=keys.reader).json()["items"]
    assert [c["version"] for c in recent] == [5, 4]
    until = client.get(url, params={"until": created[0]["created_at"]}, headers=keys.reader).json()[
        "items"
    ]
    assert [c["version"] for c in until] == [1]
    assert "report" not in active[0]


def test_drift_between_versions_matches_core(client: TestClient, keys: Keys) -> None:
    device = make_device(client, {"degree": 3})
    m1, m2 = simulated(seed=3), simulated(seed=4)
    upload(client, device, m1)
    upload(client, device, m2)
    r = client.get(f"/v1/devices/{device}/drift", params={"from": 1, "to": 2}, headers=keys.reader)
    assert r.status_code == 200, r.text
    params = FitParams.resolve(None, {"degree": 3})
    expected = drift(fit(m1, params).model, fit(m2, params).model)
    assert r.json() == {"device": device, "from": 1, "to": 2, **expected}
    r = client.get(f"/v1/devices/{device}/drift", params={"from": 1, "to": 7}, headers=keys.reader)
    assert r.status_code == 404
    assert r.json()["detail"] == f"device {device!r} has no calibration version 7"


def test_selection_table(client: TestClient, keys: Keys, database_url: str) -> None:
    device = make_device(client)
    grid = upload(client, device, params={"fit": "false"})["grid"]["id"]
    before = table_counts(database_url)
    candidates = [
        {"method": "poly", "degree": 2},
        {"method": "poly", "degree": 4},
        {"method": "interp"},
    ]
    r = client.post(
        f"/v1/devices/{device}/selection",
        json={"grid_id": grid, "candidates": candidates},
        headers=keys.operator,
    )
    assert r.status_code == 200, r.text
    table = r.json()
    assert table["device"] == device and table["grid_id"] == grid
    assert table["best"] is not None
    assert table_counts(database_url) == before
    assert all("missing_nodes" not in row for row in table["candidates"])


def test_selection_on_a_plate_with_missing_nodes(client: TestClient, keys: Keys) -> None:
    """Each candidate's row carries the noise its global part carries at the plate's
    missing nodes, the term the selection adds to its held-out figure — as the core
    computes it for the same plate."""
    device = make_device(client)
    measurement = simulated(rows=11, cols=11, missing_corner=True)
    grid = upload(client, device, measurement, params={"fit": "false"})["grid"]["id"]
    candidates = [{"method": "poly", "degree": d} for d in (2, 5)] + [{"method": "interp"}]
    r = client.post(
        f"/v1/devices/{device}/selection",
        json={"grid_id": grid, "candidates": candidates},
        headers=keys.operator,
    )
    assert r.status_code == 200, r.text
    got = {row["label"]: row["missing_nodes"] for row in r.json()["candidates"]}
    want = {
        row["label"]: row["missing_nodes"]
        for row in selection_table(measurement, FitParams(method="auto"), candidates)["candidates"]
    }
    assert got.keys() == want.keys()
    for label, term in got.items():
        assert term["nodes"] == want[label]["nodes"] == 3  # the missing corner's
        assert term["noise_um"] == pytest.approx(want[label]["noise_um"], rel=1e-9)
    assert got["poly degree 5"]["noise_um"] > got["poly degree 2"]["noise_um"] > 0.0
    assert got["interp"]["noise_um"] == 0.0


def test_plots_and_etags(client: TestClient, keys: Keys) -> None:
    device = make_device(client, {"degree": 3})
    upload(client, device)
    base = f"/v1/devices/{device}/calibrations/1"
    for kind in ("distortion", "surface", "residuals", "histogram"):
        r = client.get(f"{base}/plots/{kind}.svg", headers=keys.reader)
        assert r.status_code == 200, r.text
        assert r.headers["content-type"] == "image/svg+xml"
        assert r.content.lstrip().startswith(b"<?xml")
    r = client.get(f"{base}/plots/distortion.png", headers=keys.reader)
    assert r.status_code == 200 and r.content[:8] == b"\x89PNG\r\n\x1a\n"
    etag = r.headers["etag"]
    r = client.get(f"{base}/plots/distortion.png", headers={**keys.reader, "If-None-Match": etag})
    assert r.status_code == 304
    r = client.get(f"{base}/plots/pie.svg", headers=keys.reader)
    assert r.status_code == 404
    assert r.json()["detail"] == (
        "no plot 'pie.svg'; plots are {distortion, surface, residuals, histogram, uncertainty}"
        ".svg or .png"
    )
    r = client.get(base, headers=keys.reader)
    etag = r.headers["etag"]
    assert client.get(base, headers={**keys.reader, "If-None-Match": etag}).status_code == 304


def test_idempotent_fit(client: TestClient, keys: Keys) -> None:
    device = make_device(client, {"degree": 2})
    grid = upload(client, device, params={"fit": "false"})["grid"]["id"]
    headers = {**keys.operator, "Idempotency-Key": "fit-once"}
    first = fit_calibration(client, device, grid, headers)
    again = fit_calibration(client, device, grid, headers)
    assert first == again
    versions = [
        c["version"]
        for c in client.get(f"/v1/devices/{device}/calibrations", headers=keys.reader).json()[
            "items"
        ]
    ]
    assert versions == [1]
    assert np.isfinite(first["summary"]["forward"]["s_R"])


def test_auto_on_a_three_row_plate(client: TestClient, keys: Keys) -> None:
    """A plate of three rows: the spline candidates' tables are quadratic along the
    columns (they failed with FITPACK's raw error, and the fit with a 500)."""
    device = make_device(client)
    grid = upload(client, device, simulated(rows=3, cols=7, repetitions=1), params={"fit": "false"})
    cal = fit_calibration(
        client, device, grid["grid"]["id"], keys.operator, params={"method": "auto"}
    )
    full = client.get(f"/v1/devices/{device}/calibrations/{cal['version']}", headers=keys.reader)
    rows = full.json()["report"]["selection"]["candidates"]
    spline = [r for r in rows if r["params"].get("residual_interpolant") == "spline"]
    assert any(r["error"] is None for r in spline)


@pytest.mark.parametrize(
    ("params", "big", "refusal"),
    [
        (
            {"method": "combined", "residual_interpolant": "tps"},
            (31, 41),
            "a thin-plate residual map takes at most 1200 nodes (its dense solve grows as "
            "n³), the plate has 1271: use residual_interpolant 'spline'",
        ),
        (
            {"method": "combined", "degree": 1, "residual_interpolant": "tps-smooth"},
            (25, 25),
            "a smoothing thin-plate residual map takes at most 600 nodes (its smoothing is "
            "chosen by an eigendecomposition, in every fold of its cross-validation too, "
            "which grows as n³), the plate has 625: use residual_interpolant 'spline'",
        ),
    ],
    ids=["tps", "tps-smooth"],
)
def test_a_thin_plate_residual_map_over_http(
    client: TestClient, keys: Keys, params: dict, big: tuple[int, int], refusal: str
) -> None:
    """combined with a thin-plate residual map, interpolating or smoothing: fitted and
    stored as the core's fit (its transforms: tests/api/test_transforms.py); a plate above
    its node limit is refused with the numbers (422)."""
    device = make_device(client)
    grid = upload(client, device, params={"fit": "false"})["grid"]["id"]
    cal = fit_calibration(client, device, grid, keys.operator, params=params)
    expected = fit(simulated(), FitParams.resolve(overrides=params))
    assert cal["params"]["residual_interpolant"] == params["residual_interpolant"]
    assert cal["summary"] == expected.summary
    rows, cols = big
    large = upload(
        client, device, simulated(rows=rows, cols=cols, repetitions=1), params={"fit": "false"}
    )
    r = client.post(
        f"/v1/devices/{device}/calibrations",
        json={"grid_id": large["grid"]["id"], "params": params},
        headers=keys.operator,
    )
    assert r.status_code == 422, r.text
    assert r.json()["detail"] == refusal


def test_a_perspective_lens_model_over_http(client: TestClient, keys: Keys) -> None:
    """A camera seeing a tilted plate, fitted with ``perspective``: the stored
    calibration is the core's, the report lists h1 and h2 with their standard errors,
    the export is calib-model/2 and the Python client evaluates it as the service does."""
    from calib_client.models import load_model as client_load_model

    from app.numerics.plate import Measurement
    from app.numerics.simulate import camera_plate
    from tests.numerics.test_perspective import tilt
    from tests.numerics.test_radial import brown

    plate = camera_plate(9, 13)
    ideal = plate.ideal_nodes().reshape(-1, 2)
    noise = np.random.default_rng(7).normal(0.0, 0.2, (2, *ideal.shape))
    measurement = Measurement(plate, (brown(tilt(ideal, 2.0)) + noise).reshape(2, 9, 13, 2))
    device = make_device(client, {"preset": "camera", "perspective": True}, unit="px")
    cal = upload(client, device, measurement)["calibration"]
    expected = fit(measurement, FitParams.resolve("camera", {"perspective": True}))
    assert cal["params"]["perspective"] is True and cal["method"] == "radial"
    assert cal["summary"] == expected.summary
    report = client.get(f"/v1/devices/{device}/calibrations/1", headers=keys.reader).json()
    params = report["report"]["radial"]["forward"]["parameters"]
    assert list(params)[-2:] == ["h1", "h2"]
    assert params == expected.report["radial"]["forward"]["parameters"]
    r = client.get(f"/v1/devices/{device}/calibrations/1/model", headers=keys.reader)
    assert r.json()["format"] == r.json()["model"]["format"] == "calib-model/2"
    offline = client_load_model(r.json())
    uv = brown(tilt(np.random.default_rng(8).uniform([-17, -11], [17, 11], (500, 2)), 2.0))
    served = client.post(
        f"/v1/devices/{device}/transform/forward",
        json={"points": uv.tolist()},
        headers=keys.reader,
    ).json()["points"]
    assert_allclose(offline.forward(uv).points, served, rtol=0, atol=1e-9)
