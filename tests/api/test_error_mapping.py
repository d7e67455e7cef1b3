"""The numerical core's errors become problem details in one place (:mod:`app.core.errors`);
anything else raised inside a route is a bug: logged with its traceback, answered 500 with
``Connection: close``, and nothing is stored.

The core's functions are replaced here by ones that raise, so that each kind of error
reaches the service exactly as the core would raise it.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.calibrations import core
from app.grids import service as grids
from app.numerics.errors import EstimationError, ParameterError, PlateError
from app.numerics.params import FitParams
from tests.conftest import ADMIN, Keys, make_device, upload

BUG = "index 7 is out of bounds for axis 0 with size 7"
INTERNAL = "internal error; the request was not applied"
FIT_FAILED = "the fit failed on these data (values too large or degenerate for the computation)"
#: A 2 × 2 plate measured once, as uploaded.
SMALL = {
    "plate": {"rows": 2, "cols": 2, "step_x": 1.0, "step_y": 1.0},
    "measured": [[[0, 0], [1, 0]], [[0, 1], [1, 1]]],
}


def raising(exc: BaseException) -> Callable[..., Any]:
    def raise_it(*_args: Any, **_kwargs: Any) -> Any:
        raise exc

    return raise_it


def stored_grid(client: TestClient) -> tuple[str, str]:
    device = make_device(client, {"preset": "scanner"})
    out = upload(client, device, params={"fit": "false"})
    return device, out["grid"]["id"]


def fit_request(client: TestClient, keys: Keys, **body: Any) -> Any:
    device, grid = stored_grid(client)
    path = f"/v1/devices/{device}/calibrations"
    return path, client.post(path, json={"grid_id": grid, **body}, headers=keys.operator)


def assert_logged_500(r: Any, path: str, method: str, caplog: pytest.LogCaptureFixture) -> None:
    assert r.status_code == 500, r.text
    assert r.headers["content-type"] == "application/problem+json"
    assert r.headers["connection"] == "close"
    assert r.json() == {
        "type": "about:blank",
        "title": "Internal Server Error",
        "status": 500,
        "detail": INTERNAL,
        "instance": path,
    }
    logged = [rec for rec in caplog.records if rec.name == "app.errors"]
    assert len(logged) == 1
    assert logged[0].levelno == logging.ERROR
    assert logged[0].getMessage() == f"unhandled error on {method} {path}"
    assert logged[0].exc_info is not None
    assert logged[0].exc_info[0] is ValueError and str(logged[0].exc_info[1]) == BUG


# ----------------------------------------------------------------------------- bugs: 500


def test_a_value_error_in_a_fit_is_a_logged_500_and_stores_nothing(
    client: TestClient,
    keys: Keys,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    monkeypatch.setattr(core, "fit", raising(ValueError(BUG)))
    caplog.set_level(logging.ERROR, logger="app.errors")
    path, r = fit_request(client, keys)
    assert_logged_500(r, path, "POST", caplog)
    listed = client.get(path, headers=keys.reader)
    assert listed.status_code == 200 and listed.json()["items"] == []


def test_a_value_error_in_the_stability_test_is_a_logged_500_and_stores_nothing(
    client: TestClient,
    keys: Keys,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    device = make_device(client, {"preset": "scanner"})
    monkeypatch.setattr(grids, "linnik_test", raising(ValueError(BUG)))
    caplog.set_level(logging.ERROR, logger="app.errors")
    path = f"/v1/devices/{device}/grids"
    r = client.post(path, json=SMALL, headers=keys.operator)
    assert_logged_500(r, path, "POST", caplog)
    assert client.get(path, headers=keys.reader).json()["items"] == []


def test_a_value_error_in_a_drift_is_a_logged_500(
    client: TestClient,
    keys: Keys,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    device = make_device(client, {"preset": "scanner"})
    upload(client, device)
    upload(client, device)
    monkeypatch.setattr(core, "drift", raising(ValueError(BUG)))
    caplog.set_level(logging.ERROR, logger="app.errors")
    path = f"/v1/devices/{device}/drift"
    r = client.get(path, params={"from": 1, "to": 2}, headers=keys.reader)
    assert_logged_500(r, path, "GET", caplog)


# ----------------------------------------------------------------------------- the data: 422


@pytest.mark.parametrize(
    ("exc", "detail", "field"),
    [
        (
            OverflowError("(34, 'Numerical result out of range')"),
            f"{FIT_FAILED}: (34, 'Numerical result out of range')",
            "measured",
        ),
        (
            np.linalg.LinAlgError("SVD did not converge in Linear Least Squares"),
            f"{FIT_FAILED}: SVD did not converge in Linear Least Squares",
            "measured",
        ),
        (
            ParameterError("degree must be an integer in [1, 7], got 9", "degree"),
            "degree must be an integer in [1, 7], got 9",
            "params.degree",
        ),
        (
            EstimationError("PolynomialTransform: fewer usable nodes (8) than terms (10)"),
            "PolynomialTransform: fewer usable nodes (8) than terms (10)",
            "params",
        ),
        (
            PlateError("plate.rows must be at least 2, got 1", "plate.rows"),
            "plate.rows must be at least 2, got 1",
            "plate.rows",
        ),
    ],
    ids=["overflow", "linalg", "parameter", "estimation", "plate"],
)
def test_errors_of_the_data_in_a_fit_are_422s_naming_the_field(
    client: TestClient,
    keys: Keys,
    monkeypatch: pytest.MonkeyPatch,
    exc: Exception,
    detail: str,
    field: str,
) -> None:
    monkeypatch.setattr(core, "fit", raising(exc))
    path, r = fit_request(client, keys)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"] == "application/problem+json"
    body = r.json()
    assert body["detail"] == detail
    assert body["errors"] == [{"field": field, "message": detail}]
    assert client.get(path, headers=keys.reader).json()["items"] == []


def test_an_overflow_in_the_stability_test_is_a_422(
    client: TestClient, keys: Keys, monkeypatch: pytest.MonkeyPatch
) -> None:
    device = make_device(client, {"preset": "scanner"})
    monkeypatch.setattr(grids, "linnik_test", raising(FloatingPointError("overflow in square")))
    r = client.post(f"/v1/devices/{device}/grids", json=SMALL, headers=keys.operator)
    detail = "the stability test failed on these data: overflow in square"
    assert r.status_code == 422, r.text
    assert r.json()["errors"] == [{"field": "measured", "message": detail}]


def test_a_parameter_error_of_a_selection_names_the_candidates(
    client: TestClient, keys: Keys, monkeypatch: pytest.MonkeyPatch
) -> None:
    device, grid = stored_grid(client)
    message = "candidates[1]: degree must be an integer in [1, 7], got 0"
    monkeypatch.setattr(core, "selection_table", raising(ParameterError(message, "degree")))
    r = client.post(
        f"/v1/devices/{device}/selection", json={"grid_id": grid}, headers=keys.operator
    )
    assert r.status_code == 422, r.text
    assert r.json()["errors"] == [{"field": "candidates.degree", "message": message}]


def test_a_real_parameter_error_keeps_the_cores_message(client: TestClient, keys: Keys) -> None:
    """No replacement: the core's own message, from the fit and from a profile."""
    with pytest.raises(ParameterError) as raised:
        FitParams.resolve("scanner", {"preset": "scanner", "degree": 99})
    message = raised.value.message
    assert raised.value.field == "degree"
    _path, r = fit_request(client, keys, params={"degree": 99})
    assert r.status_code == 422, r.text
    assert r.json()["detail"] == message
    assert r.json()["errors"] == [{"field": "params.degree", "message": message}]
    device = make_device(client)
    r = client.patch(f"/v1/devices/{device}", json={"profile": {"degree": 99}}, headers=ADMIN)
    assert r.status_code == 422, r.text
    assert r.json()["errors"] == [{"field": "profile.degree", "message": message}]
