"""Opaque cursors for ``{"items": [...], "next": cursor | null}`` lists."""

from __future__ import annotations

import base64
from typing import Any

import orjson

from app.core.errors import AppError
from app.core.inputs import MAX_DB_INT


def encode_cursor(value: Any) -> str:
    return base64.urlsafe_b64encode(orjson.dumps(value)).decode().rstrip("=")


def decode_cursor(cursor: str | None) -> Any:
    if cursor is None:
        return None
    try:
        padded = cursor + "=" * (-len(cursor) % 4)
        return orjson.loads(base64.urlsafe_b64decode(padded.encode()))
    except (ValueError, orjson.JSONDecodeError):
        raise malformed_cursor(cursor) from None


def malformed_cursor(cursor: str) -> AppError:
    return AppError(
        422,
        f"cursor {cursor!r} is not a cursor returned by this list",
        errors=[{"field": "query.cursor", "message": "malformed cursor"}],
    )


def decode_int_cursor(cursor: str | None) -> int | None:
    """A cursor holding a row id or a version: an integer a database column can hold."""
    value = decode_cursor(cursor)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_DB_INT:
        assert cursor is not None
        raise malformed_cursor(cursor)
    return value


def decode_str_cursor(cursor: str | None) -> str | None:
    """A cursor holding an id: a short string without NUL (PostgreSQL cannot compare one)."""
    value = decode_cursor(cursor)
    if value is None:
        return None
    if not isinstance(value, str) or "\x00" in value or len(value) > 200:
        assert cursor is not None
        raise malformed_cursor(cursor)
    return value
