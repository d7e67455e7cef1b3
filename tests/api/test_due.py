"""Recalibration due: max_age_days, the latest plate's stability, /metrics, the device list."""

from __future__ import annotations

import re
import time
from datetime import UTC, datetime

import pytest
from fastapi.testclient import TestClient

from app.numerics.errors import ParameterError
from app.numerics.params import FitParams
from app.numerics.plate import Plate
from app.numerics.simulate import simulate_plate
from app.ui.service import device_rows
from tests.conftest import ADMIN, Keys, make_device, simulated, upload

MEASURED = "2025-03-01T09:30:00Z"


@pytest.mark.parametrize("value", [0, -1, "30", True])
def test_max_age_days_is_validated(client: TestClient, value: object) -> None:
    body = {"id": "due-bad", "name": "x", "unit": "mm", "profile": {"max_age_days": value}}
    r = client.post("/v1/devices", json=body, headers=ADMIN)
    assert r.status_code == 422, r.text
    assert (
        r.json()["detail"]
        == f"max_age_days must be a positive number of days or null, got {value!r}"
    )
    assert r.json()["errors"][0]["field"] == "profile.max_age_days"


def test_max_age_days_must_be_finite() -> None:
    with pytest.raises(ParameterError, match="max_age_days must be a positive number of days"):
        FitParams(max_age_days=float("inf"))
    assert FitParams(max_age_days=0.5).max_age_days == 0.5


def age_metric(client: TestClient, device_id: str, name: str) -> float | None:
    text = client.get("/metrics").text
    m = re.search(rf'^{name}{{device="{re.escape(device_id)}"}} (\S+)$', text, re.MULTILINE)
    return float(m.group(1)) if m else None


def test_due_by_age_and_not(client: TestClient, keys: Keys) -> None:
    fresh_enough = make_device(client, {"max_age_days": 1e6})
    old = make_device(client, {"max_age_days": 30})
    unlimited = make_device(client, {"max_age_days": None})
    for device_id in (fresh_enough, old, unlimited):
        cal = upload(client, device_id, measured_at=MEASURED)["calibration"]
        assert cal["status"] == "active"
    expected_age = datetime.now(UTC).timestamp() - datetime.fromisoformat(MEASURED).timestamp()
    days = expected_age / 86400.0
    devices = {
        d: client.get(f"/v1/devices/{d}", headers=keys.reader).json()
        for d in (fresh_enough, old, unlimited)
    }
    assert (devices[fresh_enough]["due"], devices[fresh_enough]["due_reasons"]) == (False, [])
    assert (devices[unlimited]["due"], devices[unlimited]["due_reasons"]) == (False, [])
    assert devices[old]["due"] is True
    (reason,) = devices[old]["due_reasons"]
    assert re.fullmatch(
        r"active calibration version 1 is (\d+\.\d) days old \(max_age_days 30\)", reason
    )
    assert abs(float(reason.split()[5]) - days) < 0.1
    assert devices[old]["resolved_params"]["max_age_days"] == 30
    # the list says the same
    listed = {
        d["id"]: d
        for d in client.get("/v1/devices", params={"limit": 500}, headers=keys.reader).json()[
            "items"
        ]
    }
    assert listed[old]["due_reasons"] == [reason] and listed[fresh_enough]["due"] is False
    # /metrics: the age at scrape time, and the due flag
    before = time.time()
    age = age_metric(client, old, "calib_active_calibration_age_seconds")
    assert age is not None
    assert abs(age - (before - datetime.fromisoformat(MEASURED).timestamp())) < 5
    assert age_metric(client, old, "calib_recalibration_due") == 1.0
    assert age_metric(client, fresh_enough, "calib_recalibration_due") == 0.0
    # the history browser's device list
    with client.app.state.db.read_session() as session:
        rows = {row.id: row for row in device_rows(session)}
    assert rows[old].due and rows[old].due_reasons == (reason,)
    assert not rows[fresh_enough].due


def test_no_calibration_is_due_without_an_age(client: TestClient, keys: Keys) -> None:
    device_id = make_device(client)
    r = client.post(
        "/v1/devices", json={"id": device_id + "x", "name": "n", "unit": "mm"}, headers=ADMIN
    )
    assert r.json()["due"] is True and r.json()["due_reasons"] == ["no active calibration"]
    device = client.get(f"/v1/devices/{device_id}", headers=keys.reader).json()
    assert (device["due"], device["due_reasons"]) == (True, ["no active calibration"])
    assert age_metric(client, device_id, "calib_active_calibration_age_seconds") is None
    assert age_metric(client, device_id, "calib_recalibration_due") == 1.0


def test_a_drifting_latest_plate_is_due(client: TestClient, keys: Keys) -> None:
    device_id = make_device(client)
    upload(client, device_id)  # stable, fitted and active
    assert client.get(f"/v1/devices/{device_id}", headers=keys.reader).json()["due"] is False
    drifting = simulate_plate(
        Plate(9, 11, 10.0, 10.0), repetitions=5, seed=3, drift_um_per_rep=5.0
    ).measurement
    grid = upload(client, device_id, drifting, params={"fit": "false"})["grid"]
    assert grid["stability"]["verdict"] == "drifting"
    device = client.get(f"/v1/devices/{device_id}", headers=keys.reader).json()
    assert device["due"] is True
    assert device["due_reasons"] == [
        f"latest plate {grid['id']} fails the stability test (drifting)"
    ]
    # a stable plate afterwards clears it
    upload(client, device_id, simulated(seed=4), params={"fit": "false"})
    assert client.get(f"/v1/devices/{device_id}", headers=keys.reader).json()["due"] is False
