"""Rules on raw input shared by every endpoint: JSON bodies, times, integers, NUL characters.

Each rule exists once, so that the API, the history browser and both databases agree:
a JSON body that does not parse is a 400 with the parser's reason (or the byte that is
not UTF-8); a string holding a NUL character (which PostgreSQL cannot store) is a 422
naming its field; a time must be convertible to UTC; an integer that no database column
can hold (beyond a signed 32-bit integer: PostgreSQL's ``integer``) names no resource.
"""

from __future__ import annotations

import re
from collections.abc import Collection, Iterable
from datetime import UTC, datetime
from typing import Any

import orjson

from app.core.errors import AppError

#: The largest value of an integer column on every supported database (PostgreSQL's
#: ``integer``); SQLite's would be 2⁶³ − 1, but both must answer alike.
MAX_DB_INT = 2**31 - 1
NUL_MESSAGE = "must not contain NUL characters (\\u0000)"
_DATE_ONLY = re.compile(r"^\d{4}-\d{2}-\d{2}$")


def utf8_error(body: bytes) -> str | None:
    """The precise reason ``body`` is not UTF-8, or None if it is."""
    try:
        body.decode("utf-8")
    except UnicodeDecodeError as exc:
        return (
            f"request body is not valid UTF-8: byte 0x{body[exc.start]:02x} at position "
            f"{exc.start} ({exc.reason})"
        )
    return None


def json_error(body: bytes, exc: orjson.JSONDecodeError) -> AppError:
    """The 400 for a body orjson could not parse."""
    return AppError(400, utf8_error(body) or f"request body is not valid JSON: {exc}")


def parse_json(body: bytes) -> Any:
    """Parse a JSON request body: 400 if empty or malformed, 422 for a NUL in a string."""
    if not body:
        raise AppError(400, "request body is empty; send a JSON object")
    try:
        data = orjson.loads(body)
    except orjson.JSONDecodeError as exc:
        raise json_error(body, exc) from None
    if b"\\u0000" in body:
        check_no_nul(data)
    return data


def check_no_nul(data: Any) -> None:
    """422 naming the first string (key or value) holding a NUL character, if any."""
    stack: list[tuple[str, Any]] = [("", data)]
    while stack:
        path, value = stack.pop()
        if isinstance(value, str):
            if "\x00" in value:
                field = path or "body"
                raise AppError(
                    422, f"{field} {NUL_MESSAGE}", errors=[{"field": field, "message": NUL_MESSAGE}]
                )
        elif isinstance(value, dict):
            for key, item in reversed(value.items()):
                child = f"{path}.{key}" if path else str(key)
                if "\x00" in key:
                    stack.append((child, key))
                stack.append((child, item))
        elif isinstance(value, list):
            stack.extend((f"{path}.{i}", item) for i, item in reversed(list(enumerate(value))))


def to_utc(value: datetime, field: str, name: str | None = None) -> datetime:
    """``value`` (zone-aware) in UTC; 422 if UTC cannot represent it (year 1 at +05:00)."""
    try:
        return value.astimezone(UTC)
    except OverflowError:
        message = (
            f"{value.isoformat()} is out of range: in UTC it must lie between "
            "0001-01-01 and 9999-12-31"
        )
        raise AppError(
            422, f"{name or field} {message}", errors=[{"field": field, "message": message}]
        ) from None


def parse_query_time(name: str, raw: str | None, *, dates: bool = True) -> datetime | None:
    """A time query parameter: RFC 3339 with a zone, or (``dates``) a date, midnight UTC.

    The lists' bounds take dates; a transform's ``at`` does not (which calibration applies
    to data taken "on 2025-03-01" is not a question with one answer)."""
    if raw is None:
        return None
    field = f"query.{name}"
    try:
        moment = datetime.fromisoformat(raw)
    except ValueError:
        moment = None
    if dates and moment is not None and moment.tzinfo is None and _DATE_ONLY.match(raw):
        moment = moment.replace(tzinfo=UTC)
    if moment is None or moment.tzinfo is None:
        also = " or a date (2025-03-01, midnight UTC)" if dates else ""
        message = (
            f"query parameter {name} must be an RFC 3339 time with a zone "
            f"(e.g. 2025-03-01T12:00:00Z){also}, got {raw!r}"
        )
        raise AppError(422, message, errors=[{"field": field, "message": message}])
    return to_utc(moment, field, f"query parameter {name}")


def parse_positive_int(name: str, raw: str) -> int | None:
    """A positive decimal integer in ASCII digits (``int()`` also takes '²' and '٣'),
    None if it exceeds what a database column can hold (so no resource has it)."""
    if not (raw.isascii() and raw.isdigit()) or not raw.strip("0"):
        message = f"query parameter {name} must be a positive integer, got {raw!r}"
        raise AppError(422, message, errors=[{"field": f"query.{name}", "message": message}])
    digits = raw.lstrip("0")
    # Python refuses int() of more than 4300 digits; no column holds more than 10.
    return int(digits) if len(digits) <= 10 and int(digits) <= MAX_DB_INT else None


def check_query_names(names: Iterable[str], allowed: Collection[str]) -> None:
    """422 naming every query parameter the endpoint does not take (``staus=active`` would
    otherwise be ignored silently and list everything)."""
    unknown = sorted({name for name in names if name not in allowed})
    if not unknown:
        return
    shown = ", ".join(repr(name) for name in unknown)
    takes = ", ".join(allowed) if allowed else "none"
    plural = "s" if len(unknown) > 1 else ""
    raise AppError(
        422,
        f"unknown query parameter{plural} {shown}; this endpoint takes: {takes}",
        errors=[
            {"field": f"query.{name}", "message": "unknown query parameter"} for name in unknown
        ],
    )
