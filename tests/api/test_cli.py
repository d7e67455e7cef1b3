from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import create_engine, text

from app.__main__ import main
from app.core.config import get_settings
from app.core.migrate import head_revision


@pytest.fixture
def cli_database(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    url = f"sqlite:///{tmp_path / 'cli.db'}"
    monkeypatch.setenv("DATABASE_URL", url)
    get_settings.cache_clear()
    yield url
    get_settings.cache_clear()


def test_migrate_then_manage_keys(cli_database: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["migrate"]) == 0
    assert capsys.readouterr().out.startswith(f"schema at revision {head_revision()} ")
    assert main(["keys", "create", "operator", "--label", "line 3"]) == 0
    out = capsys.readouterr().out
    key_id = out.split("id:")[1].split()[0]
    secret = out.split("secret:")[1].split()[0]
    assert "(the secret is shown once; only its hash is stored)" in out
    assert main(["keys", "list"]) == 0
    listing = capsys.readouterr().out
    assert key_id in listing and "operator" in listing and secret not in listing
    assert main(["keys", "revoke", key_id]) == 0
    assert capsys.readouterr().out == f"revoked {key_id}\n"
    engine = create_engine(cli_database)
    with engine.connect() as conn:
        revoked = conn.execute(
            text("SELECT revoked_at FROM api_keys WHERE id = :k"), {"k": key_id}
        ).scalar()
    engine.dispose()
    assert revoked is not None


def test_demo_creates_an_active_calibration(
    cli_database: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["demo"]) == 0
    out = capsys.readouterr().out
    assert "Demo device 'demo-scanner': calibration version 1 (poly," in out
    assert "curl -s -X POST http://127.0.0.1:8000/v1/devices/demo-scanner/transform/forward" in out
    # The simulated film scanner reads counts (1000 per mm around 100 000), not mm.
    engine = create_engine(cli_database)
    with engine.connect() as conn:
        unit = conn.execute(text("SELECT unit FROM devices WHERE id = 'demo-scanner'")).scalar()
    engine.dispose()
    assert unit == "counts"
