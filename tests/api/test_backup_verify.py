"""``python -m app backup PATH`` and ``python -m app verify``: a consistent online copy of
SQLite (PostgreSQL: how to), and every stored grid and model checked against its hash."""

from __future__ import annotations

import sqlite3
import struct
import threading
from collections.abc import Iterator
from pathlib import Path

import orjson
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text

from app.__main__ import main
from app.core.config import get_settings
from app.main import create_app
from tests.conftest import (
    ADMIN,
    BACKENDS,
    create_pg_database,
    drop_pg_database,
    make_device,
    settings_for,
    simulated,
    upload,
)


@pytest.fixture(params=BACKENDS)
def fresh_url(
    request: pytest.FixtureRequest, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> Iterator[str]:
    """A database of its own (these tests damage it on purpose), named by DATABASE_URL."""
    url = (
        f"sqlite:///{tmp_path / 'calib.db'}" if request.param == "sqlite" else create_pg_database()
    )
    monkeypatch.setenv("DATABASE_URL", url)
    get_settings.cache_clear()
    try:
        yield url
    finally:
        get_settings.cache_clear()
        if request.param != "sqlite":
            drop_pg_database(url)


def populate(url: str) -> str:
    """Two devices: one with three versions (v1 active, then v2, then a rollback to v1)."""
    with TestClient(create_app(settings_for(url))) as client:
        device = make_device(client, {"degree": 2})
        for seed in (1, 2, 3):
            upload(client, device, simulated(seed=seed), params={"activate": "false"})
        for version in (1, 2, 1):
            r = client.post(f"/v1/devices/{device}/calibrations/{version}/activate", headers=ADMIN)
            assert r.status_code == 200, r.text
        upload(client, make_device(client, {"degree": 2}), simulated(seed=4))
    return device


def execute(url: str, sql: str, **params: object) -> None:
    engine = create_engine(url)
    with engine.begin() as conn:
        conn.execute(text(sql), params)
    engine.dispose()


def verify_output(capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    status = main(["verify"])
    captured = capsys.readouterr()
    return status, captured.out + captured.err


def test_a_sound_database_verifies(fresh_url: str, capsys: pytest.CaptureFixture[str]) -> None:
    populate(fresh_url)
    status, out = verify_output(capsys)
    assert status == 0, out
    assert out == "verified 4 grids, 4 calibrations, 2 devices: no problem found\n"


def test_corrupted_rows_gaps_and_a_wrong_active_are_each_reported(
    fresh_url: str, capsys: pytest.CaptureFixture[str]
) -> None:
    device = populate(fresh_url)
    engine = create_engine(fresh_url)
    with engine.connect() as conn:
        grid_id, samples = conn.execute(
            text("SELECT id, samples FROM grids WHERE device_id = :d ORDER BY id LIMIT 1"),
            {"d": device},
        ).one()
        model = conn.execute(
            text("SELECT model FROM calibrations WHERE device_id = :d AND version = 2"),
            {"d": device},
        ).scalar_one()
    engine.dispose()
    # One reading moved by 1 µm-ish: the bytes still decode, the hash no longer matches.
    value = struct.unpack_from("<d", samples, 16)[0]
    damaged = bytes(samples[:16]) + struct.pack("<d", value + 1e-3) + bytes(samples[24:])
    execute(fresh_url, "UPDATE grids SET samples = :s WHERE id = :g", s=damaged, g=grid_id)
    doc = model if isinstance(model, dict) else orjson.loads(model)
    doc["format"] = doc["format"] + " "  # any change of the stored document
    json_param = ":m" if fresh_url.startswith("sqlite") else "CAST(:m AS json)"
    execute(
        fresh_url,
        f"UPDATE calibrations SET model = {json_param} WHERE device_id = :d AND version = 2",
        m=orjson.dumps(doc).decode(),
        d=device,
    )
    execute(
        fresh_url,
        "UPDATE calibrations SET version = 7 WHERE device_id = :d AND version = 3",
        d=device,
    )
    execute(
        fresh_url,
        "UPDATE calibrations SET status = 'superseded' WHERE device_id = :d AND version = 1",
        d=device,
    )
    status, out = verify_output(capsys)
    assert status == 1
    lines = out.splitlines()
    assert lines[0] == "checked 4 grids, 4 calibrations, 2 devices: 5 problems"
    assert lines[1].startswith(f"  - grid {grid_id} of device {device!r}: content does not match")
    assert lines[2].startswith(f"  - calibration 2 of device {device!r}: content does not match")
    # The hash binds the version too: a renumbered row is caught twice.
    assert lines[3].startswith(f"  - calibration 7 of device {device!r}: content does not match")
    assert lines[4] == (
        f"  - device {device!r}: versions are not 1…3 without gaps or duplicates "
        "(missing [3, 4, 5, 6], 0 duplicated)"
    )
    assert lines[5] == f"  - device {device!r}: the latest activation is of 1, not active"
    assert len(lines) == 6


def test_verify_refuses_an_outdated_schema(
    fresh_url: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["migrate", "0001"]) == 0
    capsys.readouterr()
    status, out = verify_output(capsys)
    assert status == 1
    assert out.startswith("database schema is at revision 0001, the code needs 0002")


def test_backup_is_a_consistent_copy_while_writers_go_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    url = f"sqlite:///{tmp_path / 'live.db'}"
    monkeypatch.setenv("DATABASE_URL", url)
    get_settings.cache_clear()
    populate(url)
    stop = threading.Event()

    def write_meanwhile() -> None:  # another process's writer, as far as SQLite knows
        conn = sqlite3.connect(tmp_path / "live.db", timeout=30)
        while not stop.is_set():
            conn.execute(
                "INSERT INTO audit_events (action, at, data) VALUES ('test.write', "
                "'2025-01-01 00:00:00', '{}')"
            )
            conn.commit()
        conn.close()

    writer = threading.Thread(target=write_meanwhile)
    writer.start()
    try:
        target = tmp_path / "backup.db"
        assert main(["backup", str(target)]) == 0
    finally:
        stop.set()
        writer.join()
    out = capsys.readouterr().out
    assert out.startswith(f"backed up {url} to {target} (") and out.endswith("integrity ok)\n")
    assert main(["backup", str(target)]) == 1  # never overwrites by accident
    assert "exists" in capsys.readouterr().err
    # The copy is a complete, self-contained database that verifies on its own.
    assert not Path(f"{target}-wal").exists()
    monkeypatch.setenv("DATABASE_URL", f"sqlite:///{target}")
    get_settings.cache_clear()
    status, report = verify_output(capsys)
    assert status == 0, report
    with sqlite3.connect(target) as conn:
        assert conn.execute("PRAGMA integrity_check").fetchone() == ("ok",)
        assert conn.execute("SELECT count(*) FROM calibrations").fetchone() == (4,)
    get_settings.cache_clear()


def test_backup_of_postgresql_says_how(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("DATABASE_URL", "postgresql+psycopg://calib:s3cret@db.example:5432/calib")
    get_settings.cache_clear()
    try:
        assert main(["backup", "calib.dump"]) == 2
    finally:
        get_settings.cache_clear()
    out = capsys.readouterr().out
    assert (
        "pg_dump --format=custom --file=calib.dump 'postgresql://calib:***@db.example:5432/calib'"
        in out
    )
    assert "s3cret" not in out and "pg_restore" in out
