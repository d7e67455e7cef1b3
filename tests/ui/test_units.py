"""The browser's building blocks without a server: cookies, caches, validity, formatting."""

from __future__ import annotations

import threading
import time
from datetime import UTC, datetime, timedelta

import pytest

from app.core.errors import AppError
from app.ui.formatting import age, num, when
from app.ui.images import RenderCache
from app.ui.service import TimelineRow, _assign_validity, plate_table
from app.ui.session import Session, SessionCodec, check_csrf

KEY = b"k" * 32


def test_session_round_trip_and_forgeries() -> None:
    codec = SessionCodec(KEY, 3600)
    session = Session.anonymous().signed_in("ab" * 32)
    value = codec.encode(session)
    decoded = codec.decode(value)
    assert decoded is not None
    assert (decoded.csrf, decoded.key_hash) == (session.csrf, session.key_hash)
    # A forged signature: its first character (the last one of a base64 signature may
    # carry only padding bits, so changing it can leave the signature as it was).
    head, sig = value.rsplit(".", 1)
    forged = head + "." + ("A" if sig[0] != "A" else "B") + sig[1:]
    assert codec.decode(forged) is None
    assert codec.decode("x" + value) is None
    assert SessionCodec(b"other" * 8, 3600).decode(value) is None
    assert codec.decode("garbage") is None and codec.decode(None) is None


def test_session_expires(monkeypatch: pytest.MonkeyPatch) -> None:
    codec = SessionCodec(KEY, 10)
    value = codec.encode(Session(csrf="t" * 32, key_hash="h" * 64))
    later = time.time() + 11
    monkeypatch.setattr(time, "time", lambda: later)
    assert codec.decode(value) is None


def test_sign_in_rotates_the_csrf_token() -> None:
    anonymous = Session.anonymous()
    assert anonymous.signed_in("h").csrf != anonymous.csrf


def test_csrf_check() -> None:
    session = Session(csrf="token")
    check_csrf(session, "token")
    for token in ("", None, "tokem"):
        with pytest.raises(AppError) as err:
            check_csrf(session, token)
        assert err.value.status == 403
    with pytest.raises(AppError):
        check_csrf(None, "token")


def test_render_cache_renders_once_under_concurrency_and_evicts() -> None:
    cache: RenderCache[bytes] = RenderCache(2)
    calls = []

    def slow() -> bytes:
        calls.append(1)
        time.sleep(0.05)
        return b"img"

    threads = [threading.Thread(target=cache.get_or_render, args=("a", slow)) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1 and cache.misses == 1 and cache.hits == 7
    cache.get_or_render("b", lambda: b"b")
    cache.get_or_render("a", lambda: b"never")  # touch a: b is now the oldest
    cache.get_or_render("c", lambda: b"c")
    assert len(cache) == 2
    assert cache.get_or_render("b", lambda: b"again") == b"again"


def _row(version: int, valid_from: datetime, active: bool) -> TimelineRow:
    return TimelineRow(
        id=version,
        version=version,
        status="superseded",
        method="poly",
        degree=5,
        basis="orthogonal",
        measured_at=valid_from,
        created_at=valid_from,
        valid_from=valid_from,
        ever_active=active,
        s_r=1.0,
        r_max=2.0,
        rejection_reasons=[],
    )


def test_validity_follows_at_resolution() -> None:
    t0 = datetime(2025, 1, 1, tzinfo=UTC)
    rows = [
        _row(1, t0, True),
        _row(2, t0 + timedelta(days=30), False),
        _row(3, t0 + timedelta(days=60), True),
        _row(4, t0 + timedelta(days=60), True),
    ]
    # v1, then v3, then v4 with the same valid_from as v3: the later activation wins.
    claims = [(1, 1, t0), (3, 3, t0 + timedelta(days=60)), (4, 4, t0 + timedelta(days=60))]
    timeline = _assign_validity(rows, claims)
    assert [(p.version, p.start, p.end) for p in timeline] == [
        (1, t0, t0 + timedelta(days=60)),
        (4, t0 + timedelta(days=60), None),
    ]
    assert [p.version for p in rows[0].periods] == [1]
    assert rows[1].periods == [] and rows[2].periods == []  # never active; claimed by v4
    assert rows[3].periods[0].end is None


def test_plate_table_is_laid_out_top_row_first_with_missing_nodes() -> None:
    filled = [[False] * 3, [True, False, False]]
    report = {"plate": {"rows": 2, "cols": 3}, "nodes": {"filled": filled}}
    table = plate_table(
        report,
        [[1.0, -2.0, None], [0.5, 0.0, 4.0]],
        "R",
        "µm",
        digits=1,
        signed=True,
        marks={(1, 2): "rmax"},
    )
    assert [i for i, _ in table.rows] == [1, 0]
    top, bottom = table.rows[0][1], table.rows[1][1]
    assert [c.text for c in top] == ["+0.5", "+0.0", "+4.0"]
    assert "filled" in top[0].classes and "rmax" in top[2].classes and top[2].level == 5
    assert bottom[2].text == "—" and "missing" in bottom[2].classes
    assert "neg" in bottom[1].classes


def test_formatting() -> None:
    assert num(None) == "—" and num(float("nan")) == "—" and num(1.23456, 2) == "1.23"
    assert num(0.00001234, 3) == "1.23e-05"
    now = datetime(2025, 3, 1, tzinfo=UTC)
    assert age(now - timedelta(days=3, hours=2), now) == "3 d"
    assert age(now - timedelta(minutes=5), now) == "5 min"
    assert when(datetime(2025, 3, 1, 9, 30, tzinfo=UTC)) == "2025-03-01 09:30 UTC"
