"""``Idempotency-Key`` on uploads and fits.

The response of a request made with a key is stored in the same transaction as
its effects, under the caller's key id, method and path. A retry with the same
key and the same request gets the stored response back (header
``Idempotent-Replayed: true``); the same key with a different request is a 422.
The check runs once before the work (cheap replay) and again after the device
lock is taken, so two concurrent retries cannot both apply.

The caller is named by a scope string (the API key's id), so this module knows
nothing of authentication; answers are plain :class:`Answer` values, which the
routers turn into responses with :func:`answer_response`.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

from fastapi import Request
from sqlalchemy import select
from sqlalchemy.orm import Session
from starlette.responses import Response

from app.core.errors import AppError
from app.core.idempotency_models import IdempotencyRecord

HEADER = "idempotency-key"
MAX_KEY_LENGTH = 200
REPLAYED_HEADER = "Idempotent-Replayed"


@dataclass(frozen=True)
class Answer:
    """A JSON answer as stored under a key; ``replayed``: given back to a retry."""

    status: int
    body: bytes
    replayed: bool = False


def answer_response(answer: Answer) -> Response:
    headers = {REPLAYED_HEADER: "true"} if answer.replayed else None
    return Response(
        answer.body, status_code=answer.status, media_type="application/json", headers=headers
    )


class Idempotency:
    """The key, scope and fingerprint of one request (``key`` None: not idempotent).

    ``caller`` scopes the keys: one caller's key never replays another's answer.
    """

    def __init__(self, request: Request, caller: str, body: bytes) -> None:
        key = request.headers.get(HEADER)
        if key is not None and not 0 < len(key) <= MAX_KEY_LENGTH:
            raise AppError(
                422,
                f"Idempotency-Key must be 1 to {MAX_KEY_LENGTH} characters, got {len(key)}",
                errors=[{"field": "header.Idempotency-Key", "message": "bad length"}],
            )
        self.key = key
        self.scope = f"{caller} {request.method} {request.url.path}"
        digest = hashlib.sha256(str(sorted(request.query_params.multi_items())).encode())
        digest.update((request.headers.get("content-type") or "").encode())
        digest.update(body)
        self.fingerprint = digest.hexdigest()

    def replay(self, session: Session) -> Answer | None:
        """The stored answer for this key, or None; 422 if the key was used differently."""
        if self.key is None:
            return None
        record = session.scalar(
            select(IdempotencyRecord).where(
                IdempotencyRecord.scope == self.scope, IdempotencyRecord.key == self.key
            )
        )
        if record is None:
            return None
        if record.request_hash != self.fingerprint:
            raise AppError(
                422,
                f"Idempotency-Key {self.key!r} was already used with a different request",
                errors=[{"field": "header.Idempotency-Key", "message": "reused"}],
            )
        return Answer(record.status_code, record.body, replayed=True)

    def save(self, session: Session, status: int, body: bytes) -> None:
        if self.key is None:
            return
        session.add(
            IdempotencyRecord(
                scope=self.scope,
                key=self.key,
                request_hash=self.fingerprint,
                status_code=status,
                body=body,
            )
        )
        session.flush()
