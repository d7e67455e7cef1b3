"""Versions, history, activation and rollback, ``version=`` / ``at=`` resolution, drift."""

from __future__ import annotations

import threading
from datetime import datetime
from typing import Any

import numpy as np
import pytest

from tests.acceptance.client import Api, assert_problem
from tests.acceptance.generator import (
    Device,
    PlateGeom,
    measure,
    measuring_table,
    mirrored_v,
)

pytestmark = pytest.mark.xdist_group("acceptance")

T1 = "2025-01-10T00:00:00Z"
T2 = "2025-02-10T00:00:00Z"
T3 = "2025-03-10T00:00:00Z"
T_MID = "2025-01-20T00:00:00Z"


def _used_version(api: Api, dev: str, **q: Any) -> int:
    r = api.post(f"/v1/devices/{dev}/transform/forward", json={"u": 1.0, "v": 2.0}, params=q)
    assert r.status_code == 200, r.text
    assert r.headers.get("X-Calibration-Version") == str(r.json()["version"])
    return int(r.json()["version"])


def _ts(s: str) -> datetime:
    return datetime.fromisoformat(s.replace("Z", "+00:00"))


@pytest.fixture
def history(admin: Api, operator: Api, dev_id: str) -> dict[str, Any]:
    """v1 (T1, activated), v2 (T2, activated), v3 (T3, candidate, never activated),
    v4 (T_MID, activated), then a rollback to v1."""
    plate = PlateGeom(7, 9, 15.0, 12.0)
    admin.create_device(dev_id, "mm", {"preset": "measuring-table"})
    a = measure(plate, measuring_table(), reps=3, noise_um=0.5, seed=31)
    b = measure(plate, measuring_table(), reps=3, noise_um=0.5, seed=32)
    up_a = operator.upload(dev_id, a, measured_at=T1)
    up_b = operator.upload(dev_id, b, measured_at=T2)
    ga, gb = up_a["grid"]["id"], up_b["grid"]["id"]
    assert up_a["calibration"]["version"] == 1 and up_a["calibration"]["status"] == "active"
    assert up_b["calibration"]["version"] == 2 and up_b["calibration"]["status"] == "active"
    c3 = operator.fit(dev_id, ga, activate=False, valid_from=T3)
    assert c3["version"] == 3 and c3["status"] == "candidate"
    c4 = operator.fit(dev_id, gb, {"degree": 2}, activate=True, valid_from=T_MID)
    assert c4["version"] == 4 and c4["status"] == "active"
    r = admin.activate(dev_id, 1)
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "active"
    return {"dev": dev_id, "grids": (ga, gb)}


def test_statuses_after_rollback(admin: Api, history: dict[str, Any]) -> None:
    dev = history["dev"]
    items = admin.list_all(f"/v1/devices/{dev}/calibrations")
    assert [c["version"] for c in items] == [4, 3, 2, 1]
    status = {c["version"]: c["status"] for c in items}
    assert status == {1: "active", 2: "superseded", 3: "candidate", 4: "superseded"}
    assert admin.get(f"/v1/devices/{dev}").json()["active_version"] == 1
    assert _used_version(admin, dev) == 1
    assert _used_version(admin, dev, version=3) == 3
    valid = {c["version"]: c["valid_from"].replace("+00:00", "Z") for c in items}
    assert valid == {1: T1, 2: T2, 3: T3, 4: T_MID}
    # the audit log records the rollback
    audit = admin.get(f"/v1/devices/{dev}/audit").json()["items"]
    acts = [e["data"] for e in audit if e["action"] == "calibration.activate"]
    assert acts[0].get("to_version") == 1 and acts[0].get("from_version") == 4


# The latest activation whose valid_from <= T applies at T: the rollback to v1 (valid from
# T1) came last, so v1 applies at every time from T1 on, where v2 and v4 applied before it
# (tests/api/test_activation_rules.py follows the intervals through a longer history).
@pytest.mark.parametrize(
    ("at", "version"),
    [
        (T1, 1),
        ("2025-01-15T12:00:00Z", 1),
        ("2025-01-19T23:59:59.999999Z", 1),
        (T_MID, 1),
        ("2025-01-20T02:00:00+02:00", 1),
        ("2025-01-19T20:00:00-04:00", 1),
        ("2025-02-01T00:00:00Z", 1),
        (T2, 1),
        ("2025-03-11T00:00:00Z", 1),  # v3 was never activated
        ("2030-01-01T00:00:00Z", 1),
    ],
)
def test_at_resolution(reader: Api, history: dict[str, Any], at: str, version: int) -> None:
    assert _used_version(reader, history["dev"], at=at) == version


def test_at_before_every_valid_from_is_404(reader: Api, history: dict[str, Any]) -> None:
    dev = history["dev"]
    r = reader.post(
        f"/v1/devices/{dev}/transform/forward",
        json={"u": 1.0, "v": 2.0},
        params={"at": "2025-01-09T23:59:59Z"},
    )
    body = assert_problem(r, 404)
    assert "2025-01-10" in body["detail"]


def test_at_after_activating_the_candidate(admin: Api, history: dict[str, Any]) -> None:
    dev = history["dev"]
    assert admin.activate(dev, 3).status_code == 200
    assert _used_version(admin, dev, at="2025-03-11T00:00:00Z") == 3
    assert _used_version(admin, dev, at="2025-02-11T00:00:00Z") == 1  # v1 until T3
    assert _used_version(admin, dev) == 3
    # activating the active version again is harmless
    r = admin.activate(dev, 3)
    assert r.status_code == 200 and r.json()["status"] == "active"
    actives = admin.list_all(f"/v1/devices/{dev}/calibrations", query={"status": "active"})
    assert [c["version"] for c in actives] == [3]


def test_history_pagination_and_filters(admin: Api, reader: Api, history: dict[str, Any]) -> None:
    dev = history["dev"]
    seen: list[int] = []
    cursor = None
    for _ in range(10):
        params: dict[str, Any] = {"limit": 3}
        if cursor:
            params["cursor"] = cursor
        r = reader.get(f"/v1/devices/{dev}/calibrations", params=params)
        assert r.status_code == 200, r.text
        page = r.json()
        assert set(page) >= {"items", "next"}
        assert len(page["items"]) <= 3
        seen.extend(c["version"] for c in page["items"])
        cursor = page["next"]
        if cursor is None:
            break
    assert seen == [4, 3, 2, 1]
    sup = reader.get(f"/v1/devices/{dev}/calibrations", params={"status": "superseded"}).json()
    assert [c["version"] for c in sup["items"]] == [4, 2]
    page1 = reader.get(
        f"/v1/devices/{dev}/calibrations", params={"status": "superseded", "limit": 1}
    ).json()
    assert [c["version"] for c in page1["items"]] == [4]
    page2 = reader.get(
        f"/v1/devices/{dev}/calibrations",
        params={"status": "superseded", "limit": 1, "cursor": page1["next"]},
    ).json()
    assert [c["version"] for c in page2["items"]] == [2]
    items = {c["version"]: c for c in admin.list_all(f"/v1/devices/{dev}/calibrations")}
    since, until = items[2]["created_at"], items[3]["created_at"]
    r = reader.get(f"/v1/devices/{dev}/calibrations", params={"since": since, "until": until})
    assert [c["version"] for c in r.json()["items"]] == [3, 2]
    assert _ts(since) <= _ts(until)


def test_rejected_calibration_is_never_auto_activated(admin: Api, dev_id: str) -> None:
    m = measure(PlateGeom(9, 9, 10.0, 10.0), mirrored_v(), reps=3, noise_um=2.0, seed=33)
    admin.create_device(dev_id, "counts", {"preset": "scanner", "degree": 3, "max_s_r_um": 0.2})
    up = admin.upload(dev_id, m, measured_at=T1)
    cal = up["calibration"]
    assert cal["status"] == "rejected"
    assert admin.get(f"/v1/devices/{dev_id}").json()["active_version"] is None
    r = admin.post(f"/v1/devices/{dev_id}/transform/forward", json={"u": 0.0, "v": 0.0})
    assert_problem(r, 404)
    # explicit activate=true does not override the acceptance thresholds either
    c2 = admin.fit(dev_id, up["grid"]["id"], activate=True)
    assert c2["status"] == "rejected"
    assert_problem(admin.activate(dev_id, 1), 409)
    r = admin.activate(dev_id, 1, force="true")
    assert r.status_code == 200 and r.json()["status"] == "active"
    # a looser override is accepted and activated
    c3 = admin.fit(dev_id, up["grid"]["id"], {"max_s_r_um": 50.0})
    assert c3["status"] == "active"


def test_versions_have_no_gaps_under_concurrent_fits(
    operator: Api, admin: Api, dev_id: str
) -> None:
    m = measure(PlateGeom(7, 9, 15.0, 12.0), measuring_table(), reps=2, seed=34)
    admin.create_device(dev_id, "mm", {"preset": "measuring-table"})
    grid = operator.upload(dev_id, m, params={"fit": "false"})
    assert grid["calibration"] is None
    gid = grid["grid"]["id"]
    results: list[int] = []
    errors: list[str] = []

    def worker() -> None:
        with Api(operator.base, None) as api:
            api.http.headers.update(operator.http.headers)
            for _ in range(3):
                r = api.post(
                    f"/v1/devices/{dev_id}/calibrations",
                    json={"grid_id": gid, "activate": False},
                )
                if r.status_code == 201:
                    results.append(r.json()["version"])
                else:
                    errors.append(r.text)

    threads = [threading.Thread(target=worker) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors, errors[:3]
    assert sorted(results) == list(range(1, 19))


def test_etags_and_conditional_requests(admin: Api, reader: Api, dev_id: str) -> None:
    m = measure(PlateGeom(7, 9, 15.0, 12.0), measuring_table(), reps=2, seed=35)
    admin.create_device(dev_id, "mm", {"preset": "measuring-table"})
    up = admin.upload(dev_id, m, measured_at=T1)
    for path in (
        f"/v1/devices/{dev_id}/calibrations/1",
        f"/v1/devices/{dev_id}/calibrations/1/model",
        f"/v1/devices/{dev_id}/grids/{up['grid']['id']}",
    ):
        r = reader.get(path)
        assert r.status_code == 200
        etag = r.headers.get("ETag")
        assert etag, path
        r2 = reader.get(path, headers={"If-None-Match": etag})
        assert r2.status_code == 304, path
    # status is part of what a client sees: the calibration's ETag must change with it
    before = reader.get(f"/v1/devices/{dev_id}/calibrations/1").headers["ETag"]
    admin.upload(dev_id, m, measured_at=T2)  # v2 supersedes v1
    r = reader.get(f"/v1/devices/{dev_id}/calibrations/1", headers={"If-None-Match": before})
    assert r.status_code == 200 and r.json()["status"] == "superseded"


def _shifted(device: Device, dx_um: float, dy_um: float) -> Device:
    d = np.array([dx_um, dy_um]) * 1e-3
    return Device(device.name + "-shifted", device.unit, device.scale, lambda xy: device.fn(xy + d))


def _drift_device(admin: Api, dev_id: str, noise_um: float) -> PlateGeom:
    plate = PlateGeom(11, 13, 10.0, 8.0)
    dev = mirrored_v()
    admin.create_device(dev_id, "counts", {"preset": "scanner", "degree": 3})
    a = measure(plate, dev, reps=5, noise_um=noise_um, seed=36)
    b = measure(plate, _shifted(dev, 3.0, -4.0), reps=5, noise_um=noise_um, seed=37)
    admin.upload(dev_id, a, measured_at=T1)
    admin.upload(dev_id, b, measured_at=T2)
    return plate


def test_drift_between_versions(admin: Api, reader: Api, dev_id: str) -> None:
    plate = _drift_device(admin, dev_id, 0.0)
    r = reader.get(f"/v1/devices/{dev_id}/drift", params={"from": 1, "to": 2})
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["from"] == 1 and d["to"] == 2
    assert abs(d["rms_um"] - 5.0) < 0.05, d["rms_um"]
    assert abs(d["max_um"] - 5.0) < 0.1, d["max_um"]
    fx = np.array(d["field"]["x"], dtype=float)
    fy = np.array(d["field"]["y"], dtype=float)
    assert fx.shape == fy.shape == (plate.rows, plate.cols)
    mag = np.hypot(fx, fy)
    ok = np.isfinite(mag)
    assert ok.sum() > plate.rows * plate.cols // 2
    np.testing.assert_allclose(mag[ok], 5.0, atol=0.1)
    # B − A: B's correction is A's minus the shift
    np.testing.assert_allclose([fx[ok].mean(), fy[ok].mean()], [-3.0, 4.0], atol=0.05)
    same = reader.get(f"/v1/devices/{dev_id}/drift", params={"from": 2, "to": 2}).json()
    assert same["rms_um"] == 0.0 and same["max_um"] == 0.0
    assert_problem(reader.get(f"/v1/devices/{dev_id}/drift", params={"from": 1, "to": 9}), 404)
    assert_problem(reader.get(f"/v1/devices/{dev_id}/drift", params={"from": 1}), 422)


def test_drift_covers_the_whole_plate_for_a_small_shift(admin: Api, dev_id: str) -> None:
    plate = _drift_device(admin, dev_id, 0.5)
    d = admin.get(f"/v1/devices/{dev_id}/drift", params={"from": 1, "to": 2}).json()
    fx = np.array(d["field"]["x"], dtype=float)
    assert np.isfinite(fx).all(), f"{int(np.isnan(fx).sum())} of {fx.size} nodes missing"
    assert d.get("out_of_domain_nodes", 0) == 0
    assert d.get("compared_nodes", plate.rows * plate.cols) == plate.rows * plate.cols


def test_drift_flags_extrapolation_between_different_plates(admin: Api, dev_id: str) -> None:
    """Version B made on a smaller plate: A's outer nodes are outside B's domain and
    must be reported as such (or the request refused), not silently extrapolated."""
    dev = mirrored_v()
    admin.create_device(dev_id, "counts", {"preset": "scanner", "degree": 3})
    admin.upload(dev_id, measure(PlateGeom(13, 13, 10.0, 10.0), dev, reps=3, seed=38))
    admin.upload(dev_id, measure(PlateGeom(7, 9, 7.5, 6.0), dev, reps=3, seed=39))
    r = admin.get(f"/v1/devices/{dev_id}/drift", params={"from": 1, "to": 2})
    if r.status_code == 422:
        return  # a clear refusal is acceptable
    assert r.status_code == 200, r.text
    body = r.json()
    assert body.get("out_of_domain_nodes", 0) > 0, sorted(body)
    fx = np.array(body["field"]["x"], dtype=float)
    assert np.isnan(fx[0, 0]) and np.isnan(fx[-1, -1]) and np.isfinite(fx[6, 6])


def test_activation_overrides_profile_changes_and_idempotent_fits(admin: Api, dev_id: str) -> None:
    admin.create_device(dev_id, "mm", {"preset": "measuring-table", "auto_activate": False})
    m = measure(PlateGeom(7, 9, 15.0, 12.0), measuring_table(), reps=2, seed=40)
    u1 = admin.upload(dev_id, m)
    assert u1["calibration"]["status"] == "candidate"
    assert admin.upload(dev_id, m, params={"activate": "true"})["calibration"]["status"] == "active"
    assert admin.upload(dev_id, m, params={"activate": "false"})["calibration"]["status"] == (
        "candidate"
    )
    gid = u1["grid"]["id"]
    assert admin.fit(dev_id, gid)["status"] == "candidate"
    assert admin.fit(dev_id, gid, activate=True)["status"] == "active"
    # a profile change is recorded and used by the next fit
    r = admin.patch(f"/v1/devices/{dev_id}", json={"profile": {"preset": "scanner", "degree": 2}})
    assert r.status_code == 200 and r.json()["resolved_params"]["degree"] == 2
    c = admin.fit(dev_id, gid)
    assert c["params"]["degree"] == 2 and c["status"] == "active"
    audit = admin.get(f"/v1/devices/{dev_id}/audit").json()["items"]
    assert any("profile" in e["action"] for e in audit), [e["action"] for e in audit]
    # the same Idempotency-Key replays the first fit instead of making a new version
    n = len(admin.list_all(f"/v1/devices/{dev_id}/calibrations"))
    h = {"Idempotency-Key": f"{dev_id}-fit"}
    a = admin.post(f"/v1/devices/{dev_id}/calibrations", json={"grid_id": gid}, headers=h)
    b = admin.post(f"/v1/devices/{dev_id}/calibrations", json={"grid_id": gid}, headers=h)
    assert a.status_code == b.status_code == 201
    assert a.json() == b.json()
    assert len(admin.list_all(f"/v1/devices/{dev_id}/calibrations")) == n + 1
    other = admin.post(
        f"/v1/devices/{dev_id}/calibrations", json={"grid_id": gid, "activate": False}, headers=h
    )
    assert_problem(other, (409, 422))
    # idempotent upload
    hu = {"Idempotency-Key": f"{dev_id}-up"}
    g1 = admin.post(f"/v1/devices/{dev_id}/grids", json=m.upload_json(), headers=hu)
    g2 = admin.post(f"/v1/devices/{dev_id}/grids", json=m.upload_json(), headers=hu)
    assert g1.status_code == g2.status_code == 201
    assert g1.json()["grid"]["id"] == g2.json()["grid"]["id"]


def test_device_and_grid_lists_paginate(admin: Api, dev_id: str) -> None:
    admin.create_device(dev_id, "mm", {"preset": "measuring-table"})
    m = measure(PlateGeom(7, 9, 15.0, 12.0), measuring_table(), reps=1, seed=41)
    for _ in range(5):
        admin.upload(dev_id, m, params={"fit": "false"})
    for path, limit in (("/v1/devices", 3), (f"/v1/devices/{dev_id}/grids", 2)):
        paged: list[str] = []
        cursor = None
        for _ in range(500):
            q: dict[str, Any] = {"limit": limit}
            if cursor:
                q["cursor"] = cursor
            page = admin.get(path, params=q).json()
            assert set(page) >= {"items", "next"}
            paged += [x["id"] for x in page["items"]]
            cursor = page["next"]
            if not cursor:
                break
        assert paged == [x["id"] for x in admin.list_all(path)]
        assert len(paged) == len(set(paged))
    assert len(admin.list_all(f"/v1/devices/{dev_id}/grids")) == 5
    dev = admin.get(f"/v1/devices/{dev_id}").json()
    assert {"id", "name", "description", "unit", "profile", "active_version"} <= set(dev)
