"""Fixtures shared by the service tests.

Storage and API tests take the ``backend`` fixture, parametrised over SQLite and
PostgreSQL (the latter only when ``CALIB_TEST_POSTGRES_URL`` is set). Each run —
each xdist worker — creates its own uniquely named PostgreSQL database and drops
it at the end; SQLite databases live in pytest's temporary directory. The schema
is always built by the real Alembic migrations.
"""

from __future__ import annotations

import itertools
import os
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, func, select, text
from sqlalchemy.engine import make_url

from app.core.config import Settings
from app.main import create_app
from app.models import Base
from app.numerics.plate import Measurement, Plate
from app.numerics.simulate import simulate_plate

PG_URL = os.environ.get("CALIB_TEST_POSTGRES_URL")
ADMIN_SECRET = "calib_test_admin_secret_0123456789"
ADMIN = {"Authorization": f"Bearer {ADMIN_SECRET}"}

BACKENDS = [
    "sqlite",
    pytest.param(
        "postgres",
        marks=[
            pytest.mark.postgres,
            pytest.mark.skipif(not PG_URL, reason="CALIB_TEST_POSTGRES_URL is not set"),
        ],
    ),
]


def create_pg_database() -> str:
    """A fresh, uniquely named database on the test server; returns its URL."""
    assert PG_URL
    name = f"calib_test_{os.getpid()}_{uuid.uuid4().hex[:8]}"
    admin = create_engine(PG_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    admin.dispose()
    return make_url(PG_URL).set(database=name).render_as_string(hide_password=False)


def drop_pg_database(url: str) -> None:
    assert PG_URL
    name = make_url(url).database
    admin = create_engine(PG_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


@pytest.fixture(scope="session", params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@pytest.fixture(scope="session")
def database_url(backend: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    if backend == "sqlite":
        yield f"sqlite:///{tmp_path_factory.mktemp('db') / 'calib.db'}"
        return
    url = create_pg_database()
    try:
        yield url
    finally:
        drop_pg_database(url)


def settings_for(database_url: str, **changes: Any) -> Settings:
    fields: dict[str, Any] = {
        "database_url": database_url,
        "admin_key": ADMIN_SECRET,
        "auto_migrate": True,
        "bootstrap_admin": False,
        "access_log": False,
        "max_body_bytes": 8 * 1024 * 1024,
        "max_batch_points": 200_000,
        "offload_points": 5_000,
    }
    fields.update(changes)
    return Settings(**fields)


@pytest.fixture(scope="session")
def client(database_url: str) -> Iterator[TestClient]:
    app = create_app(settings_for(database_url))
    with TestClient(app, raise_server_exceptions=False) as test_client:
        yield test_client


@dataclass(frozen=True)
class Keys:
    admin: dict[str, str]
    operator: dict[str, str]
    reader: dict[str, str]


@pytest.fixture(scope="session")
def keys(client: TestClient) -> Keys:
    made = {}
    for role in ("operator", "reader"):
        r = client.post("/v1/keys", json={"role": role, "label": f"test {role}"}, headers=ADMIN)
        assert r.status_code == 201, r.text
        made[role] = {"Authorization": f"Bearer {r.json()['secret']}"}
    return Keys(admin=ADMIN, operator=made["operator"], reader=made["reader"])


_ids = itertools.count()


def unique_id(prefix: str = "dev") -> str:
    return f"{prefix}-{os.getpid()}-{next(_ids)}-{uuid.uuid4().hex[:6]}"


def make_device(client: TestClient, profile: dict[str, Any] | None = None, **fields: Any) -> str:
    device_id = unique_id()
    body = {
        "id": device_id,
        "name": "test device",
        "unit": "mm",
        "profile": profile or {},
        **fields,
    }
    r = client.post("/v1/devices", json=body, headers=ADMIN)
    assert r.status_code == 201, r.text
    return device_id


@cache
def simulated(
    rows: int = 9, cols: int = 11, repetitions: int = 5, seed: int = 0, missing_corner: bool = False
) -> Measurement:
    plate = Plate(rows, cols, 10.0, 10.0)
    return simulate_plate(
        plate, repetitions=repetitions, seed=seed, missing_corner=missing_corner
    ).measurement


def nested(measurement: Measurement) -> list[Any]:
    from app.grids.service import nested_measured

    return nested_measured(measurement.samples)


def upload_body(measurement: Measurement, **extra: Any) -> dict[str, Any]:
    return {"plate": measurement.plate.to_dict(), "measured": nested(measurement), **extra}


def upload(
    client: TestClient,
    device_id: str,
    measurement: Measurement | None = None,
    headers: dict[str, str] | None = None,
    params: dict[str, Any] | None = None,
    **extra: Any,
) -> Any:
    measurement = measurement or simulated()
    r = client.post(
        f"/v1/devices/{device_id}/grids",
        json=upload_body(measurement, **extra),
        headers=headers or ADMIN,
        params=params,
    )
    assert r.status_code == 201, r.text
    return r.json()


def table_counts(database_url: str) -> dict[str, int]:
    engine = create_engine(database_url)
    try:
        with engine.connect() as conn:
            return {
                name: int(conn.scalar(select(func.count()).select_from(table)) or 0)
                for name, table in Base.metadata.tables.items()
            }
    finally:
        engine.dispose()
