"""A change wins over the caches of the process that made it (issue 9, item 2): with clients
busy on a key or a device, every request that starts after the revocation's or the
activation's 200 sees it, and a lookup started before the change cannot write the old
answer back after it. The time to live is long here (60 s): a stale entry would show."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import text
from sqlalchemy.orm import Session

from app.calibrations import service as calibrations
from app.core.invalidation import StampedTtlCache, Topic, after_commit
from app.main import create_app
from app.transforms_api import service as transforms
from tests.conftest import ADMIN, make_device, settings_for, simulated, upload

TTL = 60.0


@pytest.fixture
def app_client(tmp_path: Path) -> Iterator[TestClient]:
    settings = settings_for(f"sqlite:///{tmp_path / 'caches.db'}", active_cache_seconds=TTL)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        yield client


def test_stamped_cache_drops_a_write_that_started_before_an_invalidation() -> None:
    cache: StampedTtlCache[int] = StampedTtlCache(TTL)
    stamp = cache.stamp()
    cache.invalidate("a")
    cache.put("a", 1, stamp)
    assert cache.lookup("a") == ("miss", None)
    cache.put("a", 2, cache.stamp())
    assert cache.lookup("a") == ("fresh", 2)
    cache.invalidate()
    assert cache.lookup("a") == ("miss", None)


def test_after_commit_waits_for_the_outermost_commit_and_forgets_on_rollback(
    app_client: TestClient,
) -> None:
    db: Any = app_client.app.state.db  # type: ignore[attr-defined]
    calls: list[str] = []
    with Session(db.engine) as session:
        session.execute(text("SELECT 1"))
        after_commit(session, lambda: calls.append("first"))
        with session.begin_nested():
            session.execute(text("SELECT 1"))
        assert calls == []  # a savepoint's release is not the commit
        session.commit()
        assert calls == ["first"]
        after_commit(session, lambda: calls.append("rolled back"))
        session.execute(text("SELECT 1"))
        session.rollback()
        session.commit()
    assert calls == ["first"]

    class Probe:
        def __init__(self) -> None:
            self.keys: list[Any] = []

        def invalidate(self, key: Any = None) -> None:
            self.keys.append(key)

    topic, probe = Topic("test"), Probe()
    topic.subscribe(probe)
    topic.invalidate("x")
    assert probe.keys == ["x"]
    del probe  # held weakly: a dropped cache is not kept alive
    topic.invalidate("y")


def forward(client: TestClient, device: str, headers: dict[str, str] = ADMIN) -> Any:
    return client.post(
        f"/v1/devices/{device}/transform/forward", json={"u": 1e5, "v": 1e5}, headers=headers
    )


def hammer(
    client: TestClient, request: Any, n_clients: int = 4
) -> tuple[threading.Event, list[tuple[float, Any]], list[threading.Thread]]:
    """``n_clients`` threads repeating ``request()``; each result with its start time."""
    stop = threading.Event()
    seen: list[tuple[float, Any]] = []
    lock = threading.Lock()

    def run() -> None:
        while not stop.is_set():
            started = time.monotonic()
            result = request()
            with lock:
                seen.append((started, result))

    threads = [threading.Thread(target=run) for _ in range(n_clients)]
    for t in threads:
        t.start()
    return stop, seen, threads


def test_activation_is_seen_by_every_request_after_its_answer(app_client: TestClient) -> None:
    client = app_client
    device = make_device(client, {"degree": 2})
    upload(client, device, simulated(seed=1))
    upload(client, device, simulated(seed=2))
    assert forward(client, device).json()["version"] == 2

    def version() -> Any:
        r = forward(client, device)
        return r.json()["version"] if r.status_code == 200 else r.status_code

    for target in (1, 2, 1):
        stop, seen, threads = hammer(client, version)
        time.sleep(0.2)
        r = client.post(f"/v1/devices/{device}/calibrations/{target}/activate", headers=ADMIN)
        answered = time.monotonic()
        assert r.status_code == 200, r.text
        time.sleep(0.3)
        stop.set()
        for t in threads:
            t.join()
        after = [v for started, v in seen if started > answered]
        assert after and set(after) == {target}, seen[-20:]


def test_revocation_is_seen_by_every_request_after_its_answer(app_client: TestClient) -> None:
    client = app_client
    created = client.post("/v1/keys", json={"role": "reader"}, headers=ADMIN).json()
    key = {"Authorization": f"Bearer {created['secret']}"}
    stop, seen, threads = hammer(client, lambda: client.get("/v1/devices", headers=key).status_code)
    time.sleep(0.2)
    r = client.delete(f"/v1/keys/{created['id']}", headers=ADMIN)
    answered = time.monotonic()
    assert r.status_code == 200
    time.sleep(0.3)
    stop.set()
    for t in threads:
        t.join()
    assert 200 in {code for started, code in seen if started < answered}
    after = [code for started, code in seen if started > answered]
    assert after and set(after) == {401}


def test_a_lookup_started_before_an_activation_does_not_write_it_back(
    app_client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The background revalidation reads the old active version, the activation commits,
    then the revalidation finishes: the cache must not hold the old version."""
    client = app_client
    state: Any = client.app.state  # type: ignore[attr-defined]
    device = make_device(client, {"degree": 2})
    upload(client, device, simulated(seed=1))
    upload(client, device, simulated(seed=2))
    read_old, activated = threading.Event(), threading.Event()
    real_active = calibrations.active_calibration

    def slow_active(session: Session, device_id: str) -> Any:
        found = real_active(session, device_id)
        read_old.set()
        assert activated.wait(10)
        return found

    monkeypatch.setattr(calibrations, "active_calibration", slow_active)
    lookup = threading.Thread(
        target=transforms.resolve_and_load,
        args=(state.db, state.models, state.resolver, device, transforms.Selector()),
    )
    lookup.start()
    assert read_old.wait(10)
    monkeypatch.setattr(calibrations, "active_calibration", real_active)
    r = client.post(f"/v1/devices/{device}/calibrations/1/activate", headers=ADMIN)
    assert r.status_code == 200
    activated.set()
    lookup.join()
    assert state.resolver.active(device)[0] == "miss"  # the old answer was dropped
    assert forward(client, device).json()["version"] == 1
    assert state.resolver.active(device)[0] == "fresh"


def test_activation_by_upload_and_by_the_browser_clear_the_cache_too(
    app_client: TestClient,
) -> None:
    from tests.ui.conftest import csrf_of, sign_in

    client = app_client
    device = make_device(client, {"degree": 2})
    upload(client, device, simulated(seed=1))
    assert forward(client, device).json()["version"] == 1
    upload(client, device, simulated(seed=2))  # auto_activate: v2 at once
    assert forward(client, device).json()["version"] == 2
    web = sign_in(client, ADMIN["Authorization"].removeprefix("Bearer "))
    page = web.get(f"/ui/devices/{device}/calibrations/1")
    form = {"csrf_token": csrf_of(page.text), "reason": "roll back to v1", "confirm": "on"}
    r = web.post(f"/ui/devices/{device}/calibrations/1/activate", data=form)
    assert r.status_code == 303
    assert forward(client, device).json()["version"] == 1
