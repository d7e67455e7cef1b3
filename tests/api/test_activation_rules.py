"""Which calibration applies when (issue 9, item 5) and who may activate by fitting (item 6).

The rule: every activation of a calibration claims every time from its valid_from on;
where claims overlap the latest activation wins. ``at=T`` uses the calibration of the
latest activation whose valid_from ≤ T, and the active calibration is the one that
applies now.
"""

from __future__ import annotations

import random
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, func, select
from sqlalchemy.orm import Session

from app.audit.models import AuditEvent
from app.calibrations import service
from app.calibrations.models import Activation, Calibration
from app.core.migrate import upgrade
from app.devices.models import Device
from app.grids.models import Grid
from app.numerics.plate import Plate
from app.numerics.simulate import simulate_plate
from tests.conftest import (
    ADMIN,
    BACKENDS,
    Keys,
    create_pg_database,
    drop_pg_database,
    make_device,
    simulated,
    table_counts,
    upload,
)

D = datetime(2025, 3, 2, 9, 0, tzinfo=UTC)
DAY = timedelta(days=1)


def iso(moment: datetime) -> str:
    return moment.isoformat().replace("+00:00", "Z")


def parse(text: str | None) -> datetime | None:
    return None if text is None else datetime.fromisoformat(text.replace("Z", "+00:00"))


def used_version(client: TestClient, keys: Keys, device: str, at: datetime | None = None) -> Any:
    params = {} if at is None else {"at": iso(at)}
    r = client.post(
        f"/v1/devices/{device}/transform/forward",
        json={"u": 1e5, "v": 1e5},
        params=params,
        headers=keys.reader,
    )
    if r.status_code == 404:
        return None
    assert r.status_code == 200, r.text
    return r.json()["version"]


def fit(
    client: TestClient,
    device: str,
    grid_id: str,
    valid_from: datetime,
    headers: dict[str, str] = ADMIN,
    **body: Any,
) -> Any:
    r = client.post(
        f"/v1/devices/{device}/calibrations",
        json={"grid_id": grid_id, "valid_from": iso(valid_from), "activate": False, **body},
        headers=headers,
    )
    assert r.status_code == 201, r.text
    return r.json()


def activate(client: TestClient, device: str, version: int) -> Any:
    r = client.post(f"/v1/devices/{device}/calibrations/{version}/activate", headers=ADMIN)
    assert r.status_code == 200, r.text
    return r.json()


def stored_grid(client: TestClient, device: str, seed: int = 1) -> str:
    out = upload(client, device, simulated(seed=seed), params={"fit": "false"}, measured_at=iso(D))
    return str(out["grid"]["id"])


# ----------------------------------------------------------------------------- item 5


def test_activating_an_older_calibration_makes_it_apply_now(client: TestClient, keys: Keys) -> None:
    """The issue's case: v2, valid from the day before v1, is activated after v1."""
    device = make_device(client, {"degree": 2, "auto_activate": False})
    grid = stored_grid(client, device)
    assert fit(client, device, grid, D)["version"] == 1
    first = activate(client, device, 1)
    assert first["covers"] == [{"from": iso(D), "until": None}] and first["replaces"] == []
    assert fit(client, device, grid, D - DAY)["version"] == 2
    second = activate(client, device, 2)
    assert second["status"] == "active"
    assert second["covers"] == [{"from": iso(D - DAY), "until": None}]
    assert second["replaces"] == [{"version": 1, "from": iso(D), "until": None}]
    now = datetime.now(UTC)
    assert used_version(client, keys, device) == used_version(client, keys, device, now) == 2
    assert used_version(client, keys, device, D + timedelta(hours=1)) == 2
    assert used_version(client, keys, device, D - timedelta(hours=12)) == 2
    assert used_version(client, keys, device, D - 2 * DAY) is None

    rollback = activate(client, device, 1)  # v1 claims [D, ∞) again; v2 keeps the day before
    assert rollback["covers"] == [{"from": iso(D), "until": None}]
    assert rollback["replaces"] == [{"version": 2, "from": iso(D), "until": None}]
    assert used_version(client, keys, device) == used_version(client, keys, device, now) == 1
    assert used_version(client, keys, device, D - timedelta(hours=12)) == 2
    again = activate(client, device, 1)  # the active one: nothing changes
    assert again["covers"] == [{"from": iso(D), "until": None}] and again["replaces"] == []


def test_intervals_of_validity_follow_the_latest_activation(client: TestClient, keys: Keys) -> None:
    """Random activation orders against the rule written plainly: at T, the latest
    activation with since ≤ T; and at=now is always the active version."""
    rng = random.Random(9)
    device = make_device(client, {"degree": 2, "auto_activate": False})
    grid = stored_grid(client, device)
    since = {v: D + timedelta(days=d) for v, d in zip((1, 2, 3, 4), (0, 10, 5, 10), strict=True)}
    for version in since:
        assert fit(client, device, grid, since[version])["version"] == version
    probes = [D - DAY, D, D + 4 * DAY, D + 5 * DAY, D + 7 * DAY, D + 10 * DAY, D + 30 * DAY]
    history: list[int] = []
    for version in [rng.choice(list(since)) for _ in range(8)]:
        answer = activate(client, device, version)
        if not history or history[-1] != version:
            history.append(version)

        def expected(moment: datetime) -> int | None:
            return next((v for v in reversed(history) if since[v] <= moment), None)

        for moment in probes:
            assert used_version(client, keys, device, moment) == expected(moment), (history, moment)
        assert used_version(client, keys, device, datetime.now(UTC)) == version
        assert used_version(client, keys, device) == version
        for period in answer["covers"]:
            start, end = parse(period["from"]), parse(period["until"])
            assert start is not None and expected(start) == version
            assert end is None or expected(end) != version
        for period in answer["replaces"]:
            start = parse(period["from"])
            assert start is not None and start >= since[version]


def test_a_validity_still_to_come_cannot_be_activated(client: TestClient, keys: Keys) -> None:
    device = make_device(client, {"degree": 2, "auto_activate": False})
    grid = stored_grid(client, device)
    tomorrow = datetime.now(UTC) + DAY
    assert fit(client, device, grid, tomorrow)["status"] == "candidate"
    r = client.post(f"/v1/devices/{device}/calibrations/1/activate", headers=ADMIN)
    assert r.status_code == 409
    assert "which is still to come" in r.json()["detail"]
    r = client.post(
        f"/v1/devices/{device}/calibrations",
        json={"grid_id": grid, "valid_from": iso(tomorrow), "activate": True},
        headers=ADMIN,
    )
    assert r.status_code == 422
    assert r.json()["errors"][0]["field"] == "valid_from"
    assert "is still to come" in r.json()["detail"]
    versions = client.get(f"/v1/devices/{device}/calibrations", headers=keys.reader).json()
    assert [c["version"] for c in versions["items"]] == [1]


def test_the_device_page_shows_the_intervals(client: TestClient, keys: Keys) -> None:
    from tests.ui.conftest import sign_in

    device = make_device(client, {"degree": 2, "auto_activate": False})
    grid = stored_grid(client, device)
    fit(client, device, grid, D)
    fit(client, device, grid, D + 3 * DAY)
    fit(client, device, grid, D + 6 * DAY)
    for version in (1, 3, 2):
        activate(client, device, version)
    web = sign_in(client, keys.reader["Authorization"].removeprefix("Bearer "))
    page = web.get(f"/ui/devices/{device}")
    assert page.status_code == 200
    table = page.text.split('id="validity"')[1].split("</table>")[0]
    rows = [
        (row.split("<time")[1].split(">")[1].split("<")[0], row.split(">v")[1].split("<")[0])
        for row in table.split("<tr>")[2:]
    ]
    # v2 (D+3) came last and claims [D+3, ∞); v3's claim from D+6 is gone; v1 keeps [D, D+3).
    assert rows == [("2025-03-05 09:00 UTC", "2"), ("2025-03-02 09:00 UTC", "1")]
    assert "open-ended (now)" in table
    assert "no period left" in page.text  # v3 was active once


# ----------------------------------------------------------------------------- item 6


def test_an_operator_activates_only_where_the_profile_allows(
    client: TestClient, keys: Keys, database_url: str
) -> None:
    locked = make_device(client, {"degree": 2, "auto_activate": False})
    grid = stored_grid(client, locked)
    before = table_counts(database_url)
    r = client.post(
        f"/v1/devices/{locked}/calibrations",
        json={"grid_id": grid, "activate": True},
        headers=keys.operator,
    )
    assert r.status_code == 403
    assert r.json()["detail"].startswith(
        f"activating a calibration is an admin's act: the profile of device {locked!r} does not "
        "set auto_activate"
    )
    # An override of auto_activate is the same request in other words.
    r = client.post(
        f"/v1/devices/{locked}/calibrations",
        json={"grid_id": grid, "params": {"auto_activate": True}},
        headers=keys.operator,
    )
    assert r.status_code == 403
    r = client.post(
        f"/v1/devices/{locked}/grids",
        json=upload_json(),
        params={"activate": "true"},
        headers=keys.operator,
    )
    assert r.status_code == 403
    assert table_counts(database_url) == before  # nothing was written
    # Without asking, the operator's fit is stored as a candidate; the admin may activate.
    assert fit(client, locked, grid, D, headers=keys.operator)["status"] == "candidate"
    r = client.post(
        f"/v1/devices/{locked}/calibrations",
        json={"grid_id": grid, "activate": True},
        headers=ADMIN,
    )
    assert r.status_code == 201 and r.json()["status"] == "active"

    open_device = make_device(client, {"degree": 2})  # auto_activate: true by default
    out = upload(client, open_device, headers=keys.operator, params={"activate": "true"})
    assert out["calibration"]["status"] == "active"
    assert out["calibration"]["covers"][0]["until"] is None


def test_an_operator_cannot_activate_past_the_profiles_thresholds(
    client: TestClient, keys: Keys, database_url: str
) -> None:
    strict = make_device(client, {"degree": 2, "max_s_r_um": 1e-6})
    grid = stored_grid(client, strict)
    before = table_counts(database_url)
    r = client.post(
        f"/v1/devices/{strict}/calibrations",
        json={"grid_id": grid, "activate": True},
        headers=keys.operator,
    )
    assert r.status_code == 403
    detail = r.json()["detail"]
    assert "may activate only a calibration that passes the thresholds" in detail
    assert "exceeds max_s_r_um 1e-06" in detail
    # Loosening the thresholds in the request does not loosen the profile's.
    r = client.post(
        f"/v1/devices/{strict}/calibrations",
        json={"grid_id": grid, "activate": True, "params": {"max_s_r_um": 1000.0}},
        headers=keys.operator,
    )
    assert r.status_code == 403
    assert table_counts(database_url) == before
    # Not asking: stored, never activated (rejected by the profile, or a mere candidate when
    # the request's own thresholds pass).
    out = upload(client, strict, headers=keys.operator, measured_at=iso(D))
    assert out["calibration"]["status"] == "rejected"
    loose = fit(client, strict, grid, D, headers=keys.operator, params={"max_s_r_um": 1000.0})
    loose_again = client.post(
        f"/v1/devices/{strict}/calibrations",
        json={"grid_id": grid, "params": {"max_s_r_um": 1000.0}},
        headers=keys.operator,
    ).json()
    assert loose["status"] == loose_again["status"] == "candidate"
    assert used_version(client, keys, strict) is None  # nothing is active


def test_operator_upload_in_the_browser_follows_the_same_rule(
    client: TestClient, keys: Keys
) -> None:
    from tests.ui.conftest import csrf_of, sign_in

    device = make_device(client, {"degree": 2, "auto_activate": False})
    web = sign_in(client, keys.operator["Authorization"].removeprefix("Bearer "))
    form = web.get(f"/ui/devices/{device}/upload")
    body = upload_json_bytes()
    r = web.post(
        f"/ui/devices/{device}/upload",
        data={"csrf_token": csrf_of(form.text), "activate": "yes"},
        files={"plate_file": ("plate.json", body, "application/json")},
    )
    assert r.status_code == 403
    assert "admin&#39;s act" in r.text or "admin's act" in r.text


def upload_json() -> dict[str, Any]:
    from tests.conftest import upload_body

    return dict(upload_body(simulated(seed=5)))


def upload_json_bytes() -> bytes:
    import orjson

    return orjson.dumps(upload_json())


# ----------------------------------------------------------------------------- migration


@pytest.fixture(params=BACKENDS)
def empty_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'old.db'}"
        return
    url = create_pg_database()
    try:
        yield url
    finally:
        drop_pg_database(url)


def test_migration_builds_the_intervals_from_the_audit_log(empty_url: str) -> None:
    """A database made at revision 0001 — v1, v2 (valid earlier), rollback to v1 — then
    upgraded: the activations are the audit log's, and at=now agrees with the active one."""
    engine = create_engine(empty_url)
    upgrade(engine, "0001")
    plate = Plate(3, 3, 10.0, 10.0)
    samples = simulate_plate(plate, repetitions=1, seed=0).measurement.samples
    t0 = datetime(2025, 1, 1, tzinfo=UTC)
    with Session(engine) as session:
        session.add_all([Device(id="old", name="old", unit="mm", profile={})])
        session.add_all([Device(id="bare", name="bare", unit="mm", profile={})])
        session.flush()
        for device in ("old", "bare"):
            session.add(
                Grid(
                    id=f"g-{device}",
                    device_id=device,
                    rows=3,
                    cols=3,
                    step_x=10.0,
                    step_y=10.0,
                    repetitions=1,
                    n_missing=0,
                    measured_at=t0,
                    samples=samples.tobytes(),
                    content_hash="0" * 64,
                    stability={},
                    created_at=t0,
                )
            )
        session.flush()
        valid = {1: t0 + 10 * DAY, 2: t0 + 5 * DAY, 3: t0 + 20 * DAY}
        status = {1: "active", 2: "superseded", 3: "candidate"}
        for version, valid_from in valid.items():
            session.add(calibration_row("old", version, valid_from, status[version], t0))
        session.add(calibration_row("bare", 1, t0, "active", t0))  # no audit event at all
        session.flush()
        for n, (src, dst) in enumerate(((None, 1), (1, 2), (2, 1))):
            session.add(
                AuditEvent(
                    device_id="old",
                    action="calibration.activate",
                    actor="key_x",
                    at=t0 + (30 + n) * DAY,
                    data={"from_version": src, "to_version": dst},
                )
            )
        session.commit()
    upgrade(engine)
    with Session(engine) as session:
        rows = session.execute(
            select(Activation.device_id, Calibration.version, Activation.since)
            .join(Calibration, Calibration.id == Activation.calibration_id)
            .order_by(Activation.id)
        ).all()
        assert [(d, v, s) for d, v, s in rows] == [
            ("old", 1, valid[1]),
            ("old", 2, valid[2]),
            ("old", 1, valid[1]),
            ("bare", 1, t0),
        ]
        now = datetime.now(UTC)
        assert service.resolve_at(session, "old", now).version == 1
        assert service.resolve_at(session, "old", t0 + 7 * DAY).version == 2
        assert service.resolve_at(session, "bare", now).version == 1
        periods = service.validity(session, "old")
        assert [(p.version, p.start, p.end) for p in periods] == [
            (2, valid[2], valid[1]),
            (1, valid[1], None),
        ]
    upgrade(engine, "head")  # idempotent
    from alembic import command

    from app.core.migrate import alembic_config

    command.downgrade(alembic_config(empty_url), "0001")
    with Session(engine) as session:
        assert session.scalar(select(func.count()).select_from(Calibration)) == 4
    upgrade(engine)
    with Session(engine) as session:
        assert session.scalar(select(func.count()).select_from(Activation)) == 4
    engine.dispose()


def calibration_row(
    device: str, version: int, valid_from: datetime, status: str, t0: datetime
) -> Calibration:
    return Calibration(
        device_id=device,
        version=version,
        grid_id=f"g-{device}",
        status=status,
        method="poly",
        params={},
        summary={},
        accepted=True,
        rejection_reasons=[],
        report={},
        model={},
        content_hash="0" * 64,
        valid_from=valid_from,
        created_at=t0,
        first_activated_at=t0 if status != "candidate" else None,
        activated_at=t0 if status != "candidate" else None,
    )


def test_an_activation_keeps_its_reason_in_the_audit_log(client: TestClient) -> None:
    device = make_device(client, {"preset": "scanner"})
    upload(client, device, simulated(seed=1), params={"activate": "false"})
    upload(client, device, simulated(seed=2), params={"activate": "false"})
    long = "x" * 501
    r = client.post(
        f"/v1/devices/{device}/calibrations/1/activate", params={"reason": long}, headers=ADMIN
    )
    assert r.status_code == 422
    assert r.json()["detail"] == "reason must be at most 500 characters, got 501"
    assert r.json()["errors"] == [{"field": "query.reason", "message": "at most 500 characters"}]
    assert client.get(f"/v1/devices/{device}", headers=ADMIN).json()["active_version"] is None
    r = client.post(
        f"/v1/devices/{device}/calibrations/1/activate",
        params={"reason": "  first plate after the lamp change  "},
        headers=ADMIN,
    )
    assert r.status_code == 200
    r = client.post(f"/v1/devices/{device}/calibrations/2/activate", headers=ADMIN)
    assert r.status_code == 200
    events = client.get(f"/v1/devices/{device}/audit", headers=ADMIN).json()["items"]
    activations = [e["data"] for e in events if e["action"] == "calibration.activate"]
    assert activations == [
        {"from_version": 1, "to_version": 2, "rollback": False, "forced": False, "reason": None},
        {
            "from_version": None,
            "to_version": 1,
            "rollback": False,
            "forced": False,
            "reason": "first plate after the lamp change",
        },
    ]
