"""Browser sessions: an API key signed into a cookie, and CSRF tokens for every form.

The cookie holds the SHA-256 of the key's secret (never the secret) and a CSRF
token, signed and timestamped by itsdangerous's ``URLSafeTimedSerializer`` (the
signer Starlette's own sessions use): the signing time is the sign-in time, and a
cookie older than the session lifetime — or dated in the future beyond a small
clock skew between replicas — is worthless. Its payload is checked for shape, so
a validly signed but odd value (a list where a string belongs) is refused like a
forgery, never a 500. It is ``HttpOnly`` and ``SameSite=Lax`` (``Secure`` on
https). Every request looks the key up again through :mod:`app.auth` — the same
verification, cache and revocation as the API — so the cookie grants exactly the
key's role, no more and no longer. A visitor who has not signed in gets an
anonymous cookie with a CSRF token only, so that the sign-in form is protected
too (login CSRF).
"""

from __future__ import annotations

import hmac
import re
import secrets
import time
from dataclasses import dataclass
from typing import Any

from fastapi import Request
from itsdangerous import BadData, URLSafeTimedSerializer
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from app.auth.deps import BAD_KEY, check_role
from app.auth.service import KeyCache, Principal, hash_secret, load_principal
from app.core.errors import AppError

COOKIE = "calib_session"
CSRF_FIELD = "csrf_token"


@dataclass(frozen=True)
class Session:
    """One browser's session; ``key_hash`` is None before sign-in. ``issued`` is read back
    from the cookie's signature (when it was signed); encoding ignores it."""

    csrf: str
    key_hash: str | None = None
    issued: float = 0.0

    @classmethod
    def anonymous(cls) -> Session:
        return cls(csrf=secrets.token_urlsafe(24), issued=time.time())

    def signed_in(self, key_hash: str) -> Session:
        # A fresh CSRF token on sign-in: a token seen before it is worth nothing after.
        return Session(csrf=secrets.token_urlsafe(24), key_hash=key_hash, issued=time.time())


#: Replicas' clocks may differ a little: a cookie signed this far in the future still counts.
CLOCK_SKEW_S = 60.0
#: The longest cookie value decoded at all (a real one is about 150 characters).
MAX_COOKIE_CHARS = 1024
KEY_HASH = re.compile(r"[0-9a-f]{64}")
CSRF_TOKEN = re.compile(r"[A-Za-z0-9_-]{16,64}")


def _session_of(data: Any, issued: float) -> Session | None:
    """The session in a verified payload, or None unless it has exactly the expected shape."""
    if not isinstance(data, dict) or set(data) != {"c", "k"}:
        return None
    csrf, key_hash = data["c"], data["k"]
    if not isinstance(csrf, str) or not CSRF_TOKEN.fullmatch(csrf):
        return None
    if key_hash is not None and (not isinstance(key_hash, str) or not KEY_HASH.fullmatch(key_hash)):
        return None
    return Session(csrf=csrf, key_hash=key_hash, issued=issued)


class SessionCodec:
    """Sign and verify session cookies with one key and a maximum age (itsdangerous)."""

    def __init__(self, key: bytes, max_age_s: float) -> None:
        self._serializer = URLSafeTimedSerializer(key, salt="calib-ui-session")
        self.max_age_s = max_age_s

    def encode(self, session: Session) -> str:
        """The cookie value; its timestamp (the session's start) is the time of signing."""
        return self._serializer.dumps({"c": session.csrf, "k": session.key_hash})

    def decode(self, value: str | None) -> Session | None:
        """The session in a cookie value; None when absent, forged, malformed or expired."""
        if not value or len(value) > MAX_COOKIE_CHARS:
            return None
        try:
            data, signed_at = self._serializer.loads(value, return_timestamp=True)
        except (BadData, ValueError, TypeError):
            return None
        issued = signed_at.timestamp()
        age = time.time() - issued
        if not -CLOCK_SKEW_S <= age <= self.max_age_s:
            return None
        return _session_of(data, issued)


def set_cookie(
    response: Response,
    request: Request,
    codec: SessionCodec,
    session: Session,
    *,
    always_secure: bool,
) -> None:
    response.set_cookie(
        COOKIE,
        codec.encode(session),
        max_age=int(codec.max_age_s),
        path="/",
        httponly=True,
        samesite="lax",
        secure=always_secure or request.url.scheme == "https",
    )


def check_csrf(session: Session | None, token: str | None) -> None:
    """403 unless the form's token is this session's token."""
    if session is None or not token or not hmac.compare_digest(session.csrf, token):
        raise AppError(
            403, "the form's CSRF token is missing or stale; reload the page and submit it again"
        )


async def principal_for(request: Request, key_hash: str) -> Principal | None:
    """The key's principal through the API's own key cache; None if unknown or revoked."""
    cache: KeyCache = request.app.state.key_cache
    hit, principal = cache.get(key_hash)
    if not hit:
        principal = await run_in_threadpool(load_principal, request.app.state.db, cache, key_hash)
    return principal


async def verify_secret(request: Request, secret: str) -> tuple[str, Principal]:
    """Check an API key typed into the sign-in form: its hash and principal, else 401."""
    secret = secret.strip().removeprefix("Bearer ").strip()
    key_hash = hash_secret(secret)
    principal = await principal_for(request, key_hash) if secret else None
    if principal is None:
        raise AppError(401, BAD_KEY)
    return key_hash, principal


def with_role(principal: Principal, role: str) -> Principal:
    """The principal if it has ``role``; the API's own 403 otherwise."""
    check_role(principal, role)
    return principal


__all__ = [
    "COOKIE",
    "CSRF_FIELD",
    "Session",
    "SessionCodec",
    "check_csrf",
    "principal_for",
    "set_cookie",
    "verify_secret",
    "with_role",
]
