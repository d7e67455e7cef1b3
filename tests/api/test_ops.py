from __future__ import annotations

import re
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.core.db import make_engine
from app.core.migrate import SchemaOutdatedError, current_revision, head_revision, upgrade
from app.main import create_app
from tests.conftest import Keys, make_device, settings_for, upload


def test_health_and_readiness(client: TestClient) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json() == {"status": "ready"}


def test_metrics_count_requests_by_route_template(client: TestClient, keys: Keys) -> None:
    device = make_device(client, {"degree": 2})
    upload(client, device)
    for _ in range(3):
        client.post(
            f"/v1/devices/{device}/transform/forward",
            json={"u": 1e5, "v": 1e5},
            headers=keys.reader,
        )
    client.post(
        f"/v1/devices/{device}/transform/forward",
        json={"points": [[1e5, 1e5]] * 4},
        headers=keys.reader,
    )
    text = client.get("/metrics").text
    route = "/v1/devices/{device_id}/transform/forward"
    assert f'calib_http_requests_total{{method="POST",route="{route}",status="200"}}' in text
    assert (
        f'calib_http_request_duration_seconds_bucket{{le="0.01",method="POST",route="{route}"}}'
        in text
    )
    assert 'calib_transforms_total{direction="forward",encoding="json"}' in text
    assert 'calib_transform_points_total{direction="forward"}' in text
    assert 'calib_fits_total{method="poly",outcome="accepted"}' in text
    # raw paths never become labels: the device id is only the label of the per-device gauges
    per_device = f'{{device="{device}"}}'
    assert device not in text.replace(per_device, "")
    assert f"calib_active_calibration_age_seconds{per_device} " in text


def test_openapi_documents_every_endpoint_with_examples(client: TestClient) -> None:
    schema = client.get("/openapi.json").json()
    paths = schema["paths"]
    for path in (
        "/v1/devices",
        "/v1/devices/{device_id}",
        "/v1/devices/{device_id}/grids",
        "/v1/devices/{device_id}/grids/{grid_id}",
        "/v1/devices/{device_id}/calibrations",
        "/v1/devices/{device_id}/calibrations/{version}",
        "/v1/devices/{device_id}/calibrations/{version}/model",
        "/v1/devices/{device_id}/calibrations/{version}/plots/{filename}",
        "/v1/devices/{device_id}/calibrations/{version}/activate",
        "/v1/devices/{device_id}/drift",
        "/v1/devices/{device_id}/selection",
        "/v1/devices/{device_id}/transform/forward",
        "/v1/devices/{device_id}/transform/inverse",
        "/v1/keys",
        "/v1/keys/{key_id}",
        "/healthz",
        "/readyz",
        "/metrics",
    ):
        assert path in paths, path
    components = schema["components"]["schemas"]

    def has_example(obj: object, seen: tuple[str, ...] = ()) -> bool:
        text = str(obj)
        if "example" in text:
            return True
        refs = re.findall(r"#/components/schemas/(\w+)", text)
        return any(has_example(components.get(r, {}), (*seen, r)) for r in refs if r not in seen)

    for path, operations in paths.items():
        for method, op in operations.items():
            assert op.get("summary") and op.get("description"), (method, path)
            success = {k: v for k, v in op["responses"].items() if k.startswith("2")}
            assert has_example(op.get("requestBody", {})) or has_example(success), (method, path)
    assert client.get("/docs").status_code == 200


def test_service_refuses_an_outdated_schema(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'old.db'}"
    app = create_app(settings_for(url, auto_migrate=False))
    with pytest.raises(SchemaOutdatedError) as info, TestClient(app):
        pass
    assert str(info.value) == (
        f"database schema is at revision none (empty database), the code needs "
        f"{head_revision()}: run `python -m app migrate` or start with CALIB_AUTO_MIGRATE=true"
    )
    engine = make_engine(url)
    upgrade(engine)
    assert current_revision(engine) == head_revision()
    engine.dispose()
    with TestClient(create_app(settings_for(url, auto_migrate=False))) as client:
        assert client.get("/readyz").status_code == 200


def test_first_run_prints_an_admin_key_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    url = f"sqlite:///{tmp_path / 'first.db'}"
    settings = settings_for(url, admin_key=None, bootstrap_admin=True)
    with TestClient(create_app(settings)):
        pass
    printed = capsys.readouterr().err
    assert "First run: created admin key key_" in printed
    secret = printed.split("secret: ")[1].split()[0]
    with TestClient(create_app(settings)) as client:
        assert "First run" not in capsys.readouterr().err
        r = client.get("/v1/keys", headers={"Authorization": f"Bearer {secret}"})
        assert r.status_code == 200
        assert [k["role"] for k in r.json()["items"]] == ["admin"]


def test_migrations_match_the_models(client: TestClient, database_url: str) -> None:
    """`alembic check`: the migrated schema is exactly what the ORM models describe."""
    from alembic import command

    from app.core.migrate import alembic_config

    command.check(alembic_config(database_url))  # raises if an upgrade would change anything


def test_readiness_fails_when_the_schema_falls_behind(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'behind.db'}"
    with TestClient(create_app(settings_for(url))) as client:
        assert client.get("/readyz").status_code == 200
        engine = make_engine(url)
        from alembic import command

        from app.core.migrate import alembic_config

        command.downgrade(alembic_config(url), "base")
        engine.dispose()
        r = client.get("/readyz")
        assert r.status_code == 503
        assert r.headers["content-type"] == "application/problem+json"
        assert r.json()["detail"] == (
            f"database schema is at revision none (empty database), the code needs "
            f"{head_revision()}: run `python -m app migrate` or start with "
            "CALIB_AUTO_MIGRATE=true"
        )
        assert client.get("/healthz").status_code == 200
