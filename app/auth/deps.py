"""Role dependencies: ``Depends(require("operator"))`` → the calling :class:`Principal`."""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Annotated

from fastapi import Depends, Request
from starlette.concurrency import run_in_threadpool

from app.auth.service import KeyCache, Principal, hash_secret, load_principal
from app.core.errors import AppError

BEARER = {"WWW-Authenticate": "Bearer"}
MISSING_KEY = "missing API key: send the header 'Authorization: Bearer <key>'"
BAD_KEY = "invalid or revoked API key"


async def authenticate(request: Request) -> Principal:
    """The caller's principal, from the cache or the database; 401 without a valid key."""
    header = request.headers.get("authorization")
    if not header:
        raise AppError(401, MISSING_KEY, headers=BEARER)
    scheme, _, secret = header.partition(" ")
    secret = secret.strip()
    if scheme.lower() != "bearer" or not secret:
        raise AppError(401, "the Authorization header must be 'Bearer <key>'", headers=BEARER)
    secret_hash = hash_secret(secret)
    state = request.app.state
    cache: KeyCache = state.key_cache
    freshness, principal = cache.lookup(secret_hash)
    if freshness == "miss":
        principal = await run_in_threadpool(load_principal, state.db, cache, secret_hash)
    elif freshness == "stale":
        state.revalidator.schedule(
            ("key", secret_hash), lambda: load_principal(state.db, cache, secret_hash)
        )
    if principal is None:
        raise AppError(401, BAD_KEY, headers=BEARER)
    return principal


def check_role(principal: Principal, role: str) -> None:
    if not principal.has(role):
        raise AppError(
            403,
            f"this endpoint needs the {role} role; key {principal.key_id} has the "
            f"{principal.role} role",
        )


def require(role: str) -> Callable[[Request], Awaitable[Principal]]:
    async def dependency(request: Request) -> Principal:
        # ServiceRoute has usually authenticated already, before reading the body.
        principal = getattr(request.state, "principal", None) or await authenticate(request)
        check_role(principal, role)
        return principal

    dependency.__name__ = f"require_{role}"
    dependency.required_role = role  # type: ignore[attr-defined]
    return dependency


Reader = Annotated[Principal, Depends(require("reader"))]
Operator = Annotated[Principal, Depends(require("operator"))]
Admin = Annotated[Principal, Depends(require("admin"))]
