"""Sign-in edge cases (issue 9, item 7): odd but validly signed cookies, timestamps in the
future, and the page asked for surviving the sign-in with its whole query."""

from __future__ import annotations

import time
from typing import Any
from urllib.parse import parse_qs, urlsplit

import pytest
from fastapi.testclient import TestClient
from itsdangerous import URLSafeTimedSerializer

from app.ui.config import UISettings, signing_key
from app.ui.router import safe_target
from app.ui.session import CLOCK_SKEW_S, COOKIE, Session, SessionCodec
from tests.conftest import Keys
from tests.ui.conftest import browser, csrf_of, secret_of

KEY = b"k" * 32
HASH = "ab" * 32


def forged(payload: object, *, key: bytes = KEY, at: float | None = None) -> str:
    """A cookie value signed with the codec's own key and salt (what a leaked key, or a bug
    on our side, could produce) at the time ``at``."""
    serializer = URLSafeTimedSerializer(key, salt="calib-ui-session")
    if at is None:
        return serializer.dumps(payload)
    real = time.time
    try:
        time.time = lambda: at  # type: ignore[assignment]
        return serializer.dumps(payload)
    finally:
        time.time = real  # type: ignore[assignment]


def test_round_trip_keeps_the_session() -> None:
    codec = SessionCodec(KEY, 3600)
    session = Session.anonymous().signed_in(HASH)
    decoded = codec.decode(codec.encode(session))
    assert decoded is not None
    assert (decoded.csrf, decoded.key_hash) == (session.csrf, HASH)
    assert abs(decoded.issued - time.time()) < 2


@pytest.mark.parametrize(
    "payload",
    [
        {"c": ["a list"], "k": None},
        {"c": "x" * 32, "k": ["ab"]},
        {"c": "x" * 32, "k": {"a": 1}},
        {"c": "x" * 32, "k": 7},
        {"c": "x" * 32, "k": "not-a-hash"},
        {"c": "x" * 32},
        {"c": "x" * 32, "k": None, "role": "admin"},
        {"c": "", "k": None},
        {"c": "x" * 32 + "\n", "k": None},
        ["x" * 32, None],
        "a string",
        None,
        12,
    ],
)
def test_validly_signed_payloads_of_the_wrong_shape_are_refused(payload: object) -> None:
    assert SessionCodec(KEY, 3600).decode(forged(payload)) is None


def test_a_cookie_from_the_future_is_refused_and_an_old_one_expires() -> None:
    codec = SessionCodec(KEY, 3600)
    good = {"c": "x" * 32, "k": HASH}
    assert codec.decode(forged(good, at=time.time() + 10 * 365 * 86400)) is None
    assert codec.decode(forged(good, at=time.time() + 2 * CLOCK_SKEW_S)) is None
    assert codec.decode(forged(good, at=time.time() + CLOCK_SKEW_S / 2)) is not None
    assert codec.decode(forged(good, at=time.time() - 3601)) is None
    assert codec.decode(forged(good, at=time.time() - 3500)) is not None


def test_forgeries_and_garbage_are_refused() -> None:
    codec = SessionCodec(KEY, 3600)
    value = codec.encode(Session.anonymous())
    assert codec.decode(value[:-2] + ("AA" if value[-2:] != "AA" else "BB")) is None
    assert SessionCodec(b"other" * 8, 3600).decode(value) is None
    assert codec.decode(forged({"c": "x" * 32, "k": HASH}, key=b"o" * 32)) is None
    for junk in (None, "", "garbage", ".", "a.b.c", "x" * 5000, "é.é.é"):
        assert codec.decode(junk) is None


def test_odd_cookies_on_a_page_mean_signing_in_again(client: TestClient) -> None:
    """The HTTP view of the above: a redirect to the sign-in form, never a 500."""
    web = browser(client)
    key = ui_state_key(client)
    for payload in ({"c": ["x"], "k": None}, {"c": "x" * 32, "k": ["ab" * 32]}):
        web.cookies.set(COOKIE, forged(payload, key=key))
        r = web.get("/ui")
        assert r.status_code == 303, r.text
        assert r.headers["location"].startswith("/ui/signin")
    web.cookies.set(COOKIE, forged({"c": "x" * 32, "k": HASH}, key=key, at=time.time() + 1e6))
    assert web.get("/ui").status_code == 303


def ui_state_key(client: TestClient) -> bytes:
    """The application's cookie-signing key, as it derives it."""
    app: Any = client.app
    return signing_key(UISettings(), app.state.settings.admin_key)


def test_sign_in_keeps_the_whole_query_of_the_page_asked_for(
    client: TestClient, keys: Keys
) -> None:
    web = browser(client)
    asked = "/ui/devices/x/compare?a=1&b=2&c=%26%3D"
    r = web.get(asked)
    assert r.status_code == 303
    location = urlsplit(r.headers["location"])
    assert location.path == "/ui/signin"
    assert parse_qs(location.query) == {"next": [asked]}
    form = web.get(r.headers["location"])
    assert f'name="next" value="{asked.replace("&", "&amp;")}"' in form.text
    signed = web.post(
        "/ui/signin",
        data={"api_key": secret_of(keys.reader), "csrf_token": csrf_of(form.text), "next": asked},
    )
    assert signed.status_code == 303
    assert signed.headers["location"] == asked


@pytest.mark.parametrize(
    ("target", "expected"),
    [
        ("/ui", "/ui"),
        ("/ui/devices/a?x=1&y=2", "/ui/devices/a?x=1&y=2"),
        ("/ui?", "/ui?"),
        ("//evil.example/ui", "/ui"),
        ("/\\evil.example", "/ui"),
        ("/ui\\..\\..\\evil", "/ui"),
        ("https://evil.example/ui", "/ui"),
        ("javascript:alert(1)", "/ui"),
        ("/uix", "/ui"),
        ("/ui/../../evil", "/ui"),
        ("/ui/devices\r\nSet-Cookie: a=b", "/ui"),
        ("/ui#frag", "/ui"),
        ("/other", "/ui"),
        ("", "/ui"),
        (None, "/ui"),
    ],
)
def test_only_local_pages_are_redirect_targets(target: str | None, expected: str) -> None:
    assert safe_target(target) == expected


def test_a_foreign_next_is_not_followed_after_sign_in(client: TestClient, keys: Keys) -> None:
    web = browser(client)
    form = web.get("/ui/signin?next=%2F%2Fevil.example%2Fui")
    assert 'name="next" value="/ui"' in form.text
    r = web.post(
        "/ui/signin",
        data={
            "api_key": secret_of(keys.reader),
            "csrf_token": csrf_of(form.text),
            "next": "/\\evil.example",
        },
    )
    assert r.status_code == 303 and r.headers["location"] == "/ui"
