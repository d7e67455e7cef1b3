"""Rendered images of the history browser, and their answers.

A calibration never changes, so its plots are rendered once for the API and the
browser (:mod:`app.calibrations.plots`, an LRU bounded in entries) and served with
a strong ETag and ``Cache-Control: private, max-age``. A device's timeline does
change; it is cached under the digest of the points it draws.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable

from fastapi import Request
from starlette.responses import Response

from app.calibrations.plots import MEDIA_TYPES
from app.core.caching import RenderCache
from app.core.responses import etag_matches

#: Browsers may keep an immutable image a day without asking again.
IMMUTABLE_MAX_AGE = 86_400

__all__ = ["IMMUTABLE_MAX_AGE", "RenderCache", "digest", "image_response"]


def digest(*parts: object) -> str:
    return hashlib.sha256(repr(parts).encode()).hexdigest()[:32]


def image_response(
    request: Request,
    etag: str,
    fmt: str,
    load: Callable[[], bytes],
    *,
    max_age: int = IMMUTABLE_MAX_AGE,
) -> Response:
    """304 when the browser has ``etag``; else the image, with ETag and Cache-Control."""
    headers = {"ETag": etag, "Cache-Control": f"private, max-age={max_age}"}
    if etag_matches(request, etag):
        return Response(status_code=304, headers=headers)
    return Response(load(), media_type=MEDIA_TYPES[fmt], headers=headers)
